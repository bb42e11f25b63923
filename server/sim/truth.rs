//! The simulator's deviation knobs: the scenario file's `[truth]` table, which says how far the
//! true world ([`super::world::TrueWorld`]) may stray from the nominal cell the engine models.
//!
//! The knobs are the simulator's, not the cell's: a real cell has no such table, and
//! [`crate::engine::geometry::Scenario`] skips it. They are read from the same file, laid over
//! the mock-up's `[truth]` table key by key (the engine's
//! [`overlay_on_mockup`]), so that a file
//! names only the knobs it changes; a misspelt knob or an impossible value is an error naming
//! `truth.<key>`, in the words the cell's own checks use. Parsing is pure. File units: mm,
//! degrees, fractions.

use serde::{Deserialize, Serialize};

use crate::engine::geometry::scenario::{
    ScenarioError, fraction, invalid, non_negative, overlay_on_mockup, positive,
};

/// The simulator's deviation knobs (file units: mm, degrees, fractions). Uniform bounds: the
/// truth draws each deviation from `[-dev, +dev]` with the world's seed.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct TruthSpec {
    pub height_dev_mm: f64,
    pub attitude_dev_deg: f64,
    pub bow_deg: f64,
    pub bow_span_mm: f64,
    pub hole_position_dev_mm: f64,
    /// The drilled docking holes' own position deviation: they were drilled for the pegs'
    /// pattern (the mock-up overdrilled them to 0.8125 in), so they sit closer to it.
    pub drilled_position_dev_mm: f64,
    pub fray_mm: f64,
    pub plugged_fraction: f64,
    pub sleeved_fraction: f64,
    pub camera_f_rel_dev: f64,
    pub camera_kappa1_rel_dev: f64,
    pub camera_sx_dev: f64,
    pub camera_center_dev_px: f64,
    pub camera_mount_dev_mm: f64,
    pub camera_mount_dev_deg: f64,
    pub joint_zero_offset_deg: f64,
    pub link_length_dev_mm: f64,
    pub lighting_falloff: f64,
    pub calibration_target_dev_mm: f64,
    pub calibration_target_dev_deg: f64,
}

/// The one table of a scenario file this module reads; the others are the cell's.
#[derive(Deserialize)]
struct TruthTable {
    truth: TruthSpec,
}

impl TruthSpec {
    /// The mock-up's knobs.
    pub fn mockup() -> TruthSpec {
        // The embedded file is tested to parse; failing here is a build defect, not input.
        TruthSpec::from_toml_str("").expect("the embedded mock-up's [truth] table is valid")
    }

    /// Reads the `[truth]` table of a scenario file laid over the mock-up's, and validates it.
    /// The file's other tables are not read here (the cell's parser checks them).
    pub fn from_toml_str(text: &str) -> Result<TruthSpec, ScenarioError> {
        let table: TruthTable = overlay_on_mockup(text)?;
        table.truth.validate()
    }

    fn validate(self) -> Result<TruthSpec, ScenarioError> {
        for (field, v) in [
            ("truth.height_dev_mm", self.height_dev_mm),
            ("truth.attitude_dev_deg", self.attitude_dev_deg),
            ("truth.bow_deg", self.bow_deg),
            ("truth.hole_position_dev_mm", self.hole_position_dev_mm),
            (
                "truth.drilled_position_dev_mm",
                self.drilled_position_dev_mm,
            ),
            ("truth.fray_mm", self.fray_mm),
            ("truth.camera_f_rel_dev", self.camera_f_rel_dev),
            ("truth.camera_kappa1_rel_dev", self.camera_kappa1_rel_dev),
            ("truth.camera_sx_dev", self.camera_sx_dev),
            ("truth.camera_center_dev_px", self.camera_center_dev_px),
            ("truth.camera_mount_dev_mm", self.camera_mount_dev_mm),
            ("truth.camera_mount_dev_deg", self.camera_mount_dev_deg),
            ("truth.joint_zero_offset_deg", self.joint_zero_offset_deg),
            ("truth.link_length_dev_mm", self.link_length_dev_mm),
            (
                "truth.calibration_target_dev_mm",
                self.calibration_target_dev_mm,
            ),
            (
                "truth.calibration_target_dev_deg",
                self.calibration_target_dev_deg,
            ),
        ] {
            non_negative(field, v)?;
        }
        positive("truth.bow_span_mm", self.bow_span_mm)?;
        fraction("truth.plugged_fraction", self.plugged_fraction)?;
        fraction("truth.sleeved_fraction", self.sleeved_fraction)?;
        fraction("truth.lighting_falloff", self.lighting_falloff)?;
        if self.bow_deg >= 45.0 {
            return Err(invalid(
                "truth.bow_deg",
                "must be below 45 degrees",
                self.bow_deg,
            ));
        }
        Ok(self)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn overlay_changes_only_named_keys() {
        let t = TruthSpec::from_toml_str("[truth]\nbow_deg = 3.0\n").unwrap();
        assert_eq!(t.bow_deg, 3.0);
        assert_eq!(t.height_dev_mm, TruthSpec::mockup().height_dev_mm);
    }

    fn err(text: &str) -> String {
        TruthSpec::from_toml_str(text).unwrap_err().to_string()
    }

    #[test]
    fn bad_knobs_name_the_field() {
        assert!(err("[truth]\nplugged_fraction = 1.5\n").contains("truth.plugged_fraction"));
        assert!(err("[truth]\nbow_dge = 0.5\n").contains("unknown field `bow_dge`"));
        assert!(err("[truth]\nbow_deg = \"x\"\n").contains("truth.bow_deg"));
        assert!(err("truth = 3\n").contains("`truth`"));
        assert!(err("[truth]\nbow_deg = 50.0\n").contains("truth.bow_deg must be below 45"));
        assert!(err("[truth]\nbow_span_mm = 0.0\n").contains("truth.bow_span_mm"));
        assert!(err("[truth]\nfray_mm = -0.1\n").contains("truth.fray_mm"));
        assert!(err("not toml at all").contains("TOML"));
    }

    /// The cell's tables are not read here: the cell's parser owns their checks.
    #[test]
    fn other_tables_are_left_to_the_cell() {
        let t = TruthSpec::from_toml_str("[tubesheet]\npitch_mm = -3.0\n").unwrap();
        assert_eq!(t, TruthSpec::mockup());
    }
}
