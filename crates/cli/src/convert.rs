//! `quovla convert` (logs → a LeRobot v3.0 frame dataset) and `quovla merge` (shard datasets →
//! one dataset, byte-identical to converting everything in one process): argument parsing,
//! the progress bar and the summary line around [`quovla_convert::Converter`] and
//! [`quovla_dataset::merge`].

use std::io::IsTerminal;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use quovla_convert::{expand_inputs, ConvertEvent, ConvertOptions, Converter, Shard};
use quovla_episodes::ConvertConfig;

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
    /// The LeRobot layout to write: 3.0 (LeRobot 0.4.x, the default) or 2.1 (LeRobot 0.3.x,
    /// what openpi's training code reads).
    #[arg(long = "lerobot-version", value_name = "VERSION", default_value = "3.0",
          value_parser = crate::export_cmd::parse_version)]
    pub lerobot_version: quovla_dataset::LeRobotVersion,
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

/// `quovla convert`.
pub fn run_convert(args: &ConvertArgs) -> anyhow::Result<ExitCode> {
    let started = Instant::now();
    let config = ConvertConfig::load(&args.config)?;
    let shard = args.shard.as_deref().map(str::parse::<Shard>).transpose()?;
    let converter = Converter::new(
        &config,
        ConvertOptions {
            overwrite: args.overwrite,
            shard,
            msg_path: args.msg_path.clone(),
            jobs: args.jobs,
        },
    )?;
    let logs = expand_inputs(&args.inputs)?;
    crate::stale::clean_beside(&args.output);
    if let Some(chunk) = &config.spec().chunk {
        crate::stale::clean_beside(&quovla_convert::chunk_target(
            &args.output,
            chunk.output.as_deref(),
        ));
    }
    let bar = progress(converter.selected(&logs).len() as u64, args.quiet);
    let on_event = |event: ConvertEvent<'_>| match event {
        ConvertEvent::LogDone {
            episodes, frames, ..
        } => {
            bar.inc(1);
            bar.set_message(format!("{episodes} episodes, {frames} frames"));
        }
    };
    let summary = quovla_convert::convert_to(
        &converter,
        &config,
        args.lerobot_version,
        &logs,
        &args.output,
        args.overwrite,
        on_event,
    )?;
    bar.finish_and_clear();
    if args.quiet {
        return Ok(ExitCode::SUCCESS);
    }
    if let Some(chunks) = &summary.chunks {
        eprintln!(
            "chunk dataset {}: {} rows ({} train / {} validation episodes)",
            chunks.root.display(),
            chunks.rows,
            chunks.train_episodes.len(),
            chunks.validation_episodes.len()
        );
    }
    let seconds = started.elapsed().as_secs_f64();
    eprintln!(
        "converted {} logs ({:.1} MB) into {}: {} episodes, {} frames, {} dropped, {} episodes and {} logs skipped, {} tasks; {:.1} s, {:.0} frames/s",
        summary.logs,
        summary.input_bytes as f64 / 1e6,
        summary.root.display(),
        summary.episodes,
        summary.frames,
        summary.dropped,
        summary.skipped_episodes,
        summary.skipped_logs,
        summary.tasks,
        seconds,
        summary.frames as f64 / seconds.max(1e-9)
    );
    Ok(ExitCode::SUCCESS)
}

/// `quovla merge`.
pub fn run_merge(args: &MergeArgs) -> anyhow::Result<ExitCode> {
    let started = Instant::now();
    crate::stale::clean_beside(&args.output);
    let summary = quovla_dataset::merge(&args.shards, &args.output, args.overwrite)?;
    if !args.quiet {
        eprintln!(
            "merged {} shards into {}: {} episodes, {} frames, {} tasks; {:.1} s",
            summary.shards,
            summary.root.display(),
            summary.episodes,
            summary.frames,
            summary.tasks,
            started.elapsed().as_secs_f64()
        );
    }
    Ok(ExitCode::SUCCESS)
}
