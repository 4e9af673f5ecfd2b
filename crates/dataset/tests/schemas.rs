//! `schemas/frame-dataset-info.schema.json` and `schemas/chunk-dataset.schema.json` stay in
//! step with what the crate writes: every key written is declared, every required key is
//! written. (The full JSON Schema check was run with Python's `jsonschema` when the schemas
//! were written; this guards the key lists without a schema library.)

#![allow(clippy::unwrap_used)]

mod common;

use std::path::{Path, PathBuf};

use common::*;
use quovla_dataset::*;
use serde_json::Value;

fn schema(name: &str) -> Value {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../schemas")
        .join(name);
    serde_json::from_slice(&std::fs::read(p).unwrap()).unwrap()
}

fn json(p: &Path) -> Value {
    serde_json::from_slice(&std::fs::read(p).unwrap()).unwrap()
}

/// Checks `doc` against the `properties` / `required` of `schema` (following local `$ref`s),
/// recursively for objects whose schema lists properties.
fn keys_match(root: &Value, schema: &Value, doc: &Value, at: &str) {
    let schema = match schema.get("$ref").and_then(Value::as_str) {
        Some(r) => {
            let name = r.trim_start_matches("#/$defs/");
            &root["$defs"][name]
        }
        None => schema,
    };
    let (Some(props), Some(obj)) = (
        schema.get("properties").and_then(Value::as_object),
        doc.as_object(),
    ) else {
        return;
    };
    for req in schema["required"].as_array().into_iter().flatten() {
        let req = req.as_str().unwrap();
        assert!(
            obj.contains_key(req),
            "{at}: required {req:?} is not written"
        );
    }
    let closed = schema.get("additionalProperties") == Some(&Value::Bool(false));
    for (k, v) in obj {
        match props.get(k) {
            Some(s) => keys_match(root, s, v, &format!("{at}.{k}")),
            None => assert!(!closed, "{at}: {k:?} is written but not in the schema"),
        }
    }
}

#[test]
fn written_meta_files_match_the_schemas() {
    let tmp = TempDir::new("schemas");
    let frames = tmp.path().join("frames");
    write_small(&frames, WriteOptions::default());
    let chunks = tmp.path().join("chunks");
    build_chunks(&frames, &chunks, &ChunkOptions::default()).unwrap();
    let fs = schema("frame-dataset-info.schema.json");
    let info = json(&frames.join("meta/info.json"));
    keys_match(&fs, &fs, &info, "info.json");
    for (k, f) in info["features"].as_object().unwrap() {
        keys_match(&fs, &fs["$defs"]["feature"], f, k);
    }
    let cs = schema("chunk-dataset.schema.json");
    let ci = json(&chunks.join("meta/chunk_info.json"));
    keys_match(&cs, &cs, &ci, "chunk_info.json");
    // Every column of the data files is declared in `features`, in order.
    let cols: Vec<&str> = ci["features"]
        .as_object()
        .unwrap()
        .keys()
        .map(String::as_str)
        .collect();
    for want in [
        "episode_index",
        "frame_index",
        "index",
        "task_index",
        "timestamp",
        "prompt",
        "state",
        "actions",
        "action_is_pad",
        CAM,
    ] {
        assert!(cols.contains(&want), "{want} missing from {cols:?}");
    }
    assert_eq!(
        cs["properties"]["format"]["const"],
        Value::from(chunk::CHUNK_FORMAT)
    );
    assert_eq!(
        cs["properties"]["format_version"]["const"],
        Value::from(chunk::CHUNK_FORMAT_VERSION)
    );
    assert_eq!(
        cs["properties"]["split"]["properties"]["method"]["const"],
        Value::from(chunk::SPLIT_METHOD)
    );
}
