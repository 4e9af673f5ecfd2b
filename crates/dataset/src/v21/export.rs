//! v3.0 dataset → v2.1 dataset: the rows of each episode copied column for column into its
//! own Parquet file, each video episode's compressed samples copied into its own MP4 (from
//! t = 0, no re-encoding), the meta files written as LeRobot 0.3.x writes them, and the
//! per-episode stats computed from the written files (so they describe exactly what a v2.1
//! reader loads). Built in a folder beside the target and renamed into place at the end.

use std::collections::HashMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow_array::{Array, ArrayRef, FixedSizeListArray, RecordBatch};
use arrow_schema::{DataType, Field, Schema, SchemaRef};
use parquet::arrow::ArrowWriter;
use parquet::basic::Compression;
use parquet::file::properties::WriterProperties;
use parquet::schema::types::ColumnPath;

use quovla_atomic::StagedDir;

use crate::error::{Error, Result};
use crate::layout::{self, FeatureInfo, Features};
use crate::reader::{self, Dataset, EpisodeMeta, ReadOptions, VideoFiles, VideoFrames};

use super::episode_stats::episode_stats;
use super::meta::{
    jsonl_bytes, v21_path, EpisodeLine, FiveStats, InfoV21, MetaV21, StatsLine, TaskLine,
};
use super::{
    CODEBASE_VERSION, DEFAULT_CHUNK_SIZE, DEFAULT_DATA_PATH, DEFAULT_VIDEO_PATH, EPISODES_PATH,
    EPISODES_STATS_PATH, TASKS_PATH,
};

/// Options of [`export_v21`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ExportOptions {
    /// Replace an existing output folder.
    pub overwrite: bool,
    /// Episodes per `chunk-NNN` folder (LeRobot's `chunks_size`, 1000).
    pub chunks_size: u32,
}

impl Default for ExportOptions {
    fn default() -> Self {
        ExportOptions {
            overwrite: false,
            chunks_size: DEFAULT_CHUNK_SIZE,
        }
    }
}

/// What [`export_v21`] wrote.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ExportSummary {
    /// The v2.1 dataset's folder.
    pub root: PathBuf,
    /// Episodes (= Parquet files).
    pub episodes: u64,
    /// Frames.
    pub frames: u64,
    /// Distinct tasks.
    pub tasks: u64,
    /// MP4 files (episodes × video features).
    pub videos: u64,
}

/// quovla's own files under `meta/` that describe the same episodes and are copied as they
/// are (LeRobot ignores them): openpi's norm stats and the sync report.
const CARRIED_META: [&str; 2] = [crate::restats::NORM_STATS_PATH, crate::SYNC_REPORT_PATH];

/// Writes the v3.0 dataset at `source` as a LeRobot v2.1 dataset at `output`. Nothing
/// appears at `output` unless every file was written.
pub fn export_v21(source: &Path, output: &Path, options: &ExportOptions) -> Result<ExportSummary> {
    if options.chunks_size == 0 {
        return Err(Error::Spec("chunks_size must be positive".into()));
    }
    let ds = Dataset::open(source)?;
    let staged = StagedDir::create(output, options.overwrite)?;
    let tmp = staged.path().to_path_buf();
    let chunks_size = u64::from(options.chunks_size);
    let features = v21_features(&ds.info().features);
    let frames = split_data(&ds, &tmp, &features, chunks_size)?;
    let videos = copy_videos(&ds, &tmp, chunks_size)?;

    let info = ds.info();
    let n = ds.episodes().len() as u64;
    let video_keys = info.video_features().count() as u64;
    let meta = MetaV21 {
        info: InfoV21 {
            codebase_version: CODEBASE_VERSION.into(),
            robot_type: info.robot_type.clone(),
            total_episodes: n,
            total_frames: frames,
            total_tasks: ds.tasks().len() as u64,
            total_videos: n * video_keys,
            total_chunks: n.div_ceil(chunks_size),
            chunks_size,
            fps: info.fps,
            splits: [("train".to_string(), format!("0:{n}"))]
                .into_iter()
                .collect(),
            data_path: DEFAULT_DATA_PATH.into(),
            video_path: (video_keys > 0).then(|| DEFAULT_VIDEO_PATH.into()),
            features,
            extra: info.extra.clone(),
        },
        episodes: ds
            .episodes()
            .iter()
            .map(|e| EpisodeLine {
                episode_index: e.episode_index,
                tasks: e.tasks.clone(),
                length: e.length,
            })
            .collect(),
        tasks: ds
            .tasks()
            .iter()
            .enumerate()
            .map(|(i, t)| TaskLine {
                task_index: i as u64,
                task: t.clone(),
            })
            .collect(),
        stats: Vec::new(),
    };
    let write = |rel: &str, bytes: &[u8]| -> Result<()> {
        Ok(quovla_atomic::write_synced(
            &layout::join(&tmp, rel),
            bytes,
        )?)
    };
    let meta_dir = layout::join(&tmp, "meta");
    std::fs::create_dir_all(&meta_dir).map_err(|e| Error::io(&meta_dir, e))?;
    write(layout::INFO_PATH, &layout::to_pretty_json(&meta.info))?;
    write(EPISODES_PATH, &jsonl_bytes(&meta.episodes))?;
    write(TASKS_PATH, &jsonl_bytes(&meta.tasks))?;
    let stats = stats_of_written(&meta, &tmp)?;
    write(EPISODES_STATS_PATH, &jsonl_bytes(&stats))?;
    for rel in CARRIED_META {
        let from = layout::join(source, rel);
        match std::fs::read(&from) {
            Ok(bytes) => write(rel, &bytes)?,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(e) => return Err(Error::io(&from, e)),
        }
    }
    staged.publish(options.overwrite)?;
    Ok(ExportSummary {
        root: output.to_path_buf(),
        episodes: n,
        frames,
        tasks: meta.tasks.len() as u64,
        videos,
    })
}

/// The features as LeRobot 0.3.x writes them: the same keys, dtypes, shapes, names and video
/// `info` blocks, without the per-feature `fps` that LeRobot 0.4's v2.1 → v3.0 converter adds.
fn v21_features(features: &Features) -> Features {
    Features(
        features
            .iter()
            .map(|(k, f)| {
                let mut f = f.clone();
                if f.dtype != "video" {
                    f.extra.remove("fps");
                }
                (k.to_string(), f)
            })
            .collect(),
    )
}

/// Parquet settings of the episode files: snappy and dictionary encoding as pyarrow writes
/// them for `datasets`, no dictionary for image bytes.
fn episode_properties(features: &Features) -> WriterProperties {
    let mut b = WriterProperties::builder()
        .set_compression(Compression::SNAPPY)
        .set_dictionary_enabled(true)
        .set_max_row_group_row_count(None)
        .set_max_row_group_bytes(None);
    for (key, f) in features.iter() {
        if f.dtype == "image" {
            b = b.set_column_dictionary_enabled(
                ColumnPath::new(vec![key.to_string(), "bytes".into()]),
                false,
            );
        }
    }
    b.build()
}

/// One episode's Parquet file being written.
struct EpisodeFile {
    /// Position in the episodes table.
    slot: usize,
    path: PathBuf,
    writer: ArrowWriter<BufWriter<File>>,
    rows: u64,
}

impl EpisodeFile {
    fn finish(self, meta: &EpisodeMeta) -> Result<()> {
        if self.rows != meta.length {
            return Err(Error::format(
                &self.path,
                format!(
                    "episode {} has {} rows in the data files, the episodes table says {}",
                    meta.episode_index, self.rows, meta.length
                ),
            ));
        }
        let inner = self
            .writer
            .into_inner()
            .map_err(|e| Error::parquet(&self.path, e))?;
        let f = inner
            .into_inner()
            .map_err(|e| Error::io(&self.path, e.into_error()))?;
        f.sync_all().map_err(|e| Error::io(&self.path, e))
    }
}

/// Splits the rows of every data file into one Parquet file per episode; returns the rows
/// written. Rows must come in the episodes table's order, each episode's rows together.
fn split_data(ds: &Dataset, tmp: &Path, features: &Features, chunks_size: u64) -> Result<u64> {
    let metas = ds.episodes();
    let props = episode_properties(features);
    let hf = hf_metadata_v21(features);
    let mut schemas: HashMap<SchemaRef, SchemaRef> = HashMap::new();
    let mut current: Option<EpisodeFile> = None;
    let mut next_slot = 0usize;
    let mut total = 0u64;
    for path in ds.data_files() {
        let mut r = reader::open_parquet(&path, None)?;
        while let Some(batch) = reader::next_batch(&path, &mut r)? {
            let target = match schemas.get(&batch.schema()) {
                Some(s) => s.clone(),
                None => {
                    let s = v21_schema(&batch.schema(), &hf);
                    schemas.insert(batch.schema(), s.clone());
                    s
                }
            };
            let eps = reader::ints(
                &path,
                "episode_index",
                reader::column(&path, &batch, "episode_index")?.as_ref(),
            )?;
            let mut start = 0usize;
            while start < eps.len() {
                let ep = eps[start];
                let len = eps[start..].iter().take_while(|&&e| e == ep).count();
                let same = current
                    .as_ref()
                    .is_some_and(|c| metas[c.slot].episode_index as i64 == ep);
                if !same {
                    if let Some(c) = current.take() {
                        let slot = c.slot;
                        c.finish(&metas[slot])?;
                    }
                    let meta = metas
                        .get(next_slot)
                        .filter(|m| m.episode_index as i64 == ep);
                    let Some(meta) = meta else {
                        return Err(Error::format(
                            &path,
                            format!(
                                "rows of episode {ep} where the episodes table has {}; a v2.1 export needs each episode's rows together, in episode order",
                                metas
                                    .get(next_slot)
                                    .map_or("no further episode".to_string(), |m| format!(
                                        "episode {}",
                                        m.episode_index
                                    ))
                            ),
                        ));
                    };
                    let rel = v21_path(
                        DEFAULT_DATA_PATH,
                        meta.episode_index / chunks_size,
                        meta.episode_index,
                        None,
                    );
                    let out = layout::join(tmp, &rel);
                    if let Some(dir) = out.parent() {
                        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
                    }
                    let f = File::create(&out).map_err(|e| Error::io(&out, e))?;
                    let writer = ArrowWriter::try_new(
                        BufWriter::new(f),
                        target.clone(),
                        Some(props.clone()),
                    )
                    .map_err(|e| Error::parquet(&out, e))?;
                    current = Some(EpisodeFile {
                        slot: next_slot,
                        path: out,
                        writer,
                        rows: 0,
                    });
                    next_slot += 1;
                }
                let Some(c) = current.as_mut() else {
                    return Err(Error::Spec("no open episode file".into()));
                };
                let part = v21_batch(&batch.slice(start, len), &target)
                    .map_err(|e| Error::arrow(&c.path, e))?;
                c.writer
                    .write(&part)
                    .map_err(|e| Error::parquet(&c.path, e))?;
                c.rows += len as u64;
                total += len as u64;
                start += len;
            }
        }
    }
    if let Some(c) = current.take() {
        let slot = c.slot;
        c.finish(&metas[slot])?;
    }
    if let Some(missing) = metas.get(next_slot) {
        return Err(Error::format(
            layout::join(ds.root(), layout::DATA_DIR),
            format!(
                "episode {} of the episodes table has no rows in the data files",
                missing.episode_index
            ),
        ));
    }
    Ok(total)
}

/// The data-file schema as `datasets` 3.x writes it for LeRobot 0.3.x: the same columns and
/// types, fixed-size lists with an `element` child (`Sequence(length=N)`), and the
/// `huggingface` metadata with `Sequence` features.
fn v21_schema(source: &SchemaRef, hf: &str) -> SchemaRef {
    let fields: Vec<Field> = source
        .fields()
        .iter()
        .map(|f| {
            let dt = match f.data_type() {
                DataType::FixedSizeList(child, n) => DataType::FixedSizeList(
                    Arc::new(Field::new("element", child.data_type().clone(), true)),
                    *n,
                ),
                other => other.clone(),
            };
            Field::new(f.name(), dt, true)
        })
        .collect();
    let metadata = HashMap::from([("huggingface".to_string(), hf.to_string())]);
    Arc::new(Schema::new_with_metadata(fields, metadata))
}

/// A batch in the v2.1 schema (only fixed-size list children are renamed).
fn v21_batch(
    batch: &RecordBatch,
    target: &SchemaRef,
) -> std::result::Result<RecordBatch, arrow_schema::ArrowError> {
    let columns: Vec<ArrayRef> = batch
        .columns()
        .iter()
        .zip(target.fields())
        .map(
            |(c, f)| -> std::result::Result<ArrayRef, arrow_schema::ArrowError> {
                match (
                    c.as_any().downcast_ref::<FixedSizeListArray>(),
                    f.data_type(),
                ) {
                    (Some(list), DataType::FixedSizeList(child, n)) => {
                        Ok(Arc::new(FixedSizeListArray::try_new(
                            child.clone(),
                            *n,
                            list.values().clone(),
                            list.nulls().cloned(),
                        )?))
                    }
                    _ => Ok(c.clone()),
                }
            },
        )
        .collect::<std::result::Result<_, _>>()?;
    RecordBatch::try_new(target.clone(), columns)
}

/// `{"info": {"features": ...}}` as `datasets` 3.x (LeRobot 0.3.x's pin) writes it:
/// `Value`, `Sequence` with a length for vectors, `Image`, `ArrayND` for more dimensions.
fn hf_metadata_v21(features: &Features) -> String {
    let body: Vec<String> = features
        .iter()
        .filter(|(_, f)| f.dtype != "video")
        .map(|(k, f)| format!("{}: {}", json_str(k), hf_feature_v21(f)))
        .collect();
    format!("{{\"info\": {{\"features\": {{{}}}}}}}", body.join(", "))
}

fn hf_feature_v21(f: &FeatureInfo) -> String {
    let value = |dtype: &str| format!("{{\"dtype\": {}, \"_type\": \"Value\"}}", json_str(dtype));
    match f.shape.len() {
        _ if f.dtype == "image" => "{\"_type\": \"Image\"}".to_string(),
        0 => value(&f.dtype),
        1 if f.shape[0] == 1 => value(&f.dtype),
        1 => format!(
            "{{\"feature\": {}, \"length\": {}, \"_type\": \"Sequence\"}}",
            value(&f.dtype),
            f.shape[0]
        ),
        d => format!(
            "{{\"shape\": {}, \"dtype\": {}, \"_type\": \"Array{d}D\"}}",
            serde_json::json!(f.shape),
            json_str(&f.dtype)
        ),
    }
}

fn json_str(s: &str) -> String {
    serde_json::Value::String(s.to_string()).to_string()
}

/// Each episode's frames of each video feature copied into
/// `videos/chunk-NNN/{key}/episode_NNNNNN.mp4`, from t = 0; returns the files written.
fn copy_videos(ds: &Dataset, tmp: &Path, chunks_size: u64) -> Result<u64> {
    let mut files = VideoFiles::new(ds);
    let fps = ds.info().fps;
    let mut written = 0u64;
    for meta in ds.episodes() {
        for loc in &meta.videos {
            let segment = files
                .open(loc)?
                .segment(loc.from_timestamp, loc.to_timestamp)?;
            let rel = v21_path(
                DEFAULT_VIDEO_PATH,
                meta.episode_index / chunks_size,
                meta.episode_index,
                Some(&loc.key),
            );
            let out = layout::join(tmp, &rel);
            if segment.len() as u64 != meta.length {
                return Err(Error::format(
                    files.path(loc),
                    format!(
                        "episode {}, {}: {} frames in {:.6}–{:.6} s, the episode has {}",
                        meta.episode_index,
                        loc.key,
                        segment.len(),
                        loc.from_timestamp,
                        loc.to_timestamp,
                        meta.length
                    ),
                ));
            }
            if let Some(dir) = out.parent() {
                std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
            }
            let mut w = quovla_video::Mp4Writer::create(
                &out,
                segment.codec,
                segment.width,
                segment.height,
                fps,
            )?;
            w.append(&segment)?;
            w.finish()?;
            written += 1;
        }
    }
    Ok(written)
}

/// Every episode's stats, read back from the v2.1 files just written.
fn stats_of_written(meta: &MetaV21, tmp: &Path) -> Result<Vec<StatsLine<FiveStats>>> {
    let view = meta.view(tmp)?;
    let mut videos = VideoFiles::new(&view);
    let mut out = Vec::with_capacity(view.episodes().len());
    for (ep, m) in view
        .read_episodes(ReadOptions {
            images: true,
            videos: VideoFrames::Skip,
        })
        .zip(view.episodes())
    {
        let ep = ep?;
        out.push(StatsLine {
            episode_index: ep.episode_index,
            stats: episode_stats(&view, &ep, m, &mut videos)?,
        });
    }
    Ok(out)
}
