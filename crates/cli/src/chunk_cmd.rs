//! `quovla chunk DATASET --output DIR`: a frame dataset to a training-ready chunk dataset
//! (normalized, padded state and `horizon`-step action windows per frame; see
//! docs/chunk-dataset.md).

use std::io::Write;
use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use quovla_dataset::{ChunkOptions, StatsSource};
use serde::Serialize;

/// Arguments of `quovla chunk`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// The frame dataset (LeRobot v3.0: ours, or one LeRobot wrote with Parquet-stored
    /// features).
    pub dataset: PathBuf,
    /// Where the chunk dataset goes (built beside it, renamed into place when complete).
    #[arg(long, short)]
    pub output: PathBuf,
    /// Actions per row.
    #[arg(long, default_value_t = quovla_dataset::chunk::DEFAULT_HORIZON, value_parser = parse_count)]
    pub horizon: usize,
    /// Width state and actions are zero-padded to.
    #[arg(long, default_value_t = quovla_stats::DEFAULT_MAX_DIM, value_parser = parse_count)]
    pub max_dim: usize,
    /// Replace an existing output.
    #[arg(long)]
    pub overwrite: bool,
    /// Share of episodes held out for validation, in [0, 1).
    #[arg(long, default_value_t = quovla_dataset::chunk::DEFAULT_VAL_FRACTION,
          value_parser = parse_fraction)]
    pub val_fraction: f64,
    /// Seed of the train/validation split.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Normalize with stats recomputed exactly from the data instead of meta/stats.json
    /// (for LeRobot datasets, whose stored quantiles are estimates); nothing is written to
    /// the frame dataset.
    #[arg(long)]
    pub recompute_stats: bool,
    /// Leave the camera columns out.
    #[arg(long)]
    pub no_images: bool,
    /// Print one JSON object instead of text.
    #[arg(long)]
    pub json: bool,
}

/// A size between 1 and 100,000 (larger horizons or widths are a typo, not a dataset).
fn parse_count(s: &str) -> Result<usize, String> {
    let v: usize = s.parse().map_err(|e| format!("{e}"))?;
    if (1..=100_000).contains(&v) {
        Ok(v)
    } else {
        Err(format!("{v} is not in 1..=100000"))
    }
}

fn parse_fraction(s: &str) -> Result<f64, String> {
    let v: f64 = s.parse().map_err(|e| format!("{e}"))?;
    if v.is_finite() && (0.0..1.0).contains(&v) {
        Ok(v)
    } else {
        Err(format!("{v} is not in [0, 1)"))
    }
}

impl Args {
    /// The library options these arguments ask for.
    pub fn options(&self) -> ChunkOptions {
        ChunkOptions {
            horizon: self.horizon,
            max_dim: self.max_dim,
            overwrite: self.overwrite,
            val_fraction: self.val_fraction,
            seed: self.seed,
            stats: if self.recompute_stats {
                StatsSource::Recompute
            } else {
                StatsSource::Stored
            },
            images: !self.no_images,
            ..ChunkOptions::default()
        }
    }
}

#[derive(Serialize)]
struct ChunkJson<'a> {
    dataset: String,
    output: String,
    rows: u64,
    horizon: usize,
    max_dim: usize,
    state_dim: usize,
    action_dim: usize,
    train_episodes: &'a [u64],
    validation_episodes: &'a [u64],
    degenerate_state_dims: &'a [usize],
    degenerate_action_dims: &'a [usize],
    norm_stats_sha256: &'a str,
    data_files: &'a [String],
    data_bytes: u64,
}

/// Runs `quovla chunk`.
pub fn run(args: &Args) -> anyhow::Result<ExitCode> {
    let options = args.options();
    crate::stale::clean_beside(&args.output);
    let s =
        quovla_dataset::build_chunks(&args.dataset, &args.output, &options).with_context(|| {
            format!(
                "chunking {} into {}",
                args.dataset.display(),
                args.output.display()
            )
        })?;
    let mut out = std::io::stdout().lock();
    if args.json {
        let doc = ChunkJson {
            dataset: args.dataset.display().to_string(),
            output: s.root.display().to_string(),
            rows: s.rows,
            horizon: options.horizon,
            max_dim: options.max_dim,
            state_dim: s.state_dim,
            action_dim: s.action_dim,
            train_episodes: &s.train_episodes,
            validation_episodes: &s.validation_episodes,
            degenerate_state_dims: &s.degenerate_state_dims,
            degenerate_action_dims: &s.degenerate_action_dims,
            norm_stats_sha256: &s.norm_stats_sha256,
            data_files: &s.data_files,
            data_bytes: s.data_bytes,
        };
        serde_json::to_writer(&mut out, &doc)?;
        writeln!(out)?;
    } else {
        writeln!(
            out,
            "{}: {} rows ({} train / {} validation episodes), horizon {}, state {} and actions {} of {} dims, {} data bytes ({:.1} per row)",
            s.root.display(),
            s.rows,
            s.train_episodes.len(),
            s.validation_episodes.len(),
            options.horizon,
            s.state_dim,
            s.action_dim,
            options.max_dim,
            s.data_bytes,
            s.data_bytes as f64 / s.rows.max(1) as f64
        )?;
        for (what, dims) in [
            ("state", &s.degenerate_state_dims),
            ("action", &s.degenerate_action_dims),
        ] {
            for d in dims.iter() {
                writeln!(
                    out,
                    "warning: {what} dimension {d} has q99 - q01 < 1e-6: normalized to 0"
                )?;
            }
        }
    }
    Ok(ExitCode::SUCCESS)
}
