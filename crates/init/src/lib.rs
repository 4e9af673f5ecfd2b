//! Drafts a convert config from robot logs: what `quovla init LOG...` writes.
//!
//! A newcomer's slowest step is the first config. [`survey`] reads every log's topics
//! (types, counts, rates, gaps: what `quovla inspect` prints) and the first message of each;
//! [`draft()`] picks the parts and writes a commented TOML config that `quovla convert` runs
//! as is:
//!
//! - every `sensor_msgs/Image` / `CompressedImage` topic in every log whose first image
//!   decodes is a camera (`resize` 224×224 by default);
//! - `sensor_msgs/JointState` topics are state parts by joint name; without one, numeric
//!   topics named like a pose or a state are;
//! - topics named like a command (`command`, `cmd`, `action`, `target`, `teleop`, …) are the
//!   action, else `derive = "next"`;
//! - a `std_msgs/String` topic named like a task (or a metadata key) is the prompt, else a
//!   placeholder text;
//! - `fps` is the slowest camera's rate; a stream slower than the default `max_age` allows
//!   gets its own.
//!
//! The choice of each is a comment beside it; the draft is parsed as a config before it is
//! returned.

mod draft;
mod survey;

use std::path::PathBuf;

pub use draft::{draft, Draft, DraftOptions};
pub use survey::{survey, Sample, Survey, TopicInfo};

/// Why no config could be drafted.
#[derive(Debug, thiserror::Error)]
pub enum InitError {
    /// No log was given.
    #[error("no logs given")]
    NoLogs,
    /// A log could not be opened or read (the reader's error names the file).
    #[error(transparent)]
    Log(#[from] quovla_logs::LogError),
    /// A log is damaged part way (the reader's words name the file).
    #[error("the log is damaged: {problem}")]
    Damaged {
        /// The log.
        path: PathBuf,
        /// What the reader found.
        problem: String,
    },
    /// A topic has another type in this log than in an earlier one.
    #[error("{}: topic {topic} is {here} here but {before} in an earlier log", path.display())]
    TypeDiffers {
        /// The log.
        path: PathBuf,
        /// The topic.
        topic: String,
        /// Its type here.
        here: String,
        /// Its type before.
        before: String,
    },
    /// The logs hold nothing a dataset could be made of.
    #[error("nothing to convert: {0}")]
    NothingToConvert(String),
    /// The draft did not parse as a config (a bug in the drafting).
    #[error("the drafted config is not valid (please report this): {0}")]
    Invalid(String),
}
