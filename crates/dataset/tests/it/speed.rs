//! Throughput of chunk building and validation on a synthetic 100k-frame dataset: a
//! measurement, not a test (DESIGN §8: speed is measured, never asserted). Run with
//! `cargo test --release -p quovla-dataset --test it speed:: -- --ignored --nocapture`.

#![allow(clippy::unwrap_used)]

use std::time::Instant;

use crate::common::TempDir;
use quovla_dataset::*;

#[test]
#[ignore = "a measurement; run it in release with --ignored --nocapture"]
fn chunk_and_validate_100k_frames() {
    let tmp = TempDir::new("speed");
    let frames = tmp.path().join("frames");
    // 200 episodes × 500 frames, 7-d state and action, no cameras.
    crate::support::write_robot(&frames, 200, |_| 500, 7);
    let chunks = tmp.path().join("chunks");
    let t = Instant::now();
    let s = build_chunks(&frames, &chunks, &ChunkOptions::default()).unwrap();
    let chunk_s = t.elapsed().as_secs_f64();
    assert_eq!(s.rows, 100_000);
    let t = Instant::now();
    let fr = validate(&frames, &ValidateOptions::default());
    let frame_s = t.elapsed().as_secs_f64();
    assert!(fr.is_ok(), "{:#?}", fr.findings);
    let t = Instant::now();
    let cr = validate(&chunks, &ValidateOptions::default());
    let chunk_v_s = t.elapsed().as_secs_f64();
    assert!(cr.is_ok(), "{:#?}", cr.findings);
    let frame_bytes = crate::support::frame_state_action_bytes(&frames);
    eprintln!(
        "100000 rows: chunk {chunk_s:.2} s ({:.0} rows/s); validate frame {frame_s:.2} s ({:.0} rows/s); \
         validate chunk (with source) {chunk_v_s:.2} s ({:.0} rows/s); chunk data {:.1} B/row, \
         frame state+action {:.1} B/row",
        1e5 / chunk_s,
        1e5 / frame_s,
        1e5 / chunk_v_s,
        s.data_bytes as f64 / 1e5,
        frame_bytes as f64 / 1e5
    );
}
