//! Joint trajectories: a joint path (waypoints, joint space, linear between them — exactly the
//! path the collision checker certifies) timed with per-joint speed and acceleration limits.
//!
//! Each segment starts and ends at rest and is a synchronised trapezoid: the slowest joint sets
//! the segment's duration, every joint follows the same normalised profile `s(t)`, so the arm
//! stays on the straight joint-space segment. Units: radians, seconds.

use serde::Serialize;

use crate::engine::kinematics::Joints;

/// Why a path could not be timed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TrajectoryError {
    #[error("the path has no waypoints")]
    Empty,
    #[error("waypoint {index}, joint {joint}: value {value} is not finite")]
    NonFinite {
        index: usize,
        joint: usize,
        value: f64,
    },
    #[error("joint {joint}: {which} limit {value} must be positive and finite")]
    Limit {
        joint: usize,
        which: &'static str,
        value: f64,
    },
    /// Parts that no timing could have produced ([`TimedTrajectory::from_parts`]).
    #[error("segment {segment}: {problem}")]
    Parts {
        segment: usize,
        problem: &'static str,
    },
}

/// A timed joint trajectory.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TimedTrajectory {
    pub waypoints: Vec<Joints>,
    /// Arrival time at each waypoint, s (the first is 0).
    pub times_s: Vec<f64>,
    /// Per-segment acceleration phase duration, s.
    accel_s: Vec<f64>,
}

/// Normalised trapezoid: distance 1 in time `total`, accelerating for `ta` at each end.
fn profile(t: f64, total: f64, ta: f64) -> f64 {
    if total <= 0.0 {
        return 1.0;
    }
    let t = t.clamp(0.0, total);
    // Peak normalised speed v with v·(total − ta) = 1.
    let v = 1.0 / (total - ta);
    let a = v / ta;
    if t < ta {
        0.5 * a * t * t
    } else if t <= total - ta {
        0.5 * a * ta * ta + v * (t - ta)
    } else {
        let r = total - t;
        1.0 - 0.5 * a * r * r
    }
}

/// Every joint value of `path` is finite.
fn finite(path: &[Joints]) -> Result<(), TrajectoryError> {
    for (index, q) in path.iter().enumerate() {
        for (joint, &value) in q.iter().enumerate() {
            if !value.is_finite() {
                return Err(TrajectoryError::NonFinite {
                    index,
                    joint,
                    value,
                });
            }
        }
    }
    Ok(())
}

impl TimedTrajectory {
    /// Times a path with the given limits (rad/s, rad/s²).
    pub fn new(
        path: &[Joints],
        max_speed: &Joints,
        max_accel: &Joints,
    ) -> Result<Self, TrajectoryError> {
        if path.is_empty() {
            return Err(TrajectoryError::Empty);
        }
        finite(path)?;
        for j in 0..6 {
            for (which, value) in [("speed", max_speed[j]), ("acceleration", max_accel[j])] {
                if !(value.is_finite() && value > 0.0) {
                    return Err(TrajectoryError::Limit {
                        joint: j,
                        which,
                        value,
                    });
                }
            }
        }
        let mut times_s = vec![0.0];
        let mut accel_s = Vec::new();
        for w in path.windows(2) {
            let (mut total, mut ta): (f64, f64) = (0.0, 0.0);
            for j in 0..6 {
                let d = (w[1][j] - w[0][j]).abs();
                if d == 0.0 {
                    continue;
                }
                let (v, a) = (max_speed[j], max_accel[j]);
                // Triangle if the joint cannot reach full speed, else trapezoid.
                let (tj, taj) = if d <= v * v / a {
                    let ta = (d / a).sqrt();
                    (2.0 * ta, ta)
                } else {
                    (d / v + v / a, v / a)
                };
                if tj > total {
                    total = tj;
                    ta = taj;
                }
            }
            times_s.push(times_s.last().copied().unwrap_or(0.0) + total);
            accel_s.push(ta.min(total / 2.0));
        }
        Ok(TimedTrajectory {
            waypoints: path.to_vec(),
            times_s,
            accel_s,
        })
    }

    /// A trajectory from its parts, as another party holds them (a controller that received it
    /// over the wire): one waypoint more than segments, arrival times from 0 that never
    /// decrease, and each segment's acceleration phase within `(0, duration / 2]` (to 1e-9
    /// relative; any for a segment that does not move), everything finite. Sampling it gives what the sender's
    /// trajectory gives.
    pub fn from_parts(
        waypoints: Vec<Joints>,
        times_s: Vec<f64>,
        accel_s: Vec<f64>,
    ) -> Result<TimedTrajectory, TrajectoryError> {
        if waypoints.is_empty() {
            return Err(TrajectoryError::Empty);
        }
        finite(&waypoints)?;
        let bad = |segment, problem| Err(TrajectoryError::Parts { segment, problem });
        if times_s.len() != waypoints.len() || accel_s.len() + 1 != waypoints.len() {
            return bad(
                0,
                "one arrival time per waypoint and one acceleration phase per segment",
            );
        }
        if times_s[0] != 0.0 {
            return bad(0, "the first arrival time must be 0");
        }
        for (segment, &ta) in accel_s.iter().enumerate() {
            let total = times_s[segment + 1] - times_s[segment];
            if !(total.is_finite() && ta.is_finite()) || total < 0.0 {
                return bad(segment, "arrival times must be finite and never decrease");
            }
            let still = waypoints[segment] == waypoints[segment + 1];
            if total == 0.0 && !still {
                return bad(segment, "a segment that moves needs time");
            }
            // Half the segment, with room for the rounding of times summed from durations.
            if total > 0.0 && !(ta > 0.0 && ta <= total / 2.0 * (1.0 + 1e-9)) {
                return bad(
                    segment,
                    "the acceleration phase must be positive and at most half the segment",
                );
            }
        }
        Ok(TimedTrajectory {
            waypoints,
            times_s,
            accel_s,
        })
    }

    /// Each segment's acceleration phase, s (one per segment).
    pub fn accel_s(&self) -> &[f64] {
        &self.accel_s
    }

    /// Total duration, s.
    pub fn duration_s(&self) -> f64 {
        self.times_s.last().copied().unwrap_or(0.0)
    }

    /// Joints at time `t` (clamped to the trajectory).
    pub fn sample(&self, t: f64) -> Joints {
        let n = self.waypoints.len();
        if n == 1 || t <= 0.0 {
            return self.waypoints[0];
        }
        if t >= self.duration_s() {
            return self.waypoints[n - 1];
        }
        let seg = self
            .times_s
            .partition_point(|&ts| ts <= t)
            .saturating_sub(1)
            .min(n - 2);
        let total = self.times_s[seg + 1] - self.times_s[seg];
        let s = profile(t - self.times_s[seg], total, self.accel_s[seg]);
        let (a, b) = (self.waypoints[seg], self.waypoints[seg + 1]);
        let mut q = [0.0; 6];
        for j in 0..6 {
            q[j] = a[j] + s * (b[j] - a[j]);
        }
        q
    }

    /// The fraction of the path (segment index + fraction along it) reached at time `t`, for
    /// reporting a collision time in seconds from a path position.
    pub fn time_of(&self, segment: usize, fraction: f64) -> f64 {
        let n = self.times_s.len();
        if segment + 1 >= n {
            return self.duration_s();
        }
        let (t0, t1) = (self.times_s[segment], self.times_s[segment + 1]);
        // Invert the profile by bisection (monotone).
        let (mut lo, mut hi) = (0.0, t1 - t0);
        for _ in 0..60 {
            let mid = 0.5 * (lo + hi);
            if profile(mid, t1 - t0, self.accel_s[segment]) < fraction {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        t0 + 0.5 * (lo + hi)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_trajectory_rebuilt_from_its_parts_is_the_same() {
        let path = [
            [0.0; 6],
            [1.0, -0.5, 0.2, 0.0, 0.0, 3.0],
            [1.0, -0.5, 0.2, 0.0, 0.0, 3.0],
            [0.01, 0.0, 0.0, 0.0, 0.0, 3.0],
        ];
        let v = [1.0, 1.0, 1.0, 2.0, 2.0, 2.0];
        let a = [2.0, 2.0, 2.0, 4.0, 4.0, 4.0];
        let tr = TimedTrajectory::new(&path, &v, &a).unwrap();
        let back = TimedTrajectory::from_parts(
            tr.waypoints.clone(),
            tr.times_s.clone(),
            tr.accel_s().to_vec(),
        )
        .unwrap();
        assert_eq!(back, tr);
        let parts = |times: Vec<f64>, accel: Vec<f64>| {
            TimedTrajectory::from_parts(path.to_vec(), times, accel)
        };
        let (times, accel) = (tr.times_s.clone(), tr.accel_s().to_vec());
        assert!(
            parts(times[1..].to_vec(), accel.clone()).is_err(),
            "lengths"
        );
        let mut late = times.clone();
        late[0] = 0.5;
        assert!(parts(late, accel.clone()).is_err(), "first time");
        let mut backwards = times.clone();
        backwards[2] = backwards[1] - 0.1;
        assert!(parts(backwards, accel.clone()).is_err(), "decreasing");
        let mut flat = accel.clone();
        flat[0] = 0.0;
        assert!(parts(times.clone(), flat).is_err(), "no acceleration phase");
        let mut long = accel.clone();
        long[0] = times[1];
        assert!(parts(times.clone(), long).is_err(), "phase over half");
        let mut instant = times.clone();
        instant[1] = 0.0;
        assert!(parts(instant, accel.clone()).is_err(), "a move in no time");
        let mut nan = accel;
        nan[2] = f64::NAN;
        assert!(parts(times, nan).is_err(), "not finite");
    }

    #[test]
    fn respects_limits_and_endpoints() {
        let path = [
            [0.0; 6],
            [1.0, -0.5, 0.2, 0.0, 0.0, 3.0],
            [1.0, 0.0, 0.0, 0.0, 0.0, 3.0],
        ];
        let v = [1.0, 1.0, 1.0, 2.0, 2.0, 2.0];
        let a = [2.0, 2.0, 2.0, 4.0, 4.0, 4.0];
        let tr = TimedTrajectory::new(&path, &v, &a).unwrap();
        assert_eq!(tr.sample(0.0), path[0]);
        assert_eq!(tr.sample(tr.duration_s() + 1.0), path[2]);
        assert_eq!(tr.sample(tr.times_s[1]), path[1]);
        // Finite-difference speeds and accelerations stay within limits (small slack for the
        // difference quotient).
        let dt = 1e-3;
        let n = (tr.duration_s() / dt) as usize;
        let mut prev_v = [0.0; 6];
        for k in 1..n {
            let q0 = tr.sample((k - 1) as f64 * dt);
            let q1 = tr.sample(k as f64 * dt);
            for j in 0..6 {
                let vel = (q1[j] - q0[j]) / dt;
                assert!(vel.abs() <= v[j] * 1.001, "joint {j} speed {vel}");
                let acc = (vel - prev_v[j]) / dt;
                assert!(
                    k < 2 || acc.abs() <= a[j] * 1.01 + 1e-6,
                    "joint {j} accel {acc} at {k}"
                );
                prev_v[j] = vel;
            }
        }
        // Joint 5 (3 rad at 2 rad/s, 4 rad/s²) sets the first segment: 3/2 + 2/4 = 2 s.
        assert!((tr.times_s[1] - 2.0).abs() < 1e-12);
    }

    #[test]
    fn stays_on_the_joint_space_segment() {
        let path = [[0.0; 6], [1.0, 2.0, 0.0, 0.0, 0.0, 0.0]];
        let tr = TimedTrajectory::new(&path, &[1.0; 6], &[1.0; 6]).unwrap();
        for k in 0..50 {
            let q = tr.sample(tr.duration_s() * k as f64 / 49.0);
            assert!((q[1] - 2.0 * q[0]).abs() < 1e-12);
        }
        let t = tr.time_of(0, 0.5);
        assert!((tr.sample(t)[0] - 0.5).abs() < 1e-9);
    }

    #[test]
    fn bad_input_is_refused() {
        assert_eq!(
            TimedTrajectory::new(&[], &[1.0; 6], &[1.0; 6]),
            Err(TrajectoryError::Empty)
        );
        let mut q = [0.0; 6];
        q[3] = f64::NAN;
        assert!(matches!(
            TimedTrajectory::new(&[q], &[1.0; 6], &[1.0; 6]),
            Err(TrajectoryError::NonFinite {
                index: 0,
                joint: 3,
                ..
            })
        ));
        let mut v = [1.0; 6];
        v[2] = 0.0;
        assert!(matches!(
            TimedTrajectory::new(&[[0.0; 6]], &v, &[1.0; 6]),
            Err(TrajectoryError::Limit { joint: 2, .. })
        ));
    }
}

/// Why a straight-line motion could not be turned into joints.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum StraightLineError {
    #[error("step must be positive and finite (got {value} m)")]
    Step { value: f64 },
    #[error("the arm cannot reach the line at {fraction:.3} of the way")]
    Unreachable { fraction: f64 },
    #[error("inverse kinematics failed: {0}")]
    Kinematics(String),
}

/// Joint waypoints for a straight line of the flange from `from` to `to` (positions
/// interpolated linearly, orientations by slerp), no two consecutive waypoints more than
/// `max_step_m` apart, each solved by inverse kinematics nearest the previous one. Between
/// waypoints the arm moves linearly in joint space, which strays from the straight line by far
/// less than a step's length; insertions use steps of a millimetre or two.
pub fn straight_line_joints(
    arm: &crate::engine::kinematics::ArmModel,
    from: &nalgebra::Isometry3<f64>,
    to: &nalgebra::Isometry3<f64>,
    q_start: &Joints,
    max_step_m: f64,
) -> Result<Vec<Joints>, StraightLineError> {
    if !(max_step_m.is_finite() && max_step_m > 0.0) {
        return Err(StraightLineError::Step { value: max_step_m });
    }
    let length = (to.translation.vector - from.translation.vector).norm();
    let angle = from.rotation.angle_to(&to.rotation);
    // An angular step moves points a plate's width away about 0.2 m per radian.
    let n = ((length / max_step_m).max(angle * 0.2 / max_step_m))
        .ceil()
        .max(1.0) as usize;
    let mut out = Vec::with_capacity(n + 1);
    let mut q = *q_start;
    for k in 0..=n {
        let f = k as f64 / n as f64;
        let pose = from.lerp_slerp(to, f);
        q = arm
            .inverse_nearest(&pose, &q)
            .map_err(|e| StraightLineError::Kinematics(e.to_string()))?
            .ok_or(StraightLineError::Unreachable { fraction: f })?;
        out.push(q);
    }
    Ok(out)
}
