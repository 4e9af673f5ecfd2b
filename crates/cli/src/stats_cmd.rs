//! `quovla stats DATASET`: recomputes `meta/stats.json` exactly from the data files and
//! writes openpi's `meta/norm_stats.json`; each file is replaced atomically.

use std::io::Write;
use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use serde::Serialize;

/// Arguments of `quovla stats`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// The frame dataset (LeRobot v3.0: ours, or one LeRobot wrote with Parquet-stored
    /// features).
    pub dataset: PathBuf,
    /// Print one JSON object instead of text.
    #[arg(long)]
    pub json: bool,
}

#[derive(Serialize)]
struct StatsJson {
    dataset: String,
    stats_path: String,
    norm_stats_path: Option<String>,
    stats_changed: bool,
    frames: u64,
    features: Vec<String>,
    degenerate: std::collections::BTreeMap<String, Vec<usize>>,
}

/// Runs `quovla stats`.
pub fn run(args: &Args) -> anyhow::Result<ExitCode> {
    let s = quovla_dataset::restats(&args.dataset)
        .with_context(|| format!("recomputing the stats of {}", args.dataset.display()))?;
    let mut out = std::io::stdout().lock();
    if args.json {
        let doc = StatsJson {
            dataset: args.dataset.display().to_string(),
            stats_path: s.stats_path.display().to_string(),
            norm_stats_path: s.norm_stats_path.as_ref().map(|p| p.display().to_string()),
            stats_changed: s.stats_changed,
            frames: s.frames,
            features: s.features.clone(),
            degenerate: s.degenerate.iter().cloned().collect(),
        };
        serde_json::to_writer(&mut out, &doc)?;
        writeln!(out)?;
    } else {
        writeln!(
            out,
            "{}: {} ({} features, {} frames)",
            s.stats_path.display(),
            if s.stats_changed {
                "rewritten"
            } else {
                "unchanged (already exact)"
            },
            s.features.len(),
            s.frames
        )?;
        match &s.norm_stats_path {
            Some(p) => writeln!(out, "{}: written (openpi norm stats)", p.display())?,
            None => writeln!(
                out,
                "no norm_stats.json: the dataset has neither observation.state nor action"
            )?,
        }
        for (feature, dims) in &s.degenerate {
            for d in dims {
                writeln!(
                    out,
                    "warning: {feature} dimension {d} has q99 - q01 < 1e-6: it normalizes to 0"
                )?;
            }
        }
    }
    Ok(ExitCode::SUCCESS)
}
