//! MessagePack values: the subset openpi's `msgpack_numpy` writes and reads, decoded from a
//! byte slice without trusting any length in it.
//!
//! Every length prefix is checked against the bytes that are left before anything is
//! allocated (an array or map of `n` entries needs at least `n` more bytes, a string or bin
//! of `n` bytes exactly `n`), and nesting is capped, so a hostile frame costs at most a
//! small multiple of its own size and cannot overflow the stack.

use std::fmt;

/// A decoded MessagePack value.
#[derive(Debug, Clone, PartialEq)]
pub enum Value {
    /// `nil`.
    Nil,
    /// `true` / `false`.
    Bool(bool),
    /// A signed integer (negative fixint, int 8–64).
    Int(i64),
    /// An unsigned integer (positive fixint, uint 8–64).
    UInt(u64),
    /// float 32.
    F32(f32),
    /// float 64.
    F64(f64),
    /// A UTF-8 string (str family).
    Str(String),
    /// Raw bytes (bin family).
    Bin(Vec<u8>),
    /// An array.
    Array(Vec<Value>),
    /// A map, in wire order (keys may be of any type: openpi's arrays use bin keys).
    Map(Vec<(Value, Value)>),
    /// An extension value: type and payload.
    Ext(i8, Vec<u8>),
}

/// Why a frame is not one MessagePack value.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum DecodeError {
    /// The frame ends inside a value.
    #[error("msgpack: the frame ends inside a value (at byte {at}, {needed} more bytes needed)")]
    Truncated {
        /// Where the value that did not fit starts.
        at: usize,
        /// How many bytes it still needed.
        needed: u64,
    },
    /// A byte that starts no MessagePack value (0xc1 is never used).
    #[error("msgpack: byte 0x{byte:02x} at {at} starts no value")]
    BadMarker {
        /// The byte.
        byte: u8,
        /// Where.
        at: usize,
    },
    /// A str whose bytes are not UTF-8.
    #[error("msgpack: the string at byte {at} is not UTF-8")]
    BadUtf8 {
        /// Where the string starts.
        at: usize,
    },
    /// More nesting than [`MAX_DEPTH`].
    #[error("msgpack: nested deeper than {MAX_DEPTH} levels")]
    TooDeep,
    /// More values than [`MAX_VALUES`].
    #[error("msgpack: more than {MAX_VALUES} values (numpy arrays travel as bytes, not as lists)")]
    TooMany,
    /// Bytes after the one value.
    #[error("msgpack: {extra} bytes after the value")]
    Trailing {
        /// How many.
        extra: usize,
    },
}

/// Arrays and maps nested deeper than this are refused (an observation is 3 levels deep).
pub const MAX_DEPTH: usize = 32;
/// Values in one frame at most: each decoded value takes about 32 bytes however few bytes
/// it had on the wire, so this caps a frame's decoded size at a few MiB (an observation
/// has a few dozen values; its arrays are single bin values).
pub const MAX_VALUES: usize = 100_000;

/// Decodes exactly one value filling `bytes`.
pub fn decode(bytes: &[u8]) -> Result<Value, DecodeError> {
    let mut reader = Reader {
        bytes,
        at: 0,
        values: 0,
    };
    let value = reader.value(0)?;
    match bytes.len() - reader.at {
        0 => Ok(value),
        extra => Err(DecodeError::Trailing { extra }),
    }
}

struct Reader<'a> {
    bytes: &'a [u8],
    at: usize,
    values: usize,
}

impl<'a> Reader<'a> {
    fn left(&self) -> usize {
        self.bytes.len() - self.at
    }

    fn take(&mut self, n: u64) -> Result<&'a [u8], DecodeError> {
        let left = self.left() as u64;
        if n > left {
            return Err(DecodeError::Truncated {
                at: self.at,
                needed: n - left,
            });
        }
        let start = self.at;
        // n <= left <= usize::MAX
        self.at += n as usize;
        Ok(&self.bytes[start..self.at])
    }

    fn uint(&mut self, width: usize) -> Result<u64, DecodeError> {
        let raw = self.take(width as u64)?;
        Ok(raw.iter().fold(0u64, |acc, &b| (acc << 8) | u64::from(b)))
    }

    /// A length that must be matched by at least `per_item` bytes each still in the frame.
    fn count(&self, n: u64, per_item: u64) -> Result<usize, DecodeError> {
        let needed = n.saturating_mul(per_item);
        let left = self.left() as u64;
        if needed > left {
            return Err(DecodeError::Truncated {
                at: self.at,
                needed: needed - left,
            });
        }
        Ok(n as usize)
    }

    fn value(&mut self, depth: usize) -> Result<Value, DecodeError> {
        if depth > MAX_DEPTH {
            return Err(DecodeError::TooDeep);
        }
        self.values += 1;
        if self.values > MAX_VALUES {
            return Err(DecodeError::TooMany);
        }
        let at = self.at;
        let marker = self.take(1)?[0];
        Ok(match marker {
            0x00..=0x7f => Value::UInt(u64::from(marker)),
            0x80..=0x8f => self.map(u64::from(marker & 0x0f), depth)?,
            0x90..=0x9f => self.array(u64::from(marker & 0x0f), depth)?,
            0xa0..=0xbf => self.str(u64::from(marker & 0x1f), at)?,
            0xc0 => Value::Nil,
            0xc2 => Value::Bool(false),
            0xc3 => Value::Bool(true),
            0xc4..=0xc6 => {
                let n = self.uint(1 << (marker - 0xc4))?;
                Value::Bin(self.take(n)?.to_vec())
            }
            0xc7..=0xc9 => {
                let n = self.uint(1 << (marker - 0xc7))?;
                let kind = self.take(1)?[0] as i8;
                Value::Ext(kind, self.take(n)?.to_vec())
            }
            0xca => Value::F32(f32::from_bits(self.uint(4)? as u32)),
            0xcb => Value::F64(f64::from_bits(self.uint(8)?)),
            0xcc..=0xcf => Value::UInt(self.uint(1 << (marker - 0xcc))?),
            0xd0 => Value::Int(i64::from(self.uint(1)? as u8 as i8)),
            0xd1 => Value::Int(i64::from(self.uint(2)? as u16 as i16)),
            0xd2 => Value::Int(i64::from(self.uint(4)? as u32 as i32)),
            0xd3 => Value::Int(self.uint(8)? as i64),
            0xd4..=0xd8 => {
                let kind = self.take(1)?[0] as i8;
                Value::Ext(kind, self.take(1 << (marker - 0xd4))?.to_vec())
            }
            0xd9..=0xdb => {
                let n = self.uint(1 << (marker - 0xd9))?;
                self.str(n, at)?
            }
            0xdc | 0xdd => {
                let n = self.uint(2 << (marker - 0xdc))?;
                self.array(n, depth)?
            }
            0xde | 0xdf => {
                let n = self.uint(2 << (marker - 0xde))?;
                self.map(n, depth)?
            }
            0xe0..=0xff => Value::Int(i64::from(marker as i8)),
            0xc1 => return Err(DecodeError::BadMarker { byte: marker, at }),
        })
    }

    fn str(&mut self, n: u64, at: usize) -> Result<Value, DecodeError> {
        let raw = self.take(n)?;
        std::str::from_utf8(raw)
            .map(|s| Value::Str(s.to_string()))
            .map_err(|_| DecodeError::BadUtf8 { at })
    }

    fn array(&mut self, n: u64, depth: usize) -> Result<Value, DecodeError> {
        let n = self.count(n, 1)?;
        let mut items = Vec::with_capacity(n);
        for _ in 0..n {
            items.push(self.value(depth + 1)?);
        }
        Ok(Value::Array(items))
    }

    fn map(&mut self, n: u64, depth: usize) -> Result<Value, DecodeError> {
        let n = self.count(n, 2)?;
        let mut entries = Vec::with_capacity(n);
        for _ in 0..n {
            let key = self.value(depth + 1)?;
            let value = self.value(depth + 1)?;
            entries.push((key, value));
        }
        Ok(Value::Map(entries))
    }
}

/// Appends the shortest encoding of `value` to `out`.
pub fn encode(value: &Value, out: &mut Vec<u8>) {
    match value {
        Value::Nil => out.push(0xc0),
        Value::Bool(b) => out.push(if *b { 0xc3 } else { 0xc2 }),
        Value::UInt(v) => encode_uint(*v, out),
        Value::Int(v) if *v >= 0 => encode_uint(*v as u64, out),
        Value::Int(v) => encode_negative(*v, out),
        Value::F32(v) => {
            out.push(0xca);
            out.extend_from_slice(&v.to_bits().to_be_bytes());
        }
        Value::F64(v) => {
            out.push(0xcb);
            out.extend_from_slice(&v.to_bits().to_be_bytes());
        }
        Value::Str(s) => {
            encode_len(
                s.len(),
                [Some(0xa0), Some(0xd9), Some(0xda), Some(0xdb)],
                31,
                out,
            );
            out.extend_from_slice(s.as_bytes());
        }
        Value::Bin(b) => {
            encode_len(b.len(), [None, Some(0xc4), Some(0xc5), Some(0xc6)], 0, out);
            out.extend_from_slice(b);
        }
        Value::Array(items) => {
            encode_len(
                items.len(),
                [Some(0x90), None, Some(0xdc), Some(0xdd)],
                15,
                out,
            );
            for item in items {
                encode(item, out);
            }
        }
        Value::Map(entries) => {
            encode_len(
                entries.len(),
                [Some(0x80), None, Some(0xde), Some(0xdf)],
                15,
                out,
            );
            for (k, v) in entries {
                encode(k, out);
                encode(v, out);
            }
        }
        Value::Ext(kind, data) => {
            encode_len(
                data.len(),
                [None, Some(0xc7), Some(0xc8), Some(0xc9)],
                0,
                out,
            );
            out.push(*kind as u8);
            out.extend_from_slice(data);
        }
    }
}

fn encode_uint(v: u64, out: &mut Vec<u8>) {
    match v {
        0..=0x7f => out.push(v as u8),
        0x80..=0xff => out.extend_from_slice(&[0xcc, v as u8]),
        0x100..=0xffff => {
            out.push(0xcd);
            out.extend_from_slice(&(v as u16).to_be_bytes());
        }
        0x1_0000..=0xffff_ffff => {
            out.push(0xce);
            out.extend_from_slice(&(v as u32).to_be_bytes());
        }
        _ => {
            out.push(0xcf);
            out.extend_from_slice(&v.to_be_bytes());
        }
    }
}

fn encode_negative(v: i64, out: &mut Vec<u8>) {
    if v >= -32 {
        out.push(v as i8 as u8);
    } else if v >= i64::from(i8::MIN) {
        out.extend_from_slice(&[0xd0, v as i8 as u8]);
    } else if v >= i64::from(i16::MIN) {
        out.push(0xd1);
        out.extend_from_slice(&(v as i16).to_be_bytes());
    } else if v >= i64::from(i32::MIN) {
        out.push(0xd2);
        out.extend_from_slice(&(v as i32).to_be_bytes());
    } else {
        out.push(0xd3);
        out.extend_from_slice(&v.to_be_bytes());
    }
}

/// A length with its marker: `fix` (the fix-family base, used up to `fix_max`), then the
/// 8-, 16- and 32-bit forms where the family has them.
fn encode_len(n: usize, markers: [Option<u8>; 4], fix_max: usize, out: &mut Vec<u8>) {
    match markers {
        [Some(fix), ..] if n <= fix_max => out.push(fix | n as u8),
        [_, Some(m8), ..] if n <= 0xff => out.extend_from_slice(&[m8, n as u8]),
        [_, _, Some(m16), _] if n <= 0xffff => {
            out.push(m16);
            out.extend_from_slice(&(n as u16).to_be_bytes());
        }
        [_, _, _, Some(m32)] => {
            out.push(m32);
            // Frames are capped far below 4 GiB, so every length fits.
            out.extend_from_slice(&(n.min(u32::MAX as usize) as u32).to_be_bytes());
        }
        _ => unreachable!("every family has a 32-bit form"),
    }
}

impl Value {
    /// The string, when this is a str.
    pub fn as_str(&self) -> Option<&str> {
        match self {
            Value::Str(s) => Some(s),
            _ => None,
        }
    }

    /// The entry under `key` of a map, matching a str or a bin key of the same bytes.
    pub fn get(&self, key: &str) -> Option<&Value> {
        match self {
            Value::Map(entries) => entries.iter().find_map(|(k, v)| match k {
                Value::Str(s) if s == key => Some(v),
                Value::Bin(b) if b.as_slice() == key.as_bytes() => Some(v),
                _ => None,
            }),
            _ => None,
        }
    }

    /// The integer, when this is one that fits `i64`.
    pub fn as_i64(&self) -> Option<i64> {
        match *self {
            Value::Int(v) => Some(v),
            Value::UInt(v) => i64::try_from(v).ok(),
            _ => None,
        }
    }

    /// What kind of value this is, for error messages.
    pub fn kind(&self) -> &'static str {
        match self {
            Value::Nil => "nil",
            Value::Bool(_) => "a bool",
            Value::Int(_) | Value::UInt(_) => "an integer",
            Value::F32(_) | Value::F64(_) => "a float",
            Value::Str(_) => "a string",
            Value::Bin(_) => "bytes",
            Value::Array(_) => "a list",
            Value::Map(_) => "a map",
            Value::Ext(..) => "an extension value",
        }
    }

    /// A map with str keys, in the given order.
    pub fn map<K: Into<String>>(entries: impl IntoIterator<Item = (K, Value)>) -> Value {
        Value::Map(
            entries
                .into_iter()
                .map(|(k, v)| (Value::Str(k.into()), v))
                .collect(),
        )
    }
}

impl fmt::Display for Value {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.kind())
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)] // tests: a failed unwrap is a failed test
    use super::*;

    fn round_trip(v: Value) {
        let mut out = Vec::new();
        encode(&v, &mut out);
        assert_eq!(decode(&out), Ok(v));
    }

    #[test]
    fn every_value_survives_encoding() {
        for v in [
            0u64,
            1,
            127,
            128,
            255,
            256,
            65535,
            65536,
            u32::MAX as u64 + 1,
            u64::MAX,
        ] {
            round_trip(Value::UInt(v));
        }
        for v in [
            -1i64,
            -32,
            -33,
            -128,
            -129,
            -32768,
            -32769,
            i32::MIN as i64 - 1,
            i64::MIN,
        ] {
            round_trip(Value::Int(v));
        }
        round_trip(Value::F32(1.5));
        round_trip(Value::F64(-2.25));
        round_trip(Value::Str("x".repeat(31)));
        round_trip(Value::Str("x".repeat(300)));
        round_trip(Value::Bin(vec![7; 70000]));
        round_trip(Value::Array((0..20).map(Value::UInt).collect()));
        round_trip(Value::map([("a", Value::Nil), ("b", Value::Bool(true))]));
        round_trip(Value::Ext(-3, vec![1, 2, 3]));
    }

    #[test]
    fn lengths_past_the_frame_are_refused_before_allocating() {
        // array 32 of 4 billion entries, map 32 likewise, bin 32 of 4 GB: 5 bytes each.
        for frame in [
            &[0xdd, 0xff, 0xff, 0xff, 0xff][..],
            &[0xdf, 0xff, 0xff, 0xff, 0xff],
            &[0xc6, 0xff, 0xff, 0xff, 0xff],
            &[0xdb, 0xff, 0xff, 0xff, 0xff],
        ] {
            assert!(
                matches!(decode(frame), Err(DecodeError::Truncated { .. })),
                "{frame:?}"
            );
        }
    }

    #[test]
    fn every_cut_of_a_frame_is_an_error_not_a_panic() {
        let v = Value::map([
            (
                "a",
                Value::Array(vec![Value::F64(1.0), Value::Str("yz".into())]),
            ),
            ("b", Value::Bin(vec![1, 2, 3])),
            ("c", Value::Int(-1000)),
        ]);
        let mut out = Vec::new();
        encode(&v, &mut out);
        for cut in 0..out.len() {
            assert!(decode(&out[..cut]).is_err(), "cut at {cut}");
        }
        out.push(0);
        assert_eq!(decode(&out), Err(DecodeError::Trailing { extra: 1 }));
    }

    #[test]
    fn a_frame_of_many_tiny_values_is_refused() {
        // array 32 of 64 M nils: 64 MiB on the wire, 2 GiB decoded, without the cap.
        let mut frame = vec![0xdd, 0x04, 0x00, 0x00, 0x00];
        frame.extend(std::iter::repeat_n(0xc0u8, 1 << 26));
        assert_eq!(decode(&frame), Err(DecodeError::TooMany));
        let mut fits = vec![0xdd, 0x00, 0x00, 0x03, 0xe8];
        fits.extend(std::iter::repeat_n(0xc0u8, 1000));
        assert!(decode(&fits).is_ok());
    }

    #[test]
    fn deep_nesting_and_bad_bytes_are_refused() {
        let deep = vec![0x91u8; 10_000];
        assert_eq!(decode(&deep), Err(DecodeError::TooDeep));
        assert!(matches!(
            decode(&[0xc1]),
            Err(DecodeError::BadMarker { .. })
        ));
        assert!(matches!(
            decode(&[0xa2, 0xff, 0xfe]),
            Err(DecodeError::BadUtf8 { .. })
        ));
    }
}
