//! Validation of a LeRobot v2.1 frame dataset (`codebase_version` "v2.1"): its info.json
//! keys, the three JSON Lines files, then the v3.0 checks run on the v2.1 view of
//! [`crate::v21::MetaV21::view`] (episode ranges, one data file per episode, every row's ids,
//! timestamps, finite values and images, video files and frames), the per-episode MP4 frame
//! counts, and `episodes_stats.jsonl` against stats recomputed from the rows.

use std::path::Path;

use serde_json::Value;

use crate::reader::{Dataset, ReadOptions, VideoFiles, VideoFrames};
use crate::v21::{self, MetaV21};

use super::frame::frame_plan;
use super::frame_episodes::{check_episode_rows, warn_unreferenced_data_files};
use super::frame_rows::scan_frame_rows;
use super::frame_stats::first_difference;
use super::info_json::check_features;
use super::videos::check_videos;
use super::{At, Check, Findings, ValidateOptions};

/// Stored per-episode `min`/`max`/`mean`/`std` may differ from the recomputed ones by this
/// much relative to `max(1, |recomputed|)`: LeRobot 0.3.x computes float32 columns in float32.
pub const V21_STATS_TOLERANCE: f64 = 1e-6;

/// Every check of the v2.1 dataset at `root` (`info` is its parsed info.json).
pub(super) fn validate_v21(root: &Path, info: &Value, options: &ValidateOptions, f: &mut Findings) {
    check_info_keys(info, f);
    let meta = match MetaV21::read(root) {
        Ok(m) => m,
        Err(e) => {
            f.error(
                Check::Layout,
                At::DATASET,
                format!("cannot read the v2.1 meta files: {e}"),
            );
            return;
        }
    };
    let ds = match meta.view(root) {
        Ok(ds) => ds,
        Err(e) => {
            f.error(Check::Episodes, At::DATASET, e.to_string());
            return;
        }
    };
    check_totals(&meta, f);
    check_features(ds.info(), f);
    let mut spans = check_episode_rows(&ds, f);
    spans.sort_by_key(|s| (s.from, s.episode));
    warn_unreferenced_data_files(&ds, f);
    let plan = frame_plan(ds.info(), None);
    scan_frame_rows(&ds, &plan, &mut spans, None, options, f);
    check_videos(&ds, ds.info(), None, options, f);
    check_video_frame_counts(&ds, f);
    check_episode_stats(&ds, &meta, f);
}

/// The keys LeRobot 0.3.x's `LeRobotDatasetMetadata` reads, with their types.
fn check_info_keys(v: &Value, f: &mut Findings) {
    let Some(obj) = v.as_object() else {
        f.error(
            Check::Info,
            At::DATASET,
            "info.json is not an object".into(),
        );
        return;
    };
    let mut need = |key: &str, ok: &dyn Fn(&Value) -> bool, what: &str| match obj.get(key) {
        None => f.error(Check::Info, At::DATASET, format!("info.json has no {key}")),
        Some(x) if !ok(x) => f.error(
            Check::Info,
            At::DATASET,
            format!("info.json {key} is {x}, expected {what}"),
        ),
        Some(_) => {}
    };
    let count = |x: &Value| x.as_u64().is_some();
    let positive = |x: &Value| x.as_u64().is_some_and(|n| n > 0);
    need(
        "codebase_version",
        &|x| x.as_str() == Some(v21::CODEBASE_VERSION),
        "\"v2.1\" (v2.0 datasets keep stats.json instead of episodes_stats.jsonl)",
    );
    need(
        "robot_type",
        &|x| x.is_null() || x.is_string(),
        "a string or null",
    );
    for key in [
        "total_episodes",
        "total_frames",
        "total_tasks",
        "total_videos",
        "total_chunks",
    ] {
        need(key, &count, "a non-negative integer");
    }
    need("chunks_size", &positive, "a positive integer");
    need("fps", &positive, "a positive integer");
    need("splits", &Value::is_object, "an object");
    need(
        "data_path",
        &|x| x.as_str().is_some_and(|s| s.contains("{episode_index")),
        "a template with {episode_index}",
    );
    need(
        "video_path",
        &|x| {
            x.is_null()
                || x.as_str()
                    .is_some_and(|s| s.contains("{episode_index") && s.contains("{video_key}"))
        },
        "null or a template with {video_key} and {episode_index}",
    );
    need("features", &Value::is_object, "an object");
}

/// info.json's totals against the JSON Lines files.
fn check_totals(meta: &MetaV21, f: &mut Findings) {
    let info = &meta.info;
    let n = meta.episodes.len() as u64;
    let frames: u64 = meta.episodes.iter().map(|e| e.length).sum();
    let videos = info
        .features
        .iter()
        .filter(|(_, x)| x.dtype == "video")
        .count() as u64;
    let checks = [
        (
            "total_episodes",
            info.total_episodes,
            n,
            "meta/episodes.jsonl has",
        ),
        (
            "total_frames",
            info.total_frames,
            frames,
            "the episodes' lengths add up to",
        ),
        (
            "total_tasks",
            info.total_tasks,
            meta.tasks.len() as u64,
            "meta/tasks.jsonl has",
        ),
        (
            "total_videos",
            info.total_videos,
            n * videos,
            "episodes × video features is",
        ),
        (
            "total_chunks",
            info.total_chunks,
            n.div_ceil(info.chunks_size),
            "the episodes fill",
        ),
    ];
    for (key, stored, want, what) in checks {
        if stored != want {
            f.error(
                Check::Totals,
                At::DATASET,
                format!("info.json {key} is {stored}, {what} {want}"),
            );
        }
    }
}

/// Each episode's MP4 holds exactly its frames (LeRobot 0.3.x decodes each episode's file
/// from 0 s; extra frames mean the file belongs to another episode).
fn check_video_frame_counts(ds: &Dataset, f: &mut Findings) {
    let mut files = VideoFiles::new(ds);
    for meta in ds.episodes() {
        for loc in &meta.videos {
            let path = files.path(loc);
            if !path.is_file() {
                // Reported here: check_videos stops at the first unreadable data file.
                f.error(
                    Check::Layout,
                    At::episode(meta.episode_index).on(&loc.key),
                    format!("video file {} of this episode is missing", path.display()),
                );
                continue;
            }
            // Files that do not open are reported by check_videos.
            let Ok(file) = files.open(loc) else { continue };
            if file.frames() as u64 != meta.length {
                f.error(
                    Check::Images,
                    At::episode(meta.episode_index).on(&loc.key),
                    format!(
                        "{}: {} frames, the episode has {}",
                        file.path().display(),
                        file.frames(),
                        meta.length
                    ),
                );
            }
        }
    }
}

/// `meta/episodes_stats.jsonl`: one line per episode, in order, each feature's stats equal
/// to the ones recomputed from its rows (counts exactly, the rest within
/// [`V21_STATS_TOLERANCE`]; cameras only warn, LeRobot computes a video's stats from the
/// frames before encoding).
fn check_episode_stats(ds: &Dataset, meta: &MetaV21, f: &mut Findings) {
    if meta.stats.len() != meta.episodes.len() {
        f.error(
            Check::Stats,
            At::DATASET,
            format!(
                "meta/episodes_stats.jsonl has {} lines, meta/episodes.jsonl {}",
                meta.stats.len(),
                meta.episodes.len()
            ),
        );
    }
    let mut videos = VideoFiles::new(ds);
    let reader = ds.read_episodes(ReadOptions {
        images: true,
        videos: VideoFrames::Skip,
    });
    for ep in reader {
        let ep = match ep {
            Ok(ep) => ep,
            Err(e) => {
                f.info(
                    Check::Stats,
                    At::DATASET,
                    format!("episodes_stats not compared past this point: {e}"),
                );
                return;
            }
        };
        let at = At::episode(ep.episode_index);
        let Some(m) = ds
            .episodes()
            .iter()
            .find(|m| m.episode_index == ep.episode_index)
        else {
            continue;
        };
        let Some(stored) = meta
            .stats
            .iter()
            .find(|s| s.episode_index == ep.episode_index)
        else {
            f.error(
                Check::Stats,
                at,
                "meta/episodes_stats.jsonl has no line for this episode".into(),
            );
            continue;
        };
        let computed = match v21::episode_stats(ds, &ep, m, &mut videos) {
            Ok(c) => c,
            Err(e) => {
                f.info(Check::Stats, at, format!("stats not recomputed: {e}"));
                continue;
            }
        };
        for (key, want) in &computed.0 {
            let want = &serde_json::to_value(want).unwrap_or_default();
            let image = ds.info().features.get(key).is_some_and(|x| x.is_camera());
            let Some(got) = stored.stats.get(key) else {
                f.error(
                    Check::Stats,
                    at.on(key),
                    format!("meta/episodes_stats.jsonl has no stats of {key}"),
                );
                continue;
            };
            let diff = first_difference(got, want, |stat, _, (a, b)| {
                stat != "count" && (a - b).abs() <= V21_STATS_TOLERANCE * b.abs().max(1.0)
            });
            if let Some(m) = diff {
                let message =
                    format!("meta/episodes_stats.jsonl differs from the recomputed stats: {m}");
                if image {
                    f.warn(Check::Stats, at.on(key), message);
                } else {
                    f.error(Check::Stats, at.on(key), message);
                }
            }
        }
        for key in stored.stats.keys() {
            let key = key.to_string();
            if ds.info().features.get(&key).is_none() {
                f.warn(
                    Check::Stats,
                    at.on(&key),
                    format!("meta/episodes_stats.jsonl has stats of {key}, which is no feature"),
                );
            }
        }
    }
}
