//! Logs → a LeRobot v3.0 frame dataset: the pipeline behind `quovla convert`.
//!
//! [`Converter`] takes a convert config ([`quovla_episodes::ConvertConfig`]) and a list of
//! logs ([`expand_inputs`], optionally one [`Shard`] of them), extracts each log on its own
//! thread, a window of a few at a time (their image work on one rayon pool), and streams the
//! episodes to one [`quovla_dataset::DatasetWriter`], which writes them in input order while
//! the extraction goes on: the output does not depend on the thread count, and memory holds
//! a few episodes per log of the window. The dataset is built beside its target and renamed
//! into place only when complete; the config's `[chunk]` table then builds the chunk dataset.
//! Progress reaches the caller as [`ConvertEvent`]s; shards are joined by
//! [`quovla_dataset::merge`]. [`convert_to`] writes LeRobot v2.1 instead (`--lerobot-version
//! 2.1`: v3.0 in a staging folder, then [`quovla_dataset::export_v21`]).
//!
//! ```no_run
//! use quovla_convert::{expand_inputs, ConvertOptions, Converter};
//! # fn main() -> Result<(), Box<dyn std::error::Error>> {
//! let config = quovla_episodes::ConvertConfig::load("fixtures/convert.toml".as_ref())?;
//! let logs = expand_inputs(&["fixtures".into()])?;
//! let options = ConvertOptions { overwrite: true, ..ConvertOptions::default() };
//! let summary = Converter::new(&config, options)?.run(&logs, "out/dataset".as_ref(), |_| {})?;
//! println!("{} episodes, {} frames", summary.episodes, summary.frames);
//! # Ok(())
//! # }
//! ```

mod error;
mod inputs;
mod lerobot_version;
mod pipeline;
mod spec;

pub use error::ConvertError;
pub use inputs::{expand_inputs, Shard};
pub use lerobot_version::{convert_to, ConvertToError};
pub use pipeline::{chunk_target, ConvertEvent, ConvertOptions, ConvertSummary, Converter};
pub use spec::{dataset_episode, spec_from_config};
