//! numpy arrays as openpi_client's `msgpack_numpy` puts them on the wire.
//!
//! An array is a map with **bin** keys: `__ndarray__` (true), `data` (the C-order bytes),
//! `dtype` (numpy's dtype string: `<f4`, `|u1`, …) and `shape` (a list of ints); a numpy
//! scalar is `{__npgeneric__: true, data: <the value>, dtype}`. The Python side decodes a
//! map into an array only when the keys are bin, so [`encode_f32`] writes them that way.

use crate::msgpack::Value;

/// The element types an observation may use.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Dtype {
    /// `uint8`.
    U8,
    /// `float16`.
    F16,
    /// `float32`.
    F32,
    /// `float64`.
    F64,
    /// `int8`.
    I8,
    /// `int16`.
    I16,
    /// `int32`.
    I32,
    /// `int64`.
    I64,
    /// `uint16`.
    U16,
    /// `uint32`.
    U32,
    /// `uint64`.
    U64,
    /// `bool`.
    Bool,
}

impl Dtype {
    /// Bytes per element.
    pub fn size(self) -> usize {
        match self {
            Dtype::U8 | Dtype::I8 | Dtype::Bool => 1,
            Dtype::F16 | Dtype::I16 | Dtype::U16 => 2,
            Dtype::F32 | Dtype::I32 | Dtype::U32 => 4,
            Dtype::F64 | Dtype::I64 | Dtype::U64 => 8,
        }
    }

    /// Whether the elements are floats.
    pub fn is_float(self) -> bool {
        matches!(self, Dtype::F16 | Dtype::F32 | Dtype::F64)
    }
}

/// A dtype string numpy writes (`dtype.str`), with its byte order.
fn parse_dtype(text: &str) -> Option<(Dtype, bool)> {
    let (order, code) = text.split_at_checked(1)?;
    let big = match order {
        "<" | "|" | "=" => false,
        ">" => true,
        _ => return None,
    };
    let dtype = match code {
        "u1" => Dtype::U8,
        "i1" => Dtype::I8,
        "b1" => Dtype::Bool,
        "f2" => Dtype::F16,
        "f4" => Dtype::F32,
        "f8" => Dtype::F64,
        "i2" => Dtype::I16,
        "i4" => Dtype::I32,
        "i8" => Dtype::I64,
        "u2" => Dtype::U16,
        "u4" => Dtype::U32,
        "u8" => Dtype::U64,
        _ => return None,
    };
    Some((dtype, big && dtype.size() > 1))
}

/// A numpy array off the wire: its bytes checked against dtype × shape.
#[derive(Debug, Clone, PartialEq)]
pub struct NdArray {
    /// Element type.
    pub dtype: Dtype,
    /// The dtype string as sent (for messages).
    pub dtype_name: String,
    /// Dimensions.
    pub shape: Vec<usize>,
    big_endian: bool,
    data: Vec<u8>,
}

/// Why a value is not a numpy array.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ArrayError {
    /// Not a `msgpack_numpy` array map.
    #[error("expected a numpy array (msgpack_numpy's __ndarray__ map), got {0}")]
    NotAnArray(&'static str),
    /// A key of the array map is missing or of the wrong kind.
    #[error("the numpy array's {0:?} is missing or malformed")]
    Field(&'static str),
    /// A dtype this server does not read (complex, object, structured, strings).
    #[error("unsupported dtype {0:?}")]
    Dtype(String),
    /// `data` is not `prod(shape) × itemsize` bytes.
    #[error("{bytes} data bytes for shape {shape:?} of {dtype} ({expected} expected)")]
    Size {
        /// Bytes sent.
        bytes: usize,
        /// Shape sent.
        shape: Vec<usize>,
        /// The dtype.
        dtype: String,
        /// What dtype × shape needs.
        expected: u128,
    },
}

impl NdArray {
    /// Reads a `msgpack_numpy` array map.
    pub fn from_value(value: &Value) -> Result<NdArray, ArrayError> {
        if !matches!(value, Value::Map(_)) || value.get("__ndarray__").is_none() {
            return Err(ArrayError::NotAnArray(value.kind()));
        }
        let data = match value.get("data") {
            Some(Value::Bin(b)) => b.clone(),
            _ => return Err(ArrayError::Field("data")),
        };
        let dtype_name = value
            .get("dtype")
            .and_then(Value::as_str)
            .ok_or(ArrayError::Field("dtype"))?
            .to_string();
        let (dtype, big_endian) =
            parse_dtype(&dtype_name).ok_or_else(|| ArrayError::Dtype(dtype_name.clone()))?;
        let shape = match value.get("shape") {
            Some(Value::Array(dims)) => dims
                .iter()
                .map(|d| match d {
                    Value::UInt(n) => usize::try_from(*n).ok(),
                    Value::Int(n) => usize::try_from(*n).ok(),
                    _ => None,
                })
                .collect::<Option<Vec<usize>>>()
                .ok_or(ArrayError::Field("shape"))?,
            _ => return Err(ArrayError::Field("shape")),
        };
        let expected = shape.iter().fold(dtype.size() as u128, |acc, &d| {
            acc.saturating_mul(d as u128)
        });
        if expected != data.len() as u128 {
            return Err(ArrayError::Size {
                bytes: data.len(),
                shape,
                dtype: dtype_name,
                expected,
            });
        }
        Ok(NdArray {
            dtype,
            dtype_name,
            shape,
            big_endian,
            data,
        })
    }

    /// Number of elements.
    pub fn len(&self) -> usize {
        self.data.len() / self.dtype.size()
    }

    /// Whether the array holds no elements.
    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }

    /// The raw bytes, when the elements are `uint8`.
    pub fn as_u8(&self) -> Option<&[u8]> {
        (self.dtype == Dtype::U8).then_some(self.data.as_slice())
    }

    /// Every element as `f64`, in C order.
    pub fn to_f64(&self) -> Vec<f64> {
        let size = self.dtype.size();
        self.data
            .chunks_exact(size)
            .map(|raw| {
                let mut b = [0u8; 8];
                b[..size].copy_from_slice(raw);
                if self.big_endian {
                    b[..size].reverse();
                }
                element(self.dtype, b)
            })
            .collect()
    }
}

/// One little-endian element, zero-extended to 8 bytes.
fn element(dtype: Dtype, b: [u8; 8]) -> f64 {
    let u16v = u16::from_le_bytes([b[0], b[1]]);
    let u32v = u32::from_le_bytes([b[0], b[1], b[2], b[3]]);
    let u64v = u64::from_le_bytes(b);
    match dtype {
        Dtype::U8 => f64::from(b[0]),
        Dtype::I8 => f64::from(b[0] as i8),
        Dtype::Bool => f64::from(u8::from(b[0] != 0)),
        Dtype::F16 => f16_to_f64(u16v),
        Dtype::F32 => f64::from(f32::from_bits(u32v)),
        Dtype::F64 => f64::from_bits(u64v),
        Dtype::I16 => f64::from(u16v as i16),
        Dtype::I32 => f64::from(u32v as i32),
        Dtype::I64 => u64v as i64 as f64,
        Dtype::U16 => f64::from(u16v),
        Dtype::U32 => f64::from(u32v),
        Dtype::U64 => u64v as f64,
    }
}

/// IEEE half precision to double (exact).
fn f16_to_f64(h: u16) -> f64 {
    let sign = if h & 0x8000 != 0 { -1.0 } else { 1.0 };
    let exp = i32::from((h >> 10) & 0x1f);
    let frac = f64::from(h & 0x3ff);
    sign * match exp {
        0 => frac * 2f64.powi(-24),
        31 if frac == 0.0 => f64::INFINITY,
        31 => f64::NAN,
        _ => (1.0 + frac / 1024.0) * 2f64.powi(exp - 15),
    }
}

/// A `float32` array of `shape` in openpi's wire form.
pub fn encode_f32(values: &[f32], shape: &[usize]) -> Value {
    let data = values.iter().flat_map(|v| v.to_le_bytes()).collect();
    bin_keyed(vec![
        ("__ndarray__", Value::Bool(true)),
        ("data", Value::Bin(data)),
        ("dtype", Value::Str("<f4".into())),
        (
            "shape",
            Value::Array(shape.iter().map(|&d| Value::UInt(d as u64)).collect()),
        ),
    ])
}

fn bin_keyed(entries: Vec<(&str, Value)>) -> Value {
    Value::Map(
        entries
            .into_iter()
            .map(|(k, v)| (Value::Bin(k.as_bytes().to_vec()), v))
            .collect(),
    )
}

/// The value inside a numpy scalar map (`__npgeneric__`): `None` when `value` is no such map.
pub fn generic_data(value: &Value) -> Option<&Value> {
    value.get("__npgeneric__")?;
    value.get("data")
}

/// A numpy scalar (`__npgeneric__`), as `f64`: `None` when `value` is no such map.
pub fn generic_scalar(value: &Value) -> Option<f64> {
    match generic_data(value)? {
        Value::UInt(v) => Some(*v as f64),
        Value::Int(v) => Some(*v as f64),
        Value::F32(v) => Some(f64::from(*v)),
        Value::F64(v) => Some(*v),
        Value::Bool(b) => Some(f64::from(u8::from(*b))),
        _ => None,
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)] // tests: a failed unwrap is a failed test
    use super::*;

    fn array(dtype: &str, shape: &[u64], data: Vec<u8>) -> Value {
        bin_keyed(vec![
            ("__ndarray__", Value::Bool(true)),
            ("data", Value::Bin(data)),
            ("dtype", Value::Str(dtype.into())),
            (
                "shape",
                Value::Array(shape.iter().map(|&d| Value::UInt(d)).collect()),
            ),
        ])
    }

    #[test]
    fn arrays_read_in_every_byte_order_and_type() {
        let a = NdArray::from_value(&array(
            "<f4",
            &[2],
            [1.5f32.to_le_bytes(), (-2f32).to_le_bytes()].concat(),
        ))
        .unwrap();
        assert_eq!(a.to_f64(), vec![1.5, -2.0]);
        let a = NdArray::from_value(&array(">i2", &[1], (-3i16).to_be_bytes().to_vec())).unwrap();
        assert_eq!(a.to_f64(), vec![-3.0]);
        let a = NdArray::from_value(&array("<f2", &[2], vec![0x00, 0x3c, 0x00, 0xc0])).unwrap();
        assert_eq!(a.to_f64(), vec![1.0, -2.0]);
        let a = NdArray::from_value(&array("|u1", &[2, 2], vec![1, 2, 3, 4])).unwrap();
        assert_eq!(a.as_u8(), Some(&[1u8, 2, 3, 4][..]));
        let round = NdArray::from_value(&encode_f32(&[0.25, 8.0], &[1, 2])).unwrap();
        assert_eq!(
            (round.shape.clone(), round.to_f64()),
            (vec![1, 2], vec![0.25, 8.0])
        );
    }

    #[test]
    fn sizes_dtypes_and_fields_are_checked() {
        let short = NdArray::from_value(&array("<f4", &[3], vec![0; 8]));
        assert!(
            matches!(short, Err(ArrayError::Size { expected: 12, .. })),
            "{short:?}"
        );
        let huge = NdArray::from_value(&array("<f8", &[u64::MAX, u64::MAX], vec![]));
        assert!(matches!(huge, Err(ArrayError::Size { .. })), "{huge:?}");
        let complex = NdArray::from_value(&array("<c8", &[1], vec![0; 8]));
        assert_eq!(complex, Err(ArrayError::Dtype("<c8".into())));
        assert_eq!(
            NdArray::from_value(&Value::UInt(3)),
            Err(ArrayError::NotAnArray("an integer"))
        );
    }
}
