//! What the CLI's computational subcommands and benchmarks run, in two kinds:
//! - [`formats`]: the files users bring and get back — the planner's problem JSON and its SVG
//!   picture (`plan`), the calibration points file (`calibrate`), hole detection on PNG/JPEG
//!   images (`detect-holes`). They convert the file's units (mm, degrees, px) once to the
//!   engine's and back, and name the field or file at fault.
//! - [`eval`]: harnesses judged against a truth the engine never sees — the simulator's
//!   (`trial`, `bench range`, `bench vision`) or a seeded synthetic one (`bench calibration`,
//!   `bench range --toy`, `bench vision --synthetic`) — and benchmarks that time the engine
//!   or the server (`bench plan`, `bench render`, `bench vision-single`, `bench load`).
//!
//! Every entry point returns a typed report ([`Report`]: it serialises to the command's
//! `--json` document and prints as the command's text) or a typed error (thiserror). Nothing
//! here prints; `formats` reads only the files it is named, `eval` may read the clock.
//! `eval` uses `formats` (the planner's file units), never the other way.

pub mod eval;
pub mod formats;

/// A command's result as the binary prints it.
///
/// The JSON document's keys come out in alphabetical order at every level: the report is
/// turned into a [`serde_json::Value`], whose map keeps its keys sorted (the crate does not
/// enable serde_json's `preserve_order`). Every document has always been printed so; a
/// report's field order in Rust is free to follow the domain.
pub trait Report: serde::Serialize {
    /// The document as a JSON value (keys sorted).
    fn document(&self) -> Result<serde_json::Value, serde_json::Error> {
        serde_json::to_value(self)
    }

    /// The `--json` document on one line.
    fn json(&self) -> Result<String, serde_json::Error> {
        Ok(self.document()?.to_string())
    }

    /// The human text; unless the command has its own, the document pretty-printed.
    fn text(&self) -> Result<String, serde_json::Error> {
        serde_json::to_string_pretty(&self.document()?)
    }
}

/// The keys of a JSON object, in the document's order (tests of the documents' shapes).
#[cfg(test)]
pub(crate) fn keys(doc: &serde_json::Value) -> Vec<&str> {
    doc.as_object()
        .map(|o| o.keys().map(|k| k.as_str()).collect())
        .unwrap_or_default()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(serde::Serialize)]
    struct Unsorted {
        zeta: f64,
        alpha: Option<f64>,
        inner: Inner,
    }

    #[derive(serde::Serialize)]
    struct Inner {
        y: u32,
        x: [f64; 2],
    }

    impl Report for Unsorted {}

    /// The documents' byte-for-byte contract: keys sorted at every level, a NaN as `null`,
    /// floats as serde_json writes them, the text pretty-printed.
    #[test]
    fn reports_print_sorted_keys_whatever_the_field_order() {
        let r = Unsorted {
            zeta: 1.0,
            alpha: Some(f64::NAN),
            inner: Inner {
                y: 2,
                x: [0.5, 3.0],
            },
        };
        assert_eq!(
            r.json().unwrap(),
            r#"{"alpha":null,"inner":{"x":[0.5,3.0],"y":2},"zeta":1.0}"#
        );
        assert_eq!(
            r.text().unwrap(),
            "{\n  \"alpha\": null,\n  \"inner\": {\n    \"x\": [\n      0.5,\n      3.0\n    ],\n    \"y\": 2\n  },\n  \"zeta\": 1.0\n}"
        );
        assert_eq!(keys(&r.document().unwrap()), ["alpha", "inner", "zeta"]);
    }
}
