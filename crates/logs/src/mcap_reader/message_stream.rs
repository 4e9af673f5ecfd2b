//! Messages in log-time order: the segments a topic filter needs, loaded one at a time
//! (chunks by [`super::chunk`], runs of loose records through the mcap crate's `LinearReader`)
//! and merged by start time; damage found when the file was opened ends the stream.

use std::collections::HashSet;
use std::path::Path;

use mcap::records::op;
use mcap::sans_io::linear_reader::{LinearReadEvent, LinearReader, LinearReaderOptions};

use super::registry::Registry;
use super::{McapLog, Segment};
use crate::merge::{BatchSource, TimeMerge};
use crate::{LogError, Message, MessageStream};

impl McapLog {
    /// The messages of `topics` (all when `None`) in log-time order; segments whose index
    /// shows none of those topics are not read.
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

/// The segments of one message stream, loaded on demand by the time merge; each stream has
/// its own registry copy because chunks may define schemas and channels of their own.
pub(super) struct SegmentBatches<'a> {
    pub(super) log: &'a McapLog,
    segments: Vec<Segment>,
    registry: Registry,
    wanted: Option<HashSet<String>>,
    /// The raw bytes of the segment being loaded, reused from segment to segment (the
    /// decompressed data cannot be reused: messages share it).
    raw: Vec<u8>,
    pub(super) zstd: Option<zstd::bulk::Decompressor<'static>>,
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

    /// Handles a record found in a chunk or run: schemas and channels are registered; for a
    /// message, its header and the payload's range within `data` are returned.
    pub(super) fn record(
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

    pub(super) fn push_message(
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
pub(super) struct MessageHeader {
    channel_id: u16,
    log_time: u64,
    publish_time: u64,
}
