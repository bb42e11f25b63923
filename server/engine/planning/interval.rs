//! Closed real intervals and the exact ranges of the trigonometric terms the planner's cell
//! tests need (the "SUP-INF" bounds of the source report's section 7.2, after Bledsoe's
//! SUP-INF procedure as used by Brooks & Lozano-Pérez, IJCAI 1983, for C-space cells).
//!
//! Units are whatever the caller uses (metres and radians in this module's callers). Every
//! function returns an interval that *contains* the true range; `cos_range` / `sin_range` and
//! `harmonic_range` are exact up to floating-point rounding, which callers absorb with the
//! small slack [`SLACK_M`].

use std::f64::consts::{PI, TAU};

/// Slack (metres) added to every "definitely" comparison so that a rounding error of a few
/// ulps in a bound can never turn a touching configuration into an admitted one.
pub const SLACK_M: f64 = 1e-12;

/// A closed interval `[lo, hi]` with `lo <= hi` (a point when `lo == hi`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Interval {
    /// Lower end.
    pub lo: f64,
    /// Upper end.
    pub hi: f64,
}

impl Interval {
    /// The interval `[lo, hi]`; the ends are swapped if given in the wrong order.
    pub fn new(lo: f64, hi: f64) -> Self {
        if lo <= hi {
            Self { lo, hi }
        } else {
            Self { lo: hi, hi: lo }
        }
    }

    /// The point interval `[v, v]`.
    pub fn point(v: f64) -> Self {
        Self { lo: v, hi: v }
    }

    /// `[c - h, c + h]` for a half-width `h >= 0`.
    pub fn centred(c: f64, h: f64) -> Self {
        Self {
            lo: c - h,
            hi: c + h,
        }
    }

    /// Midpoint.
    pub fn mid(self) -> f64 {
        0.5 * (self.lo + self.hi)
    }

    /// Width `hi - lo`.
    pub fn width(self) -> f64 {
        self.hi - self.lo
    }

    /// Half the width.
    pub fn half_width(self) -> f64 {
        0.5 * (self.hi - self.lo)
    }

    /// Interval sum.
    pub fn plus(self, o: Interval) -> Interval {
        Interval {
            lo: self.lo + o.lo,
            hi: self.hi + o.hi,
        }
    }

    /// Interval plus a constant.
    pub fn shift(self, c: f64) -> Interval {
        Interval {
            lo: self.lo + c,
            hi: self.hi + c,
        }
    }

    /// Interval times a constant (either sign).
    pub fn scale(self, k: f64) -> Interval {
        Interval::new(self.lo * k, self.hi * k)
    }

    /// Largest absolute value in the interval.
    pub fn abs_max(self) -> f64 {
        self.lo.abs().max(self.hi.abs())
    }

    /// True when every value is strictly above `v` (by more than `SLACK_M` (1e-12)).
    pub fn is_above(self, v: f64) -> bool {
        self.lo > v + SLACK_M
    }

    /// True when every value is strictly below `v` (by more than `SLACK_M` (1e-12)).
    pub fn is_below(self, v: f64) -> bool {
        self.hi < v - SLACK_M
    }

    /// True when all values share one strict sign (none within `SLACK_M` (1e-12) of zero).
    pub fn has_strict_sign(self) -> bool {
        self.is_above(0.0) || self.is_below(0.0)
    }

    /// True when `self` and `o` are both strictly positive or both strictly negative.
    pub fn same_strict_sign(self, o: Interval) -> bool {
        (self.is_above(0.0) && o.is_above(0.0)) || (self.is_below(0.0) && o.is_below(0.0))
    }
}

/// Exact range of `cos u` for `u` in `[lo, hi]`.
pub fn cos_range(u: Interval) -> Interval {
    if u.width() >= TAU {
        return Interval::new(-1.0, 1.0);
    }
    let (a, b) = (u.lo.cos(), u.hi.cos());
    let mut lo = a.min(b);
    let mut hi = a.max(b);
    // A maximum at 2kπ inside the interval.
    let k_max = (u.lo / TAU).ceil();
    if k_max * TAU <= u.hi {
        hi = 1.0;
    }
    // A minimum at π + 2kπ inside the interval.
    let k_min = ((u.lo - PI) / TAU).ceil();
    if PI + k_min * TAU <= u.hi {
        lo = -1.0;
    }
    Interval { lo, hi }
}

/// Exact range of `sin u` for `u` in `[lo, hi]` (as `cos(u - π/2)`).
pub fn sin_range(u: Interval) -> Interval {
    cos_range(u.shift(-PI / 2.0))
}

/// Exact range of `a·cos θ + b·sin θ` for `θ` in the interval, written as
/// `ρ·cos(θ − φ)` with `ρ = hypot(a, b)`, `φ = atan2(b, a)`. Zero coefficients give `[0, 0]`.
pub fn harmonic_range(a: f64, b: f64, theta: Interval) -> Interval {
    let rho = a.hypot(b);
    if rho == 0.0 {
        return Interval::point(0.0);
    }
    let phi = b.atan2(a);
    cos_range(theta.shift(-phi)).scale(rho)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// Dense sampling never leaves the computed range, and the range is tight (exact ends
    /// reached by sampling within 1e-6 for 20 001 samples over at most 2π).
    #[test]
    fn harmonic_range_matches_dense_sampling() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        for _ in 0..300 {
            let a: f64 = rng.random_range(-2.0..2.0);
            let b: f64 = rng.random_range(-2.0..2.0);
            let lo: f64 = rng.random_range(-10.0..10.0);
            let w: f64 = rng.random_range(0.0..7.0);
            let r = harmonic_range(a, b, Interval::new(lo, lo + w));
            let (mut smin, mut smax) = (f64::INFINITY, f64::NEG_INFINITY);
            let n = 20_000;
            for s in 0..=n {
                let t = lo + w * s as f64 / n as f64;
                let v = a * t.cos() + b * t.sin();
                assert!(v >= r.lo - 1e-12 && v <= r.hi + 1e-12, "{v} outside {r:?}");
                smin = smin.min(v);
                smax = smax.max(v);
            }
            assert!(
                (smin - r.lo).abs() < 1e-6 && (smax - r.hi).abs() < 1e-6,
                "{r:?} vs [{smin},{smax}]"
            );
        }
    }

    #[test]
    fn sin_range_hits_extremes() {
        let r = sin_range(Interval::new(0.0, PI));
        approx::assert_abs_diff_eq!(r.hi, 1.0, epsilon = 1e-15);
        approx::assert_abs_diff_eq!(r.lo, 0.0, epsilon = 1e-15);
    }
}
