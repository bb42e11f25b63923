//! A uniform bucket grid over discs in a plane (hole bounding discs in tubesheet x, y, metres),
//! so a ray hit finds the one or two holes that can cover it in constant time among thousands.
//!
//! Each cell lists every disc that overlaps it (a disc is stored in up to four cells when the
//! cell is twice its radius), so a lookup reads a single cell. Storage is compressed (one
//! offsets array, one index array).

/// The bucket grid.
#[derive(Debug, Clone)]
pub struct BucketGrid {
    origin_m: [f64; 2],
    cell_m: f64,
    inv_cell_m: f64,
    nx: usize,
    ny: usize,
    starts: Vec<u32>,
    items: Vec<u32>,
}

impl BucketGrid {
    /// Builds the grid over discs `(centre_xy_m, radius_m)`; all values must be finite and
    /// radii positive (the caller validates). The cell side is twice the largest radius,
    /// enlarged when the discs are so spread out that the grid would exceed `4·n + 4096`
    /// cells.
    pub fn new(discs: &[([f64; 2], f64)]) -> Self {
        if discs.is_empty() {
            return Self {
                origin_m: [0.0, 0.0],
                cell_m: 1.0,
                inv_cell_m: 1.0,
                nx: 0,
                ny: 0,
                starts: vec![0],
                items: vec![],
            };
        }
        let (mut lo, mut hi, mut rmax) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2], 0.0f64);
        for (c, r) in discs {
            for k in 0..2 {
                lo[k] = lo[k].min(c[k] - r);
                hi[k] = hi[k].max(c[k] + r);
            }
            rmax = rmax.max(*r);
        }
        let limit = (4 * discs.len() + 4096) as f64;
        let mut cell = 2.0 * rmax;
        let dims = |cell: f64| {
            (
                ((hi[0] - lo[0]) / cell).floor() + 1.0,
                ((hi[1] - lo[1]) / cell).floor() + 1.0,
            )
        };
        while {
            let (a, b) = dims(cell);
            a * b > limit
        } {
            cell *= 1.5;
        }
        let (fx, fy) = dims(cell);
        let (nx, ny) = (fx as usize, fy as usize);
        let cell_range = |c: f64, r: f64, o: f64, n: usize| {
            let a = (((c - r - o) / cell).floor().max(0.0) as usize).min(n - 1);
            let b = (((c + r - o) / cell).floor().max(0.0) as usize).min(n - 1);
            (a, b)
        };
        let mut counts = vec![0u32; nx * ny + 1];
        for (c, r) in discs {
            let (x0, x1) = cell_range(c[0], *r, lo[0], nx);
            let (y0, y1) = cell_range(c[1], *r, lo[1], ny);
            for iy in y0..=y1 {
                for ix in x0..=x1 {
                    counts[iy * nx + ix + 1] += 1;
                }
            }
        }
        for i in 1..counts.len() {
            counts[i] += counts[i - 1];
        }
        let starts = counts;
        let mut fill = starts.clone();
        let mut items = vec![0u32; starts[nx * ny] as usize];
        for (k, (c, r)) in discs.iter().enumerate() {
            let (x0, x1) = cell_range(c[0], *r, lo[0], nx);
            let (y0, y1) = cell_range(c[1], *r, lo[1], ny);
            for iy in y0..=y1 {
                for ix in x0..=x1 {
                    let cell_index = iy * nx + ix;
                    items[fill[cell_index] as usize] = k as u32;
                    fill[cell_index] += 1;
                }
            }
        }
        Self {
            origin_m: lo,
            cell_m: cell,
            inv_cell_m: 1.0 / cell,
            nx,
            ny,
            starts,
            items,
        }
    }

    /// Indices of the discs that may contain `(x, y)` (m): a superset of the discs that do.
    #[inline]
    pub fn candidates(&self, x: f64, y: f64) -> &[u32] {
        let fx = (x - self.origin_m[0]) * self.inv_cell_m;
        let fy = (y - self.origin_m[1]) * self.inv_cell_m;
        // Also rejects NaN.
        if !(fx >= 0.0 && fy >= 0.0 && fx < self.nx as f64 && fy < self.ny as f64) {
            return &[];
        }
        let i = (fy as usize) * self.nx + fx as usize;
        &self.items[self.starts[i] as usize..self.starts[i + 1] as usize]
    }

    /// Indices of the discs that may overlap the rectangle `[lo, hi]` (m): the contents of
    /// every cell it touches (a disc may be listed more than once).
    pub fn candidates_in_rect(&self, lo: [f64; 2], hi: [f64; 2]) -> impl Iterator<Item = u32> + '_ {
        let range = |l: f64, h: f64, o: f64, n: usize| {
            let a = ((l - o) * self.inv_cell_m).floor();
            let b = ((h - o) * self.inv_cell_m).floor();
            // Also rejects NaN: an empty range.
            if n == 0 || !(b >= 0.0 && a < n as f64 && a <= b) {
                return (1, 0);
            }
            (a.max(0.0) as usize, (b as usize).min(n - 1))
        };
        let (x0, x1) = range(lo[0], hi[0], self.origin_m[0], self.nx);
        let (y0, y1) = range(lo[1], hi[1], self.origin_m[1], self.ny);
        (y0..=y1).flat_map(move |iy| {
            (x0..=x1).flat_map(move |ix| {
                let i = iy * self.nx + ix;
                self.items[self.starts[i] as usize..self.starts[i + 1] as usize]
                    .iter()
                    .copied()
            })
        })
    }

    /// Cell side (m).
    pub fn cell_m(&self) -> f64 {
        self.cell_m
    }

    /// Number of cells.
    pub fn cell_count(&self) -> usize {
        self.nx * self.ny
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn lookup_matches_brute_force() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let discs: Vec<([f64; 2], f64)> = (0..3000)
            .map(|_| {
                (
                    [rng.random_range(-1.5..1.5), rng.random_range(0.0..1.5)],
                    rng.random_range(0.005..0.013),
                )
            })
            .collect();
        let grid = BucketGrid::new(&discs);
        assert!(grid.cell_count() <= 4 * discs.len() + 4096);
        for _ in 0..4000 {
            let (x, y) = (rng.random_range(-1.6..1.6), rng.random_range(-0.1..1.6));
            let cand = grid.candidates(x, y);
            for (k, (c, r)) in discs.iter().enumerate() {
                let inside = (x - c[0]).powi(2) + (y - c[1]).powi(2) <= r * r;
                if inside {
                    assert!(cand.contains(&(k as u32)), "disc {k} missed at ({x}, {y})");
                }
            }
        }
    }

    #[test]
    fn rectangle_query_matches_brute_force() {
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let discs: Vec<([f64; 2], f64)> = (0..500)
            .map(|_| {
                (
                    [rng.random_range(0.0..0.5), rng.random_range(0.0..0.5)],
                    0.01,
                )
            })
            .collect();
        let grid = BucketGrid::new(&discs);
        for _ in 0..300 {
            let lo = [rng.random_range(-0.1..0.5), rng.random_range(-0.1..0.5)];
            let hi = [
                lo[0] + rng.random_range(0.0..0.05),
                lo[1] + rng.random_range(0.0..0.05),
            ];
            let found: Vec<u32> = grid.candidates_in_rect(lo, hi).collect();
            for (k, (c, r)) in discs.iter().enumerate() {
                let dx = (lo[0] - c[0]).max(0.0).max(c[0] - hi[0]);
                let dy = (lo[1] - c[1]).max(0.0).max(c[1] - hi[1]);
                if dx * dx + dy * dy <= r * r {
                    assert!(found.contains(&(k as u32)), "disc {k} missed");
                }
            }
        }
        assert_eq!(
            grid.candidates_in_rect([f64::NAN, 0.0], [0.1, 0.1]).count(),
            0
        );
        assert_eq!(grid.candidates_in_rect([5.0, 5.0], [6.0, 6.0]).count(), 0);
    }

    #[test]
    fn spread_out_discs_keep_the_grid_small() {
        let discs = vec![([0.0, 0.0], 0.01), ([1000.0, 1000.0], 0.01)];
        let grid = BucketGrid::new(&discs);
        assert!(grid.cell_count() <= 4 * 2 + 4096);
        assert_eq!(grid.candidates(0.0, 0.0), &[0]);
        assert!(grid.candidates(1000.0, 1000.0).contains(&1));
        assert!(grid.candidates(f64::NAN, 0.0).is_empty());
        assert!(BucketGrid::new(&[]).candidates(0.0, 0.0).is_empty());
        assert_eq!(
            BucketGrid::new(&[])
                .candidates_in_rect([0.0, 0.0], [1.0, 1.0])
                .count(),
            0
        );
    }
}
