//! The error type of the optimizer, loader and checkpoints (the config has its own,
//! [`ConfigError`](crate::ConfigError), which names the key and line).

use std::path::PathBuf;

/// A `Result` with [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;

/// Why an optimizer step, a batch or a checkpoint failed. Every variant names the file,
/// tensor, parameter or row concerned.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A file or folder could not be read or written.
    #[error("{path}: {cause}")]
    Io {
        /// The file or folder.
        path: PathBuf,
        /// The underlying error.
        cause: std::io::Error,
    },
    /// A file exists but its content is wrong (missing tensor, bad shape, bad JSON, …).
    #[error("{path}: {message}")]
    Format {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// A checkpoint folder lacks a file.
    #[error("{path}: missing (an incomplete or damaged checkpoint)")]
    Missing {
        /// The file that should be there.
        path: PathBuf,
    },
    /// A parameter is unusable: no gradient, duplicate or unsorted names, a shape that does
    /// not match the optimizer state.
    #[error("parameter {name:?}: {message}")]
    Param {
        /// The parameter name.
        name: String,
        /// What is wrong.
        message: String,
    },
    /// A candle operation failed.
    #[error("{context}: {cause}")]
    Candle {
        /// What was being done.
        context: String,
        /// candle's error.
        cause: candle_core::Error,
    },
    /// The chunk dataset could not be read.
    #[error(transparent)]
    Dataset(#[from] quovla_dataset::Error),
    /// A row of the chunk dataset is unusable (an image that does not decode, …).
    #[error("{path}: episode {episode}, frame {frame}: {message}")]
    Row {
        /// The data file.
        path: PathBuf,
        /// `episode_index` of the row.
        episode: i64,
        /// `frame_index` of the row.
        frame: i64,
        /// What is wrong.
        message: String,
    },
    /// Options that cannot work together (a camera the dataset lacks, fewer rows than a
    /// batch, …).
    #[error("{0}")]
    Options(String),
    /// The config is invalid.
    #[error(transparent)]
    Config(#[from] crate::config::ConfigError),
    /// The model could not be built, loaded or run.
    #[error(transparent)]
    Model(#[from] quovla_model::ModelError),
    /// Norm stats could not be applied.
    #[error("norm stats: {0}")]
    Stats(quovla_stats::StatsError),
}

impl From<quovla_stats::StatsError> for Error {
    fn from(e: quovla_stats::StatsError) -> Self {
        Error::Stats(e)
    }
}

impl From<quovla_atomic::AtomicError> for Error {
    fn from(e: quovla_atomic::AtomicError) -> Self {
        match e {
            quovla_atomic::AtomicError::Io { path, source } => Error::Io {
                path,
                cause: source,
            },
            other => Error::Options(other.to_string()),
        }
    }
}

impl Error {
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Error {
        Error::Io {
            path: path.into(),
            cause: source,
        }
    }

    pub(crate) fn format(path: impl Into<PathBuf>, message: impl Into<String>) -> Error {
        Error::Format {
            path: path.into(),
            message: message.into(),
        }
    }

    pub(crate) fn param(name: impl Into<String>, message: impl Into<String>) -> Error {
        Error::Param {
            name: name.into(),
            message: message.into(),
        }
    }
}

/// Adds a context to candle errors.
pub(crate) trait CandleExt<T> {
    fn ctx(self, context: impl FnOnce() -> String) -> Result<T>;
}

impl<T> CandleExt<T> for candle_core::Result<T> {
    fn ctx(self, context: impl FnOnce() -> String) -> Result<T> {
        self.map_err(|source| Error::Candle {
            context: context(),
            cause: source,
        })
    }
}
