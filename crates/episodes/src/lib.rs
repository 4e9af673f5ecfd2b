//! From robot logs to time-synced episodes.
//!
//! `quovla-episodes` owns everything between a log and an in-memory episode (DESIGN §3): the
//! convert config ([`ConvertConfig`], TOML, `schemas/convert.schema.json`), which maps topics
//! and message fields to the features `observation.state`, `action` and
//! `observation.images.<name>`; time sync at a fixed fps or at a reference topic's messages,
//! every stream sampled *as of* the frame time (never from the future, never older than its
//! `max_age`); episode cuts (one per log, markers, gaps); task prompts; and camera messages
//! turned into frames in parallel (decoded, resized with openpi's `resize_with_pad` and encoded
//! by `quovla-image`, re-exported as [`image`]). The ordered pipeline that writes a dataset from
//! many logs is `quovla-convert`.
//!
//! ```no_run
//! use quovla_episodes::{extract_episodes, ConvertConfig, ExtractOptions};
//! # fn main() -> Result<(), Box<dyn std::error::Error>> {
//! let config = ConvertConfig::load("fixtures/convert.toml".as_ref())?;
//! let features = config.features(); // set up the dataset writer before reading any log
//! # let _ = features;
//! for (episode, report) in extract_episodes(
//!     "fixtures/mcap/episode_000.mcap".as_ref(),
//!     &config,
//!     &ExtractOptions::default(),
//! )? {
//!     println!("{} frames of {:?}: {}", episode.len(), episode.task, serde_json::to_string(&report)?);
//! }
//! # Ok(())
//! # }
//! ```
//!
//! `docs/convert.md` documents the config and the sync semantics.

mod config;
mod episode;
mod error;
mod extract;
pub mod image;
mod select;
mod sync;
mod time;
pub use quovla_config::toml_location;

pub use config::{
    ActionSpec, CameraFormat, CameraPlan, CameraSpec, ChunkSpec, ConfigSpec, ConvertConfig, Derive,
    EpisodesSpec, FeatureSpec, Features, ImageFormat, ImagesSpec, MarkerWhen, OnErrorSpec,
    PartSpec, PngCompression, Policy, SizeSpec, StateSpec, SyncSpec, TaskFileSpec, TaskSpec,
    TimeSource, VideoCodecSpec, VideoOptions,
};
pub use episode::{DropRecord, Episode, EpisodeOutcome, LogExtraction, StreamReport, SyncReport};
pub use error::{ConfigError, EpisodeError};
pub use extract::{extract_episodes, extract_log, open, stream_episodes, ExtractOptions};
