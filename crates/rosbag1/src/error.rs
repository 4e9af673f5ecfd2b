//! Error type: every failure says where in the file it happened, in which
//! record, and what the reader expected to find there.

use std::{fmt, io, sync::Arc};

use crate::Compression;

/// Where in the bag something was found.
///
/// Records inside a chunk live in the chunk's *decompressed* data, which has
/// no file offset of its own, so those are named by the chunk's file offset
/// plus the offset inside the decompressed data.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum At {
    /// A byte offset from the start of the file.
    File(u64),
    /// A byte offset inside the decompressed data of a chunk.
    Chunk {
        /// File offset of the chunk record.
        chunk: u64,
        /// Offset inside the chunk's decompressed data.
        offset: u64,
    },
}

impl At {
    /// The file offset this location is in (for a location inside a chunk,
    /// the chunk record's offset).
    pub fn file_offset(&self) -> u64 {
        match *self {
            At::File(offset) => offset,
            At::Chunk { chunk, .. } => chunk,
        }
    }
}

impl fmt::Display for At {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match *self {
            At::File(offset) => write!(f, "offset {offset}"),
            At::Chunk { chunk, offset } => write!(
                f,
                "offset {offset} of the decompressed chunk at file offset {chunk}"
            ),
        }
    }
}

/// A record op code, as stored in the record header's `op` field.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct Op(pub u8);

impl Op {
    /// Message data record (0x02).
    pub const MESSAGE_DATA: Op = Op(0x02);
    /// Bag header record (0x03).
    pub const BAG_HEADER: Op = Op(0x03);
    /// Index data record (0x04).
    pub const INDEX_DATA: Op = Op(0x04);
    /// Chunk record (0x05).
    pub const CHUNK: Op = Op(0x05);
    /// Chunk info record (0x06).
    pub const CHUNK_INFO: Op = Op(0x06);
    /// Connection record (0x07).
    pub const CONNECTION: Op = Op(0x07);

    /// The record's name in the format description, or `"unknown"`.
    pub fn name(self) -> &'static str {
        match self {
            Op::MESSAGE_DATA => "message data",
            Op::BAG_HEADER => "bag header",
            Op::INDEX_DATA => "index data",
            Op::CHUNK => "chunk",
            Op::CHUNK_INFO => "chunk info",
            Op::CONNECTION => "connection",
            _ => "unknown",
        }
    }
}

impl fmt::Display for Op {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{} record (op 0x{:02x})", self.name(), self.0)
    }
}

/// Formats an optional op: before a record's `op` field has been read, the
/// record is only "a record".
fn rec(op: &Option<Op>) -> String {
    match op {
        Some(op) => op.to_string(),
        None => "record".to_owned(),
    }
}

/// Formats an optional op as " of the chunk record (op 0x05)", or nothing.
fn of_rec(op: &Option<Op>) -> String {
    match op {
        Some(op) => format!(" of the {op}"),
        None => String::new(),
    }
}

/// Everything that can go wrong reading a bag.
///
/// The error is `Clone` (I/O errors are shared behind an `Arc`) so a bag can
/// keep the damage found while opening it and still hand it out from
/// [`Bag::damage`](crate::Bag::damage) and from the message iterator.
#[derive(Debug, Clone, thiserror::Error)]
#[non_exhaustive]
pub enum Error {
    /// The file does not start with `#ROSBAG V`.
    #[error("not a ROS1 bag (bad magic)")]
    NotABag,
    /// A ROS bag of another version than 2.0 (e.g. 1.2).
    #[error("unsupported ROS bag version {version} (only 2.0 is supported)")]
    UnsupportedVersion {
        /// The version string found after `#ROSBAG V`.
        version: String,
    },
    /// The underlying reader failed.
    #[error("I/O error reading {what} at {at}: {cause}")]
    Io {
        /// Where the read started.
        at: At,
        /// What was being read.
        what: &'static str,
        /// The reader's error.
        cause: Arc<io::Error>,
    },
    /// The file (or a chunk's data) ends before something it declares.
    #[error(
        "truncated: {what}{} at {at} needs {needed} bytes, but only {available} remain",
        of_rec(.record)
    )]
    Truncated {
        /// Where the missing piece starts.
        at: At,
        /// The record it belongs to, once its op code is known.
        record: Option<Op>,
        /// What was being read.
        what: &'static str,
        /// Bytes needed.
        needed: u64,
        /// Bytes left in the file (or chunk).
        available: u64,
    },
    /// A declared length is over one of the reader's [`Limits`](crate::Limits).
    #[error("{what}{} at {at} is {len} bytes, over the limit of {limit}", of_rec(.record))]
    LimitExceeded {
        /// The record's offset.
        at: At,
        /// The record, once its op code is known.
        record: Option<Op>,
        /// Which length.
        what: &'static str,
        /// The declared length.
        len: u64,
        /// The limit.
        limit: u64,
    },
    /// A record does not have the shape the format requires.
    #[error("malformed {} at {at}: expected {expected}", rec(.record))]
    Malformed {
        /// The record's offset (or the offending field's).
        at: At,
        /// The record, once its op code is known.
        record: Option<Op>,
        /// What the format requires there, and what was found.
        expected: String,
    },
    /// A chunk names a compression other than `none`, `bz2` and `lz4`.
    #[error("unsupported compression `{name}` in the chunk record (op 0x05) at {at} (expected none, bz2 or lz4)")]
    UnsupportedCompression {
        /// The chunk record's offset.
        at: At,
        /// The compression name as written.
        name: String,
    },
    /// A chunk's compressed data could not be decompressed, or decompressed
    /// to more than its header declares.
    #[error("chunk record (op 0x05) at {at} ({compression}) is damaged: {reason}")]
    Decompress {
        /// The chunk record's offset.
        at: At,
        /// The chunk's compression.
        compression: Compression,
        /// The decompressor's complaint.
        reason: String,
    },
    /// A chunk's data is shorter than the uncompressed size its header declares.
    #[error(
        "chunk record (op 0x05) at {at} ({compression}) declares {declared} uncompressed bytes but holds {actual}"
    )]
    SizeMismatch {
        /// The chunk record's offset.
        at: At,
        /// The chunk's compression.
        compression: Compression,
        /// The `size` header field.
        declared: u64,
        /// What the data decompressed to.
        actual: u64,
    },
    /// A message names a connection id no connection record defines.
    #[error(
        "message data record (op 0x02) at {at} refers to connection {conn}, which has no connection record"
    )]
    UnknownConnection {
        /// The message data record's location.
        at: At,
        /// The connection id it names.
        conn: u32,
    },
    /// The index (chunk info or index data records) does not match what a
    /// chunk actually contains.
    #[error("the index disagrees with the chunk record (op 0x05) at {at}: {detail}")]
    IndexMismatch {
        /// The chunk record's offset.
        at: At,
        /// What differs.
        detail: String,
    },
}

impl Error {
    /// The file offset the error points at, if it points anywhere (for a
    /// location inside a chunk, the chunk record's offset).
    pub fn offset(&self) -> Option<u64> {
        match self {
            Error::NotABag | Error::UnsupportedVersion { .. } => None,
            Error::Io { at, .. }
            | Error::Truncated { at, .. }
            | Error::LimitExceeded { at, .. }
            | Error::Malformed { at, .. }
            | Error::UnsupportedCompression { at, .. }
            | Error::Decompress { at, .. }
            | Error::SizeMismatch { at, .. }
            | Error::UnknownConnection { at, .. }
            | Error::IndexMismatch { at, .. } => Some(at.file_offset()),
        }
    }

    pub(crate) fn malformed(at: At, record: Option<Op>, expected: impl Into<String>) -> Self {
        Error::Malformed {
            at,
            record,
            expected: expected.into(),
        }
    }

    pub(crate) fn io(at: At, what: &'static str, source: io::Error) -> Self {
        Error::Io {
            at,
            what,
            cause: Arc::new(source),
        }
    }
}
