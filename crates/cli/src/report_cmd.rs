//! `quovla report DATASET|RUN`: one self-contained HTML page (and PNGs beside it) about a
//! frame dataset, a chunk dataset or a training run (crates/report, docs/report.md).

use std::io::Write;
use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;

/// Arguments of `quovla report`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// A frame dataset (meta/info.json), a chunk dataset (meta/chunk_info.json) or a training
    /// run's folder (metrics.jsonl).
    pub path: PathBuf,
    /// The page to write; its PNGs go to `NAME_files/` beside it. Default: `FOLDER-report.html`
    /// in the current folder, FOLDER being the dataset's or run's folder name.
    #[arg(long, short = 'o', value_name = "FILE.html")]
    pub output: Option<PathBuf>,
    /// Print the flags (the page's "look here first" list) too.
    #[arg(long)]
    pub verbose: bool,
}

/// Runs `quovla report`.
pub fn run(args: &Args) -> anyhow::Result<ExitCode> {
    let report = quovla_report::build(&args.path)
        .with_context(|| format!("reporting on {}", args.path.display()))?;
    let output = args
        .output
        .clone()
        .unwrap_or_else(|| quovla_report::default_output(&args.path));
    // What a killed earlier report left beside the page and its PNG folder.
    crate::stale::clean_beside(&output);
    crate::stale::clean_beside(&quovla_report::files_dir(&output));
    let written = quovla_report::write(&report, &output)
        .with_context(|| format!("writing {}", output.display()))?;
    let mut out = std::io::stdout().lock();
    writeln!(
        out,
        "{}: report on the {} {} ({} KB, {} pictures, also in {}/); {} flagged",
        written.html.display(),
        report.subject.describe(),
        args.path.display(),
        written.html_bytes.div_ceil(1024),
        written.figures,
        written.files.display(),
        report.flags.len(),
    )?;
    if args.verbose {
        for f in &report.flags {
            writeln!(out, "flag: {f}")?;
        }
    }
    Ok(ExitCode::SUCCESS)
}
