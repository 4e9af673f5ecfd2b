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
    let mut video_files = crate::reader::VideoFiles::new(shard);
    for (local, data) in shard
        .read_episodes(ReadOptions {
            images: true,
            videos: crate::reader::VideoFrames::Skip,
        })
        .enumerate()
    {
        let data = data?;
        let meta = metas
            .get(local)
            .ok_or_else(|| Error::format(path, "more data episodes than episode rows"))?;
        // The compressed samples are copied, not decoded and encoded again: a merge gives
        // the bytes one conversion gives.
        let mut videos = Vec::new();
        for cam in &writer.spec().cameras {
            if cam.video.is_none() {
                videos.push(None);
                continue;
            }
            let key = &cam.key;
            let loc = meta.videos.iter().find(|v| &v.key == key).ok_or_else(|| {
                Error::format(path, format!("episode {local}: no videos/{key}/ columns"))
            })?;
            let file = video_files.open(loc)?;
            videos.push(Some(file.segment(loc.from_timestamp, loc.to_timestamp)?));
        }
        let episode = Episode {
            task: meta.tasks.first().cloned().unwrap_or_default(),
            timestamps: data.timestamps.clone(),
            state: data.state().map(|v| v.values.clone()).unwrap_or_default(),
            action: data.action().map(|v| v.values.clone()).unwrap_or_default(),
            extra: extra_vectors(&data),
            images: images_in_spec_order(writer, &data),
            videos,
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
    // Image bytes tell the image formats; video frames are not needed.
    let first = dataset
        .read_episodes(ReadOptions {
            images: true,
            videos: crate::reader::VideoFrames::Skip,
        })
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
            "video" => {
                let [height, width, _] = feature.shape[..] else {
                    return Err(Error::format(
                        dataset.root(),
                        format!("camera {key} has shape {:?}", feature.shape),
                    ));
                };
                let codec = feature
                    .extra
                    .get("info")
                    .and_then(|i| i.get("video.codec"))
                    .and_then(|c| c.as_str())
                    .and_then(quovla_video::VideoCodec::from_name)
                    .ok_or_else(|| {
                        Error::format(dataset.root(), format!("video {key}: no known video.codec"))
                    })?;
                spec.cameras.push(CameraFeature::video(
                    key.strip_prefix(crate::IMAGE_KEY_PREFIX).unwrap_or(key),
                    height as u32,
                    width as u32,
                    quovla_video::EncodeSettings {
                        codec,
                        ..Default::default()
                    },
                ));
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
                    video: None,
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

/// Each camera's frames in the writer's spec order (a video camera's are empty: its segment
/// is copied).
fn images_in_spec_order(writer: &DatasetWriter, data: &EpisodeData) -> Vec<Vec<bytes::Bytes>> {
    writer
        .spec()
        .cameras
        .iter()
        .map(|c| {
            data.images(&c.key)
                .map(|i| i.frames.clone())
                .unwrap_or_default()
        })
        .collect()
}

/// The vectors other than state and action, in the writer's `extra` order.
fn extra_vectors(data: &EpisodeData) -> Vec<Vec<f32>> {
    data.vectors
        .iter()
        .filter(|v| v.key != STATE_KEY && v.key != ACTION_KEY)
        .map(|v| v.values.clone())
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::BTreeMap;

    fn spec() -> DatasetSpec {
        DatasetSpec {
            fps: 10,
            robot_type: Some("arm".into()),
            state: Some(VectorFeature::state(["x", "y"])),
            action: Some(VectorFeature::action(["x", "y"])),
            extra: vec![VectorFeature::new("observation.velocity", ["v"])],
            cameras: vec![
                CameraFeature {
                    key: "observation.images.main".into(),
                    height: 4,
                    width: 6,
                    channels: 3,
                    image_format: ImageFormat::Png,
                    video: None,
                },
                CameraFeature::video("side", 16, 16, Default::default()),
            ],
        }
    }

    fn episode(i: usize) -> Episode {
        let frames = 3 + i;
        let png = |f: usize| {
            let value = (i * 40 + f * 7) as u8;
            let img = quovla_image::RgbImage::from_pixel(6, 4, quovla_image::Rgb([value, 9, 200]));
            let bytes =
                quovla_image::encode(&img, quovla_image::OutputFormat::Png(Default::default()))
                    .expect("png");
            bytes::Bytes::from(bytes)
        };
        let mut metadata = BTreeMap::new();
        metadata.insert("source".into(), serde_json::Value::from(format!("log-{i}")));
        Episode {
            task: format!("task {}", i % 2),
            timestamps: (0..frames).map(|f| f as f32 / 10.0).collect(),
            state: (0..frames * 2).map(|v| (v + i) as f32 * 0.5).collect(),
            action: (0..frames * 2).map(|v| (v * i) as f32 - 1.0).collect(),
            extra: vec![(0..frames).map(|v| v as f32).collect()],
            // The video camera's frames as packed RGB8; merge copies their compressed
            // samples, so the merged video files must equal one conversion's too.
            images: vec![
                (0..frames).map(png).collect(),
                (0..frames)
                    .map(|f| bytes::Bytes::from(vec![(i * 30 + f * 11) as u8; 16 * 16 * 3]))
                    .collect(),
            ],
            videos: vec![],
            metadata,
        }
    }

    /// Writes episodes `range` as one dataset with a sync report naming them.
    fn write(root: &Path, range: std::ops::Range<usize>) {
        let mut w = DatasetWriter::create(root, spec(), WriteOptions::default()).expect("writer");
        let mut reports = SyncReportFile::default();
        for (local, i) in range.enumerate() {
            w.write_episode(&episode(i)).expect("episode");
            reports
                .episodes
                .push(serde_json::json!({ "source": format!("log-{i}"), "episode_index": local }));
        }
        reports.write(w.temp_dir()).expect("report");
        w.finish().expect("finish");
    }

    fn files(root: &Path) -> BTreeMap<PathBuf, Vec<u8>> {
        fn walk(root: &Path, dir: &Path, out: &mut BTreeMap<PathBuf, Vec<u8>>) {
            for entry in std::fs::read_dir(dir).expect("read_dir") {
                let path = entry.expect("entry").path();
                if path.is_dir() {
                    walk(root, &path, out);
                } else {
                    let rel = path.strip_prefix(root).expect("inside").to_path_buf();
                    out.insert(rel, std::fs::read(&path).expect("read"));
                }
            }
        }
        let mut out = BTreeMap::new();
        walk(root, root, &mut out);
        out
    }

    #[test]
    fn merged_shards_are_byte_identical_to_one_dataset() {
        let dir = quovla_testkit::TempDir::new("merge-identity");
        write(&dir.join("single"), 0..5);
        write(&dir.join("a"), 0..2);
        write(&dir.join("b"), 2..5);
        let summary =
            merge(&[dir.join("a"), dir.join("b")], &dir.join("merged"), false).expect("merge");
        assert_eq!((summary.shards, summary.episodes, summary.tasks), (2, 5, 2));
        let (single, merged) = (files(&dir.join("single")), files(&dir.join("merged")));
        assert_eq!(
            single.keys().collect::<Vec<_>>(),
            merged.keys().collect::<Vec<_>>()
        );
        for (path, bytes) in &single {
            assert!(merged[path] == *bytes, "{} differs", path.display());
        }
    }

    #[test]
    fn shards_of_different_configs_are_refused_and_nothing_is_written() {
        let dir = quovla_testkit::TempDir::new("merge-mismatch");
        write(&dir.join("a"), 0..2);
        let mut other = spec();
        other.fps = 20;
        let mut w =
            DatasetWriter::create(&dir.join("b"), other, WriteOptions::default()).expect("writer");
        w.write_episode(&episode(3)).expect("episode");
        w.finish().expect("finish");
        let err = merge(&[dir.join("a"), dir.join("b")], &dir.join("merged"), false)
            .expect_err("different fps");
        assert!(err.to_string().contains("differ"), "{err}");
        assert!(!dir.join("merged").exists());
        assert!(merge(&[], &dir.join("merged"), false).is_err());
    }
}
