//! Typed errors. Every error that comes from a file names the file, so a user of a
//! damaged dataset knows which one to look at.

use std::path::PathBuf;

/// Everything that can go wrong writing or reading a dataset.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// An I/O error on a file or folder.
    #[error("{path}: {cause}")]
    Io {
        /// The file or folder.
        path: PathBuf,
        /// The underlying error.
        cause: std::io::Error,
    },
    /// The Parquet library rejected a file (truncated, corrupt, unsupported).
    #[error("{path}: parquet: {cause}")]
    Parquet {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        cause: parquet::errors::ParquetError,
    },
    /// Arrow rejected a batch or schema.
    #[error("{path}: arrow: {cause}")]
    Arrow {
        /// The file being written or read.
        path: PathBuf,
        /// The underlying error.
        cause: arrow_schema::ArrowError,
    },
    /// A JSON file does not parse or does not have the expected shape.
    #[error("{path}: invalid JSON: {cause}")]
    Json {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        cause: serde_json::Error,
    },
    /// A file parses but its content is not what the layout requires.
    #[error("{path}: {message}")]
    Format {
        /// The file.
        path: PathBuf,
        /// What was expected and what was found.
        message: String,
    },
    /// The target of [`crate::DatasetWriter::create`] exists and `overwrite` is off.
    #[error("{0}: target exists (set overwrite to replace it)")]
    TargetExists(PathBuf),
    /// The dataset spec or write options are inconsistent.
    #[error("invalid dataset spec: {0}")]
    Spec(String),
    /// An episode handed to the writer does not fit the spec.
    #[error("episode {episode}: {message}")]
    Episode {
        /// Index the episode would have had.
        episode: u64,
        /// What is wrong.
        message: String,
    },
    /// An image of an episode could not be decoded (needed for the image stats).
    #[error("episode {episode}, {camera}, frame {frame}: {message}")]
    Image {
        /// Index the episode would have had.
        episode: u64,
        /// Feature key of the camera.
        camera: String,
        /// Frame index within the episode.
        frame: usize,
        /// What is wrong.
        message: String,
    },
    /// A video file could not be written, read or decoded (the error names the file).
    #[error(transparent)]
    Video(Box<quovla_video::VideoError>),
    /// An episode's frames of a video feature could not be read (the cause names the file
    /// and, for a frame not found, the timestamp).
    #[error("episode {episode}, {key}: {cause}")]
    VideoEpisode {
        /// The episode.
        episode: u64,
        /// The video feature.
        key: String,
        /// What went wrong (printed, not a source).
        cause: Box<quovla_video::VideoError>,
    },
}

/// Result with this crate's [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;

impl Error {
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io {
            path: path.into(),
            cause: source,
        }
    }

    pub(crate) fn format(path: impl Into<PathBuf>, message: impl Into<String>) -> Self {
        Error::Format {
            path: path.into(),
            message: message.into(),
        }
    }

    pub(crate) fn parquet(path: impl Into<PathBuf>, source: parquet::errors::ParquetError) -> Self {
        Error::Parquet {
            path: path.into(),
            cause: source,
        }
    }

    pub(crate) fn arrow(path: impl Into<PathBuf>, source: arrow_schema::ArrowError) -> Self {
        Error::Arrow {
            path: path.into(),
            cause: source,
        }
    }
}

impl From<quovla_video::VideoError> for Error {
    fn from(e: quovla_video::VideoError) -> Self {
        Error::Video(Box::new(e))
    }
}

impl From<quovla_atomic::AtomicError> for Error {
    fn from(e: quovla_atomic::AtomicError) -> Self {
        match e {
            quovla_atomic::AtomicError::TargetExists(path) => Error::TargetExists(path),
            quovla_atomic::AtomicError::NoFileName(path) => {
                Error::Spec(format!("{}: target has no file name", path.display()))
            }
            quovla_atomic::AtomicError::Io { path, source } => Error::Io {
                path,
                cause: source,
            },
        }
    }
}
