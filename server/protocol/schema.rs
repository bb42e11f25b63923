//! Schemas generated from the protocol's types: one JSON Schema (2020-12) per message type for
//! recordings (each MCAP channel `/tubedock/<type>` carries its message's schema), the same
//! components for the OpenAPI document, and the viewer's TypeScript types
//! (`web/src/protocol.gen.ts`, checked by a test to be what these types generate).
//!
//! The source is utoipa's `ToSchema` of each type (OpenAPI 3.1 schemas are JSON Schema
//! 2020-12); references `#/components/schemas/X` become `#/$defs/X` in a stand-alone schema.

use std::collections::BTreeMap;

use serde_json::{Map, Value, json};
use utoipa::openapi::RefOr;
use utoipa::openapi::schema::Schema;
use utoipa::{PartialSchema, ToSchema};

use super::{ClientMessage, Event};

/// Every component schema the protocol's messages use, by name, as JSON (OpenAPI references).
pub fn components() -> BTreeMap<String, Value> {
    let mut found: Vec<(String, RefOr<Schema>)> = Vec::new();
    <Event as ToSchema>::schemas(&mut found);
    <ClientMessage as ToSchema>::schemas(&mut found);
    found.push((Event::name().into_owned(), Event::schema()));
    found.push((ClientMessage::name().into_owned(), ClientMessage::schema()));
    found
        .into_iter()
        .map(|(name, s)| (name, serde_json::to_value(s).unwrap_or(Value::Null)))
        .collect()
}

/// The name after `#/components/schemas/`.
fn ref_name(v: &Value) -> Option<&str> {
    v.get("$ref")?
        .as_str()?
        .strip_prefix("#/components/schemas/")
}

/// `(type tag, component name)` of every [`Event`] variant, in the enum's order, read from the
/// enum's own schema (a `oneOf` of the variants' structs, each with its `type` tag).
pub fn event_variants() -> Vec<(String, String)> {
    let event = serde_json::to_value(Event::schema()).unwrap_or(Value::Null);
    let mut out = Vec::new();
    for variant in event["oneOf"].as_array().into_iter().flatten() {
        let parts: Vec<&Value> = variant["allOf"].as_array().into_iter().flatten().collect();
        let name = parts.iter().find_map(|p| ref_name(p));
        let tag = parts.iter().find_map(|p| {
            let t = &p["properties"]["type"];
            t["enum"][0].as_str().or(t["const"].as_str())
        });
        if let (Some(name), Some(tag)) = (name, tag) {
            out.push((tag.to_string(), name.to_string()));
        }
    }
    out
}

/// Rewrites OpenAPI references to `$defs` ones, collecting the names referenced.
fn to_defs(v: &mut Value, used: &mut Vec<String>) {
    match v {
        Value::Object(m) => {
            if let Some(Value::String(r)) = m.get_mut("$ref")
                && let Some(name) = r.strip_prefix("#/components/schemas/")
            {
                let name = name.to_string();
                *r = format!("#/$defs/{name}");
                if !used.contains(&name) {
                    used.push(name);
                }
            }
            m.values_mut().for_each(|x| to_defs(x, used));
        }
        Value::Array(a) => a.iter_mut().for_each(|x| to_defs(x, used)),
        _ => {}
    }
}

/// A stand-alone JSON Schema of the message with `type` tag `kind` (title `tubedock.<kind>`),
/// or `None` for a tag that is not a message type.
pub fn message_schema(kind: &str) -> Option<Value> {
    let components = components();
    let (_, name) = event_variants().into_iter().find(|(k, _)| k == kind)?;
    let mut body = components.get(&name)?.clone();
    let mut used = Vec::new();
    to_defs(&mut body, &mut used);
    let mut defs = Map::new();
    let mut i = 0;
    while i < used.len() {
        let mut d = components.get(&used[i]).cloned().unwrap_or(json!({}));
        to_defs(&mut d, &mut used);
        defs.insert(used[i].clone(), d);
        i += 1;
    }
    let mut properties = Map::new();
    properties.insert("type".into(), json!({"const": kind}));
    if let Some(p) = body["properties"].as_object() {
        properties.extend(p.clone());
    }
    let mut required = vec![Value::from("type")];
    required.extend(body["required"].as_array().cloned().unwrap_or_default());
    let mut doc = Map::new();
    doc.insert(
        "$schema".into(),
        "https://json-schema.org/draft/2020-12/schema".into(),
    );
    doc.insert("title".into(), format!("tubedock.{kind}").into());
    if let Some(d) = body.get("description") {
        doc.insert("description".into(), d.clone());
    }
    doc.insert("type".into(), "object".into());
    doc.insert("properties".into(), Value::Object(properties));
    doc.insert("required".into(), Value::Array(required));
    if !defs.is_empty() {
        doc.insert("$defs".into(), Value::Object(defs));
    }
    Some(Value::Object(doc))
}

/// The TypeScript expression of a schema.
fn ts_type(s: &Value) -> String {
    if let Some(name) = ref_name(s) {
        return name.to_string();
    }
    for (key, join) in [("oneOf", " | "), ("anyOf", " | "), ("allOf", " & ")] {
        if let Some(parts) = s[key].as_array() {
            let mut ts: Vec<String> = parts.iter().map(ts_type).collect();
            ts.dedup();
            return if ts.len() == 1 {
                ts.remove(0)
            } else {
                format!("({})", ts.join(join))
            };
        }
    }
    if let Some(c) = s.get("const") {
        return c.to_string();
    }
    if let Some(e) = s["enum"].as_array() {
        let lits: Vec<String> = e.iter().map(Value::to_string).collect();
        return lits.join(" | ");
    }
    match &s["type"] {
        Value::Array(types) => {
            let parts: Vec<String> = types
                .iter()
                .map(|t| {
                    let mut one = s.clone();
                    one["type"] = t.clone();
                    ts_type(&one)
                })
                .collect();
            parts.join(" | ")
        }
        Value::String(t) => match t.as_str() {
            "string" => "string".into(),
            "number" | "integer" => "number".into(),
            "boolean" => "boolean".into(),
            "null" => "null".into(),
            "array" => {
                let item = ts_type(&s["items"]);
                let (min, max) = (s["minItems"].as_u64(), s["maxItems"].as_u64());
                match (min, max) {
                    (Some(n), Some(m)) if n == m && n <= 8 => {
                        format!("[{}]", vec![item; n as usize].join(", "))
                    }
                    _ if item.contains(' ') => format!("Array<{item}>"),
                    _ => format!("{item}[]"),
                }
            }
            "object" => ts_object(s, ""),
            _ => "unknown".into(),
        },
        _ => "unknown".into(),
    }
}

/// An object type's body: `{ a: T; b: U | null }`; an object without properties is a record.
/// Every field is present: the protocol's types never skip one (an `Option` is sent as
/// `null`), so what the schema calls optional is `T | null` here.
fn ts_object(s: &Value, indent: &str) -> String {
    let Some(props) = s["properties"].as_object() else {
        return "Record<string, unknown>".into();
    };
    let mut out = String::from("{\n");
    for (name, p) in props {
        if let Some(d) = p["description"].as_str() {
            out.push_str(&doc_comment(d, &format!("{indent}  ")));
        }
        out.push_str(&format!("{indent}  {name}: {};\n", ts_type(p)));
    }
    out.push_str(indent);
    out.push('}');
    out
}

fn doc_comment(text: &str, indent: &str) -> String {
    let mut out = format!("{indent}/**\n");
    for line in text.lines() {
        out.push_str(format!("{indent} * {line}").trim_end());
        out.push('\n');
    }
    out.push_str(&format!("{indent} */\n"));
    out
}

/// Where the generated TypeScript is kept, from the repository's root.
pub const TYPESCRIPT_PATH: &str = "web/src/protocol.gen.ts";

/// The viewer's TypeScript types: every component as an interface or a type, and `Event`
/// as the union of `{type: tag} & Variant`.
pub fn typescript() -> String {
    let mut out = String::from(
        "// Generated from server/protocol/ by `cargo test --lib protocol` with\n\
         // TUBEDOCK_WRITE_GENERATED=1; do not edit. The wire's description for people:\n\
         // web/PROTOCOL.md.\n\n",
    );
    let variants = event_variants();
    for (name, s) in components() {
        if name == "Event" {
            continue;
        }
        if let Some(d) = s["description"].as_str() {
            out.push_str(&doc_comment(d, ""));
        }
        if s["type"] == "object" && s["properties"].is_object() {
            out.push_str(&format!(
                "export interface {name} {}\n\n",
                ts_object(&s, "")
            ));
        } else {
            out.push_str(&format!("export type {name} = {};\n\n", ts_type(&s)));
        }
    }
    out.push_str("/** Every message the server sends on a stream, tagged by `type`. */\n");
    out.push_str("export type Event =\n");
    for (tag, name) in &variants {
        out.push_str(&format!("  | ({{ type: \"{tag}\" }} & {name})\n"));
    }
    out.push_str(";\n\n/** Every `type` tag of an `Event`. */\nexport const EVENT_TYPES = [");
    let tags: Vec<String> = variants.iter().map(|(t, _)| format!("\"{t}\"")).collect();
    out.push_str(&tags.join(", "));
    out.push_str("] as const;\n");
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_variant_has_a_standalone_schema_with_its_tag() {
        let variants = event_variants();
        assert_eq!(variants.len(), Event::KINDS.len(), "{variants:?}");
        for kind in Event::KINDS {
            let s = message_schema(kind).unwrap();
            assert_eq!(s["title"], format!("tubedock.{kind}"));
            assert_eq!(s["properties"]["type"]["const"], kind);
            assert_eq!(s["required"][0], "type");
            // Every reference resolves inside the document.
            let text = s.to_string();
            assert!(!text.contains("#/components/"), "{kind}: {text}");
            for (i, _) in text.match_indices("#/$defs/") {
                let name: String = text[i + 8..].chars().take_while(|c| *c != '"').collect();
                assert!(s["$defs"].get(&name).is_some(), "{kind}: {name} missing");
            }
        }
        assert!(message_schema("teleport").is_none());
        let js = message_schema("joint_state").unwrap();
        assert_eq!(js["properties"]["joints_rad"]["type"], "array");
        let req: Vec<&str> = js["required"]
            .as_array()
            .unwrap()
            .iter()
            .filter_map(|v| v.as_str())
            .collect();
        assert_eq!(req, ["type", "t_s", "joints_rad", "moving"]);
    }

    /// The generated TypeScript is what is checked in (`web/src/protocol.gen.ts`): the viewer is
    /// built against it. `TUBEDOCK_WRITE_GENERATED=1 cargo test --lib protocol` rewrites it.
    #[test]
    fn the_viewer_types_are_generated_from_these_types() {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join(TYPESCRIPT_PATH);
        let generated = typescript();
        if std::env::var_os("TUBEDOCK_WRITE_GENERATED").is_some() {
            std::fs::write(&path, &generated).unwrap();
        }
        let committed = std::fs::read_to_string(&path).unwrap_or_default();
        assert!(
            committed == generated,
            "{} is not what server/protocol/ generates: run \
             `TUBEDOCK_WRITE_GENERATED=1 cargo test --lib protocol` and commit it",
            TYPESCRIPT_PATH
        );
        assert!(
            generated.contains("export type JobState = \"queued\""),
            "{generated}"
        );
    }
}
