//! The one error type of the log readers: every variant names the file, and where it can the
//! byte offset or record, and what was expected.

use std::path::PathBuf;
use std::sync::Arc;

/// Why a log could not be opened or read.
#[derive(Debug, thiserror::Error)]
pub enum LogError {
    /// The operating system refused a read.
    #[error("{path}: {cause}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        cause: std::io::Error,
    },
    /// The path is none of the formats we read.
    #[error(
        "{path}: not a robot log quovla can read ({reason}); expected an .mcap file, a ROS1 .bag, \
         a ROS2 bag folder with metadata.yaml, or its .db3/.mcap file"
    )]
    UnknownFormat {
        /// The path given.
        path: PathBuf,
        /// What was found instead.
        reason: String,
    },
    /// An MCAP file whose structure is damaged at a known place.
    #[error("{path}: MCAP record at byte offset {offset}: {message}")]
    McapStructure {
        /// The file.
        path: PathBuf,
        /// Offset of the offending record.
        offset: u64,
        /// What is wrong there.
        message: String,
    },
    /// The mcap crate rejected a record.
    #[error("{path}: MCAP {what} at byte offset {offset}: {cause}")]
    Mcap {
        /// The file.
        path: PathBuf,
        /// Offset of the record or chunk being read.
        offset: u64,
        /// Which record or chunk.
        what: String,
        /// The mcap crate's error.
        cause: mcap::McapError,
    },
    /// A ROS1 bag reading error.
    #[error("{path}: {cause}")]
    Ros1 {
        /// The file.
        path: PathBuf,
        /// The bag reader's error.
        cause: quovla_rosbag1::Error,
    },
    /// An SQLite error while reading a ROS2 `.db3` file.
    #[error("{path}: sqlite: {cause}")]
    Sqlite {
        /// The file.
        path: PathBuf,
        /// The SQLite error.
        cause: rusqlite::Error,
    },
    /// A ROS2 bag whose `metadata.yaml` or database content is not what rosbag2 writes.
    #[error("{path}: {message}")]
    Bag {
        /// The file (metadata.yaml or a storage file).
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// A message refers to a channel or connection that the log never defines.
    #[error("{path}: message at {location} refers to channel {channel}, which no channel record defines")]
    UnknownChannel {
        /// The file.
        path: PathBuf,
        /// The channel or connection id.
        channel: u64,
        /// Where the message is (offset, chunk).
        location: String,
    },
    /// A compressed payload or file could not be decompressed.
    #[error("{path}: {what}: {message}")]
    Decompress {
        /// The file.
        path: PathBuf,
        /// What was being decompressed.
        what: String,
        /// The decompressor's complaint.
        message: String,
    },
    /// A topic's message definition is missing or cannot be parsed.
    #[error("topic {topic} ({message_type}): {cause}")]
    Definition {
        /// The topic.
        topic: String,
        /// Its message type.
        message_type: String,
        /// What is wrong with the definition.
        cause: Arc<quovla_rosmsg::DefinitionError>,
    },
    /// A topic has no embedded definition and no `--msg-path` was given.
    #[error(
        "topic {topic}: the log embeds no definition of {message_type} (ROS2 Foxy/Galactic bags carry none); \
         pass --msg-path DIR with a folder of .msg files (DIR/pkg/msg/Type.msg)"
    )]
    MissingDefinition {
        /// The topic.
        topic: String,
        /// Its message type.
        message_type: String,
    },
    /// A payload does not match its definition.
    #[error("topic {topic} ({message_type}), message at {log_time_ns} ns: {cause}")]
    Decode {
        /// The topic.
        topic: String,
        /// Its message type.
        message_type: String,
        /// The message's log time.
        log_time_ns: u64,
        /// What the decoder found.
        cause: quovla_rosmsg::DecodeError,
    },
}

pub(crate) fn io_error(path: &std::path::Path) -> impl FnOnce(std::io::Error) -> LogError + '_ {
    move |source| LogError::Io {
        path: path.to_path_buf(),
        cause: source,
    }
}
