//! `convert --lerobot-version 2.1`: the logs are converted to a LeRobot v3.0 dataset in a
//! staging folder beside the output (the one writer, its stats and sync report), which is
//! then exported to LeRobot v2.1 at the output ([`quovla_dataset::export_v21`], itself built
//! beside the output and renamed into place) and removed. A failure leaves the output as it
//! was.

use std::path::{Path, PathBuf};

use quovla_atomic::StagedDir;
use quovla_dataset::{export_v21, ExportOptions, LeRobotVersion};
use quovla_episodes::ConvertConfig;

use crate::{ConvertError, ConvertEvent, ConvertSummary, Converter};

/// Why a conversion to a given LeRobot version failed.
#[derive(Debug, thiserror::Error)]
pub enum ConvertToError {
    /// The conversion itself.
    #[error(transparent)]
    Convert(#[from] ConvertError),
    /// The staging folder beside the output could not be made (or the output exists).
    #[error("{}: preparing the staging folder", path.display())]
    Staging {
        /// The output.
        path: PathBuf,
        /// Why.
        #[source]
        source: quovla_atomic::AtomicError,
    },
    /// The v3.0 dataset could not be written as v2.1.
    #[error("{}: writing the LeRobot v2.1 dataset", path.display())]
    Export {
        /// The output.
        path: PathBuf,
        /// Why.
        #[source]
        source: quovla_dataset::Error,
    },
    /// A `[chunk]` table with a v2.1 output: the chunk dataset is built from (and records)
    /// a v3.0 frame dataset.
    #[error(
        "the config's [chunk] table builds a chunk dataset from a LeRobot v3.0 dataset: with --lerobot-version 2.1 \
         remove it, or convert to 3.0 (with [chunk]) and write the v2.1 copy with `quovla export DATASET --lerobot-version 2.1`"
    )]
    ChunkTable,
}

/// Converts `logs` with `converter` (built from `config`) into a dataset of `version` at
/// `output`.
pub fn convert_to(
    converter: &Converter<'_>,
    config: &ConvertConfig,
    version: LeRobotVersion,
    logs: &[PathBuf],
    output: &Path,
    overwrite: bool,
    on_event: impl FnMut(ConvertEvent<'_>),
) -> Result<ConvertSummary, ConvertToError> {
    if version == LeRobotVersion::V30 {
        return Ok(converter.run(logs, output, on_event)?);
    }
    if config.spec().chunk.is_some() {
        return Err(ConvertToError::ChunkTable);
    }
    let staging =
        StagedDir::create(output, overwrite).map_err(|source| ConvertToError::Staging {
            path: output.to_path_buf(),
            source,
        })?;
    let v30 = staging.path().join("v3.0");
    let mut summary = converter.run(logs, &v30, on_event)?;
    export_v21(
        &v30,
        output,
        &ExportOptions {
            overwrite,
            ..ExportOptions::default()
        },
    )
    .map_err(|source| ConvertToError::Export {
        path: output.to_path_buf(),
        source,
    })?;
    // Dropping the staging folder removes the v3.0 dataset.
    drop(staging);
    summary.root = output.to_path_buf();
    Ok(summary)
}
