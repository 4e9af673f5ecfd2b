//! The frame-dataset writer: builds the whole dataset in a temporary folder beside the
//! target and renames it into place only when complete.

use std::collections::HashMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow_array::builder::{ListBuilder, StringBuilder};
use arrow_array::types::{Float64Type, Int64Type};
use arrow_array::{
    Array, ArrayRef, BinaryArray, FixedSizeListArray, Float32Array, Float64Array, Int64Array,
    ListArray, RecordBatch, StringArray, StructArray,
};
use arrow_buffer::OffsetBuffer;
use arrow_schema::{DataType, Field, Fields, Schema, SchemaRef};
use parquet::arrow::ArrowWriter;
use parquet::basic::Compression;
use parquet::file::properties::WriterProperties;
use parquet::schema::types::ColumnPath;

use quovla_atomic::StagedDir;

use crate::error::{Error, Result};
use crate::layout::{self, Features, Info, CODEBASE_VERSION, METADATA_COLUMN};
use crate::schema;
use crate::spec::{DatasetSpec, Episode, WriteOptions};
use crate::stats::{self, FeatureStats, ImageStats, IntStats, QUANTILES};

/// Index of an episode in the dataset (LeRobot's `episode_index`).
pub type EpisodeIndex = u64;

/// What [`DatasetWriter::finish`] produced.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DatasetSummary {
    /// The dataset folder (the target).
    pub root: PathBuf,
    /// Episodes written.
    pub total_episodes: u64,
    /// Frames written.
    pub total_frames: u64,
    /// Distinct tasks.
    pub total_tasks: u64,
    /// Data files, relative to `root`, in order.
    pub data_files: Vec<String>,
}

/// One open `data/chunk-*/file-*.parquet`.
struct DataFile {
    writer: ArrowWriter<BufWriter<File>>,
    path: PathBuf,
    chunk: u64,
    file: u64,
    frames: u64,
}

/// The open MP4 file of one video camera and where the next one goes.
struct VideoOut {
    /// Index of the camera in the spec.
    camera: usize,
    writer: Option<quovla_video::Mp4Writer>,
    /// (chunk, file) of the open file.
    current: (u64, u64),
    /// (chunk, file) of the next file.
    next: (u64, u64),
}

/// Where one episode's frames of one video camera are (the episodes table's
/// `videos/{key}/...` columns).
#[derive(Debug, Clone, Copy)]
struct VideoPlace {
    chunk: u64,
    file: u64,
    from_timestamp: f64,
    to_timestamp: f64,
}

/// Per-episode facts kept until `finish` writes the episodes table (a few hundred bytes
/// per episode; the frames themselves are not kept).
struct EpisodeRow {
    task: String,
    length: u64,
    chunk: u64,
    file: u64,
    from: u64,
    /// Per video camera (spec order of the video cameras).
    videos: Vec<VideoPlace>,
    /// Stats per feature, in `info.json` feature order.
    stats: Vec<FeatureStats>,
    metadata: String,
}

/// Accumulates the dataset-wide stats of one feature.
enum GlobalStats {
    /// Float columns: `quovla-stats` pass 1 now, pass 2 over the written files at finish.
    Float(Box<quovla_stats::Pass1>),
    Int(IntStats),
    Image(ImageStats),
}

/// What one episode adds to a feature's dataset-wide stats.
enum Contribution<'a> {
    Float(&'a [f32]),
    /// `(start, len, mult)`: see [`IntStats::add_run`].
    Int(i64, u64, u64),
    Image(ImageStats),
}

/// Writes a LeRobot v3.0 frame dataset; see the crate docs for the layout.
///
/// Nothing appears at the target until [`finish`](Self::finish) succeeds. Dropping the writer
/// without `finish` (an error, a panic) removes the temporary folder; a killed process leaves
/// at most a `.<name>.tmp-<pid>` folder beside the target, which is safe to delete.
pub struct DatasetWriter {
    target: PathBuf,
    /// `staged`'s folder, where every file is written.
    tmp: PathBuf,
    /// Taken when the dataset is published; dropping it removes the folder.
    staged: Option<StagedDir>,
    spec: DatasetSpec,
    options: WriteOptions,
    features: Features,
    schema: SchemaRef,
    props: WriterProperties,
    current: Option<DataFile>,
    next_file: (u64, u64),
    videos: Vec<VideoOut>,
    data_files: Vec<String>,
    tasks: Vec<String>,
    task_index: HashMap<String, i64>,
    episodes: Vec<EpisodeRow>,
    total_frames: u64,
    global: Vec<GlobalStats>,
    /// Set when a write failed half-way: the temporary files can no longer be trusted.
    poisoned: bool,
    finished: bool,
}

impl std::fmt::Debug for DatasetWriter {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("DatasetWriter")
            .field("target", &self.target)
            .field("tmp", &self.tmp)
            .field("episodes", &self.episodes.len())
            .field("frames", &self.total_frames)
            .finish()
    }
}

/// Fixed Parquet settings, so the same input gives the same bytes: snappy and dictionary
/// encoding as LeRobot writes them, no dictionary for image bytes (unique blobs only cost
/// time there), and no row-count limit so each episode stays one row group.
fn writer_properties(spec: &DatasetSpec) -> WriterProperties {
    let mut b = WriterProperties::builder()
        .set_compression(Compression::SNAPPY)
        .set_dictionary_enabled(true)
        .set_max_row_group_row_count(None)
        .set_max_row_group_bytes(None);
    for c in &spec.cameras {
        b = b.set_column_dictionary_enabled(
            ColumnPath::new(vec![c.key.clone(), "bytes".into()]),
            false,
        );
    }
    b.build()
}

fn meta_properties() -> WriterProperties {
    WriterProperties::builder()
        .set_compression(Compression::SNAPPY)
        .set_dictionary_enabled(true)
        .set_max_row_group_row_count(None)
        .build()
}

impl DatasetWriter {
    /// Starts a dataset that will appear at `target` when finished.
    ///
    /// Fails with [`Error::TargetExists`] if `target` exists and `options.overwrite` is off;
    /// the existing target is then left untouched.
    pub fn create(target: &Path, spec: DatasetSpec, options: WriteOptions) -> Result<Self> {
        spec.validate()?;
        if !(options.data_files_size_in_mb.is_finite() && options.data_files_size_in_mb > 0.0) {
            return Err(Error::Spec("data_files_size_in_mb must be positive".into()));
        }
        if options.chunks_size == 0 {
            return Err(Error::Spec("chunks_size must be positive".into()));
        }
        if !(options.video_files_size_in_mb.is_finite() && options.video_files_size_in_mb > 0.0) {
            return Err(Error::Spec(
                "video_files_size_in_mb must be positive".into(),
            ));
        }
        // Beside the target, so the final rename stays on one filesystem (atomic).
        let staged = StagedDir::create(target, options.overwrite)?;
        let tmp = staged.path().to_path_buf();
        let features = schema::info_features(&spec);
        let global = features
            .iter()
            .map(|(_, f)| match f.dtype.as_str() {
                "image" | "video" => Ok(GlobalStats::Image(ImageStats::default())),
                "int64" => Ok(GlobalStats::Int(IntStats::default())),
                _ => {
                    let dim = f.shape.first().copied().unwrap_or(1) as usize;
                    quovla_stats::Pass1::new(dim)
                        .map(|p| GlobalStats::Float(Box::new(p)))
                        .map_err(|e| Error::Spec(e.to_string()))
                }
            })
            .collect::<Result<Vec<_>>>();
        // On an error `staged` is dropped, which removes the folder.
        let global = global?;
        let videos = spec
            .cameras
            .iter()
            .enumerate()
            .filter(|(_, c)| c.video.is_some())
            .map(|(camera, _)| VideoOut {
                camera,
                writer: None,
                current: (0, 0),
                next: (0, 0),
            })
            .collect();
        Ok(DatasetWriter {
            target: target.to_path_buf(),
            tmp,
            staged: Some(staged),
            schema: schema::data_schema(&spec),
            props: writer_properties(&spec),
            spec,
            options,
            features,
            current: None,
            next_file: (0, 0),
            videos,
            data_files: Vec::new(),
            tasks: Vec::new(),
            task_index: HashMap::new(),
            episodes: Vec::new(),
            total_frames: 0,
            global,
            poisoned: false,
            finished: false,
        })
    }

    /// The spec the dataset is written with.
    pub fn spec(&self) -> &DatasetSpec {
        &self.spec
    }

    /// The temporary folder the dataset is built in.
    pub fn temp_dir(&self) -> &Path {
        &self.tmp
    }

    /// Episodes written so far.
    pub fn episodes_written(&self) -> u64 {
        self.episodes.len() as u64
    }

    /// Appends one episode as one row group of the current data file.
    ///
    /// An episode that does not fit the spec is rejected before anything is written, and
    /// the writer stays usable; an I/O error leaves it unusable.
    pub fn write_episode(&mut self, episode: &Episode) -> Result<EpisodeIndex> {
        if self.poisoned {
            return Err(Error::Spec(
                "an earlier write failed; this writer can only be dropped".into(),
            ));
        }
        let ep_index = self.episodes.len() as u64;
        self.check_episode(ep_index, episode)?;
        let n = episode.len();
        let from = self.total_frames;
        let task_index = match self.task_index.get(&episode.task) {
            Some(&t) => t,
            None => self.tasks.len() as i64,
        };
        let videos = self.video_segments(ep_index, episode)?;
        let (stats, contributions): (Vec<FeatureStats>, Vec<Contribution>) = self
            .episode_stats(ep_index, episode, from, task_index, &videos)?
            .into_iter()
            .unzip();
        let batch = self.record_batch(ep_index, episode, from, task_index)?;

        // From here on a failure leaves a partial file behind: the writer is then unusable.
        self.poisoned = true;
        self.roll_if_needed(n as u64)?;
        let file = self.open_file()?;
        file.writer
            .write(&batch)
            .and_then(|()| file.writer.flush())
            .map_err(|e| Error::parquet(&file.path, e))?;
        file.frames += n as u64;
        let (chunk, file_idx) = (file.chunk, file.file);
        let video_places = self.append_videos(&videos)?;
        self.poisoned = false;

        if task_index == self.tasks.len() as i64 {
            self.tasks.push(episode.task.clone());
            self.task_index.insert(episode.task.clone(), task_index);
        }
        for (g, c) in self.global.iter_mut().zip(contributions) {
            match (g, c) {
                (GlobalStats::Float(p), Contribution::Float(v)) => {
                    // Values were checked finite, so this cannot fail; if it did, the
                    // dataset-wide stats would be wrong, so stop.
                    if let Err(e) = p.update(v) {
                        self.poisoned = true;
                        return Err(Error::Episode {
                            episode: ep_index,
                            message: format!("stats: {e}"),
                        });
                    }
                }
                (GlobalStats::Int(g), Contribution::Int(start, len, mult)) => {
                    g.add_run(start, len, mult)
                }
                (GlobalStats::Image(g), Contribution::Image(i)) => g.merge(&i),
                _ => {}
            }
        }
        self.episodes.push(EpisodeRow {
            task: episode.task.clone(),
            length: n as u64,
            chunk,
            file: file_idx,
            from,
            videos: video_places,
            stats,
            metadata: serde_json::to_string(&episode.metadata).unwrap_or_else(|_| "{}".into()),
        });
        self.total_frames += n as u64;
        Ok(ep_index)
    }

    fn check_episode(&self, episode: u64, ep: &Episode) -> Result<()> {
        let bad = |message: String| Error::Episode { episode, message };
        let n = ep.len();
        if n == 0 {
            return Err(bad("has no frames".into()));
        }
        if ep.timestamps[0] != 0.0 {
            return Err(bad(format!(
                "first timestamp is {}, must be 0",
                ep.timestamps[0]
            )));
        }
        for (i, w) in ep.timestamps.windows(2).enumerate() {
            if w[1].partial_cmp(&w[0]) != Some(std::cmp::Ordering::Greater) || !w[1].is_finite() {
                return Err(bad(format!(
                    "timestamp of frame {} ({}) is not finite and after the previous one ({})",
                    i + 1,
                    w[1],
                    w[0]
                )));
            }
        }
        let vectors: Vec<(&str, usize, &[f32])> = self
            .spec
            .state
            .iter()
            .map(|v| (v.key.as_str(), v.dim(), ep.state.as_slice()))
            .chain(
                self.spec
                    .action
                    .iter()
                    .map(|v| (v.key.as_str(), v.dim(), ep.action.as_slice())),
            )
            .chain(
                self.spec
                    .extra
                    .iter()
                    .zip(
                        ep.extra
                            .iter()
                            .map(Vec::as_slice)
                            .chain(std::iter::repeat(&[][..])),
                    )
                    .map(|(v, d)| (v.key.as_str(), v.dim(), d)),
            )
            .collect();
        if self.spec.state.is_none() && !ep.state.is_empty() {
            return Err(bad("has state values but the spec has no state".into()));
        }
        if self.spec.action.is_none() && !ep.action.is_empty() {
            return Err(bad("has action values but the spec has no action".into()));
        }
        if ep.extra.len() > self.spec.extra.len() {
            return Err(bad("has more extra vectors than the spec".into()));
        }
        for (key, dim, data) in vectors {
            if data.len() != n * dim {
                return Err(bad(format!(
                    "{key} has {} values, expected {n} frames × {dim}",
                    data.len()
                )));
            }
            if let Some(i) = data.iter().position(|v| !v.is_finite()) {
                return Err(bad(format!(
                    "{key} frame {} dimension {} is {}",
                    i / dim,
                    i % dim,
                    data[i]
                )));
            }
        }
        if ep.images.len() != self.spec.cameras.len() {
            return Err(bad(format!(
                "has {} cameras, the spec {}",
                ep.images.len(),
                self.spec.cameras.len()
            )));
        }
        for (i, (c, frames)) in self.spec.cameras.iter().zip(&ep.images).enumerate() {
            if let Some(settings) = &c.video {
                match ep.videos.get(i).and_then(Option::as_ref) {
                    Some(seg) => {
                        if seg.len() != n
                            || seg.codec != settings.codec
                            || (seg.width, seg.height) != (c.width, c.height)
                        {
                            return Err(bad(format!(
                                "{}: a {} {}×{} segment of {} frames, expected {} {}×{} and {n} frames",
                                c.key, seg.codec, seg.width, seg.height, seg.len(),
                                settings.codec, c.width, c.height
                            )));
                        }
                        continue;
                    }
                    None => {
                        if let Some(f) = frames.iter().position(|f| f.len() != c.rgb_frame_bytes())
                        {
                            return Err(bad(format!(
                                "{} frame {f} has {} bytes, a {}×{} RGB8 frame has {}",
                                c.key,
                                frames[f].len(),
                                c.width,
                                c.height,
                                c.rgb_frame_bytes()
                            )));
                        }
                    }
                }
            } else if ep.videos.get(i).is_some_and(Option::is_some) {
                return Err(bad(format!(
                    "{} is an image camera but has a video segment",
                    c.key
                )));
            }
            if frames.len() != n {
                return Err(bad(format!(
                    "{} has {} frames, expected {n}",
                    c.key,
                    frames.len()
                )));
            }
        }
        Ok(())
    }

    /// Stats of one episode for every feature, in feature order, with what each adds to
    /// the dataset-wide stats. The one place that decides how stats are computed.
    fn episode_stats<'a>(
        &self,
        episode: u64,
        ep: &'a Episode,
        from: u64,
        task_index: i64,
        videos: &[(quovla_video::Segment, ImageStats)],
    ) -> Result<Vec<(FeatureStats, Contribution<'a>)>> {
        let n = ep.len() as u64;
        let bad = |message: String| Error::Episode { episode, message };
        let mut out = Vec::with_capacity(self.features.0.len());
        let mut extra = ep.extra.iter();
        for (key, f) in self.features.iter() {
            let dim = f.shape.first().copied().unwrap_or(1) as usize;
            let float = |values: &'a [f32]| -> Result<(FeatureStats, Contribution<'a>)> {
                let s = stats::float_stats(values, dim).map_err(|e| bad(format!("{key}: {e}")))?;
                Ok((s, Contribution::Float(values)))
            };
            let int =
                |start: i64, len: u64, mult: u64| -> Result<(FeatureStats, Contribution<'a>)> {
                    let mut s = IntStats::default();
                    s.add_run(start, len, mult);
                    let s = s.finish().ok_or_else(|| bad(format!("{key}: no values")))?;
                    Ok((s, Contribution::Int(start, len, mult)))
                };
            let entry = match key {
                _ if f.dtype == "video" => {
                    let v = self
                        .videos
                        .iter()
                        .position(|v| self.spec.cameras[v.camera].key == key)
                        .ok_or_else(|| Error::Spec(format!("unknown video camera {key}")))?;
                    let s = &videos[v].1;
                    let f = s.finish().ok_or_else(|| bad(format!("{key}: no frames")))?;
                    (f, Contribution::Image(s.clone()))
                }
                _ if f.dtype == "image" => {
                    let (i, cam) = self
                        .spec
                        .cameras
                        .iter()
                        .enumerate()
                        .find(|(_, c)| c.key == key)
                        .ok_or_else(|| Error::Spec(format!("unknown camera {key}")))?;
                    let s = stats::camera_episode_stats(episode, cam, &ep.images[i])?;
                    let f = s.finish().ok_or_else(|| bad(format!("{key}: no frames")))?;
                    (f, Contribution::Image(s))
                }
                "timestamp" => float(&ep.timestamps)?,
                "frame_index" => int(0, n, 1)?,
                "episode_index" => int(episode as i64, 1, n)?,
                "index" => int(from as i64, n, 1)?,
                "task_index" => int(task_index, 1, n)?,
                k if k == crate::spec::STATE_KEY && self.spec.state.is_some() => float(&ep.state)?,
                k if k == crate::spec::ACTION_KEY && self.spec.action.is_some() => {
                    float(&ep.action)?
                }
                _ => float(extra.next().map(Vec::as_slice).unwrap_or(&[]))?,
            };
            out.push(entry);
        }
        Ok(out)
    }

    fn record_batch(
        &self,
        episode: u64,
        ep: &Episode,
        from: u64,
        task_index: i64,
    ) -> Result<RecordBatch> {
        let n = ep.len();
        let mut columns: Vec<ArrayRef> = Vec::with_capacity(self.schema.fields().len());
        let mut extra = ep.extra.iter();
        for v in self.spec.vectors() {
            let values: &[f32] = if self.spec.state.as_ref() == Some(v) {
                &ep.state
            } else if self.spec.action.as_ref() == Some(v) {
                &ep.action
            } else {
                extra.next().map(Vec::as_slice).unwrap_or(&[])
            };
            columns.push(vector_array(v.dim(), values).map_err(|e| Error::arrow(&self.tmp, e))?);
        }
        for (c, frames) in self.spec.cameras.iter().zip(&ep.images) {
            if c.video.is_some() {
                continue;
            }
            let ext = c.image_format.extension();
            // The file name LeRobot's embed_images leaves in `path`; readers use `bytes`.
            let paths: Vec<String> = (0..n).map(|i| format!("frame-{i:06}.{ext}")).collect();
            let bytes = BinaryArray::from_iter_values(frames.iter().map(|b| b.as_ref()));
            let st = StructArray::try_new(
                image_fields(),
                vec![Arc::new(bytes), Arc::new(StringArray::from(paths))],
                None,
            )
            .map_err(|e| Error::arrow(&self.tmp, e))?;
            columns.push(Arc::new(st));
        }
        columns.push(Arc::new(Float32Array::from(ep.timestamps.clone())));
        columns.push(Arc::new(Int64Array::from_iter_values(0..n as i64)));
        columns.push(Arc::new(Int64Array::from(vec![episode as i64; n])));
        columns.push(Arc::new(Int64Array::from_iter_values(
            from as i64..(from + n as u64) as i64,
        )));
        columns.push(Arc::new(Int64Array::from(vec![task_index; n])));
        RecordBatch::try_new(self.schema.clone(), columns).map_err(|e| Error::arrow(&self.tmp, e))
    }

    /// Each video camera's segment for the episode (given, or compressed from its RGB8
    /// frames) and its stats over the decoded frames LeRobot's sampling picks; the cameras in
    /// parallel.
    fn video_segments(
        &self,
        episode: u64,
        ep: &Episode,
    ) -> Result<Vec<(quovla_video::Segment, ImageStats)>> {
        use rayon::prelude::*;
        // The cameras only: the writer's open Parquet file cannot be shared between threads.
        let cameras: Vec<(usize, &crate::spec::CameraFeature)> = self
            .videos
            .iter()
            .map(|v| (v.camera, &self.spec.cameras[v.camera]))
            .collect();
        cameras
            .par_iter()
            .map(|&(camera, cam)| {
                let err = |frame: usize, message: String| Error::Image {
                    episode,
                    camera: cam.key.clone(),
                    frame,
                    message,
                };
                let segment = match ep.videos.get(camera).and_then(Option::as_ref) {
                    Some(seg) => seg.clone(),
                    None => {
                        let frames: Vec<&[u8]> =
                            ep.images[camera].iter().map(|b| b.as_ref()).collect();
                        let settings = cam.video.unwrap_or_default();
                        quovla_video::encode_segment(&settings, cam.width, cam.height, &frames)
                            .map_err(|e| err(0, e.to_string()))?
                    }
                };
                let picks = stats::sample_indices(segment.len());
                let decoded = segment.frames(&picks).map_err(|e| err(0, e.to_string()))?;
                let mut s = ImageStats::default();
                for rgb in &decoded {
                    s.add_frame(rgb, cam.width as usize, cam.height as usize);
                }
                Ok((segment, s))
            })
            .collect()
    }

    /// Appends the episode's segments to their cameras' MP4 files (rolling over by
    /// LeRobot's rule: a new file when the current one plus this episode reaches
    /// `video_files_size_in_mb`); returns where each went.
    fn append_videos(
        &mut self,
        segments: &[(quovla_video::Segment, ImageStats)],
    ) -> Result<Vec<VideoPlace>> {
        let limit = self.options.video_files_size_in_mb * 1024.0 * 1024.0;
        let fps = self.spec.fps;
        let mut places = Vec::with_capacity(segments.len());
        for (v, (segment, _)) in self.videos.iter_mut().zip(segments) {
            if let Some(w) = &v.writer {
                if w.frames() > 0 && (w.bytes() + segment.bytes()) as f64 >= limit {
                    if let Some(w) = v.writer.take() {
                        w.finish()?;
                    }
                }
            }
            if v.writer.is_none() {
                let key = &self.spec.cameras[v.camera].key;
                let (chunk, file) = v.next;
                let rel = layout::video_file(layout::DEFAULT_VIDEO_PATH, key, chunk, file);
                let path = layout::join(&self.tmp, &rel);
                if let Some(dir) = path.parent() {
                    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
                }
                v.writer = Some(quovla_video::Mp4Writer::create(
                    &path,
                    segment.codec,
                    segment.width,
                    segment.height,
                    fps,
                )?);
                v.current = (chunk, file);
                v.next = next_chunk_file((chunk, file), self.options.chunks_size);
            }
            let Some(w) = v.writer.as_mut() else {
                return Err(Error::Spec("no open video file".into()));
            };
            let first = w.append(segment)?;
            places.push(VideoPlace {
                chunk: v.current.0,
                file: v.current.1,
                from_timestamp: first as f64 / f64::from(fps),
                to_timestamp: (first + segment.len() as u64) as f64 / f64::from(fps),
            });
        }
        Ok(places)
    }

    /// LeRobot's rule (`_save_episode_data`): start a new file when the current one plus
    /// this episode, at the current file's bytes per frame, reaches the size limit.
    fn roll_if_needed(&mut self, frames: u64) -> Result<()> {
        let Some(cur) = &self.current else {
            return Ok(());
        };
        if cur.frames == 0 {
            return Ok(());
        }
        let written = cur.writer.bytes_written() as f64;
        let per_frame = written / cur.frames as f64;
        let limit = self.options.data_files_size_in_mb * 1024.0 * 1024.0;
        if written + per_frame * frames as f64 >= limit {
            self.close_current()?;
        }
        Ok(())
    }

    fn open_file(&mut self) -> Result<&mut DataFile> {
        if self.current.is_none() {
            let (chunk, file) = self.next_file;
            let rel = layout::data_file(chunk, file);
            let path = layout::join(&self.tmp, &rel);
            if let Some(dir) = path.parent() {
                std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
            }
            let f = File::create(&path).map_err(|e| Error::io(&path, e))?;
            let writer = ArrowWriter::try_new(
                BufWriter::new(f),
                self.schema.clone(),
                Some(self.props.clone()),
            )
            .map_err(|e| Error::parquet(&path, e))?;
            self.next_file = next_chunk_file((chunk, file), self.options.chunks_size);
            self.data_files.push(rel);
            self.current = Some(DataFile {
                writer,
                path,
                chunk,
                file,
                frames: 0,
            });
        }
        self.current
            .as_mut()
            .ok_or_else(|| Error::Spec("no open data file".into()))
    }

    fn close_current(&mut self) -> Result<()> {
        if let Some(cur) = self.current.take() {
            let inner = cur
                .writer
                .into_inner()
                .map_err(|e| Error::parquet(&cur.path, e))?;
            let f = inner
                .into_inner()
                .map_err(|e| Error::io(&cur.path, e.into_error()))?;
            f.sync_all().map_err(|e| Error::io(&cur.path, e))?;
        }
        Ok(())
    }

    /// Writes the meta files and renames the dataset into place.
    ///
    /// With `overwrite`, an existing target is renamed aside, the new dataset renamed into
    /// place, then the old one deleted: at every moment the target is either the old or the
    /// new complete dataset (or, between the two renames, absent with the old one beside it).
    pub fn finish(mut self) -> Result<DatasetSummary> {
        if self.poisoned {
            return Err(Error::Spec(
                "an earlier write failed; this writer can only be dropped".into(),
            ));
        }
        self.close_current()?;
        for v in &mut self.videos {
            if let Some(w) = v.writer.take() {
                w.finish()?;
            }
        }
        self.write_episodes_table()?;
        self.write_tasks_table()?;
        self.write_stats()?;
        self.write_info()?;
        if let Some(staged) = self.staged.take() {
            staged.publish(self.options.overwrite)?;
        }
        self.finished = true;
        Ok(DatasetSummary {
            root: self.target.clone(),
            total_episodes: self.episodes.len() as u64,
            total_frames: self.total_frames,
            total_tasks: self.tasks.len() as u64,
            data_files: std::mem::take(&mut self.data_files),
        })
    }

    fn write_info(&self) -> Result<()> {
        let n = self.episodes.len() as u64;
        let info = Info {
            codebase_version: CODEBASE_VERSION.into(),
            robot_type: self.spec.robot_type.clone(),
            total_episodes: n,
            total_frames: self.total_frames,
            total_tasks: self.tasks.len() as u64,
            chunks_size: self.options.chunks_size.into(),
            data_files_size_in_mb: self.options.data_files_size_in_mb,
            video_files_size_in_mb: self.options.video_files_size_in_mb,
            fps: self.spec.fps,
            splits: [("train".to_string(), format!("0:{n}"))]
                .into_iter()
                .collect(),
            data_path: layout::DEFAULT_DATA_PATH.into(),
            video_path: (!self.videos.is_empty()).then(|| layout::DEFAULT_VIDEO_PATH.into()),
            features: self.features.clone(),
            extra: Default::default(),
        };
        Ok(quovla_atomic::write_synced(
            &layout::join(&self.tmp, layout::INFO_PATH),
            &info.to_json_bytes(),
        )?)
    }

    /// Dataset-wide stats per feature. Float columns get `quovla-stats`' second pass over
    /// the data files just written (vectors only, no images), so memory stays bounded.
    fn dataset_stats(&self) -> Result<Vec<Option<FeatureStats>>> {
        let mut pass2 = Vec::new();
        for ((key, _), g) in self.features.iter().zip(&self.global) {
            if let GlobalStats::Float(p1) = g {
                let p2 = quovla_stats::Pass2::new(p1).map_err(|e| Error::Spec(e.to_string()))?;
                pass2.push((key.to_string(), p2));
            }
        }
        let files = self
            .data_files
            .iter()
            .map(|rel| layout::join(&self.tmp, rel))
            .collect();
        let vectors = pass2
            .iter()
            .map(|(k, _)| k.clone())
            .filter(|k| k != "timestamp")
            .collect();
        for ep in crate::reader::EpisodeReader::over_files(files, vectors) {
            let ep = ep?;
            for (key, p2) in &mut pass2 {
                let values: &[f32] = if key == "timestamp" {
                    &ep.timestamps
                } else {
                    ep.vector(key).map_or(&[][..], |v| v.values.as_slice())
                };
                p2.update(values).map_err(|e| Error::Episode {
                    episode: ep.episode_index,
                    message: format!("stats pass 2 of {key}: {e}"),
                })?;
            }
        }
        let mut pass2 = pass2.into_iter();
        let mut out = Vec::new();
        for g in &self.global {
            out.push(match g {
                GlobalStats::Float(_) => match pass2.next() {
                    Some((key, p2)) => Some(
                        p2.finish()
                            .map(FeatureStats::from)
                            .map_err(|e| Error::Spec(format!("stats of {key}: {e}")))?,
                    ),
                    None => None,
                },
                GlobalStats::Int(i) => i.finish(),
                GlobalStats::Image(i) => i.finish(),
            });
        }
        Ok(out)
    }

    /// `meta/stats.json`, and openpi's `meta/norm_stats.json` from the same exact stats, both
    /// inside the temporary folder so they appear with the dataset (no second pass later).
    fn write_stats(&self) -> Result<()> {
        let mut m = serde_json::Map::new();
        let mut state = None;
        let mut action = None;
        for ((key, f), s) in self.features.iter().zip(self.dataset_stats()?) {
            if let Some(s) = s {
                m.insert(key.to_string(), s.to_json(f.is_camera()));
                match key {
                    crate::spec::STATE_KEY => state = Some(s),
                    crate::spec::ACTION_KEY => action = Some(s),
                    _ => {}
                }
            }
        }
        // serde_json's map sorts keys; LeRobot's order is arbitrary (a set), so sorted is fine
        // and stable.
        let bytes = layout::to_pretty_json(&serde_json::Value::Object(m));
        quovla_atomic::write_synced(&layout::join(&self.tmp, layout::STATS_PATH), &bytes)?;
        if let Some(norm) = crate::restats::norm_stats_from(state.as_ref(), action.as_ref()) {
            quovla_atomic::write_synced(
                &layout::join(&self.tmp, crate::restats::NORM_STATS_PATH),
                &crate::restats::norm_stats_json(&norm),
            )?;
        }
        Ok(())
    }

    fn write_tasks_table(&self) -> Result<()> {
        let path = layout::join(&self.tmp, layout::TASKS_PATH);
        let schema = Arc::new(Schema::new_with_metadata(
            vec![
                Field::new("task_index", DataType::Int64, true),
                Field::new("task", DataType::Utf8, true),
            ],
            HashMap::from([("pandas".to_string(), PANDAS_TASKS_METADATA.to_string())]),
        ));
        let batch = RecordBatch::try_new(
            schema.clone(),
            vec![
                Arc::new(Int64Array::from_iter_values(0..self.tasks.len() as i64)),
                Arc::new(StringArray::from_iter_values(self.tasks.iter())),
            ],
        )
        .map_err(|e| Error::arrow(&path, e))?;
        write_parquet(&path, schema, &batch, meta_properties())
    }

    fn write_episodes_table(&self) -> Result<()> {
        let path = layout::join(&self.tmp, &layout::episodes_file(0, 0));
        let eps = &self.episodes;
        let ints = |f: &dyn Fn(&EpisodeRow) -> i64| -> ArrayRef {
            Arc::new(Int64Array::from_iter_values(eps.iter().map(f)))
        };
        let mut fields = Vec::new();
        let mut columns: Vec<ArrayRef> = Vec::new();
        let mut push = |name: &str, col: ArrayRef| {
            fields.push(Field::new(name, col.data_type().clone(), true));
            columns.push(col);
        };
        push(
            "episode_index",
            Arc::new(Int64Array::from_iter_values(0..eps.len() as i64)),
        );
        let mut tasks = ListBuilder::new(StringBuilder::new());
        for e in eps {
            tasks.values().append_value(&e.task);
            tasks.append(true);
        }
        push("tasks", Arc::new(tasks.finish()));
        push("length", ints(&|e| e.length as i64));
        push("data/chunk_index", ints(&|e| e.chunk as i64));
        push("data/file_index", ints(&|e| e.file as i64));
        push("dataset_from_index", ints(&|e| e.from as i64));
        push("dataset_to_index", ints(&|e| (e.from + e.length) as i64));
        for (vi, v) in self.videos.iter().enumerate() {
            let key = &self.spec.cameras[v.camera].key;
            push(
                &format!("videos/{key}/chunk_index"),
                ints(&|e| e.videos[vi].chunk as i64),
            );
            push(
                &format!("videos/{key}/file_index"),
                ints(&|e| e.videos[vi].file as i64),
            );
            for (name, at) in [
                (
                    "from_timestamp",
                    (|p| p.from_timestamp) as fn(&VideoPlace) -> f64,
                ),
                ("to_timestamp", |p| p.to_timestamp),
            ] {
                push(
                    &format!("videos/{key}/{name}"),
                    Arc::new(Float64Array::from_iter_values(
                        eps.iter().map(|e| at(&e.videos[vi])),
                    )),
                );
            }
        }
        for (fi, (key, f)) in self.features.iter().enumerate() {
            let image = f.is_camera();
            let int = f.dtype == "int64";
            let names = ["min", "max", "mean", "std", "count"]
                .into_iter()
                .chain(QUANTILES.iter().map(|(k, _)| *k));
            for stat in names {
                let name = format!("stats/{key}/{stat}");
                let col: ArrayRef = if stat == "count" {
                    Arc::new(ListArray::from_iter_primitive::<Int64Type, _, _>(
                        eps.iter()
                            .map(|e| Some(vec![Some(e.stats[fi].count as i64)])),
                    ))
                } else {
                    let values = |e: &EpisodeRow| -> Vec<f64> {
                        let s = &e.stats[fi];
                        s.named()
                            .into_iter()
                            .find(|(k, _)| *k == stat)
                            .map(|(_, v)| v.to_vec())
                            .unwrap_or_default()
                    };
                    if image {
                        image_stat_array(eps.iter().map(values))
                    } else if int && (stat == "min" || stat == "max") {
                        // LeRobot keeps integer min/max of integer columns as integers.
                        Arc::new(ListArray::from_iter_primitive::<Int64Type, _, _>(
                            eps.iter()
                                .map(|e| Some(values(e).into_iter().map(|v| Some(v as i64)))),
                        ))
                    } else {
                        Arc::new(ListArray::from_iter_primitive::<Float64Type, _, _>(
                            eps.iter().map(|e| Some(values(e).into_iter().map(Some))),
                        ))
                    }
                };
                push(&name, col);
            }
        }
        push("meta/episodes/chunk_index", ints(&|_| 0));
        push("meta/episodes/file_index", ints(&|_| 0));
        push(
            METADATA_COLUMN,
            Arc::new(StringArray::from_iter_values(
                eps.iter().map(|e| e.metadata.as_str()),
            )),
        );
        let schema = Arc::new(Schema::new(fields));
        let batch =
            RecordBatch::try_new(schema.clone(), columns).map_err(|e| Error::arrow(&path, e))?;
        write_parquet(&path, schema, &batch, meta_properties())
    }
}

impl Drop for DatasetWriter {
    fn drop(&mut self) {
        if !self.finished {
            // Close the open file first: removing a folder with an open file works on Unix
            // but not on Windows.
            drop(self.current.take());
            drop(self.staged.take());
        }
    }
}

/// pandas' metadata for `DataFrame({"task_index": ...}, index=Index(tasks, name="task"))`
/// as pyarrow writes it; `pd.read_parquet` uses it to make `task` the index, which is how
/// LeRobot looks tasks up (`tasks.iloc[i].name`, `task in tasks.index`).
const PANDAS_TASKS_METADATA: &str = concat!(
    "{\"index_columns\": [\"task\"], ",
    "\"column_indexes\": [{\"name\": null, \"field_name\": null, \"pandas_type\": \"unicode\", ",
    "\"numpy_type\": \"object\", \"metadata\": {\"encoding\": \"UTF-8\"}}], ",
    "\"columns\": [",
    "{\"name\": \"task_index\", \"field_name\": \"task_index\", \"pandas_type\": \"int64\", ",
    "\"numpy_type\": \"int64\", \"metadata\": null}, ",
    "{\"name\": \"task\", \"field_name\": \"task\", \"pandas_type\": \"unicode\", ",
    "\"numpy_type\": \"object\", \"metadata\": null}], ",
    "\"creator\": {\"library\": \"quovla-dataset\", \"version\": \"",
    env!("CARGO_PKG_VERSION"),
    "\"}}"
);

/// The (chunk, file) after `(chunk, file)`, `chunks_size` files per chunk folder: LeRobot's
/// `update_chunk_file_indices`, for data and video files alike.
fn next_chunk_file((chunk, file): (u64, u64), chunks_size: u32) -> (u64, u64) {
    if file + 1 == u64::from(chunks_size) {
        (chunk + 1, 0)
    } else {
        (chunk, file + 1)
    }
}

fn image_fields() -> Fields {
    match schema::image_type() {
        DataType::Struct(f) => f,
        _ => Fields::empty(),
    }
}

fn vector_array(
    dim: usize,
    values: &[f32],
) -> std::result::Result<ArrayRef, arrow_schema::ArrowError> {
    let values = Float32Array::from(values.to_vec());
    if dim == 1 {
        return Ok(Arc::new(values));
    }
    let field = Arc::new(Field::new("item", DataType::Float32, true));
    Ok(Arc::new(FixedSizeListArray::try_new(
        field,
        dim as i32,
        Arc::new(values),
        None,
    )?))
}

/// `list<list<list<double>>>` with each row `[[[c0]], [[c1]], [[c2]]]`: the (3,1,1) shape
/// LeRobot's `pa.Table.from_pydict` gives image stats.
fn image_stat_array(rows: impl Iterator<Item = Vec<f64>>) -> ArrayRef {
    let rows: Vec<Vec<f64>> = rows.collect();
    let flat: Vec<f64> = rows.iter().flatten().copied().collect();
    let item = |t: DataType| Arc::new(Field::new("item", t, true));
    let values = Arc::new(Float64Array::from(flat.clone()));
    let inner = ListArray::new(
        item(DataType::Float64),
        OffsetBuffer::from_lengths(std::iter::repeat_n(1, flat.len())),
        values,
        None,
    );
    let middle = ListArray::new(
        item(inner.data_type().clone()),
        OffsetBuffer::from_lengths(std::iter::repeat_n(1, flat.len())),
        Arc::new(inner),
        None,
    );
    Arc::new(ListArray::new(
        item(middle.data_type().clone()),
        OffsetBuffer::from_lengths(rows.iter().map(Vec::len)),
        Arc::new(middle),
        None,
    ))
}

fn write_parquet(
    path: &Path,
    schema: SchemaRef,
    batch: &RecordBatch,
    props: WriterProperties,
) -> Result<()> {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    }
    let f = File::create(path).map_err(|e| Error::io(path, e))?;
    let mut w = ArrowWriter::try_new(BufWriter::new(f), schema, Some(props))
        .map_err(|e| Error::parquet(path, e))?;
    w.write(batch).map_err(|e| Error::parquet(path, e))?;
    let inner = w.into_inner().map_err(|e| Error::parquet(path, e))?;
    let f = inner
        .into_inner()
        .map_err(|e| Error::io(path, e.into_error()))?;
    f.sync_all().map_err(|e| Error::io(path, e))
}
