//! The model crate's error type.

/// Why a model could not be built, loaded or run.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    /// A tensor operation failed (shapes, devices).
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    /// The configuration does not fit together.
    #[error("model config: {0}")]
    Config(String),
    /// A weights file lacks a tensor the model needs.
    #[error("{file}: tensor `{name}` is missing")]
    MissingTensor {
        /// The file or folder read.
        file: String,
        /// Our name of the tensor.
        name: String,
    },
    /// A weights file holds a tensor the model has no place for.
    #[error("{file}: unknown tensor `{name}`")]
    UnknownTensor {
        /// The file read.
        file: String,
        /// The tensor's name in the file.
        name: String,
    },
    /// A tensor has the wrong shape.
    #[error("{file}: tensor `{name}` has shape {found:?}, expected {expected:?}")]
    Shape {
        /// The file read.
        file: String,
        /// The tensor.
        name: String,
        /// What the model needs.
        expected: Vec<usize>,
        /// What the file holds.
        found: Vec<usize>,
    },
    /// A weights folder or file could not be read or is not what it should be.
    #[error("{path}: {why}")]
    Weights {
        /// The path.
        path: String,
        /// What is wrong.
        why: String,
    },
    /// The tokenizer could not be loaded or used.
    #[error("tokenizer: {0}")]
    Tokenizer(String),
    /// Inputs given to the model or the objective are inconsistent.
    #[error("input: {0}")]
    Input(String),
}

/// The crate's result type.
pub type Result<T> = std::result::Result<T, ModelError>;
