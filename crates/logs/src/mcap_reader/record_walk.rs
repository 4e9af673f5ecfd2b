//! The layout without a (usable) summary: a linear walk over the data section's record
//! headers. Damage stops the walk; what came before stays readable and the damage is kept to be
//! reported after those messages.

use std::sync::Arc;

use mcap::records::op;

use super::registry::Registry;
use super::{compression_name, McapLog, Segment, LOOSE_SEGMENT_BYTES, RECORD_PREFIX};
use crate::source::read_vec_at;
use crate::{AttachmentInfo, LogError, MetadataInfo};

impl McapLog {
    /// Walks the data section record by record (reading only record prefixes and the small
    /// records), collecting segments. Damage stops the walk; what came before stays readable and
    /// the damage is reported after it.
    pub(super) fn walk(&mut self) -> Result<(), LogError> {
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
}
