//! File names and `meta/info.json` of the LeRobot v3.0 layout.
//!
//! Names and defaults follow `lerobot/datasets/utils.py` (lerobot 0.4.4).

use std::fmt;
use std::path::{Path, PathBuf};

use serde::de::{MapAccess, Visitor};
use serde::ser::SerializeMap;
use serde::{Deserialize, Deserializer, Serialize, Serializer};

use crate::error::{Error, Result};

/// `codebase_version` this crate writes and reads.
pub const CODEBASE_VERSION: &str = "v3.0";
/// LeRobot's default `chunks_size` (files per chunk folder).
pub const DEFAULT_CHUNK_SIZE: u32 = 1000;
/// LeRobot's default `data_files_size_in_mb`.
pub const DEFAULT_DATA_FILE_SIZE_IN_MB: u32 = 100;
/// LeRobot's default `video_files_size_in_mb`: a video file rolls over at this size.
pub const DEFAULT_VIDEO_FILE_SIZE_IN_MB: u32 = 200;
/// `info.json`, relative to the dataset root.
pub const INFO_PATH: &str = "meta/info.json";
/// `stats.json`, relative to the dataset root.
pub const STATS_PATH: &str = "meta/stats.json";
/// The task table, relative to the dataset root.
pub const TASKS_PATH: &str = "meta/tasks.parquet";
/// Folder of the episodes table.
pub const EPISODES_DIR: &str = "meta/episodes";
/// Folder of the frame data.
pub const DATA_DIR: &str = "data";
/// `data_path` template of `info.json`.
pub const DEFAULT_DATA_PATH: &str = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet";
/// Episodes file template (not in `info.json`; LeRobot hard-codes it).
pub const DEFAULT_EPISODES_PATH: &str =
    "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet";
/// LeRobot's `video_path` template.
pub const DEFAULT_VIDEO_PATH: &str =
    "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4";
/// Column of the episodes table with our per-episode provenance (a JSON object).
pub const METADATA_COLUMN: &str = "quovla/metadata";

/// The five columns LeRobot adds to every dataset, in its order.
pub const DEFAULT_FEATURE_KEYS: [&str; 5] = [
    "timestamp",
    "frame_index",
    "episode_index",
    "index",
    "task_index",
];

/// Fills a `{chunk_index:03d}` / `{file_index:03d}` template.
///
/// Only `{name}` and `{name:0Nd}` of the two names are understood (LeRobot's v3.0 templates
/// use `:03d`; the v2.1 view of [`crate::v21`] maps `{episode_index:06d}` onto
/// `{file_index:06d}`); Python's `:0Nd` pads to at least N digits, so larger numbers are
/// written in full, as Python would.
pub fn format_path(template: &str, chunk_index: u64, file_index: u64) -> String {
    let mut out = String::with_capacity(template.len() + 8);
    let mut rest = template;
    while let Some(open) = rest.find('{') {
        out.push_str(&rest[..open]);
        let after = &rest[open..];
        let Some(close) = after.find('}') else {
            break;
        };
        let field = &after[1..close];
        let (name, spec) = field.split_once(':').unwrap_or((field, ""));
        let value = match name {
            "chunk_index" => Some(chunk_index),
            "file_index" => Some(file_index),
            _ => None,
        };
        let width = spec
            .strip_prefix('0')
            .and_then(|w| w.strip_suffix('d'))
            .and_then(|w| w.parse::<usize>().ok())
            .filter(|w| *w <= 20);
        match (value, spec.is_empty(), width) {
            (Some(v), true, _) => out.push_str(&v.to_string()),
            (Some(v), false, Some(w)) => out.push_str(&format!("{v:0w$}")),
            // Anything else (another name, another spec) is left as written.
            _ => out.push_str(&after[..=close]),
        }
        rest = &after[close + 1..];
    }
    out.push_str(rest);
    out
}

/// A video file's path under `template` (`video_path` of info.json).
pub fn video_file(template: &str, key: &str, chunk_index: u64, file_index: u64) -> String {
    format_path(
        &template.replace("{video_key}", key),
        chunk_index,
        file_index,
    )
}

/// Relative path of a data file.
pub fn data_file(chunk_index: u64, file_index: u64) -> String {
    format_path(DEFAULT_DATA_PATH, chunk_index, file_index)
}

/// Relative path of an episodes file.
pub fn episodes_file(chunk_index: u64, file_index: u64) -> String {
    format_path(DEFAULT_EPISODES_PATH, chunk_index, file_index)
}

/// One entry of `info.json`'s `features`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FeatureInfo {
    /// `float32`, `int64`, `image`, `video`, `string`, `bool`, ...
    pub dtype: String,
    /// Shape of one frame's value: `[1]` for scalars, `[dim]` for vectors, `[h, w, c]` for cameras.
    pub shape: Vec<u64>,
    /// Dimension names: `null`, a list, or (older LeRobot) an object such as `{"motors": [...]}`.
    #[serde(default)]
    pub names: serde_json::Value,
    /// Anything else LeRobot puts there (`info` for videos, `fps` in older datasets).
    #[serde(flatten)]
    pub extra: std::collections::BTreeMap<String, serde_json::Value>,
}

impl FeatureInfo {
    /// A camera: an `image` feature, or a `video` one (per-channel image stats for both).
    pub fn is_camera(&self) -> bool {
        self.dtype == "image" || self.dtype == "video"
    }

    /// Dimension names when `names` is a list of strings, or an object holding exactly one
    /// such list (LeRobot v2 style `{"motors": [...]}`).
    pub fn name_list(&self) -> Option<Vec<String>> {
        let list = match &self.names {
            serde_json::Value::Array(a) => a,
            serde_json::Value::Object(o) if o.len() == 1 => match o.values().next() {
                Some(serde_json::Value::Array(a)) => a,
                _ => return None,
            },
            _ => return None,
        };
        list.iter().map(|v| v.as_str().map(str::to_owned)).collect()
    }
}

/// `features` in file order. A plain map would sort the keys, and the order is the
/// column order LeRobot users see; serde_json's `preserve_order` is workspace-wide, so
/// the order is kept here instead.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Features(pub Vec<(String, FeatureInfo)>);

impl Features {
    /// The feature with this key.
    pub fn get(&self, key: &str) -> Option<&FeatureInfo> {
        self.0.iter().find(|(k, _)| k == key).map(|(_, f)| f)
    }

    /// Iterates in file order.
    pub fn iter(&self) -> impl Iterator<Item = (&str, &FeatureInfo)> {
        self.0.iter().map(|(k, f)| (k.as_str(), f))
    }
}

impl Serialize for Features {
    fn serialize<S: Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        let mut map = serializer.serialize_map(Some(self.0.len()))?;
        for (k, v) in &self.0 {
            map.serialize_entry(k, v)?;
        }
        map.end()
    }
}

impl<'de> Deserialize<'de> for Features {
    fn deserialize<D: Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        struct V;
        impl<'de> Visitor<'de> for V {
            type Value = Features;
            fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
                f.write_str("an object of features")
            }
            fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<Features, A::Error> {
                let mut out = Vec::new();
                while let Some((k, v)) = map.next_entry::<String, FeatureInfo>()? {
                    if out
                        .iter()
                        .any(|(seen, _): &(String, FeatureInfo)| *seen == k)
                    {
                        return Err(serde::de::Error::custom(format!("duplicate feature {k:?}")));
                    }
                    out.push((k, v));
                }
                Ok(Features(out))
            }
        }
        deserializer.deserialize_map(V)
    }
}

fn serialize_mb<S: Serializer>(v: &f64, s: S) -> Result<S::Ok, S::Error> {
    // LeRobot writes integers here; keep integers integers so the file reads the same.
    if v.fract() == 0.0 && *v >= 0.0 && *v < 9.0e15 {
        s.serialize_u64(*v as u64)
    } else {
        s.serialize_f64(*v)
    }
}

/// `meta/info.json`. Field order is LeRobot's (`create_empty_dataset_info`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Info {
    /// `v3.0`.
    pub codebase_version: String,
    /// Robot name or `null`.
    #[serde(default)]
    pub robot_type: Option<String>,
    /// Number of episodes.
    pub total_episodes: u64,
    /// Number of frames (rows of all data files).
    pub total_frames: u64,
    /// Number of distinct tasks.
    pub total_tasks: u64,
    /// Files per chunk folder.
    #[serde(default = "default_chunks_size")]
    pub chunks_size: u64,
    /// Data file size limit (MiB).
    #[serde(default = "default_data_mb", serialize_with = "serialize_mb")]
    pub data_files_size_in_mb: f64,
    /// Video file size limit (MiB).
    #[serde(default = "default_video_mb", serialize_with = "serialize_mb")]
    pub video_files_size_in_mb: f64,
    /// Frame rate.
    pub fps: u32,
    /// `{"train": "0:N"}`.
    #[serde(default)]
    pub splits: std::collections::BTreeMap<String, String>,
    /// Data file template.
    pub data_path: String,
    /// Video file template, `null` without videos.
    #[serde(default)]
    pub video_path: Option<String>,
    /// Every column, with dtype, shape and names.
    pub features: Features,
    /// Keys this crate does not know (kept when read).
    #[serde(flatten)]
    pub extra: std::collections::BTreeMap<String, serde_json::Value>,
}

fn default_chunks_size() -> u64 {
    DEFAULT_CHUNK_SIZE.into()
}
fn default_data_mb() -> f64 {
    DEFAULT_DATA_FILE_SIZE_IN_MB.into()
}
fn default_video_mb() -> f64 {
    DEFAULT_VIDEO_FILE_SIZE_IN_MB.into()
}

impl Info {
    /// The video features, in info.json order: key, width, height (from `shape`, 0 where
    /// missing).
    pub fn video_features(&self) -> impl Iterator<Item = (&str, u32, u32)> {
        self.features
            .iter()
            .filter(|(_, f)| f.dtype == "video")
            .map(|(k, f)| {
                let dim = |i: usize| f.shape.get(i).copied().unwrap_or(0) as u32;
                (k, dim(1), dim(0))
            })
    }

    /// Reads and checks `meta/info.json` of the dataset at `root`.
    pub fn read(root: &Path) -> Result<Info> {
        let path = root.join(INFO_PATH);
        let text = std::fs::read(&path).map_err(|e| Error::io(&path, e))?;
        let info: Info = serde_json::from_slice(&text).map_err(|source| Error::Json {
            path: path.clone(),
            cause: source,
        })?;
        if !info.codebase_version.starts_with("v3.") {
            return Err(Error::format(
                &path,
                format!(
                    "codebase_version {:?}: only LeRobot v3.x datasets are supported",
                    info.codebase_version
                ),
            ));
        }
        if info.chunks_size == 0 {
            return Err(Error::format(&path, "chunks_size is 0"));
        }
        Ok(info)
    }

    /// Pretty JSON with LeRobot's 4-space indent and a final newline.
    pub fn to_json_bytes(&self) -> Vec<u8> {
        to_pretty_json(self)
    }
}

/// `json.dump(..., indent=4)` style output; serde_json keeps non-ASCII as UTF-8 like
/// LeRobot's `ensure_ascii=False`.
pub(crate) fn to_pretty_json<T: Serialize>(value: &T) -> Vec<u8> {
    let mut out = Vec::new();
    let fmt = serde_json::ser::PrettyFormatter::with_indent(b"    ");
    let mut ser = serde_json::Serializer::with_formatter(&mut out, fmt);
    // Serializing our own types into a Vec cannot fail: no maps with non-string keys.
    if value.serialize(&mut ser).is_err() {
        out.clear();
    }
    out.push(b'\n');
    out
}

/// Joins a relative path of the layout (always `/`-separated) onto `root`.
pub(crate) fn join(root: &Path, rel: &str) -> PathBuf {
    rel.split('/')
        .fold(root.to_path_buf(), |p, part| p.join(part))
}
