//! The frame dataset of quovla, in the LeRobot v3.0 layout, so that lerobot's
//! `LeRobotDataset("local/x", root=DIR)` loads it unchanged, offline.
//!
//! ```text
//! DIR/
//!   meta/info.json                          codebase_version v3.0, fps, features, totals
//!   meta/stats.json                         per feature: min max mean std count q01 q10 q50 q90 q99
//!   meta/tasks.parquet                      task (pandas index) -> task_index
//!   meta/episodes/chunk-000/file-000.parquet   one row per episode (+ per-episode stats)
//!   data/chunk-NNN/file-NNN.parquet         one row per frame, one row group per episode
//!   videos/{key}/chunk-NNN/file-NNN.mp4     video cameras: many episodes per file
//! ```
//!
//! [`v21`] writes the older LeRobot v2.1 layout from such a dataset (one Parquet file and
//! one MP4 per episode, JSON Lines meta; what openpi's pinned LeRobot reads) and reads it
//! back for `validate`.
//!
//! [`DatasetWriter`] builds a dataset in a temporary folder beside the target and renames it
//! into place when [`DatasetWriter::finish`] succeeds, so a target is never half written;
//! the same inputs give byte-identical files. [`Dataset`] reads ours and LeRobot's own v3.0
//! datasets (Parquet-stored features, and video features decoded from their MP4 files through
//! `quovla-video`). `docs/dataset-layout.md`
//! describes every file and column and the choices made where LeRobot leaves room.
//!
//! ```no_run
//! use quovla_dataset::*;
//! # fn main() -> Result<()> {
//! let spec = DatasetSpec {
//!     fps: 10,
//!     robot_type: Some("panda".into()),
//!     state: Some(VectorFeature::state(["x", "y"])),
//!     action: Some(VectorFeature::action(["vx", "vy"])),
//!     extra: vec![],
//!     cameras: vec![],
//! };
//! let mut w = DatasetWriter::create("out/ds".as_ref(), spec, WriteOptions::default())?;
//! w.write_episode(&Episode {
//!     task: "push the block".into(),
//!     timestamps: vec![0.0, 0.1],
//!     state: vec![0.0, 0.0, 0.1, 0.0],
//!     action: vec![1.0, 0.0, 1.0, 0.0],
//!     ..Default::default()
//! })?;
//! w.finish()?;
//! let ds = Dataset::open("out/ds".as_ref())?;
//! for ep in ds.read_episodes(ReadOptions::default()) {
//!     let ep = ep?;
//!     assert_eq!(ep.state().map(|s| s.dim), Some(2));
//! }
//! # Ok(())
//! # }
//! ```

pub mod chunk;
pub mod columns;
mod error;
pub mod layout;
mod merge;
mod reader;
pub mod restats;
mod schema;
mod sha256;
mod spec;
pub mod stats;
mod sync_report;
pub mod v21;
pub mod validate;
mod writer;

pub use chunk::{
    build_chunks, ChunkDataset, ChunkError, ChunkInfo, ChunkOptions, ChunkSummary, Split,
    StatsSource,
};
pub use error::{Error, Result};
pub use layout::{FeatureInfo, Features, Info};
pub use merge::{merge, MergeSummary};
pub use reader::{
    Dataset, EpisodeData, EpisodeMeta, EpisodeReader, ImageData, ReadOptions, VectorData,
    VideoFrames, VideoLocation,
};
pub use restats::{compute_stats, restats, DatasetStats, RestatsSummary, NORM_STATS_PATH};
pub use sha256::sha256_hex;
pub use spec::{
    CameraFeature, DatasetSpec, Episode, ImageFormat, VectorFeature, WriteOptions, ACTION_KEY,
    IMAGE_KEY_PREFIX, STATE_KEY,
};
pub use sync_report::{SyncReportFile, SYNC_REPORT_PATH};
pub use v21::{export_v21, ExportOptions, ExportSummary, LeRobotVersion};
pub use validate::{validate, Check, DatasetKind, Finding, Report, Severity, ValidateOptions};
pub use writer::{DatasetSummary, DatasetWriter, EpisodeIndex};
