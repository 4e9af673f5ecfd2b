//! [`ChunkOptions`]: what [`build_chunks`](super::build_chunks) is asked to build (horizon,
//! padding, split, stats, images, file size), with its defaults and its checks.

use super::error::ChunkError;
use super::split::DEFAULT_VAL_FRACTION;
use crate::layout;

/// Default number of actions per row (openpi's and π0.5's action horizon).
pub const DEFAULT_HORIZON: usize = 50;

/// Where the normalization stats come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum StatsSource {
    /// The frame dataset's `meta/stats.json` (q01/q99/mean/std of `observation.state`
    /// and `action`): "the dataset's stats", as openpi uses them.
    #[default]
    Stored,
    /// Recomputed exactly from the data files (nothing is written to the frame dataset);
    /// for a LeRobot dataset whose stored quantiles are per-episode estimates.
    Recompute,
}

impl StatsSource {
    /// `normalization.stats_origin` in `chunk_info.json`.
    pub(super) fn name(self) -> &'static str {
        match self {
            StatsSource::Stored => "stored",
            StatsSource::Recompute => "recomputed",
        }
    }
}

/// How [`build_chunks`](super::build_chunks) lays out the chunk dataset.
#[derive(Debug, Clone, PartialEq)]
pub struct ChunkOptions {
    /// Actions per row (default 50).
    pub horizon: usize,
    /// Width state and actions are zero-padded to (default 32).
    pub max_dim: usize,
    /// Replace an existing target (atomically, as the frame writer does).
    pub overwrite: bool,
    /// Share of episodes held out for validation, in `[0, 1)` (default 0.1).
    pub val_fraction: f64,
    /// Seed of the split (default 0).
    pub seed: u64,
    /// Stats to normalize with.
    pub stats: StatsSource,
    /// Copy the camera columns (default true).
    pub images: bool,
    /// Roll to a new data file once the current one reaches this size (MiB, default 100,
    /// LeRobot's data file size).
    pub data_files_size_in_mb: f64,
}

impl Default for ChunkOptions {
    fn default() -> Self {
        ChunkOptions {
            horizon: DEFAULT_HORIZON,
            max_dim: quovla_stats::DEFAULT_MAX_DIM,
            overwrite: false,
            val_fraction: DEFAULT_VAL_FRACTION,
            seed: 0,
            stats: StatsSource::Stored,
            images: true,
            data_files_size_in_mb: layout::DEFAULT_DATA_FILE_SIZE_IN_MB as f64,
        }
    }
}

impl ChunkOptions {
    /// Refuses options no chunk dataset can be built with, before any file is read. The
    /// widths must also fit Arrow's `i32` list sizes, with room for the nested lists.
    pub(super) fn check(&self) -> Result<(), ChunkError> {
        if self.horizon == 0 || self.horizon > i32::MAX as usize / 4 {
            return Err(ChunkError::Options(format!(
                "horizon {} must be at least 1",
                self.horizon
            )));
        }
        if self.max_dim == 0 || self.max_dim > i32::MAX as usize / 4 {
            return Err(ChunkError::Options(format!(
                "max_dim {} must be at least 1",
                self.max_dim
            )));
        }
        if !(self.val_fraction.is_finite() && (0.0..1.0).contains(&self.val_fraction)) {
            return Err(ChunkError::Options(format!(
                "val_fraction {} must be in [0, 1)",
                self.val_fraction
            )));
        }
        if !(self.data_files_size_in_mb.is_finite() && self.data_files_size_in_mb > 0.0) {
            return Err(ChunkError::Options(
                "data_files_size_in_mb must be positive".into(),
            ));
        }
        Ok(())
    }
}
