//! Reading box payloads: a cursor whose every read is bounds-checked, and the walk over a
//! payload's child boxes.

/// A bounds-checked big-endian reader over one box payload.
pub(crate) struct Cursor<'a> {
    data: &'a [u8],
    pos: usize,
}

/// What a malformed payload reports (the caller adds the file and box).
pub(crate) type Short = String;

impl<'a> Cursor<'a> {
    pub(crate) fn new(data: &'a [u8]) -> Self {
        Cursor { data, pos: 0 }
    }

    pub(crate) fn remaining(&self) -> usize {
        self.data.len() - self.pos
    }

    pub(crate) fn bytes(&mut self, n: usize) -> Result<&'a [u8], Short> {
        if n > self.remaining() {
            return Err(format!(
                "needs {n} more bytes at offset {}, has {}",
                self.pos,
                self.remaining()
            ));
        }
        let out = &self.data[self.pos..self.pos + n];
        self.pos += n;
        Ok(out)
    }

    pub(crate) fn skip(&mut self, n: usize) -> Result<(), Short> {
        self.bytes(n).map(|_| ())
    }

    pub(crate) fn u8(&mut self) -> Result<u8, Short> {
        Ok(self.bytes(1)?[0])
    }

    pub(crate) fn u16(&mut self) -> Result<u16, Short> {
        let b = self.bytes(2)?;
        Ok(u16::from_be_bytes([b[0], b[1]]))
    }

    pub(crate) fn u32(&mut self) -> Result<u32, Short> {
        let b = self.bytes(4)?;
        Ok(u32::from_be_bytes([b[0], b[1], b[2], b[3]]))
    }

    pub(crate) fn u64(&mut self) -> Result<u64, Short> {
        let b = self.bytes(8)?;
        let mut a = [0u8; 8];
        a.copy_from_slice(b);
        Ok(u64::from_be_bytes(a))
    }

    /// A full box's version and flags.
    pub(crate) fn version_flags(&mut self) -> Result<(u8, u32), Short> {
        let v = self.u32()?;
        Ok(((v >> 24) as u8, v & 0x00ff_ffff))
    }

    /// A table of `count` entries of `entry_bytes` each: checked against what the payload
    /// holds before anything is allocated for it.
    pub(crate) fn table(&mut self, count: u32, entry_bytes: usize) -> Result<Cursor<'a>, Short> {
        let need = (count as usize)
            .checked_mul(entry_bytes)
            .ok_or_else(|| format!("a table of {count} entries overflows"))?;
        if need > self.remaining() {
            return Err(format!(
                "a table of {count} entries × {entry_bytes} bytes needs {need} bytes, the box has {}",
                self.remaining()
            ));
        }
        Ok(Cursor::new(self.bytes(need)?))
    }
}

/// A box: its type and payload.
pub(crate) type BoxRef<'a> = ([u8; 4], &'a [u8]);

/// The child boxes of a payload; an error for a size that does not fit.
pub(crate) fn children(data: &[u8]) -> Result<Vec<BoxRef<'_>>, Short> {
    let mut out = Vec::new();
    let mut c = Cursor::new(data);
    while c.remaining() > 0 {
        let start = c.pos;
        let size32 = c.u32()?;
        let mut kind = [0u8; 4];
        kind.copy_from_slice(c.bytes(4)?);
        let (header, size) = match size32 {
            0 => (8, (data.len() - start) as u64),
            1 => (16, c.u64()?),
            s => (8, u64::from(s)),
        };
        if size < header as u64 || size > (data.len() - start) as u64 {
            return Err(format!(
                "box '{}' at offset {start} claims {size} bytes, {} remain",
                fourcc(&kind),
                data.len() - start
            ));
        }
        let payload = c.bytes(size as usize - header)?;
        out.push((kind, payload));
    }
    Ok(out)
}

/// The first child of type `kind`.
pub(crate) fn child<'a>(kids: &[([u8; 4], &'a [u8])], kind: &[u8; 4]) -> Option<&'a [u8]> {
    kids.iter().find(|(k, _)| k == kind).map(|(_, p)| *p)
}

/// A four-character code as text (non-printable bytes escaped).
pub(crate) fn fourcc(kind: &[u8; 4]) -> String {
    kind.iter()
        .map(|&b| {
            if b.is_ascii_graphic() || b == b' ' {
                (b as char).to_string()
            } else {
                format!("\\x{b:02x}")
            }
        })
        .collect()
}

/// Appends a box: size, type, payload.
pub(crate) fn put_box(out: &mut Vec<u8>, kind: &[u8; 4], payload: &[u8]) {
    out.extend_from_slice(&((payload.len() + 8) as u32).to_be_bytes());
    out.extend_from_slice(kind);
    out.extend_from_slice(payload);
}

/// Appends a full box: size, type, version and flags, payload.
pub(crate) fn put_full_box(
    out: &mut Vec<u8>,
    kind: &[u8; 4],
    version: u8,
    flags: u32,
    payload: &[u8],
) {
    let mut p = Vec::with_capacity(payload.len() + 4);
    p.extend_from_slice(&((u32::from(version) << 24) | (flags & 0x00ff_ffff)).to_be_bytes());
    p.extend_from_slice(payload);
    put_box(out, kind, &p);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sizes_past_the_payload_are_errors() {
        let mut b = Vec::new();
        put_box(&mut b, b"free", &[1, 2, 3]);
        assert_eq!(children(&b).expect("one box").len(), 1);
        b[3] = 200;
        assert!(children(&b).is_err());
        assert!(children(&b[..5]).is_err());
        let mut c = Cursor::new(&[0, 0, 0, 9]);
        assert!(c.table(u32::MAX, 8).is_err());
    }
}
