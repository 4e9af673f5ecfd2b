//! Positioned reads from the underlying `Read + Seek`, each checked against
//! the file length before anything is allocated for it.

use std::io::{self, Read, Seek, SeekFrom};

use crate::record::Header;
use crate::{At, Error, Limits, Op};

/// The reader plus the file length measured once at open: every declared
/// length is compared with what is left of the file before it is trusted.
pub(crate) struct Source<R> {
    pub inner: R,
    pub len: u64,
}

/// A record read from the file: its header bytes, and where its data lies
/// (the data itself is not read, since a chunk's can be large).
pub(crate) struct FileRecord {
    pub pos: u64,
    header_raw: Vec<u8>,
    pub op: Op,
    pub data_pos: u64,
    pub data_len: u64,
}

impl FileRecord {
    /// The parsed header. The bytes were validated when the record was
    /// read, so parsing again cannot fail; the fallback is never taken.
    pub fn header(&self) -> Result<Header<'_>, Error> {
        Header::parse(&self.header_raw, At::File(self.pos))
    }

    /// Offset of the next record.
    pub fn end(&self) -> u64 {
        self.data_pos.saturating_add(self.data_len)
    }
}

impl<R: Read + Seek> Source<R> {
    pub fn new(mut inner: R) -> Result<Self, Error> {
        let len = inner
            .seek(SeekFrom::End(0))
            .map_err(|e| Error::io(At::File(0), "the file length", e))?;
        Ok(Source { inner, len })
    }

    /// Fails with `Truncated` unless `len` bytes exist at `pos`.
    pub fn check_available(
        &self,
        pos: u64,
        len: u64,
        record: Option<Op>,
        what: &'static str,
    ) -> Result<(), Error> {
        let available = self.len.saturating_sub(pos);
        if len > available {
            return Err(Error::Truncated {
                at: At::File(pos),
                record,
                what,
                needed: len,
                available,
            });
        }
        Ok(())
    }

    fn read_into(
        &mut self,
        pos: u64,
        buf: &mut [u8],
        record: Option<Op>,
        what: &'static str,
    ) -> Result<(), Error> {
        self.check_available(pos, buf.len() as u64, record, what)?;
        let at = At::File(pos);
        self.inner
            .seek(SeekFrom::Start(pos))
            .map_err(|e| Error::io(at, what, e))?;
        self.inner.read_exact(buf).map_err(|e| match e.kind() {
            // The file shrank since its length was measured.
            io::ErrorKind::UnexpectedEof => Error::Truncated {
                at,
                record,
                what,
                needed: buf.len() as u64,
                available: 0,
            },
            _ => Error::io(at, what, e),
        })
    }

    /// Reads `len` bytes at `pos` with one read. The length has been checked
    /// against the file before the buffer is allocated.
    pub fn read_vec(
        &mut self,
        pos: u64,
        len: u64,
        record: Option<Op>,
        what: &'static str,
    ) -> Result<Vec<u8>, Error> {
        self.check_available(pos, len, record, what)?;
        let len = usize::try_from(len).map_err(|_| Error::LimitExceeded {
            at: At::File(pos),
            record,
            what,
            len,
            limit: usize::MAX as u64,
        })?;
        let mut buf = vec![0; len];
        self.read_into(pos, &mut buf, record, what)?;
        Ok(buf)
    }

    pub fn read_u32(
        &mut self,
        pos: u64,
        record: Option<Op>,
        what: &'static str,
    ) -> Result<u32, Error> {
        let mut b = [0; 4];
        self.read_into(pos, &mut b, record, what)?;
        Ok(u32::from_le_bytes(b))
    }

    /// Reads the record at `pos`: header length, header, data length. The
    /// data must fit in the file, but is left unread.
    ///
    /// Errors name the record's offset (their `what` says which part of it
    /// was missing), so a cut bag is reported at the record it cut.
    pub fn read_record(&mut self, pos: u64, limits: &Limits) -> Result<FileRecord, Error> {
        self.read_record_parts(pos, limits).map_err(|e| match e {
            Error::Truncated {
                record,
                what,
                needed,
                available,
                ..
            } => Error::Truncated {
                at: At::File(pos),
                record,
                what,
                needed,
                available,
            },
            other => other,
        })
    }

    fn read_record_parts(&mut self, pos: u64, limits: &Limits) -> Result<FileRecord, Error> {
        let header_len = self.read_u32(pos, None, "record header length")?;
        if header_len > limits.max_header_len {
            return Err(Error::LimitExceeded {
                at: At::File(pos),
                record: None,
                what: "record header",
                len: header_len.into(),
                limit: limits.max_header_len.into(),
            });
        }
        let header_raw = self.read_vec(
            pos.saturating_add(4),
            header_len.into(),
            None,
            "record header",
        )?;
        let op = Header::parse(&header_raw, At::File(pos))?.op;
        let data_len_pos = pos.saturating_add(4 + u64::from(header_len));
        let data_len = u64::from(self.read_u32(data_len_pos, Some(op), "record data length")?);
        let data_pos = data_len_pos.saturating_add(4);
        self.check_available(data_pos, data_len, Some(op), "record data")?;
        Ok(FileRecord {
            pos,
            header_raw,
            op,
            data_pos,
            data_len,
        })
    }

    /// Reads a non-chunk record's data, which must be under
    /// `limits.max_record_data`.
    pub fn read_data(&mut self, record: &FileRecord, limits: &Limits) -> Result<Vec<u8>, Error> {
        if record.data_len > limits.max_record_data {
            return Err(Error::LimitExceeded {
                at: At::File(record.pos),
                record: Some(record.op),
                what: "record data",
                len: record.data_len,
                limit: limits.max_record_data,
            });
        }
        self.read_vec(
            record.data_pos,
            record.data_len,
            Some(record.op),
            "record data",
        )
    }
}
