//! The ordered parallel pipeline: a window of logs in flight, each extracted on its own
//! thread (its image batches on one rayon pool) and streaming its episodes through a bounded
//! channel; the calling thread writes them in input order. The output does not depend on the
//! thread count, writing overlaps with extraction, and memory holds a few episodes per log
//! of the window.

use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::sync::mpsc::{sync_channel, Receiver, SyncSender};
use std::sync::Arc;

use quovla_dataset::{ChunkSummary, DatasetSpec, DatasetWriter, SyncReportFile, WriteOptions};
use quovla_episodes::{ConvertConfig, EpisodeError, EpisodeOutcome, ExtractOptions, SyncReport};

use crate::{dataset_episode, spec_from_config, ConvertError, Shard};

/// Episodes a log's extraction may run ahead of the writer.
const EPISODES_AHEAD: usize = 2;

/// Logs in flight per worker thread: enough that a log waiting on the writer does not idle
/// a core.
const LOGS_PER_WORKER: usize = 2;

/// How a conversion runs; none of it changes the output.
#[derive(Debug, Clone, Default)]
pub struct ConvertOptions {
    /// Replace an existing dataset (and chunk dataset) at the output.
    pub overwrite: bool,
    /// Convert only this part of the (sorted) logs, for [`quovla_dataset::merge`] later.
    pub shard: Option<Shard>,
    /// Folders of `.msg` files for bags that embed no definitions.
    pub msg_path: Vec<PathBuf>,
    /// Worker threads (`None`: all cores).
    pub jobs: Option<usize>,
}

/// What a running conversion reports, in input order.
#[derive(Debug, Clone, Copy)]
pub enum ConvertEvent<'a> {
    /// Every episode of this log is written (or the log was skipped).
    LogDone {
        /// The log.
        path: &'a Path,
        /// Logs finished so far, this one included.
        logs_done: usize,
        /// Logs this conversion reads.
        logs_total: usize,
        /// Episodes written so far.
        episodes: u64,
        /// Frames written so far.
        frames: u64,
    },
}

/// What a finished conversion wrote.
#[derive(Debug, Clone)]
pub struct ConvertSummary {
    /// The dataset's folder.
    pub root: PathBuf,
    /// Logs read.
    pub logs: usize,
    /// Their size on disk in bytes.
    pub input_bytes: u64,
    /// Episodes written.
    pub episodes: u64,
    /// Frames written.
    pub frames: u64,
    /// Frames dropped inside kept episodes (stale streams, corrupt images, …).
    pub dropped: u64,
    /// Episodes a `skip` policy dropped.
    pub skipped_episodes: u64,
    /// Logs a `skip` policy dropped whole.
    pub skipped_logs: u64,
    /// Distinct tasks.
    pub tasks: u64,
    /// The chunk dataset the config's `[chunk]` table asked for.
    pub chunks: Option<ChunkSummary>,
}

/// Converts logs with one config; see the crate docs.
pub struct Converter<'c> {
    config: &'c ConvertConfig,
    spec: DatasetSpec,
    options: ConvertOptions,
    pool: Arc<rayon::ThreadPool>,
}

/// What a log's extraction thread sends the writer: its episodes in order, then how it ended
/// (`Some(reason)`: the whole log was skipped).
enum Extracted {
    Outcome(Box<EpisodeOutcome>),
    Done(Result<Option<String>, EpisodeError>),
}

impl<'c> Converter<'c> {
    /// Checks that `config`'s features can be written and starts the worker pool.
    pub fn new(config: &'c ConvertConfig, options: ConvertOptions) -> Result<Self, ConvertError> {
        let spec = spec_from_config(config)?;
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(options.jobs.unwrap_or(0))
            .build()
            .map_err(ConvertError::Pool)?;
        Ok(Converter {
            config,
            spec,
            options,
            pool: Arc::new(pool),
        })
    }

    /// The logs this conversion reads out of `logs` (its shard, or all of them).
    pub fn selected<'l>(&self, logs: &'l [PathBuf]) -> &'l [PathBuf] {
        match &self.options.shard {
            Some(shard) => shard.of(logs),
            None => logs,
        }
    }

    /// Converts the selected `logs` (sorted, as [`crate::expand_inputs`] gives them) into a
    /// dataset at `output`, then builds the chunk dataset the config asks for. Nothing
    /// appears at `output` unless every log converts (or is skipped by a `skip` policy).
    pub fn run(
        &self,
        logs: &[PathBuf],
        output: &Path,
        mut on_event: impl FnMut(ConvertEvent<'_>),
    ) -> Result<ConvertSummary, ConvertError> {
        let logs = self.selected(logs);
        let mut writer = LazyWriter::new(
            output,
            self.spec.clone(),
            WriteOptions {
                overwrite: self.options.overwrite,
                ..WriteOptions::default()
            },
        )?;
        let mut run = Written::default();
        let mut logs_done = 0;
        self.extract_in_order(logs, |path, extracted| {
            let done = run.record(&mut writer, path, extracted)?;
            if done {
                logs_done += 1;
                on_event(ConvertEvent::LogDone {
                    path,
                    logs_done,
                    logs_total: logs.len(),
                    episodes: run.episodes,
                    frames: run.frames,
                });
            }
            Ok(())
        })?;
        let Some(writer) = writer.writer.filter(|_| run.episodes > 0) else {
            return Err(ConvertError::NoEpisodes);
        };
        run.reports.write(writer.temp_dir())?;
        let dataset = writer.finish()?;
        let chunks = self.build_configured_chunks(&dataset.root, output)?;
        Ok(ConvertSummary {
            root: dataset.root,
            logs: logs.len(),
            input_bytes: run.input_bytes,
            episodes: run.episodes,
            frames: run.frames,
            dropped: run.dropped,
            skipped_episodes: run.skipped_episodes,
            skipped_logs: run.skipped_logs,
            tasks: dataset.total_tasks,
            chunks,
        })
    }

    /// Runs the extraction window and hands every log's results to `write`, log by log in
    /// input order. Returning early (an error) drops the receivers still in flight: their
    /// extractions stop at their next episode, and the scope waits for them.
    fn extract_in_order(
        &self,
        logs: &[PathBuf],
        mut write: impl FnMut(&Path, Extracted) -> Result<(), ConvertError>,
    ) -> Result<(), ConvertError> {
        let window = self.pool.current_num_threads().max(1) * LOGS_PER_WORKER;
        let options = ExtractOptions {
            open: quovla_logs::OpenOptions {
                msg_path: self.options.msg_path.clone(),
                ..Default::default()
            },
            pool: Some(self.pool.clone()),
        };
        std::thread::scope(|scope| {
            let mut pending = logs.iter();
            let mut in_flight: VecDeque<(&PathBuf, Receiver<Extracted>)> = VecDeque::new();
            loop {
                while in_flight.len() < window {
                    let Some(path) = pending.next() else { break };
                    let (tx, rx) = sync_channel(EPISODES_AHEAD);
                    let (config, options) = (self.config, &options);
                    scope.spawn(move || extract_to(path, config, options, tx));
                    in_flight.push_back((path, rx));
                }
                let Some((path, rx)) = in_flight.pop_front() else {
                    return Ok(());
                };
                loop {
                    let Ok(extracted) = rx.recv() else {
                        return Err(ConvertError::ExtractionStopped(path.clone()));
                    };
                    let done = matches!(extracted, Extracted::Done(_));
                    write(path, extracted)?;
                    if done {
                        break;
                    }
                }
            }
        })
    }

    /// The config's `[chunk]` table, if any, as a chunk dataset beside the frame dataset.
    fn build_configured_chunks(
        &self,
        dataset: &Path,
        output: &Path,
    ) -> Result<Option<ChunkSummary>, ConvertError> {
        let Some(chunk) = &self.config.spec().chunk else {
            return Ok(None);
        };
        let target = chunk_target(output, chunk.output.as_deref());
        let options = quovla_dataset::ChunkOptions {
            horizon: chunk.horizon,
            max_dim: chunk.max_dim,
            overwrite: self.options.overwrite,
            val_fraction: chunk.val_fraction,
            seed: chunk.seed,
            ..Default::default()
        };
        quovla_dataset::build_chunks(dataset, &target, &options)
            .map(Some)
            .map_err(|source| ConvertError::Chunk { target, source })
    }
}

/// Extracts one log, streaming its episodes to `tx`; stops when the receiver is gone.
fn extract_to(
    path: &Path,
    config: &ConvertConfig,
    options: &ExtractOptions,
    tx: SyncSender<Extracted>,
) {
    let result = quovla_episodes::open(path, options).and_then(|log| {
        quovla_episodes::stream_episodes(&log, config, options, &mut |outcome| {
            tx.send(Extracted::Outcome(Box::new(outcome)))
                .map_err(|_| EpisodeError::Stopped {
                    path: path.to_path_buf(),
                })
        })
    });
    // Nobody to tell when the receiver is gone.
    let _ = tx.send(Extracted::Done(result));
}

/// The running totals and the sync report of what has been written.
#[derive(Default)]
struct Written {
    episodes: u64,
    frames: u64,
    dropped: u64,
    skipped_episodes: u64,
    skipped_logs: u64,
    input_bytes: u64,
    reports: SyncReportFile,
}

impl Written {
    /// Writes or records one result of `path`'s extraction; true when the log is done.
    fn record(
        &mut self,
        writer: &mut LazyWriter,
        path: &Path,
        extracted: Extracted,
    ) -> Result<bool, ConvertError> {
        match extracted {
            Extracted::Outcome(outcome) => match *outcome {
                EpisodeOutcome::Kept(episode, report) => {
                    let frames = episode.len() as u64;
                    let writer = writer.for_episode(&episode)?;
                    let written =
                        writer
                            .write_episode(&dataset_episode(episode))
                            .map_err(|source| ConvertError::Write {
                                path: path.to_path_buf(),
                                source,
                            })?;
                    self.episodes += 1;
                    self.frames += frames;
                    self.dropped += report.frames_dropped as u64;
                    self.reports
                        .episodes
                        .push(report_json(&report, Some(written)));
                    Ok(false)
                }
                EpisodeOutcome::Skipped(report) => {
                    self.skipped_episodes += 1;
                    self.reports.skipped.push(report_json(&report, None));
                    Ok(false)
                }
            },
            Extracted::Done(result) => {
                self.input_bytes += input_size(path);
                if let Some(reason) = result? {
                    self.skipped_logs += 1;
                    self.reports.skipped.push(serde_json::json!({
                        "source": path.display().to_string(),
                        "reason": reason,
                    }));
                }
                Ok(true)
            }
        }
    }
}

/// The dataset writer, created at the first episode when a camera without `resize` takes its
/// size from that episode's frames; every later episode's frames must have the same size.
struct LazyWriter {
    output: PathBuf,
    spec: DatasetSpec,
    options: WriteOptions,
    writer: Option<DatasetWriter>,
}

impl LazyWriter {
    /// Creates the writer now when every camera has a size; otherwise checks only that the
    /// target may be written, so that a refused target fails before any log is read.
    fn new(output: &Path, spec: DatasetSpec, options: WriteOptions) -> Result<Self, ConvertError> {
        let writer = if spec.cameras.iter().all(|c| c.width > 0 && c.height > 0) {
            Some(DatasetWriter::create(
                output,
                spec.clone(),
                options.clone(),
            )?)
        } else {
            if !options.overwrite && output.symlink_metadata().is_ok() {
                return Err(quovla_dataset::Error::TargetExists(output.to_path_buf()).into());
            }
            None
        };
        Ok(LazyWriter {
            output: output.to_path_buf(),
            spec,
            options,
            writer,
        })
    }

    /// The writer for `episode`: its cameras' sizes checked against the spec (the first
    /// episode fixes those left unsized).
    fn for_episode(
        &mut self,
        episode: &quovla_episodes::Episode,
    ) -> Result<&mut DatasetWriter, ConvertError> {
        let first_frame_ns = episode.frame_times_ns.first().copied().unwrap_or(0);
        for (camera, size) in self.spec.cameras.iter_mut().zip(&episode.image_sizes) {
            let Some((width, height)) = *size else {
                continue;
            };
            if camera.width == 0 || camera.height == 0 {
                if camera.video.is_some() && (width % 2 == 1 || height % 2 == 1) {
                    return Err(ConvertError::Features(format!(
                        "{}: video camera {}: the first frame is {width}×{height}; video \
                         (yuv420p) needs even sizes, so set `resize` for this camera",
                        episode.source.display(),
                        camera.key
                    )));
                }
                camera.width = width;
                camera.height = height;
            } else if (camera.width, camera.height) != (width, height) {
                return Err(ConvertError::CameraSize {
                    path: episode.source.clone(),
                    episode: episode.index_in_source,
                    first_frame_ns,
                    camera: camera.key.clone(),
                    expected: (camera.width, camera.height),
                    got: (width, height),
                });
            }
        }
        match &mut self.writer {
            Some(writer) => Ok(writer),
            slot => Ok(slot.insert(DatasetWriter::create(
                &self.output,
                self.spec.clone(),
                self.options.clone(),
            )?)),
        }
    }
}

/// A sync report entry, with the episode's index in the dataset when it was kept.
fn report_json(report: &SyncReport, episode_index: Option<u64>) -> serde_json::Value {
    // A report is plain numbers and strings, so it always has a JSON form.
    let mut value = serde_json::to_value(report).unwrap_or_default();
    if let (Some(index), serde_json::Value::Object(map)) = (episode_index, &mut value) {
        map.insert("episode_index".into(), index.into());
    }
    value
}

/// Bytes of a log file, or of every file under a bag folder.
fn input_size(path: &Path) -> u64 {
    if path.is_dir() {
        std::fs::read_dir(path)
            .map(|entries| {
                entries
                    .filter_map(|e| e.ok())
                    .map(|e| input_size(&e.path()))
                    .sum()
            })
            .unwrap_or(0)
    } else {
        std::fs::metadata(path).map(|m| m.len()).unwrap_or(0)
    }
}

/// The chunk dataset's folder: the config's `output` (relative to the frame dataset's parent),
/// else `<output>-chunks` beside the frame dataset.
pub fn chunk_target(output: &Path, configured: Option<&Path>) -> PathBuf {
    let parent = output.parent().unwrap_or(Path::new("."));
    match configured {
        Some(path) if path.is_absolute() => path.to_path_buf(),
        Some(path) => parent.join(path),
        None => {
            let name = output
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_else(|| "dataset".into());
            parent.join(format!("{name}-chunks"))
        }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use quovla_dataset::{CameraFeature, ImageFormat};

    fn episode(source: &str, index: usize, size: (u32, u32)) -> quovla_episodes::Episode {
        quovla_episodes::Episode {
            source: PathBuf::from(source),
            index_in_source: index,
            task: "t".into(),
            frame_times_ns: vec![7_000],
            timestamps: vec![0.0],
            state: Vec::new(),
            action: Vec::new(),
            state_names: Vec::new(),
            action_names: Vec::new(),
            image_keys: vec!["observation.images.cam".into()],
            images: vec![Vec::new()],
            image_sizes: vec![Some(size)],
            start_ns: 0,
            end_ns: 0,
        }
    }

    fn one_camera(camera: CameraFeature) -> DatasetSpec {
        DatasetSpec {
            fps: 10,
            robot_type: None,
            state: None,
            action: None,
            extra: Vec::new(),
            cameras: vec![camera],
        }
    }

    #[test]
    fn an_unsized_camera_takes_the_first_episodes_size_and_refuses_another() {
        let dir = std::env::temp_dir().join(format!("quovla-lazy-writer-{}", std::process::id()));
        let spec = one_camera(CameraFeature::rgb("cam", 0, 0, ImageFormat::Jpeg));
        let mut lazy = LazyWriter::new(&dir.join("ds"), spec, WriteOptions::default()).unwrap();
        assert!(lazy.writer.is_none());
        lazy.for_episode(&episode("a.mcap", 0, (80, 60))).unwrap();
        assert!(lazy.writer.is_some());
        assert_eq!(
            (lazy.spec.cameras[0].width, lazy.spec.cameras[0].height),
            (80, 60)
        );
        lazy.for_episode(&episode("a.mcap", 1, (80, 60))).unwrap();
        let err = lazy
            .for_episode(&episode("b.mcap", 2, (64, 48)))
            .err()
            .unwrap();
        let text = err.to_string();
        assert!(
            matches!(err, ConvertError::CameraSize { episode: 2, .. }),
            "{text}"
        );
        assert!(
            text.contains("b.mcap") && text.contains("64×48") && text.contains("80×60"),
            "{text}"
        );
        assert!(text.contains("7000 ns"), "{text}");
        drop(lazy);
        // Nothing was published: the staging folder went with the writer.
        assert!(!dir.join("ds").exists());
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn an_odd_first_frame_is_refused_for_video() {
        let dir = std::env::temp_dir().join(format!("quovla-lazy-video-{}", std::process::id()));
        let spec = one_camera(CameraFeature::video("cam", 0, 0, Default::default()));
        let mut lazy = LazyWriter::new(&dir.join("ds"), spec, WriteOptions::default()).unwrap();
        let err = lazy
            .for_episode(&episode("a.mcap", 0, (81, 60)))
            .err()
            .unwrap();
        assert!(err.to_string().contains("even"), "{err}");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
