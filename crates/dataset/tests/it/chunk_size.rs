//! The chunk dataset's size against the frame dataset's: overlapping action windows must
//! compress against each other (docs/chunk-dataset.md, "Size").

#![allow(clippy::unwrap_used)]

use crate::common::TempDir;
use crate::support::*;
use quovla_dataset::*;

#[test]
fn chunk_dataset_is_at_most_twice_the_frame_state_and_actions() {
    let tmp = TempDir::new("chunk-size");
    let frames = tmp.path().join("frames");
    // 20 episodes × 300 frames, 7-d state and action: smooth motion + noise + gripper.
    write_robot(&frames, 20, |_| 300, 7);
    let chunks = tmp.path().join("chunks");
    let summary = build_chunks(&frames, &chunks, &ChunkOptions::default()).unwrap();
    assert_eq!(summary.rows, 6000);
    let frame_bytes = frame_state_action_bytes(&frames);
    let mut columns = std::collections::BTreeMap::new();
    for f in &summary.data_files {
        for (k, v) in chunk::parquet_column_bytes(&chunks.join(f)).unwrap() {
            *columns.entry(k).or_insert(0u64) += v;
        }
    }
    let rows = summary.rows as f64;
    eprintln!(
        "frame state+action: {frame_bytes} B ({:.1} B/row); chunk files: {} B ({:.1} B/row); ratio {:.3}",
        frame_bytes as f64 / rows,
        summary.data_bytes,
        summary.data_bytes as f64 / rows,
        summary.data_bytes as f64 / frame_bytes as f64
    );
    for (k, v) in &columns {
        eprintln!("  {k}: {v} B ({:.2} B/row)", *v as f64 / rows);
    }
    // The whole data files (every column, footers included), not just the action column.
    assert!(
        summary.data_bytes <= 2 * frame_bytes,
        "chunk dataset {} B > 2 × frame state+action {} B",
        summary.data_bytes,
        frame_bytes
    );
}
