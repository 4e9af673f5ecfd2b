//! TOML configs with errors that point at the place: [`ConfigError`] names the file, the line
//! (and column) and the dotted key (`cameras[1].resize.width`) of what is wrong, for parse
//! errors too. Shared by the convert config (`quovla-episodes`) and the train config
//! (`quovla-train`), so both report a bad config the same way.

use std::path::PathBuf;

pub mod toml_location;

/// Why a config could not be loaded.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file could not be read.
    #[error("{path}: {cause}")]
    Io {
        /// The config file.
        path: PathBuf,
        /// The underlying error.
        cause: std::io::Error,
    },
    /// The text is not valid TOML, has an unknown key, a value of the wrong type, or lacks a
    /// required key (what toml/serde found).
    #[error("{source_name}:{line}:{column}: {message}")]
    Parse {
        /// What the config is called (its path, or the name the caller gave).
        source_name: String,
        /// 1-based line of the offending key or value (1 when toml gave no place).
        line: usize,
        /// 1-based column.
        column: usize,
        /// toml's message, which names the key (`unknown field `fsp``, `missing field `topic``).
        message: String,
    },
    /// The TOML is well-formed but a value is not allowed (out of range, inconsistent with
    /// another key, a bad field path).
    #[error("{source_name}:{line}: `{key}`: {message}")]
    Invalid {
        /// What the config is called.
        source_name: String,
        /// 1-based line of the key (0 when the config did not come from text).
        line: usize,
        /// The key, as a dotted path with array indexes (`cameras[1].resize.width`).
        key: String,
        /// What is wrong and what is expected.
        message: String,
    },
}
