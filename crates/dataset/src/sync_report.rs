//! The sync report a conversion leaves inside its dataset (`meta/quovla/sync_report.json`,
//! which LeRobot ignores): one entry per kept episode, with its dataset `episode_index`, and
//! one per episode or log a `skip` policy dropped. [`crate::merge`] carries it over from the
//! shards, renumbered.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// Where the sync report lives inside a dataset.
pub const SYNC_REPORT_PATH: &str = "meta/quovla/sync_report.json";

/// The sync report file: each entry is the extractor's report as JSON.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct SyncReportFile {
    /// Kept episodes, in dataset order, each with its `episode_index`.
    pub episodes: Vec<serde_json::Value>,
    /// Episodes and whole logs that were skipped, with the reason.
    pub skipped: Vec<serde_json::Value>,
}

impl SyncReportFile {
    /// Writes the report into the dataset folder `root` (pretty JSON, synced).
    pub fn write(&self, root: &Path) -> Result<()> {
        let path = root.join(SYNC_REPORT_PATH);
        let mut text = serde_json::to_vec_pretty(self).map_err(|source| Error::Json {
            path: path.clone(),
            cause: source,
        })?;
        text.push(b'\n');
        Ok(quovla_atomic::write_synced(&path, &text)?)
    }

    /// The report of the dataset at `root`; an empty one if it has none (a dataset another
    /// tool wrote, or a conversion that predates the report).
    pub fn read(root: &Path) -> Result<SyncReportFile> {
        let path = root.join(SYNC_REPORT_PATH);
        match std::fs::read(&path) {
            Ok(bytes) => serde_json::from_slice(&bytes).map_err(|source| Error::Json {
                path,
                cause: source,
            }),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(SyncReportFile::default()),
            Err(e) => Err(Error::io(path, e)),
        }
    }
}
