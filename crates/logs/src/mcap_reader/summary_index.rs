//! The summary section: its records checked, then read through the mcap crate's sans-io
//! `SummaryReader` into the file's layout (chunk index), schemas, channels, attachments and
//! metadata, each index entry verified against the record it points at.

use std::sync::Arc;

use mcap::records::op;
use mcap::sans_io::summary_reader::{SummaryReadEvent, SummaryReader, SummaryReaderOptions};

use super::record_check::check_record;
use super::{compression_name, McapLog, Segment, RECORD_PREFIX};
use crate::{AttachmentInfo, Channel, MetadataInfo, SchemaText};

impl McapLog {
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
    pub(super) fn read_summary(&mut self) -> Result<bool, String> {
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
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)] // tests: a failed unwrap is a failed test

    use mcap::records::op;

    use crate::mcap_reader::testing::{open, HUGE_TOPIC};
    use crate::mcap_reader::MAGIC;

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
}
