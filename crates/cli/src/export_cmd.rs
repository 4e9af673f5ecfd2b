//! `quovla export DATASET --lerobot-version 2.1 --output DIR`: an existing LeRobot v3.0
//! dataset written again in LeRobot v2.1's layout (what LeRobot 0.3.x and openpi's training
//! code read), through [`quovla_dataset::export_v21`].

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

use anyhow::Context;
use quovla_dataset::{ExportOptions, LeRobotVersion};

/// Arguments of `quovla export`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// A LeRobot v3.0 frame dataset (quovla's or LeRobot's).
    pub dataset: PathBuf,
    /// The layout to write: 2.1 (the dataset is already 3.0).
    #[arg(long = "lerobot-version", value_name = "VERSION", value_parser = parse_version)]
    pub lerobot_version: LeRobotVersion,
    /// The dataset folder to create.
    #[arg(long, value_name = "DIR")]
    pub output: PathBuf,
    /// Replace an existing dataset at the output.
    #[arg(long)]
    pub overwrite: bool,
    /// No summary.
    #[arg(long)]
    pub quiet: bool,
}

/// `--lerobot-version` for clap: a usage error (exit 2) names the versions quovla writes.
pub fn parse_version(s: &str) -> Result<LeRobotVersion, String> {
    s.parse()
}

/// Runs `quovla export`.
pub fn run(args: &Args) -> anyhow::Result<ExitCode> {
    if args.lerobot_version == LeRobotVersion::V30 {
        anyhow::bail!(
            "--lerobot-version 3.0: {} is read as LeRobot v3.0 already; `quovla export` writes 2.1",
            args.dataset.display()
        );
    }
    let started = Instant::now();
    let summary = quovla_dataset::export_v21(
        &args.dataset,
        &args.output,
        &ExportOptions {
            overwrite: args.overwrite,
            ..ExportOptions::default()
        },
    )
    .with_context(|| {
        format!(
            "exporting {} as LeRobot v2.1 to {}",
            args.dataset.display(),
            args.output.display()
        )
    })?;
    if !args.quiet {
        eprintln!(
            "exported {} as LeRobot v2.1 into {}: {} episodes, {} frames, {} tasks, {} videos; {:.1} s",
            args.dataset.display(),
            summary.root.display(),
            summary.episodes,
            summary.frames,
            summary.tasks,
            summary.videos,
            started.elapsed().as_secs_f64()
        );
    }
    Ok(ExitCode::SUCCESS)
}
