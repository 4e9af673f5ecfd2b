//! The chunk dataset: one training example per frame, with the normalized, zero-padded
//! state and the next `horizon` actions already cut out, so a trainer reads a row and has
//! everything openpi's data pipeline would otherwise compute (docs/chunk-dataset.md).
//!
//! ```text
//! DIR/
//!   meta/chunk_info.json               horizon, max_dim, dims and names, norm stats checksum,
//!                                      source dataset, split, column features
//!   meta/norm_stats.json               the openpi norm stats the rows were normalized with
//!   data/train/file-NNN.parquet        rows of the training episodes
//!   data/validation/file-NNN.parquet   rows of the validation episodes
//! ```
//!
//! [`build_chunks`] writes it from any frame dataset [`Dataset::open`] reads (ours, or
//! LeRobot v3.0 with Parquet-stored features), atomically (a temporary folder beside the
//! target, renamed into place) and deterministically (reruns give byte-identical files).
//! [`ChunkDataset`] reads it back.
//!
//! Size: a row's `actions` repeats the actions of the next `horizon − 1` rows, so the naive
//! layout stores every action `horizon` times. The files are written PLAIN (no dictionary)
//! and zstd-compressed with pages as large as an episode, so each window is, to zstd, the
//! previous window shifted by one action: it costs about one new action plus a match, and
//! the chunk dataset stays within 2× the frame dataset's state + action bytes (measured in
//! docs/chunk-dataset.md and asserted by the `chunk_size` test).

use std::collections::{BTreeMap, BTreeSet};
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

use arrow_array::cast::AsArray;
use arrow_array::types::Float32Type;
use arrow_array::{
    Array, ArrayRef, BinaryArray, BooleanArray, FixedSizeListArray, Float32Array, Int64Array,
    RecordBatch, StringArray, StructArray,
};
use arrow_schema::{DataType, Field, Fields, Schema, SchemaRef};
use bytes::Bytes;
use parquet::arrow::ArrowWriter;
use parquet::basic::{Compression, Encoding, ZstdLevel};
use parquet::file::properties::{EnabledStatistics, WriterProperties};
use parquet::schema::types::ColumnPath;
use quovla_stats::{LeRobotFeatureStats, Normalizer, OpenpiNormStats, OpenpiNormStatsFile};
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::layout::{self, FeatureInfo, Features};
use crate::reader::{self, Dataset, EpisodeData, ReadOptions};
use crate::restats::{self, StatsKind};
use crate::sha256::sha256_hex;
use crate::spec::{ACTION_KEY, STATE_KEY};

/// The chunk dataset's meta file, relative to its root. Not `meta/info.json`, so no tool
/// mistakes a chunk dataset for a LeRobot frame dataset (and `validate` tells them apart).
pub const CHUNK_INFO_PATH: &str = "meta/chunk_info.json";
/// The norm stats the rows were normalized with, relative to the root.
pub const CHUNK_NORM_STATS_PATH: &str = "meta/norm_stats.json";
/// `format` of `chunk_info.json`.
pub const CHUNK_FORMAT: &str = "quovla-chunks";
/// `format_version` of `chunk_info.json` this crate writes and reads.
pub const CHUNK_FORMAT_VERSION: u32 = 1;
/// Default number of actions per row (openpi's and π0.5's action horizon).
pub const DEFAULT_HORIZON: usize = 50;
/// Default share of episodes held out for validation.
pub const DEFAULT_VAL_FRACTION: f64 = 0.1;
/// `split.method` of `chunk_info.json`: see [`split_episodes`].
pub const SPLIT_METHOD: &str = "splitmix64-rank";
/// Column of the task prompt (openpi's name for the language instruction).
pub const PROMPT_COLUMN: &str = "prompt";
/// Column of the normalized, padded state.
pub const STATE_COLUMN: &str = "state";
/// Column of the normalized, padded action chunk.
pub const ACTIONS_COLUMN: &str = "actions";
/// Column of the pad mask of the action chunk.
pub const PAD_COLUMN: &str = "action_is_pad";
/// The integer id columns, in column order.
pub const ID_COLUMNS: [&str; 4] = ["episode_index", "frame_index", "index", "task_index"];
/// zstd level of every column. Level 1 finds the window-to-window matches as well as level 3
/// (measured: 30.6 vs 32.7 bytes per row for the action column of the `chunk_size` test's
/// dataset) and is the fastest.
const ZSTD_LEVEL: i32 = 1;
/// Rows are built and handed to Parquet in batches of about this many action bytes.
const BATCH_ACTION_BYTES: usize = 8 << 20;
/// Data pages of the action column may grow to this size, so that a whole episode is one
/// page (zstd compresses each page on its own; every page restart costs a full window).
const ACTION_PAGE_BYTES: usize = 256 << 20;

/// The two splits, in the order their files are listed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Split {
    /// Training episodes.
    Train,
    /// Held-out episodes.
    Validation,
}

impl Split {
    /// Both splits.
    pub const ALL: [Split; 2] = [Split::Train, Split::Validation];

    /// `train` / `validation`: the folder under `data/` and the key in `chunk_info.json`.
    pub fn name(self) -> &'static str {
        match self {
            Split::Train => "train",
            Split::Validation => "validation",
        }
    }
}

/// Why a chunk dataset could not be built.
#[derive(Debug, thiserror::Error)]
pub enum ChunkError {
    /// Reading the frame dataset or writing the chunk dataset failed.
    #[error(transparent)]
    Dataset(#[from] Error),
    /// The frame dataset lacks a feature the chunk dataset needs.
    #[error("the frame dataset has no {0:?} feature (a float vector); a chunk dataset needs observation.state and action")]
    MissingFeature(String),
    /// A real dimension does not fit `max_dim`.
    #[error("{feature} has {dim} dimensions, more than max_dim {max_dim}: raise max_dim (--max-dim) to at least {dim}")]
    DimExceedsMax {
        /// `observation.state` or `action`.
        feature: String,
        /// Its dimension.
        dim: usize,
        /// The padded width asked for.
        max_dim: usize,
    },
    /// The dataset's stats cannot normalize a feature.
    #[error("{path}: no usable stats for {feature}: {message} (recompute them with `quovla stats`, or chunk with recomputed stats)")]
    Stats {
        /// The stats file.
        path: PathBuf,
        /// The feature.
        feature: String,
        /// What is missing or wrong.
        message: String,
    },
    /// Inconsistent options.
    #[error("invalid chunk options: {0}")]
    Options(String),
    /// NaN or ±inf in the frame data: it would poison the normalized rows.
    #[error("episode {episode}, {feature}, frame {frame}: value {value} is not finite")]
    NonFinite {
        /// Episode index.
        episode: u64,
        /// Feature key.
        feature: String,
        /// Frame within the episode.
        frame: usize,
        /// The value.
        value: f32,
    },
    /// A frame's `task_index` is not in the task table.
    #[error("episode {episode}, frame {frame}: task_index {task_index} is not in the task table ({tasks} tasks)")]
    Task {
        /// Episode index.
        episode: u64,
        /// Frame within the episode.
        frame: usize,
        /// The task index found.
        task_index: i64,
        /// Size of the task table.
        tasks: usize,
    },
}

/// Where the normalization stats come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum StatsSource {
    /// The frame dataset's `meta/stats.json` (q01/q99/mean/std of `observation.state`
    /// and `action`): "the dataset's stats", as openpi uses them.
    #[default]
    Stored,
    /// Recomputed exactly from the data files (nothing is written to the frame dataset);
    /// for a LeRobot dataset whose stored quantiles are per-episode estimates.
    Recompute,
}

impl StatsSource {
    fn name(self) -> &'static str {
        match self {
            StatsSource::Stored => "stored",
            StatsSource::Recompute => "recomputed",
        }
    }
}

/// How [`build_chunks`] lays out the chunk dataset.
#[derive(Debug, Clone, PartialEq)]
pub struct ChunkOptions {
    /// Actions per row (default 50).
    pub horizon: usize,
    /// Width state and actions are zero-padded to (default 32).
    pub max_dim: usize,
    /// Replace an existing target (atomically, as the frame writer does).
    pub overwrite: bool,
    /// Share of episodes held out for validation, in `[0, 1)` (default 0.1).
    pub val_fraction: f64,
    /// Seed of the split (default 0).
    pub seed: u64,
    /// Stats to normalize with.
    pub stats: StatsSource,
    /// Copy the camera columns (default true).
    pub images: bool,
    /// Roll to a new data file once the current one reaches this size (MiB, default 100,
    /// LeRobot's data file size).
    pub data_files_size_in_mb: f64,
}

impl Default for ChunkOptions {
    fn default() -> Self {
        ChunkOptions {
            horizon: DEFAULT_HORIZON,
            max_dim: quovla_stats::DEFAULT_MAX_DIM,
            overwrite: false,
            val_fraction: DEFAULT_VAL_FRACTION,
            seed: 0,
            stats: StatsSource::Stored,
            images: true,
            data_files_size_in_mb: layout::DEFAULT_DATA_FILE_SIZE_IN_MB as f64,
        }
    }
}

/// `state` / `actions` in `chunk_info.json`: the real (unpadded) part of a padded column.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VectorMeta {
    /// The frame-dataset feature it comes from (`observation.state`, `action`).
    pub source_key: String,
    /// Real dimensions: the first `dim` entries of each padded vector.
    pub dim: usize,
    /// One name per real dimension.
    pub names: Vec<String>,
    /// Dimensions with `q99 − q01 < 1e-6`: normalized to 0 (DESIGN §5).
    pub degenerate_dims: Vec<usize>,
}

/// `normalization` in `chunk_info.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct NormalizationMeta {
    /// `quantile`: `x̂ = (x − q01) / (q99 − q01 + 1e-6) · 2 − 1` in f32, then zero padding.
    pub method: String,
    /// Whether values were clamped to `[-1, 1]` (never, in this version).
    pub clip: bool,
    /// `meta/norm_stats.json`.
    pub norm_stats_path: String,
    /// SHA-256 (hex) of that file's bytes.
    pub norm_stats_sha256: String,
    /// `stored` (the frame dataset's `meta/stats.json`) or `recomputed`.
    pub stats_origin: String,
}

/// `split` in `chunk_info.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SplitMeta {
    /// [`SPLIT_METHOD`].
    pub method: String,
    /// The seed.
    pub seed: u64,
    /// The share asked for.
    pub val_fraction: f64,
    /// Training episodes, in the order their rows appear.
    pub train: Vec<u64>,
    /// Validation episodes, in the order their rows appear.
    pub validation: Vec<u64>,
}

impl SplitMeta {
    /// The episodes of one split.
    pub fn episodes(&self, split: Split) -> &[u64] {
        match split {
            Split::Train => &self.train,
            Split::Validation => &self.validation,
        }
    }
}

/// `source` in `chunk_info.json`: the frame dataset the rows were cut from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SourceMeta {
    /// Its folder, absolute (as given, made absolute against the working directory).
    pub path: String,
    /// SHA-256 (hex) of its `meta/info.json`.
    pub info_sha256: String,
    /// SHA-256 (hex) of its `meta/stats.json`, if it had one.
    pub stats_sha256: Option<String>,
    /// Its episodes.
    pub total_episodes: u64,
    /// Its frames.
    pub total_frames: u64,
}

/// Data files per split, relative to the root.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct DataFiles {
    /// `data/train/file-NNN.parquet`, in row order.
    pub train: Vec<String>,
    /// `data/validation/file-NNN.parquet`, in row order.
    pub validation: Vec<String>,
}

impl DataFiles {
    /// The files of one split.
    pub fn of(&self, split: Split) -> &[String] {
        match split {
            Split::Train => &self.train,
            Split::Validation => &self.validation,
        }
    }
}

fn serialize_mb<S: serde::Serializer>(v: &f64, s: S) -> std::result::Result<S::Ok, S::Error> {
    if v.fract() == 0.0 && *v >= 0.0 && *v < 9.0e15 {
        s.serialize_u64(*v as u64)
    } else {
        s.serialize_f64(*v)
    }
}

/// `meta/chunk_info.json` (schema: `schemas/chunk-dataset.schema.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ChunkInfo {
    /// [`CHUNK_FORMAT`].
    pub format: String,
    /// [`CHUNK_FORMAT_VERSION`].
    pub format_version: u32,
    /// Frame rate of the source (the actions of a row are `1/fps` apart).
    pub fps: u32,
    /// The source's robot type.
    #[serde(default)]
    pub robot_type: Option<String>,
    /// Actions per row.
    pub horizon: usize,
    /// Padded width of `state` and of each action.
    pub max_dim: usize,
    /// Episodes (both splits).
    pub total_episodes: u64,
    /// Rows (both splits): one per source frame.
    pub total_rows: u64,
    /// The state column's real part.
    pub state: VectorMeta,
    /// The actions column's real part.
    pub actions: VectorMeta,
    /// Camera columns, in column order.
    pub cameras: Vec<String>,
    /// The source's task table (`task_index` → prompt).
    pub tasks: Vec<String>,
    /// How rows were normalized.
    pub normalization: NormalizationMeta,
    /// Which episodes are in which split.
    pub split: SplitMeta,
    /// Where the rows came from.
    pub source: SourceMeta,
    /// Data file size limit (MiB).
    #[serde(serialize_with = "serialize_mb")]
    pub data_files_size_in_mb: f64,
    /// Data files per split.
    pub data_files: DataFiles,
    /// Every column of the data files: dtype, shape, axis names.
    pub features: Features,
}

impl ChunkInfo {
    /// Reads `meta/chunk_info.json` of the chunk dataset at `root`.
    pub fn read(root: &Path) -> Result<ChunkInfo> {
        let path = layout::join(root, CHUNK_INFO_PATH);
        let text = std::fs::read(&path).map_err(|e| Error::io(&path, e))?;
        let info: ChunkInfo = serde_json::from_slice(&text).map_err(|source| Error::Json {
            path: path.clone(),
            source,
        })?;
        if info.format != CHUNK_FORMAT || info.format_version != CHUNK_FORMAT_VERSION {
            return Err(Error::format(
                &path,
                format!(
                    "format {:?} version {}: expected {CHUNK_FORMAT:?} version {CHUNK_FORMAT_VERSION}",
                    info.format, info.format_version
                ),
            ));
        }
        Ok(info)
    }
}

/// What [`build_chunks`] produced.
#[derive(Debug, Clone, PartialEq)]
pub struct ChunkSummary {
    /// The chunk dataset folder.
    pub root: PathBuf,
    /// Rows written (= source frames).
    pub rows: u64,
    /// Episodes of the training split, in row order.
    pub train_episodes: Vec<u64>,
    /// Episodes of the validation split, in row order.
    pub validation_episodes: Vec<u64>,
    /// Real state / action dims.
    pub state_dim: usize,
    /// Real action dims.
    pub action_dim: usize,
    /// Degenerate state dimensions (normalized to 0).
    pub degenerate_state_dims: Vec<usize>,
    /// Degenerate action dimensions (normalized to 0).
    pub degenerate_action_dims: Vec<usize>,
    /// SHA-256 of `meta/norm_stats.json`.
    pub norm_stats_sha256: String,
    /// Data files, relative to the root, train first.
    pub data_files: Vec<String>,
    /// Bytes of all data files.
    pub data_bytes: u64,
}

/// SplitMix64's finalizer: a fixed, well-mixed 64-bit hash that any language repeats in
/// three lines (std's `DefaultHasher` may change between Rust releases).
pub fn splitmix64(x: u64) -> u64 {
    let mut z = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// An episode's split score: `splitmix64(splitmix64(seed) ^ episode_index)`.
pub fn split_score(seed: u64, episode: u64) -> u64 {
    splitmix64(splitmix64(seed) ^ episode)
}

/// Episodes held out for validation: the `k` episodes with the smallest
/// `(split_score(seed, e), e)`, where `k = round(val_fraction · n)` (half away from zero),
/// raised to 1 when `val_fraction > 0` and `n ≥ 2`, and capped at `n − 1` so training keeps
/// an episode. Returns `(train, validation)`, each in the order of `episodes`.
///
/// Ranking instead of a threshold on the score makes the size exact (a threshold gives 0
/// or 3 of 10 episodes by chance), and depends only on the episode indices and the seed.
pub fn split_episodes(episodes: &[u64], val_fraction: f64, seed: u64) -> (Vec<u64>, Vec<u64>) {
    let n = episodes.len();
    let mut k = if val_fraction > 0.0 && val_fraction.is_finite() {
        ((val_fraction * n as f64).round() as usize).max(1)
    } else {
        0
    };
    if n < 2 {
        k = 0;
    }
    k = k.min(n.saturating_sub(1));
    let mut ranked: Vec<(u64, u64)> = episodes
        .iter()
        .map(|&e| (split_score(seed, e), e))
        .collect();
    ranked.sort_unstable();
    let val: BTreeSet<u64> = ranked.iter().take(k).map(|&(_, e)| e).collect();
    let (v, t): (Vec<u64>, Vec<u64>) = episodes.iter().partition(|e| val.contains(e));
    (t, v)
}

/// The Arrow schema of the chunk data files.
pub fn chunk_schema(horizon: usize, max_dim: usize, cameras: &[String]) -> SchemaRef {
    let mut fields: Vec<Field> = ID_COLUMNS
        .iter()
        .map(|k| Field::new(*k, DataType::Int64, false))
        .collect();
    fields.push(Field::new("timestamp", DataType::Float32, false));
    fields.push(Field::new(PROMPT_COLUMN, DataType::Utf8, false));
    fields.push(Field::new(STATE_COLUMN, vector_type(max_dim), false));
    fields.push(Field::new(
        ACTIONS_COLUMN,
        DataType::FixedSizeList(
            Arc::new(Field::new("item", vector_type(max_dim), false)),
            horizon as i32,
        ),
        false,
    ));
    fields.push(Field::new(
        PAD_COLUMN,
        DataType::FixedSizeList(
            Arc::new(Field::new("item", DataType::Boolean, false)),
            horizon as i32,
        ),
        false,
    ));
    for c in cameras {
        fields.push(Field::new(c, image_type(), true));
    }
    let metadata = std::collections::HashMap::from([(
        "huggingface".to_string(),
        hf_metadata(horizon, max_dim, cameras),
    )]);
    Arc::new(Schema::new_with_metadata(fields, metadata))
}

fn vector_type(dim: usize) -> DataType {
    DataType::FixedSizeList(
        Arc::new(Field::new("item", DataType::Float32, false)),
        dim as i32,
    )
}

fn image_type() -> DataType {
    DataType::Struct(Fields::from(vec![
        Field::new("bytes", DataType::Binary, true),
        Field::new("path", DataType::Utf8, true),
    ]))
}

/// The `datasets` Features JSON, so `datasets.load_dataset("parquet", ...)` gives
/// `Image()` camera columns and fixed-length lists, as for the frame dataset.
fn hf_metadata(horizon: usize, max_dim: usize, cameras: &[String]) -> String {
    let value = |t: &str| format!("{{\"dtype\": \"{t}\", \"_type\": \"Value\"}}");
    let list = |inner: String, n: usize| {
        format!("{{\"feature\": {inner}, \"length\": {n}, \"_type\": \"List\"}}")
    };
    let mut parts: Vec<String> = ID_COLUMNS
        .iter()
        .map(|k| format!("\"{k}\": {}", value("int64")))
        .collect();
    parts.push(format!("\"timestamp\": {}", value("float32")));
    parts.push(format!("\"{PROMPT_COLUMN}\": {}", value("string")));
    parts.push(format!(
        "\"{STATE_COLUMN}\": {}",
        list(value("float32"), max_dim)
    ));
    parts.push(format!(
        "\"{ACTIONS_COLUMN}\": {}",
        list(list(value("float32"), max_dim), horizon)
    ));
    parts.push(format!(
        "\"{PAD_COLUMN}\": {}",
        list(value("bool"), horizon)
    ));
    for c in cameras {
        parts.push(format!(
            "{}: {{\"_type\": \"Image\"}}",
            serde_json::Value::String(c.clone())
        ));
    }
    format!("{{\"info\": {{\"features\": {{{}}}}}}}", parts.join(", "))
}

/// The `features` of `chunk_info.json`.
fn chunk_features(horizon: usize, max_dim: usize, cameras: &[(String, FeatureInfo)]) -> Features {
    let f = |dtype: &str, shape: Vec<u64>, names: serde_json::Value| FeatureInfo {
        dtype: dtype.into(),
        shape,
        names,
        extra: Default::default(),
    };
    let (h, d) = (horizon as u64, max_dim as u64);
    let mut out: Vec<(String, FeatureInfo)> = ID_COLUMNS
        .iter()
        .map(|k| (k.to_string(), f("int64", vec![1], serde_json::Value::Null)))
        .collect();
    out.push((
        "timestamp".into(),
        f("float32", vec![1], serde_json::Value::Null),
    ));
    out.push((
        PROMPT_COLUMN.into(),
        f("string", vec![1], serde_json::Value::Null),
    ));
    out.push((
        STATE_COLUMN.into(),
        f("float32", vec![d], serde_json::json!(["dim"])),
    ));
    out.push((
        ACTIONS_COLUMN.into(),
        f("float32", vec![h, d], serde_json::json!(["horizon", "dim"])),
    ));
    out.push((
        PAD_COLUMN.into(),
        f("bool", vec![h], serde_json::json!(["horizon"])),
    ));
    for (k, info) in cameras {
        out.push((
            k.clone(),
            f("image", info.shape.clone(), info.names.clone()),
        ));
    }
    Features(out)
}

/// Fixed Parquet settings (the same input gives the same bytes): zstd everywhere; no
/// dictionaries (they cannot help unique floats and would hide the windows' overlap from
/// zstd) except for the prompt, which repeats; delta encoding for the id columns; one
/// page per episode for the actions; chunk-level statistics only (page indexes of
/// 6400-byte rows are useless and cost time).
fn chunk_properties(cameras: &[String]) -> Result<WriterProperties> {
    let zstd = ZstdLevel::try_new(ZSTD_LEVEL).map_err(|e| Error::Spec(e.to_string()))?;
    let path = |parts: &[&str]| ColumnPath::new(parts.iter().map(|s| s.to_string()).collect());
    let mut b = WriterProperties::builder()
        .set_compression(Compression::ZSTD(zstd))
        .set_dictionary_enabled(false)
        .set_statistics_enabled(EnabledStatistics::Chunk)
        .set_max_row_group_row_count(None)
        .set_max_row_group_bytes(None)
        .set_column_dictionary_enabled(path(&[PROMPT_COLUMN]), true)
        .set_column_data_page_size_limit(
            path(&[ACTIONS_COLUMN, "list", "item", "list", "item"]),
            ACTION_PAGE_BYTES,
        )
        .set_column_data_page_row_count_limit(
            path(&[ACTIONS_COLUMN, "list", "item", "list", "item"]),
            usize::MAX,
        );
    for k in ID_COLUMNS {
        b = b.set_column_encoding(path(&[k]), Encoding::DELTA_BINARY_PACKED);
    }
    for c in cameras {
        // Encoded frames do not compress; zstd on them only costs time.
        b = b.set_column_compression(path(&[c, "bytes"]), Compression::UNCOMPRESSED);
    }
    Ok(b.build())
}

static CHUNK_SEQ: AtomicU64 = AtomicU64::new(0);

/// A temporary folder beside the target, removed on drop unless published.
struct TempTarget {
    target: PathBuf,
    tmp: PathBuf,
    overwrite: bool,
    published: bool,
}

impl TempTarget {
    fn create(target: &Path, overwrite: bool) -> Result<TempTarget> {
        let name = target
            .file_name()
            .ok_or_else(|| Error::Spec(format!("{}: target has no file name", target.display())))?
            .to_string_lossy()
            .into_owned();
        if target.symlink_metadata().is_ok() && !overwrite {
            return Err(Error::TargetExists(target.to_path_buf()));
        }
        let parent = match target.parent() {
            Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
            _ => PathBuf::from("."),
        };
        std::fs::create_dir_all(&parent).map_err(|e| Error::io(&parent, e))?;
        let pid = std::process::id();
        loop {
            let seq = CHUNK_SEQ.fetch_add(1, Ordering::Relaxed);
            // Beside the target: the final rename stays on one filesystem. `-c` keeps
            // these apart from the frame writer's `.tmp-<pid>-<n>` folders.
            let tmp = parent.join(format!(".{name}.tmp-{pid}-c{seq}"));
            match std::fs::create_dir(&tmp) {
                Ok(()) => {
                    return Ok(TempTarget {
                        target: target.to_path_buf(),
                        tmp,
                        overwrite,
                        published: false,
                    })
                }
                Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => continue,
                Err(e) => return Err(Error::io(&tmp, e)),
            }
        }
    }

    /// Renames the folder into place; with `overwrite`, the old target is moved aside
    /// first and deleted after (put back if the second rename fails).
    fn publish(mut self) -> Result<()> {
        if let Ok(d) = File::open(&self.tmp) {
            let _ = d.sync_all();
        }
        if self.target.symlink_metadata().is_err() {
            std::fs::rename(&self.tmp, &self.target).map_err(|e| Error::io(&self.target, e))?;
            self.published = true;
            return Ok(());
        }
        if !self.overwrite {
            return Err(Error::TargetExists(self.target.clone()));
        }
        let mut aside = self.tmp.clone().into_os_string();
        aside.push(".old");
        let aside = PathBuf::from(aside);
        std::fs::rename(&self.target, &aside).map_err(|e| Error::io(&self.target, e))?;
        if let Err(e) = std::fs::rename(&self.tmp, &self.target) {
            let _ = std::fs::rename(&aside, &self.target);
            return Err(Error::io(&self.target, e));
        }
        self.published = true;
        let removed = if aside.is_dir() {
            std::fs::remove_dir_all(&aside)
        } else {
            std::fs::remove_file(&aside)
        };
        removed.map_err(|e| Error::io(&aside, e))
    }
}

impl Drop for TempTarget {
    fn drop(&mut self) {
        if !self.published {
            let _ = std::fs::remove_dir_all(&self.tmp);
        }
    }
}

fn write_file(path: &Path, bytes: &[u8]) -> Result<()> {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    }
    let mut f = File::create(path).map_err(|e| Error::io(path, e))?;
    f.write_all(bytes).map_err(|e| Error::io(path, e))?;
    f.sync_all().map_err(|e| Error::io(path, e))
}

/// One split's data files, opened as episodes arrive.
struct SplitWriter {
    split: Split,
    files: Vec<String>,
    current: Option<(ArrowWriter<BufWriter<File>>, PathBuf, u64)>,
}

impl SplitWriter {
    fn new(split: Split) -> Self {
        SplitWriter {
            split,
            files: Vec::new(),
            current: None,
        }
    }

    /// LeRobot's rolling rule, as the frame writer applies it: a new file when the current
    /// one plus this episode, at its bytes per row so far, would reach the limit.
    fn file_for(
        &mut self,
        root: &Path,
        rows: u64,
        limit_mb: f64,
        schema: &SchemaRef,
        props: &WriterProperties,
    ) -> Result<&mut ArrowWriter<BufWriter<File>>> {
        if let Some((w, _, done)) = &self.current {
            let written = w.bytes_written() as f64;
            if *done > 0 && written + written / *done as f64 * rows as f64 >= limit_mb * 1048576.0 {
                self.close()?;
            }
        }
        if self.current.is_none() {
            let rel = format!(
                "{}/{}/file-{:03}.parquet",
                layout::DATA_DIR,
                self.split.name(),
                self.files.len()
            );
            let path = layout::join(root, &rel);
            if let Some(dir) = path.parent() {
                std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
            }
            let f = File::create(&path).map_err(|e| Error::io(&path, e))?;
            let w = ArrowWriter::try_new(BufWriter::new(f), schema.clone(), Some(props.clone()))
                .map_err(|e| Error::parquet(&path, e))?;
            self.files.push(rel);
            self.current = Some((w, path, 0));
        }
        match self.current.as_mut() {
            Some((w, _, _)) => Ok(w),
            None => Err(Error::Spec("no open data file".into())),
        }
    }

    fn rows_done(&mut self, rows: u64) {
        if let Some((_, _, done)) = self.current.as_mut() {
            *done += rows;
        }
    }

    fn path(&self) -> PathBuf {
        self.current
            .as_ref()
            .map(|(_, p, _)| p.clone())
            .unwrap_or_default()
    }

    fn close(&mut self) -> Result<()> {
        if let Some((w, path, _)) = self.current.take() {
            let inner = w.into_inner().map_err(|e| Error::parquet(&path, e))?;
            let f = inner
                .into_inner()
                .map_err(|e| Error::io(&path, e.into_error()))?;
            f.sync_all().map_err(|e| Error::io(&path, e))?;
        }
        Ok(())
    }
}

/// A float vector feature of the frame dataset: its dimension and names.
fn vector_feature(
    ds: &Dataset,
    key: &str,
) -> std::result::Result<(usize, Vec<String>), ChunkError> {
    let f = ds
        .info()
        .features
        .get(key)
        .filter(|f| matches!(f.dtype.as_str(), "float32" | "float64") && f.shape.len() == 1)
        .ok_or_else(|| ChunkError::MissingFeature(key.to_string()))?;
    let dim = f.shape[0] as usize;
    if dim == 0 {
        return Err(ChunkError::MissingFeature(key.to_string()));
    }
    let names = f
        .name_list()
        .filter(|n| n.len() == dim)
        .unwrap_or_else(|| (0..dim).map(|i| format!("{key}.{i}")).collect());
    Ok((dim, names))
}

/// The norm stats of `observation.state` and `action`, as openpi's `norm_stats.json`.
fn norm_stats(
    ds: &Dataset,
    source: StatsSource,
    dims: (usize, usize),
) -> std::result::Result<OpenpiNormStatsFile, ChunkError> {
    let path = layout::join(ds.root(), layout::STATS_PATH);
    let keys = [(STATE_KEY, dims.0), (ACTION_KEY, dims.1)];
    let entries: Vec<OpenpiNormStats> = match source {
        StatsSource::Stored => {
            let stats = ds.stats().ok_or_else(|| ChunkError::Stats {
                path: path.clone(),
                feature: STATE_KEY.into(),
                message: "the dataset has no meta/stats.json".into(),
            })?;
            let mut out = Vec::new();
            for (key, dim) in keys {
                let bad = |message: String| ChunkError::Stats {
                    path: path.clone(),
                    feature: key.into(),
                    message,
                };
                let v = stats
                    .get(key)
                    .ok_or_else(|| bad("no entry".into()))?
                    .clone();
                let s: LeRobotFeatureStats =
                    serde_json::from_value(v).map_err(|e| bad(e.to_string()))?;
                let (Some(q01), Some(q99)) = (s.q01, s.q99) else {
                    return Err(bad("no q01/q99".into()));
                };
                for (name, v) in [
                    ("mean", &s.mean),
                    ("std", &s.std),
                    ("q01", &q01),
                    ("q99", &q99),
                ] {
                    if v.len() != dim {
                        return Err(bad(format!(
                            "{name} has {} values, the feature {dim} dimensions",
                            v.len()
                        )));
                    }
                    if v.iter().any(|x| !x.is_finite()) {
                        return Err(bad(format!("{name} is not finite")));
                    }
                }
                out.push(OpenpiNormStats {
                    mean: s.mean,
                    std: s.std,
                    q01: Some(q01),
                    q99: Some(q99),
                });
            }
            out
        }
        StatsSource::Recompute => {
            let features: Vec<(String, StatsKind, usize)> = keys
                .iter()
                .map(|(k, d)| (k.to_string(), StatsKind::Float, *d))
                .collect();
            let stats = restats::compute_stats_of(ds, &features)?;
            let file = restats::norm_stats_from(stats.get(STATE_KEY), stats.get(ACTION_KEY));
            let mut file = file.ok_or_else(|| ChunkError::Stats {
                path: path.clone(),
                feature: STATE_KEY.into(),
                message: "no frames".into(),
            })?;
            let take = |file: &mut OpenpiNormStatsFile, k: &str, key: &str| {
                file.norm_stats.remove(k).ok_or_else(|| ChunkError::Stats {
                    path: path.clone(),
                    feature: key.into(),
                    message: "no frames".into(),
                })
            };
            vec![
                take(&mut file, "state", STATE_KEY)?,
                take(&mut file, "actions", ACTION_KEY)?,
            ]
        }
    };
    let mut it = entries.into_iter();
    let mut norm_stats = BTreeMap::new();
    if let (Some(s), Some(a)) = (it.next(), it.next()) {
        norm_stats.insert("state".to_string(), s);
        norm_stats.insert("actions".to_string(), a);
    }
    Ok(OpenpiNormStatsFile { norm_stats })
}

fn normalizer(file: &OpenpiNormStatsFile, key: &str) -> Result<Normalizer> {
    file.norm_stats
        .get(key)
        .ok_or_else(|| Error::Spec(format!("norm stats have no {key:?}")))?
        .normalizer(false)
        .map_err(|e| Error::Spec(format!("norm stats of {key}: {e}")))
}

/// The state and action normalizers of a `norm_stats.json`.
pub fn normalizers(file: &OpenpiNormStatsFile) -> Result<(Normalizer, Normalizer)> {
    Ok((normalizer(file, "state")?, normalizer(file, "actions")?))
}

/// `n × dim` frames → `n × max_dim` normalized, zero-padded rows.
fn normalize_rows(
    n: &Normalizer,
    values: &[f32],
    max_dim: usize,
) -> std::result::Result<Vec<f32>, String> {
    let mut out = vec![0.0f32; values.len() / n.dims().max(1) * max_dim];
    n.normalize_rows_into(values, &mut out, max_dim)
        .map_err(|e| e.to_string())?;
    Ok(out)
}

/// The action chunk of rows `rows` of an episode whose normalized, padded actions are
/// `norm` (`len × max_dim`): row `t` gets actions `t … t + horizon − 1`, the last action
/// repeated past the end, and the pad mask. Shared by the writer and the validator.
pub fn action_windows(
    norm: &[f32],
    max_dim: usize,
    horizon: usize,
    rows: std::ops::Range<usize>,
) -> (Vec<f32>, Vec<bool>) {
    let len = norm.len() / max_dim.max(1);
    let mut actions = Vec::with_capacity(rows.len() * horizon * max_dim);
    let mut pad = Vec::with_capacity(rows.len() * horizon);
    for t in rows {
        for k in 0..horizon {
            let s = (t + k).min(len.saturating_sub(1));
            actions.extend_from_slice(&norm[s * max_dim..(s + 1) * max_dim]);
            pad.push(t + k >= len);
        }
    }
    (actions, pad)
}

/// Checks every state/action value of an episode is finite.
fn check_finite(ep: &EpisodeData, key: &str) -> std::result::Result<(), ChunkError> {
    if let Some(v) = ep.vector(key) {
        if let Some(i) = v.values.iter().position(|x| !x.is_finite()) {
            return Err(ChunkError::NonFinite {
                episode: ep.episode_index,
                feature: key.into(),
                frame: i / v.dim.max(1),
                value: v.values[i],
            });
        }
    }
    Ok(())
}

fn fsl(
    values: Vec<f32>,
    dim: usize,
) -> std::result::Result<FixedSizeListArray, arrow_schema::ArrowError> {
    FixedSizeListArray::try_new(
        Arc::new(Field::new("item", DataType::Float32, false)),
        dim as i32,
        Arc::new(Float32Array::from(values)),
        None,
    )
}

/// Builds the chunk dataset of the frame dataset at `source` in `target`.
pub fn build_chunks(
    source: &Path,
    target: &Path,
    options: &ChunkOptions,
) -> std::result::Result<ChunkSummary, ChunkError> {
    let o = options;
    if o.horizon == 0 || o.horizon > i32::MAX as usize / 4 {
        return Err(ChunkError::Options(format!(
            "horizon {} must be at least 1",
            o.horizon
        )));
    }
    if o.max_dim == 0 || o.max_dim > i32::MAX as usize / 4 {
        return Err(ChunkError::Options(format!(
            "max_dim {} must be at least 1",
            o.max_dim
        )));
    }
    if !(o.val_fraction.is_finite() && (0.0..1.0).contains(&o.val_fraction)) {
        return Err(ChunkError::Options(format!(
            "val_fraction {} must be in [0, 1)",
            o.val_fraction
        )));
    }
    if !(o.data_files_size_in_mb.is_finite() && o.data_files_size_in_mb > 0.0) {
        return Err(ChunkError::Options(
            "data_files_size_in_mb must be positive".into(),
        ));
    }
    // Refuse an existing target before any work (checked again when the folder is made).
    if target.symlink_metadata().is_ok() && !o.overwrite {
        return Err(Error::TargetExists(target.to_path_buf()).into());
    }
    let ds = Dataset::open(source)?;
    let (state_dim, state_names) = vector_feature(&ds, STATE_KEY)?;
    let (action_dim, action_names) = vector_feature(&ds, ACTION_KEY)?;
    for (feature, dim) in [(STATE_KEY, state_dim), (ACTION_KEY, action_dim)] {
        if dim > o.max_dim {
            return Err(ChunkError::DimExceedsMax {
                feature: feature.into(),
                dim,
                max_dim: o.max_dim,
            });
        }
    }
    let info_path = layout::join(source, layout::INFO_PATH);
    let info_bytes = std::fs::read(&info_path).map_err(|e| Error::io(&info_path, e))?;
    let stats_path = layout::join(source, layout::STATS_PATH);
    let stats_sha256 = std::fs::read(&stats_path).ok().map(|b| sha256_hex(&b));
    let norm = norm_stats(&ds, o.stats, (state_dim, action_dim))?;
    let norm_bytes = restats::norm_stats_json(&norm);
    let norm_sha = sha256_hex(&norm_bytes);
    let (state_norm, action_norm) = normalizers(&norm)?;
    let degenerate = |n: &Normalizer| -> Vec<usize> {
        (0..n.dims())
            .filter(|&d| quovla_stats::is_degenerate(n.q01[d], n.q99[d]))
            .collect()
    };
    let cameras: Vec<(String, FeatureInfo)> = if o.images {
        ds.info()
            .features
            .iter()
            .filter(|(_, f)| f.dtype == "image")
            .map(|(k, f)| (k.to_string(), f.clone()))
            .collect()
    } else {
        vec![]
    };
    let camera_keys: Vec<String> = cameras.iter().map(|(k, _)| k.clone()).collect();
    let episodes: Vec<u64> = ds.episodes().iter().map(|e| e.episode_index).collect();
    let (train, validation) = split_episodes(&episodes, o.val_fraction, o.seed);
    let val_set: BTreeSet<u64> = validation.iter().copied().collect();

    let tmp = TempTarget::create(target, o.overwrite)?;
    let root = tmp.tmp.clone();
    write_file(&layout::join(&root, CHUNK_NORM_STATS_PATH), &norm_bytes)?;
    let schema = chunk_schema(o.horizon, o.max_dim, &camera_keys);
    let props = chunk_properties(&camera_keys)?;
    let mut writers = [
        SplitWriter::new(Split::Train),
        SplitWriter::new(Split::Validation),
    ];
    let mut order: [Vec<u64>; 2] = [Vec::new(), Vec::new()];
    let tasks = ds.tasks();
    let batch_rows = (BATCH_ACTION_BYTES / (o.horizon * o.max_dim * 4)).max(1);
    let mut rows_total = 0u64;
    for ep in ds.read_episodes(ReadOptions {
        images: !camera_keys.is_empty(),
    }) {
        let ep = ep?;
        let n = ep.len();
        let e = ep.episode_index;
        check_finite(&ep, STATE_KEY)?;
        check_finite(&ep, ACTION_KEY)?;
        let data_path = layout::join(ds.root(), layout::DATA_DIR);
        let missing = |k: &str| Error::format(&data_path, format!("episode {e}: no {k} column"));
        let state = ep.state().ok_or_else(|| missing(STATE_KEY))?;
        let action = ep.action().ok_or_else(|| missing(ACTION_KEY))?;
        let bad_dim =
            |k: &str, m: String| Error::format(&data_path, format!("episode {e}: {k}: {m}"));
        let state_rows = normalize_rows(&state_norm, &state.values, o.max_dim)
            .map_err(|m| bad_dim(STATE_KEY, m))?;
        let action_rows = normalize_rows(&action_norm, &action.values, o.max_dim)
            .map_err(|m| bad_dim(ACTION_KEY, m))?;
        let prompts: Vec<&str> = ep
            .task_index
            .iter()
            .enumerate()
            .map(|(f, &t)| {
                usize::try_from(t)
                    .ok()
                    .and_then(|i| tasks.get(i))
                    .map(String::as_str)
                    .ok_or(ChunkError::Task {
                        episode: e,
                        frame: f,
                        task_index: t,
                        tasks: tasks.len(),
                    })
            })
            .collect::<std::result::Result<_, _>>()?;
        let images: Vec<&[Bytes]> = camera_keys
            .iter()
            .map(|k| {
                ep.images(k)
                    .map(|i| i.frames.as_slice())
                    .ok_or_else(|| missing(k))
            })
            .collect::<Result<_>>()?;
        let s = usize::from(val_set.contains(&e));
        order[s].push(e);
        let w = &mut writers[s];
        let file = w.file_for(&root, n as u64, o.data_files_size_in_mb, &schema, &props)?;
        let mut start = 0;
        while start < n {
            let end = (start + batch_rows).min(n);
            let r = start..end;
            let (actions, pad) = action_windows(&action_rows, o.max_dim, o.horizon, r.clone());
            let arrow_err = |err| Error::arrow(&root, err);
            let mut cols: Vec<ArrayRef> = vec![
                Arc::new(Int64Array::from(vec![e as i64; r.len()])),
                Arc::new(Int64Array::from(ep.frame_index[r.clone()].to_vec())),
                Arc::new(Int64Array::from(ep.index[r.clone()].to_vec())),
                Arc::new(Int64Array::from(ep.task_index[r.clone()].to_vec())),
                Arc::new(Float32Array::from(ep.timestamps[r.clone()].to_vec())),
                Arc::new(StringArray::from_iter_values(prompts[r.clone()].iter())),
                Arc::new(
                    fsl(
                        state_rows[start * o.max_dim..end * o.max_dim].to_vec(),
                        o.max_dim,
                    )
                    .map_err(arrow_err)?,
                ),
            ];
            let inner = fsl(actions, o.max_dim).map_err(arrow_err)?;
            cols.push(Arc::new(
                FixedSizeListArray::try_new(
                    Arc::new(Field::new("item", vector_type(o.max_dim), false)),
                    o.horizon as i32,
                    Arc::new(inner),
                    None,
                )
                .map_err(arrow_err)?,
            ));
            cols.push(Arc::new(
                FixedSizeListArray::try_new(
                    Arc::new(Field::new("item", DataType::Boolean, false)),
                    o.horizon as i32,
                    Arc::new(BooleanArray::from(pad)),
                    None,
                )
                .map_err(arrow_err)?,
            ));
            for frames in &images {
                let frames = &frames[r.clone()];
                let paths: Vec<String> = r
                    .clone()
                    .zip(frames)
                    .map(|(t, b)| {
                        let ext = if b.starts_with(&[0xFF, 0xD8]) {
                            "jpg"
                        } else {
                            "png"
                        };
                        format!("frame-{t:06}.{ext}")
                    })
                    .collect();
                let fields = match image_type() {
                    DataType::Struct(f) => f,
                    _ => Fields::empty(),
                };
                let st = StructArray::try_new(
                    fields,
                    vec![
                        Arc::new(BinaryArray::from_iter_values(
                            frames.iter().map(|b| b.as_ref()),
                        )),
                        Arc::new(StringArray::from(paths)),
                    ],
                    None,
                )
                .map_err(arrow_err)?;
                cols.push(Arc::new(st));
            }
            let batch = RecordBatch::try_new(schema.clone(), cols).map_err(arrow_err)?;
            file.write(&batch).map_err(|e| Error::parquet(&root, e))?;
            start = end;
        }
        // One row group per episode, as in the frame dataset.
        file.flush().map_err(|err| Error::parquet(w.path(), err))?;
        w.rows_done(n as u64);
        rows_total += n as u64;
    }
    for w in &mut writers {
        w.close()?;
    }
    let [train_order, val_order] = order;
    // Episodes the reader yielded are exactly the table's (it checks lengths); a table
    // episode never read means its data file lacks it.
    let seen: BTreeSet<u64> = train_order.iter().chain(&val_order).copied().collect();
    if let Some(e) = episodes.iter().find(|e| !seen.contains(e)) {
        return Err(Error::format(
            layout::join(ds.root(), layout::DATA_DIR),
            format!("episode {e} of the episodes table has no rows"),
        )
        .into());
    }
    debug_assert_eq!(train_order.len(), train.len());
    let abs_source = std::path::absolute(source).map_err(|e| Error::io(source, e))?;
    let data_files = DataFiles {
        train: writers[0].files.clone(),
        validation: writers[1].files.clone(),
    };
    let info = ChunkInfo {
        format: CHUNK_FORMAT.into(),
        format_version: CHUNK_FORMAT_VERSION,
        fps: ds.info().fps,
        robot_type: ds.info().robot_type.clone(),
        horizon: o.horizon,
        max_dim: o.max_dim,
        total_episodes: episodes.len() as u64,
        total_rows: rows_total,
        state: VectorMeta {
            source_key: STATE_KEY.into(),
            dim: state_dim,
            names: state_names,
            degenerate_dims: degenerate(&state_norm),
        },
        actions: VectorMeta {
            source_key: ACTION_KEY.into(),
            dim: action_dim,
            names: action_names,
            degenerate_dims: degenerate(&action_norm),
        },
        cameras: camera_keys.clone(),
        tasks: tasks.to_vec(),
        normalization: NormalizationMeta {
            method: "quantile".into(),
            clip: false,
            norm_stats_path: CHUNK_NORM_STATS_PATH.into(),
            norm_stats_sha256: norm_sha.clone(),
            stats_origin: o.stats.name().into(),
        },
        split: SplitMeta {
            method: SPLIT_METHOD.into(),
            seed: o.seed,
            val_fraction: o.val_fraction,
            train: train_order.clone(),
            validation: val_order.clone(),
        },
        source: SourceMeta {
            path: abs_source.to_string_lossy().into_owned(),
            info_sha256: sha256_hex(&info_bytes),
            stats_sha256,
            total_episodes: ds.info().total_episodes,
            total_frames: ds.info().total_frames,
        },
        data_files_size_in_mb: o.data_files_size_in_mb,
        data_files: data_files.clone(),
        features: chunk_features(o.horizon, o.max_dim, &cameras),
    };
    write_file(
        &layout::join(&root, CHUNK_INFO_PATH),
        &layout::to_pretty_json(&info),
    )?;
    let all_files: Vec<String> = data_files
        .train
        .iter()
        .chain(&data_files.validation)
        .cloned()
        .collect();
    let mut data_bytes = 0;
    for f in &all_files {
        let p = layout::join(&root, f);
        data_bytes += std::fs::metadata(&p).map_err(|e| Error::io(&p, e))?.len();
    }
    tmp.publish()?;
    Ok(ChunkSummary {
        root: target.to_path_buf(),
        rows: rows_total,
        train_episodes: train_order,
        validation_episodes: val_order,
        state_dim,
        action_dim,
        degenerate_state_dims: info.state.degenerate_dims,
        degenerate_action_dims: info.actions.degenerate_dims,
        norm_stats_sha256: norm_sha,
        data_files: all_files,
        data_bytes,
    })
}

/// Compressed bytes per top-level column of a Parquet file (column chunks with their page
/// headers, summed over row groups), from the footer.
pub fn parquet_column_bytes(path: &Path) -> Result<BTreeMap<String, u64>> {
    use parquet::file::reader::{FileReader, SerializedFileReader};
    reader::guarded(path, || {
        let f = File::open(path).map_err(|e| Error::io(path, e))?;
        let r = SerializedFileReader::new(f).map_err(|e| Error::parquet(path, e))?;
        let mut out = BTreeMap::new();
        for rg in r.metadata().row_groups() {
            for c in rg.columns() {
                let top = c.column_path().parts().first().cloned().unwrap_or_default();
                *out.entry(top).or_insert(0u64) += c.compressed_size().max(0) as u64;
            }
        }
        Ok(out)
    })
}

/// Rows of a chunk data file, column by column, as [`ChunkDataset::read_rows`] yields them.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ChunkRows {
    /// The data file.
    pub file: PathBuf,
    /// Row number of the first row within the file.
    pub first_row: u64,
    /// `episode_index` per row.
    pub episode_index: Vec<i64>,
    /// `frame_index` per row.
    pub frame_index: Vec<i64>,
    /// `index` per row (the source frame's global index).
    pub index: Vec<i64>,
    /// `task_index` per row.
    pub task_index: Vec<i64>,
    /// `timestamp` per row.
    pub timestamp: Vec<f32>,
    /// `prompt` per row.
    pub prompt: Vec<String>,
    /// `rows × max_dim`, row-major.
    pub state: Vec<f32>,
    /// `rows × horizon × max_dim`, row-major.
    pub actions: Vec<f32>,
    /// `rows × horizon`.
    pub action_is_pad: Vec<bool>,
    /// Encoded frames per camera (in `chunk_info.json` order), when asked for.
    pub images: Vec<Vec<Bytes>>,
}

impl ChunkRows {
    /// Rows held.
    pub fn len(&self) -> usize {
        self.episode_index.len()
    }

    /// True without rows.
    pub fn is_empty(&self) -> bool {
        self.episode_index.is_empty()
    }
}

/// An opened chunk dataset.
#[derive(Debug, Clone)]
pub struct ChunkDataset {
    root: PathBuf,
    info: ChunkInfo,
}

impl ChunkDataset {
    /// Reads `meta/chunk_info.json`.
    pub fn open(root: &Path) -> Result<ChunkDataset> {
        Ok(ChunkDataset {
            root: root.to_path_buf(),
            info: ChunkInfo::read(root)?,
        })
    }

    /// The folder.
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// `meta/chunk_info.json`.
    pub fn info(&self) -> &ChunkInfo {
        &self.info
    }

    /// The data files of a split, in row order.
    pub fn files(&self, split: Split) -> Vec<PathBuf> {
        self.info
            .data_files
            .of(split)
            .iter()
            .map(|f| layout::join(&self.root, f))
            .collect()
    }

    /// `meta/norm_stats.json`, parsed.
    pub fn norm_stats(&self) -> Result<OpenpiNormStatsFile> {
        let path = layout::join(&self.root, &self.info.normalization.norm_stats_path);
        let bytes = std::fs::read(&path).map_err(|e| Error::io(&path, e))?;
        serde_json::from_slice(&bytes).map_err(|source| Error::Json { path, source })
    }

    /// Reads the rows of a split in batches (images only when asked).
    pub fn read_rows(&self, split: Split, images: bool) -> ChunkRowReader {
        ChunkRowReader {
            files: self.files(split).into(),
            horizon: self.info.horizon,
            max_dim: self.info.max_dim,
            cameras: if images {
                self.info.cameras.clone()
            } else {
                vec![]
            },
            current: None,
            failed: false,
        }
    }
}

/// Iterator over [`ChunkRows`] batches; see [`ChunkDataset::read_rows`].
pub struct ChunkRowReader {
    files: std::collections::VecDeque<PathBuf>,
    horizon: usize,
    max_dim: usize,
    cameras: Vec<String>,
    current: Option<(
        PathBuf,
        parquet::arrow::arrow_reader::ParquetRecordBatchReader,
        u64,
    )>,
    failed: bool,
}

impl std::fmt::Debug for ChunkRowReader {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ChunkRowReader")
            .field("files_left", &self.files.len())
            .finish()
    }
}

/// A fixed-size list of `shape` float32 values per row (nested for 2-d shapes).
fn fixed_floats(path: &Path, name: &str, a: &dyn Array, shape: &[usize]) -> Result<Vec<f32>> {
    let bad = |what: String| Error::format(path, format!("column {name:?}: {what}"));
    let mut arr: &dyn Array = a;
    let rows = a.len();
    let mut holder: ArrayRef;
    for &n in shape {
        if arr.null_count() > 0 {
            return Err(bad("has nulls".into()));
        }
        match arr.data_type() {
            DataType::FixedSizeList(_, m) if *m as usize == n => {
                holder = arr.as_fixed_size_list().values().clone();
                arr = holder.as_ref();
            }
            t => return Err(bad(format!("is {t}, expected a fixed-size list of {n}"))),
        }
    }
    if arr.data_type() != &DataType::Float32 || arr.null_count() > 0 {
        return Err(bad(format!(
            "holds {}, expected float32 without nulls",
            arr.data_type()
        )));
    }
    let v = arr.as_primitive::<Float32Type>().values();
    let want = rows * shape.iter().product::<usize>();
    if v.len() != want {
        return Err(bad(format!("{} values, expected {want}", v.len())));
    }
    Ok(v.to_vec())
}

fn fixed_bools(path: &Path, name: &str, a: &dyn Array, n: usize) -> Result<Vec<bool>> {
    let bad = |what: String| Error::format(path, format!("column {name:?}: {what}"));
    match a.data_type() {
        DataType::FixedSizeList(_, m) if *m as usize == n && a.null_count() == 0 => {
            let child = a.as_fixed_size_list().values().clone();
            if child.data_type() != &DataType::Boolean || child.null_count() > 0 {
                return Err(bad("expected booleans without nulls".into()));
            }
            let b = child.as_boolean();
            if b.len() != a.len() * n {
                return Err(bad("short list values".into()));
            }
            Ok(b.values().iter().collect())
        }
        t => Err(bad(format!(
            "is {t}, expected a fixed-size list of {n} bools"
        ))),
    }
}

impl ChunkRowReader {
    fn step(&mut self) -> Result<Option<ChunkRows>> {
        loop {
            if self.current.is_none() {
                let Some(path) = self.files.pop_front() else {
                    return Ok(None);
                };
                let cameras = self.cameras.clone();
                // Camera columns are most of the bytes: read only those asked for.
                let keep = move |name: &str| {
                    !name.starts_with(crate::spec::IMAGE_KEY_PREFIX)
                        || cameras.iter().any(|c| c == name)
                };
                let r = reader::open_parquet(&path, Some(&keep))?;
                self.current = Some((path, r, 0));
            }
            let Some((path, r, first)) = self.current.as_mut() else {
                continue;
            };
            let path = path.clone();
            let Some(b) = reader::next_batch(&path, r)? else {
                self.current = None;
                continue;
            };
            let first_row = *first;
            *first += b.num_rows() as u64;
            return self.convert(&path, first_row, &b).map(Some);
        }
    }

    fn convert(&self, path: &Path, first_row: u64, b: &RecordBatch) -> Result<ChunkRows> {
        let col = |name: &str| reader::column(path, b, name);
        let int =
            |name: &str| -> Result<Vec<i64>> { reader::ints(path, name, col(name)?.as_ref()) };
        let (sd, state) = reader::vectors(path, STATE_COLUMN, col(STATE_COLUMN)?.as_ref())?;
        if sd != self.max_dim && b.num_rows() > 0 {
            return Err(Error::format(
                path,
                format!(
                    "column \"state\" has {sd} values per row, max_dim is {}",
                    self.max_dim
                ),
            ));
        }
        let mut images = Vec::new();
        for c in &self.cameras {
            images.push(reader::images(path, c, col(c)?.as_ref())?);
        }
        Ok(ChunkRows {
            file: path.to_path_buf(),
            first_row,
            episode_index: int("episode_index")?,
            frame_index: int("frame_index")?,
            index: int("index")?,
            task_index: int("task_index")?,
            timestamp: reader::floats(path, "timestamp", col("timestamp")?.as_ref())?,
            prompt: reader::strings(path, PROMPT_COLUMN, col(PROMPT_COLUMN)?.as_ref())?,
            state,
            actions: fixed_floats(
                path,
                ACTIONS_COLUMN,
                col(ACTIONS_COLUMN)?.as_ref(),
                &[self.horizon, self.max_dim],
            )?,
            action_is_pad: fixed_bools(path, PAD_COLUMN, col(PAD_COLUMN)?.as_ref(), self.horizon)?,
            images,
        })
    }
}

impl Iterator for ChunkRowReader {
    type Item = Result<ChunkRows>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.failed {
            return None;
        }
        match self.step() {
            Ok(Some(r)) => Some(Ok(r)),
            Ok(None) => None,
            Err(e) => {
                self.failed = true;
                Some(Err(e))
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn split_sizes_and_determinism() {
        let eps: Vec<u64> = (0..20).collect();
        let (t, v) = split_episodes(&eps, 0.1, 0);
        assert_eq!((t.len(), v.len()), (18, 2));
        assert_eq!(split_episodes(&eps, 0.1, 0), (t.clone(), v.clone()));
        assert_ne!(split_episodes(&eps, 0.1, 1).1, v);
        // At least one validation episode from 2 episodes on, never all of them.
        assert_eq!(split_episodes(&[0, 1], 0.1, 0).1.len(), 1);
        assert_eq!(split_episodes(&[0, 1], 0.9, 0).1.len(), 1);
        assert_eq!(split_episodes(&[5], 0.5, 0), (vec![5], vec![]));
        assert_eq!(split_episodes(&eps, 0.0, 0).1.len(), 0);
        // The documented formula, spelled out.
        let mut ranked: Vec<(u64, u64)> = eps.iter().map(|&e| (split_score(0, e), e)).collect();
        ranked.sort();
        let mut want: Vec<u64> = ranked[..2].iter().map(|r| r.1).collect();
        want.sort();
        assert_eq!(v, want);
    }

    #[test]
    fn splitmix_reference_values() {
        // SplitMix64 from state 0: the generator's first outputs are splitmix64(0),
        // splitmix64(0x9E3779B97F4A7C15), ... (Vigna's reference implementation).
        assert_eq!(splitmix64(0), 0xE220_A839_7B1D_CDAF);
        assert_eq!(splitmix64(0x9E37_79B9_7F4A_7C15), 0x6E78_9E6A_A1B9_65F4);
    }

    #[test]
    fn windows_repeat_the_last_action() {
        // 3 frames of 1-d actions padded to 2, horizon 4.
        let norm = [1.0, 0.0, 2.0, 0.0, 3.0, 0.0];
        let (a, p) = action_windows(&norm, 2, 4, 1..3);
        assert_eq!(
            a,
            vec![2.0, 0.0, 3.0, 0.0, 3.0, 0.0, 3.0, 0.0, 3.0, 0.0, 3.0, 0.0, 3.0, 0.0, 3.0, 0.0]
        );
        assert_eq!(p, vec![false, false, true, true, false, true, true, true]);
    }
}
