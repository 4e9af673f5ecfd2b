//! Record framing: `header_len u32, header fields, data_len u32, data`, and
//! the `field_len u32, name=value` header fields.
//!
//! Everything here works on byte slices whose length is already known, so
//! every declared length is checked against what is actually there before it
//! is used.

use crate::{At, Error, Limits, Op};

/// Reads a little-endian u32 at `pos`, if four bytes are there.
pub(crate) fn le_u32(buf: &[u8], pos: usize) -> Option<u32> {
    let bytes = buf.get(pos..pos.checked_add(4)?)?;
    Some(u32::from_le_bytes(bytes.try_into().ok()?))
}

/// Reads a little-endian u64 at `pos`, if eight bytes are there.
pub(crate) fn le_u64(buf: &[u8], pos: usize) -> Option<u64> {
    let bytes = buf.get(pos..pos.checked_add(8)?)?;
    Some(u64::from_le_bytes(bytes.try_into().ok()?))
}

/// A ROS time (`u32` seconds then `u32` nanoseconds, little-endian) at
/// `pos`, as nanoseconds since the epoch. Cannot overflow: at most
/// (2^32 - 1) * 10^9 + 2^32 - 1, which is below 2^63.
pub(crate) fn le_time(buf: &[u8], pos: usize) -> Option<u64> {
    let sec = le_u32(buf, pos)?;
    let nsec = le_u32(buf, pos + 4)?;
    Some(u64::from(sec) * 1_000_000_000 + u64::from(nsec))
}

/// Iterates over `field_len, name=value` fields. Yields `Err(description)`
/// once, then stops, when the list is malformed.
struct FieldIter<'a> {
    rest: &'a [u8],
}

impl<'a> Iterator for FieldIter<'a> {
    type Item = Result<(&'a [u8], &'a [u8]), String>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.rest.is_empty() {
            return None;
        }
        let Some(len) = le_u32(self.rest, 0) else {
            let n = self.rest.len();
            self.rest = &[];
            return Some(Err(format!(
                "a 4-byte header field length, found {n} bytes"
            )));
        };
        let body = &self.rest[4..];
        let len = len as usize;
        if len > body.len() {
            self.rest = &[];
            return Some(Err(format!(
                "a header field of {len} bytes, but only {} remain in the header",
                body.len()
            )));
        }
        let (field, tail) = body.split_at(len);
        self.rest = tail;
        match field.iter().position(|&b| b == b'=') {
            Some(eq) => Some(Ok((&field[..eq], &field[eq + 1..]))),
            None => {
                self.rest = &[];
                Some(Err(format!(
                    "a `name=value` header field, found {:?} without `=`",
                    String::from_utf8_lossy(&field[..field.len().min(32)])
                )))
            }
        }
    }
}

/// A validated list of header fields (a record header, or a connection
/// record's data, which uses the same encoding).
#[derive(Clone, Copy)]
pub(crate) struct Fields<'a> {
    raw: &'a [u8],
    /// Where the list starts, for errors.
    pub at: At,
    /// The record the list belongs to, for errors.
    pub record: Option<Op>,
}

impl<'a> Fields<'a> {
    /// Checks the whole list's framing once, so lookups can trust it.
    pub fn parse(raw: &'a [u8], at: At, record: Option<Op>) -> Result<Self, Error> {
        for field in (FieldIter { rest: raw }) {
            if let Err(expected) = field {
                return Err(Error::malformed(at, record, expected));
            }
        }
        Ok(Fields { raw, at, record })
    }

    /// The first field called `name`. Duplicates are not allowed by the
    /// format; the first one wins.
    pub fn get(&self, name: &str) -> Option<&'a [u8]> {
        FieldIter { rest: self.raw }
            .map_while(Result::ok)
            .find(|(n, _)| *n == name.as_bytes())
            .map(|(_, v)| v)
    }

    pub fn require(&self, name: &str) -> Result<&'a [u8], Error> {
        self.get(name).ok_or_else(|| {
            Error::malformed(self.at, self.record, format!("a `{name}` header field"))
        })
    }

    fn sized(&self, name: &str, size: usize, what: &str) -> Result<&'a [u8], Error> {
        let value = self.require(name)?;
        if value.len() != size {
            return Err(Error::malformed(
                self.at,
                self.record,
                format!(
                    "field `{name}` to be {what} ({size} bytes), found {} bytes",
                    value.len()
                ),
            ));
        }
        Ok(value)
    }

    pub fn u32(&self, name: &str) -> Result<u32, Error> {
        let v = self.sized(name, 4, "a u32")?;
        le_u32(v, 0).ok_or_else(|| Error::malformed(self.at, self.record, "a u32"))
    }

    pub fn u64(&self, name: &str) -> Result<u64, Error> {
        let v = self.sized(name, 8, "a u64")?;
        le_u64(v, 0).ok_or_else(|| Error::malformed(self.at, self.record, "a u64"))
    }

    /// A time field, in nanoseconds.
    pub fn time(&self, name: &str) -> Result<u64, Error> {
        let v = self.sized(name, 8, "a time")?;
        le_time(v, 0).ok_or_else(|| Error::malformed(self.at, self.record, "a time"))
    }

    fn utf8(&self, name: &str, value: &[u8]) -> Result<String, Error> {
        String::from_utf8(value.to_vec()).map_err(|e| {
            Error::malformed(
                self.at,
                self.record,
                format!(
                    "field `{name}` to be UTF-8, found an invalid byte at {}",
                    e.utf8_error().valid_up_to()
                ),
            )
        })
    }

    pub fn string(&self, name: &str) -> Result<String, Error> {
        let value = self.require(name)?;
        self.utf8(name, value)
    }

    pub fn opt_string(&self, name: &str) -> Result<Option<String>, Error> {
        self.get(name).map(|v| self.utf8(name, v)).transpose()
    }
}

/// A record header: its fields plus the `op` code every record must have.
#[derive(Clone, Copy)]
pub(crate) struct Header<'a> {
    pub fields: Fields<'a>,
    pub op: Op,
}

impl<'a> Header<'a> {
    pub fn parse(raw: &'a [u8], at: At) -> Result<Self, Error> {
        let fields = Fields::parse(raw, at, None)?;
        let op = match fields.get("op") {
            Some([op]) => Op(*op),
            Some(other) => {
                return Err(Error::malformed(
                    at,
                    None,
                    format!("a 1-byte `op` field, found {} bytes", other.len()),
                ))
            }
            None => return Err(Error::malformed(at, None, "an `op` header field")),
        };
        Ok(Header {
            fields: Fields {
                record: Some(op),
                ..fields
            },
            op,
        })
    }
}

/// How offsets inside an in-memory buffer map to locations.
#[derive(Clone, Copy)]
pub(crate) enum Base {
    /// The buffer was read from this file offset.
    File(u64),
    /// The buffer is the decompressed data of the chunk at this file offset.
    Chunk(u64),
}

impl Base {
    pub fn at(self, offset: usize) -> At {
        match self {
            Base::File(base) => At::File(base.saturating_add(offset as u64)),
            Base::Chunk(chunk) => At::Chunk {
                chunk,
                offset: offset as u64,
            },
        }
    }
}

/// One record of an in-memory buffer.
pub(crate) struct Record<'a> {
    pub header: Header<'a>,
    /// Offset of the data in the buffer.
    pub data_start: usize,
    pub data: &'a [u8],
}

/// Iterates over the records of an in-memory buffer (a chunk's decompressed
/// data, or the index section). After the first error it stops.
pub(crate) struct Records<'a> {
    buf: &'a [u8],
    pos: usize,
    base: Base,
    max_header_len: u32,
}

impl<'a> Records<'a> {
    pub fn new(buf: &'a [u8], base: Base, limits: &Limits) -> Self {
        Records {
            buf,
            pos: 0,
            base,
            max_header_len: limits.max_header_len,
        }
    }

    fn read(&mut self) -> Result<Record<'a>, Error> {
        let start = self.pos;
        let at = self.base.at(start);
        let rest = &self.buf[start..];
        let truncated = |record, what, needed: usize, available: usize| Error::Truncated {
            at,
            record,
            what,
            needed: needed as u64,
            available: available as u64,
        };
        let header_len = le_u32(rest, 0)
            .ok_or_else(|| truncated(None, "record header length", 4, rest.len()))?;
        if header_len > self.max_header_len {
            return Err(Error::LimitExceeded {
                at,
                record: None,
                what: "record header",
                len: header_len.into(),
                limit: self.max_header_len.into(),
            });
        }
        let header_len = header_len as usize;
        let header_raw = rest
            .get(4..4 + header_len)
            .ok_or_else(|| truncated(None, "record header", header_len, rest.len() - 4))?;
        let header = Header::parse(header_raw, at)?;
        let data_len_pos = 4 + header_len;
        let data_len = le_u32(rest, data_len_pos).ok_or_else(|| {
            truncated(
                Some(header.op),
                "record data length",
                4,
                rest.len() - data_len_pos,
            )
        })? as usize;
        let data_pos = data_len_pos + 4;
        let data = data_pos
            .checked_add(data_len)
            .and_then(|end| rest.get(data_pos..end))
            .ok_or_else(|| {
                truncated(
                    Some(header.op),
                    "record data",
                    data_len,
                    rest.len() - data_pos,
                )
            })?;
        // Every record is at least 8 bytes, so this always moves forward.
        self.pos = start + data_pos + data_len;
        Ok(Record {
            header,
            data_start: start + data_pos,
            data,
        })
    }
}

impl<'a> Iterator for Records<'a> {
    type Item = Result<Record<'a>, Error>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.pos >= self.buf.len() {
            return None;
        }
        let record = self.read();
        if record.is_err() {
            self.pos = self.buf.len();
        }
        Some(record)
    }
}
