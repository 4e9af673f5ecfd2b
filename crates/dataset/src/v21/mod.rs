//! LeRobot v2.1, the layout LeRobot 0.3.x reads and writes (and so openpi's training code,
//! which pins such a LeRobot): [`export_v21`] writes one from a v3.0 dataset, [`MetaV21`]
//! reads one, and `validate` checks one (`crate::validate`, by `codebase_version`).
//!
//! ```text
//! DIR/
//!   meta/info.json             codebase_version v2.1, total_videos, total_chunks, chunks_size …
//!   meta/episodes.jsonl        {"episode_index": 0, "tasks": ["…"], "length": 120}
//!   meta/tasks.jsonl           {"task_index": 0, "task": "…"}
//!   meta/episodes_stats.jsonl  {"episode_index": 0, "stats": {feature: {min, max, mean, std, count}}}
//!   data/chunk-000/episode_000000.parquet               one file per episode
//!   videos/chunk-000/{key}/episode_000000.mp4           one file per episode and video feature
//! ```
//!
//! Names, key orders and value shapes are those of `lerobot/datasets/utils.py` and
//! `compute_stats.py` of LeRobot 0.3.3 (the last 0.3.x); docs/dataset-layout.md ("LeRobot
//! v2.1") lists every difference from v3.0.

mod episode_stats;
mod export;
mod meta;

pub(crate) use episode_stats::episode_stats;
pub use export::{export_v21, ExportOptions, ExportSummary};
pub use meta::{v21_path, EpisodeLine, FiveStats, InfoV21, MetaV21, Ordered, StatsLine, TaskLine};

/// `codebase_version` of the layout.
pub const CODEBASE_VERSION: &str = "v2.1";
/// LeRobot's `DEFAULT_CHUNK_SIZE`: episodes per chunk folder.
pub const DEFAULT_CHUNK_SIZE: u32 = 1000;
/// LeRobot 0.3.x's `DEFAULT_PARQUET_PATH`.
pub const DEFAULT_DATA_PATH: &str =
    "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet";
/// LeRobot 0.3.x's `DEFAULT_VIDEO_PATH`.
pub const DEFAULT_VIDEO_PATH: &str =
    "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4";
/// `EPISODES_PATH`.
pub const EPISODES_PATH: &str = "meta/episodes.jsonl";
/// `TASKS_PATH`.
pub const TASKS_PATH: &str = "meta/tasks.jsonl";
/// `EPISODES_STATS_PATH`.
pub const EPISODES_STATS_PATH: &str = "meta/episodes_stats.jsonl";

/// The `codebase_version` of the dataset at `root` (`None` without a readable info.json).
pub fn codebase_version(root: &std::path::Path) -> Option<String> {
    let bytes = std::fs::read(crate::layout::join(root, crate::layout::INFO_PATH)).ok()?;
    let v: serde_json::Value = serde_json::from_slice(&bytes).ok()?;
    v.get("codebase_version")?.as_str().map(str::to_owned)
}

/// The LeRobot layout an output is written in (`--lerobot-version`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum LeRobotVersion {
    /// v3.0: LeRobot 0.4.x (quovla's own format, the default).
    #[default]
    V30,
    /// v2.1: LeRobot 0.3.x and openpi's pinned LeRobot.
    V21,
}

impl std::str::FromStr for LeRobotVersion {
    type Err = String;

    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s.trim().trim_start_matches('v') {
            "3.0" | "3" => Ok(LeRobotVersion::V30),
            "2.1" => Ok(LeRobotVersion::V21),
            _ => Err(format!(
                "LeRobot version {s:?}: quovla writes 3.0 (LeRobot 0.4.x, the default) and 2.1 (LeRobot 0.3.x, openpi); not 2.0 or older"
            )),
        }
    }
}

impl std::fmt::Display for LeRobotVersion {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            LeRobotVersion::V30 => "3.0",
            LeRobotVersion::V21 => "2.1",
        })
    }
}

#[cfg(test)]
mod tests;
