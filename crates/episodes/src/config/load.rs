//! A loaded, validated config ([`ConvertConfig`]): from TOML text, a file or a spec built in
//! code, with errors that name the source, the line and the key; and what the rest of the crate
//! and the writer read from it.

use std::path::Path;

use super::compile::compile;
use super::plan::{CameraPlan, Plan};
use super::spec::ConfigSpec;
use crate::error::ConfigError;
use crate::toml_location::{locate, parse_error};

/// A loaded, validated convert config.
#[derive(Debug, Clone)]
pub struct ConvertConfig {
    spec: ConfigSpec,
    pub(crate) plan: Plan,
}

impl ConvertConfig {
    /// Parses and validates TOML text; `source_name` is what errors call it (a path).
    pub fn from_toml_str(text: &str, source_name: &str) -> Result<ConvertConfig, ConfigError> {
        let spec: ConfigSpec =
            toml::from_str(text).map_err(|e| parse_error(text, source_name, &e))?;
        Self::build(spec, source_name, Some(text))
    }

    /// Reads and validates a TOML file.
    pub fn load(path: &Path) -> Result<ConvertConfig, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Io {
            path: path.to_path_buf(),
            cause: source,
        })?;
        Self::from_toml_str(&text, &path.display().to_string())
    }

    /// Validates a config built in code (errors carry no line).
    pub fn from_spec(spec: ConfigSpec) -> Result<ConvertConfig, ConfigError> {
        Self::build(spec, "<config>", None)
    }

    fn build(
        spec: ConfigSpec,
        source_name: &str,
        text: Option<&str>,
    ) -> Result<ConvertConfig, ConfigError> {
        let plan = compile(&spec).map_err(|(key, message)| ConfigError::Invalid {
            source_name: source_name.to_owned(),
            line: text.map(|t| locate(t, &key)).unwrap_or(0),
            key,
            message,
        })?;
        Ok(ConvertConfig { spec, plan })
    }

    /// The config as written (with defaults filled in).
    pub fn spec(&self) -> &ConfigSpec {
        &self.spec
    }

    /// Frames per second of the dataset.
    pub fn fps(&self) -> u32 {
        self.plan.fps
    }

    /// Names of the `observation.state` dimensions.
    pub fn state_names(&self) -> &[String] {
        &self.plan.state_names
    }

    /// Names of the `action` dimensions.
    pub fn action_names(&self) -> &[String] {
        &self.plan.action_names
    }

    /// The cameras, in config order (the order of [`Episode::images`](crate::Episode::images)).
    pub fn cameras(&self) -> &[CameraPlan] {
        &self.plan.cameras
    }
}
