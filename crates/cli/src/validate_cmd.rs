//! `quovla validate DATASET`: checks a frame or a chunk dataset; exit 1 on any error
//! (warnings allowed), so CI can refuse a broken dataset.

use std::io::Write;
use std::path::PathBuf;
use std::process::ExitCode;

use quovla_dataset::validate::{Severity, ValidateOptions};

/// Arguments of `quovla validate`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// A frame dataset (meta/info.json) or a chunk dataset (meta/chunk_info.json).
    pub dataset: PathBuf,
    /// Print one JSON object: {"dataset", "kind", "errors", "warnings", "findings": [...]}.
    #[arg(long)]
    pub json: bool,
    /// Decode every image (default: check every image's structure and decode LeRobot's
    /// stats sample of each episode).
    #[arg(long)]
    pub deep: bool,
    /// The source frame dataset of a chunk dataset, instead of the path its meta records.
    #[arg(long, value_name = "DIR")]
    pub source: Option<PathBuf>,
}

/// Runs `quovla validate`.
pub fn run(args: &Args) -> anyhow::Result<ExitCode> {
    let report = quovla_dataset::validate(
        &args.dataset,
        &ValidateOptions {
            deep: args.deep,
            source: args.source.clone(),
        },
    );
    let mut out = std::io::stdout().lock();
    if args.json {
        serde_json::to_writer(&mut out, &report)?;
        writeln!(out)?;
    } else {
        for f in &report.findings {
            let place = match (f.episode, f.frame) {
                (Some(e), Some(fr)) => format!("episode {e} frame {fr}"),
                (Some(e), None) => format!("episode {e}"),
                _ => "-".to_string(),
            };
            writeln!(
                out,
                "{:<8} {:<11} {:<24} {:<22} {}",
                f.severity.as_str(),
                f.check,
                f.feature.as_deref().unwrap_or("-"),
                place,
                f.message
            )?;
        }
        let kind = match report.kind {
            Some(quovla_dataset::DatasetKind::Frame) => "frame dataset",
            Some(quovla_dataset::DatasetKind::Chunk) => "chunk dataset",
            None => "not a dataset",
        };
        let infos = report
            .findings
            .iter()
            .filter(|f| f.severity == Severity::Info)
            .count();
        let plural = |n: usize, w: &str| format!("{n} {w}{}", if n == 1 { "" } else { "s" });
        writeln!(
            out,
            "{}: {kind}: {}, {}, {}",
            report.dataset,
            plural(report.errors, "error"),
            plural(report.warnings, "warning"),
            plural(infos, "note")
        )?;
    }
    Ok(if report.is_ok() {
        ExitCode::SUCCESS
    } else {
        ExitCode::from(1)
    })
}
