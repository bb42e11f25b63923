//! Nearest-neighbour matching of found holes to the holes the model predicts in view (the
//! report's section 6.2: "A nearest neighbor algorithm matches the holes found in the image
//! to the hole locations predicted by the model").
//!
//! Works in any one 2-D frame and unit shared by both lists — normally the tubesheet plane in
//! metres (`_m` names), or pixels for image mode. A match needs its prediction within the
//! gate (at most half a pitch, so a hole cannot be claimed by its neighbour's prediction),
//! an unambiguous nearest prediction (the second nearest inside the gate must be farther by
//! at least `ambiguity_margin · gate`), and no other found hole claiming the same prediction.
//! Refused holes are listed with the reason; nothing is guessed.

use nalgebra::{Point2, Vector2};

use super::VisionError;

/// A hole the model predicts in view.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PredictedHole {
    /// Grid row.
    pub row: i32,
    /// Grid column.
    pub col: i32,
    /// Predicted centre (same frame and unit as the found holes).
    pub centre: Point2<f64>,
}

/// Matching parameters (same unit as the centres).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct MatchParams {
    /// Largest distance from a found hole to its prediction; at most `pitch / 2`.
    pub gate: f64,
    /// Hole pitch of the grid.
    pub pitch: f64,
    /// Fraction of the gate by which the second-nearest prediction inside the gate must be
    /// farther than the nearest (default 0.25).
    pub ambiguity_margin: f64,
}

impl MatchParams {
    /// Gate of half a pitch, ambiguity margin 0.25.
    pub fn for_pitch(pitch: f64) -> Self {
        Self {
            gate: 0.5 * pitch,
            pitch,
            ambiguity_margin: 0.25,
        }
    }
}

/// One accepted match.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HoleMatch {
    /// Index of the found hole in the input list.
    pub found_index: usize,
    /// Grid row of the prediction.
    pub row: i32,
    /// Grid column of the prediction.
    pub col: i32,
    /// Predicted centre.
    pub predicted: Point2<f64>,
    /// Found centre.
    pub found: Point2<f64>,
    /// Found − predicted.
    pub residual: Vector2<f64>,
}

/// Why a found hole was not matched.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub enum Refusal {
    /// No prediction within the gate.
    NoPrediction {
        /// Index of the found hole.
        found_index: usize,
        /// Distance to the nearest prediction (infinite when there is none).
        nearest: f64,
    },
    /// Two predictions within the gate at similar distances.
    Ambiguous {
        /// Index of the found hole.
        found_index: usize,
        /// Distance to the nearest prediction.
        nearest: f64,
        /// Distance to the second nearest prediction.
        second: f64,
    },
    /// Another found hole claims the same prediction.
    Duplicate {
        /// Index of the found hole.
        found_index: usize,
        /// Grid row of the contested prediction.
        row: i32,
        /// Grid column of the contested prediction.
        col: i32,
    },
}

/// Result of matching.
#[derive(Debug, Clone, PartialEq)]
pub struct MatchOutcome {
    /// Accepted matches, in input order of the found holes.
    pub matches: Vec<HoleMatch>,
    /// Refused found holes, in input order.
    pub refused: Vec<Refusal>,
}

/// Matches found centres to predictions. Errors on a non-finite or non-positive gate or
/// pitch, a gate above half the pitch, a margin outside [0, 1], or a non-finite centre.
pub fn match_holes(
    found: &[Point2<f64>],
    predicted: &[PredictedHole],
    params: &MatchParams,
) -> Result<MatchOutcome, VisionError> {
    if !params.pitch.is_finite() || params.pitch <= 0.0 {
        return Err(VisionError::BadParameter {
            name: "match.pitch",
            value: params.pitch,
            reason: "must be finite and positive",
        });
    }
    if !params.gate.is_finite() || params.gate <= 0.0 || params.gate > 0.5 * params.pitch {
        return Err(VisionError::BadParameter {
            name: "match.gate",
            value: params.gate,
            reason: "must be finite, positive and at most half the pitch",
        });
    }
    if !params.ambiguity_margin.is_finite() || !(0.0..=1.0).contains(&params.ambiguity_margin) {
        return Err(VisionError::BadParameter {
            name: "match.ambiguity_margin",
            value: params.ambiguity_margin,
            reason: "must be finite and in [0, 1]",
        });
    }
    for p in found {
        if !(p.x.is_finite() && p.y.is_finite()) {
            return Err(VisionError::BadParameter {
                name: "match.found centre",
                value: if p.x.is_finite() { p.y } else { p.x },
                reason: "must be finite",
            });
        }
    }
    for p in predicted {
        if !(p.centre.x.is_finite() && p.centre.y.is_finite()) {
            return Err(VisionError::BadParameter {
                name: "match.predicted centre",
                value: if p.centre.x.is_finite() {
                    p.centre.y
                } else {
                    p.centre.x
                },
                reason: "must be finite",
            });
        }
    }
    // Nearest and second nearest prediction of each found hole.
    let mut claim: Vec<Option<usize>> = vec![None; found.len()];
    let mut refused: Vec<(usize, Refusal)> = Vec::new();
    for (i, f) in found.iter().enumerate() {
        let (mut b1, mut d1, mut d2) = (None, f64::INFINITY, f64::INFINITY);
        for (j, p) in predicted.iter().enumerate() {
            let d = (p.centre - f).norm();
            if d < d1 {
                d2 = d1;
                d1 = d;
                b1 = Some(j);
            } else if d < d2 {
                d2 = d;
            }
        }
        if d1 > params.gate {
            refused.push((
                i,
                Refusal::NoPrediction {
                    found_index: i,
                    nearest: d1,
                },
            ));
        } else if d2 <= params.gate && d2 - d1 < params.ambiguity_margin * params.gate {
            refused.push((
                i,
                Refusal::Ambiguous {
                    found_index: i,
                    nearest: d1,
                    second: d2,
                },
            ));
        } else {
            claim[i] = b1;
        }
    }
    let mut matches = Vec::new();
    for (i, c) in claim.iter().enumerate() {
        let Some(j) = *c else { continue };
        let p = &predicted[j];
        if claim
            .iter()
            .enumerate()
            .any(|(k, ck)| k != i && *ck == Some(j))
        {
            refused.push((
                i,
                Refusal::Duplicate {
                    found_index: i,
                    row: p.row,
                    col: p.col,
                },
            ));
            continue;
        }
        matches.push(HoleMatch {
            found_index: i,
            row: p.row,
            col: p.col,
            predicted: p.centre,
            found: found[i],
            residual: found[i] - p.centre,
        });
    }
    refused.sort_by_key(|(i, _)| *i);
    Ok(MatchOutcome {
        matches,
        refused: refused.into_iter().map(|(_, r)| r).collect(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grid(pitch: f64) -> Vec<PredictedHole> {
        let mut v = Vec::new();
        for row in 0..3 {
            for col in 0..3 {
                v.push(PredictedHole {
                    row,
                    col,
                    centre: Point2::new(col as f64 * pitch, row as f64 * pitch),
                });
            }
        }
        v
    }

    #[test]
    fn matches_nearest_with_residual() {
        let pitch = 0.031_75;
        let found = [Point2::new(0.0011, -0.0007), Point2::new(0.0318, 0.0634)];
        let out = match_holes(&found, &grid(pitch), &MatchParams::for_pitch(pitch)).unwrap();
        assert_eq!(out.refused, vec![]);
        assert_eq!(out.matches.len(), 2);
        assert_eq!((out.matches[0].row, out.matches[0].col), (0, 0));
        assert_eq!((out.matches[1].row, out.matches[1].col), (2, 1));
        approx::assert_abs_diff_eq!(out.matches[0].residual.x, 0.0011, epsilon = 1e-15);
        approx::assert_abs_diff_eq!(
            out.matches[1].residual.y,
            0.0634 - 2.0 * pitch,
            epsilon = 1e-15
        );
    }

    #[test]
    fn refuses_far_ambiguous_and_duplicate() {
        let pitch = 0.031_75;
        let mut preds = grid(pitch);
        // A second prediction 6 mm from (0,0): a hole between them is ambiguous.
        preds.push(PredictedHole {
            row: 9,
            col: 9,
            centre: Point2::new(0.006, 0.0),
        });
        let found = [
            Point2::new(0.0031, 0.0),     // 3.1 vs 2.9 mm: ambiguous
            Point2::new(0.0159, 0.0159),  // beyond the gate of every prediction
            Point2::new(0.0635, 0.0010),  // (0,2) claimed twice
            Point2::new(0.0630, -0.0012), // (0,2) claimed twice
            Point2::new(0.0320, 0.0320),  // (1,1) fine
        ];
        let out = match_holes(&found, &preds, &MatchParams::for_pitch(pitch)).unwrap();
        assert_eq!(out.matches.len(), 1);
        assert_eq!((out.matches[0].row, out.matches[0].col), (1, 1));
        assert!(matches!(
            out.refused[0],
            Refusal::Ambiguous { found_index: 0, .. }
        ));
        assert!(matches!(
            out.refused[1],
            Refusal::NoPrediction { found_index: 1, .. }
        ));
        assert!(matches!(
            out.refused[2],
            Refusal::Duplicate {
                found_index: 2,
                row: 0,
                col: 2
            }
        ));
        assert!(matches!(
            out.refused[3],
            Refusal::Duplicate {
                found_index: 3,
                row: 0,
                col: 2
            }
        ));
        // With the extra prediction far enough apart in distance, no ambiguity.
        let out = match_holes(
            &[Point2::new(-0.001, 0.0)],
            &preds,
            &MatchParams::for_pitch(pitch),
        )
        .unwrap();
        assert_eq!(out.matches.len(), 1);
        assert_eq!((out.matches[0].row, out.matches[0].col), (0, 0));
    }

    #[test]
    fn bad_parameters_are_errors() {
        let preds = grid(1.0);
        let f = [Point2::new(0.0, 0.0)];
        for p in [
            MatchParams {
                gate: 0.6,
                pitch: 1.0,
                ambiguity_margin: 0.25,
            },
            MatchParams {
                gate: f64::NAN,
                pitch: 1.0,
                ambiguity_margin: 0.25,
            },
            MatchParams {
                gate: 0.5,
                pitch: -1.0,
                ambiguity_margin: 0.25,
            },
            MatchParams {
                gate: 0.5,
                pitch: 1.0,
                ambiguity_margin: 2.0,
            },
        ] {
            assert!(match_holes(&f, &preds, &p).is_err(), "{p:?}");
        }
        assert!(
            match_holes(
                &[Point2::new(f64::NAN, 0.0)],
                &preds,
                &MatchParams::for_pitch(1.0)
            )
            .is_err()
        );
        // Empty inputs are an answer.
        let out = match_holes(&[], &preds, &MatchParams::for_pitch(1.0)).unwrap();
        assert!(out.matches.is_empty() && out.refused.is_empty());
    }
}
