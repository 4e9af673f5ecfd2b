//! The dynamic value tree a payload decodes into, its accessors and its JSON form.

use std::borrow::Cow;
use std::sync::Arc;

use base64::display::Base64Display;
use base64::engine::general_purpose::STANDARD;
use serde::ser::{SerializeMap, Serializer};
use serde::Serialize;

use crate::path::{parse_path, PathSeg};

/// Names shared by every decoded message of one type, so decoding allocates no names.
#[derive(Debug, PartialEq, Eq)]
pub(crate) struct MessageMeta {
    pub type_name: Box<str>,
    pub field_names: Box<[Box<str>]>,
}

/// A decoded message: field values in definition order, with the names shared from the
/// schema.
#[derive(Debug, Clone, PartialEq)]
pub struct Message<'a> {
    meta: Arc<MessageMeta>,
    values: Box<[Value<'a>]>,
}

impl<'a> Message<'a> {
    pub(crate) fn new(meta: Arc<MessageMeta>, values: Box<[Value<'a>]>) -> Self {
        Message { meta, values }
    }

    /// The message's type, `pkg/Type`.
    pub fn type_name(&self) -> &str {
        &self.meta.type_name
    }

    /// Number of fields.
    pub fn len(&self) -> usize {
        self.values.len()
    }

    /// True for a message without fields (e.g. `std_msgs/Empty`).
    pub fn is_empty(&self) -> bool {
        self.values.is_empty()
    }

    /// The value of the field with this exact name.
    pub fn field(&self, name: &str) -> Option<&Value<'a>> {
        let i = self.meta.field_names.iter().position(|n| &**n == name)?;
        self.values.get(i)
    }

    /// The field values in definition order.
    pub fn values(&self) -> &[Value<'a>] {
        &self.values
    }

    /// `(name, value)` pairs in definition order.
    pub fn fields(&self) -> impl Iterator<Item = (&str, &Value<'a>)> + '_ {
        self.meta
            .field_names
            .iter()
            .map(|n| &**n)
            .zip(self.values.iter())
    }
}

/// A decoded value. Primitives keep their exact ROS type; strings and byte arrays borrow
/// from the payload.
#[derive(Debug, Clone, PartialEq)]
pub enum Value<'a> {
    /// `bool`.
    Bool(bool),
    /// `int8`, and ROS1 `byte`.
    I8(i8),
    /// `uint8`, `char`, and ROS2 `byte`.
    U8(u8),
    /// `int16`.
    I16(i16),
    /// `uint16`.
    U16(u16),
    /// `int32`.
    I32(i32),
    /// `uint32`.
    U32(u32),
    /// `int64`.
    I64(i64),
    /// `uint64`.
    U64(u64),
    /// `float32`.
    F32(f32),
    /// `float64`.
    F64(f64),
    /// `string` / `wstring`: borrowed when the bytes are valid UTF-8, else a lossy copy
    /// (invalid sequences become U+FFFD).
    String(Cow<'a, str>),
    /// ROS1 `time`.
    Time {
        /// Seconds.
        sec: u32,
        /// Nanoseconds.
        nsec: u32,
    },
    /// ROS1 `duration`.
    Duration {
        /// Seconds.
        sec: i32,
        /// Nanoseconds.
        nsec: i32,
    },
    /// An array of `uint8`, `byte` or `char` (fixed or variable), borrowed from the payload.
    Bytes(&'a [u8]),
    /// `bool[]`.
    BoolArray(Vec<bool>),
    /// `int8[]`.
    I8Array(Vec<i8>),
    /// `int16[]`.
    I16Array(Vec<i16>),
    /// `uint16[]`.
    U16Array(Vec<u16>),
    /// `int32[]`.
    I32Array(Vec<i32>),
    /// `uint32[]`.
    U32Array(Vec<u32>),
    /// `int64[]`.
    I64Array(Vec<i64>),
    /// `uint64[]`.
    U64Array(Vec<u64>),
    /// `float32[]`.
    F32Array(Vec<f32>),
    /// `float64[]`.
    F64Array(Vec<f64>),
    /// Arrays of strings, ROS1 times/durations and messages.
    Array(Vec<Value<'a>>),
    /// A message.
    Message(Message<'a>),
}

impl<'a> Value<'a> {
    /// The field `name` of a message value.
    pub fn field(&self, name: &str) -> Option<&Value<'a>> {
        match self {
            Value::Message(m) => m.field(name),
            _ => None,
        }
    }

    /// Element `index` of any array value. Elements of typed arrays and byte arrays are
    /// produced on the fly (hence the `Cow`).
    pub fn get(&self, index: usize) -> Option<Cow<'_, Value<'a>>> {
        fn own<'v, 'a>(v: Option<Value<'a>>) -> Option<Cow<'v, Value<'a>>> {
            v.map(Cow::Owned)
        }
        match self {
            Value::Array(v) => v.get(index).map(Cow::Borrowed),
            Value::Bytes(b) => own(b.get(index).map(|&x| Value::U8(x))),
            Value::BoolArray(v) => own(v.get(index).map(|&x| Value::Bool(x))),
            Value::I8Array(v) => own(v.get(index).map(|&x| Value::I8(x))),
            Value::I16Array(v) => own(v.get(index).map(|&x| Value::I16(x))),
            Value::U16Array(v) => own(v.get(index).map(|&x| Value::U16(x))),
            Value::I32Array(v) => own(v.get(index).map(|&x| Value::I32(x))),
            Value::U32Array(v) => own(v.get(index).map(|&x| Value::U32(x))),
            Value::I64Array(v) => own(v.get(index).map(|&x| Value::I64(x))),
            Value::U64Array(v) => own(v.get(index).map(|&x| Value::U64(x))),
            Value::F32Array(v) => own(v.get(index).map(|&x| Value::F32(x))),
            Value::F64Array(v) => own(v.get(index).map(|&x| Value::F64(x))),
            _ => None,
        }
    }

    /// Follows a field path such as `pose.position.x`, `transforms[0].header.stamp` or
    /// `position[2]`; `sec`/`nsec` also reach into ROS1 `time`/`duration`. `None` when the
    /// path does not exist in this value (or is malformed).
    pub fn path(&self, path: &str) -> Option<Cow<'_, Value<'a>>> {
        let segs = parse_path(path)?;
        let last = segs.len().checked_sub(1);
        let mut cur: &Value<'a> = self;
        for (k, (seg, _)) in segs.into_iter().enumerate() {
            let is_last = Some(k) == last;
            match seg {
                PathSeg::Name(name) => match cur {
                    Value::Message(m) => cur = m.field(name)?,
                    Value::Time { sec, nsec } if is_last => {
                        return match name {
                            "sec" => Some(Cow::Owned(Value::U32(*sec))),
                            "nsec" => Some(Cow::Owned(Value::U32(*nsec))),
                            _ => None,
                        }
                    }
                    Value::Duration { sec, nsec } if is_last => {
                        return match name {
                            "sec" => Some(Cow::Owned(Value::I32(*sec))),
                            "nsec" => Some(Cow::Owned(Value::I32(*nsec))),
                            _ => None,
                        }
                    }
                    _ => return None,
                },
                PathSeg::Index(i) => match cur.get(i)? {
                    Cow::Borrowed(v) => cur = v,
                    // Produced elements are scalars: nothing can follow them.
                    Cow::Owned(v) => return is_last.then_some(Cow::Owned(v)),
                },
            }
        }
        Some(Cow::Borrowed(cur))
    }

    /// Any number or bool as `f64` (bool → 0/1; 64-bit integers may round; ROS1
    /// `time`/`duration` as seconds).
    pub fn as_f64(&self) -> Option<f64> {
        Some(match *self {
            Value::Bool(b) => f64::from(u8::from(b)),
            Value::I8(x) => f64::from(x),
            Value::U8(x) => f64::from(x),
            Value::I16(x) => f64::from(x),
            Value::U16(x) => f64::from(x),
            Value::I32(x) => f64::from(x),
            Value::U32(x) => f64::from(x),
            Value::I64(x) => x as f64,
            Value::U64(x) => x as f64,
            Value::F32(x) => f64::from(x),
            Value::F64(x) => x,
            Value::Time { sec, nsec } => f64::from(sec) + f64::from(nsec) * 1e-9,
            Value::Duration { sec, nsec } => f64::from(sec) + f64::from(nsec) * 1e-9,
            _ => return None,
        })
    }

    /// Any integer or bool as `i64`, when it fits exactly.
    pub fn as_i64(&self) -> Option<i64> {
        match *self {
            Value::Bool(b) => Some(i64::from(b)),
            Value::I8(x) => Some(i64::from(x)),
            Value::U8(x) => Some(i64::from(x)),
            Value::I16(x) => Some(i64::from(x)),
            Value::U16(x) => Some(i64::from(x)),
            Value::I32(x) => Some(i64::from(x)),
            Value::U32(x) => Some(i64::from(x)),
            Value::I64(x) => Some(x),
            Value::U64(x) => i64::try_from(x).ok(),
            _ => None,
        }
    }

    /// Any non-negative integer or bool as `u64`, when it fits exactly.
    pub fn as_u64(&self) -> Option<u64> {
        match *self {
            Value::U64(x) => Some(x),
            _ => self.as_i64().and_then(|x| u64::try_from(x).ok()),
        }
    }

    /// A `bool` value.
    pub fn as_bool(&self) -> Option<bool> {
        match *self {
            Value::Bool(b) => Some(b),
            _ => None,
        }
    }

    /// A string value.
    pub fn as_str(&self) -> Option<&str> {
        match self {
            Value::String(s) => Some(s),
            _ => None,
        }
    }

    /// A byte array (`uint8[]`, `byte[]`, `char[]`), borrowed from the payload.
    pub fn as_bytes(&self) -> Option<&'a [u8]> {
        match *self {
            Value::Bytes(b) => Some(b),
            _ => None,
        }
    }

    /// A message value.
    pub fn as_message(&self) -> Option<&Message<'a>> {
        match self {
            Value::Message(m) => Some(m),
            _ => None,
        }
    }

    /// The elements of an [`Value::Array`] (strings, messages, times).
    pub fn as_array(&self) -> Option<&[Value<'a>]> {
        match self {
            Value::Array(v) => Some(v),
            _ => None,
        }
    }

    /// A numeric array as `f64`s: typed arrays, byte arrays (as unsigned bytes), bool
    /// arrays, and [`Value::Array`]s whose every element has [`Value::as_f64`].
    pub fn as_f64_vec(&self) -> Option<Vec<f64>> {
        fn conv<T: Copy>(v: &[T], f: impl Fn(T) -> f64) -> Option<Vec<f64>> {
            Some(v.iter().map(|&x| f(x)).collect())
        }
        match self {
            Value::Bytes(b) => conv(b, f64::from),
            Value::BoolArray(v) => conv(v, |b| f64::from(u8::from(b))),
            Value::I8Array(v) => conv(v, f64::from),
            Value::I16Array(v) => conv(v, f64::from),
            Value::U16Array(v) => conv(v, f64::from),
            Value::I32Array(v) => conv(v, f64::from),
            Value::U32Array(v) => conv(v, f64::from),
            Value::I64Array(v) => conv(v, |x| x as f64),
            Value::U64Array(v) => conv(v, |x| x as f64),
            Value::F32Array(v) => conv(v, f64::from),
            Value::F64Array(v) => Some(v.clone()),
            Value::Array(v) => v.iter().map(Value::as_f64).collect(),
            _ => None,
        }
    }

    /// The number of elements of an array value (`None` for non-arrays).
    pub fn len(&self) -> Option<usize> {
        Some(match self {
            Value::Bytes(b) => b.len(),
            Value::BoolArray(v) => v.len(),
            Value::I8Array(v) => v.len(),
            Value::I16Array(v) => v.len(),
            Value::U16Array(v) => v.len(),
            Value::I32Array(v) => v.len(),
            Value::U32Array(v) => v.len(),
            Value::I64Array(v) => v.len(),
            Value::U64Array(v) => v.len(),
            Value::F32Array(v) => v.len(),
            Value::F64Array(v) => v.len(),
            Value::Array(v) => v.len(),
            _ => return None,
        })
    }

    /// Whether an array value has no elements (`None` for non-arrays).
    pub fn is_empty(&self) -> Option<bool> {
        self.len().map(|n| n == 0)
    }

    /// True for every array variant (including [`Value::Bytes`]).
    pub fn is_array(&self) -> bool {
        self.len().is_some()
    }
}

/// `{"base64": "..."}` without building the encoded string first.
struct Base64Field<'b>(&'b [u8]);

impl Serialize for Base64Field<'_> {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.collect_str(&Base64Display::new(self.0, &STANDARD))
    }
}

/// The JSON contract of `quovla cat`: messages are objects (definition order, names as
/// defined), arrays are arrays, byte arrays are `{"base64": ...}` (standard alphabet,
/// padded), ROS1 time/duration are `{"sec", "nsec"}`, 64-bit integers are exact numbers,
/// and non-finite floats become `null` (serde_json's choice).
impl Serialize for Value<'_> {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        match self {
            Value::Bool(x) => s.serialize_bool(*x),
            Value::I8(x) => s.serialize_i8(*x),
            Value::U8(x) => s.serialize_u8(*x),
            Value::I16(x) => s.serialize_i16(*x),
            Value::U16(x) => s.serialize_u16(*x),
            Value::I32(x) => s.serialize_i32(*x),
            Value::U32(x) => s.serialize_u32(*x),
            Value::I64(x) => s.serialize_i64(*x),
            Value::U64(x) => s.serialize_u64(*x),
            Value::F32(x) => s.serialize_f32(*x),
            Value::F64(x) => s.serialize_f64(*x),
            Value::String(x) => s.serialize_str(x),
            Value::Time { sec, nsec } => {
                let mut m = s.serialize_map(Some(2))?;
                m.serialize_entry("sec", sec)?;
                m.serialize_entry("nsec", nsec)?;
                m.end()
            }
            Value::Duration { sec, nsec } => {
                let mut m = s.serialize_map(Some(2))?;
                m.serialize_entry("sec", sec)?;
                m.serialize_entry("nsec", nsec)?;
                m.end()
            }
            Value::Bytes(b) => {
                let mut m = s.serialize_map(Some(1))?;
                m.serialize_entry("base64", &Base64Field(b))?;
                m.end()
            }
            Value::BoolArray(v) => v.serialize(s),
            Value::I8Array(v) => v.serialize(s),
            Value::I16Array(v) => v.serialize(s),
            Value::U16Array(v) => v.serialize(s),
            Value::I32Array(v) => v.serialize(s),
            Value::U32Array(v) => v.serialize(s),
            Value::I64Array(v) => v.serialize(s),
            Value::U64Array(v) => v.serialize(s),
            Value::F32Array(v) => v.serialize(s),
            Value::F64Array(v) => v.serialize(s),
            Value::Array(v) => v.serialize(s),
            Value::Message(m) => m.serialize(s),
        }
    }
}

impl Serialize for Message<'_> {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        let mut m = s.serialize_map(Some(self.values.len()))?;
        for (name, value) in self.fields() {
            m.serialize_entry(name, value)?;
        }
        m.end()
    }
}
