//! What can go wrong with a video file or a codec.

use std::path::PathBuf;

/// Why a video could not be written, opened or decoded.
#[derive(Debug, thiserror::Error)]
pub enum VideoError {
    /// A file-system operation failed on `path`.
    #[error("{}: {cause}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The I/O error (printed, not a `source`: one line says it all).
        cause: std::io::Error,
    },
    /// The file is not an MP4 this reader can use: damaged, truncated, or a layout it does
    /// not support (named in `message`).
    #[error("{}: {message}", path.display())]
    Format {
        /// The file.
        path: PathBuf,
        /// What is wrong, and where.
        message: String,
    },
    /// The codec rejected a sample (corrupt data) or produced no frame for it.
    #[error("{}: decoding sample {sample} ({codec}): {message}", path.display())]
    Decode {
        /// The file.
        path: PathBuf,
        /// Index of the sample in decode order.
        sample: usize,
        /// The codec.
        codec: &'static str,
        /// What the decoder said.
        message: String,
    },
    /// No frame of the file is shown within the tolerance of an asked timestamp.
    #[error(
        "{}: no frame within {tolerance_s} s of timestamp {timestamp:.6} s (nearest frame at {nearest:.6} s)",
        path.display()
    )]
    Timestamp {
        /// The file.
        path: PathBuf,
        /// The asked timestamp, seconds from the file's start.
        timestamp: f64,
        /// The nearest frame's presentation time (NaN for a file without frames).
        nearest: f64,
        /// The tolerance applied.
        tolerance_s: f64,
    },
    /// The encoder failed or was given frames it cannot take.
    #[error("encoding {codec}: {message}")]
    Encode {
        /// The codec.
        codec: &'static str,
        /// What went wrong.
        message: String,
    },
}

impl VideoError {
    pub(crate) fn io(path: &std::path::Path, source: std::io::Error) -> Self {
        VideoError::Io {
            path: path.to_path_buf(),
            cause: source,
        }
    }

    pub(crate) fn format(path: &std::path::Path, message: impl Into<String>) -> Self {
        VideoError::Format {
            path: path.to_path_buf(),
            message: message.into(),
        }
    }
}
