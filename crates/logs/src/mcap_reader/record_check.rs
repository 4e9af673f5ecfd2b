//! The bounds check every record body passes before the mcap crate parses it: declared string
//! and map lengths must fit in what is left of the body (the mcap parser reserves a declared
//! length before reading it), and an attachment must have room for its CRC.

use mcap::records::op;

/// Checks, for the record types whose body holds length-prefixed strings, that each declared
/// length fits in what is left of the body, reading the fields exactly as the mcap crate's
/// parser does (its string and map layouts). `mcap::parse_record` reserves a string's declared
/// length before reading it, so without this check a tiny record could ask for up to 4 GiB.
/// Also refuses an attachment body too short for its trailing CRC (which `parse_record` would
/// slice out of bounds). Other record types pass unchanged.
pub(super) fn check_record(opcode: u8, body: &[u8]) -> Result<(), String> {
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
pub(super) struct FieldReader<'b> {
    pub(super) body: &'b [u8],
    pub(super) pos: usize,
}

impl FieldReader<'_> {
    pub(super) fn skip(&mut self, n: u64, what: &str) -> Result<(), String> {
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

    pub(super) fn u32(&mut self, what: &str) -> Result<u32, String> {
        let at = self.pos;
        self.skip(4, what)?;
        let mut b = [0u8; 4];
        b.copy_from_slice(&self.body[at..at + 4]);
        Ok(u32::from_le_bytes(b))
    }

    pub(super) fn u64(&mut self, what: &str) -> Result<u64, String> {
        let at = self.pos;
        self.skip(8, what)?;
        let mut b = [0u8; 8];
        b.copy_from_slice(&self.body[at..at + 8]);
        Ok(u64::from_le_bytes(b))
    }

    /// `u32` byte length + UTF-8 bytes.
    pub(super) fn string(&mut self, what: &str) -> Result<(), String> {
        let len = self.u32(what)?;
        self.skip(u64::from(len), what)
    }

    /// `u32` byte length, then key/value string pairs until that many bytes are consumed (the
    /// last pair may run past it, as in the mcap parser).
    pub(super) fn string_map(&mut self, what: &str) -> Result<(), String> {
        let byte_len = self.u32(what)? as usize;
        let start = self.pos;
        while self.pos - start < byte_len {
            self.string(what)?;
            self.string(what)?;
        }
        Ok(())
    }

    /// `u32` byte length, then fixed-size entries until that many bytes are consumed.
    pub(super) fn int_map(&mut self, entry: u64, what: &str) -> Result<(), String> {
        let byte_len = self.u32(what)? as usize;
        let start = self.pos;
        while self.pos - start < byte_len {
            self.skip(entry, what)?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)] // tests: a failed unwrap is a failed test

    use mcap::records::op;

    use super::check_record;
    use crate::mcap_reader::testing::{open, HUGE_TOPIC};
    use crate::LogError;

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
