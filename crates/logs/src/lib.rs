//! One message stream over every robot log format quovla reads.
//!
//! `quovla-logs` opens MCAP files, ROS1 bags (v2.0) and ROS2 bags (sqlite3 `.db3` or `.mcap`
//! storage, split files, per-file or per-message zstd) and yields their messages in log-time
//! order as [`Message`]s that carry their [`Channel`] (topic, type, encoding and the message
//! definition embedded in the log). A [`Decoder`] turns a payload into a dynamic value tree with
//! `quovla-rosmsg`, from those embedded definitions, so no ROS install is needed.
//!
//! Reading streams: memory is bounded by the chunks (or split files) that overlap in time, not
//! by the size of the log, and payloads are shared slices of the decompressed chunk.
//! Damaged input gives a [`LogError`] that names the file and the offset; messages read before
//! the damage are still delivered (an honest partial read), never more than the file holds.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

mod decode;
mod error;
mod mcap_reader;
mod merge;
mod ros1;
mod ros2;
mod source;
pub mod summary;

pub use decode::Decoder;
pub use error::LogError;
pub use quovla_rosmsg::Value;
pub use source::{ByteSource, FileSource, MemorySource};
pub use summary::{summarize, LogSummary, TopicSummary};

/// The container format of a log.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum LogFormat {
    /// A standalone MCAP file.
    Mcap,
    /// A ROS1 bag, format 2.0.
    Ros1,
    /// A ROS2 bag with sqlite3 storage.
    Ros2Sqlite3,
    /// A ROS2 bag with mcap storage.
    Ros2Mcap,
}

impl LogFormat {
    /// The name used in `inspect --json`.
    pub fn as_str(self) -> &'static str {
        match self {
            LogFormat::Mcap => "mcap",
            LogFormat::Ros1 => "ros1",
            LogFormat::Ros2Sqlite3 => "ros2-sqlite3",
            LogFormat::Ros2Mcap => "ros2-mcap",
        }
    }
}

impl std::fmt::Display for LogFormat {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// A message definition as the log embeds it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SchemaText {
    /// The type it defines, as the log names it.
    pub name: String,
    /// `ros1msg`, `ros2msg`, `ros2idl`, `jsonschema`, …; empty when the log gave none.
    pub encoding: String,
    /// The definition text.
    pub text: String,
}

/// A stream of messages of one type on one topic (an MCAP channel, a ROS1 connection, a ROS2
/// topic).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Channel {
    /// Id unique inside one log (MCAP channel id, ROS1 connection id, ROS2 topic id).
    pub id: u64,
    /// The topic name.
    pub topic: String,
    /// The message type as the log names it (`sensor_msgs/msg/JointState`, ROS1 `sensor_msgs/JointState`).
    pub message_type: String,
    /// The payload encoding: `ros1`, `cdr`, `json`, …
    pub message_encoding: String,
    /// The embedded definition, when the log has one.
    pub schema: Option<Arc<SchemaText>>,
    /// Format-specific metadata (ROS1 `callerid`/`latching`, ROS2 QoS, MCAP channel metadata).
    pub metadata: BTreeMap<String, String>,
}

impl Channel {
    /// Whether the publisher latched this topic (ROS1 `latching=1`).
    pub fn is_latched(&self) -> bool {
        self.metadata.get("latching").is_some_and(|v| v == "1")
    }
}

/// One message of a log.
#[derive(Debug, Clone)]
pub struct Message {
    /// Where it was published.
    pub channel: Arc<Channel>,
    /// Log (receive) time, ns since the Unix epoch.
    pub log_time_ns: u64,
    /// Publish time when the format records one, else the log time.
    pub publish_time_ns: u64,
    /// The serialized payload, a shared slice of the decompressed chunk.
    pub data: bytes::Bytes,
}

impl merge::Timed for Message {
    fn time_ns(&self) -> u64 {
        self.log_time_ns
    }
}

/// How to open logs.
#[derive(Debug, Clone)]
pub struct OpenOptions {
    /// Folders of `.msg` files for bags that embed no definitions (ROS2 Foxy/Galactic).
    pub msg_path: Vec<PathBuf>,
    /// The largest record (or chunk) we accept; larger ones are reported as damage instead of
    /// being allocated.
    pub record_length_limit: u64,
}

impl Default for OpenOptions {
    fn default() -> Self {
        Self {
            msg_path: Vec::new(),
            record_length_limit: 4 << 30,
        }
    }
}

/// Facts about a log beyond its messages, for `inspect`.
#[derive(Debug, Clone, Default)]
pub struct LogDetails {
    /// Storage files read (one for most logs, several for split ROS2 bags).
    pub files: Vec<PathBuf>,
    /// Chunk compression formats and how many chunks use each (`none` for uncompressed).
    pub compression: BTreeMap<String, u64>,
    /// Number of chunks.
    pub chunk_count: u64,
    /// Whether an index/summary was used; `false` means the file was scanned linearly.
    pub indexed: bool,
    /// Why the index was not used, when there was one and it was damaged.
    pub index_problem: Option<String>,
    /// MCAP profile (`ros1`, `ros2`, …) or ROS2 distro.
    pub profile: Option<String>,
    /// The library that wrote the file, when recorded.
    pub library: Option<String>,
    /// MCAP attachments.
    pub attachments: Vec<AttachmentInfo>,
    /// MCAP metadata records and ROS2 `custom_data`.
    pub metadata: Vec<MetadataInfo>,
}

/// An MCAP attachment (listed, not read).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct AttachmentInfo {
    /// Its name.
    pub name: String,
    /// Its media type.
    pub media_type: String,
    /// Size of its data in bytes.
    pub size: u64,
    /// Log time, ns.
    pub log_time_ns: u64,
}

/// A named map of strings (an MCAP metadata record).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct MetadataInfo {
    /// Its name.
    pub name: String,
    /// Its entries.
    pub entries: BTreeMap<String, String>,
}

/// The messages of a log in log-time order. Damage yields an `Err` after the messages read
/// before it; the stream then ends.
pub type MessageStream<'a> = Box<dyn Iterator<Item = Result<Message, LogError>> + Send + 'a>;

enum Inner {
    Mcap(mcap_reader::McapLog),
    Ros1(ros1::Ros1Log),
    Ros2(ros2::Ros2Bag),
}

/// An opened log.
pub struct Log {
    path: PathBuf,
    format: LogFormat,
    inner: Inner,
}

/// Opens a log with default options; see [`open_with`].
pub fn open(path: &Path) -> Result<Log, LogError> {
    open_with(path, &OpenOptions::default())
}

/// Opens an `.mcap` file, a ROS1 `.bag`, a ROS2 bag folder (with `metadata.yaml`) or one
/// `.db3`/`.mcap` storage file. The format is recognised by content (magic bytes), not by the
/// file name.
pub fn open_with(path: &Path, options: &OpenOptions) -> Result<Log, LogError> {
    let meta = std::fs::metadata(path).map_err(error::io_error(path))?;
    if meta.is_dir() {
        let bag = ros2::Ros2Bag::open_folder(path, options)?;
        return Ok(Log {
            path: path.to_path_buf(),
            format: bag.format(),
            inner: Inner::Ros2(bag),
        });
    }
    let source = FileSource::open(path).map_err(error::io_error(path))?;
    let mut magic = [0u8; 16];
    let n = (source.len() as usize).min(magic.len());
    source
        .read_exact_at(&mut magic[..n], 0)
        .map_err(error::io_error(path))?;
    let magic = &magic[..n];
    if magic.starts_with(mcap_reader::MAGIC) {
        // A storage file inside a ROS2 bag folder is still an MCAP file: read it as one, but
        // name the format after the bag it belongs to.
        let in_bag = ros2::is_storage_file_of_bag(path);
        let log = mcap_reader::McapLog::open(path, Arc::new(source), options)?;
        return Ok(Log {
            path: path.to_path_buf(),
            format: if in_bag {
                LogFormat::Ros2Mcap
            } else {
                LogFormat::Mcap
            },
            inner: Inner::Mcap(log),
        });
    }
    if magic.starts_with(b"#ROSBAG V") {
        let log = ros1::Ros1Log::open(path, options)?;
        return Ok(Log {
            path: path.to_path_buf(),
            format: LogFormat::Ros1,
            inner: Inner::Ros1(log),
        });
    }
    if magic.starts_with(b"SQLite format 3\0") {
        let bag = ros2::Ros2Bag::open_db3(path, options)?;
        return Ok(Log {
            path: path.to_path_buf(),
            format: LogFormat::Ros2Sqlite3,
            inner: Inner::Ros2(bag),
        });
    }
    if magic.starts_with(&[0x28, 0xb5, 0x2f, 0xfd]) {
        return Err(LogError::UnknownFormat {
            path: path.to_path_buf(),
            reason: "a zstd-compressed file; open the ROS2 bag folder that lists it instead".into(),
        });
    }
    Err(LogError::UnknownFormat {
        path: path.to_path_buf(),
        reason: if magic.is_empty() {
            "the file is empty".into()
        } else {
            "no MCAP, ROS bag or SQLite magic bytes at its start".into()
        },
    })
}

impl Log {
    /// Reads an MCAP file from any byte source (for example bytes in memory); `name` is what
    /// errors call it.
    pub fn from_mcap_source(
        name: &Path,
        source: Arc<dyn ByteSource>,
        options: &OpenOptions,
    ) -> Result<Log, LogError> {
        let log = mcap_reader::McapLog::open(name, source, options)?;
        Ok(Log {
            path: name.to_path_buf(),
            format: LogFormat::Mcap,
            inner: Inner::Mcap(log),
        })
    }

    /// The path it was opened from.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Its format.
    pub fn format(&self) -> LogFormat {
        self.format
    }

    /// The channels known before reading messages (an MCAP file may define more inside its
    /// chunks; those appear on the messages).
    pub fn channels(&self) -> Vec<Arc<Channel>> {
        match &self.inner {
            Inner::Mcap(log) => log.channels(),
            Inner::Ros1(log) => log.channels(),
            Inner::Ros2(bag) => bag.channels(),
        }
    }

    /// Format facts for `inspect`.
    pub fn details(&self) -> LogDetails {
        match &self.inner {
            Inner::Mcap(log) => log.details(),
            Inner::Ros1(log) => log.details(),
            Inner::Ros2(bag) => bag.details(),
        }
    }

    /// All messages in log-time order.
    pub fn messages(&self) -> Result<MessageStream<'_>, LogError> {
        self.messages_on(None)
    }

    /// The messages of the given topics (all when `None`) in log-time order. Chunks or files
    /// without any of them are skipped unread where the index allows.
    pub fn messages_on(
        &self,
        topics: Option<&std::collections::HashSet<String>>,
    ) -> Result<MessageStream<'_>, LogError> {
        match &self.inner {
            Inner::Mcap(log) => log.messages(topics),
            Inner::Ros1(log) => log.messages(topics),
            Inner::Ros2(bag) => bag.messages(topics),
        }
    }
}
