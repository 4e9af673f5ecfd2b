//! `quovla convert` (logs → a LeRobot v3.0 frame dataset) and `quovla merge` (shard datasets →
//! one dataset, byte-identical to converting everything in one process).
//!
//! Logs are extracted on their own threads, a window of a few at a time (their image work on
//! one rayon pool), streaming episodes to the writer, which writes them in input order while
//! the extraction goes on: the output does not depend on the thread count and memory is
//! bounded by a few episodes per log of the window. The dataset is built in a temporary folder beside the target and
//! renamed into place by the writer only when complete.

use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

use anyhow::{bail, Context};
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use quovla_dataset::{
    CameraFeature, DatasetSpec, DatasetWriter, ImageFormat, VectorFeature, WriteOptions,
};
use quovla_episodes::{ConvertConfig, EpisodeError, EpisodeOutcome, ExtractOptions, SyncReport};
use serde::Serialize;

/// Where each conversion's sync report goes, inside the dataset (LeRobot ignores it).
pub const SYNC_REPORT_PATH: &str = "meta/quovla/sync_report.json";

/// Arguments of `quovla convert`.
#[derive(clap::Args)]
pub struct ConvertArgs {
    /// The convert config (TOML; schemas/convert.schema.json, docs/convert.md).
    #[arg(long, value_name = "CONFIG.toml")]
    pub config: PathBuf,
    /// The dataset folder to create.
    #[arg(long, value_name = "DIR")]
    pub output: PathBuf,
    /// Logs: .mcap, .bag, ROS2 bag folders, or folders searched recursively for them.
    #[arg(required = true, value_name = "INPUT")]
    pub inputs: Vec<PathBuf>,
    /// Replace an existing dataset at the output.
    #[arg(long)]
    pub overwrite: bool,
    /// Convert only part K of N of the (sorted) inputs, for `quovla merge` later.
    #[arg(long, value_name = "K/N")]
    pub shard: Option<String>,
    /// Folders of .msg files for bags that embed no definitions.
    #[arg(long = "msg-path", value_name = "DIR")]
    pub msg_path: Vec<PathBuf>,
    /// Worker threads (default: all cores).
    #[arg(long, value_name = "N")]
    pub jobs: Option<usize>,
    /// No progress bar and no summary.
    #[arg(long)]
    pub quiet: bool,
}

/// Arguments of `quovla merge`.
#[derive(clap::Args)]
pub struct MergeArgs {
    /// Shard datasets written by `quovla convert --shard K/N`, in shard order.
    #[arg(required = true, value_name = "SHARD")]
    pub shards: Vec<PathBuf>,
    /// The merged dataset folder to create.
    #[arg(long, value_name = "DIR")]
    pub output: PathBuf,
    /// Replace an existing dataset at the output.
    #[arg(long)]
    pub overwrite: bool,
    /// No summary.
    #[arg(long)]
    pub quiet: bool,
}

/// The sync report file: one entry per kept episode (by dataset episode index) and the
/// episodes or logs that `skip` policies dropped.
#[derive(Serialize, serde::Deserialize, Default)]
struct SyncReportFile {
    episodes: Vec<serde_json::Value>,
    skipped: Vec<serde_json::Value>,
}

/// Parses `K/N` (1-based K).
fn parse_shard(text: &str) -> anyhow::Result<(usize, usize)> {
    let (k, n) = text
        .split_once('/')
        .with_context(|| format!("--shard {text:?}: expected K/N, e.g. 1/4"))?;
    let k: usize = k
        .trim()
        .parse()
        .with_context(|| format!("--shard {text:?}: K is not a number"))?;
    let n: usize = n
        .trim()
        .parse()
        .with_context(|| format!("--shard {text:?}: N is not a number"))?;
    if n == 0 || k == 0 || k > n {
        bail!("--shard {text:?}: need 1 ≤ K ≤ N");
    }
    Ok((k, n))
}

/// The inputs' logs, sorted by path so every process (and every shard) sees the same order.
/// A folder with `metadata.yaml` is a ROS2 bag; other folders are searched recursively.
pub fn expand_inputs(inputs: &[PathBuf]) -> anyhow::Result<Vec<PathBuf>> {
    fn walk(dir: &Path, out: &mut Vec<PathBuf>, depth: usize) -> anyhow::Result<()> {
        if dir.join("metadata.yaml").is_file() {
            out.push(dir.to_path_buf());
            return Ok(());
        }
        if depth > 16 {
            return Ok(());
        }
        let mut entries: Vec<PathBuf> = std::fs::read_dir(dir)
            .with_context(|| format!("reading {}", dir.display()))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .collect();
        entries.sort();
        for path in entries {
            if path.is_dir() {
                walk(&path, out, depth + 1)?;
            } else if matches!(
                path.extension().and_then(|e| e.to_str()),
                Some("mcap" | "bag")
            ) {
                out.push(path);
            }
        }
        Ok(())
    }
    let mut out = Vec::new();
    for input in inputs {
        let meta = std::fs::metadata(input)
            .with_context(|| format!("{}: no such log or folder", input.display()))?;
        if meta.is_dir() {
            walk(input, &mut out, 0)?;
        } else {
            out.push(input.clone());
        }
    }
    out.sort();
    out.dedup();
    if out.is_empty() {
        bail!("no logs (.mcap, .bag, ROS2 bag folders) found in the inputs");
    }
    Ok(out)
}

/// The inputs of shard K of N: a contiguous block, so concatenating the shards in order gives
/// the single-process order.
fn shard_slice(logs: &[PathBuf], k: usize, n: usize) -> &[PathBuf] {
    let len = logs.len();
    &logs[(k - 1) * len / n..k * len / n]
}

fn spec_from_config(config: &ConvertConfig) -> anyhow::Result<DatasetSpec> {
    let features = config.features();
    let mut spec = DatasetSpec {
        fps: features.fps,
        robot_type: None,
        state: None,
        action: None,
        extra: Vec::new(),
        cameras: Vec::new(),
    };
    for f in &features.features {
        match f.dtype.as_str() {
            "float32" if f.key == quovla_dataset::STATE_KEY => {
                spec.state = Some(VectorFeature::state(f.names.clone()))
            }
            "float32" if f.key == quovla_dataset::ACTION_KEY => {
                spec.action = Some(VectorFeature::action(f.names.clone()))
            }
            "float32" => spec
                .extra
                .push(VectorFeature::new(f.key.clone(), f.names.clone())),
            "image" => {
                let [height, width, channels] = f.shape[..] else {
                    bail!(
                        "camera {}: the dataset needs a fixed image size; set `resize` for this camera in the config",
                        f.key
                    );
                };
                spec.cameras.push(CameraFeature {
                    key: f.key.clone(),
                    height: height as u32,
                    width: width as u32,
                    channels: channels as u32,
                    image_format: match f.image_format {
                        Some(quovla_episodes::ImageFormat::Jpeg) => ImageFormat::Jpeg,
                        _ => ImageFormat::Png,
                    },
                });
            }
            other => bail!("feature {}: dtype {other} cannot be written", f.key),
        }
    }
    Ok(spec)
}

fn to_dataset_episode(episode: quovla_episodes::Episode) -> quovla_dataset::Episode {
    let mut metadata = std::collections::BTreeMap::new();
    metadata.insert(
        "source".to_string(),
        serde_json::Value::from(episode.source.display().to_string()),
    );
    metadata.insert(
        "index_in_source".to_string(),
        serde_json::Value::from(episode.index_in_source as u64),
    );
    metadata.insert(
        "start_ns".to_string(),
        serde_json::Value::from(episode.start_ns),
    );
    metadata.insert(
        "end_ns".to_string(),
        serde_json::Value::from(episode.end_ns),
    );
    metadata.insert(
        "first_frame_ns".to_string(),
        serde_json::Value::from(episode.frame_times_ns.first().copied().unwrap_or(0)),
    );
    quovla_dataset::Episode {
        task: episode.task,
        timestamps: episode.timestamps,
        state: episode.state,
        action: episode.action,
        extra: Vec::new(),
        images: episode
            .images
            .into_iter()
            .map(|frames| frames.into_iter().map(bytes::Bytes::from).collect())
            .collect(),
        metadata,
    }
}

fn progress(total_logs: u64, quiet: bool) -> ProgressBar {
    let bar = ProgressBar::new(total_logs);
    if quiet || !std::io::stderr().is_terminal() {
        bar.set_draw_target(ProgressDrawTarget::hidden());
    } else {
        bar.set_style(
            ProgressStyle::with_template("{elapsed_precise} [{bar:30}] {pos}/{len} logs  {msg}")
                .unwrap_or_else(|_| ProgressStyle::default_bar())
                .progress_chars("=> "),
        );
    }
    bar
}

struct Totals {
    episodes: u64,
    frames: u64,
    dropped: u64,
    skipped_episodes: u64,
    skipped_logs: u64,
    input_bytes: u64,
}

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

fn report_json(
    report: &SyncReport,
    episode_index: Option<u64>,
) -> anyhow::Result<serde_json::Value> {
    let mut value = serde_json::to_value(report)?;
    if let (Some(index), serde_json::Value::Object(map)) = (episode_index, &mut value) {
        map.insert("episode_index".into(), index.into());
    }
    Ok(value)
}

/// Episodes a log's extraction may run ahead of the writer.
const EPISODES_AHEAD: usize = 2;

/// What a log's extraction thread sends the writer: its episodes in order, then how it ended
/// (`Some(reason)`: the whole log was skipped).
enum Event {
    Outcome(Box<EpisodeOutcome>),
    Done(Result<Option<String>, EpisodeError>),
}

/// Extracts one log, streaming its episodes to `tx`; stops when the receiver is gone.
fn extract_to(
    path: &Path,
    config: &ConvertConfig,
    options: &ExtractOptions,
    tx: std::sync::mpsc::SyncSender<Event>,
) {
    let result = quovla_episodes::open(path, options).and_then(|log| {
        quovla_episodes::stream_episodes(&log, config, options, &mut |outcome| {
            tx.send(Event::Outcome(Box::new(outcome)))
                .map_err(|_| EpisodeError::Stopped {
                    path: path.to_path_buf(),
                })
        })
    });
    // Nobody to tell when the receiver is gone.
    let _ = tx.send(Event::Done(result));
}

/// `quovla convert`.
pub fn run_convert(args: &ConvertArgs) -> anyhow::Result<ExitCode> {
    let started = Instant::now();
    let config = ConvertConfig::load(&args.config)?;
    let spec = spec_from_config(&config)?;
    let all_logs = expand_inputs(&args.inputs)?;
    let logs: Vec<PathBuf> = match &args.shard {
        Some(text) => {
            let (k, n) = parse_shard(text)?;
            shard_slice(&all_logs, k, n).to_vec()
        }
        None => all_logs,
    };
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(args.jobs.unwrap_or(0))
        .build()
        .context("starting worker threads")?;
    let options = ExtractOptions {
        open: quovla_logs::OpenOptions {
            msg_path: args.msg_path.clone(),
            ..Default::default()
        },
        pool: None,
    };
    let mut writer = DatasetWriter::create(
        &args.output,
        spec,
        WriteOptions {
            overwrite: args.overwrite,
            ..WriteOptions::default()
        },
    )?;
    let bar = progress(logs.len() as u64, args.quiet);
    let mut totals = Totals {
        episodes: 0,
        frames: 0,
        dropped: 0,
        skipped_episodes: 0,
        skipped_logs: 0,
        input_bytes: 0,
    };
    let mut reports = SyncReportFile::default();
    let mut on_event = |path: &Path, event: Event| -> anyhow::Result<()> {
        match event {
            Event::Outcome(outcome) => match *outcome {
                EpisodeOutcome::Kept(episode, report) => {
                    let frames = episode.len() as u64;
                    let written = writer
                        .write_episode(&to_dataset_episode(episode))
                        .with_context(|| format!("{}: writing an episode", path.display()))?;
                    totals.episodes += 1;
                    totals.frames += frames;
                    totals.dropped += report.frames_dropped as u64;
                    reports.episodes.push(report_json(&report, Some(written))?);
                }
                EpisodeOutcome::Skipped(report) => {
                    totals.skipped_episodes += 1;
                    reports.skipped.push(report_json(&report, None)?);
                }
            },
            Event::Done(result) => {
                totals.input_bytes += input_size(path);
                if let Some(reason) = result? {
                    totals.skipped_logs += 1;
                    reports.skipped.push(
                        serde_json::json!({ "source": path.display().to_string(), "reason": reason }),
                    );
                }
                bar.inc(1);
                bar.set_message(format!(
                    "{} episodes, {} frames",
                    totals.episodes, totals.frames
                ));
            }
        }
        Ok(())
    };
    // A window of logs in flight, each extracted on its own thread (its image batches on the
    // pool) and streaming its episodes through a bounded channel; this thread writes them in
    // input order, so the output does not depend on the thread count, writing overlaps with
    // extraction, and memory holds a few episodes per log of the window.
    let window = pool.current_num_threads().max(1) * 2;
    let pool = std::sync::Arc::new(pool);
    let options = ExtractOptions {
        pool: Some(pool.clone()),
        ..options
    };
    std::thread::scope(|scope| -> anyhow::Result<()> {
        let mut pending = logs.iter();
        let mut in_flight = std::collections::VecDeque::new();
        loop {
            while in_flight.len() < window {
                let Some(path) = pending.next() else { break };
                let (tx, rx) = std::sync::mpsc::sync_channel(EPISODES_AHEAD);
                let (config, options) = (&config, &options);
                scope.spawn(move || extract_to(path, config, options, tx));
                in_flight.push_back((path, rx));
            }
            let Some((path, rx)) = in_flight.pop_front() else {
                return Ok(());
            };
            loop {
                let Ok(event) = rx.recv() else {
                    bail!(
                        "{}: the extraction thread stopped unexpectedly",
                        path.display()
                    );
                };
                let done = matches!(event, Event::Done(_));
                on_event(path, event)?;
                if done {
                    break;
                }
            }
        }
        // Returning drops the receivers still in flight: their extractions stop at their next
        // episode, and the scope waits for them.
    })?;
    if totals.episodes == 0 {
        bail!("no episode with a complete frame in any input; nothing to write (see the config's sync settings)");
    }
    write_report(writer.temp_dir(), &reports)?;
    let summary = writer.finish()?;
    bar.finish_and_clear();
    if let Some(chunk) = &config.spec().chunk {
        let target = chunk_target(&args.output, chunk.output.as_deref());
        let chunks = quovla_dataset::build_chunks(
            &summary.root,
            &target,
            &quovla_dataset::ChunkOptions {
                horizon: chunk.horizon,
                max_dim: chunk.max_dim,
                overwrite: args.overwrite,
                val_fraction: chunk.val_fraction,
                seed: chunk.seed,
                ..Default::default()
            },
        )
        .with_context(|| format!("building the chunk dataset {}", target.display()))?;
        if !args.quiet {
            eprintln!(
                "chunk dataset {}: {} rows ({} train / {} validation episodes)",
                chunks.root.display(),
                chunks.rows,
                chunks.train_episodes.len(),
                chunks.validation_episodes.len()
            );
        }
    }
    if !args.quiet {
        let seconds = started.elapsed().as_secs_f64();
        eprintln!(
            "converted {} logs ({:.1} MB) into {}: {} episodes, {} frames, {} dropped, {} episodes and {} logs skipped, {} tasks; {:.1} s, {:.0} frames/s",
            logs.len(),
            totals.input_bytes as f64 / 1e6,
            summary.root.display(),
            totals.episodes,
            totals.frames,
            totals.dropped,
            totals.skipped_episodes,
            totals.skipped_logs,
            summary.total_tasks,
            seconds,
            totals.frames as f64 / seconds.max(1e-9)
        );
    }
    Ok(ExitCode::SUCCESS)
}

/// The chunk dataset's folder: the config's `output` (relative to the frame dataset's parent),
/// else `<output>-chunks` beside the frame dataset.
fn chunk_target(output: &Path, configured: Option<&Path>) -> PathBuf {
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

fn write_report(root: &Path, reports: &SyncReportFile) -> anyhow::Result<()> {
    let path = root.join(SYNC_REPORT_PATH);
    if let Some(parent) = path.parent() {
        std::fs::create_dir_all(parent)
            .with_context(|| format!("creating {}", parent.display()))?;
    }
    let mut text = serde_json::to_vec_pretty(reports)?;
    text.push(b'\n');
    std::fs::write(&path, text).with_context(|| format!("writing {}", path.display()))?;
    Ok(())
}

/// The writer spec of a dataset we wrote (shard), from its info.json; image formats from the
/// bytes of its first frame.
fn spec_from_dataset(dataset: &quovla_dataset::Dataset) -> anyhow::Result<DatasetSpec> {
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
        .read_episodes(quovla_dataset::ReadOptions { images: true })
        .next()
        .transpose()?;
    for (key, feature) in info.features.iter() {
        if quovla_dataset::layout::DEFAULT_FEATURE_KEYS.contains(&key) {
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
                    quovla_dataset::STATE_KEY => spec.state = Some(vector),
                    quovla_dataset::ACTION_KEY => spec.action = Some(vector),
                    _ => spec.extra.push(vector),
                }
            }
            "image" => {
                let [height, width, channels] = feature.shape[..] else {
                    bail!(
                        "{}: camera {key} has shape {:?}",
                        dataset.root().display(),
                        feature.shape
                    );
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
            other => bail!(
                "{}: feature {key} of dtype {other} cannot be merged",
                dataset.root().display()
            ),
        }
    }
    Ok(spec)
}

/// `quovla merge`.
pub fn run_merge(args: &MergeArgs) -> anyhow::Result<ExitCode> {
    let started = Instant::now();
    let shards: Vec<quovla_dataset::Dataset> = args
        .shards
        .iter()
        .map(|p| {
            quovla_dataset::Dataset::open(p)
                .with_context(|| format!("opening shard {}", p.display()))
        })
        .collect::<anyhow::Result<_>>()?;
    let spec = spec_from_dataset(&shards[0])?;
    for (shard, path) in shards.iter().zip(&args.shards).skip(1) {
        if spec_from_dataset(shard)? != spec {
            bail!(
                "{}: its features or fps differ from {}; shards of one conversion share one config",
                path.display(),
                args.shards[0].display()
            );
        }
    }
    let mut writer = DatasetWriter::create(
        &args.output,
        spec,
        WriteOptions {
            overwrite: args.overwrite,
            ..WriteOptions::default()
        },
    )?;
    let mut reports = SyncReportFile::default();
    let mut frames = 0u64;
    for (shard, path) in shards.iter().zip(&args.shards) {
        let shard_reports: SyncReportFile = match std::fs::read(path.join(SYNC_REPORT_PATH)) {
            Ok(bytes) => serde_json::from_slice(&bytes)
                .with_context(|| format!("{}: bad sync report", path.display()))?,
            Err(_) => SyncReportFile::default(),
        };
        let metas = shard.episodes().to_vec();
        for (local, data) in shard
            .read_episodes(quovla_dataset::ReadOptions { images: true })
            .enumerate()
        {
            let data = data?;
            let meta = metas.get(local).with_context(|| {
                format!("{}: more data episodes than episode rows", path.display())
            })?;
            let episode = quovla_dataset::Episode {
                task: meta.tasks.first().cloned().unwrap_or_default(),
                timestamps: data.timestamps.clone(),
                state: data.state().map(|v| v.values.clone()).unwrap_or_default(),
                action: data.action().map(|v| v.values.clone()).unwrap_or_default(),
                extra: writer_extra(&data),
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
    }
    write_report(writer.temp_dir(), &reports)?;
    let summary = writer.finish()?;
    if !args.quiet {
        eprintln!(
            "merged {} shards into {}: {} episodes, {} frames, {} tasks; {:.1} s",
            shards.len(),
            summary.root.display(),
            summary.total_episodes,
            frames,
            summary.total_tasks,
            started.elapsed().as_secs_f64()
        );
    }
    Ok(ExitCode::SUCCESS)
}

fn writer_extra(data: &quovla_dataset::EpisodeData) -> Vec<Vec<f32>> {
    data.vectors
        .iter()
        .filter(|v| v.key != quovla_dataset::STATE_KEY && v.key != quovla_dataset::ACTION_KEY)
        .map(|v| v.values.clone())
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shards_partition_the_inputs_in_order() {
        let logs: Vec<PathBuf> = (0..7).map(|i| PathBuf::from(format!("{i}"))).collect();
        for n in 1..=9 {
            let joined: Vec<PathBuf> = (1..=n)
                .flat_map(|k| shard_slice(&logs, k, n).to_vec())
                .collect();
            assert_eq!(joined, logs, "n = {n}");
        }
        assert!(parse_shard("0/2").is_err());
        assert!(parse_shard("3/2").is_err());
        assert!(parse_shard("x").is_err());
        assert_eq!(parse_shard("2/4").ok(), Some((2, 4)));
    }
}
