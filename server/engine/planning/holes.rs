//! Bucket grid over the hole centres a problem can reach, built once per problem, so that a
//! cell's goal test looks only at the holes near each sensor footprint (the report's section
//! 7.1 compares the sensor layout with the tubesheet model; a real tubesheet has thousands
//! of holes, and a scan per cell would dominate the search).
//!
//! Frame: tubesheet plane; units: metres. Buckets are stored row-major in compressed form
//! (`starts` offsets into `centres`), so one bucket row of a query is one contiguous slice.

use nalgebra::Point2;

/// Hole centres sorted into a uniform grid of square buckets.
#[derive(Debug, Clone)]
pub(super) struct HoleIndex {
    min_m: Point2<f64>,
    bucket_m: f64,
    nx: usize,
    ny: usize,
    starts: Vec<u32>,
    centres: Vec<Point2<f64>>,
}

/// At most this many buckets per axis; larger regions get larger buckets.
const MAX_BUCKETS_PER_AXIS: usize = 1024;

impl HoleIndex {
    /// Indexes the holes whose centres lie in the region `[lo, hi]` (m). Holes outside it are
    /// dropped: callers pass a region that contains every point any query can reach widened
    /// by the query radius. `bucket_hint_m > 0` is the preferred bucket side.
    pub(super) fn new(
        holes: &[Point2<f64>],
        lo: Point2<f64>,
        hi: Point2<f64>,
        bucket_hint_m: f64,
    ) -> Self {
        let span = (hi.x - lo.x).max(hi.y - lo.y).max(0.0);
        let bucket_m = bucket_hint_m
            .max(span / MAX_BUCKETS_PER_AXIS as f64)
            .max(1e-9);
        let nx = (((hi.x - lo.x) / bucket_m).ceil() as usize).clamp(1, MAX_BUCKETS_PER_AXIS);
        let ny = (((hi.y - lo.y) / bucket_m).ceil() as usize).clamp(1, MAX_BUCKETS_PER_AXIS);
        let mut index = Self {
            min_m: lo,
            bucket_m,
            nx,
            ny,
            starts: vec![0; nx * ny + 1],
            centres: Vec::new(),
        };
        let kept: Vec<(usize, Point2<f64>)> = holes
            .iter()
            .filter(|h| h.x >= lo.x && h.x <= hi.x && h.y >= lo.y && h.y <= hi.y)
            .map(|h| (index.bucket_of(h), *h))
            .collect();
        for (b, _) in &kept {
            index.starts[b + 1] += 1;
        }
        for b in 0..nx * ny {
            index.starts[b + 1] += index.starts[b];
        }
        let mut fill: Vec<u32> = index.starts[..nx * ny].to_vec();
        index.centres = vec![Point2::origin(); kept.len()];
        for (b, h) in kept {
            index.centres[fill[b] as usize] = h;
            fill[b] += 1;
        }
        index
    }

    fn cell_x(&self, x: f64) -> usize {
        let c = ((x - self.min_m.x) / self.bucket_m).floor();
        if c <= 0.0 {
            0
        } else {
            (c as usize).min(self.nx - 1)
        }
    }

    fn cell_y(&self, y: f64) -> usize {
        let c = ((y - self.min_m.y) / self.bucket_m).floor();
        if c <= 0.0 {
            0
        } else {
            (c as usize).min(self.ny - 1)
        }
    }

    fn bucket_of(&self, p: &Point2<f64>) -> usize {
        self.cell_y(p.y) * self.nx + self.cell_x(p.x)
    }

    /// Number of holes kept in the index.
    pub(super) fn len(&self) -> usize {
        self.centres.len()
    }

    /// Calls `visit` on every indexed hole whose centre may lie in the box
    /// `[x_lo, x_hi] × [y_lo, y_hi]` (a superset: whole buckets). Stops early and returns
    /// `false` as soon as `visit` returns `false`.
    pub(super) fn visit_near(
        &self,
        x_lo: f64,
        x_hi: f64,
        y_lo: f64,
        y_hi: f64,
        mut visit: impl FnMut(&Point2<f64>) -> bool,
    ) -> bool {
        let (bx0, bx1) = (self.cell_x(x_lo), self.cell_x(x_hi));
        let (by0, by1) = (self.cell_y(y_lo), self.cell_y(y_hi));
        for by in by0..=by1 {
            let row = by * self.nx;
            let from = self.starts[row + bx0] as usize;
            let to = self.starts[row + bx1 + 1] as usize;
            for h in &self.centres[from..to] {
                if !visit(h) {
                    return false;
                }
            }
        }
        true
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// Every hole inside a query box is visited (compared with a scan of all holes).
    #[test]
    fn query_is_superset_of_scan() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let holes: Vec<Point2<f64>> = (0..500)
            .map(|_| Point2::new(rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0)))
            .collect();
        let index = HoleIndex::new(&holes, Point2::new(-1.0, -1.0), Point2::new(1.0, 1.0), 0.07);
        assert_eq!(index.len(), 500);
        for _ in 0..200 {
            let x: f64 = rng.random_range(-1.2..1.2);
            let y: f64 = rng.random_range(-1.2..1.2);
            let w: f64 = rng.random_range(0.0..0.3);
            let mut seen = Vec::new();
            index.visit_near(x, x + w, y, y + w, |h| {
                seen.push(*h);
                true
            });
            for h in holes
                .iter()
                .filter(|h| h.x >= x && h.x <= x + w && h.y >= y && h.y <= y + w)
            {
                assert!(seen.contains(h));
            }
            assert!(seen.len() < 500);
        }
    }
}
