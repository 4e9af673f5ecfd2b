//! MCAP files: the layout (chunks and runs of loose messages with their time ranges) comes from
//! the summary section when it is present and consistent with the file, else from a linear walk
//! over the record headers; messages are then read one segment at a time through the mcap
//! crate's sans-io `LinearReader` (record-length limit, chunk CRCs checked before any record of
//! the chunk is used) and merged into log-time order.
//!
//! No record body reaches `mcap::parse_record` (directly, or through the `SummaryReader`) before
//! [`check_record`] has checked it: the mcap crate reserves a string's declared `u32` length
//! before reading it, so an unchecked 100-byte record could ask for 4 GiB.

use std::collections::{HashMap, HashSet};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use mcap::records::op;
use mcap::sans_io::linear_reader::{LinearReadEvent, LinearReader, LinearReaderOptions};
use mcap::sans_io::summary_reader::{SummaryReadEvent, SummaryReader, SummaryReaderOptions};

use crate::merge::{BatchSource, TimeMerge};
use crate::source::{read_vec_at, ByteSource};
use crate::{
    AttachmentInfo, Channel, LogDetails, LogError, Message, MessageStream, MetadataInfo,
    OpenOptions, SchemaText,
};

/// The 8 bytes every MCAP file starts and ends with.
pub(crate) const MAGIC: &[u8] = b"\x89MCAP0\r\n";

/// Loose (unchunked) message records are grouped into segments of at most this many bytes, so
/// that an unchunked file is still read in bounded memory.
const LOOSE_SEGMENT_BYTES: u64 = 8 << 20;

/// The part of a record that says what it is: opcode (1) + length (8).
const RECORD_PREFIX: u64 = 9;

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

/// The schema and channel records seen so far; channels get their schema resolved here.
#[derive(Clone, Default)]
struct Registry {
    schemas: HashMap<u16, Arc<SchemaText>>,
    channels: HashMap<u16, Arc<Channel>>,
}

impl Registry {
    fn add_schema(&mut self, id: u16, name: String, encoding: String, data: &[u8]) {
        self.schemas.insert(
            id,
            Arc::new(SchemaText {
                name,
                encoding,
                text: String::from_utf8_lossy(data).into_owned(),
            }),
        );
    }

    fn add_channel(
        &mut self,
        path: &Path,
        offset: u64,
        record: mcap::records::Channel,
    ) -> Result<(), LogError> {
        let schema = if record.schema_id == 0 {
            None
        } else {
            Some(
                self.schemas
                    .get(&record.schema_id)
                    .cloned()
                    .ok_or_else(|| LogError::McapStructure {
                        path: path.to_path_buf(),
                        offset,
                        message: format!(
                            "channel {} ({}) refers to schema {}, which no schema record defines",
                            record.id, record.topic, record.schema_id
                        ),
                    })?,
            )
        };
        let channel = Channel {
            id: u64::from(record.id),
            message_type: schema.as_ref().map(|s| s.name.clone()).unwrap_or_default(),
            topic: record.topic,
            message_encoding: record.message_encoding,
            schema,
            metadata: record.metadata,
        };
        self.channels.insert(record.id, Arc::new(channel));
        Ok(())
    }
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
            source,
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

    /// Checks every record of the summary section (from the footer's `summary_start` to the
    /// end of the file, the records the mcap `SummaryReader` will parse) with [`check_record`]
    /// before that reader sees them. A file without a readable footer passes: the reader itself
    /// reports that.
    fn check_summary_section(&self) -> Result<(), String> {
        // footer record: opcode (1) + length (8) + summary_start (8) + summary_offset_start (8)
        // + crc (4), then the end magic (8)
        const FOOTER_AND_MAGIC: u64 = RECORD_PREFIX + 20 + 8;
        let file_len = self.source.len();
        if file_len < 8 + FOOTER_AND_MAGIC {
            return Ok(());
        }
        let footer_at = file_len - FOOTER_AND_MAGIC;
        let mut footer = [0u8; 17];
        self.source
            .read_exact_at(&mut footer, footer_at)
            .map_err(|e| format!("summary section unreadable: {e}"))?;
        if footer[0] != op::FOOTER {
            return Ok(());
        }
        let mut start = [0u8; 8];
        start.copy_from_slice(&footer[9..17]);
        let summary_start = u64::from_le_bytes(start);
        if summary_start == 0 {
            return Ok(());
        }
        let end = file_len - 8;
        let mut offset = summary_start;
        while offset < end {
            let (opcode, len) = self
                .record_prefix(offset)
                .map_err(|e| format!("summary section: {e}"))?;
            match opcode {
                // The summary reader would decompress a chunk and parse its records unseen; the
                // summary section never holds one.
                op::CHUNK => {
                    return Err(format!(
                        "summary section holds a chunk record (at byte offset {offset})"
                    ))
                }
                op::HEADER
                | op::SCHEMA
                | op::CHANNEL
                | op::CHUNK_INDEX
                | op::ATTACHMENT
                | op::ATTACHMENT_INDEX
                | op::METADATA
                | op::METADATA_INDEX => {
                    let body = self
                        .record_body(offset, opcode, len)
                        .map_err(|e| format!("summary section: {e}"))?;
                    check_record(opcode, &body).map_err(|problem| {
                        format!("summary section: record at byte offset {offset}: {problem}")
                    })?;
                }
                _ => {}
            }
            offset += RECORD_PREFIX + len;
        }
        Ok(())
    }

    /// Uses the summary section when it exists and its chunk index agrees with the file.
    /// `Ok(false)`: no usable summary (walk instead); `Err`: a summary that is damaged.
    fn read_summary(&mut self) -> Result<bool, String> {
        self.check_summary_section()?;
        let file_len = self.source.len();
        let mut reader = SummaryReader::new_with_options(
            SummaryReaderOptions::default()
                .with_file_size(file_len)
                .with_record_length_limit(self.limit),
        );
        let mut pos = 0u64;
        while let Some(event) = reader.next_event() {
            match event.map_err(|e| format!("summary section unreadable: {e}"))? {
                SummaryReadEvent::ReadRequest(n) => {
                    let n =
                        n.min(usize::try_from(file_len.saturating_sub(pos)).unwrap_or(usize::MAX));
                    let buf = reader.insert(n);
                    self.source
                        .read_exact_at(buf, pos)
                        .map_err(|e| format!("summary section unreadable: {e}"))?;
                    reader.notify_read(n);
                    pos += n as u64;
                }
                SummaryReadEvent::SeekRequest(to) => {
                    pos = match to {
                        std::io::SeekFrom::Start(p) => p,
                        std::io::SeekFrom::End(d) => file_len
                            .checked_add_signed(d)
                            .ok_or("summary seek before start")?,
                        std::io::SeekFrom::Current(d) => pos
                            .checked_add_signed(d)
                            .ok_or("summary seek before start")?,
                    };
                    reader.notify_seeked(pos);
                }
            }
        }
        let Some(summary) = reader.finish() else {
            return Ok(false);
        };
        if summary.chunk_indexes.is_empty() {
            // Unchunked files, or a summary without chunk indexes: the walk finds the messages.
            return Ok(false);
        }
        let mut segments = Vec::with_capacity(summary.chunk_indexes.len());
        for index in &summary.chunk_indexes {
            let (opcode, len) = self
                .record_prefix(index.chunk_start_offset)
                .map_err(|e| format!("chunk index points at damage: {e}"))?;
            if opcode != op::CHUNK || len.checked_add(RECORD_PREFIX) != Some(index.chunk_length) {
                return Err(format!(
                    "chunk index entry for offset {} does not match the record there",
                    index.chunk_start_offset
                ));
            }
            *self
                .details
                .compression
                .entry(compression_name(&index.compression))
                .or_default() += 1;
            segments.push(Segment {
                offset: index.chunk_start_offset,
                length: index.chunk_length,
                start_ns: index.message_start_time,
                channel_ids: Some(index.message_index_offsets.keys().copied().collect())
                    .filter(|ids: &Vec<u16>| !ids.is_empty()),
                loose: false,
            });
        }
        for schema in summary.schemas.values() {
            self.registry.add_schema(
                schema.id,
                schema.name.clone(),
                schema.encoding.clone(),
                &schema.data,
            );
        }
        for channel in summary.channels.values() {
            let schema = channel.schema.as_ref().map(|s| {
                self.registry
                    .schemas
                    .get(&s.id)
                    .cloned()
                    .unwrap_or_else(|| {
                        Arc::new(SchemaText {
                            name: s.name.clone(),
                            encoding: s.encoding.clone(),
                            text: String::from_utf8_lossy(&s.data).into_owned(),
                        })
                    })
            });
            self.registry.channels.insert(
                channel.id,
                Arc::new(Channel {
                    id: u64::from(channel.id),
                    topic: channel.topic.clone(),
                    message_type: schema.as_ref().map(|s| s.name.clone()).unwrap_or_default(),
                    message_encoding: channel.message_encoding.clone(),
                    schema,
                    metadata: channel.metadata.clone(),
                }),
            );
        }
        self.details.attachments = summary
            .attachment_indexes
            .iter()
            .map(|a| AttachmentInfo {
                name: a.name.clone(),
                media_type: a.media_type.clone(),
                size: a.data_size,
                log_time_ns: a.log_time,
            })
            .collect();
        for index in &summary.metadata_indexes {
            let (opcode, len) = self
                .record_prefix(index.offset)
                .map_err(|e| format!("metadata index points at damage: {e}"))?;
            let body = self
                .record_body(index.offset, opcode, len)
                .map_err(|e| e.to_string())?;
            if let Ok(mcap::records::Record::Metadata(m)) =
                self.parse_record(index.offset, opcode, &body, "metadata record")
            {
                self.details.metadata.push(MetadataInfo {
                    name: m.name,
                    entries: m.metadata,
                });
            } else {
                return Err(format!(
                    "metadata index entry for offset {} does not match the record there",
                    index.offset
                ));
            }
        }
        self.details.chunk_count = segments.len() as u64;
        self.details.indexed = true;
        self.segments = segments;
        Ok(true)
    }

    /// Walks the data section record by record (reading only record prefixes and the small
    /// records), collecting segments. Damage stops the walk; what came before stays readable and
    /// the damage is reported after it.
    fn walk(&mut self) -> Result<(), LogError> {
        self.segments.clear();
        self.registry = Registry::default();
        self.details.attachments.clear();
        self.details.metadata.clear();
        self.details.compression.clear();
        self.details.indexed = false;
        let file_len = self.source.len();
        let mut offset = 8u64;
        loop {
            if offset == file_len {
                self.trailing_error = Some(Arc::new(self.structure_error(
                    offset,
                    "the file ends without a data-end record or footer (truncated?)".into(),
                )));
                break;
            }
            let (opcode, len) = match self.record_prefix(offset) {
                Ok(prefix) => prefix,
                Err(e) => {
                    self.trailing_error = Some(Arc::new(e));
                    break;
                }
            };
            match self.walk_record(offset, opcode, len) {
                Ok(true) => {}
                Ok(false) => break,
                Err(e) => {
                    self.trailing_error = Some(Arc::new(e));
                    break;
                }
            }
            offset += RECORD_PREFIX + len;
        }
        self.details.chunk_count = self.details.compression.values().sum();
        Ok(())
    }

    /// Handles one record of the walk; `Ok(false)` at the end of the data section.
    fn walk_record(&mut self, offset: u64, opcode: u8, len: u64) -> Result<bool, LogError> {
        match opcode {
            op::DATA_END | op::FOOTER => return Ok(false),
            op::CHUNK => {
                // start, end, uncompressed size, crc, compression length
                const FIXED: u64 = 8 + 8 + 8 + 4 + 4;
                if len < FIXED + 8 {
                    return Err(self.structure_error(
                        offset,
                        format!("chunk record of {len} bytes is shorter than a chunk header"),
                    ));
                }
                let mut fixed = [0u8; FIXED as usize];
                self.source
                    .read_exact_at(&mut fixed, offset + RECORD_PREFIX)
                    .map_err(crate::error::io_error(&self.path))?;
                let start_ns = u64::from_le_bytes(fixed[0..8].try_into().unwrap_or_default());
                let compression_len = u64::from(u32::from_le_bytes(
                    fixed[28..32].try_into().unwrap_or_default(),
                ));
                if FIXED + compression_len + 8 > len || compression_len > 256 {
                    return Err(self.structure_error(offset, format!("chunk header names a compression of {compression_len} bytes, which does not fit the record")));
                }
                let compression = read_vec_at(
                    self.source.as_ref(),
                    offset + RECORD_PREFIX + FIXED,
                    compression_len,
                )
                .map_err(crate::error::io_error(&self.path))?;
                *self
                    .details
                    .compression
                    .entry(compression_name(&String::from_utf8_lossy(&compression)))
                    .or_default() += 1;
                self.segments.push(Segment {
                    offset,
                    length: RECORD_PREFIX + len,
                    start_ns,
                    channel_ids: None,
                    loose: false,
                });
            }
            op::MESSAGE => {
                // channel (2), sequence (4), log time (8)
                if len < 22 {
                    return Err(self.structure_error(
                        offset,
                        format!("message record of {len} bytes is shorter than a message header"),
                    ));
                }
                let mut header = [0u8; 14];
                self.source
                    .read_exact_at(&mut header, offset + RECORD_PREFIX)
                    .map_err(crate::error::io_error(&self.path))?;
                let log_time = u64::from_le_bytes(header[6..14].try_into().unwrap_or_default());
                let record_len = RECORD_PREFIX + len;
                match self.segments.last_mut() {
                    // Extend the current run of loose messages while it stays small.
                    Some(last)
                        if last.loose
                            && last.offset + last.length == offset
                            && last.length + record_len <= LOOSE_SEGMENT_BYTES =>
                    {
                        last.length += record_len;
                        last.start_ns = last.start_ns.min(log_time);
                    }
                    _ => {
                        self.segments.push(Segment {
                            offset,
                            length: record_len,
                            start_ns: log_time,
                            channel_ids: None,
                            loose: true,
                        });
                    }
                }
                return Ok(true);
            }
            op::SCHEMA | op::CHANNEL | op::METADATA => {
                let body = self.record_body(offset, opcode, len)?;
                match self.parse_record(offset, opcode, &body, "record")? {
                    mcap::records::Record::Schema { header, data } => {
                        self.registry
                            .add_schema(header.id, header.name, header.encoding, &data)
                    }
                    mcap::records::Record::Channel(channel) => {
                        let path = self.path.clone();
                        self.registry.add_channel(&path, offset, channel)?
                    }
                    mcap::records::Record::Metadata(m) => {
                        self.details.metadata.push(MetadataInfo {
                            name: m.name,
                            entries: m.metadata,
                        })
                    }
                    _ => {}
                }
            }
            op::ATTACHMENT => {
                let info = self.attachment_info(offset, len)?;
                self.details.attachments.push(info);
            }
            _ => {}
        }
        Ok(true)
    }

    /// Reads an attachment's name, media type and size without reading its data.
    fn attachment_info(&self, offset: u64, len: u64) -> Result<AttachmentInfo, LogError> {
        let body_start = offset + RECORD_PREFIX;
        let body_end = body_start + len;
        let mut cursor = body_start;
        let read_u32 = |at: &mut u64| -> Result<u32, LogError> {
            let mut b = [0u8; 4];
            if *at + 4 > body_end {
                return Err(self.structure_error(offset, "attachment record too short".into()));
            }
            self.source
                .read_exact_at(&mut b, *at)
                .map_err(crate::error::io_error(&self.path))?;
            *at += 4;
            Ok(u32::from_le_bytes(b))
        };
        let mut times = [0u8; 16];
        if len < 16 {
            return Err(self.structure_error(offset, "attachment record too short".into()));
        }
        self.source
            .read_exact_at(&mut times, cursor)
            .map_err(crate::error::io_error(&self.path))?;
        cursor += 16;
        let mut strings = Vec::new();
        for _ in 0..2 {
            let n = u64::from(read_u32(&mut cursor)?);
            if cursor + n > body_end || n > 65536 {
                return Err(self.structure_error(
                    offset,
                    "attachment name or media type does not fit the record".into(),
                ));
            }
            let s = read_vec_at(self.source.as_ref(), cursor, n)
                .map_err(crate::error::io_error(&self.path))?;
            cursor += n;
            strings.push(String::from_utf8_lossy(&s).into_owned());
        }
        let mut size = [0u8; 8];
        if cursor + 8 > body_end {
            return Err(self.structure_error(offset, "attachment record too short".into()));
        }
        self.source
            .read_exact_at(&mut size, cursor)
            .map_err(crate::error::io_error(&self.path))?;
        let media_type = strings.pop().unwrap_or_default();
        let name = strings.pop().unwrap_or_default();
        Ok(AttachmentInfo {
            name,
            media_type,
            size: u64::from_le_bytes(size),
            log_time_ns: u64::from_le_bytes(times[0..8].try_into().unwrap_or_default()),
        })
    }

    /// The earliest declared start time of any segment (0 for an empty file).
    pub(crate) fn earliest_start_ns(&self) -> u64 {
        self.segments.first().map_or(0, |s| s.start_ns)
    }

    pub(crate) fn channels(&self) -> Vec<Arc<Channel>> {
        let mut channels: Vec<_> = self.registry.channels.values().cloned().collect();
        channels.sort_by_key(|c| c.id);
        channels
    }

    pub(crate) fn details(&self) -> LogDetails {
        self.details.clone()
    }

    pub(crate) fn messages(
        &self,
        topics: Option<&HashSet<String>>,
    ) -> Result<MessageStream<'_>, LogError> {
        let wanted = topics.cloned();
        // Channel ids of the wanted topics that the index knows, to skip whole chunks.
        let known_ids: Option<HashSet<u16>> = wanted.as_ref().map(|topics| {
            self.registry
                .channels
                .iter()
                .filter(|(_, c)| topics.contains(&c.topic))
                .map(|(id, _)| *id)
                .collect()
        });
        let segments: Vec<Segment> = self
            .segments
            .iter()
            .filter(|segment| match (&segment.channel_ids, &known_ids) {
                (Some(ids), Some(wanted)) => ids.iter().any(|id| wanted.contains(id)),
                _ => true,
            })
            .cloned()
            .collect();
        let batches = SegmentBatches {
            log: self,
            segments,
            registry: self.registry.clone(),
            wanted,
            raw: Vec::new(),
            zstd: None,
        };
        let merge = TimeMerge::new(batches);
        let trailing = self.trailing_error.clone();
        let path = self.path.clone();
        Ok(Box::new(
            merge.chain(trailing.map(move |e| Err(reissue(&path, &e)))),
        ))
    }
}

/// Errors are reported once per stream; a stored one is re-created for each new stream.
fn reissue(path: &Path, e: &LogError) -> LogError {
    match e {
        LogError::McapStructure {
            offset, message, ..
        } => LogError::McapStructure {
            path: path.to_path_buf(),
            offset: *offset,
            message: message.clone(),
        },
        other => LogError::McapStructure {
            path: path.to_path_buf(),
            offset: 0,
            message: other.to_string(),
        },
    }
}

/// Checks, for the record types whose body holds length-prefixed strings, that each declared
/// length fits in what is left of the body, reading the fields exactly as the mcap crate's
/// parser does (its string and map layouts). `mcap::parse_record` reserves a string's declared
/// length before reading it, so without this check a tiny record could ask for up to 4 GiB.
/// Also refuses an attachment body too short for its trailing CRC (which `parse_record` would
/// slice out of bounds). Other record types pass unchanged.
pub(crate) fn check_record(opcode: u8, body: &[u8]) -> Result<(), String> {
    let mut r = FieldReader { body, pos: 0 };
    match opcode {
        op::HEADER => {
            r.string("profile")?;
            r.string("library")?;
        }
        op::SCHEMA => {
            r.skip(2, "schema id")?;
            r.string("schema name")?;
            r.string("schema encoding")?;
        }
        op::CHANNEL => {
            r.skip(4, "channel and schema ids")?;
            r.string("topic")?;
            r.string("message encoding")?;
            r.string_map("channel metadata")?;
        }
        op::CHUNK => {
            r.skip(28, "chunk header")?;
            r.string("chunk compression")?;
        }
        op::CHUNK_INDEX => {
            r.skip(32, "chunk index times and offsets")?;
            // message_index_offsets: u16 channel id -> u64 offset
            r.int_map(2 + 8, "message index offsets")?;
            r.skip(8, "message index length")?;
            r.string("chunk index compression")?;
        }
        op::ATTACHMENT => {
            r.skip(16, "attachment times")?;
            r.string("attachment name")?;
            r.string("attachment media type")?;
            r.skip(8, "attachment data length")?;
            r.skip(4, "attachment crc")?;
        }
        op::ATTACHMENT_INDEX => {
            r.skip(40, "attachment index offsets, times and size")?;
            r.string("attachment name")?;
            r.string("attachment media type")?;
        }
        op::METADATA => {
            r.string("metadata name")?;
            r.string_map("metadata")?;
        }
        op::METADATA_INDEX => {
            r.skip(16, "metadata index offset and length")?;
            r.string("metadata name")?;
        }
        _ => {}
    }
    Ok(())
}

/// A cursor over a record body for [`check_record`]: only lengths are read, nothing is copied.
struct FieldReader<'b> {
    body: &'b [u8],
    pos: usize,
}

impl FieldReader<'_> {
    fn skip(&mut self, n: u64, what: &str) -> Result<(), String> {
        let left = self.body.len() - self.pos;
        match usize::try_from(n) {
            Ok(n) if n <= left => {
                self.pos += n;
                Ok(())
            }
            _ => Err(format!(
                "{what} ({n} bytes at byte {} of the body) runs past the end of the {}-byte record",
                self.pos,
                self.body.len()
            )),
        }
    }

    fn u32(&mut self, what: &str) -> Result<u32, String> {
        let at = self.pos;
        self.skip(4, what)?;
        let mut b = [0u8; 4];
        b.copy_from_slice(&self.body[at..at + 4]);
        Ok(u32::from_le_bytes(b))
    }

    fn u64(&mut self, what: &str) -> Result<u64, String> {
        let at = self.pos;
        self.skip(8, what)?;
        let mut b = [0u8; 8];
        b.copy_from_slice(&self.body[at..at + 8]);
        Ok(u64::from_le_bytes(b))
    }

    /// `u32` byte length + UTF-8 bytes.
    fn string(&mut self, what: &str) -> Result<(), String> {
        let len = self.u32(what)?;
        self.skip(u64::from(len), what)
    }

    /// `u32` byte length, then key/value string pairs until that many bytes are consumed (the
    /// last pair may run past it, as in the mcap parser).
    fn string_map(&mut self, what: &str) -> Result<(), String> {
        let byte_len = self.u32(what)? as usize;
        let start = self.pos;
        while self.pos - start < byte_len {
            self.string(what)?;
            self.string(what)?;
        }
        Ok(())
    }

    /// `u32` byte length, then fixed-size entries until that many bytes are consumed.
    fn int_map(&mut self, entry: u64, what: &str) -> Result<(), String> {
        let byte_len = self.u32(what)? as usize;
        let start = self.pos;
        while self.pos - start < byte_len {
            self.skip(entry, what)?;
        }
        Ok(())
    }
}

fn compression_name(name: &str) -> String {
    if name.is_empty() {
        "none".into()
    } else {
        name.to_string()
    }
}

struct SegmentBatches<'a> {
    log: &'a McapLog,
    segments: Vec<Segment>,
    registry: Registry,
    wanted: Option<HashSet<String>>,
    /// The raw bytes of the segment being loaded, reused from segment to segment (the
    /// decompressed data cannot be reused: messages share it).
    raw: Vec<u8>,
    zstd: Option<zstd::bulk::Decompressor<'static>>,
}

impl BatchSource<Message, LogError> for SegmentBatches<'_> {
    fn batch_count(&self) -> usize {
        self.segments.len()
    }

    fn batch_start(&self, i: usize) -> u64 {
        self.segments[i].start_ns
    }

    fn load(&mut self, i: usize) -> Result<Vec<Message>, LogError> {
        let segment = self.segments[i].clone();
        let log = self.log;
        let len = usize::try_from(segment.length)
            .map_err(|_| log.structure_error(segment.offset, "segment too large".into()))?;
        if segment
            .offset
            .checked_add(segment.length)
            .is_none_or(|end| end > log.source.len())
        {
            return Err(log.structure_error(
                segment.offset,
                "segment runs past the end of the file".into(),
            ));
        }
        let mut raw = std::mem::take(&mut self.raw);
        raw.resize(len, 0);
        log.source
            .read_exact_at(&mut raw, segment.offset)
            .map_err(crate::error::io_error(&log.path))?;
        let result = if segment.loose {
            self.loose_messages(&raw, segment.offset)
        } else {
            self.chunk_messages(&raw, segment.offset)
        };
        self.raw = raw;
        result
    }
}

impl SegmentBatches<'_> {
    /// A run of top-level records (unchunked messages), read through the mcap crate's
    /// `LinearReader` with the record-length limit; payloads are copied (they are small and
    /// the run's buffer is reused).
    fn loose_messages(&mut self, bytes: &[u8], offset: u64) -> Result<Vec<Message>, LogError> {
        let log = self.log;
        let mut reader = LinearReader::new_with_options(
            LinearReaderOptions::default()
                .with_skip_start_magic(true)
                .with_skip_end_magic(true)
                .with_record_length_limit(log.limit),
        );
        let mut fed = false;
        let mut messages = Vec::new();
        while let Some(event) = reader.next_event() {
            match event.map_err(|e| log.mcap_error(offset, "record run", e))? {
                LinearReadEvent::ReadRequest(_) => {
                    if fed {
                        reader.notify_read(0);
                    } else {
                        reader.insert(bytes.len()).copy_from_slice(bytes);
                        reader.notify_read(bytes.len());
                        fed = true;
                    }
                }
                LinearReadEvent::Record { opcode, data } => {
                    if let Some((header, range)) = self.record(opcode, data, offset)? {
                        let payload = bytes::Bytes::copy_from_slice(&data[range]);
                        self.push_message(&mut messages, header, payload, offset)?;
                    }
                }
            }
        }
        Ok(messages)
    }

    /// One chunk record (prefix included): its header parsed with bounds checks, its records
    /// decompressed once into a buffer that the messages then share (zero-copy payloads), the
    /// CRC checked before any record is used, and the records walked with every length checked
    /// against what is left of the chunk.
    fn chunk_messages(&mut self, record: &[u8], offset: u64) -> Result<Vec<Message>, LogError> {
        let log = self.log;
        let fail = |problem: String| log.structure_error(offset, problem);
        let body = record.get(RECORD_PREFIX as usize..).unwrap_or_default();
        if record.first() != Some(&op::CHUNK) {
            return Err(fail("expected a chunk record here".into()));
        }
        check_record(op::CHUNK, body).map_err(fail)?;
        let mut r = FieldReader { body, pos: 0 };
        r.skip(16, "chunk times").map_err(fail)?;
        let uncompressed_size = r.u64("chunk uncompressed size").map_err(fail)?;
        let crc = r.u32("chunk crc").map_err(fail)?;
        let name_len = r.u32("chunk compression").map_err(fail)? as usize;
        let name_start = r.pos;
        r.skip(name_len as u64, "chunk compression").map_err(fail)?;
        let compression =
            String::from_utf8_lossy(&body[name_start..name_start + name_len]).into_owned();
        let data_len = r.u64("chunk data length").map_err(fail)?;
        let data = usize::try_from(data_len)
            .ok()
            .and_then(|n| body.get(r.pos..r.pos.checked_add(n)?))
            .ok_or_else(|| {
                fail(format!(
                    "chunk data of {data_len} bytes runs past the chunk record"
                ))
            })?;
        if uncompressed_size > log.limit as u64 {
            return Err(fail(format!(
                "chunk declares {uncompressed_size} uncompressed bytes, over the limit of {}",
                log.limit
            )));
        }
        let records = self.decompress(&compression, data, uncompressed_size, offset)?;
        if crc != 0 {
            let calculated = crc32fast::hash(&records);
            if calculated != crc {
                return Err(fail(format!(
                    "chunk CRC mismatch: the chunk says {crc:#010x}, its data gives {calculated:#010x} (corrupt)"
                )));
            }
        }
        let mut messages = Vec::new();
        let mut pos = 0usize;
        while pos < records.len() {
            let left = records.len() - pos;
            if left < RECORD_PREFIX as usize {
                return Err(fail(format!(
                    "the last {left} bytes of the chunk's records are too few for a record"
                )));
            }
            let opcode = records[pos];
            let mut len_bytes = [0u8; 8];
            len_bytes.copy_from_slice(&records[pos + 1..pos + 9]);
            let len = u64::from_le_bytes(len_bytes);
            let room = left - RECORD_PREFIX as usize;
            let len = match usize::try_from(len) {
                Ok(len) if len <= room => len,
                _ => {
                    return Err(fail(format!(
                        "record with opcode 0x{opcode:02x} at byte {pos} of the chunk's records claims {len} bytes but only {room} remain"
                    )))
                }
            };
            let start = pos + RECORD_PREFIX as usize;
            let data = &records[start..start + len];
            if let Some((header, range)) = self.record(opcode, data, offset)? {
                let payload = records.slice(start + range.start..start + range.end);
                self.push_message(&mut messages, header, payload, offset)?;
            }
            pos = start + len;
        }
        Ok(messages)
    }

    /// Decompresses chunk data. The declared size is only trusted up to 64 MiB for the
    /// allocation; beyond that the buffer grows with the data actually produced, and the result
    /// must equal the declared size exactly.
    fn decompress(
        &mut self,
        compression: &str,
        data: &[u8],
        declared: u64,
        offset: u64,
    ) -> Result<bytes::Bytes, LogError> {
        const PREALLOC_LIMIT: u64 = 64 << 20;
        let log = self.log;
        let error = |message: String| LogError::Decompress {
            path: log.path.clone(),
            what: format!("{compression} chunk at byte offset {offset}"),
            message,
        };
        let declared_usize =
            usize::try_from(declared).map_err(|_| error("declared size too large".into()))?;
        let out = match compression {
            "" => data.to_vec(),
            "zstd" if declared <= PREALLOC_LIMIT => {
                let decompressor = match &mut self.zstd {
                    Some(d) => d,
                    None => self
                        .zstd
                        .insert(zstd::bulk::Decompressor::new().map_err(|e| error(e.to_string()))?),
                };
                let mut out = Vec::with_capacity(declared_usize);
                decompressor
                    .decompress_to_buffer(data, &mut out)
                    .map_err(|e| {
                        error(format!(
                            "{e} (corrupt, or larger than the declared {declared} bytes)"
                        ))
                    })?;
                out
            }
            "zstd" => read_bounded(
                zstd::stream::read::Decoder::with_buffer(data).map_err(|e| error(e.to_string()))?,
                declared,
            )
            .map_err(error)?,
            "lz4" => read_bounded(
                lz4::Decoder::new(data).map_err(|e| error(e.to_string()))?,
                declared,
            )
            .map_err(error)?,
            other => {
                return Err(error(format!(
                    "compression {other:?} is not supported (zstd, lz4 or none)"
                )))
            }
        };
        if out.len() != declared_usize {
            return Err(error(format!(
                "decompressed to {} bytes, the chunk declares {declared}",
                out.len()
            )));
        }
        Ok(bytes::Bytes::from(out))
    }

    /// Handles a record found in a chunk or run: schemas and channels are registered; for a
    /// message, its header and the payload's range within `data` are returned.
    fn record(
        &mut self,
        opcode: u8,
        data: &[u8],
        offset: u64,
    ) -> Result<Option<(MessageHeader, std::ops::Range<usize>)>, LogError> {
        let log = self.log;
        match opcode {
            op::MESSAGE => {
                if data.len() < MESSAGE_HEADER_LEN {
                    return Err(log.structure_error(
                        offset,
                        format!(
                            "message record of {} bytes is shorter than a message header",
                            data.len()
                        ),
                    ));
                }
                let u64_at = |at: usize| {
                    let mut b = [0u8; 8];
                    b.copy_from_slice(&data[at..at + 8]);
                    u64::from_le_bytes(b)
                };
                let header = MessageHeader {
                    channel_id: u16::from_le_bytes([data[0], data[1]]),
                    log_time: u64_at(6),
                    publish_time: u64_at(14),
                };
                Ok(Some((header, MESSAGE_HEADER_LEN..data.len())))
            }
            op::SCHEMA | op::CHANNEL => {
                match log.parse_record(offset, opcode, data, "record in chunk")? {
                    mcap::records::Record::Schema { header, data }
                        if !self.registry.schemas.contains_key(&header.id) =>
                    {
                        self.registry
                            .add_schema(header.id, header.name, header.encoding, &data);
                    }
                    mcap::records::Record::Channel(channel)
                        if !self.registry.channels.contains_key(&channel.id) =>
                    {
                        self.registry.add_channel(&log.path, offset, channel)?;
                    }
                    _ => {}
                }
                Ok(None)
            }
            _ => Ok(None),
        }
    }

    fn push_message(
        &self,
        messages: &mut Vec<Message>,
        header: MessageHeader,
        data: bytes::Bytes,
        offset: u64,
    ) -> Result<(), LogError> {
        let log = self.log;
        let channel = self
            .registry
            .channels
            .get(&header.channel_id)
            .cloned()
            .ok_or_else(|| LogError::UnknownChannel {
                path: log.path.clone(),
                channel: u64::from(header.channel_id),
                location: format!("the chunk or record run at byte offset {offset}"),
            })?;
        if self
            .wanted
            .as_ref()
            .is_some_and(|w| !w.contains(&channel.topic))
        {
            return Ok(());
        }
        messages.push(Message {
            channel,
            log_time_ns: header.log_time,
            publish_time_ns: header.publish_time,
            data,
        });
        Ok(())
    }
}

/// channel id (2) + sequence (4) + log time (8) + publish time (8).
const MESSAGE_HEADER_LEN: usize = 22;

/// The fields of a message record header we use.
struct MessageHeader {
    channel_id: u16,
    log_time: u64,
    publish_time: u64,
}

/// Reads a decompressor to its end, refusing more than `declared` bytes and preallocating at
/// most 64 MiB on the declared size's word.
fn read_bounded(reader: impl std::io::Read, declared: u64) -> Result<Vec<u8>, String> {
    use std::io::Read;
    let mut out = Vec::with_capacity(usize::try_from(declared.min(64 << 20)).unwrap_or(0));
    reader
        .take(declared.saturating_add(1))
        .read_to_end(&mut out)
        .map_err(|e| e.to_string())?;
    Ok(out)
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)] // tests: a failed unwrap is a failed test

    use super::*;
    use crate::MemorySource;

    /// Opens `bytes` as an in-memory MCAP and returns it with the error its message stream ends
    /// with (if any) and the number of messages before it.
    fn open(bytes: &[u8]) -> (McapLog, u64, Option<LogError>) {
        let source = Arc::new(MemorySource(bytes.to_vec().into()));
        let log = McapLog::open(Path::new("mem.mcap"), source, &OpenOptions::default()).unwrap();
        let mut count = 0;
        let mut error = None;
        for message in log.messages(None).unwrap() {
            match message {
                Ok(_) => count += 1,
                Err(e) => error = Some(e),
            }
        }
        (log, count, error)
    }

    /// fuzz/ mcap_read, minimized: magic, an empty header record, then a channel record (at byte
    /// 25) of 10 bytes whose topic declares 0xC000_0000 bytes; data end; magic. The mcap parser
    /// reserved the declared 3 GiB before finding that only 2 bytes follow.
    const HUGE_TOPIC: &[u8] = b"\x89MCAP0\r\n\
        \x01\x08\0\0\0\0\0\0\0\0\0\0\0\0\0\0\0\
        \x04\x0a\0\0\0\0\0\0\0\x01\0\0\0\0\0\0\xc0/t\
        \x0f\x04\0\0\0\0\0\0\0\0\0\0\0\
        \x89MCAP0\r\n";

    #[test]
    fn string_longer_than_its_record_is_damage_not_an_allocation() {
        assert!(check_record(op::CHANNEL, &HUGE_TOPIC[34..44]).is_err());
        let (_, count, error) = open(HUGE_TOPIC);
        assert_eq!(count, 0);
        match error {
            Some(LogError::McapStructure {
                offset, message, ..
            }) => {
                assert_eq!(offset, 25);
                assert!(message.contains("topic"), "{message}");
                assert!(message.contains("runs past the end"), "{message}");
            }
            other => panic!("expected a structure error at the channel record, got {other:?}"),
        }
    }

    /// magic, empty header, data end, then a summary section of one record (`opcode`, `body`),
    /// the footer pointing at it, magic.
    fn with_summary_record(opcode: u8, body: &[u8]) -> Vec<u8> {
        let mut file = MAGIC.to_vec();
        file.extend_from_slice(b"\x01\x08\0\0\0\0\0\0\0\0\0\0\0\0\0\0\0");
        file.extend_from_slice(b"\x0f\x04\0\0\0\0\0\0\0\0\0\0\0");
        let summary_start = file.len() as u64;
        file.push(opcode);
        file.extend_from_slice(&(body.len() as u64).to_le_bytes());
        file.extend_from_slice(body);
        file.push(op::FOOTER);
        file.extend_from_slice(&20u64.to_le_bytes());
        file.extend_from_slice(&summary_start.to_le_bytes());
        file.extend_from_slice(&[0; 12]);
        file.extend_from_slice(MAGIC);
        file
    }

    #[test]
    fn summary_records_are_checked_before_the_summary_reader_parses_them() {
        let cases: [(u8, &[u8], &str); 3] = [
            // the channel record of HUGE_TOPIC
            (op::CHANNEL, &HUGE_TOPIC[34..44], "topic"),
            // an attachment without room for its CRC (an out-of-bounds slice in mcap)
            (op::ATTACHMENT, &[0; 32], "attachment crc"),
            // a chunk, whose records the summary reader would parse unchecked
            (op::CHUNK, &[0; 40], "chunk record"),
        ];
        for (opcode, body, expected) in cases {
            let (log, count, error) = open(&with_summary_record(opcode, body));
            assert_eq!(count, 0);
            assert!(error.is_none(), "{error:?}");
            let problem = log.details().index_problem.unwrap_or_default();
            assert!(problem.contains(expected), "opcode {opcode:#x}: {problem}");
            assert!(!log.details().indexed);
        }
    }

    /// fuzz/ mcap_read, minimized: an uncompressed chunk record (at byte 25) whose 9 bytes of
    /// data hold one record prefix claiming 1 more byte, followed by 1 byte of padding inside the
    /// chunk record. The mcap `LinearReader` consumed 10 bytes and subtracted them from the 9 the
    /// chunk had left: "attempt to subtract with overflow".
    const CHUNK_RECORD_OVERRUN: &[u8] = b"\x89MCAP0\r\n\
        \x01\x08\0\0\0\0\0\0\0\0\0\0\0\0\0\0\0\
        \x06\x32\0\0\0\0\0\0\0\
        \0\0\0\0\0\0\0\0\0\0\0\0\0\0\0\0\x09\0\0\0\0\0\0\0\0\0\0\0\0\0\0\0\
        \x09\0\0\0\0\0\0\0\x05\x01\0\0\0\0\0\0\0\0\
        \x0f\x04\0\0\0\0\0\0\0\0\0\0\0\
        \x89MCAP0\r\n";

    #[test]
    fn record_running_past_an_uncompressed_chunk_is_damage_not_a_panic() {
        assert_eq!(CHUNK_RECORD_OVERRUN.len(), 105);
        let (log, count, error) = open(CHUNK_RECORD_OVERRUN);
        assert_eq!(log.details().chunk_count, 1);
        assert_eq!(count, 0);
        match error {
            Some(LogError::McapStructure {
                offset, message, ..
            }) => {
                assert_eq!(offset, 25);
                assert!(
                    message.contains("claims 1 bytes but only 0 remain"),
                    "{message}"
                );
            }
            other => panic!("expected a structure error at the chunk, got {other:?}"),
        }
    }

    #[test]
    fn attachment_too_short_for_its_crc_is_refused() {
        // times (16) + two empty strings (8) + data length (8), no CRC: `parse_record` would
        // slice `body[32..body.len() - 4]` out of bounds.
        let body = [0u8; 32];
        assert!(check_record(op::ATTACHMENT, &body).is_err());
        let mut with_crc = body.to_vec();
        with_crc.extend_from_slice(&[0; 4]);
        assert!(check_record(op::ATTACHMENT, &with_crc).is_ok());
        assert!(mcap::parse_record(op::ATTACHMENT, &with_crc).is_ok());
    }

    #[test]
    fn maps_are_walked_as_the_mcap_parser_walks_them() {
        // A channel whose metadata map declares 1 byte: the parser still reads a whole pair.
        let mut body = vec![1, 0, 0, 0];
        for s in ["/t", "cdr"] {
            body.extend_from_slice(&(s.len() as u32).to_le_bytes());
            body.extend_from_slice(s.as_bytes());
        }
        body.extend_from_slice(&1u32.to_le_bytes());
        for s in ["k", "v"] {
            body.extend_from_slice(&(s.len() as u32).to_le_bytes());
            body.extend_from_slice(s.as_bytes());
        }
        assert!(check_record(op::CHANNEL, &body).is_ok());
        assert!(mcap::parse_record(op::CHANNEL, &body).is_ok());
        // The same map with its value's length raised past the end of the body.
        let at = body.len() - 5;
        body[at..at + 4].copy_from_slice(&u32::MAX.to_le_bytes());
        assert!(check_record(op::CHANNEL, &body).is_err());
    }
}
