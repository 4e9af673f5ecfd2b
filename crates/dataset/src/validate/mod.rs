//! `quovla validate`: checks a frame dataset (LeRobot v3.0, ours or LeRobot's) or a chunk
//! dataset and reports every problem as a [`Finding`] with a severity, the [`Check`], the
//! feature, the episode and the frame. CI refuses a dataset with any error.
//!
//! The validator never stops at the first problem and never trusts the files: it reads
//! rows itself (not through [`crate::EpisodeReader`], which stops at the first
//! inconsistency), resynchronizes at every data file, and reports per episode the first bad
//! frame of each check with a count of the others. What each check does, its tolerances and
//! the image sampling are in docs/chunk-dataset.md ("Validation").
//!
//! Frame datasets: `frame` (the plan and the passes), `info_json`, `frame_episodes`
//! (the episodes table), `frame_rows` (the row scan), `frame_stats` (stored against
//! recomputed stats). Chunk datasets: `chunk` (the phases), `chunk_meta`,
//! `chunk_groups` (rows grouped into episodes), `chunk_rows` (one episode's rows).
//! Shared by both: `row_checks`, `images`, `column_types`.

use std::path::{Path, PathBuf};

use serde::Serialize;

use crate::layout;

mod checks;
mod chunk;
mod chunk_groups;
mod chunk_meta;
mod chunk_rows;
mod column_types;
mod findings;
mod frame;
mod frame_episodes;
mod frame_rows;
mod frame_stats;
mod images;
mod info_json;
mod row_checks;
mod v21;
mod videos;

pub use checks::Check;
pub use findings::{Finding, Severity};
pub use frame_stats::{FOREIGN_MOMENT_TOLERANCE, FOREIGN_QUANTILE_TOLERANCE};
pub use row_checks::TIMESTAMP_TOLERANCE_S;
pub use v21::V21_STATS_TOLERANCE;

use findings::{At, Findings};

/// What was validated.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum DatasetKind {
    /// A LeRobot frame dataset (`meta/info.json`): v3.0, or v2.1 (checked by its own
    /// meta files, `codebase_version` "v2.1").
    Frame,
    /// A chunk dataset (`meta/chunk_info.json`).
    Chunk,
}

/// The result of [`validate`]; serializes to the `--json` output.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct Report {
    /// The dataset folder, as given.
    pub dataset: String,
    /// What it is; `None` when it is neither kind.
    pub kind: Option<DatasetKind>,
    /// Findings with severity error.
    pub errors: usize,
    /// Findings with severity warning.
    pub warnings: usize,
    /// Every finding, in the order found.
    pub findings: Vec<Finding>,
}

impl Report {
    /// True when there is no error (warnings are allowed).
    pub fn is_ok(&self) -> bool {
        self.errors == 0
    }

    /// The findings of one check.
    pub fn of_check(&self, check: Check) -> impl Iterator<Item = &Finding> + '_ {
        self.findings.iter().filter(move |f| f.check == check)
    }
}

/// What [`validate`] does beyond the default checks.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct ValidateOptions {
    /// Decode every image fully (default: every image's signature and header, and a full
    /// decode of LeRobot's stats sample of each episode).
    pub deep: bool,
    /// The chunk dataset's source frame dataset, instead of the path its meta records.
    pub source: Option<PathBuf>,
}

/// Which kind of dataset is at `root`, from its meta file.
pub fn detect_kind(root: &Path) -> Option<DatasetKind> {
    if layout::join(root, crate::chunk::CHUNK_INFO_PATH).is_file() {
        Some(DatasetKind::Chunk)
    } else if layout::join(root, layout::INFO_PATH).is_file() {
        Some(DatasetKind::Frame)
    } else {
        None
    }
}

/// Validates the frame or chunk dataset at `root`. Problems are findings, never errors.
pub fn validate(root: &Path, options: &ValidateOptions) -> Report {
    let mut f = Findings::default();
    let kind = detect_kind(root);
    match kind {
        Some(DatasetKind::Frame) => frame::validate_frame(root, options, &mut f),
        Some(DatasetKind::Chunk) => chunk::validate_chunk(root, options, &mut f),
        None => f.error(
            Check::Layout,
            At::DATASET,
            format!(
                "{}: neither a frame dataset ({}) nor a chunk dataset ({})",
                root.display(),
                layout::INFO_PATH,
                crate::chunk::CHUNK_INFO_PATH
            ),
        ),
    }
    let findings = f.finish();
    Report {
        dataset: root.display().to_string(),
        kind,
        errors: findings
            .iter()
            .filter(|x| x.severity == Severity::Error)
            .count(),
        warnings: findings
            .iter()
            .filter(|x| x.severity == Severity::Warning)
            .count(),
        findings,
    }
}
