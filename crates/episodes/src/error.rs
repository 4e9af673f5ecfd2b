//! Typed errors: every variant names the file (or config source) and, where there is one, the
//! topic, the time or the key and line, and what was expected.

use std::path::PathBuf;

use crate::time::fmt_ns;

pub use quovla_config::ConfigError;

/// Why a log could not be turned into episodes.
#[derive(Debug, thiserror::Error)]
pub enum EpisodeError {
    /// The log could not be opened or read (damage, I/O, a missing or unparsable definition).
    #[error("{path}: {cause}")]
    Log {
        /// The log.
        path: PathBuf,
        /// The reader's error (boxed: it is large and errors travel by value).
        cause: Box<quovla_logs::LogError>,
    },
    /// A topic the config reads is not in the log (`on_error.missing_topic = "skip"` skips
    /// the log instead).
    #[error("{path}: topic {topic} ({role}) is not in this log; topics present: {present}")]
    MissingTopic {
        /// The log.
        path: PathBuf,
        /// The configured topic.
        topic: String,
        /// What the config uses it for (`camera main`, `state.parts[0]`, …).
        role: String,
        /// The log's topics, comma-separated.
        present: String,
    },
    /// A topic has a message type the config cannot use there.
    #[error("{path}: topic {topic} ({role}) has type {found}; expected {expected}")]
    WrongType {
        /// The log.
        path: PathBuf,
        /// The topic.
        topic: String,
        /// What the config uses it for.
        role: String,
        /// The type the log gives.
        found: String,
        /// What would work.
        expected: String,
    },
    /// A configured field path does not exist in (or does not fit) the topic's message
    /// definition.
    #[error("{path}: topic {topic}, {role}: {message}")]
    FieldPath {
        /// The log.
        path: PathBuf,
        /// The topic and its message type (`/joint_states (sensor_msgs/msg/JointState)`).
        topic: String,
        /// What the config uses it for.
        role: String,
        /// The configured path and what the schema says about it (``field path `dta`: …``).
        message: String,
    },
    /// A message could not be decoded with its definition (a damaged payload).
    #[error("{path}: {cause}")]
    Decode {
        /// The log.
        path: PathBuf,
        /// The decoder's error (names topic, type and time).
        cause: Box<quovla_logs::LogError>,
    },
    /// A frame between two complete frames had a stream older than its `max_age`
    /// (`on_error.stale = "error"`).
    #[error(
        "{path}: episode {episode}: frame at {}: stream {stream} (topic {topic}) is stale: {} \
         (max_age {}); set a larger max_age or on_error.stale = \"skip\"",
        fmt_ns(*frame_ns), age_ns.map_or("no message yet".into(), fmt_secs), fmt_secs(*max_age_ns)
    )]
    Stale {
        /// The log.
        path: PathBuf,
        /// Episode index in the log.
        episode: usize,
        /// The stream's name (`camera main`, `state.parts[0]`).
        stream: String,
        /// Its topic.
        topic: String,
        /// The frame time, ns.
        frame_ns: u64,
        /// How old the stream's latest message was, ns, if it had one.
        age_ns: Option<u64>,
        /// The bound.
        max_age_ns: u64,
    },
    /// An image could not be decoded or converted (`on_error.corrupt_image`).
    #[error("{path}: topic {topic}, image at {}: {cause}", fmt_ns(*log_time_ns))]
    CorruptImage {
        /// The log.
        path: PathBuf,
        /// The camera topic.
        topic: String,
        /// The message's log time.
        log_time_ns: u64,
        /// What is wrong with it.
        cause: crate::image::ImageError,
    },
    /// A NaN or infinite value in a state or action dimension (`on_error.non_finite`).
    #[error("{path}: topic {topic}, message at {}: `{dimension}` is {value}", fmt_ns(*log_time_ns))]
    NonFinite {
        /// The log.
        path: PathBuf,
        /// The topic.
        topic: String,
        /// The message's log time.
        log_time_ns: u64,
        /// The dimension's name.
        dimension: String,
        /// The value (`NaN`, `inf`).
        value: f64,
    },
    /// A message lacks the configured elements: a slice beyond the array, a joint name that is
    /// missing, arrays of different lengths, an image whose size changed
    /// (`on_error.length_change`).
    #[error("{path}: topic {topic}, message at {}: {detail}", fmt_ns(*log_time_ns))]
    LengthChange {
        /// The log.
        path: PathBuf,
        /// The topic.
        topic: String,
        /// The message's log time.
        log_time_ns: u64,
        /// What changed.
        detail: String,
    },
    /// A stream's time went backwards beyond what the reorder window absorbs
    /// (`on_error.time_backwards`).
    #[error("{path}: topic {topic}, message at {}: {detail}", fmt_ns(*log_time_ns))]
    TimeBackwards {
        /// The log.
        path: PathBuf,
        /// The topic.
        topic: String,
        /// The message's log time.
        log_time_ns: u64,
        /// What went backwards, and by how much.
        detail: String,
    },
    /// A header stamp cannot be used as a time (zero or negative: the publisher does not fill
    /// it).
    #[error(
        "{path}: topic {topic}, message at {}: header.stamp is {stamp}, which is not a time; \
         the publisher does not fill it: use time = \"log\" for this stream",
        fmt_ns(*log_time_ns)
    )]
    BadStamp {
        /// The log.
        path: PathBuf,
        /// The topic.
        topic: String,
        /// The message's log time.
        log_time_ns: u64,
        /// The stamp as found.
        stamp: String,
    },
    /// An episode has no complete frame (or fewer than `episodes.min_frames`)
    /// (`on_error.empty_episode`).
    #[error(
        "{path}: episode {episode} ({} .. {}): {frames} complete frame(s), fewer than the {min_frames} \
         required; {why}",
        fmt_ns(*start_ns), fmt_ns(*end_ns)
    )]
    EmptyEpisode {
        /// The log.
        path: PathBuf,
        /// Episode index in the log.
        episode: usize,
        /// Start of the episode's span, log time.
        start_ns: u64,
        /// End of the episode's span, log time.
        end_ns: u64,
        /// Complete frames it had.
        frames: usize,
        /// `episodes.min_frames`.
        min_frames: usize,
        /// The drop counts, or which stream never had a message.
        why: String,
    },
    /// No task source gave a text for an episode (`on_error.missing_task`).
    #[error("{path}: episode {episode}: no task prompt: {why}")]
    NoTask {
        /// The log.
        path: PathBuf,
        /// Episode index in the log.
        episode: usize,
        /// Which sources were tried.
        why: String,
    },
    /// A streaming extraction's consumer stopped taking episodes (it failed, or has what it
    /// needs); the extraction stopped too.
    #[error("{path}: extraction stopped: nothing takes its episodes any more")]
    Stopped {
        /// The log.
        path: PathBuf,
    },
    /// An invariant of the extraction itself broke: a bug in quovla, not a problem of the log
    /// or the config (reported as an error rather than a panic, DESIGN §2).
    #[error(
        "{path}: internal error in episode extraction ({what}); this is a quovla bug, not damage \
         in the log: please report it"
    )]
    Internal {
        /// The log being extracted when it happened.
        path: PathBuf,
        /// Which invariant broke.
        what: &'static str,
    },
}

/// `0.412 s`, for ages and bounds in messages.
pub(crate) fn fmt_secs(ns: u64) -> String {
    format!("{:.3} s", ns as f64 * 1e-9)
}
