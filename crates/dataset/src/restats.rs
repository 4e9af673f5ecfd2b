//! Recomputing a frame dataset's statistics from its data files (`quovla stats`), and the
//! openpi `norm_stats.json` derived from them.
//!
//! The numbers are the writer's (docs/dataset-layout.md, "meta/stats.json"): float columns
//! through `quovla-stats`' two exact passes, integer columns as runs, cameras from LeRobot's
//! sampled frames into exact 256-bin histograms. Every result is a function of the multiset
//! of values only, so for a dataset our writer wrote, the recomputed `meta/stats.json` is
//! byte-identical to the one it wrote (the `restats` tests check it). [`StatsAccumulator`]
//! is the one place that turns values into stats outside the writer; the validator feeds it
//! from its own row scan.

use std::path::{Path, PathBuf};

use quovla_stats::{OpenpiNormStats, OpenpiNormStatsFile};

use crate::error::{Error, Result};
use crate::layout::{self, Info};
use crate::reader::{Dataset, ReadOptions};
use crate::spec::{ACTION_KEY, STATE_KEY};
use crate::stats::{self, FeatureStats, ImageStats, IntStats};

/// `norm_stats.json` inside `meta/`, beside LeRobot's `stats.json` (openpi keeps it in its
/// assets folder; a dataset-local copy lets a trainer find it without a config).
pub const NORM_STATS_PATH: &str = "meta/norm_stats.json";

/// What kind of accumulator a feature needs, from its `info.json` entry.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StatsKind {
    /// float32/float64 vector or scalar (including `timestamp`): exact two passes.
    Float,
    /// int64 columns: runs.
    Int,
    /// `image` cameras: histograms of sampled frames.
    Image,
}

impl StatsKind {
    /// The kind for an `info.json` dtype, `None` for features we keep no stats for
    /// (`video`, strings, ...).
    pub fn of(dtype: &str, shape: &[u64]) -> Option<StatsKind> {
        match dtype {
            "float32" | "float64" if shape.len() == 1 => Some(StatsKind::Float),
            "int64" | "int32" | "int16" | "int8" | "uint8" | "uint16" | "uint32" | "uint64"
                if shape == [1] =>
            {
                Some(StatsKind::Int)
            }
            "image" | "video" => Some(StatsKind::Image),
            _ => None,
        }
    }
}

enum Acc {
    Float {
        dim: usize,
        pass1: Box<quovla_stats::Pass1>,
        pass2: Option<Box<quovla_stats::Pass2>>,
        /// The first error (non-finite values, a shape mismatch): no stats for this feature.
        failed: Option<String>,
    },
    Int {
        stats: IntStats,
        failed: Option<String>,
    },
    Image {
        stats: ImageStats,
        failed: Option<String>,
    },
}

/// Dataset-wide stats of a list of features, fed episode by episode.
///
/// Pass 1: [`add_floats`](Self::add_floats), [`add_ints`](Self::add_ints),
/// [`add_image`](Self::add_image) / [`add_image_stats`](Self::add_image_stats); then
/// [`start_pass2`](Self::start_pass2) and [`add_floats_pass2`](Self::add_floats_pass2)
/// with the same float values again (any order); then [`finish`](Self::finish).
/// A feature whose values cannot be summarized (NaN, a frame that does not decode) is
/// reported by `finish` instead of failing the others.
pub struct StatsAccumulator {
    keys: Vec<String>,
    accs: Vec<Acc>,
}

impl std::fmt::Debug for StatsAccumulator {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("StatsAccumulator")
            .field("keys", &self.keys)
            .finish_non_exhaustive()
    }
}

/// The stats of every feature that has them, in `info.json` order.
#[derive(Debug, Clone, PartialEq)]
pub struct DatasetStats {
    /// `(feature key, is an image, stats)`.
    pub features: Vec<(String, bool, FeatureStats)>,
    /// Features whose stats could not be computed, with the reason.
    pub failed: Vec<(String, String)>,
}

impl StatsAccumulator {
    /// An accumulator for `(key, kind, dim)` features (dim: values per frame of float
    /// features, ignored otherwise).
    pub fn new(features: &[(String, StatsKind, usize)]) -> Result<StatsAccumulator> {
        let mut accs = Vec::with_capacity(features.len());
        for (key, kind, dim) in features {
            accs.push(match kind {
                StatsKind::Float => Acc::Float {
                    dim: *dim,
                    pass1: Box::new(
                        quovla_stats::Pass1::new(*dim)
                            .map_err(|e| Error::Spec(format!("stats of {key}: {e}")))?,
                    ),
                    pass2: None,
                    failed: None,
                },
                StatsKind::Int => Acc::Int {
                    stats: IntStats::default(),
                    failed: None,
                },
                StatsKind::Image => Acc::Image {
                    stats: ImageStats::default(),
                    failed: None,
                },
            });
        }
        Ok(StatsAccumulator {
            keys: features.iter().map(|(k, _, _)| k.clone()).collect(),
            accs,
        })
    }

    /// The accumulator for every feature of `info` that has stats.
    pub fn for_info(info: &Info) -> Result<StatsAccumulator> {
        StatsAccumulator::new(&stats_features(info))
    }

    /// Position of `key` among the features.
    pub fn position(&self, key: &str) -> Option<usize> {
        self.keys.iter().position(|k| k == key)
    }

    /// Pass 1: `rows × dim` values of float feature `i`, row-major. A refused batch (NaN,
    /// ±inf, a ragged length) disables the feature's stats and is returned, so a caller
    /// that knows where the rows come from can say where the bad value is.
    pub fn add_floats(&mut self, i: usize, values: &[f32]) -> Result<(), quovla_stats::StatsError> {
        if let Some(Acc::Float {
            pass1,
            failed: failed @ None,
            ..
        }) = self.accs.get_mut(i)
        {
            if let Err(e) = pass1.update(values) {
                *failed = Some(match &e {
                    quovla_stats::StatsError::NonFinite { .. } => {
                        "it holds NaN or ±inf values".to_string()
                    }
                    other => other.to_string(),
                });
                return Err(e);
            }
        }
        Ok(())
    }

    /// Pass 1: the values of integer feature `i` (compressed into runs: an index column of
    /// one episode is one run).
    pub fn add_ints(&mut self, i: usize, values: &[i64]) {
        if let Some(Acc::Int {
            stats,
            failed: failed @ None,
        }) = self.accs.get_mut(i)
        {
            // The closed-form sums of `IntStats` are exact in i128 only for values of
            // moderate size; an id beyond ±2^31 is damage, not data.
            if let Some(v) = values.iter().find(|v| v.unsigned_abs() > INT_LIMIT) {
                *failed = Some(format!("value {v} is beyond ±2^31"));
                return;
            }
            add_int_values(stats, values);
        }
    }

    /// Pass 1: one sampled camera frame of image feature `i`, decoded to RGB8 now. A frame
    /// that does not decode disables the feature's stats (the reason is in
    /// [`DatasetStats::failed`]).
    pub fn add_image(&mut self, i: usize, bytes: &[u8]) -> std::result::Result<(), String> {
        let Some(Acc::Image { stats, failed }) = self.accs.get_mut(i) else {
            return Ok(());
        };
        match stats::decode_rgb(bytes) {
            Ok((rgb, w, h)) => {
                stats.add_frame(&rgb, w, h);
                Ok(())
            }
            Err(e) => {
                if failed.is_none() {
                    *failed = Some(e.clone());
                }
                Err(e)
            }
        }
    }

    /// Pass 1: an already decoded frame (RGB8, `w × h`) of image feature `i`.
    pub fn add_image_rgb(&mut self, i: usize, rgb: &[u8], w: usize, h: usize) {
        if let Some(Acc::Image { stats, .. }) = self.accs.get_mut(i) {
            stats.add_frame(rgb, w, h);
        }
    }

    /// Marks feature `i` as not summarizable (e.g. a sampled frame was unreadable).
    pub fn fail(&mut self, i: usize, reason: String) {
        if let Some(
            Acc::Float { failed, .. } | Acc::Image { failed, .. } | Acc::Int { failed, .. },
        ) = self.accs.get_mut(i)
        {
            failed.get_or_insert(reason);
        }
    }

    /// Pass 1: a finished accumulator of image feature `i` (e.g. one episode's).
    pub fn add_image_stats(&mut self, i: usize, other: &ImageStats) {
        if let Some(Acc::Image { stats, .. }) = self.accs.get_mut(i) {
            stats.merge(other);
        }
    }

    /// Ends pass 1 of the float features.
    pub fn start_pass2(&mut self) {
        for (key, acc) in self.keys.iter().zip(&mut self.accs) {
            if let Acc::Float {
                pass1,
                pass2,
                failed: failed @ None,
                ..
            } = acc
            {
                match quovla_stats::Pass2::new(pass1) {
                    Ok(p) => *pass2 = Some(Box::new(p)),
                    Err(e) => *failed = Some(format!("{key}: {e}")),
                }
            }
        }
    }

    /// Whether float feature `i` still needs its pass-2 values.
    pub fn wants_pass2(&self, i: usize) -> bool {
        matches!(
            self.accs.get(i),
            Some(Acc::Float {
                pass2: Some(_),
                failed: None,
                ..
            })
        )
    }

    /// Pass 2: the same values of float feature `i` again.
    pub fn add_floats_pass2(&mut self, i: usize, values: &[f32]) {
        if let Some(Acc::Float {
            pass2: Some(p),
            failed: failed @ None,
            ..
        }) = self.accs.get_mut(i)
        {
            if let Err(e) = p.update(values) {
                *failed = Some(e.to_string());
            }
        }
    }

    /// Values per frame of float feature `i`.
    pub fn dim(&self, i: usize) -> Option<usize> {
        match self.accs.get(i) {
            Some(Acc::Float { dim, .. }) => Some(*dim),
            _ => None,
        }
    }

    /// The stats, in feature order; features without values are left out (as the writer
    /// leaves them out), features that failed are listed in [`DatasetStats::failed`].
    pub fn finish(self) -> DatasetStats {
        let mut out = DatasetStats {
            features: Vec::new(),
            failed: Vec::new(),
        };
        for (key, acc) in self.keys.into_iter().zip(self.accs) {
            match acc {
                Acc::Float {
                    failed: Some(why), ..
                }
                | Acc::Image {
                    failed: Some(why), ..
                }
                | Acc::Int {
                    failed: Some(why), ..
                } => out.failed.push((key, why)),
                Acc::Float {
                    pass2: Some(p2), ..
                } => match p2.finish() {
                    Ok(s) => out.features.push((key, false, FeatureStats::from(s))),
                    Err(e) => out.failed.push((key, e.to_string())),
                },
                Acc::Float { pass1, .. } => {
                    if pass1.count() > 0 {
                        out.failed.push((key, "pass 2 was not run".into()));
                    }
                }
                Acc::Int { stats: s, .. } => {
                    if let Some(f) = s.finish() {
                        out.features.push((key, false, f));
                    }
                }
                Acc::Image { stats, .. } => {
                    if let Some(f) = stats.finish() {
                        out.features.push((key, true, f));
                    }
                }
            }
        }
        out
    }
}

/// Largest integer magnitude summarized (see [`StatsAccumulator::add_ints`]).
const INT_LIMIT: u64 = 1 << 31;

/// Adds integer values as runs: constant stretches become `(v, 1, count)`, stretches
/// counting up by one become `(start, len, 1)`.
fn add_int_values(s: &mut IntStats, v: &[i64]) {
    let mut i = 0;
    while i < v.len() {
        let start = v[i];
        let mut j = i + 1;
        while j < v.len() && v[j] == start {
            j += 1;
        }
        if j - i > 1 {
            s.add_run(start, 1, (j - i) as u64);
            i = j;
            continue;
        }
        while j < v.len() && v[j - 1].checked_add(1) == Some(v[j]) {
            j += 1;
        }
        s.add_run(start, (j - i) as u64, 1);
        i = j;
    }
}

/// `(key, kind, dim)` of every feature of `info` that gets stats, in `info.json` order.
pub fn stats_features(info: &Info) -> Vec<(String, StatsKind, usize)> {
    info.features
        .iter()
        .filter_map(|(key, f)| {
            StatsKind::of(&f.dtype, &f.shape).map(|kind| {
                let dim = f.shape.first().copied().unwrap_or(1).max(1) as usize;
                (key.to_string(), kind, dim)
            })
        })
        .collect()
}

impl DatasetStats {
    /// The stats of `key`.
    pub fn get(&self, key: &str) -> Option<&FeatureStats> {
        self.features
            .iter()
            .find(|(k, _, _)| k == key)
            .map(|(_, _, s)| s)
    }

    /// `meta/stats.json` as the writer writes it (keys sorted, 4-space indent, final
    /// newline). `keep` supplies entries for features without recomputed stats (a foreign
    /// dataset's video features), copied unchanged.
    pub fn to_stats_json(&self, keep: &serde_json::Map<String, serde_json::Value>) -> Vec<u8> {
        let mut m = keep.clone();
        for (key, image, s) in &self.features {
            m.insert(key.clone(), s.to_json(*image));
        }
        layout::to_pretty_json(&serde_json::Value::Object(m))
    }

    /// openpi's `norm_stats.json` content (`state` from `observation.state`, `actions` from
    /// `action`); `None` when the dataset has neither.
    pub fn norm_stats(&self) -> Option<OpenpiNormStatsFile> {
        norm_stats_from(self.get(STATE_KEY), self.get(ACTION_KEY))
    }
}

/// openpi's `norm_stats.json` from the state and action stats (either may be absent).
pub fn norm_stats_from(
    state: Option<&FeatureStats>,
    action: Option<&FeatureStats>,
) -> Option<OpenpiNormStatsFile> {
    let entry = |s: &FeatureStats| OpenpiNormStats {
        mean: s.mean.clone(),
        std: s.std.clone(),
        q01: Some(s.quantiles[0].clone()),
        q99: Some(s.quantiles[4].clone()),
    };
    let mut norm_stats = std::collections::BTreeMap::new();
    if let Some(s) = state {
        norm_stats.insert("state".to_string(), entry(s));
    }
    if let Some(a) = action {
        norm_stats.insert("actions".to_string(), entry(a));
    }
    (!norm_stats.is_empty()).then_some(OpenpiNormStatsFile { norm_stats })
}

/// The canonical bytes of a `norm_stats.json`: keys sorted (`actions`, `state`; `mean`,
/// `std`, `q01`, `q99` in openpi's field order), shortest round-trip floats, 4-space indent
/// like our other meta files, final newline. The chunk dataset's checksum is over these.
pub fn norm_stats_json(file: &OpenpiNormStatsFile) -> Vec<u8> {
    layout::to_pretty_json(file)
}

/// Exact stats of every feature of an opened dataset, from its data files: one pass with
/// the images (sampled frames decoded), one without.
pub fn compute_stats(ds: &Dataset) -> Result<DatasetStats> {
    compute_stats_of(ds, &stats_features(ds.info()))
}

/// [`compute_stats`] restricted to some features (e.g. only the vectors the chunk dataset
/// normalizes, which skips reading the images).
pub fn compute_stats_of(
    ds: &Dataset,
    features: &[(String, StatsKind, usize)],
) -> Result<DatasetStats> {
    let mut acc = StatsAccumulator::new(features)?;
    let images = features.iter().any(|(_, k, _)| *k == StatsKind::Image);
    let ep_stats_path = layout::join(ds.root(), layout::DATA_DIR);
    for ep in ds.read_episodes(ReadOptions {
        images,
        ..Default::default()
    }) {
        let ep = ep?;
        let n = ep.len();
        for (i, (key, kind, _)) in features.iter().enumerate() {
            match kind {
                StatsKind::Float => {
                    let values: &[f32] = if key == "timestamp" {
                        &ep.timestamps
                    } else {
                        match ep.vector(key) {
                            Some(v) => &v.values,
                            None => {
                                return Err(Error::format(
                                    &ep_stats_path,
                                    format!("episode {}: no column {key:?}", ep.episode_index),
                                ))
                            }
                        }
                    };
                    if let Err(e) = acc.add_floats(i, values) {
                        let message = match e {
                            quovla_stats::StatsError::NonFinite { dim, row, value } => {
                                format!("{key} frame {row} dimension {dim} is {value}")
                            }
                            other => format!("{key}: {other}"),
                        };
                        return Err(Error::Episode {
                            episode: ep.episode_index,
                            message,
                        });
                    }
                }
                StatsKind::Int => {
                    let values: Vec<i64> = match key.as_str() {
                        "frame_index" => ep.frame_index.clone(),
                        "index" => ep.index.clone(),
                        "task_index" => ep.task_index.clone(),
                        "episode_index" => vec![ep.episode_index as i64; n],
                        // Other integer features are not read by the reader; the writer
                        // never has them.
                        _ => continue,
                    };
                    acc.add_ints(i, &values);
                }
                StatsKind::Image => {
                    let Some(cam) = ep.images(key) else { continue };
                    for f in stats::sample_indices(cam.frames.len()) {
                        let added = match cam.rgb_size {
                            Some((w, h)) => {
                                acc.add_image_rgb(i, &cam.frames[f], w as usize, h as usize);
                                Ok(())
                            }
                            None => acc.add_image(i, &cam.frames[f]),
                        };
                        added.map_err(|message| Error::Image {
                            episode: ep.episode_index,
                            camera: key.clone(),
                            frame: f,
                            message,
                        })?;
                    }
                }
            }
        }
    }
    acc.start_pass2();
    if features.iter().any(|(_, k, _)| *k == StatsKind::Float) {
        for ep in ds.read_episodes(ReadOptions {
            images: false,
            ..Default::default()
        }) {
            let ep = ep?;
            for (i, (key, _, _)) in features.iter().enumerate() {
                if !acc.wants_pass2(i) {
                    continue;
                }
                let values: &[f32] = if key == "timestamp" {
                    &ep.timestamps
                } else {
                    ep.vector(key).map_or(&[][..], |v| v.values.as_slice())
                };
                acc.add_floats_pass2(i, values);
            }
        }
    }
    let out = acc.finish();
    if let Some((key, why)) = out.failed.first() {
        return Err(Error::format(
            layout::join(ds.root(), layout::DATA_DIR),
            format!("cannot compute the stats of {key}: {why}"),
        ));
    }
    Ok(out)
}

/// What [`restats`] wrote.
#[derive(Debug, Clone, PartialEq)]
pub struct RestatsSummary {
    /// `meta/stats.json`.
    pub stats_path: PathBuf,
    /// `meta/norm_stats.json`, when the dataset has a state or an action.
    pub norm_stats_path: Option<PathBuf>,
    /// Whether `meta/stats.json` changed (false: it already held exactly these bytes).
    pub stats_changed: bool,
    /// Features with stats.
    pub features: Vec<String>,
    /// Frames counted.
    pub frames: u64,
    /// Degenerate dimensions (`q99 − q01 < 1e-6`, normalized to 0) of state and action.
    pub degenerate: Vec<(String, Vec<usize>)>,
}

/// Recomputes `meta/stats.json` and writes `meta/norm_stats.json` for the dataset at
/// `root`. Each file is replaced atomically (written beside it, synced, renamed over it),
/// so a reader sees the old or the new file, never a mix.
pub fn restats(root: &Path) -> Result<RestatsSummary> {
    let ds = Dataset::open(root)?;
    let stats = compute_stats(&ds)?;
    let stats_path = layout::join(root, layout::STATS_PATH);
    // Entries of features we cannot recompute (videos) survive; anything else is rebuilt.
    let mut keep = serde_json::Map::new();
    if let Some(serde_json::Value::Object(old)) = ds.stats() {
        for (key, f) in ds.info().features.iter() {
            if StatsKind::of(&f.dtype, &f.shape).is_none() {
                if let Some(v) = old.get(key) {
                    keep.insert(key.to_string(), v.clone());
                }
            }
        }
    }
    let bytes = stats.to_stats_json(&keep);
    let stats_changed = std::fs::read(&stats_path).ok().as_deref() != Some(&bytes[..]);
    quovla_atomic::replace_file_bytes(&stats_path, &bytes)?;
    let norm_stats_path = match stats.norm_stats() {
        Some(n) => {
            let p = layout::join(root, NORM_STATS_PATH);
            quovla_atomic::replace_file_bytes(&p, &norm_stats_json(&n))?;
            Some(p)
        }
        None => None,
    };
    let degenerate = [STATE_KEY, ACTION_KEY]
        .iter()
        .filter_map(|k| stats.get(k).map(|s| (k.to_string(), degenerate_dims(s))))
        .collect();
    Ok(RestatsSummary {
        stats_path,
        norm_stats_path,
        stats_changed,
        features: stats.features.iter().map(|(k, _, _)| k.clone()).collect(),
        frames: ds.info().total_frames,
        degenerate,
    })
}

/// Dimensions whose `q99 − q01` is below 1e-6 in f32 (normalized to 0, DESIGN §5).
pub fn degenerate_dims(s: &FeatureStats) -> Vec<usize> {
    s.quantiles[0]
        .iter()
        .zip(&s.quantiles[4])
        .enumerate()
        .filter(|(_, (lo, hi))| quovla_stats::is_degenerate(**lo, **hi))
        .map(|(d, _)| d)
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn int_values_become_runs() {
        let mut a = IntStats::default();
        add_int_values(&mut a, &[0, 1, 2, 3, 7, 7, 7, 5, 9, 10]);
        let mut b = IntStats::default();
        for v in [0, 1, 2, 3, 7, 7, 7, 5, 9, 10] {
            b.add_run(v, 1, 1);
        }
        assert_eq!(a.finish(), b.finish());
        // Damaged ids far out of range disable the feature's stats instead of overflowing.
        let mut acc =
            StatsAccumulator::new(&[("index".to_string(), StatsKind::Int, 1)]).expect("acc");
        acc.add_ints(0, &[0, 1, i64::MAX]);
        acc.add_ints(0, &[i64::MIN]);
        let s = acc.finish();
        assert!(s.features.is_empty());
        assert_eq!(s.failed[0].0, "index");
    }
}
