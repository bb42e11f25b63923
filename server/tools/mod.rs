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
