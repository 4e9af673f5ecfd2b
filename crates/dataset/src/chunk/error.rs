//! [`ChunkError`]: why [`build_chunks`](super::build_chunks) refused or failed, in words that
//! say what to change (a flag, `quovla stats`) where there is something to change.

use std::path::PathBuf;

use crate::error::Error;

/// Why a chunk dataset could not be built.
#[derive(Debug, thiserror::Error)]
pub enum ChunkError {
    /// Reading the frame dataset or writing the chunk dataset failed.
    #[error(transparent)]
    Dataset(#[from] Error),
    /// The frame dataset lacks a feature the chunk dataset needs.
    #[error("the frame dataset has no {0:?} feature (a float vector); a chunk dataset needs observation.state and action")]
    MissingFeature(String),
    /// A real dimension does not fit `max_dim`.
    #[error("{feature} has {dim} dimensions, more than max_dim {max_dim}: raise max_dim (--max-dim) to at least {dim}")]
    DimExceedsMax {
        /// `observation.state` or `action`.
        feature: String,
        /// Its dimension.
        dim: usize,
        /// The padded width asked for.
        max_dim: usize,
    },
    /// The dataset's stats cannot normalize a feature.
    #[error("{path}: no usable stats for {feature}: {message} (recompute them with `quovla stats`, or chunk with recomputed stats)")]
    Stats {
        /// The stats file.
        path: PathBuf,
        /// The feature.
        feature: String,
        /// What is missing or wrong.
        message: String,
    },
    /// Inconsistent options.
    #[error("invalid chunk options: {0}")]
    Options(String),
    /// NaN or ±inf in the frame data: it would poison the normalized rows.
    #[error("episode {episode}, {feature}, frame {frame}: value {value} is not finite")]
    NonFinite {
        /// Episode index.
        episode: u64,
        /// Feature key.
        feature: String,
        /// Frame within the episode.
        frame: usize,
        /// The value.
        value: f32,
    },
    /// A frame's `task_index` is not in the task table.
    #[error("episode {episode}, frame {frame}: task_index {task_index} is not in the task table ({tasks} tasks)")]
    Task {
        /// Episode index.
        episode: u64,
        /// Frame within the episode.
        frame: usize,
        /// The task index found.
        task_index: i64,
        /// Size of the task table.
        tasks: usize,
    },
}
