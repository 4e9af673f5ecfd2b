//! Reader of LeRobot v3.0 frame datasets — ours and LeRobot's own.
//!
//! Liberal in what it accepts: vectors as fixed-size lists, lists or large lists of
//! float32/float64 (or a bare float column for shape `[1]`), any integer width for the
//! index columns, images as `struct{bytes, path}` with binary, large binary or binary view
//! bytes (the decoders of [`crate::columns`]), extra columns ignored, episodes split over
//! row groups in any way. Damaged files give an error naming the file, never a panic (the
//! Parquet decoder is run under `catch_unwind` as a last line of defence).

use std::collections::VecDeque;
use std::fs::File;
use std::panic::AssertUnwindSafe;
use std::path::{Path, PathBuf};

use arrow_array::{Array, ArrayRef, RecordBatch};
use bytes::Bytes;
use parquet::arrow::arrow_reader::{ParquetRecordBatchReader, ParquetRecordBatchReaderBuilder};
use parquet::arrow::ProjectionMask;

use crate::columns;
use crate::error::{Error, Result};
use crate::layout::{self, Info, METADATA_COLUMN};
use crate::spec::{ACTION_KEY, STATE_KEY};

/// One row of the episodes table.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeMeta {
    /// `episode_index`.
    pub episode_index: u64,
    /// Tasks of the episode (`tasks`).
    pub tasks: Vec<String>,
    /// Frames (`length`).
    pub length: u64,
    /// `data/chunk_index`.
    pub data_chunk_index: u64,
    /// `data/file_index`.
    pub data_file_index: u64,
    /// Global index of the first frame (`dataset_from_index`).
    pub dataset_from_index: u64,
    /// One past the global index of the last frame (`dataset_to_index`).
    pub dataset_to_index: u64,
    /// Our provenance column (`quovla/metadata`), when present.
    pub metadata: Option<serde_json::Map<String, serde_json::Value>>,
    /// Where each video feature's frames are (info.json order).
    pub videos: Vec<VideoLocation>,
}

/// One episode's frames of one video feature: the episodes table's `videos/{key}/...`.
#[derive(Debug, Clone, PartialEq)]
pub struct VideoLocation {
    /// The feature key.
    pub key: String,
    /// `videos/{key}/chunk_index`.
    pub chunk_index: u64,
    /// `videos/{key}/file_index`.
    pub file_index: u64,
    /// `videos/{key}/from_timestamp`: where the episode starts in the file, seconds.
    pub from_timestamp: f64,
    /// `videos/{key}/to_timestamp`.
    pub to_timestamp: f64,
}

/// A float vector column of one episode.
#[derive(Debug, Clone, PartialEq)]
pub struct VectorData {
    /// Feature key.
    pub key: String,
    /// Values per frame.
    pub dim: usize,
    /// `frames × dim` values, row-major.
    pub values: Vec<f32>,
}

impl VectorData {
    /// Frame `i`'s values.
    pub fn row(&self, i: usize) -> Option<&[f32]> {
        self.values.get(i * self.dim..(i + 1) * self.dim)
    }
}

/// A camera of one episode: its frames.
#[derive(Debug, Clone, PartialEq)]
pub struct ImageData {
    /// Feature key.
    pub key: String,
    /// Per frame: encoded bytes (PNG, JPEG, ...) of an image feature, or packed RGB8 of a
    /// video feature's decoded frame (then [`rgb_size`](Self::rgb_size) is set).
    pub frames: Vec<Bytes>,
    /// `(width, height)` when `frames` are decoded video frames (packed RGB8).
    pub rgb_size: Option<(u32, u32)>,
}

/// All frames of one episode, column by column.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct EpisodeData {
    /// `episode_index`.
    pub episode_index: u64,
    /// `timestamp` per frame.
    pub timestamps: Vec<f32>,
    /// `frame_index` per frame.
    pub frame_index: Vec<i64>,
    /// `index` (global frame index) per frame.
    pub index: Vec<i64>,
    /// `task_index` per frame.
    pub task_index: Vec<i64>,
    /// Float vector features (state, action, others), in `info.json` order.
    pub vectors: Vec<VectorData>,
    /// Image features, in `info.json` order (empty when images were not asked for).
    pub images: Vec<ImageData>,
}

impl EpisodeData {
    /// Frames in the episode.
    pub fn len(&self) -> usize {
        self.timestamps.len()
    }

    /// True without frames.
    pub fn is_empty(&self) -> bool {
        self.timestamps.is_empty()
    }

    /// The vector feature `key`.
    pub fn vector(&self, key: &str) -> Option<&VectorData> {
        self.vectors.iter().find(|v| v.key == key)
    }

    /// `observation.state`.
    pub fn state(&self) -> Option<&VectorData> {
        self.vector(STATE_KEY)
    }

    /// `action`.
    pub fn action(&self) -> Option<&VectorData> {
        self.vector(ACTION_KEY)
    }

    /// The camera `key`.
    pub fn images(&self, key: &str) -> Option<&ImageData> {
        self.images.iter().find(|v| v.key == key)
    }
}

/// Which columns to read.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ReadOptions {
    /// Read image columns (the bulk of the bytes); stats and chunking need only vectors.
    pub images: bool,
    /// With `images`, what to read of the video features.
    pub videos: VideoFrames,
}

/// What [`ReadOptions`] reads of a video feature's frames.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum VideoFrames {
    /// Decoded, packed RGB8 ([`ImageData::rgb_size`] set): stats, validate.
    Decoded,
    /// [Frame units](quovla_video::decode_frame_unit), compressed, each decodable alone: the
    /// chunk dataset's form.
    Units,
    /// Not read (merge copies the compressed samples itself).
    Skip,
}

impl Default for ReadOptions {
    fn default() -> Self {
        ReadOptions {
            images: true,
            videos: VideoFrames::Decoded,
        }
    }
}

/// An opened frame dataset: its meta files, with the data read on demand.
#[derive(Debug, Clone)]
pub struct Dataset {
    root: PathBuf,
    info: Info,
    tasks: Vec<String>,
    episodes: Vec<EpisodeMeta>,
    stats: Option<serde_json::Value>,
}

impl Dataset {
    /// Reads `meta/info.json`, `meta/tasks.parquet`, `meta/episodes/*/*.parquet` and (if
    /// present) `meta/stats.json`.
    pub fn open(root: &Path) -> Result<Dataset> {
        let info = Info::read(root)?;
        let tasks = read_tasks(&layout::join(root, layout::TASKS_PATH))?;
        let video_keys: Vec<String> = info.video_features().map(|(k, ..)| k.into()).collect();
        let episodes = read_episodes(root, &video_keys)?;
        let stats_path = layout::join(root, layout::STATS_PATH);
        let stats = match std::fs::read(&stats_path) {
            Ok(b) => Some(serde_json::from_slice(&b).map_err(|source| Error::Json {
                path: stats_path.clone(),
                cause: source,
            })?),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => None,
            Err(e) => return Err(Error::io(&stats_path, e)),
        };
        Ok(Dataset {
            root: root.to_path_buf(),
            info,
            tasks,
            episodes,
            stats,
        })
    }

    /// A dataset from meta already read by another layout's reader (the v2.1 view of
    /// [`crate::v21`]): the data is then read on demand like a v3.0 dataset's.
    pub(crate) fn from_parts(
        root: &Path,
        info: Info,
        tasks: Vec<String>,
        episodes: Vec<EpisodeMeta>,
        stats: Option<serde_json::Value>,
    ) -> Dataset {
        Dataset {
            root: root.to_path_buf(),
            info,
            tasks,
            episodes,
            stats,
        }
    }

    /// The dataset folder.
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// `meta/info.json`.
    pub fn info(&self) -> &Info {
        &self.info
    }

    /// Task strings, indexed by `task_index`.
    pub fn tasks(&self) -> &[String] {
        &self.tasks
    }

    /// The episodes table, sorted by `episode_index`.
    pub fn episodes(&self) -> &[EpisodeMeta] {
        &self.episodes
    }

    /// `meta/stats.json` as JSON, if the dataset has one.
    pub fn stats(&self) -> Option<&serde_json::Value> {
        self.stats.as_ref()
    }

    /// Data files the episodes point to, in (chunk, file) order.
    pub fn data_files(&self) -> Vec<PathBuf> {
        let mut idx: Vec<(u64, u64)> = self
            .episodes
            .iter()
            .map(|e| (e.data_chunk_index, e.data_file_index))
            .collect();
        idx.sort_unstable();
        idx.dedup();
        idx.into_iter()
            .map(|(c, f)| {
                layout::join(&self.root, &layout::format_path(&self.info.data_path, c, f))
            })
            .collect()
    }

    /// Iterates over all episodes in file order, one at a time (memory: one row group plus
    /// one episode).
    pub fn read_episodes(&self, options: ReadOptions) -> EpisodeReader {
        EpisodeReader {
            files: self.data_files().into(),
            plan: ColumnPlan::new(&self.info, options),
            videos: VideoSource::new(self, options),
            episodes: self.episodes.clone(),
            current: None,
            pending: None,
            ready: VecDeque::new(),
            failed: false,
        }
    }

    /// Reads one episode by `episode_index`.
    pub fn read_episode(&self, episode_index: u64, options: ReadOptions) -> Result<EpisodeData> {
        let meta = self
            .episodes
            .iter()
            .find(|e| e.episode_index == episode_index)
            .ok_or_else(|| {
                Error::format(
                    layout::join(&self.root, layout::EPISODES_DIR),
                    format!("no episode {episode_index}"),
                )
            })?;
        let path = layout::join(
            &self.root,
            &layout::format_path(
                &self.info.data_path,
                meta.data_chunk_index,
                meta.data_file_index,
            ),
        );
        let mut reader = EpisodeReader {
            files: VecDeque::from([path.clone()]),
            plan: ColumnPlan::new(&self.info, options),
            videos: VideoSource::new(self, options),
            episodes: vec![meta.clone()],
            current: None,
            pending: None,
            ready: VecDeque::new(),
            failed: false,
        };
        for ep in reader.by_ref() {
            let ep = ep?;
            if ep.episode_index == episode_index {
                return Ok(ep);
            }
        }
        Err(Error::format(
            path,
            format!("episode {episode_index} is not in this file"),
        ))
    }
}

/// Runs a Parquet call, turning a decoder panic into an error naming the file.
pub(crate) fn guarded<T>(path: &Path, f: impl FnOnce() -> Result<T>) -> Result<T> {
    match std::panic::catch_unwind(AssertUnwindSafe(f)) {
        Ok(r) => r,
        Err(_) => Err(Error::format(
            path,
            "the Parquet decoder failed on this file (corrupt?)",
        )),
    }
}

/// Opens a Parquet file, reading the root columns `keep` selects (all when `None`).
pub(crate) fn open_parquet(
    path: &Path,
    keep: Option<&dyn Fn(&str) -> bool>,
) -> Result<ParquetRecordBatchReader> {
    guarded(path, || {
        let file = File::open(path).map_err(|e| Error::io(path, e))?;
        let builder =
            ParquetRecordBatchReaderBuilder::try_new(file).map_err(|e| Error::parquet(path, e))?;
        let builder = match keep {
            Some(keep) => {
                let roots: Vec<usize> = builder
                    .schema()
                    .fields()
                    .iter()
                    .enumerate()
                    .filter(|(_, f)| keep(f.name()))
                    .map(|(i, _)| i)
                    .collect();
                let mask = ProjectionMask::roots(builder.parquet_schema(), roots);
                builder.with_projection(mask)
            }
            None => builder,
        };
        builder
            .with_batch_size(4096)
            .build()
            .map_err(|e| Error::parquet(path, e))
    })
}

pub(crate) fn next_batch(
    path: &Path,
    reader: &mut ParquetRecordBatchReader,
) -> Result<Option<RecordBatch>> {
    guarded(path, || match reader.next() {
        None => Ok(None),
        Some(Ok(b)) => Ok(Some(b)),
        Some(Err(e)) => Err(Error::arrow(path, e)),
    })
}

pub(crate) fn read_all(
    path: &Path,
    keep: Option<&dyn Fn(&str) -> bool>,
) -> Result<Vec<RecordBatch>> {
    let mut r = open_parquet(path, keep)?;
    let mut out = Vec::new();
    while let Some(b) = next_batch(path, &mut r)? {
        out.push(b);
    }
    Ok(out)
}

// The column decoders live in `crate::columns`; these name the file in their errors, as
// every error of this crate does (the validator calls them too).

pub(crate) fn column<'a>(path: &Path, batch: &'a RecordBatch, name: &str) -> Result<&'a ArrayRef> {
    columns::column(batch, name).map_err(|e| e.in_file(path))
}

/// Any integer column as i64 (no nulls); see [`columns::ints`].
pub(crate) fn ints(path: &Path, name: &str, a: &dyn Array) -> Result<Vec<i64>> {
    columns::ints(name, a).map_err(|e| e.in_file(path))
}

fn non_negative_ints(path: &Path, name: &str, a: &dyn Array) -> Result<Vec<u64>> {
    columns::non_negative_ints(name, a).map_err(|e| e.in_file(path))
}

/// A float column (float32 or float64) as f32; see [`columns::floats`].
pub(crate) fn floats(path: &Path, name: &str, a: &dyn Array) -> Result<Vec<f32>> {
    columns::floats(name, a).map_err(|e| e.in_file(path))
}

/// A vector column as (values per row, values); see [`columns::vectors`].
pub(crate) fn vectors(path: &Path, name: &str, a: &dyn Array) -> Result<(usize, Vec<f32>)> {
    let v = columns::vectors(name, a).map_err(|e| e.in_file(path))?;
    Ok((v.dim, v.values))
}

/// An image column's bytes per row, every row required; see [`columns::images`].
pub(crate) fn images(path: &Path, name: &str, a: &dyn Array) -> Result<Vec<Bytes>> {
    columns::images(name, a).map_err(|e| e.in_file(path))
}

/// Any string column as owned strings (no nulls); see [`columns::strings`].
pub(crate) fn strings(path: &Path, name: &str, a: &dyn Array) -> Result<Vec<String>> {
    columns::strings(name, a).map_err(|e| e.in_file(path))
}

fn string_lists(path: &Path, name: &str, a: &dyn Array) -> Result<Vec<Vec<String>>> {
    columns::string_lists(name, a).map_err(|e| e.in_file(path))
}

fn read_tasks(path: &Path) -> Result<Vec<String>> {
    let batches = read_all(path, None)?;
    let schema = match batches.first() {
        Some(b) => b.schema(),
        None => return Ok(Vec::new()),
    };
    // pandas stores the index as a column named after it, or `__index_level_0__` when
    // unnamed (as LeRobot writes it); its metadata says which.
    let pandas_index = schema
        .metadata()
        .get("pandas")
        .and_then(|m| serde_json::from_str::<serde_json::Value>(m).ok())
        .and_then(|m| m["index_columns"][0].as_str().map(str::to_owned));
    let task_col = ["task".to_string(), "__index_level_0__".to_string()]
        .into_iter()
        .chain(pandas_index)
        .find(|c| schema.column_with_name(c).is_some())
        .ok_or_else(|| Error::format(path, "no task column (\"task\" or the pandas index)"))?;
    let mut pairs = Vec::new();
    for b in &batches {
        let t = strings(path, &task_col, column(path, b, &task_col)?.as_ref())?;
        let i = non_negative_ints(path, "task_index", column(path, b, "task_index")?.as_ref())?;
        pairs.extend(i.into_iter().zip(t));
    }
    let mut tasks: Vec<Option<String>> = vec![None; pairs.len()];
    for (i, t) in pairs {
        match tasks.get_mut(i as usize) {
            Some(slot @ None) => *slot = Some(t),
            _ => {
                return Err(Error::format(
                    path,
                    format!("task_index {i} is repeated or out of 0..{}", tasks.len()),
                ))
            }
        }
    }
    tasks
        .into_iter()
        .map(|t| t.ok_or_else(|| Error::format(path, "task indices have gaps")))
        .collect()
}

fn read_episodes(root: &Path, video_keys: &[String]) -> Result<Vec<EpisodeMeta>> {
    let dir = layout::join(root, layout::EPISODES_DIR);
    let mut files = Vec::new();
    let chunks = std::fs::read_dir(&dir).map_err(|e| Error::io(&dir, e))?;
    for chunk in chunks {
        let chunk = chunk.map_err(|e| Error::io(&dir, e))?.path();
        if !chunk.is_dir() {
            continue;
        }
        for f in std::fs::read_dir(&chunk).map_err(|e| Error::io(&chunk, e))? {
            let f = f.map_err(|e| Error::io(&chunk, e))?.path();
            if f.extension().is_some_and(|e| e == "parquet") {
                files.push(f);
            }
        }
    }
    // LeRobot's load_nested_dataset: sorted(glob("*/*.parquet")).
    files.sort();
    let mut out = Vec::new();
    let keep = |name: &str| !name.starts_with("stats/");
    for path in &files {
        for b in read_all(path, Some(&keep))? {
            let int = |name: &str| -> Result<Vec<u64>> {
                non_negative_ints(path, name, column(path, &b, name)?.as_ref())
            };
            let ep = int("episode_index")?;
            let chunk = int("data/chunk_index")?;
            let file = int("data/file_index")?;
            let from = int("dataset_from_index")?;
            let to = int("dataset_to_index")?;
            let length = match b.column_by_name("length") {
                Some(_) => int("length")?,
                None => to
                    .iter()
                    .zip(&from)
                    .map(|(t, f)| t.saturating_sub(*f))
                    .collect(),
            };
            let tasks = match b.column_by_name("tasks") {
                Some(c) => string_lists(path, "tasks", c.as_ref())?,
                None => vec![Vec::new(); b.num_rows()],
            };
            let mut videos = Vec::with_capacity(video_keys.len());
            for key in video_keys {
                let col = |name: &str| format!("videos/{key}/{name}");
                let times = |name: &str| -> Result<Vec<f64>> {
                    let name = col(name);
                    columns::f64s(&name, column(path, &b, &name)?.as_ref())
                        .map_err(|e| e.in_file(path))
                };
                videos.push((
                    key.clone(),
                    int(&col("chunk_index"))?,
                    int(&col("file_index"))?,
                    times("from_timestamp")?,
                    times("to_timestamp")?,
                ));
            }
            let metadata: Vec<Option<serde_json::Map<String, serde_json::Value>>> =
                match b.column_by_name(METADATA_COLUMN) {
                    Some(c) if c.null_count() == 0 => strings(path, METADATA_COLUMN, c.as_ref())?
                        .iter()
                        .map(|s| serde_json::from_str(s).ok())
                        .collect(),
                    _ => vec![None; b.num_rows()],
                };
            for i in 0..b.num_rows() {
                if to[i] < from[i] || to[i] - from[i] != length[i] {
                    return Err(Error::format(
                        path,
                        format!(
                            "episode {}: dataset_from_index {} / dataset_to_index {} do not match length {}",
                            ep[i], from[i], to[i], length[i]
                        ),
                    ));
                }
                out.push(EpisodeMeta {
                    episode_index: ep[i],
                    tasks: tasks[i].clone(),
                    length: length[i],
                    data_chunk_index: chunk[i],
                    data_file_index: file[i],
                    dataset_from_index: from[i],
                    dataset_to_index: to[i],
                    metadata: metadata[i].clone(),
                    videos: videos
                        .iter()
                        .map(|(key, chunk, file, from, to)| VideoLocation {
                            key: key.clone(),
                            chunk_index: chunk[i],
                            file_index: file[i],
                            from_timestamp: from[i],
                            to_timestamp: to[i],
                        })
                        .collect(),
                });
            }
        }
    }
    out.sort_by_key(|e| e.episode_index);
    if let Some(w) = out
        .windows(2)
        .find(|w| w[0].episode_index == w[1].episode_index)
    {
        return Err(Error::format(
            dir,
            format!("episode {} appears twice", w[0].episode_index),
        ));
    }
    Ok(out)
}

/// Which data columns become what.
#[derive(Debug, Clone)]
struct ColumnPlan {
    vectors: Vec<String>,
    images: Vec<String>,
}

impl ColumnPlan {
    fn new(info: &Info, options: ReadOptions) -> Self {
        let mut plan = ColumnPlan {
            vectors: vec![],
            images: vec![],
        };
        for (key, f) in info.features.iter() {
            if layout::DEFAULT_FEATURE_KEYS.contains(&key) {
                continue;
            }
            match f.dtype.as_str() {
                "image" if options.images => plan.images.push(key.to_string()),
                "float32" | "float64" if f.shape.len() == 1 => plan.vectors.push(key.to_string()),
                _ => {}
            }
        }
        plan
    }

    fn wants(&self, name: &str) -> bool {
        layout::DEFAULT_FEATURE_KEYS.contains(&name)
            || self.vectors.iter().any(|k| k == name)
            || self.images.iter().any(|k| k == name)
    }
}

/// The MP4 files of a dataset's video features: the file an episode's frames are in, and the
/// file last opened per feature kept open (an episode's cameras alternate; the episodes of one
/// file come in a row). The one place that resolves `video_path` (reader, merge, validate).
pub(crate) struct VideoFiles {
    root: PathBuf,
    template: String,
    open: std::collections::HashMap<String, quovla_video::VideoFile>,
}

impl VideoFiles {
    pub(crate) fn new(ds: &Dataset) -> VideoFiles {
        VideoFiles {
            root: ds.root.clone(),
            template: ds
                .info
                .video_path
                .clone()
                .unwrap_or_else(|| layout::DEFAULT_VIDEO_PATH.into()),
            open: Default::default(),
        }
    }

    /// The file `loc` points into.
    pub(crate) fn path(&self, loc: &VideoLocation) -> PathBuf {
        layout::join(
            &self.root,
            &layout::video_file(&self.template, &loc.key, loc.chunk_index, loc.file_index),
        )
    }

    /// That file, opened, or its feature's open one when it is the same.
    pub(crate) fn open(
        &mut self,
        loc: &VideoLocation,
    ) -> std::result::Result<&mut quovla_video::VideoFile, quovla_video::VideoError> {
        let path = self.path(loc);
        match self.open.entry(loc.key.clone()) {
            std::collections::hash_map::Entry::Occupied(mut e) => {
                if e.get().path() != path {
                    e.insert(quovla_video::VideoFile::open(&path)?);
                }
                Ok(e.into_mut())
            }
            std::collections::hash_map::Entry::Vacant(e) => {
                Ok(e.insert(quovla_video::VideoFile::open(&path)?))
            }
        }
    }
}

/// The video features a reader decodes, and their files.
struct VideoSource {
    /// Frame units instead of decoded frames.
    units: bool,
    /// Feature keys with their `(width, height)` from info.json.
    features: Vec<(String, u32, u32)>,
    files: VideoFiles,
}

impl VideoSource {
    fn new(ds: &Dataset, options: ReadOptions) -> Option<VideoSource> {
        let features: Vec<(String, u32, u32)> = ds
            .info
            .video_features()
            .map(|(k, w, h)| (k.to_string(), w, h))
            .collect();
        if !options.images || options.videos == VideoFrames::Skip || features.is_empty() {
            return None;
        }
        Some(VideoSource {
            units: options.videos == VideoFrames::Units,
            features,
            files: VideoFiles::new(ds),
        })
    }

    /// Decodes every video feature's frame at each row's timestamp (`from_timestamp +
    /// timestamp`, matched within LeRobot's tolerance) into `ep.images`.
    fn decode(&mut self, meta: &EpisodeMeta, ep: &mut EpisodeData) -> Result<()> {
        for (key, width, height) in &self.features {
            let loc = meta.videos.iter().find(|v| &v.key == key).ok_or_else(|| {
                Error::format(
                    layout::join(&self.files.root, layout::EPISODES_DIR),
                    format!("episode {}: no videos/{key}/ columns", meta.episode_index),
                )
            })?;
            let in_episode = |cause| Error::VideoEpisode {
                episode: meta.episode_index,
                key: key.clone(),
                cause: Box::new(cause),
            };
            let file = self.files.open(loc).map_err(in_episode)?;
            if (file.track().width, file.track().height) != (*width, *height) {
                return Err(Error::format(
                    file.path(),
                    format!(
                        "{key}: {}×{} video, info.json says {width}×{height}",
                        file.track().width,
                        file.track().height
                    ),
                ));
            }
            let times: Vec<f64> = ep
                .timestamps
                .iter()
                .map(|&t| loc.from_timestamp + f64::from(t))
                .collect();
            let tolerance = quovla_video::DEFAULT_TOLERANCE_S;
            let frames = if self.units {
                file.frame_units_at(&times, tolerance)
            } else {
                file.frames_at(&times, tolerance)
            }
            .map_err(in_episode)?;
            ep.images.push(ImageData {
                key: key.clone(),
                frames: frames.into_iter().map(Bytes::from).collect(),
                rgb_size: (!self.units).then_some((*width, *height)),
            });
        }
        Ok(())
    }
}

/// Iterator over the episodes of a dataset; see [`Dataset::read_episodes`].
pub struct EpisodeReader {
    files: VecDeque<PathBuf>,
    plan: ColumnPlan,
    /// Decodes the video features (none when images are not read).
    videos: Option<VideoSource>,
    episodes: Vec<EpisodeMeta>,
    current: Option<(PathBuf, ParquetRecordBatchReader)>,
    pending: Option<EpisodeData>,
    ready: VecDeque<EpisodeData>,
    failed: bool,
}

impl std::fmt::Debug for EpisodeReader {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("EpisodeReader")
            .field("files_left", &self.files.len())
            .finish()
    }
}

impl EpisodeReader {
    /// Reads the given data files' index columns and the float columns `vectors` (no
    /// images, no episodes table): the writer's second stats pass over its own files.
    pub(crate) fn over_files(files: Vec<PathBuf>, vectors: Vec<String>) -> EpisodeReader {
        EpisodeReader {
            files: files.into(),
            plan: ColumnPlan {
                vectors,
                images: vec![],
            },
            videos: None,
            episodes: vec![],
            current: None,
            pending: None,
            ready: VecDeque::new(),
            failed: false,
        }
    }

    fn step(&mut self) -> Result<Option<EpisodeData>> {
        loop {
            if let Some(ep) = self.ready.pop_front() {
                return Ok(Some(ep));
            }
            if self.current.is_none() {
                let Some(path) = self.files.pop_front() else {
                    return Ok(None);
                };
                let plan = self.plan.clone();
                let keep = move |name: &str| plan.wants(name);
                let reader = open_parquet(&path, Some(&keep))?;
                self.current = Some((path, reader));
            }
            let Some((path, reader)) = self.current.as_mut() else {
                continue;
            };
            let path = path.clone();
            match next_batch(&path, reader)? {
                Some(batch) => self.add_batch(&path, &batch)?,
                None => {
                    // Episodes never span data files in v3.0.
                    self.current = None;
                    if let Some(ep) = self.pending.take() {
                        self.finish_episode(&path, ep)?;
                    }
                }
            }
        }
    }

    fn finish_episode(&mut self, path: &Path, mut ep: EpisodeData) -> Result<()> {
        if let Some(meta) = self
            .episodes
            .iter()
            .find(|m| m.episode_index == ep.episode_index)
        {
            if let Some(videos) = self.videos.as_mut() {
                videos.decode(meta, &mut ep)?;
            }
            if meta.length != ep.len() as u64 {
                return Err(Error::format(
                    path,
                    format!(
                        "episode {} has {} frames, the episodes table says {}",
                        ep.episode_index,
                        ep.len(),
                        meta.length
                    ),
                ));
            }
        }
        self.ready.push_back(ep);
        Ok(())
    }

    fn add_batch(&mut self, path: &Path, b: &RecordBatch) -> Result<()> {
        let n = b.num_rows();
        let ep = non_negative_ints(
            path,
            "episode_index",
            column(path, b, "episode_index")?.as_ref(),
        )?;
        let ts = floats(path, "timestamp", column(path, b, "timestamp")?.as_ref())?;
        let fi = ints(
            path,
            "frame_index",
            column(path, b, "frame_index")?.as_ref(),
        )?;
        let ix = ints(path, "index", column(path, b, "index")?.as_ref())?;
        let ti = ints(path, "task_index", column(path, b, "task_index")?.as_ref())?;
        let mut vecs = Vec::with_capacity(self.plan.vectors.len());
        for key in &self.plan.vectors {
            let (dim, values) = vectors(path, key, column(path, b, key)?.as_ref())?;
            vecs.push((key.clone(), dim, values));
        }
        let mut imgs = Vec::with_capacity(self.plan.images.len());
        for key in &self.plan.images {
            imgs.push((
                key.clone(),
                images(path, key, column(path, b, key)?.as_ref())?,
            ));
        }
        let mut start = 0;
        while start < n {
            let e = ep[start];
            let end = (start..n).find(|&i| ep[i] != e).unwrap_or(n);
            if self.pending.as_ref().is_some_and(|p| p.episode_index != e) {
                if let Some(done) = self.pending.take() {
                    self.finish_episode(path, done)?;
                }
            }
            let p = self.pending.get_or_insert_with(|| EpisodeData {
                episode_index: e,
                vectors: vecs
                    .iter()
                    .map(|(k, d, _)| VectorData {
                        key: k.clone(),
                        dim: *d,
                        values: vec![],
                    })
                    .collect(),
                images: imgs
                    .iter()
                    .map(|(k, _)| ImageData {
                        key: k.clone(),
                        frames: vec![],
                        rgb_size: None,
                    })
                    .collect(),
                ..Default::default()
            });
            p.timestamps.extend_from_slice(&ts[start..end]);
            p.frame_index.extend_from_slice(&fi[start..end]);
            p.index.extend_from_slice(&ix[start..end]);
            p.task_index.extend_from_slice(&ti[start..end]);
            for (dst, (key, dim, values)) in p.vectors.iter_mut().zip(&vecs) {
                if dst.dim != *dim {
                    return Err(Error::format(
                        path,
                        format!(
                            "column {key:?}: {dim} values per row here, {} before",
                            dst.dim
                        ),
                    ));
                }
                dst.values
                    .extend_from_slice(&values[start * dim..end * dim]);
            }
            for (dst, (_, frames)) in p.images.iter_mut().zip(&imgs) {
                dst.frames.extend_from_slice(&frames[start..end]);
            }
            start = end;
        }
        Ok(())
    }
}

impl Iterator for EpisodeReader {
    type Item = Result<EpisodeData>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.failed {
            return None;
        }
        match self.step() {
            Ok(Some(ep)) => Some(Ok(ep)),
            Ok(None) => None,
            Err(e) => {
                self.failed = true;
                Some(Err(e))
            }
        }
    }
}
