//! Exact (point-wise, non-interval) planar geometry for the planner: placing plate-frame points
//! in the tubesheet plane, segment intersection, point in polygon, polygon checks.
//!
//! Frames: `plate` (the end-effector plate, origin at its reference point, the report's
//! "centre of the square") and the tubesheet plane (x, y on the tubesheet face). A
//! [`Configuration`] `(x, y, θ)` maps plate points into the tubesheet plane by
//! `p_tubesheet = (x, y) + R(θ)·p_plate`. Units: metres, radians. The interval versions of
//! these tests live in `cells`; these are the ground truth the tests check them against.

use nalgebra::{Point2, Vector2};

/// Pose of the plate in the tubesheet plane: reference point `(x_m, y_m)` and yaw `yaw_rad`
/// (counter-clockwise about the tubesheet normal). Section 7.1 of the source report: the plate
/// is parallel to the tubesheet, so only x, y and yaw are free.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Configuration {
    /// x of the plate reference point in the tubesheet plane (m).
    pub x_m: f64,
    /// y of the plate reference point in the tubesheet plane (m).
    pub y_m: f64,
    /// Yaw of the plate about the tubesheet normal, counter-clockwise (rad).
    pub yaw_rad: f64,
}

impl Configuration {
    /// A configuration from its three coordinates (m, m, rad).
    pub fn new(x_m: f64, y_m: f64, yaw_rad: f64) -> Self {
        Self { x_m, y_m, yaw_rad }
    }

    /// Maps a plate-frame point into the tubesheet plane: `t + R(θ)·p`.
    pub fn tubesheet_from_plate(&self, p_in_plate: &Point2<f64>) -> Point2<f64> {
        let (s, c) = self.yaw_rad.sin_cos();
        Point2::new(
            self.x_m + c * p_in_plate.x - s * p_in_plate.y,
            self.y_m + s * p_in_plate.x + c * p_in_plate.y,
        )
    }

    /// Maps a tubesheet-plane point into the plate frame: `R(−θ)·(q − t)`.
    pub fn plate_from_tubesheet(&self, q_in_tubesheet: &Point2<f64>) -> Point2<f64> {
        let (s, c) = self.yaw_rad.sin_cos();
        let dx = q_in_tubesheet.x - self.x_m;
        let dy = q_in_tubesheet.y - self.y_m;
        Point2::new(c * dx + s * dy, -s * dx + c * dy)
    }
}

/// An obstacle: a closed line segment in the tubesheet plane (m), section 7.2 of the report.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Segment {
    /// First end point (m).
    pub a: Point2<f64>,
    /// Second end point (m).
    pub b: Point2<f64>,
}

impl Segment {
    /// A segment between two points.
    pub fn new(a: Point2<f64>, b: Point2<f64>) -> Self {
        Self { a, b }
    }
}

/// 2-D cross product `u × v`.
pub fn cross(u: &Vector2<f64>, v: &Vector2<f64>) -> f64 {
    u.x * v.y - u.y * v.x
}

/// Orientation of `c` relative to the directed line `a → b`: `(b − a) × (c − a)`,
/// positive when `c` is to the left.
pub fn orient(a: &Point2<f64>, b: &Point2<f64>, c: &Point2<f64>) -> f64 {
    (b.x - a.x) * (c.y - a.y) - (b.y - a.y) * (c.x - a.x)
}

fn on_segment(a: &Point2<f64>, b: &Point2<f64>, p: &Point2<f64>) -> bool {
    p.x >= a.x.min(b.x) && p.x <= a.x.max(b.x) && p.y >= a.y.min(b.y) && p.y <= a.y.max(b.y)
}

/// True when the closed segments `p1p2` and `q1q2` share a point (touching counts).
/// Standard orientation test (Cormen et al., *Introduction to Algorithms*, §33.1).
pub fn segments_intersect(
    p1: &Point2<f64>,
    p2: &Point2<f64>,
    q1: &Point2<f64>,
    q2: &Point2<f64>,
) -> bool {
    let d1 = orient(q1, q2, p1);
    let d2 = orient(q1, q2, p2);
    let d3 = orient(p1, p2, q1);
    let d4 = orient(p1, p2, q2);
    if ((d1 > 0.0 && d2 < 0.0) || (d1 < 0.0 && d2 > 0.0))
        && ((d3 > 0.0 && d4 < 0.0) || (d3 < 0.0 && d4 > 0.0))
    {
        return true;
    }
    (d1 == 0.0 && on_segment(q1, q2, p1))
        || (d2 == 0.0 && on_segment(q1, q2, p2))
        || (d3 == 0.0 && on_segment(p1, p2, q1))
        || (d4 == 0.0 && on_segment(p1, p2, q2))
}

/// True when `p` is inside the polygon (crossing-number rule; points on the boundary may go
/// either way, which is harmless because callers also test the boundary edges).
pub fn point_in_polygon(p: &Point2<f64>, polygon: &[Point2<f64>]) -> bool {
    let mut inside = false;
    let n = polygon.len();
    let mut j = n.wrapping_sub(1);
    for i in 0..n {
        let (vi, vj) = (&polygon[i], &polygon[j]);
        if (vi.y > p.y) != (vj.y > p.y) {
            let x_cross = vj.x + (p.y - vj.y) * (vi.x - vj.x) / (vi.y - vj.y);
            if p.x < x_cross {
                inside = !inside;
            }
        }
        j = i;
    }
    inside
}

/// Signed area of a polygon (m², positive when counter-clockwise), shoelace formula.
pub fn polygon_signed_area(polygon: &[Point2<f64>]) -> f64 {
    let n = polygon.len();
    let mut twice = 0.0;
    for i in 0..n {
        let (a, b) = (&polygon[i], &polygon[(i + 1) % n]);
        twice += a.x * b.y - b.x * a.y;
    }
    0.5 * twice
}

/// The first pair of non-adjacent edges `(i, j)` (edge `i` runs from vertex `i` to `i + 1`)
/// that intersect, or `None` for a simple polygon. O(n²); polygons here have few vertices.
pub fn first_self_intersection(polygon: &[Point2<f64>]) -> Option<(usize, usize)> {
    let n = polygon.len();
    for i in 0..n {
        for j in (i + 1)..n {
            let adjacent = j == i + 1 || (i == 0 && j == n - 1);
            if adjacent {
                continue;
            }
            if segments_intersect(
                &polygon[i],
                &polygon[(i + 1) % n],
                &polygon[j],
                &polygon[(j + 1) % n],
            ) {
                return Some((i, j));
            }
        }
    }
    None
}

/// Distance (m) from `p` to the closed segment `ab` (a point segment is handled).
pub fn distance_point_segment(p: &Point2<f64>, a: &Point2<f64>, b: &Point2<f64>) -> f64 {
    let (abx, aby) = (b.x - a.x, b.y - a.y);
    let (apx, apy) = (p.x - a.x, p.y - a.y);
    let len2 = abx * abx + aby * aby;
    let t = if len2 > 0.0 {
        ((apx * abx + apy * aby) / len2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    (apx - t * abx).hypot(apy - t * aby)
}

/// True when the plate polygon placed at `config` touches or overlaps any obstacle segment:
/// an obstacle crosses or touches a polygon edge, or lies inside the polygon.
pub fn plate_collides(
    config: &Configuration,
    polygon_in_plate: &[Point2<f64>],
    obstacles: &[Segment],
) -> bool {
    let placed: Vec<Point2<f64>> = polygon_in_plate
        .iter()
        .map(|p| config.tubesheet_from_plate(p))
        .collect();
    obstacles.iter().any(|s| {
        let n = placed.len();
        (0..n).any(|i| segments_intersect(&placed[i], &placed[(i + 1) % n], &s.a, &s.b))
            || point_in_polygon(&s.a, &placed)
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_abs_diff_eq;

    #[test]
    fn round_trip_plate_tubesheet() {
        let c = Configuration::new(0.1, -0.2, 0.7);
        let p = Point2::new(0.03, 0.04);
        let q = c.tubesheet_from_plate(&p);
        let back = c.plate_from_tubesheet(&q);
        assert_abs_diff_eq!(back.x, p.x, epsilon = 1e-15);
        assert_abs_diff_eq!(back.y, p.y, epsilon = 1e-15);
        assert_abs_diff_eq!((q - Point2::new(0.1, -0.2)).norm(), 0.05, epsilon = 1e-15);
    }

    #[test]
    fn intersection_cases() {
        let p = |x, y| Point2::new(x, y);
        assert!(segments_intersect(
            &p(0., 0.),
            &p(1., 1.),
            &p(0., 1.),
            &p(1., 0.)
        ));
        assert!(!segments_intersect(
            &p(0., 0.),
            &p(1., 0.),
            &p(0., 1.),
            &p(1., 1.)
        ));
        // Touching at an end point counts.
        assert!(segments_intersect(
            &p(0., 0.),
            &p(1., 0.),
            &p(1., 0.),
            &p(2., 5.)
        ));
        // Collinear overlap and collinear disjoint.
        assert!(segments_intersect(
            &p(0., 0.),
            &p(2., 0.),
            &p(1., 0.),
            &p(3., 0.)
        ));
        assert!(!segments_intersect(
            &p(0., 0.),
            &p(1., 0.),
            &p(2., 0.),
            &p(3., 0.)
        ));
    }

    #[test]
    fn polygon_checks() {
        let sq = [
            Point2::new(-1.0, -1.0),
            Point2::new(1.0, -1.0),
            Point2::new(1.0, 1.0),
            Point2::new(-1.0, 1.0),
        ];
        assert_abs_diff_eq!(polygon_signed_area(&sq), 4.0, epsilon = 1e-15);
        assert!(point_in_polygon(&Point2::new(0.2, 0.3), &sq));
        assert!(!point_in_polygon(&Point2::new(1.2, 0.3), &sq));
        assert_eq!(first_self_intersection(&sq), None);
        let bow = [sq[0], sq[2], sq[1], sq[3]];
        assert!(first_self_intersection(&bow).is_some());
        let inside = Segment::new(Point2::new(-0.5, 0.0), Point2::new(0.5, 0.0));
        let c = Configuration::new(0.0, 0.0, 0.3);
        assert!(plate_collides(&c, &sq, &[inside]));
        let outside = Segment::new(Point2::new(3.0, 0.0), Point2::new(4.0, 0.0));
        assert!(!plate_collides(&c, &sq, &[outside]));
    }
}
