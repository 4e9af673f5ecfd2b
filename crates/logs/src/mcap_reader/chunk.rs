//! One chunk record: its header parsed with bounds checks, its records decompressed (zstd, lz4
//! or none, never more than declared) and CRC-checked, then walked with every length checked.

use mcap::records::op;

use super::message_stream::SegmentBatches;
use super::record_check::{check_record, FieldReader};
use super::RECORD_PREFIX;
use crate::{LogError, Message};

impl SegmentBatches<'_> {
    /// One chunk record (prefix included): its header parsed with bounds checks, its records
    /// decompressed once into a buffer that the messages then share (zero-copy payloads), the
    /// CRC checked before any record is used, and the records walked with every length checked
    /// against what is left of the chunk.
    pub(super) fn chunk_messages(
        &mut self,
        record: &[u8],
        offset: u64,
    ) -> Result<Vec<Message>, LogError> {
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

    use crate::mcap_reader::testing::open;
    use crate::LogError;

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
}
