//! The JSON Schemas written into recordings: one per hub message type (`tubedock.<type>`,
//! generated from `server/protocol/`'s types), and the Foxglove well-known schemas tubedock derives
//! (`foxglove.FrameTransform`, `foxglove.Log`, `foxglove.CompressedImage`,
//! `foxglove.SceneUpdate`, after
//! <https://docs.foxglove.dev/docs/visualization/message-schemas>), so that Foxglove-compatible
//! viewers (Foxglove, Lichtblick) show the arm's frames, the log and the camera.
//!
//! Units as everywhere in tubedock: metres, radians, seconds; a Foxglove `time` is
//! `{"sec", "nsec"}` since the Unix epoch.

use serde_json::{Value, json};

/// Topic, schema name and schema of one channel.
#[derive(Debug, Clone, PartialEq)]
pub struct ChannelSpec {
    pub topic: String,
    pub schema_name: String,
    pub schema: Value,
}

fn time() -> Value {
    json!({"type": "object", "title": "time",
           "properties": {"sec": {"type": "integer", "minimum": 0},
                          "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}},
           "required": ["sec", "nsec"]})
}

fn object(title: &str, description: &str, properties: Value, required: &[&str]) -> Value {
    json!({"$schema": "https://json-schema.org/draft/2020-12/schema",
           "title": title, "description": description, "type": "object",
           "properties": properties, "required": required})
}

/// The channel of a hub message type: topic `/tubedock/<type>`, schema `tubedock.<type>`,
/// generated from the protocol's types ([`crate::protocol::schema::message_schema`]); a type
/// the protocol does not have gets a bare object schema with its tag.
pub fn hub_channel(kind: &str) -> ChannelSpec {
    let title = format!("tubedock.{kind}");
    let schema = crate::protocol::schema::message_schema(kind).unwrap_or_else(|| {
        object(
            &title,
            "a tubedock stream message; see web/PROTOCOL.md",
            json!({"type": {"const": kind}}),
            &["type"],
        )
    });
    ChannelSpec {
        topic: format!("/tubedock/{kind}"),
        schema_name: title,
        schema,
    }
}

/// `foxglove.FrameTransform` on `/tf`: the pose of `child_frame_id` in `parent_frame_id`
/// (i.e. `parent_from_child`).
pub fn frame_transform_channel() -> ChannelSpec {
    let vector = json!({"type": "object", "title": "foxglove.Vector3",
        "properties": {"x": {"type": "number"}, "y": {"type": "number"}, "z": {"type": "number"}},
        "required": ["x", "y", "z"]});
    let quaternion = json!({"type": "object", "title": "foxglove.Quaternion",
        "properties": {"x": {"type": "number"}, "y": {"type": "number"},
                       "z": {"type": "number"}, "w": {"type": "number"}},
        "required": ["x", "y", "z", "w"]});
    ChannelSpec {
        topic: "/tf".into(),
        schema_name: "foxglove.FrameTransform".into(),
        schema: object(
            "foxglove.FrameTransform",
            "A transform between two reference frames in 3D space",
            json!({"timestamp": time(), "parent_frame_id": {"type": "string"},
                   "child_frame_id": {"type": "string"},
                   "translation": vector, "rotation": quaternion}),
            &[
                "timestamp",
                "parent_frame_id",
                "child_frame_id",
                "translation",
                "rotation",
            ],
        ),
    }
}

/// `foxglove.Log` on `/log`: the server's log lines.
pub fn log_channel() -> ChannelSpec {
    let levels: Vec<Value> = ["UNKNOWN", "DEBUG", "INFO", "WARNING", "ERROR", "FATAL"]
        .iter()
        .enumerate()
        .map(|(i, name)| json!({"title": name, "const": i}))
        .collect();
    ChannelSpec {
        topic: "/log".into(),
        schema_name: "foxglove.Log".into(),
        schema: object(
            "foxglove.Log",
            "A log message",
            json!({"timestamp": time(),
                   "level": {"title": "foxglove.LogLevel", "oneOf": levels},
                   "message": {"type": "string"}, "name": {"type": "string"},
                   "file": {"type": "string"}, "line": {"type": "integer", "minimum": 0}}),
            &["timestamp", "level", "message", "name", "file", "line"],
        ),
    }
}

/// `foxglove.CompressedImage` on `/camera/image`.
pub fn compressed_image_channel() -> ChannelSpec {
    ChannelSpec {
        topic: "/camera/image".into(),
        schema_name: "foxglove.CompressedImage".into(),
        schema: object(
            "foxglove.CompressedImage",
            "A compressed image",
            json!({"timestamp": time(), "frame_id": {"type": "string"},
                   "data": {"type": "string", "contentEncoding": "base64"},
                   "format": {"type": "string"}}),
            &["timestamp", "frame_id", "data", "format"],
        ),
    }
}

/// `foxglove.SceneUpdate` on `/scene`: the tubesheet as a 3-D scene (see
/// [`super::derive::scene_update_json`]). The schema covers the primitives tubedock writes
/// (triangles, cylinders) in the shape of Foxglove's; the other primitive lists are empty.
pub fn scene_update_channel() -> ChannelSpec {
    let xyz = json!({"type": "object", "properties": {"x": {"type": "number"},
        "y": {"type": "number"}, "z": {"type": "number"}}, "required": ["x", "y", "z"]});
    let quaternion = json!({"type": "object", "properties": {"x": {"type": "number"},
        "y": {"type": "number"}, "z": {"type": "number"}, "w": {"type": "number"}},
        "required": ["x", "y", "z", "w"]});
    let colour = json!({"type": "object", "properties": {"r": {"type": "number"},
        "g": {"type": "number"}, "b": {"type": "number"}, "a": {"type": "number"}},
        "required": ["r", "g", "b", "a"]});
    let pose = json!({"type": "object", "title": "foxglove.Pose",
        "properties": {"position": xyz, "orientation": quaternion},
        "required": ["position", "orientation"]});
    let cylinder = json!({"type": "object", "title": "foxglove.CylinderPrimitive",
        "properties": {"pose": pose, "size": xyz, "bottom_scale": {"type": "number"},
                       "top_scale": {"type": "number"}, "color": colour},
        "required": ["pose", "size", "bottom_scale", "top_scale", "color"]});
    let triangles = json!({"type": "object", "title": "foxglove.TriangleListPrimitive",
        "properties": {"pose": pose, "points": {"type": "array", "items": xyz},
                       "color": colour, "colors": {"type": "array", "items": colour},
                       "indices": {"type": "array", "items": {"type": "integer", "minimum": 0}}},
        "required": ["pose", "points", "color", "colors", "indices"]});
    let any_list = json!({"type": "array", "items": {"type": "object"}});
    let entity = json!({"type": "object", "title": "foxglove.SceneEntity",
        "properties": {"timestamp": time(), "frame_id": {"type": "string"},
            "id": {"type": "string"},
            "lifetime": {"type": "object", "title": "duration",
                         "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}},
            "frame_locked": {"type": "boolean"},
            "metadata": {"type": "array", "items": {"type": "object",
                "properties": {"key": {"type": "string"}, "value": {"type": "string"}}}},
            "arrows": any_list, "cubes": any_list, "spheres": any_list,
            "cylinders": {"type": "array", "items": cylinder}, "lines": any_list,
            "triangles": {"type": "array", "items": triangles}, "texts": any_list,
            "models": any_list},
        "required": ["timestamp", "frame_id", "id", "lifetime", "frame_locked", "metadata",
                     "arrows", "cubes", "spheres", "cylinders", "lines", "triangles",
                     "texts", "models"]});
    ChannelSpec {
        topic: "/scene".into(),
        schema_name: "foxglove.SceneUpdate".into(),
        schema: object(
            "foxglove.SceneUpdate",
            "An update to the entities displayed in a 3D scene",
            json!({"deletions": {"type": "array", "items": {"type": "object"}},
                   "entities": {"type": "array", "items": entity}}),
            &["deletions", "entities"],
        ),
    }
}

/// A Foxglove `time` for `t_ns` nanoseconds since the Unix epoch.
pub fn foxglove_time(t_ns: u64) -> Value {
    json!({"sec": t_ns / 1_000_000_000, "nsec": t_ns % 1_000_000_000})
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_schema_is_an_object_schema_with_its_title() {
        for spec in [
            hub_channel("joint_state"),
            hub_channel("job_event"),
            hub_channel("something_new"),
            frame_transform_channel(),
            log_channel(),
            compressed_image_channel(),
            scene_update_channel(),
        ] {
            assert_eq!(spec.schema["title"], spec.schema_name.as_str());
            assert_eq!(spec.schema["type"], "object");
            assert!(spec.topic.starts_with('/'));
        }
        assert_eq!(hub_channel("estop").topic, "/tubedock/estop");
        // The protocol's own schema, with its fields.
        let js = hub_channel("joint_state").schema;
        assert_eq!(js["properties"]["type"]["const"], "joint_state");
        assert_eq!(js["properties"]["moving"]["type"], "boolean");
    }

    #[test]
    fn foxglove_time_splits_seconds_and_nanoseconds() {
        let t = foxglove_time(1_700_000_000_123_456_789);
        assert_eq!(t["sec"], 1_700_000_000u64);
        assert_eq!(t["nsec"], 123_456_789u64);
    }
}
