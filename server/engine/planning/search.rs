//! The grid over configuration space and the A* search on it (source report, section 7.1:
//! "A* … heuristic set to zero", so the first goal popped is the nearest).
//!
//! Grid: cell `(i, j, k)` has centre `start + (i·Δxy, j·Δxy, k·Δθ)` and box `centre ±
//! (Δxy/2, Δxy/2, Δθ/2)` (yaw half-width 0 in fixed-yaw mode, section 7.3); indices range
//! over the cells whose centres lie in the search bounds. Moves go to the 26 neighbours
//! (8 in fixed-yaw mode) at the Euclidean cost `sqrt(Δx² + Δy² + (w·Δθ)²)` (m). The straight
//! move between two neighbouring centres stays inside the union of their two boxes, so two
//! admitted boxes certify the whole swept move, not just its ends.
//!
//! The start cell is special: the start configuration itself is the goal when it is valid
//! (a zero-length path), and when its box is not admitted as a whole (an obstacle within
//! half a cell), a move out of it is allowed when the half-move box from the start to the
//! shared face is admitted.

use std::cmp::Ordering;
use std::collections::BinaryHeap;

use super::cells::{CellBox, Scene};
use super::geometry::Configuration;
use super::interval::Interval;
use super::octree::Octree;

/// The grid and move rules of one problem, shared by the A* search and the tests'
/// brute-force Dijkstra.
#[derive(Debug, Clone)]
pub(super) struct Space {
    pub(super) scene: Scene,
    pub(super) start: Configuration,
    pub(super) step_xy_m: f64,
    pub(super) step_yaw_rad: f64,
    pub(super) fixed_yaw: bool,
    /// Inclusive index ranges `[lo, hi]` along x, y, yaw.
    pub(super) lo: [i32; 3],
    pub(super) hi: [i32; 3],
    /// Move directions and their costs (m in the weighted metric).
    pub(super) moves: Vec<([i32; 3], f64)>,
    start_box_admitted: bool,
}

impl Space {
    #[allow(clippy::too_many_arguments)] // one private call site, each argument named
    pub(super) fn new(
        scene: Scene,
        start: Configuration,
        step_xy_m: f64,
        step_yaw_rad: f64,
        fixed_yaw: bool,
        lo: [i32; 3],
        hi: [i32; 3],
        weight_m_per_rad: f64,
    ) -> Self {
        let mut moves = Vec::new();
        let dk_range = if fixed_yaw { 0..=0 } else { -1..=1 };
        for di in -1..=1i32 {
            for dj in -1..=1i32 {
                for dk in dk_range.clone() {
                    if di == 0 && dj == 0 && dk == 0 {
                        continue;
                    }
                    let dx = di as f64 * step_xy_m;
                    let dy = dj as f64 * step_xy_m;
                    let dw = dk as f64 * step_yaw_rad * weight_m_per_rad;
                    moves.push(([di, dj, dk], (dx * dx + dy * dy + dw * dw).sqrt()));
                }
            }
        }
        let mut space = Self {
            scene,
            start,
            step_xy_m,
            step_yaw_rad,
            fixed_yaw,
            lo,
            hi,
            moves,
            start_box_admitted: false,
        };
        space.start_box_admitted = space.scene.box_is_admissible(&space.cell_box([0, 0, 0]));
        space
    }

    /// Cells along each axis.
    pub(super) fn extent(&self) -> [u32; 3] {
        [0, 1, 2].map(|a| (self.hi[a] - self.lo[a] + 1) as u32)
    }

    pub(super) fn in_bounds(&self, c: [i32; 3]) -> bool {
        (0..3).all(|a| c[a] >= self.lo[a] && c[a] <= self.hi[a])
    }

    /// Centre configuration of a cell.
    pub(super) fn centre(&self, c: [i32; 3]) -> Configuration {
        Configuration::new(
            self.start.x_m + c[0] as f64 * self.step_xy_m,
            self.start.y_m + c[1] as f64 * self.step_xy_m,
            self.start.yaw_rad + c[2] as f64 * self.step_yaw_rad,
        )
    }

    /// Box of a cell.
    pub(super) fn cell_box(&self, c: [i32; 3]) -> CellBox {
        let m = self.centre(c);
        let h = 0.5 * self.step_xy_m;
        let ht = if self.fixed_yaw {
            0.0
        } else {
            0.5 * self.step_yaw_rad
        };
        CellBox {
            x_m: Interval::centred(m.x_m, h),
            y_m: Interval::centred(m.y_m, h),
            yaw_rad: Interval::centred(m.yaw_rad, ht),
        }
    }

    /// Admissibility of a cell (whole box).
    pub(super) fn cell_admitted(&self, c: [i32; 3]) -> bool {
        self.scene.box_is_admissible(&self.cell_box(c))
    }

    /// Goal test of a cell: the start cell by its exact start configuration, any other cell
    /// over its whole box.
    pub(super) fn cell_is_goal(&self, c: [i32; 3]) -> bool {
        if c == [0, 0, 0] {
            self.scene.config_is_valid(&self.start)
        } else {
            self.scene.box_is_goal(&self.cell_box(c))
        }
    }

    /// Whether the move `from → from + dir` may leave `from` (the target's own admission is
    /// checked separately): always for admitted boxes; for the start cell when its box is
    /// not admitted, only if the half-move box from the start to the shared face is.
    pub(super) fn may_leave(&self, from: [i32; 3], dir: [i32; 3]) -> bool {
        if from != [0, 0, 0] || self.start_box_admitted {
            return true;
        }
        let s = self.start;
        let half = |c: f64, d: i32, h: f64| match d {
            0 => Interval::point(c),
            d => Interval::new(c, c + d as f64 * h),
        };
        let b = CellBox {
            x_m: half(s.x_m, dir[0], 0.5 * self.step_xy_m),
            y_m: half(s.y_m, dir[1], 0.5 * self.step_xy_m),
            yaw_rad: half(s.yaw_rad, dir[2], 0.5 * self.step_yaw_rad),
        };
        self.scene.box_is_admissible(&b)
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum CellState {
    Blocked,
    Open,
    Closed,
}

#[derive(Debug, Clone, Copy)]
struct CellRecord {
    g_m: f64,
    parent: u32,
    index: [i32; 3],
    state: CellState,
}

/// Bytes per allocated cell record and per octree node (for the memory figures).
pub(super) const CELL_RECORD_BYTES: usize = std::mem::size_of::<CellRecord>();
pub(super) const TREE_NODE_BYTES: usize = std::mem::size_of::<[u32; 8]>();

#[derive(Debug, Clone, Copy, PartialEq)]
struct Queued {
    g_m: f64,
    id: u32,
}

impl Eq for Queued {}

impl Ord for Queued {
    fn cmp(&self, other: &Self) -> Ordering {
        // Min-heap on cost, ties broken by allocation order for determinism.
        other
            .g_m
            .total_cmp(&self.g_m)
            .then_with(|| other.id.cmp(&self.id))
    }
}

impl PartialOrd for Queued {
    fn partial_cmp(&self, other: &Self) -> Option<Ordering> {
        Some(self.cmp(other))
    }
}

/// What the search found.
#[derive(Debug, Clone)]
pub(super) struct SearchOutcome {
    /// Cell indices from start to goal, and the goal's cost (m).
    pub(super) path: Option<(Vec<[i32; 3]>, f64)>,
    pub(super) expanded: usize,
    pub(super) allocated: usize,
    pub(super) tree_nodes: usize,
    pub(super) cell_limit_reached: bool,
    pub(super) explored: Vec<[i32; 3]>,
}

/// A* with zero heuristic (Dijkstra) from the start cell; goal test when a cell is popped,
/// admissibility test when a cell is first reached. Stops with no path when `max_cells`
/// cells have been allocated.
pub(super) fn astar(space: &Space, max_cells: usize, record_explored: bool) -> SearchOutcome {
    let ext = space.extent();
    let mut tree = Octree::new(ext[0].max(ext[1]).max(ext[2]));
    let mut cells: Vec<CellRecord> = Vec::new();
    let mut heap = BinaryHeap::new();
    let mut explored = Vec::new();
    let key = |c: [i32; 3]| {
        [
            (c[0] - space.lo[0]) as u32,
            (c[1] - space.lo[1]) as u32,
            (c[2] - space.lo[2]) as u32,
        ]
    };
    let k0 = key([0, 0, 0]);
    tree.find_or_insert(k0[0], k0[1], k0[2], 0);
    cells.push(CellRecord {
        g_m: 0.0,
        parent: u32::MAX,
        index: [0, 0, 0],
        state: CellState::Open,
    });
    heap.push(Queued { g_m: 0.0, id: 0 });
    let mut expanded = 0;
    let mut limit_hit = false;
    let mut found: Option<u32> = None;

    'search: while let Some(Queued { g_m, id }) = heap.pop() {
        let rec = cells[id as usize];
        if rec.state == CellState::Closed || g_m > rec.g_m {
            continue;
        }
        cells[id as usize].state = CellState::Closed;
        expanded += 1;
        if record_explored {
            explored.push(rec.index);
        }
        if space.cell_is_goal(rec.index) {
            found = Some(id);
            break;
        }
        let here = key(rec.index);
        let Some(branch) = tree.branch(here[0], here[1], here[2]) else {
            continue;
        };
        for &(dir, step_m) in &space.moves {
            let n = [
                rec.index[0] + dir[0],
                rec.index[1] + dir[1],
                rec.index[2] + dir[2],
            ];
            if !space.in_bounds(n) {
                continue;
            }
            let k = key(n);
            let (nid, fresh) =
                tree.find_or_insert_near(&branch, k[0], k[1], k[2], cells.len() as u32);
            if fresh {
                let state = if space.cell_admitted(n) {
                    CellState::Open
                } else {
                    CellState::Blocked
                };
                cells.push(CellRecord {
                    g_m: f64::INFINITY,
                    parent: u32::MAX,
                    index: n,
                    state,
                });
                if cells.len() >= max_cells {
                    limit_hit = true;
                    break 'search;
                }
            }
            let nrec = &cells[nid as usize];
            if nrec.state != CellState::Open {
                continue;
            }
            let ng = g_m + step_m;
            if ng < nrec.g_m && space.may_leave(rec.index, dir) {
                cells[nid as usize].g_m = ng;
                cells[nid as usize].parent = id;
                heap.push(Queued { g_m: ng, id: nid });
            }
        }
    }

    let path = found.map(|goal| {
        let mut ids = vec![goal];
        while let Some(&last) = ids.last() {
            let p = cells[last as usize].parent;
            if p == u32::MAX {
                break;
            }
            ids.push(p);
        }
        ids.reverse();
        (
            ids.iter().map(|&i| cells[i as usize].index).collect(),
            cells[goal as usize].g_m,
        )
    });
    SearchOutcome {
        path,
        expanded,
        allocated: cells.len(),
        tree_nodes: tree.node_count(),
        cell_limit_reached: limit_hit,
        explored,
    }
}
