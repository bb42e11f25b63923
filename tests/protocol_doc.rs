//! `web/PROTOCOL.md` checked against the protocol's types (`server/protocol/`): every message
//! example in it is read as a typed `Event`, its fields are exactly the type's (none the server
//! does not send, none it sends left out), and every message type is shown.

use std::collections::BTreeSet;

use serde_json::Value;
use tubedock::protocol::Event;

fn doc() -> String {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("web/PROTOCOL.md");
    std::fs::read_to_string(path).unwrap()
}

/// The fenced `json` blocks that are stream messages (an object with a `type`).
fn message_blocks(doc: &str) -> Vec<String> {
    let mut out = Vec::new();
    let mut rest = doc;
    while let Some(i) = rest.find("```json\n") {
        let body = &rest[i + 8..];
        let end = body.find("```").unwrap_or(body.len());
        let block = body[..end].trim().to_string();
        if block.starts_with("{\"type\"") {
            out.push(block);
        }
        rest = &body[end..];
    }
    out
}

/// Every key path in `v` (objects only; arrays' items under `[]`).
fn key_paths(v: &Value, prefix: &str, out: &mut BTreeSet<String>) {
    match v {
        Value::Object(m) => {
            for (k, x) in m {
                let p = format!("{prefix}.{k}");
                out.insert(p.clone());
                // `data` and `check` are open (any JSON the step reports).
                if k != "data" && k != "check" {
                    key_paths(x, &p, out);
                }
            }
        }
        Value::Array(a) => {
            for x in a {
                key_paths(x, &format!("{prefix}[]"), out);
            }
        }
        _ => {}
    }
}

#[test]
fn every_example_is_a_typed_message_with_exactly_its_fields() {
    let doc = doc();
    let blocks = message_blocks(&doc);
    assert!(blocks.len() >= 8, "{} examples found", blocks.len());
    let mut checked = 0;
    for block in &blocks {
        // Examples that elide with `...` show a shape, not a whole message.
        if block.contains("...") {
            continue;
        }
        let value: Value = serde_json::from_str(block)
            .unwrap_or_else(|e| panic!("PROTOCOL.md's example is not JSON ({e}):\n{block}"));
        let event: Event = serde_json::from_value(value.clone()).unwrap_or_else(|e| {
            panic!("PROTOCOL.md's example is not a protocol message ({e}):\n{block}")
        });
        let typed = serde_json::to_value(&event).unwrap();
        let (mut documented, mut sent) = (BTreeSet::new(), BTreeSet::new());
        key_paths(&value, "", &mut documented);
        key_paths(&typed, "", &mut sent);
        let unknown: Vec<_> = documented.difference(&sent).collect();
        assert!(
            unknown.is_empty(),
            "documented but never sent: {unknown:?}\n{block}"
        );
        let top = |s: &BTreeSet<String>| -> BTreeSet<String> {
            s.iter()
                .filter(|p| p.matches('.').count() == 1 && !p.contains('['))
                .cloned()
                .collect()
        };
        let missing: Vec<_> = top(&sent).difference(&top(&documented)).cloned().collect();
        assert!(
            missing.is_empty(),
            "sent but not in the example: {missing:?}\n{block}"
        );
        checked += 1;
    }
    assert!(checked >= 6, "only {checked} examples could be checked");
}

#[test]
fn every_message_type_is_documented() {
    let squeezed: String = doc().split_whitespace().collect();
    for kind in Event::KINDS {
        assert!(
            squeezed.contains(&format!("\"type\":\"{kind}\"")),
            "web/PROTOCOL.md shows no `{kind}` message"
        );
    }
}

/// Every `$ref` in `v`.
fn refs(v: &Value, out: &mut BTreeSet<String>) {
    match v {
        Value::Object(m) => {
            for (k, x) in m {
                if k == "$ref"
                    && let Some(r) = x.as_str()
                {
                    out.insert(r.to_string());
                }
                refs(x, out);
            }
        }
        Value::Array(a) => a.iter().for_each(|x| refs(x, out)),
        _ => {}
    }
}

/// The OpenAPI document describes a job's params and results with the protocol's types (not
/// as open objects): a submission's `params` and a job's `params` and `result` are an `anyOf`
/// of the kinds' types, every reference resolves, and each type's properties are exactly the
/// fields the server writes.
#[test]
fn the_openapi_document_types_job_params_and_results() {
    use tubedock::protocol::job::{
        CalibrateParams, CalibrationResult, DockReport, JointsResult, MoveParams,
        PARAMS_AND_RESULTS, SiteParams, Stats,
    };
    let doc = serde_json::to_value(tubedock::api::openapi::document()).unwrap();
    let schemas = &doc["components"]["schemas"];
    let names = |v: &Value| -> BTreeSet<String> {
        v["anyOf"]
            .as_array()
            .unwrap_or_else(|| panic!("not an anyOf: {v}"))
            .iter()
            .filter_map(|x| x["$ref"].as_str())
            .map(|r| r.trim_start_matches("#/components/schemas/").to_string())
            .collect()
    };
    let params: BTreeSet<String> = ["MoveParams", "SiteParams", "CalibrateParams", "NoParams"]
        .map(String::from)
        .into();
    let results: BTreeSet<String> = ["JointsResult", "DockReport", "CalibrationResult"]
        .map(String::from)
        .into();
    assert_eq!(names(&schemas["Submit"]["properties"]["params"]), params);
    assert_eq!(names(&schemas["JobRow"]["properties"]["params"]), params);
    assert_eq!(names(&schemas["JobRow"]["properties"]["result"]), results);
    assert_eq!(
        schemas["JobRow"]["properties"]["state"]["$ref"],
        "#/components/schemas/JobState"
    );
    for name in PARAMS_AND_RESULTS {
        assert!(schemas[name].is_object(), "{name} is not in the document");
    }
    let mut found = BTreeSet::new();
    refs(&doc, &mut found);
    for r in &found {
        let name = r.trim_start_matches("#/components/schemas/");
        assert!(schemas[name].is_object(), "{r} does not resolve");
    }
    // Each type's documented properties are the fields it serialises (all of them set).
    let check = |name: &str, value: Value| {
        let documented: BTreeSet<&str> = schemas[name]["properties"]
            .as_object()
            .unwrap_or_else(|| panic!("{name} has no properties"))
            .keys()
            .map(String::as_str)
            .collect();
        let written: BTreeSet<&str> = value
            .as_object()
            .unwrap()
            .keys()
            .map(String::as_str)
            .collect();
        assert_eq!(documented, written, "{name}");
    };
    check(
        "MoveParams",
        serde_json::to_value(MoveParams {
            joints_deg: Some(vec![0.0; 6]),
            joints_rad: Some(vec![0.0; 6]),
        })
        .unwrap(),
    );
    check(
        "SiteParams",
        serde_json::to_value(SiteParams {
            site: Some(vec![[1, 2]; 4]),
        })
        .unwrap(),
    );
    check(
        "CalibrateParams",
        serde_json::to_value(CalibrateParams::default()).unwrap(),
    );
    check(
        "JointsResult",
        serde_json::to_value(JointsResult {
            joints_rad: [0.0; 6],
        })
        .unwrap(),
    );
    check("Stats", serde_json::to_value(Stats::default()).unwrap());
    check(
        "DockReport",
        serde_json::to_value(DockReport {
            joints_rad: [0.0; 6],
            plate: (0.0, 0.0, 0.0),
            model_version: 1,
            stats: Stats::default(),
        })
        .unwrap(),
    );
    check(
        "CalibrationResult",
        serde_json::to_value(CalibrationResult {
            calibration_id: 1,
            params: Value::Null,
            residuals: Value::Null,
        })
        .unwrap(),
    );
}
