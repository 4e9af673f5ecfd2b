//! Shard datasets → one dataset, byte-identical to converting every log in one process
//! (`quovla convert --shard K/N` then `quovla merge`): the episodes are rewritten in shard
//! order by the same [`DatasetWriter`], so indices, data files, stats and the sync report
//! come out as a single conversion writes them.

use std::path::{Path, PathBuf};

use crate::error::{Error, Result};
use crate::reader::{Dataset, EpisodeData, ReadOptions};
use crate::spec::{CameraFeature, DatasetSpec, Episode, ImageFormat, VectorFeature, WriteOptions};
use crate::sync_report::SyncReportFile;
use crate::writer::DatasetWriter;
use crate::{layout, ACTION_KEY, STATE_KEY};

/// What [`merge`] wrote.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct MergeSummary {
    /// The merged dataset's folder.
    pub root: PathBuf,
    /// Shards read.
    pub shards: usize,
    /// Episodes written.
    pub episodes: u64,
    /// Frames written.
    pub frames: u64,
    /// Distinct tasks.
    pub tasks: u64,
}

/// Merges the shard datasets (in shard order) into a new dataset at `output`. Shards must
/// share features and fps (one config); nothing appears at `output` unless all of them merge.
pub fn merge(shards: &[PathBuf], output: &Path, overwrite: bool) -> Result<MergeSummary> {
    let Some(first) = shards.first() else {
        return Err(Error::Spec("no shards to merge".into()));
    };
    let opened: Vec<Dataset> = shards
        .iter()
        .map(|p| Dataset::open(p))
        .collect::<Result<_>>()?;
    let spec = spec_from_dataset(&opened[0])?;
    for (shard, path) in opened.iter().zip(shards).skip(1) {
        if spec_from_dataset(shard)? != spec {
            return Err(Error::Spec(format!(
                "{}: its features or fps differ from {}; shards of one conversion share one config",
                path.display(),
                first.display()
            )));
        }
    }
    let mut writer = DatasetWriter::create(
        output,
        spec,
        WriteOptions {
            overwrite,
            ..WriteOptions::default()
        },
    )?;
    let mut reports = SyncReportFile::default();
    let mut frames = 0u64;
    for (shard, path) in opened.iter().zip(shards) {
        frames += append_shard(&mut writer, shard, path, &mut reports)?;
    }
    reports.write(writer.temp_dir())?;
    let summary = writer.finish()?;
    Ok(MergeSummary {
        root: summary.root,
        shards: shards.len(),
        episodes: summary.total_episodes,
        frames,
        tasks: summary.total_tasks,
    })
}

/// Rewrites one shard's episodes and carries its sync report over, renumbered; returns the
/// frames written.
fn append_shard(
    writer: &mut DatasetWriter,
    shard: &Dataset,
    path: &Path,
    reports: &mut SyncReportFile,
) -> Result<u64> {
    let shard_reports = SyncReportFile::read(path)?;
    let metas = shard.episodes().to_vec();
    let mut frames = 0u64;
    for (local, data) in shard
        .read_episodes(ReadOptions { images: true })
        .enumerate()
    {
        let data = data?;
        let meta = metas
            .get(local)
            .ok_or_else(|| Error::format(path, "more data episodes than episode rows"))?;
        let episode = Episode {
            task: meta.tasks.first().cloned().unwrap_or_default(),
            timestamps: data.timestamps.clone(),
            state: data.state().map(|v| v.values.clone()).unwrap_or_default(),
            action: data.action().map(|v| v.values.clone()).unwrap_or_default(),
            extra: extra_vectors(&data),
            images: data.images.iter().map(|i| i.frames.clone()).collect(),
            metadata: meta
                .metadata
                .clone()
                .map(|m| m.into_iter().collect())
                .unwrap_or_default(),
        };
        let written = writer.write_episode(&episode)?;
        frames += data.len() as u64;
        if let Some(mut report) = shard_reports.episodes.get(local).cloned() {
            if let serde_json::Value::Object(map) = &mut report {
                map.insert("episode_index".into(), written.into());
            }
            reports.episodes.push(report);
        }
    }
    reports.skipped.extend(shard_reports.skipped);
    Ok(frames)
}

/// The writer spec of a dataset we wrote (a shard), from its info.json; image formats from
/// the bytes of its first frame.
fn spec_from_dataset(dataset: &Dataset) -> Result<DatasetSpec> {
    let info = dataset.info();
    let mut spec = DatasetSpec {
        fps: info.fps,
        robot_type: info.robot_type.clone(),
        state: None,
        action: None,
        extra: Vec::new(),
        cameras: Vec::new(),
    };
    let first = dataset
        .read_episodes(ReadOptions { images: true })
        .next()
        .transpose()?;
    for (key, feature) in info.features.iter() {
        if layout::DEFAULT_FEATURE_KEYS.contains(&key) {
            continue;
        }
        match feature.dtype.as_str() {
            "float32" => {
                let names = feature.name_list().unwrap_or_else(|| {
                    (0..feature.shape.first().copied().unwrap_or(1))
                        .map(|i| format!("{key}_{i}"))
                        .collect()
                });
                let vector = VectorFeature::new(key, names);
                match key {
                    STATE_KEY => spec.state = Some(vector),
                    ACTION_KEY => spec.action = Some(vector),
                    _ => spec.extra.push(vector),
                }
            }
            "image" => {
                let [height, width, channels] = feature.shape[..] else {
                    return Err(Error::format(
                        dataset.root(),
                        format!("camera {key} has shape {:?}", feature.shape),
                    ));
                };
                let bytes = first
                    .as_ref()
                    .and_then(|e| e.images(key))
                    .and_then(|i| i.frames.first());
                let image_format = match bytes {
                    Some(b) if b.starts_with(&[0xff, 0xd8]) => ImageFormat::Jpeg,
                    _ => ImageFormat::Png,
                };
                spec.cameras.push(CameraFeature {
                    key: key.to_string(),
                    height: height as u32,
                    width: width as u32,
                    channels: channels as u32,
                    image_format,
                });
            }
            other => {
                return Err(Error::format(
                    dataset.root(),
                    format!("feature {key} of dtype {other} cannot be merged"),
                ))
            }
        }
    }
    Ok(spec)
}

/// The vectors other than state and action, in the writer's `extra` order.
fn extra_vectors(data: &EpisodeData) -> Vec<Vec<f32>> {
    data.vectors
        .iter()
        .filter(|v| v.key != STATE_KEY && v.key != ACTION_KEY)
        .map(|v| v.values.clone())
        .collect()
}
