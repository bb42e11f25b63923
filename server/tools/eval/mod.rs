//! Evaluation: harnesses that judge the engine against a truth it never sees, and
//! benchmarks. Truth-judged: [`trial`] (full calibrate + autodock runs on the simulator's true
//! worlds), [`range_sim`] (the range-sensing phase on the simulator), [`vision_sim`] (hole
//! detection on simulator images); on a seeded synthetic truth: [`calibration`] (Tsai on
//! synthetic two-plane targets), [`range_toy`] (the range filter on a toy world),
//! [`vision_synth`] (the detector's own synthetic views). Timing benchmarks: [`plan`],
//! [`render`], [`vision_synth`]'s single-image figure, [`load`] (the server under REST load).
//!
//! Every harness is seeded: same seed, same figures, except the fields named as timings
//! (`*_ms*`, wall-clock). Each returns a typed [`super::Report`] or a typed error.

pub mod calibration;
pub mod driven;
pub mod load;
pub mod plan;
pub mod range_sim;
pub mod range_toy;
pub mod render;
pub mod trial;
pub mod vision_sim;
pub mod vision_synth;

/// Arguments a harness refuses before it starts.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ArgumentError {
    /// A count of runs, trials or images was zero.
    #[error("{name} must be at least 1, got 0")]
    Zero { name: &'static str },
    /// The true face's bow must be a number of degrees within 0–10.
    #[error("bow_deg must be within 0–10°, got {0}")]
    BowDeg(f64),
}

/// Refuses a zero `count` (named `name` in the message) and a bow outside 0–10°.
pub(crate) fn check_count_and_bow(
    name: &'static str,
    count: usize,
    bow_deg: Option<f64>,
) -> Result<(), ArgumentError> {
    if count == 0 {
        return Err(ArgumentError::Zero { name });
    }
    match bow_deg {
        Some(b) if !(b.is_finite() && (0.0..=10.0).contains(&b)) => Err(ArgumentError::BowDeg(b)),
        _ => Ok(()),
    }
}
