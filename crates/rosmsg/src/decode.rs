//! Payload decoding: ROS1 serialization and CDR (XCDR1, both byte orders).
//!
//! One generic decoder is monomorphized per wire variant so the hot paths carry no runtime
//! checks of the encoding. Every read is bounds-checked; every count is checked against
//! the bytes left before anything is allocated; and a value budget bounds the tree that a
//! definition made of zero-size parts could otherwise expand to.

use std::borrow::Cow;
use std::marker::PhantomData;

use crate::error::DecodeError;
use crate::schema::{MessageType, Schema, WireEncoding};
use crate::value::{Message, Value};

/// The decoder's view of a field's element type.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Elem {
    Bool,
    /// ROS1 `byte`: an `int8` whose arrays are still byte blobs.
    ByteI8,
    I8,
    /// `uint8`, `char`, ROS2 `byte`: arrays become [`Value::Bytes`].
    U8,
    I16,
    U16,
    I32,
    U32,
    I64,
    U64,
    F32,
    F64,
    Str,
    WStr,
    Time,
    Duration,
    /// Index into the schema's types.
    Msg(usize),
}

impl Elem {
    /// Minimum wire size of one element (messages are looked up separately).
    pub(crate) fn prim_size(self) -> u64 {
        match self {
            Elem::Bool | Elem::ByteI8 | Elem::I8 | Elem::U8 => 1,
            Elem::I16 | Elem::U16 => 2,
            Elem::I32 | Elem::U32 | Elem::F32 | Elem::Str | Elem::WStr => 4,
            Elem::I64 | Elem::U64 | Elem::F64 | Elem::Time | Elem::Duration => 8,
            Elem::Msg(_) => 0,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Arr {
    One,
    Fixed(usize),
    /// `T[]` and `T[<=N]`: a u32 count precedes the elements.
    Seq,
}

/// One field's decoding instruction.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct Op {
    pub elem: Elem,
    pub arr: Arr,
}

trait Wire {
    /// CDR aligns primitives; ROS1 packs them.
    const CDR: bool;
    const BIG: bool;
    /// Index into `MessageType::min_size`.
    const ENC: usize;
}

struct Ros1Wire;
struct CdrLe;
struct CdrBe;

impl Wire for Ros1Wire {
    const CDR: bool = false;
    const BIG: bool = false;
    const ENC: usize = 0;
}
impl Wire for CdrLe {
    const CDR: bool = true;
    const BIG: bool = false;
    const ENC: usize = 1;
}
impl Wire for CdrBe {
    const CDR: bool = true;
    const BIG: bool = true;
    const ENC: usize = 1;
}

enum FailKind {
    Truncated {
        needed: usize,
        available: usize,
    },
    TooLong {
        length: u64,
        needed: u64,
        available: usize,
    },
    Budget {
        limit: usize,
    },
    Unsupported(String),
}

enum Seg {
    Field(Box<str>),
    Index(usize),
}

/// An error on its way up; each level adds its path segment (so the success path pays
/// nothing for error paths).
struct Fail {
    kind: FailKind,
    offset: usize,
    /// Innermost segment first.
    path: Vec<Seg>,
}

type R<T> = Result<T, Box<Fail>>;

impl Fail {
    fn into_error(self) -> DecodeError {
        let mut path = String::new();
        for seg in self.path.iter().rev() {
            match seg {
                Seg::Field(name) => {
                    if !path.is_empty() {
                        path.push('.');
                    }
                    path.push_str(name);
                }
                Seg::Index(i) => {
                    path.push('[');
                    path.push_str(&i.to_string());
                    path.push(']');
                }
            }
        }
        let offset = self.offset;
        match self.kind {
            FailKind::Truncated { needed, available } => DecodeError::Truncated {
                path,
                offset,
                needed,
                available,
            },
            FailKind::TooLong {
                length,
                needed,
                available,
            } => DecodeError::LengthTooLarge {
                path,
                offset,
                length,
                needed,
                available,
            },
            FailKind::Budget { limit } => DecodeError::TooManyValues {
                path,
                offset,
                limit,
            },
            FailKind::Unsupported(what) => DecodeError::Unsupported(if path.is_empty() {
                what
            } else {
                format!("{what} (field `{path}`)")
            }),
        }
    }
}

/// Decodes `payload` with `schema` (called by [`Schema::decode`]).
/// Returns the value and the number of payload bytes it used (header included).
pub(crate) fn decode<'a>(
    schema: &Schema,
    payload: &'a [u8],
    encoding: WireEncoding,
) -> Result<(Value<'a>, usize), DecodeError> {
    let types = schema.types();
    match encoding {
        WireEncoding::Ros1 => run::<Ros1Wire>(types, payload, 0),
        WireEncoding::Cdr => {
            let Some(header) = payload.first_chunk::<4>() else {
                return Err(DecodeError::Truncated {
                    path: String::new(),
                    offset: 0,
                    needed: 4,
                    available: payload.len(),
                });
            };
            // Bytes 0-1: representation identifier; bytes 2-3: options (padding hints),
            // which the decoder does not need.
            let kind = u16::from_be_bytes([header[0], header[1]]);
            let name = match kind {
                0x0000 => return run::<CdrBe>(types, payload, 4),
                0x0001 => return run::<CdrLe>(types, payload, 4),
                // Parameter lists carry member ids and lengths per member; ROS2 never
                // writes them for topic data, so rather than guess, refuse.
                0x0002 => "PL_CDR_BE",
                0x0003 => "PL_CDR_LE",
                0x0006 => "CDR2_BE (XCDR2)",
                0x0007 => "CDR2_LE (XCDR2)",
                0x0008 => "PL_CDR2_BE (XCDR2)",
                0x0009 => "PL_CDR2_LE (XCDR2)",
                0x000a => "D_CDR2_BE (XCDR2)",
                0x000b => "D_CDR2_LE (XCDR2)",
                _ => "unknown",
            };
            Err(DecodeError::UnsupportedEncapsulation { kind, name })
        }
    }
}

fn run<'a, W: Wire>(
    types: &[MessageType],
    payload: &'a [u8],
    origin: usize,
) -> Result<(Value<'a>, usize), DecodeError> {
    // Value slots a message may create: legitimate messages stay far below 8 per payload
    // byte; only definitions built of zero-size parts (empty ROS1 messages, `T[0]` arrays)
    // multiplied by nesting could exceed it, and those would otherwise cost unbounded time.
    let limit = payload.len().saturating_mul(8).saturating_add(1 << 16);
    let mut d = Dec::<W> {
        buf: payload,
        pos: origin,
        origin,
        types,
        budget: limit,
        limit,
        _wire: PhantomData,
    };
    let Some(root) = types.first() else {
        return Err(DecodeError::Unsupported(
            "schema without a root type".to_owned(),
        ));
    };
    if root.ops.is_empty() {
        // An empty root message: CDR writers add one dummy byte; don't insist on it.
        let used = if W::CDR {
            payload.len().min(origin + 1)
        } else {
            0
        };
        return Ok((
            Value::Message(Message::new(root.meta.clone(), Box::new([]))),
            used,
        ));
    }
    match d.message(0) {
        Ok(v) => Ok((v, d.pos)),
        Err(f) => Err(f.into_error()),
    }
}

struct Dec<'a, 's, W> {
    buf: &'a [u8],
    pos: usize,
    /// Where CDR alignment counts from: the byte after the encapsulation header.
    origin: usize,
    types: &'s [MessageType],
    budget: usize,
    limit: usize,
    _wire: PhantomData<W>,
}

/// Reads one number of type `$t` (`$n` bytes) in the wire's byte order.
macro_rules! num {
    ($d:ident, $t:ty, $n:literal) => {{
        let b = $d.fixed::<$n>()?;
        if W::BIG {
            <$t>::from_be_bytes(b)
        } else {
            <$t>::from_le_bytes(b)
        }
    }};
}

/// Reads `$count` numbers of type `$t` (`$n` bytes each) into a `Vec`.
macro_rules! nums {
    ($d:ident, $count:expr, $t:ty, $n:literal) => {{
        let raw = $d.array_bytes($count, $n)?;
        let (chunks, _) = raw.as_chunks::<$n>();
        if W::BIG {
            chunks
                .iter()
                .map(|c| <$t>::from_be_bytes(*c))
                .collect::<Vec<$t>>()
        } else {
            chunks
                .iter()
                .map(|c| <$t>::from_le_bytes(*c))
                .collect::<Vec<$t>>()
        }
    }};
}

impl<'a, W: Wire> Dec<'a, '_, W> {
    fn remaining(&self) -> usize {
        self.buf.len().saturating_sub(self.pos)
    }

    #[cold]
    #[inline(never)]
    fn fail(&self, kind: FailKind) -> Box<Fail> {
        Box::new(Fail {
            kind,
            offset: self.pos,
            path: Vec::new(),
        })
    }

    #[cold]
    #[inline(never)]
    fn truncated(&self, needed: usize) -> Box<Fail> {
        self.fail(FailKind::Truncated {
            needed,
            available: self.remaining(),
        })
    }

    #[cold]
    #[inline(never)]
    fn too_long(&self, length: u64, needed: u64) -> Box<Fail> {
        self.fail(FailKind::TooLong {
            length,
            needed,
            available: self.remaining(),
        })
    }

    /// CDR: pads to a multiple of `n` (a power of two ≤ 8) counted from the origin.
    #[inline(always)]
    fn align(&mut self, n: usize) {
        if W::CDR && n > 1 {
            let rel = self.pos.wrapping_sub(self.origin);
            let pad = rel.wrapping_neg() & (n - 1);
            // May move past the end; the next read then reports the truncation.
            self.pos = self.pos.saturating_add(pad);
        }
    }

    /// Reads an `N`-byte primitive (N ∈ {1, 2, 4, 8}), aligned in CDR.
    #[inline(always)]
    fn fixed<const N: usize>(&mut self) -> R<[u8; N]> {
        self.align(N);
        match self.buf.get(self.pos..).and_then(|s| s.first_chunk::<N>()) {
            Some(b) => {
                self.pos += N;
                Ok(*b)
            }
            None => Err(self.truncated(N)),
        }
    }

    /// Borrows `n` bytes (no alignment) whose length came from the payload or definition.
    #[inline]
    fn bytes(&mut self, n: usize) -> R<&'a [u8]> {
        let end = self.pos.checked_add(n);
        match end.and_then(|end| self.buf.get(self.pos..end)) {
            Some(s) => {
                self.pos += n;
                Ok(s)
            }
            None => Err(self.too_long(n as u64, n as u64)),
        }
    }

    /// Borrows the bytes of `count` primitives of `size` bytes, aligned in CDR.
    #[inline]
    fn array_bytes(&mut self, count: usize, size: usize) -> R<&'a [u8]> {
        if count == 0 {
            // No element, no alignment (what rosidl writers and rosbags do).
            return Ok(&[]);
        }
        self.align(size);
        let Some(total) = count.checked_mul(size) else {
            return Err(self.too_long(count as u64, u64::MAX));
        };
        match self
            .pos
            .checked_add(total)
            .and_then(|e| self.buf.get(self.pos..e))
        {
            Some(s) => {
                self.pos += total;
                Ok(s)
            }
            None => Err(self.too_long(count as u64, total as u64)),
        }
    }

    /// Takes `n` value slots from the budget.
    #[inline]
    fn charge(&mut self, n: usize) -> R<()> {
        if n > self.budget {
            return Err(self.fail(FailKind::Budget { limit: self.limit }));
        }
        self.budget -= n;
        Ok(())
    }

    fn message(&mut self, t: usize) -> R<Value<'a>> {
        let types = self.types;
        let Some(ty) = types.get(t) else {
            return Err(self.fail(FailKind::Unsupported("dangling type index".to_owned())));
        };
        if ty.ops.is_empty() {
            if W::CDR {
                // rosidl gives empty structs a `structure_needs_at_least_one_member` uint8.
                self.fixed::<1>()?;
            }
            return Ok(Value::Message(Message::new(ty.meta.clone(), Box::new([]))));
        }
        self.charge(ty.ops.len())?;
        let mut values = Vec::with_capacity(ty.ops.len());
        for (i, op) in ty.ops.iter().enumerate() {
            match self.field(*op) {
                Ok(v) => values.push(v),
                Err(mut e) => {
                    let name = ty.meta.field_names.get(i).cloned().unwrap_or_default();
                    e.path.push(Seg::Field(name));
                    return Err(e);
                }
            }
        }
        Ok(Value::Message(Message::new(
            ty.meta.clone(),
            values.into_boxed_slice(),
        )))
    }

    #[inline]
    fn field(&mut self, op: Op) -> R<Value<'a>> {
        match op.arr {
            Arr::One => self.scalar(op.elem),
            Arr::Fixed(n) => self.array(op.elem, n),
            Arr::Seq => {
                let n = num!(self, u32, 4);
                // u32 always fits usize on the 32/64-bit targets this builds for; saturate
                // otherwise so the length check below refuses it.
                self.array(op.elem, usize::try_from(n).unwrap_or(usize::MAX))
            }
        }
    }

    #[inline]
    fn scalar(&mut self, elem: Elem) -> R<Value<'a>> {
        Ok(match elem {
            Elem::Bool => Value::Bool(self.fixed::<1>()?[0] != 0),
            Elem::ByteI8 | Elem::I8 => Value::I8(i8::from_le_bytes(self.fixed::<1>()?)),
            Elem::U8 => Value::U8(self.fixed::<1>()?[0]),
            Elem::I16 => Value::I16(num!(self, i16, 2)),
            Elem::U16 => Value::U16(num!(self, u16, 2)),
            Elem::I32 => Value::I32(num!(self, i32, 4)),
            Elem::U32 => Value::U32(num!(self, u32, 4)),
            Elem::I64 => Value::I64(num!(self, i64, 8)),
            Elem::U64 => Value::U64(num!(self, u64, 8)),
            Elem::F32 => Value::F32(num!(self, f32, 4)),
            Elem::F64 => Value::F64(num!(self, f64, 8)),
            Elem::Str => Value::String(self.string()?),
            Elem::WStr => Value::String(Cow::Owned(self.wstring()?)),
            Elem::Time => {
                let sec = num!(self, u32, 4);
                let nsec = num!(self, u32, 4);
                Value::Time { sec, nsec }
            }
            Elem::Duration => {
                let sec = num!(self, i32, 4);
                let nsec = num!(self, i32, 4);
                Value::Duration { sec, nsec }
            }
            Elem::Msg(t) => self.message(t)?,
        })
    }

    fn array(&mut self, elem: Elem, n: usize) -> R<Value<'a>> {
        Ok(match elem {
            // Byte blobs (images, point clouds) are borrowed, never copied.
            Elem::U8 | Elem::ByteI8 => Value::Bytes(self.bytes(n)?),
            Elem::Bool => {
                Value::BoolArray(self.array_bytes(n, 1)?.iter().map(|&b| b != 0).collect())
            }
            Elem::I8 => Value::I8Array(
                self.array_bytes(n, 1)?
                    .iter()
                    .map(|&b| i8::from_le_bytes([b]))
                    .collect(),
            ),
            Elem::I16 => Value::I16Array(nums!(self, n, i16, 2)),
            Elem::U16 => Value::U16Array(nums!(self, n, u16, 2)),
            Elem::I32 => Value::I32Array(nums!(self, n, i32, 4)),
            Elem::U32 => Value::U32Array(nums!(self, n, u32, 4)),
            Elem::I64 => Value::I64Array(nums!(self, n, i64, 8)),
            Elem::U64 => Value::U64Array(nums!(self, n, u64, 8)),
            Elem::F32 => Value::F32Array(nums!(self, n, f32, 4)),
            Elem::F64 => Value::F64Array(nums!(self, n, f64, 8)),
            Elem::Str | Elem::WStr | Elem::Time | Elem::Duration | Elem::Msg(_) => {
                let min = match elem {
                    Elem::Msg(t) => self.types.get(t).map_or(1, |ty| ty.min_size[W::ENC]),
                    e => e.prim_size(),
                };
                // Zero-size elements (empty ROS1 messages) need no bytes; the value budget
                // charged next bounds their count instead.
                let needed = (n as u64).saturating_mul(min);
                if needed > self.remaining() as u64 {
                    return Err(self.too_long(n as u64, needed));
                }
                self.charge(n)?;
                let mut items = Vec::with_capacity(n);
                for i in 0..n {
                    match self.scalar(elem) {
                        Ok(v) => items.push(v),
                        Err(mut e) => {
                            e.path.push(Seg::Index(i));
                            return Err(e);
                        }
                    }
                }
                Value::Array(items)
            }
        })
    }

    /// ROS1: u32 byte length, bytes. CDR: u32 length including a trailing NUL, bytes, NUL.
    /// Invalid UTF-8 is replaced (U+FFFD) rather than refused: logs are shown as recorded.
    #[inline]
    fn string(&mut self) -> R<Cow<'a, str>> {
        let len = num!(self, u32, 4);
        let raw = self.bytes(usize::try_from(len).unwrap_or(usize::MAX))?;
        let text = if W::CDR {
            // Tolerate a zero length and a missing terminator.
            match raw.split_last() {
                Some((0, rest)) => rest,
                _ => raw,
            }
        } else {
            raw
        };
        Ok(String::from_utf8_lossy(text))
    }

    /// CDR `wstring`: u32 count of UTF-16 code units, then the units, no terminator.
    ///
    /// Writers disagree on the unit width: Fast-CDR 1.x (ROS2 up to Iron) and CycloneDDS
    /// write each unit as a 4-byte `wchar_t`; Fast-CDR 2.x (Jazzy and later) writes 2
    /// bytes. Four-byte slots holding UTF-16 units always have zero upper halves, which
    /// real 2-byte text (pairs of units) essentially never has, so: 4-byte if the count
    /// fits and every upper half is zero, else 2-byte.
    fn wstring(&mut self) -> R<String> {
        if !W::CDR {
            return Err(self.fail(FailKind::Unsupported(
                "wstring in the ROS1 encoding".to_owned(),
            )));
        }
        let count = usize::try_from(num!(self, u32, 4)).unwrap_or(usize::MAX);
        let rest = self.buf.get(self.pos..).unwrap_or(&[]);
        let wide = count
            .checked_mul(4)
            .and_then(|n| rest.get(..n))
            .filter(|raw| {
                raw.as_chunks::<4>().0.iter().all(|c| {
                    if W::BIG {
                        c[0] == 0 && c[1] == 0
                    } else {
                        c[2] == 0 && c[3] == 0
                    }
                })
            });
        let units: Vec<u16> = if let Some(raw) = wide {
            self.pos += raw.len();
            raw.as_chunks::<4>()
                .0
                .iter()
                .map(|c| {
                    if W::BIG {
                        u16::from_be_bytes([c[2], c[3]])
                    } else {
                        u16::from_le_bytes([c[0], c[1]])
                    }
                })
                .collect()
        } else {
            let Some(n) = count.checked_mul(2) else {
                return Err(self.too_long(count as u64, u64::MAX));
            };
            let raw = self.bytes(n)?;
            raw.as_chunks::<2>()
                .0
                .iter()
                .map(|c| {
                    if W::BIG {
                        u16::from_be_bytes(*c)
                    } else {
                        u16::from_le_bytes(*c)
                    }
                })
                .collect()
        };
        Ok(char::decode_utf16(units)
            .map(|r| r.unwrap_or(char::REPLACEMENT_CHARACTER))
            .collect())
    }
}
