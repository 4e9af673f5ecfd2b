//! Parses a message definition from the start of the input and decodes the rest with it,
//! in both wire encodings; whatever decodes is also serialized and read by path.
//!
//! Input layout: byte 0 picks the dialect (bit 0) and whether the payload gets a valid
//! little-endian CDR header (bit 1); bytes 1..3 are the definition length (u16 LE); then
//! the definition text (lossy UTF-8), then the payload.

#![no_main]

use libfuzzer_sys::fuzz_target;
use quovla_rosmsg::{Dialect, Schema, WireEncoding};

fuzz_target!(|data: &[u8]| {
    let Some((&flags, rest)) = data.split_first() else {
        return;
    };
    let Some((len, rest)) = rest.split_first_chunk::<2>() else {
        return;
    };
    let len = usize::from(u16::from_le_bytes(*len)).min(rest.len());
    let (text, payload) = rest.split_at(len);
    let text = String::from_utf8_lossy(text);
    let dialect = if flags & 1 == 0 {
        Dialect::Ros2
    } else {
        Dialect::Ros1
    };
    let Ok(schema) = Schema::parse("fuzz/msg/Root", &text, dialect) else {
        return;
    };
    let mut cdr = Vec::with_capacity(payload.len() + 4);
    if flags & 2 != 0 {
        cdr.extend_from_slice(&[0, 1, 0, 0]);
    }
    cdr.extend_from_slice(payload);
    for (bytes, encoding) in [(payload, WireEncoding::Ros1), (&cdr[..], WireEncoding::Cdr)] {
        if let Ok((value, used)) = schema.decode_prefix(bytes, encoding) {
            assert!(used <= bytes.len());
            let _ = serde_json::to_vec(&value);
            if let Some(first) = schema.root().fields().first() {
                let _ = value.path(&first.name);
                let _ = schema.path_type(&first.name);
            }
        }
    }
});
