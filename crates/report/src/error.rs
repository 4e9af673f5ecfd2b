//! The report's errors.

use std::path::PathBuf;

/// What can go wrong building or writing a report.
#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    /// The argument is none of the three things a report describes.
    #[error(
        "{0}: not a frame dataset (meta/info.json), a chunk dataset (meta/chunk_info.json) \
         or a training run (metrics.jsonl)"
    )]
    Unrecognized(PathBuf),
    /// The argument does not exist or is not a folder.
    #[error("{path}: {message}")]
    NotAFolder {
        /// The argument.
        path: PathBuf,
        /// Why.
        message: String,
    },
    /// A dataset could not be read (its own error names the file).
    #[error("reading the dataset")]
    Dataset(#[source] quovla_dataset::Error),
    /// A file of a training run could not be read or makes no sense.
    #[error("{path}: {message}")]
    Run {
        /// The file.
        path: PathBuf,
        /// What is wrong, with the line where one is at fault.
        message: String,
    },
    /// A plot could not be drawn (a plotters error).
    #[error("drawing the plot {name}: {message}")]
    Plot {
        /// The figure.
        name: String,
        /// plotters' message.
        message: String,
    },
    /// A picture could not be decoded, resized or encoded.
    #[error("{what}")]
    Image {
        /// Which picture.
        what: String,
        /// The image crate's error.
        #[source]
        source: quovla_image::ImageError,
    },
    /// Writing the page or its PNGs failed.
    #[error("writing the report")]
    Write(#[source] quovla_atomic::AtomicError),
    /// The output path cannot take a report.
    #[error("{path}: {message}")]
    Output {
        /// The output path.
        path: PathBuf,
        /// Why.
        message: String,
    },
}

/// Results of this crate.
pub type Result<T> = std::result::Result<T, ReportError>;
