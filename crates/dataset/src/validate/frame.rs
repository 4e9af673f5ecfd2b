//! Validation of a frame dataset (LeRobot v3.0): the order of the passes, and what they
//! share: the episodes as the row scan sees them ([`Span`]) and the columns it reads
//! ([`FramePlan`]).

use std::path::Path;

use crate::layout::{self, Info};
use crate::reader::Dataset;
use crate::restats::StatsAccumulator;

use super::frame_episodes::check_episode_table;
use super::frame_rows::scan_frame_rows;
use super::frame_stats::{compare_stats, stats_pass2};
use super::info_json::{check_features, check_info_json};
use super::videos::check_videos;
use super::{At, Check, Findings, ValidateOptions};

/// One episode of the episodes table as the row scan sees it.
pub(super) struct Span {
    /// Its `episode_index`.
    pub(super) episode: u64,
    /// `dataset_from_index`: its first global row.
    pub(super) from: u64,
    /// `dataset_to_index`: one past its last global row.
    pub(super) to: u64,
    /// Its task's `task_index`, when the task is in the task table.
    pub(super) task: Option<i64>,
    /// `(chunk, file)` of the data file the table puts it in.
    pub(super) file: (u64, u64),
    /// Rows of it found so far.
    pub(super) seen: u64,
    /// LeRobot's stats sample of its frames, computed at its first image.
    pub(super) samples: Option<Vec<usize>>,
    /// Whether rows of it were already found outside its data file (reported once).
    pub(super) file_reported: bool,
}

/// Columns the row scan reads, by role.
pub(super) struct FramePlan {
    /// Float vector features: key, dimension.
    pub(super) vectors: Vec<(String, usize)>,
    /// Image features: key, shape.
    pub(super) images: Vec<(String, Vec<u64>)>,
    /// The stats accumulator's position of `timestamp` (`usize::MAX` without one).
    pub(super) timestamp: usize,
    /// The stats accumulator's position of each vector feature.
    pub(super) vector_acc: Vec<Option<usize>>,
    /// The stats accumulator's position of each image feature.
    pub(super) image_acc: Vec<Option<usize>>,
    /// `frame_index`, `episode_index`, `index`, `task_index` and their positions.
    pub(super) int_acc: Vec<(String, Option<usize>)>,
}

/// Every check of the frame dataset at `root`: info.json, the episodes table, one scan of
/// all rows (which also feeds the stats), the stats' second pass, and the stored stats.
pub(super) fn validate_frame(root: &Path, options: &ValidateOptions, f: &mut Findings) {
    let info_path = layout::join(root, layout::INFO_PATH);
    match std::fs::read(&info_path).map(|b| serde_json::from_slice::<serde_json::Value>(&b)) {
        Ok(Ok(v)) => {
            // LeRobot v2.x: its own meta files, then the shared row and video checks.
            if v["codebase_version"]
                .as_str()
                .is_some_and(|c| c.starts_with("v2."))
            {
                super::v21::validate_v21(root, &v, options, f);
                return;
            }
            check_info_json(&v, f)
        }
        Ok(Err(e)) => {
            f.error(
                Check::Info,
                At::DATASET,
                format!("{}: invalid JSON: {e}", info_path.display()),
            );
            return;
        }
        Err(e) => {
            f.error(
                Check::Layout,
                At::DATASET,
                format!("{}: {e}", info_path.display()),
            );
            return;
        }
    }
    let ds = match Dataset::open(root) {
        Ok(ds) => ds,
        Err(e) => {
            f.error(
                Check::Layout,
                At::DATASET,
                format!("cannot open the dataset: {e}"),
            );
            return;
        }
    };
    let info = ds.info().clone();
    check_features(&info, f);
    let ours = ds.episodes().iter().any(|e| e.metadata.is_some());
    let mut spans = check_episode_table(&ds, f);
    let mut acc = match StatsAccumulator::for_info(&info) {
        Ok(a) => Some(a),
        Err(e) => {
            f.info(
                Check::Stats,
                At::DATASET,
                format!("stats not recomputed: {e}"),
            );
            None
        }
    };
    let plan = frame_plan(&info, acc.as_ref());
    scan_frame_rows(&ds, &plan, &mut spans, acc.as_mut(), options, f);
    check_videos(&ds, &info, acc.as_mut(), options, f);
    if let Some(mut acc) = acc {
        acc.start_pass2();
        stats_pass2(&ds, &plan, &mut acc);
        compare_stats(&ds, acc.finish(), ours, f);
    }
}

/// Which columns the row scan reads, and where each goes in the stats accumulator.
pub(super) fn frame_plan(info: &Info, acc: Option<&StatsAccumulator>) -> FramePlan {
    let pos = |k: &str| acc.and_then(|a| a.position(k));
    let mut plan = FramePlan {
        vectors: vec![],
        images: vec![],
        timestamp: 0,
        vector_acc: vec![],
        image_acc: vec![],
        int_acc: vec![],
    };
    for (key, feat) in info.features.iter() {
        if layout::DEFAULT_FEATURE_KEYS.contains(&key) {
            continue;
        }
        match feat.dtype.as_str() {
            "float32" | "float64" if feat.shape.len() == 1 => {
                plan.vectors.push((key.to_string(), feat.shape[0] as usize));
                plan.vector_acc.push(pos(key));
            }
            "image" => {
                plan.images.push((key.to_string(), feat.shape.clone()));
                plan.image_acc.push(pos(key));
            }
            _ => {}
        }
    }
    plan.timestamp = pos("timestamp").unwrap_or(usize::MAX);
    for k in &layout::DEFAULT_FEATURE_KEYS[1..] {
        plan.int_acc.push((k.to_string(), pos(k)));
    }
    plan
}

/// `(chunk, file)` of every data file the episodes point to, in path order.
pub(super) fn file_ids(ds: &Dataset) -> Vec<(u64, u64)> {
    let mut ids: Vec<(u64, u64)> = ds
        .episodes()
        .iter()
        .map(|e| (e.data_chunk_index, e.data_file_index))
        .collect();
    ids.sort_unstable();
    ids.dedup();
    ids
}
