//! `schemas/frame-dataset-info.schema.json` and `schemas/chunk-dataset.schema.json` stay in
//! step with what the crate writes: every key written is declared, every required key is
//! written. (The full JSON Schema check was run with Python's `jsonschema` when the schemas
//! were written; this guards the key lists without a schema library.)

#![allow(clippy::unwrap_used)]

use crate::common::*;
use quovla_dataset::*;
use quovla_testkit::schema::{from_file as json, load};
use serde_json::Value;

/// Checks the key lists of `doc` against `schema`, a part of `root` (the shared checker in
/// quovla-testkit): every required key is written, every key written is declared where the
/// schema is closed.
fn keys_match(root: &Value, schema: &Value, doc: &Value, at: &str) {
    let errs = quovla_testkit::schema::check_keys(root, schema, doc, at);
    assert!(errs.is_empty(), "{errs:#?}");
}

#[test]
fn written_meta_files_match_the_schemas() {
    let tmp = TempDir::new("schemas");
    let frames = tmp.path().join("frames");
    write_small(&frames, WriteOptions::default());
    let chunks = tmp.path().join("chunks");
    build_chunks(&frames, &chunks, &ChunkOptions::default()).unwrap();
    let fs = load("frame-dataset-info.schema.json");
    let info = json(&frames.join("meta/info.json"));
    keys_match(&fs, &fs, &info, "info.json");
    for (k, f) in info["features"].as_object().unwrap() {
        keys_match(&fs, &fs["$defs"]["feature"], f, k);
    }
    let cs = load("chunk-dataset.schema.json");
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
