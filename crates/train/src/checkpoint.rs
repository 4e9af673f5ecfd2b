//! Checkpoint folders.

/// The folder under the run's `output` that holds the checkpoints.
pub const CHECKPOINTS_DIR: &str = "checkpoints";
