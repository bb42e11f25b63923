//! Collision checking in the model: the arm's links (URDF collision primitives), the end
//! effector (plate, camera body, pegs), and the channel head (bowl, divider wall, box
//! obstacles, the tubesheet face *with its holes*). Every motion is checked here before the arm
//! moves (the report's "run the proposed motion in kinematic simulation", section 5).
//!
//! Frames and units: base frame, metres, radians. parry3d-f64 works on glam types; conversion
//! from nalgebra happens once, in [`to_pose`], at this module's edge.
//!
//! What each pair uses:
//! - links, plate and camera vs box obstacles, divider and face: parry `distance`/`contact`
//!   (the face and divider are half-spaces; the face half-space is never used for pegs);
//! - everything vs the bowl: exact, analytic — the farthest point of a primitive from the
//!   bowl's centre against its radius;
//! - pegs vs the face with holes: analytic (below), since a peg entering a hole is not a
//!   collision and a peg touching the rim beside it is.
//!
//! Pegs and holes: in the tubesheet frame a peg is an axis with a piecewise-linear radius
//! profile (tip, 45° chamfer, 2° taper, full diameter). Its cross-section at height z lies
//! within `o(s) + r(s)/cos θ` of the hole axis, where `o` is the axis's lateral offset, `θ` its
//! tilt and `s` the distance from the tip; the wall clearance `c(s) = R − o(s) − r(s)/cos θ` is
//! concave between the profile's corners, so its minimum over the part above the face is at a
//! corner or at the face crossing. A peg collides iff some part above the face has `c < 0`.
//! Plugged and sleeved holes are solid.
//!
//! Continuous checking: [`CollisionScene::check_trajectory`] walks each joint-space segment by
//! conservative advancement. With `d` a lower bound of the clearance at `q` and `ρ_i` a bound
//! on how far any point of the arm can move per radian of joint i (the sum of the link offsets
//! beyond joint i plus the farthest geometry), a step `Δq` moves no point further than
//! `Σ ρ_i |Δq_i|`; stepping that bound to `d + tolerance` means no penetration deeper than the
//! tolerance (0.5 mm by default) can lie between two checked configurations. The smallest
//! clearance met is reported with the verdict (a certified clearance along the swept motion).

use std::sync::Arc;

use nalgebra::{Isometry3, Point3, Vector3};
use parry3d_f64::math::{Pose, Rot3, Vec3};
use parry3d_f64::shape::{Ball, Cuboid, Cylinder, HalfSpace, Shape};
use serde::Serialize;

use super::geometry::scenario::{EndEffector, Environment, PegProfile};
use super::geometry::{HoleStatus, TubesheetModel};
use super::kinematics::{ArmModel, Joints, Primitive};

/// Default tolerance of the continuous check: no penetration deeper than this is missed, m.
pub const DEFAULT_TOLERANCE_M: f64 = 0.5e-3;

/// Why a check could not be computed (as opposed to finding a collision).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CollisionError {
    #[error("trajectory is empty")]
    EmptyPath,
    #[error("waypoint {index} has a non-finite joint value")]
    NonFinite { index: usize },
    #[error("times_s has {got} entries for {expected} waypoints")]
    TimesLength { got: usize, expected: usize },
    #[error("times_s decreases at waypoint {index}")]
    TimesDecrease { index: usize },
    #[error("tolerance must be positive and finite (got {value})")]
    Tolerance { value: f64 },
    #[error("parry cannot compute the distance between {a} and {b}")]
    Unsupported { a: String, b: String },
    #[error(
        "the check took more than {steps} steps on segment {segment}: the motion is too long or too close"
    )]
    TooManySteps { segment: usize, steps: usize },
}

/// A contact found by the check.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Collision {
    /// The moving body: a link name, `plate`, `camera` or `peg 1`..`peg 4`.
    pub link: String,
    /// What it touched: `bowl`, `divider`, `tubesheet face`, `rim of R8C45`, or an obstacle's
    /// name.
    pub obstacle: String,
    /// Penetration depth (≥ 0), m.
    pub depth_m: f64,
    /// A point of the contact, base frame.
    pub point_in_base: [f64; 3],
}

/// The clearance at one configuration: the smallest lower bound over all pairs.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Clearance {
    pub distance_m: f64,
    pub link: String,
    pub obstacle: String,
}

/// The verdict on a whole trajectory.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "result", rename_all = "snake_case")]
pub enum TrajectoryCheck {
    /// No contact anywhere along the motion; the smallest clearance met, and how many
    /// configurations were checked.
    Free {
        min_clearance_m: f64,
        closest_link: String,
        closest_obstacle: String,
        configurations_checked: usize,
    },
    /// The first contact along the motion.
    Collision {
        collision: Collision,
        /// Time of the contact (s) when the path was timed, else the fractional waypoint index.
        t: f64,
        /// The configuration in contact.
        joints: Joints,
        configurations_checked: usize,
    },
}

impl TrajectoryCheck {
    pub fn is_free(&self) -> bool {
        matches!(self, TrajectoryCheck::Free { .. })
    }
}

/// A body that moves with the arm.
#[derive(Debug, Clone)]
struct MovingBody {
    name: String,
    /// Index into the arm's link poses.
    link_index: usize,
    link_from_shape: Isometry3<f64>,
    primitive: Primitive,
    /// Whether the face half-space applies (false for pegs, which use the hole test).
    against_face: bool,
}

/// A fixed body of the environment, for parry.
struct FixedBody {
    name: String,
    pose: Pose,
    shape: Arc<dyn Shape>,
}

/// A peg, for the analytic hole test.
#[derive(Debug, Clone)]
struct PegBody {
    name: String,
    /// `flange_from_peg`: origin at the peg's base on the plate face, z along the peg.
    flange_from_peg: Isometry3<f64>,
}

/// The collision scene for one model version: built once, queried many times.
pub struct CollisionScene {
    arm: ArmModel,
    bodies: Vec<MovingBody>,
    fixed: Vec<FixedBody>,
    bowl: Option<(Point3<f64>, f64)>,
    pegs: Vec<PegBody>,
    peg_profile: PegProfile,
    model: TubesheetModel,
    base_from_tubesheet: Isometry3<f64>,
    tubesheet_from_base: Isometry3<f64>,
    /// Motion bound per radian of each joint, m/rad.
    reach_per_joint_m: [f64; 6],
}

impl std::fmt::Debug for CollisionScene {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("CollisionScene")
            .field("bodies", &self.bodies.len())
            .field("fixed", &self.fixed.len())
            .field("pegs", &self.pegs.len())
            .finish()
    }
}

/// nalgebra isometry → parry pose.
pub fn to_pose(iso: &Isometry3<f64>) -> Pose {
    let t = iso.translation.vector;
    let q = iso.rotation.quaternion();
    Pose::from_parts(
        Vec3::new(t.x, t.y, t.z),
        Rot3::from_xyzw(q.i, q.j, q.k, q.w),
    )
}

fn to_point(v: Vec3) -> Point3<f64> {
    Point3::new(v.x, v.y, v.z)
}

fn parry_shape(p: &Primitive) -> Arc<dyn Shape> {
    match *p {
        Primitive::Box { half_extents_m: h } => Arc::new(Cuboid::new(Vec3::new(h.x, h.y, h.z))),
        Primitive::Cylinder {
            radius_m,
            half_length_m,
        } => Arc::new(Cylinder::new(half_length_m, radius_m)),
        Primitive::Sphere { radius_m } => Arc::new(Ball::new(radius_m)),
    }
}

/// parry cylinders run along their y axis, URDF's along z: `shape_from_parry`.
fn parry_from_urdf(p: &Primitive) -> Isometry3<f64> {
    match p {
        Primitive::Cylinder { .. } => {
            Isometry3::rotation(Vector3::x() * std::f64::consts::FRAC_PI_2)
        }
        _ => Isometry3::identity(),
    }
}

/// Radius of a sphere about the shape frame's origin that contains the primitive.
fn bounding_radius(p: &Primitive) -> f64 {
    match *p {
        Primitive::Box { half_extents_m } => half_extents_m.norm(),
        Primitive::Cylinder {
            radius_m,
            half_length_m,
        } => (radius_m * radius_m + half_length_m * half_length_m).sqrt(),
        Primitive::Sphere { radius_m } => radius_m,
    }
}

/// The farthest distance from `o` to any point of the primitive placed at `pose` (exact).
fn farthest_from(o: &Point3<f64>, pose: &Isometry3<f64>, p: &Primitive) -> f64 {
    match *p {
        Primitive::Box { half_extents_m: h } => {
            let mut best: f64 = 0.0;
            for sx in [-1.0, 1.0] {
                for sy in [-1.0, 1.0] {
                    for sz in [-1.0, 1.0] {
                        let c = pose * Point3::new(sx * h.x, sy * h.y, sz * h.z);
                        best = best.max((c - o).norm());
                    }
                }
            }
            best
        }
        Primitive::Cylinder {
            radius_m,
            half_length_m,
        } => {
            let axis = pose * Vector3::z();
            let mut best: f64 = 0.0;
            for s in [-1.0, 1.0] {
                let c = pose * Point3::new(0.0, 0.0, s * half_length_m);
                let d = c - o;
                let along = d.dot(&axis);
                let perp = (d - axis * along).norm();
                best = best.max((along * along + (perp + radius_m).powi(2)).sqrt());
            }
            best
        }
        Primitive::Sphere { radius_m } => (pose * Point3::origin() - o).norm() + radius_m,
    }
}

impl CollisionScene {
    /// Builds the scene for a model version.
    pub fn new(
        arm: &ArmModel,
        end_effector: &EndEffector,
        environment: &Environment,
        model: &TubesheetModel,
    ) -> Self {
        let links = arm.links();
        let tip_index = links.len() - 1;
        let mut bodies = Vec::new();
        // The base link is bolted in place: it is not checked against its own mounting.
        for (i, link) in links.iter().enumerate().skip(1) {
            for shape in &link.collision {
                bodies.push(MovingBody {
                    name: link.name.clone(),
                    link_index: i,
                    link_from_shape: shape.link_from_shape,
                    primitive: shape.primitive,
                    against_face: true,
                });
            }
        }
        let ee = end_effector;
        let half_t = ee.plate_thickness_m / 2.0;
        bodies.push(MovingBody {
            name: "plate".into(),
            link_index: tip_index,
            link_from_shape: ee.flange_from_plate * Isometry3::translation(0.0, 0.0, -half_t),
            primitive: Primitive::Box {
                half_extents_m: Vector3::new(
                    ee.plate_size_m[0] / 2.0,
                    ee.plate_size_m[1] / 2.0,
                    half_t,
                ),
            },
            against_face: true,
        });
        // The camera body: a small box behind its lens, hanging below the plate.
        bodies.push(MovingBody {
            name: "camera".into(),
            link_index: tip_index,
            link_from_shape: ee.flange_from_camera() * Isometry3::translation(0.0, 0.0, -0.03),
            primitive: Primitive::Box {
                half_extents_m: Vector3::new(0.02, 0.02, 0.03),
            },
            against_face: true,
        });
        let peg_len = ee.peg.length_m;
        let mut pegs = Vec::new();
        for (k, p) in ee.pegs.iter().enumerate() {
            let flange_from_peg = ee.flange_from_plate * Isometry3::translation(p.x, p.y, 0.0);
            // Against everything but the face, a peg is its full-diameter cylinder.
            bodies.push(MovingBody {
                name: format!("peg {}", k + 1),
                link_index: tip_index,
                link_from_shape: flange_from_peg * Isometry3::translation(0.0, 0.0, peg_len / 2.0),
                primitive: Primitive::Cylinder {
                    radius_m: ee.peg.max_radius_m,
                    half_length_m: peg_len / 2.0,
                },
                against_face: false,
            });
            pegs.push(PegBody {
                name: format!("peg {}", k + 1),
                flange_from_peg,
            });
        }

        let base_from_tubesheet = model.base_from_tubesheet();
        let mut fixed = Vec::new();
        // The face: solid where tubesheet z > 0, outward normal −z.
        fixed.push(FixedBody {
            name: "tubesheet face".into(),
            pose: to_pose(&base_from_tubesheet),
            shape: Arc::new(HalfSpace::new(Vec3::new(0.0, 0.0, -1.0))),
        });
        if let Some((p, n)) = environment.divider {
            // Solid behind the wall: outward normal is the wall's normal (towards the arm).
            let rot = nalgebra::UnitQuaternion::rotation_between(&Vector3::z(), &n).unwrap_or_else(
                || {
                    nalgebra::UnitQuaternion::from_axis_angle(
                        &Vector3::x_axis(),
                        std::f64::consts::PI,
                    )
                },
            );
            fixed.push(FixedBody {
                name: "divider".into(),
                pose: to_pose(&Isometry3::from_parts(p.coords.into(), rot)),
                shape: Arc::new(HalfSpace::new(Vec3::new(0.0, 0.0, 1.0))),
            });
        }
        for o in &environment.obstacles {
            let h = o.half_extents_m;
            fixed.push(FixedBody {
                name: o.name.clone(),
                pose: to_pose(&o.base_from_box),
                shape: Arc::new(Cuboid::new(Vec3::new(h.x, h.y, h.z))),
            });
        }

        // Motion bound per joint: distance between consecutive link origins is fixed by the
        // URDF (joint rotations happen at the child's origin), so the farthest any geometry
        // can be from joint i's axis is bounded by the chain lengths beyond it plus the
        // geometry's own extent.
        let zero = arm.link_poses(&[0.0; 6]);
        let mut extent = vec![0.0f64; links.len()];
        for b in &bodies {
            let r = b.link_from_shape.translation.vector.norm() + bounding_radius(&b.primitive);
            extent[b.link_index] = extent[b.link_index].max(r);
        }
        let joint_link = arm.joint_child_links();
        let mut reach_per_joint_m = [0.0; 6];
        for (j, reach) in reach_per_joint_m.iter_mut().enumerate() {
            let first = joint_link[j];
            let mut chain = 0.0;
            let mut best: f64 = extent[first];
            for k in first + 1..links.len() {
                chain += (zero[k].translation.vector - zero[k - 1].translation.vector).norm();
                best = best.max(chain + extent[k]);
            }
            *reach = best;
        }

        CollisionScene {
            arm: arm.clone(),
            bodies,
            fixed,
            bowl: environment.bowl,
            pegs,
            peg_profile: ee.peg,
            model: model.clone(),
            base_from_tubesheet,
            tubesheet_from_base: base_from_tubesheet.inverse(),
            reach_per_joint_m,
        }
    }

    /// How far any point of the arm can move per radian of each joint, m/rad.
    pub fn reach_per_joint_m(&self) -> [f64; 6] {
        self.reach_per_joint_m
    }

    /// The clearance (a lower bound of the distance) at `q`, or the first contact.
    pub fn check_configuration(
        &self,
        q: &Joints,
    ) -> Result<Result<Clearance, Collision>, CollisionError> {
        let poses = self.arm.link_poses(q);
        let mut best = Clearance {
            distance_m: f64::INFINITY,
            link: String::new(),
            obstacle: String::new(),
        };
        let mut consider = |d: f64, link: &str, obstacle: &str| {
            if d < best.distance_m {
                best = Clearance {
                    distance_m: d,
                    link: link.to_string(),
                    obstacle: obstacle.to_string(),
                };
            }
        };
        for b in &self.bodies {
            let base_from_shape = poses[b.link_index] * b.link_from_shape;
            if let Some((c, r)) = self.bowl {
                let far = farthest_from(&c, &base_from_shape, &b.primitive);
                if far >= r {
                    let dir = (base_from_shape * Point3::origin() - c)
                        .try_normalize(1e-12)
                        .unwrap_or(Vector3::z());
                    return Ok(Err(Collision {
                        link: b.name.clone(),
                        obstacle: "bowl".into(),
                        depth_m: far - r,
                        point_in_base: (c + dir * r).coords.into(),
                    }));
                }
                consider(r - far, &b.name, "bowl");
            }
            let shape = parry_shape(&b.primitive);
            let pose = to_pose(&(base_from_shape * parry_from_urdf(&b.primitive)));
            for f in &self.fixed {
                if !b.against_face && f.name == "tubesheet face" {
                    continue;
                }
                let d =
                    parry3d_f64::query::distance(&pose, shape.as_ref(), &f.pose, f.shape.as_ref())
                        .map_err(|_| CollisionError::Unsupported {
                            a: b.name.clone(),
                            b: f.name.clone(),
                        })?
                        .distance;
                if d <= 0.0 {
                    let contact = parry3d_f64::query::contact(
                        &pose,
                        shape.as_ref(),
                        &f.pose,
                        f.shape.as_ref(),
                        0.0,
                    )
                    .ok()
                    .flatten();
                    let (depth, point) = match contact {
                        Some(c) => ((-c.dist).max(0.0), to_point(c.point1)),
                        None => (0.0, base_from_shape * Point3::origin()),
                    };
                    return Ok(Err(Collision {
                        link: b.name.clone(),
                        obstacle: f.name.clone(),
                        depth_m: depth,
                        point_in_base: point.coords.into(),
                    }));
                }
                consider(d, &b.name, &f.name);
            }
        }
        let tip = poses[poses.len() - 1];
        for peg in &self.pegs {
            match self.peg_against_face(&(tip * peg.flange_from_peg)) {
                PegFace::Collision {
                    obstacle,
                    depth_m,
                    point_in_tubesheet,
                } => {
                    return Ok(Err(Collision {
                        link: peg.name.clone(),
                        obstacle,
                        depth_m,
                        point_in_base: (self.base_from_tubesheet * point_in_tubesheet)
                            .coords
                            .into(),
                    }));
                }
                PegFace::Clear {
                    lower_bound_m,
                    obstacle,
                } => consider(lower_bound_m, &peg.name, &obstacle),
            }
        }
        Ok(Ok(best))
    }

    /// The analytic peg-vs-face-with-holes test (module docs).
    fn peg_against_face(&self, base_from_peg: &Isometry3<f64>) -> PegFace {
        let ts_from_peg = self.tubesheet_from_base * base_from_peg;
        let axis = ts_from_peg * Vector3::z();
        let profile = &self.peg_profile;
        let tip = ts_from_peg * Point3::new(0.0, 0.0, profile.length_m);
        // Points along the peg, by distance s from the tip: tip − s·axis.
        let at = |s: f64| tip - axis * s;
        let cos_tilt = axis.z;
        if cos_tilt < 0.2 {
            // Not pointing at the face: only the plane matters, with the full radius.
            let lowest = [0.0, profile.length_m]
                .iter()
                .map(|&s| at(s).z + profile.max_radius_m)
                .fold(f64::NEG_INFINITY, f64::max);
            return if lowest > 0.0 {
                PegFace::Collision {
                    obstacle: "tubesheet face".into(),
                    depth_m: lowest,
                    point_in_tubesheet: at(0.0),
                }
            } else {
                PegFace::Clear {
                    lower_bound_m: -lowest,
                    obstacle: "tubesheet face".into(),
                }
            };
        }
        // The hole the peg is aimed at: nearest to where its axis crosses the face.
        let s_cross = tip.z / cos_tilt;
        let crossing = at(s_cross);
        let hole = self
            .model
            .grid
            .nearest(nalgebra::Vector2::new(crossing.x, crossing.y))
            .filter(|h| {
                self.model
                    .hole(*h)
                    .is_some_and(|e| matches!(e.status, HoleStatus::Open | HoleStatus::Unknown))
            });
        let (hole_xy, hole_r, hole_name) =
            match hole.and_then(|h| self.model.hole_center_in_tubesheet(h).map(|c| (h, c))) {
                Some((h, c)) => (
                    nalgebra::Vector2::new(c.x, c.y),
                    self.model.grid.diameter(h) / 2.0,
                    format!("rim of {h}"),
                ),
                // No open hole nearby: the face is solid there (a cylinder of radius 0).
                None => (
                    nalgebra::Vector2::new(crossing.x, crossing.y),
                    0.0,
                    "tubesheet face".to_string(),
                ),
            };
        let wall = |s: f64| {
            let p = at(s);
            let offset = (nalgebra::Vector2::new(p.x, p.y) - hole_xy).norm();
            hole_r - offset - profile.radius_at(s) / cos_tilt
        };
        let mut breaks: Vec<f64> = profile.corners().iter().map(|c| c.0).collect();
        if s_cross > 0.0 && s_cross < profile.length_m {
            breaks.push(s_cross);
        }
        breaks.sort_by(f64::total_cmp);
        // Exact contact test over the part above the face (z ≥ 0 ⇔ s ≤ s_cross).
        if tip.z > 0.0 {
            let mut worst = (f64::INFINITY, 0.0);
            for &s in breaks.iter().filter(|&&s| s <= s_cross + 1e-15) {
                let c = wall(s);
                if c < worst.0 {
                    worst = (c, s);
                }
            }
            if worst.0 < 0.0 {
                let p = at(worst.1);
                return PegFace::Collision {
                    obstacle: hole_name,
                    depth_m: -worst.0,
                    point_in_tubesheet: Point3::new(p.x, p.y, p.z.max(0.0)),
                };
            }
        }
        // Lower bound of the distance to the solid, segment by segment.
        let mut lower = f64::INFINITY;
        for w in breaks.windows(2) {
            let (sa, sb) = (w[0], w[1]);
            let z_hi = at(sa).z.max(at(sb).z);
            let c = wall(sa).min(wall(sb));
            let seg = if z_hi <= 0.0 { (-z_hi).max(c) } else { c };
            lower = lower.min(seg);
        }
        PegFace::Clear {
            lower_bound_m: lower.max(0.0),
            obstacle: hole_name,
        }
    }

    /// Checks a joint path (linear in joint space between waypoints, as the arm executes it)
    /// by conservative advancement (module docs). `times_s`, when given, times the waypoints so
    /// a contact is reported in seconds.
    pub fn check_trajectory(
        &self,
        path: &[Joints],
        times_s: Option<&[f64]>,
        tolerance_m: f64,
    ) -> Result<TrajectoryCheck, CollisionError> {
        if path.is_empty() {
            return Err(CollisionError::EmptyPath);
        }
        if !(tolerance_m.is_finite() && tolerance_m > 0.0) {
            return Err(CollisionError::Tolerance { value: tolerance_m });
        }
        for (index, q) in path.iter().enumerate() {
            if !q.iter().all(|v| v.is_finite()) {
                return Err(CollisionError::NonFinite { index });
            }
        }
        if let Some(t) = times_s {
            if t.len() != path.len() {
                return Err(CollisionError::TimesLength {
                    got: t.len(),
                    expected: path.len(),
                });
            }
            if let Some(index) = (1..t.len()).find(|&i| t[i] < t[i - 1] || !t[i].is_finite()) {
                return Err(CollisionError::TimesDecrease { index });
            }
        }
        let time_at = |segment: usize, frac: f64| match times_s {
            Some(t) if segment + 1 < t.len() => t[segment] + frac * (t[segment + 1] - t[segment]),
            Some(t) => t[segment],
            None => segment as f64 + frac,
        };
        let mut checked = 0usize;
        let mut min = Clearance {
            distance_m: f64::INFINITY,
            link: String::new(),
            obstacle: String::new(),
        };
        // Checks one configuration: its clearance, or the verdict if it is in contact.
        let mut visit = |q: &Joints,
                         segment: usize,
                         frac: f64|
         -> Result<Result<f64, TrajectoryCheck>, CollisionError> {
            checked += 1;
            match self.check_configuration(q)? {
                Ok(c) => {
                    let d = c.distance_m;
                    if d < min.distance_m {
                        min = c;
                    }
                    Ok(Ok(d))
                }
                Err(collision) => Ok(Err(TrajectoryCheck::Collision {
                    collision,
                    t: time_at(segment, frac),
                    joints: *q,
                    configurations_checked: checked,
                })),
            }
        };
        const MAX_STEPS: usize = 200_000;
        let mut d = match visit(&path[0], 0, 0.0)? {
            Ok(d) => d,
            Err(hit) => return Ok(hit),
        };
        for (segment, w) in path.windows(2).enumerate() {
            let (a, b) = (w[0], w[1]);
            let rate: f64 = (0..6)
                .map(|i| self.reach_per_joint_m[i] * (b[i] - a[i]).abs())
                .sum();
            if rate == 0.0 {
                continue;
            }
            let mut s = 0.0;
            let mut steps = 0;
            while s < 1.0 {
                s = (s + (d.max(0.0) + tolerance_m) / rate).min(1.0);
                d = match visit(&lerp(&a, &b, s), segment, s)? {
                    Ok(d) => d,
                    Err(hit) => return Ok(hit),
                };
                steps += 1;
                if steps > MAX_STEPS {
                    return Err(CollisionError::TooManySteps { segment, steps });
                }
            }
        }
        let checked_total = checked;
        Ok(TrajectoryCheck::Free {
            min_clearance_m: min.distance_m,
            closest_link: min.link,
            closest_obstacle: min.obstacle,
            configurations_checked: checked_total,
        })
    }
}

enum PegFace {
    Clear {
        lower_bound_m: f64,
        obstacle: String,
    },
    Collision {
        obstacle: String,
        depth_m: f64,
        point_in_tubesheet: Point3<f64>,
    },
}

fn lerp(a: &Joints, b: &Joints, s: f64) -> Joints {
    let mut q = [0.0; 6];
    for i in 0..6 {
        q[i] = a[i] + s * (b[i] - a[i]);
    }
    q
}
