//! MCAP files: the layout (chunks and runs of loose messages with their time ranges) comes from
//! the summary section when it is present and consistent with the file ([`summary_index`]),
//! else from a linear walk over the record headers ([`record_walk`]); messages are then read one
//! segment at a time ([`message_stream`], [`chunk`]: record-length limit, chunk CRCs checked
//! before any record of the chunk is used) and merged into log-time order.
//!
//! No record body reaches `mcap::parse_record` (directly, or through the `SummaryReader`) before
//! [`check_record`] has checked it: the mcap crate reserves a string's declared `u32` length
//! before reading it, so an unchecked 100-byte record could ask for 4 GiB.
//!
//! This module holds the opened file ([`McapLog`]) and the record access every part shares.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use mcap::records::op;

use crate::source::{read_vec_at, ByteSource};
use crate::{Channel, LogDetails, LogError, OpenOptions};

mod chunk;
mod message_stream;
mod record_check;
mod record_walk;
mod registry;
mod summary_index;
#[cfg(test)]
mod testing;

use record_check::check_record;
use registry::Registry;

/// The 8 bytes every MCAP file starts and ends with.
pub(crate) const MAGIC: &[u8] = b"\x89MCAP0\r\n";

/// Loose (unchunked) message records are grouped into segments of at most this many bytes, so
/// that an unchunked file is still read in bounded memory.
const LOOSE_SEGMENT_BYTES: u64 = 8 << 20;

/// The part of a record that says what it is: opcode (1) + length (8).
const RECORD_PREFIX: u64 = 9;

/// A piece of the file read as one batch: one chunk record, or a run of loose message records.
#[derive(Debug, Clone)]
struct Segment {
    offset: u64,
    length: u64,
    start_ns: u64,
    /// Channels with messages in it, when the index says so (to skip it for a topic filter).
    channel_ids: Option<Vec<u16>>,
    /// A run of unchunked message records (rather than one chunk record).
    loose: bool,
}

/// An opened MCAP file.
pub(crate) struct McapLog {
    path: PathBuf,
    source: Arc<dyn ByteSource>,
    limit: usize,
    segments: Vec<Segment>,
    registry: Registry,
    details: LogDetails,
    /// Damage found while walking the file: reported after the messages before it.
    trailing_error: Option<Arc<LogError>>,
}

impl McapLog {
    /// Checks the magic, reads the header, then takes the layout from the summary, or from a
    /// walk when there is none (or it is damaged: `index_problem` then says why).
    pub(crate) fn open(
        path: &Path,
        source: Arc<dyn ByteSource>,
        options: &OpenOptions,
    ) -> Result<Self, LogError> {
        let limit = usize::try_from(options.record_length_limit).unwrap_or(usize::MAX);
        let mut log = McapLog {
            path: path.to_path_buf(),
            source,
            limit,
            segments: Vec::new(),
            registry: Registry::default(),
            details: LogDetails {
                files: vec![path.to_path_buf()],
                ..LogDetails::default()
            },
            trailing_error: None,
        };
        let mut magic = [0u8; 8];
        if log.source.len() < 8
            || log.source.read_exact_at(&mut magic, 0).is_err()
            || magic != MAGIC
        {
            return Err(LogError::UnknownFormat {
                path: path.to_path_buf(),
                reason: "no MCAP magic".into(),
            });
        }
        log.read_header()?;
        match log.read_summary() {
            Ok(true) => {}
            Ok(false) => log.walk()?,
            Err(problem) => {
                log.details.index_problem = Some(problem);
                log.walk()?;
            }
        }
        log.segments
            .sort_by_key(|segment| (segment.start_ns, segment.offset));
        Ok(log)
    }

    fn structure_error(&self, offset: u64, message: String) -> LogError {
        LogError::McapStructure {
            path: self.path.clone(),
            offset,
            message,
        }
    }

    fn mcap_error(&self, offset: u64, what: &str, source: mcap::McapError) -> LogError {
        LogError::Mcap {
            path: self.path.clone(),
            offset,
            what: what.to_string(),
            cause: source,
        }
    }

    /// Reads the 9-byte prefix of the record at `offset` and checks that the whole record lies
    /// inside the file.
    fn record_prefix(&self, offset: u64) -> Result<(u8, u64), LogError> {
        let file_len = self.source.len();
        if offset.saturating_add(RECORD_PREFIX) > file_len {
            return Err(self.structure_error(
                offset,
                format!(
                    "the file ends after {} of the 9 bytes of a record's opcode and length (truncated?)",
                    file_len.saturating_sub(offset)
                ),
            ));
        }
        let mut prefix = [0u8; 9];
        self.source
            .read_exact_at(&mut prefix, offset)
            .map_err(crate::error::io_error(&self.path))?;
        let opcode = prefix[0];
        let mut len_bytes = [0u8; 8];
        len_bytes.copy_from_slice(&prefix[1..]);
        let len = u64::from_le_bytes(len_bytes);
        let available = file_len - offset - RECORD_PREFIX;
        if len > available {
            return Err(self.structure_error(
                offset,
                format!(
                    "record with opcode 0x{opcode:02x} claims {len} bytes but only {available} remain in the file (truncated or corrupt)"
                ),
            ));
        }
        Ok((opcode, len))
    }

    /// Reads a whole small record body (schema, channel, metadata, header), bounded by the limit.
    fn record_body(&self, offset: u64, opcode: u8, len: u64) -> Result<Vec<u8>, LogError> {
        if len > self.limit as u64 {
            return Err(self.structure_error(
                offset,
                format!(
                    "record with opcode 0x{opcode:02x} is {len} bytes, over the limit of {}",
                    self.limit
                ),
            ));
        }
        read_vec_at(self.source.as_ref(), offset + RECORD_PREFIX, len)
            .map_err(crate::error::io_error(&self.path))
    }

    fn read_header(&mut self) -> Result<(), LogError> {
        let (opcode, len) = self.record_prefix(8)?;
        if opcode != op::HEADER {
            return Err(self.structure_error(
                8,
                format!("expected the header record (opcode 0x01), found opcode 0x{opcode:02x}"),
            ));
        }
        let body = self.record_body(8, opcode, len)?;
        match self.parse_record(8, opcode, &body, "header record")? {
            mcap::records::Record::Header(header) => {
                self.details.profile = Some(header.profile).filter(|p| !p.is_empty());
                self.details.library = Some(header.library).filter(|l| !l.is_empty());
                Ok(())
            }
            _ => Err(self.structure_error(8, "expected a header record".into())),
        }
    }

    /// [`check_record`], then `mcap::parse_record`; errors name the record at `offset`.
    fn parse_record<'b>(
        &self,
        offset: u64,
        opcode: u8,
        body: &'b [u8],
        what: &str,
    ) -> Result<mcap::records::Record<'b>, LogError> {
        check_record(opcode, body)
            .map_err(|problem| self.structure_error(offset, format!("{what}: {problem}")))?;
        mcap::parse_record(opcode, body).map_err(|e| self.mcap_error(offset, what, e))
    }

    /// The earliest declared start time of any segment (0 for an empty file).
    pub(crate) fn earliest_start_ns(&self) -> u64 {
        self.segments.first().map_or(0, |s| s.start_ns)
    }

    /// The channels known when the file was opened, by id.
    pub(crate) fn channels(&self) -> Vec<Arc<Channel>> {
        let mut channels: Vec<_> = self.registry.channels.values().cloned().collect();
        channels.sort_by_key(|c| c.id);
        channels
    }

    /// What `inspect` reports about the file: profile, compression, index, attachments.
    pub(crate) fn details(&self) -> LogDetails {
        self.details.clone()
    }
}

/// The compression as `inspect` shows it: `none` for uncompressed chunks.
fn compression_name(name: &str) -> String {
    if name.is_empty() {
        "none".into()
    } else {
        name.to_string()
    }
}
