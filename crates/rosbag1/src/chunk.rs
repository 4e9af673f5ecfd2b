//! Chunk records: reading the compressed data in one piece, decompressing
//! it with the declared size as a hint and a hard check, and listing the
//! message data records inside.

use std::collections::HashMap;
use std::fmt;
use std::io::Read;

use bytes::Bytes;

use crate::record::{Base, Records};
use crate::source::{FileRecord, Source};
use crate::{At, Connection, Error, Limits, Op};

/// How a chunk's data is compressed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Compression {
    /// Stored as is (`none`).
    None,
    /// bzip2 (`bz2`).
    Bz2,
    /// LZ4 frame format (`lz4`).
    Lz4,
}

impl Compression {
    /// The name used in the chunk header's `compression` field.
    pub fn as_str(self) -> &'static str {
        match self {
            Compression::None => "none",
            Compression::Bz2 => "bz2",
            Compression::Lz4 => "lz4",
        }
    }

    fn from_name(name: &[u8]) -> Option<Self> {
        match name {
            b"none" => Some(Compression::None),
            b"bz2" => Some(Compression::Bz2),
            b"lz4" => Some(Compression::Lz4),
            _ => None,
        }
    }
}

impl fmt::Display for Compression {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// A chunk record's header and where its data lies.
#[derive(Debug, Clone, Copy)]
pub(crate) struct ChunkHeader {
    pub pos: u64,
    pub compression: Compression,
    /// Declared uncompressed size.
    pub size: u64,
    pub data_pos: u64,
    pub data_len: u64,
}

impl ChunkHeader {
    pub fn from_record(record: &FileRecord, limits: &Limits) -> Result<Self, Error> {
        let at = At::File(record.pos);
        let header = record.header()?;
        if header.op != Op::CHUNK {
            return Err(Error::malformed(
                at,
                Some(header.op),
                format!("a chunk record ({}) here", Op::CHUNK),
            ));
        }
        let name = header.fields.require("compression")?;
        let compression =
            Compression::from_name(name).ok_or_else(|| Error::UnsupportedCompression {
                at,
                name: String::from_utf8_lossy(name).into_owned(),
            })?;
        let size = u64::from(header.fields.u32("size")?);
        for (what, len) in [
            ("uncompressed chunk size", size),
            ("chunk data", record.data_len),
        ] {
            if len > limits.max_chunk_size {
                return Err(Error::LimitExceeded {
                    at,
                    record: Some(Op::CHUNK),
                    what,
                    len,
                    limit: limits.max_chunk_size,
                });
            }
        }
        Ok(ChunkHeader {
            pos: record.pos,
            compression,
            size,
            data_pos: record.data_pos,
            data_len: record.data_len,
        })
    }

    pub fn read<R: Read + std::io::Seek>(
        src: &mut Source<R>,
        pos: u64,
        limits: &Limits,
    ) -> Result<Self, Error> {
        let record = src.read_record(pos, limits)?;
        Self::from_record(&record, limits)
    }

    /// Reads the chunk's data with one read and decompresses it. The result
    /// is exactly `size` bytes or an error.
    pub fn load<R: Read + std::io::Seek>(
        &self,
        src: &mut Source<R>,
        limits: &Limits,
    ) -> Result<Bytes, Error> {
        let raw = src.read_vec(self.data_pos, self.data_len, Some(Op::CHUNK), "chunk data")?;
        let out = match self.compression {
            Compression::None => raw,
            Compression::Bz2 => self.decode(bzip2::bufread::BzDecoder::new(&raw[..]), limits)?,
            Compression::Lz4 => {
                let decoder = lz4::Decoder::new(&raw[..]).map_err(|e| self.damaged(e))?;
                self.decode(decoder, limits)?
            }
        };
        if out.len() as u64 != self.size {
            return Err(Error::SizeMismatch {
                at: At::File(self.pos),
                compression: self.compression,
                declared: self.size,
                actual: out.len() as u64,
            });
        }
        Ok(Bytes::from(out))
    }

    fn damaged(&self, reason: impl fmt::Display) -> Error {
        Error::Decompress {
            at: At::File(self.pos),
            compression: self.compression,
            reason: reason.to_string(),
        }
    }

    /// Decompresses at most `size + 1` bytes: one byte more than declared is
    /// enough to tell that the data is longer than its header says, and the
    /// declared size (itself capped by `max_chunk_size`) bounds the memory
    /// a decompression bomb can take. The declared size is only a hint for
    /// the first allocation, which is capped by `max_prealloc`.
    fn decode(&self, decoder: impl Read, limits: &Limits) -> Result<Vec<u8>, Error> {
        let prealloc = usize::try_from(self.size)
            .unwrap_or(usize::MAX)
            .min(limits.max_prealloc);
        let mut out = Vec::with_capacity(prealloc);
        decoder
            .take(self.size.saturating_add(1))
            .read_to_end(&mut out)
            .map_err(|e| self.damaged(e))?;
        if out.len() as u64 > self.size {
            return Err(self.damaged(format!(
                "it decompresses to more than the declared {} bytes",
                self.size
            )));
        }
        Ok(out)
    }
}

/// One message data record inside a chunk's decompressed data.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Entry {
    pub time_ns: u64,
    pub conn: u32,
    /// Byte range of the message data in the chunk's decompressed data.
    pub start: usize,
    pub end: usize,
}

/// What a chunk holds.
pub(crate) struct ParsedChunk {
    /// The wanted messages, in file order.
    pub entries: Vec<Entry>,
    /// Messages per connection (all of them, wanted or not), by id.
    pub counts: Vec<(u32, u64)>,
    /// Earliest and latest message time, over all messages.
    pub time_range: Option<(u64, u64)>,
    /// Connection records found in the chunk (only when asked for).
    pub connections: Vec<Connection>,
}

/// Lists the records of a chunk's decompressed `data`. A message whose
/// connection is not `known` is an error; only `wanted` messages are kept.
pub(crate) fn parse_chunk(
    data: &[u8],
    chunk_pos: u64,
    limits: &Limits,
    known: impl Fn(u32) -> bool,
    wanted: impl Fn(u32) -> bool,
    collect_connections: bool,
) -> Result<ParsedChunk, Error> {
    let base = Base::Chunk(chunk_pos);
    let mut entries = Vec::new();
    let mut counts: HashMap<u32, u64> = HashMap::new();
    let mut time_range: Option<(u64, u64)> = None;
    let mut connections = Vec::new();
    for record in Records::new(data, base, limits) {
        let record = record?;
        let fields = &record.header.fields;
        match record.header.op {
            Op::MESSAGE_DATA => {
                let conn = fields.u32("conn")?;
                let time_ns = fields.time("time")?;
                if !known(conn) {
                    return Err(Error::UnknownConnection {
                        at: fields.at,
                        conn,
                    });
                }
                *counts.entry(conn).or_default() += 1;
                time_range = Some(match time_range {
                    None => (time_ns, time_ns),
                    Some((lo, hi)) => (lo.min(time_ns), hi.max(time_ns)),
                });
                if wanted(conn) {
                    entries.push(Entry {
                        time_ns,
                        conn,
                        start: record.data_start,
                        end: record.data_start + record.data.len(),
                    });
                }
            }
            Op::CONNECTION if collect_connections => {
                connections.push(Connection::parse(
                    &record.header,
                    record.data,
                    base.at(record.data_start),
                )?);
            }
            // Only message data and connection records belong in a chunk;
            // anything else is skipped rather than rejected, as a later
            // writer may add record types old readers can step over.
            _ => {}
        }
    }
    let mut counts: Vec<(u32, u64)> = counts.into_iter().collect();
    counts.sort_unstable();
    Ok(ParsedChunk {
        entries,
        counts,
        time_range,
        connections,
    })
}
