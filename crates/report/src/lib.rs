//! `quovla report`: one self-contained HTML page about a frame dataset, a chunk dataset or a
//! training run, for a person to read instead of JSON, with its pictures also written as PNG
//! files beside it.
//!
//! - A **frame dataset** (`meta/info.json`): episode lengths; per-dim histograms of every
//!   float vector feature (state, action) with `meta/stats.json`'s q01/q99 marked (the range
//!   openpi's quantile normalization maps to [−1, 1]) and degenerate dims flagged; the
//!   conversion's sync report (stream ages, drops by reason, holes, skipped logs); a grid of
//!   sample frames per camera (first, middle and last episode), image or video cameras alike.
//! - A **chunk dataset** (`meta/chunk_info.json`): the split, the padding of the action
//!   windows, the norm stats, and histograms of the normalized state and actions.
//! - A **training run** (`metrics.jsonl`): loss curves, the gate, the hinge fraction, and the
//!   validation MSE against the mean-action baseline.
//!
//! [`build`] makes the page model ([`Report`]), [`write`] lays it out ([`html`]) and writes
//! `NAME.html` with every picture embedded as a `data:` URI (the one file can be mailed) and
//! `NAME_files/*.png` beside it, each built beside its target and renamed into place.
//! Plots are drawn by plotters' bitmap backend with an embedded font (DESIGN §18).
//!
//! Damaged input is reported, never a panic: a file the page cannot do without (info.json,
//! chunk_info.json, metrics.jsonl without one record) is an error naming it; one it can do
//! without (stats.json entries, the sync report, norm stats, a cut line of metrics.jsonl, a
//! frame that does not decode) becomes a section marked "missing" and a flag at the top.

use std::path::{Path, PathBuf};

mod chunk;
mod dims;
mod error;
mod frame;
mod frames;
pub mod html;
pub mod model;
mod plot;
mod run;

pub use error::{ReportError, Result};
pub use model::{Block, Cell, Figure, Missing, Report, Section, Subject, Table};
pub use run::METRICS_FILE;

/// What the folder `path` is, by the file that defines each kind.
pub fn detect(path: &Path) -> Result<Subject> {
    match std::fs::metadata(path) {
        Ok(m) if m.is_dir() => {}
        Ok(_) => {
            return Err(ReportError::NotAFolder {
                path: path.to_path_buf(),
                message: "not a folder (a dataset or a run folder is expected)".into(),
            })
        }
        Err(e) => {
            return Err(ReportError::NotAFolder {
                path: path.to_path_buf(),
                message: e.to_string(),
            })
        }
    }
    // A chunk dataset also has a meta/ folder: look for its own file first.
    if path.join("meta/chunk_info.json").is_file() {
        Ok(Subject::ChunkDataset)
    } else if path.join("meta/info.json").is_file() {
        Ok(Subject::FrameDataset)
    } else if path.join(METRICS_FILE).is_file() {
        Ok(Subject::TrainingRun)
    } else {
        Err(ReportError::Unrecognized(path.to_path_buf()))
    }
}

/// The report of the dataset or run at `path`.
pub fn build(path: &Path) -> Result<Report> {
    match detect(path)? {
        Subject::FrameDataset => frame::report(path),
        Subject::ChunkDataset => chunk::report(path),
        Subject::TrainingRun => run::report(path),
    }
}

/// Where the PNGs of the page `html` go: `report.html` → `report_files/`.
pub fn files_dir(html: &Path) -> PathBuf {
    let stem = html
        .file_stem()
        .map_or("report".into(), |s| s.to_string_lossy().into_owned());
    html.with_file_name(format!("{stem}_files"))
}

/// The page written when no `--output` is given: `NAME-report.html` in the current folder,
/// `NAME` being the folder's name (a report is not written into the dataset it describes).
pub fn default_output(source: &Path) -> PathBuf {
    let name = std::path::absolute(source)
        .ok()
        .and_then(|p| p.file_name().map(|n| n.to_string_lossy().into_owned()))
        .unwrap_or_else(|| "quovla".into());
    PathBuf::from(format!("{name}-report.html"))
}

/// What [`write`] wrote.
#[derive(Debug, Clone)]
pub struct Written {
    /// The page.
    pub html: PathBuf,
    /// The folder of PNGs beside it.
    pub files: PathBuf,
    /// PNGs written.
    pub figures: usize,
    /// Size of the page, bytes.
    pub html_bytes: usize,
}

/// Writes the page to `html` and its pictures to [`files_dir`]`(html)`, replacing earlier
/// ones: the PNG folder is built beside its target and renamed into place, then the page
/// (so a page never points at pictures not yet there).
pub fn write(report: &Report, html: &Path) -> Result<Written> {
    let bad = |message: &str| ReportError::Output {
        path: html.to_path_buf(),
        message: message.into(),
    };
    if html.file_name().is_none() {
        return Err(bad("needs a file name (such as report.html)"));
    }
    if html.is_dir() {
        return Err(bad(
            "is a folder; name the page's file (such as DIR/report.html)",
        ));
    }
    let files = files_dir(html);
    if files.exists() && !files.is_dir() {
        return Err(ReportError::Output {
            path: files.clone(),
            message: "exists and is not a folder (the page's PNGs go there)".into(),
        });
    }
    let staged = quovla_atomic::StagedDir::create(&files, true).map_err(ReportError::Write)?;
    for f in report.figures() {
        quovla_atomic::write_synced(&staged.path().join(format!("{}.png", f.name)), &f.png)
            .map_err(ReportError::Write)?;
    }
    staged.publish(true).map_err(ReportError::Write)?;
    let files_name = files
        .file_name()
        .map_or(String::new(), |n| n.to_string_lossy().into_owned());
    let page = html::render(report, &files_name);
    quovla_atomic::replace_file_bytes(html, page.as_bytes()).map_err(ReportError::Write)?;
    Ok(Written {
        html: html.to_path_buf(),
        files,
        figures: report.figures().count(),
        html_bytes: page.len(),
    })
}
