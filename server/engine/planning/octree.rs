//! Lazily allocated octree over the integer grid of configuration-space cells (source report,
//! section 7.1: "only the grid cells that are encountered during the search are allocated").
//!
//! Cells are addressed by unsigned grid coordinates `(u, v, w)` < 2^depth (x, y, yaw
//! offsets from the lowest cell in bounds). Internal nodes hold eight child slots; the last
//! level's slots hold cell ids (+1, 0 = absent) into the caller's cell arena. Memory is one
//! 32-byte node per allocated branch: proportional to the cells reached, never to the grid.

/// Sparse octree mapping grid coordinates to cell ids.
#[derive(Debug, Clone)]
pub(super) struct Octree {
    depth: u32,
    nodes: Vec<[u32; 8]>,
}

impl Octree {
    /// An empty tree able to address `side` cells along each axis (`side >= 1`).
    pub(super) fn new(side: u32) -> Self {
        let depth = (32 - side.max(2).saturating_sub(1).leading_zeros()).max(1);
        Self {
            depth,
            nodes: vec![[0; 8]],
        }
    }

    /// Number of internal nodes allocated (root included).
    pub(super) fn node_count(&self) -> usize {
        self.nodes.len()
    }

    /// Depth of the tree (levels below the root).
    #[cfg(test)]
    pub(super) fn depth(&self) -> u32 {
        self.depth
    }

    fn slot(u: u32, v: u32, w: u32, level: u32) -> usize {
        (((u >> level) & 1) | (((v >> level) & 1) << 1) | (((w >> level) & 1) << 2)) as usize
    }

    /// The id stored at `(u, v, w)`, if any.
    #[cfg(test)]
    pub(super) fn find(&self, u: u32, v: u32, w: u32) -> Option<u32> {
        let mut node = 0usize;
        for level in (0..self.depth).rev() {
            let child = self.nodes[node][Self::slot(u, v, w, level)];
            if child == 0 {
                return None;
            }
            if level == 0 {
                return Some(child - 1);
            }
            node = child as usize;
        }
        None
    }

    /// The id stored at `(u, v, w)`, or stores `new_id` there (allocating the branch) and
    /// returns it with `true`.
    pub(super) fn find_or_insert(&mut self, u: u32, v: u32, w: u32, new_id: u32) -> (u32, bool) {
        self.insert_below(0, self.depth - 1, u, v, w, new_id)
    }

    /// The internal nodes on the branch of an existing cell (`None` if it is absent), for
    /// [`Octree::find_or_insert_near`].
    pub(super) fn branch(&self, u: u32, v: u32, w: u32) -> Option<Branch> {
        let mut nodes = [0u32; 32];
        let mut node = 0u32;
        for level in (1..self.depth).rev() {
            nodes[level as usize] = node;
            node = self.nodes[node as usize][Self::slot(u, v, w, level)];
            if node == 0 {
                return None;
            }
        }
        nodes[0] = node;
        Some(Branch {
            coords: [u, v, w],
            nodes,
        })
    }

    /// Like [`Octree::find_or_insert`] for a cell near the one `from` describes: the walk
    /// starts at their lowest common ancestor instead of the root (neighbours usually share
    /// all but the last level or two).
    pub(super) fn find_or_insert_near(
        &mut self,
        from: &Branch,
        u: u32,
        v: u32,
        w: u32,
        new_id: u32,
    ) -> (u32, bool) {
        let [fu, fv, fw] = from.coords;
        let diff = (u ^ fu) | (v ^ fv) | (w ^ fw);
        let top = if diff == 0 {
            0
        } else {
            31 - diff.leading_zeros()
        };
        self.insert_below(from.nodes[top as usize], top, u, v, w, new_id)
    }

    /// Descends from `node` (which handles bit `top`) to the cell, allocating as needed.
    fn insert_below(
        &mut self,
        node: u32,
        top: u32,
        u: u32,
        v: u32,
        w: u32,
        new_id: u32,
    ) -> (u32, bool) {
        let mut node = node as usize;
        for level in (1..=top).rev() {
            let s = Self::slot(u, v, w, level);
            let child = self.nodes[node][s];
            node = if child == 0 {
                let fresh = self.nodes.len() as u32;
                self.nodes.push([0; 8]);
                self.nodes[node][s] = fresh;
                fresh as usize
            } else {
                child as usize
            };
        }
        let s = Self::slot(u, v, w, 0);
        match self.nodes[node][s] {
            0 => {
                self.nodes[node][s] = new_id + 1;
                (new_id, true)
            }
            id => (id - 1, false),
        }
    }
}

/// The internal nodes on one cell's branch: `nodes[l]` is the node that branches on bit `l`
/// of the coordinates (`nodes[depth - 1]` is the root).
#[derive(Debug, Clone, Copy)]
pub(super) struct Branch {
    coords: [u32; 3],
    nodes: [u32; 32],
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use std::collections::HashMap;

    /// Agrees with a hash map on random inserts and look-ups; memory grows with inserts.
    #[test]
    fn matches_hash_map() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let mut tree = Octree::new(161);
        assert_eq!(tree.depth(), 8);
        let mut map = HashMap::new();
        for n in 0..5000u32 {
            let key = (
                rng.random_range(0..161u32),
                rng.random_range(0..161u32),
                rng.random_range(0..91u32),
            );
            let next = map.len() as u32;
            let (id, fresh) = tree.find_or_insert(key.0, key.1, key.2, next);
            match map.get(&key) {
                Some(&old) => assert!(!fresh && id == old),
                None => {
                    assert!(fresh && id == next);
                    map.insert(key, id);
                }
            }
            if n % 5 == 0 {
                // A neighbour inserted via the branch of an existing cell lands in the same map.
                if let Some(br) = tree.branch(key.0, key.1, key.2) {
                    let nb = (
                        (key.0 + 1).min(160),
                        key.1.saturating_sub(1),
                        (key.2 + 1).min(90),
                    );
                    let next = map.len() as u32;
                    let (id, fresh) = tree.find_or_insert_near(&br, nb.0, nb.1, nb.2, next);
                    match map.get(&nb) {
                        Some(&old) => assert!(!fresh && id == old),
                        None => {
                            assert!(fresh && id == next);
                            map.insert(nb, id);
                        }
                    }
                }
            }
            if n % 7 == 0 {
                let probe = (
                    rng.random_range(0..161u32),
                    rng.random_range(0..161u32),
                    rng.random_range(0..91u32),
                );
                assert_eq!(
                    tree.find(probe.0, probe.1, probe.2),
                    map.get(&probe).copied()
                );
            }
        }
        assert!(tree.node_count() <= 1 + map.len() * tree.depth() as usize);
        assert_eq!(Octree::new(1).depth(), 1);
        assert_eq!(Octree::new(2).depth(), 1);
        assert_eq!(Octree::new(3).depth(), 2);
    }
}
