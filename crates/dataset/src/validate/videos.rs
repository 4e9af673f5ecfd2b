//! Video features: every MP4 an episode points to opens, each episode's range lies inside its
//! file, and the frame at each row's timestamp (`from_timestamp + timestamp`) is found within
//! LeRobot's tolerance and decodes (every frame with `--deep`, LeRobot's stats sample
//! otherwise); the decoded sample feeds the stats recomputation.

use std::collections::HashSet;
use std::path::PathBuf;

use crate::layout::Info;
use crate::reader::{Dataset, ReadOptions, VideoFiles};
use crate::restats::StatsAccumulator;
use crate::stats;

use super::{At, Check, Findings, ValidateOptions};

/// Checks and decodes the video features of `ds`; one finding per file that cannot be used,
/// one per episode otherwise (the first problem of the episode).
pub(super) fn check_videos(
    ds: &Dataset,
    info: &Info,
    mut acc: Option<&mut StatsAccumulator>,
    options: &ValidateOptions,
    f: &mut Findings,
) {
    let features: Vec<(&str, u32, u32)> = info.video_features().collect();
    if features.is_empty() {
        return;
    }
    let mut files = VideoFiles::new(ds);
    // Files that could not be opened: reported once, their episodes skipped.
    let mut unusable: HashSet<PathBuf> = HashSet::new();
    let metas = ds.episodes();
    for ep in ds.read_episodes(ReadOptions {
        images: false,
        ..Default::default()
    }) {
        let ep = match ep {
            Ok(ep) => ep,
            // The row scan reports unreadable data files.
            Err(_) => return,
        };
        let Some(meta) = metas.iter().find(|m| m.episode_index == ep.episode_index) else {
            continue;
        };
        for &(key, width, height) in &features {
            let at = At::episode(ep.episode_index).on(key);
            let Some(loc) = meta.videos.iter().find(|v| v.key == key) else {
                continue;
            };
            let path = files.path(loc);
            if unusable.contains(&path) {
                continue;
            }
            let file = match files.open(loc) {
                Ok(file) => file,
                Err(e) => {
                    f.error(Check::Images, At::feature(key), e.to_string());
                    unusable.insert(path);
                    continue;
                }
            };
            if (file.track().width, file.track().height) != (width, height) {
                f.error(
                    Check::Images,
                    at,
                    format!(
                        "{}: {}×{} video, info.json says {width}×{height}",
                        path.display(),
                        file.track().width,
                        file.track().height
                    ),
                );
                continue;
            }
            let end = file.duration_s();
            if loc.to_timestamp > end + quovla_video::DEFAULT_TOLERANCE_S
                || loc.from_timestamp < 0.0
                || loc.from_timestamp > loc.to_timestamp
            {
                f.error(
                    Check::Timestamps,
                    at,
                    format!(
                        "{}: the episode's range {:.6}–{:.6} s is not inside the file's 0–{end:.6} s",
                        path.display(),
                        loc.from_timestamp,
                        loc.to_timestamp
                    ),
                );
                continue;
            }
            let picks = stats::sample_indices(ep.len());
            let rows: Vec<usize> = if options.deep {
                (0..ep.len()).collect()
            } else {
                picks.clone()
            };
            let times: Vec<f64> = rows
                .iter()
                .map(|&i| loc.from_timestamp + f64::from(ep.timestamps[i]))
                .collect();
            let frames = match file.frames_at(&times, quovla_video::DEFAULT_TOLERANCE_S) {
                Ok(frames) => frames,
                Err(e) => {
                    f.error(Check::Images, at, e.to_string());
                    continue;
                }
            };
            if let Some(acc) = acc.as_deref_mut() {
                if let Some(i) = acc.position(key) {
                    for (row, rgb) in rows.iter().zip(&frames) {
                        if picks.binary_search(row).is_ok() {
                            acc.add_image_rgb(i, rgb, width as usize, height as usize);
                        }
                    }
                }
            }
        }
    }
}
