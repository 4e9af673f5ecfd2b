//! `meta/chunk_info.json`: what a chunk dataset holds and where it came from (schema:
//! `schemas/chunk-dataset.schema.json`), written last by the builder and read first by every
//! reader.

use std::path::Path;

use serde::{Deserialize, Serialize};

use super::split::Split;
use crate::error::{Error, Result};
use crate::layout::{self, Features};

/// The chunk dataset's meta file, relative to its root. Not `meta/info.json`, so no tool
/// mistakes a chunk dataset for a LeRobot frame dataset (and `validate` tells them apart).
pub const CHUNK_INFO_PATH: &str = "meta/chunk_info.json";
/// The norm stats the rows were normalized with, relative to the root.
pub const CHUNK_NORM_STATS_PATH: &str = "meta/norm_stats.json";
/// `format` of `chunk_info.json`.
pub const CHUNK_FORMAT: &str = "quovla-chunks";
/// `format_version` of `chunk_info.json` this crate writes and reads.
pub const CHUNK_FORMAT_VERSION: u32 = 1;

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
    /// [`SPLIT_METHOD`](super::SPLIT_METHOD).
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

/// A whole number of MiB as an integer (`100`, as LeRobot's `info.json` writes it), any other
/// size as a float.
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
            cause: source,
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
