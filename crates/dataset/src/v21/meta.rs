//! The v2.1 meta files: `info.json` with its v2.1 keys, the three JSON Lines files, and the
//! v2.1 dataset seen as a [`Dataset`] (one "file" per episode) so that the v3.0 reader and
//! validator read its rows and videos unchanged.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::layout::{self, Features, Info};
use crate::reader::{Dataset, EpisodeMeta, VideoLocation};

use super::{EPISODES_PATH, EPISODES_STATS_PATH, TASKS_PATH};

/// `meta/info.json` of a v2.1 dataset, field order as LeRobot 0.3.x's
/// `create_empty_dataset_info` writes it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct InfoV21 {
    /// `v2.1`.
    pub codebase_version: String,
    /// Robot name or `null`.
    #[serde(default)]
    pub robot_type: Option<String>,
    /// Number of episodes.
    pub total_episodes: u64,
    /// Number of frames.
    pub total_frames: u64,
    /// Number of distinct tasks.
    pub total_tasks: u64,
    /// Episodes × video features.
    pub total_videos: u64,
    /// Chunk folders: `ceil(total_episodes / chunks_size)`.
    pub total_chunks: u64,
    /// Episodes per chunk folder.
    pub chunks_size: u64,
    /// Frame rate.
    pub fps: u32,
    /// `{"train": "0:N"}`.
    #[serde(default)]
    pub splits: std::collections::BTreeMap<String, String>,
    /// `data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet`.
    pub data_path: String,
    /// `videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4`, or `null`.
    #[serde(default)]
    pub video_path: Option<String>,
    /// Every column, with dtype, shape and names (video features with their `info` block).
    pub features: Features,
    /// Keys this crate does not know (kept when read).
    #[serde(flatten)]
    pub extra: std::collections::BTreeMap<String, serde_json::Value>,
}

/// One line of `meta/episodes.jsonl`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeLine {
    /// `episode_index`.
    pub episode_index: u64,
    /// The episode's tasks.
    pub tasks: Vec<String>,
    /// Frames.
    pub length: u64,
}

/// One line of `meta/tasks.jsonl`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TaskLine {
    /// `task_index`.
    pub task_index: u64,
    /// The task string.
    pub task: String,
}

/// One line of `meta/episodes_stats.jsonl`: `stats` maps each feature (info.json order) to
/// its `min`/`max`/`mean`/`std`/`count` lists.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StatsLine<T = serde_json::Value> {
    /// `episode_index`.
    pub episode_index: u64,
    /// Per feature: the five stats.
    pub stats: Ordered<T>,
}

/// The five stats of one feature in LeRobot's order (`get_feature_stats`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FiveStats {
    /// Per dimension (per channel as `[[v]]` for cameras).
    pub min: serde_json::Value,
    /// Per dimension.
    pub max: serde_json::Value,
    /// Per dimension.
    pub mean: serde_json::Value,
    /// Per dimension, population.
    pub std: serde_json::Value,
    /// `[frames]` (cameras: frames sampled).
    pub count: serde_json::Value,
}

/// A JSON object that keeps its keys in order (serde_json's own map sorts them; LeRobot
/// writes features in info.json order).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Ordered<T>(pub Vec<(String, T)>);

impl<T> Ordered<T> {
    /// The value of `key`.
    pub fn get(&self, key: &str) -> Option<&T> {
        self.0.iter().find(|(k, _)| k == key).map(|(_, v)| v)
    }

    /// The keys in order.
    pub fn keys(&self) -> impl Iterator<Item = &str> {
        self.0.iter().map(|(k, _)| k.as_str())
    }
}

impl<T: Serialize> Serialize for Ordered<T> {
    fn serialize<S: serde::Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        use serde::ser::SerializeMap;
        let mut m = s.serialize_map(Some(self.0.len()))?;
        for (k, v) in &self.0 {
            m.serialize_entry(k, v)?;
        }
        m.end()
    }
}

impl<'de, T: Deserialize<'de>> Deserialize<'de> for Ordered<T> {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        struct V<T>(std::marker::PhantomData<T>);
        impl<'de, T: Deserialize<'de>> serde::de::Visitor<'de> for V<T> {
            type Value = Ordered<T>;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("an object")
            }
            fn visit_map<A: serde::de::MapAccess<'de>>(
                self,
                mut map: A,
            ) -> std::result::Result<Ordered<T>, A::Error> {
                let mut out = Vec::new();
                while let Some((k, v)) = map.next_entry::<String, T>()? {
                    out.push((k, v));
                }
                Ok(Ordered(out))
            }
        }
        d.deserialize_map(V(std::marker::PhantomData))
    }
}

/// Every meta file of a v2.1 dataset, parsed.
#[derive(Debug, Clone)]
pub struct MetaV21 {
    /// `meta/info.json`.
    pub info: InfoV21,
    /// `meta/episodes.jsonl`, in file order.
    pub episodes: Vec<EpisodeLine>,
    /// `meta/tasks.jsonl`, in file order.
    pub tasks: Vec<TaskLine>,
    /// `meta/episodes_stats.jsonl`, in file order.
    pub stats: Vec<StatsLine>,
}

impl MetaV21 {
    /// Reads and parses the four meta files of the v2.1 dataset at `root`.
    pub fn read(root: &Path) -> Result<MetaV21> {
        let path = layout::join(root, layout::INFO_PATH);
        let bytes = std::fs::read(&path).map_err(|e| Error::io(&path, e))?;
        let info: InfoV21 = serde_json::from_slice(&bytes).map_err(|cause| Error::Json {
            path: path.clone(),
            cause,
        })?;
        if info.codebase_version != super::CODEBASE_VERSION {
            return Err(Error::format(
                &path,
                format!(
                    "codebase_version {:?}: this is not a LeRobot v2.1 dataset",
                    info.codebase_version
                ),
            ));
        }
        if info.chunks_size == 0 {
            return Err(Error::format(&path, "chunks_size is 0"));
        }
        Ok(MetaV21 {
            info,
            episodes: read_jsonl(root, EPISODES_PATH)?,
            tasks: read_jsonl(root, TASKS_PATH)?,
            stats: read_jsonl(root, EPISODES_STATS_PATH)?,
        })
    }

    /// The dataset as the v3.0 reader sees it: `data_path`/`video_path` with
    /// `{episode_chunk}` → `{chunk_index}` and `{episode_index}` → `{file_index}`, each episode
    /// in "file" `(episode_index / chunks_size, episode_index)`, its video from 0 s. Episodes
    /// must be numbered 0..N in order and tasks 0..T (else a format error naming the file).
    pub fn view(&self, root: &Path) -> Result<Dataset> {
        let info = &self.info;
        let tasks = self.task_strings(root)?;
        let video_keys: Vec<String> = info
            .features
            .iter()
            .filter(|(_, f)| f.dtype == "video")
            .map(|(k, _)| k.to_string())
            .collect();
        let mut episodes = Vec::with_capacity(self.episodes.len());
        let mut from = 0u64;
        for (i, e) in self.episodes.iter().enumerate() {
            if e.episode_index != i as u64 {
                return Err(Error::format(
                    layout::join(root, EPISODES_PATH),
                    format!(
                        "line {}: episode_index {} where {i} was expected (episodes are numbered 0..N in order)",
                        i + 1,
                        e.episode_index
                    ),
                ));
            }
            let chunk = e.episode_index / info.chunks_size;
            let to = from.checked_add(e.length).ok_or_else(|| {
                Error::format(layout::join(root, EPISODES_PATH), "lengths overflow")
            })?;
            episodes.push(EpisodeMeta {
                episode_index: e.episode_index,
                tasks: e.tasks.clone(),
                length: e.length,
                data_chunk_index: chunk,
                data_file_index: e.episode_index,
                dataset_from_index: from,
                dataset_to_index: to,
                metadata: None,
                videos: video_keys
                    .iter()
                    .map(|key| VideoLocation {
                        key: key.clone(),
                        chunk_index: chunk,
                        file_index: e.episode_index,
                        from_timestamp: 0.0,
                        to_timestamp: e.length as f64 / f64::from(info.fps.max(1)),
                    })
                    .collect(),
            });
            from = to;
        }
        let view_info = Info {
            codebase_version: info.codebase_version.clone(),
            robot_type: info.robot_type.clone(),
            total_episodes: info.total_episodes,
            total_frames: info.total_frames,
            total_tasks: info.total_tasks,
            chunks_size: info.chunks_size,
            data_files_size_in_mb: layout::DEFAULT_DATA_FILE_SIZE_IN_MB.into(),
            video_files_size_in_mb: layout::DEFAULT_VIDEO_FILE_SIZE_IN_MB.into(),
            fps: info.fps,
            splits: info.splits.clone(),
            data_path: view_template(&info.data_path),
            video_path: info.video_path.as_deref().map(view_template),
            features: info.features.clone(),
            extra: Default::default(),
        };
        Ok(Dataset::from_parts(root, view_info, tasks, episodes, None))
    }

    /// Task strings indexed by `task_index` (every index 0..T exactly once).
    pub fn task_strings(&self, root: &Path) -> Result<Vec<String>> {
        let mut tasks: Vec<Option<String>> = vec![None; self.tasks.len()];
        for t in &self.tasks {
            match tasks.get_mut(t.task_index as usize) {
                Some(slot @ None) => *slot = Some(t.task.clone()),
                _ => {
                    return Err(Error::format(
                        layout::join(root, TASKS_PATH),
                        format!(
                            "task_index {} is repeated or not in 0..{}",
                            t.task_index,
                            self.tasks.len()
                        ),
                    ))
                }
            }
        }
        Ok(tasks.into_iter().flatten().collect())
    }
}

/// A v2.1 path template in the v3.0 reader's names.
fn view_template(t: &str) -> String {
    t.replace("{episode_chunk", "{chunk_index")
        .replace("{episode_index", "{file_index")
}

/// LeRobot's own template filled in (`str.format(episode_chunk=, episode_index=,
/// video_key=)`).
pub fn v21_path(template: &str, chunk: u64, episode: u64, video_key: Option<&str>) -> String {
    let t = view_template(template);
    let t = match video_key {
        Some(k) => t.replace("{video_key}", k),
        None => t,
    };
    layout::format_path(&t, chunk, episode)
}

/// Parses one JSON Lines file: one object per non-empty line (what `jsonlines` reads).
fn read_jsonl<T: serde::de::DeserializeOwned>(root: &Path, rel: &str) -> Result<Vec<T>> {
    let path = layout::join(root, rel);
    let text = std::fs::read(&path).map_err(|e| Error::io(&path, e))?;
    let mut out = Vec::new();
    for (i, line) in text.split(|b| *b == b'\n').enumerate() {
        if line.iter().all(u8::is_ascii_whitespace) {
            continue;
        }
        let v = serde_json::from_slice(line)
            .map_err(|cause| Error::format(&path, format!("line {}: {cause}", i + 1)))?;
        out.push(v);
    }
    Ok(out)
}

/// JSON as Python's `json.dumps` writes it by default (what `jsonlines` and LeRobot's
/// `append_jsonlines` write): `", "` between items, `": "` after keys, UTF-8 kept.
pub(crate) fn to_python_json<T: Serialize>(value: &T) -> Vec<u8> {
    struct Py;
    impl serde_json::ser::Formatter for Py {
        fn begin_array_value<W: ?Sized + std::io::Write>(
            &mut self,
            w: &mut W,
            first: bool,
        ) -> std::io::Result<()> {
            if first {
                Ok(())
            } else {
                w.write_all(b", ")
            }
        }
        fn begin_object_key<W: ?Sized + std::io::Write>(
            &mut self,
            w: &mut W,
            first: bool,
        ) -> std::io::Result<()> {
            if first {
                Ok(())
            } else {
                w.write_all(b", ")
            }
        }
        fn begin_object_value<W: ?Sized + std::io::Write>(
            &mut self,
            w: &mut W,
        ) -> std::io::Result<()> {
            w.write_all(b": ")
        }
    }
    let mut out = Vec::new();
    let mut ser = serde_json::Serializer::with_formatter(&mut out, Py);
    // Our own types into a Vec: no non-string keys, so this cannot fail.
    if value.serialize(&mut ser).is_err() {
        out.clear();
    }
    out
}

/// A JSON Lines file's bytes: each item on its own line, newline-terminated.
pub(crate) fn jsonl_bytes<T: Serialize>(items: &[T]) -> Vec<u8> {
    let mut out = Vec::new();
    for item in items {
        out.extend(to_python_json(item));
        out.push(b'\n');
    }
    out
}
