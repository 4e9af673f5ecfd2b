//! Decoders of the Arrow columns of the frame and chunk datasets' Parquet files: integer,
//! float, vector, fixed-shape, string and image columns into plain Rust vectors.
//!
//! One set for every reader — the frame reader ([`crate::Dataset`]), the chunk reader
//! ([`crate::ChunkDataset`]), the validator and the training loader — so a column a reader
//! accepts is accepted by all of them, with the same message when it is not.
//!
//! - **Liberal** where LeRobot datasets differ from ours: [`ints`] takes any integer width,
//!   [`floats`] float32 or float64, [`vectors`] fixed-size lists, lists or large lists of
//!   either (or a bare float column: one value per row), [`strings`] utf8, large utf8 or
//!   utf8 view, [`images`] `struct{bytes, path}` or bare binary with binary, large binary or
//!   binary view bytes.
//! - **Strict** where the chunk format fixes the shape: [`fixed_f32`] and [`fixed_bools`]
//!   take nested fixed-size lists of exactly the given shape.
//!
//! Every decoder refuses nulls (except [`image_cells`], which keeps a null cell as `None`),
//! checks every offset and length against the buffers before reading, and returns a
//! [`ColumnError`] rather than panicking, so a damaged or hostile file is an error and never
//! a crash. A [`ColumnError`] names the column but not the file: the readers turn it into
//! [`crate::Error`] with [`ColumnError::in_file`]; a validator that reports problems
//! instead of stopping can keep it (its [`ColumnErrorKind`] says what was wrong, with the
//! row where there is one) and go on with the next column.

use std::fmt;
use std::path::Path;

use arrow_array::cast::AsArray;
use arrow_array::types::{
    ByteArrayType, ByteViewType, Float32Type, Float64Type, Int16Type, Int32Type, Int64Type,
    Int8Type, UInt16Type, UInt32Type, UInt64Type, UInt8Type,
};
use arrow_array::{
    Array, ArrayRef, GenericByteArray, GenericByteViewArray, GenericListArray, OffsetSizeTrait,
    RecordBatch,
};
use arrow_buffer::ArrowNativeType;
use arrow_schema::DataType;
/// The buffer [`images`] and [`image_cells`] return, re-exported so a caller can name it
/// without depending on `bytes` itself.
pub use bytes::Bytes;

use crate::error::Error;

/// Result of a column decoder.
pub type ColumnResult<T> = std::result::Result<T, ColumnError>;

/// Why a column could not be decoded: the column's name and what was wrong.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ColumnError {
    /// The column (as the caller named it).
    pub column: String,
    /// What was wrong.
    pub kind: ColumnErrorKind,
}

/// What was wrong with a column; see [`ColumnError`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ColumnErrorKind {
    /// The batch has no column of that name.
    Missing,
    /// The column (or a list's values) holds nulls where none are allowed.
    Nulls,
    /// The column's Arrow type is not one the decoder takes.
    Type {
        /// The type found.
        found: DataType,
        /// What the decoder takes, in words.
        expected: String,
    },
    /// A row of a variable-length list column has another length than row 0.
    RaggedRow {
        /// The row.
        row: usize,
        /// Its values.
        values: usize,
        /// Row 0's values.
        first: usize,
    },
    /// The offsets or list sizes point past the values (a damaged file).
    ShortValues {
        /// Values there are.
        found: usize,
        /// Values the rows need.
        expected: usize,
    },
    /// An unsigned value too large for `i64`.
    TooLarge {
        /// The row.
        row: usize,
        /// The value.
        value: u64,
    },
    /// A negative value in a column of counts or indices.
    Negative {
        /// The row.
        row: usize,
        /// The value.
        value: i64,
    },
    /// A string that is not UTF-8.
    NotUtf8 {
        /// The row.
        row: usize,
    },
    /// An image struct without a `bytes` field.
    NoBytesField,
    /// An image cell without bytes (null, or a path-only image).
    NoImageBytes {
        /// The row.
        row: usize,
    },
}

impl fmt::Display for ColumnError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let c = &self.column;
        match &self.kind {
            ColumnErrorKind::Missing => write!(f, "column {c:?} is missing"),
            ColumnErrorKind::Nulls => write!(f, "column {c:?} has nulls"),
            ColumnErrorKind::Type { found, expected } => {
                write!(f, "column {c:?} is {found}, expected {expected}")
            }
            ColumnErrorKind::RaggedRow { row, values, first } => write!(
                f,
                "column {c:?}: row {row} has {values} values, row 0 has {first}"
            ),
            ColumnErrorKind::ShortValues { found, expected } => write!(
                f,
                "column {c:?}: short list values ({found} values, the rows need {expected})"
            ),
            ColumnErrorKind::TooLarge { value, .. } => {
                write!(f, "column {c:?}: {value} too large")
            }
            ColumnErrorKind::Negative { value, .. } => write!(f, "column {c:?}: {value} < 0"),
            ColumnErrorKind::NotUtf8 { row } => {
                write!(f, "column {c:?}: row {row} is not UTF-8")
            }
            ColumnErrorKind::NoBytesField => write!(f, "column {c:?} has no \"bytes\" field"),
            ColumnErrorKind::NoImageBytes { row } => write!(
                f,
                "column {c:?}: frame {row} has no image bytes (path-only images are not supported)"
            ),
        }
    }
}

impl std::error::Error for ColumnError {}

impl ColumnError {
    fn new(column: &str, kind: ColumnErrorKind) -> ColumnError {
        ColumnError {
            column: column.to_string(),
            kind,
        }
    }

    fn wrong_type(column: &str, found: &DataType, expected: impl Into<String>) -> ColumnError {
        ColumnError::new(
            column,
            ColumnErrorKind::Type {
                found: found.clone(),
                expected: expected.into(),
            },
        )
    }

    /// This error as the crate's [`Error::Format`], naming the file it was found in.
    pub fn in_file(self, path: &Path) -> Error {
        Error::Format {
            path: path.to_path_buf(),
            message: self.to_string(),
        }
    }
}

/// Float vectors of a column: `values` holds `rows × dim` values, row-major.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct VectorRows {
    /// Values per row.
    pub dim: usize,
    /// `rows × dim` values.
    pub values: Vec<f32>,
}

/// The column `name` of `batch`.
pub fn column<'a>(batch: &'a RecordBatch, name: &str) -> ColumnResult<&'a ArrayRef> {
    batch
        .column_by_name(name)
        .ok_or_else(|| ColumnError::new(name, ColumnErrorKind::Missing))
}

fn refuse_nulls(name: &str, a: &dyn Array) -> ColumnResult<()> {
    if a.null_count() > 0 {
        return Err(ColumnError::new(name, ColumnErrorKind::Nulls));
    }
    Ok(())
}

/// Any integer column as i64 (no nulls; a `uint64` above `i64::MAX` is an error).
pub fn ints(name: &str, a: &dyn Array) -> ColumnResult<Vec<i64>> {
    refuse_nulls(name, a)?;
    macro_rules! widen {
        ($t:ty) => {
            a.as_primitive::<$t>()
                .values()
                .iter()
                .map(|&v| i64::from(v))
                .collect()
        };
    }
    Ok(match a.data_type() {
        DataType::Int64 => a.as_primitive::<Int64Type>().values().to_vec(),
        DataType::Int32 => widen!(Int32Type),
        DataType::Int16 => widen!(Int16Type),
        DataType::Int8 => widen!(Int8Type),
        DataType::UInt32 => widen!(UInt32Type),
        DataType::UInt16 => widen!(UInt16Type),
        DataType::UInt8 => widen!(UInt8Type),
        DataType::UInt64 => a
            .as_primitive::<UInt64Type>()
            .values()
            .iter()
            .enumerate()
            .map(|(row, &value)| {
                i64::try_from(value)
                    .map_err(|_| ColumnError::new(name, ColumnErrorKind::TooLarge { row, value }))
            })
            .collect::<ColumnResult<_>>()?,
        t => return Err(ColumnError::wrong_type(name, t, "an integer")),
    })
}

/// Integers that must not be negative (indices, lengths), as u64.
pub fn non_negative(name: &str, values: Vec<i64>) -> ColumnResult<Vec<u64>> {
    values
        .into_iter()
        .enumerate()
        .map(|(row, value)| {
            u64::try_from(value)
                .map_err(|_| ColumnError::new(name, ColumnErrorKind::Negative { row, value }))
        })
        .collect()
}

/// Any integer column of indices or lengths as u64: [`ints`], then [`non_negative`].
pub fn non_negative_ints(name: &str, a: &dyn Array) -> ColumnResult<Vec<u64>> {
    non_negative(name, ints(name, a)?)
}

/// A float column (float32 or float64) as f32 (no nulls).
pub fn floats(name: &str, a: &dyn Array) -> ColumnResult<Vec<f32>> {
    refuse_nulls(name, a)?;
    match a.data_type() {
        DataType::Float32 => Ok(a.as_primitive::<Float32Type>().values().to_vec()),
        DataType::Float64 => Ok(a
            .as_primitive::<Float64Type>()
            .values()
            .iter()
            .map(|&v| v as f32)
            .collect()),
        t => Err(ColumnError::wrong_type(name, t, "float32 or float64")),
    }
}

/// A float column (float64 or float32) as f64 (no nulls): the video timestamps of the
/// episodes table.
pub fn f64s(name: &str, a: &dyn Array) -> ColumnResult<Vec<f64>> {
    refuse_nulls(name, a)?;
    match a.data_type() {
        DataType::Float64 => Ok(a.as_primitive::<Float64Type>().values().to_vec()),
        DataType::Float32 => Ok(a
            .as_primitive::<Float32Type>()
            .values()
            .iter()
            .map(|&v| f64::from(v))
            .collect()),
        t => Err(ColumnError::wrong_type(name, t, "float64 or float32")),
    }
}

/// The child values of rows `offset .. offset + len` of a fixed-size list of `size`,
/// checked against the child's length.
fn fixed_list_values(name: &str, a: &dyn Array, size: usize) -> ColumnResult<ArrayRef> {
    let l = a.as_fixed_size_list();
    let need = |rows: usize| rows.saturating_mul(size);
    let (start, count) = (need(l.offset()), need(l.len()));
    let found = l.values().len();
    if start.checked_add(count).is_none_or(|end| end > found) {
        return Err(ColumnError::new(
            name,
            ColumnErrorKind::ShortValues {
                found,
                expected: start.saturating_add(count),
            },
        ));
    }
    Ok(l.values().slice(start, count))
}

/// The rows of a list or large-list column, each as its own array, with every offset
/// checked against the values; `None` for other types.
fn list_rows(name: &str, a: &dyn Array) -> Option<ColumnResult<Vec<ArrayRef>>> {
    fn rows<O: OffsetSizeTrait>(
        name: &str,
        l: &GenericListArray<O>,
    ) -> ColumnResult<Vec<ArrayRef>> {
        let offsets = l.value_offsets();
        let values = l.values();
        let short = |expected: usize| {
            ColumnError::new(
                name,
                ColumnErrorKind::ShortValues {
                    found: values.len(),
                    expected,
                },
            )
        };
        (0..l.len())
            .map(|i| {
                let (Some(s), Some(e)) = (offsets.get(i), offsets.get(i + 1)) else {
                    return Err(short(0));
                };
                let (s, e) = (s.as_usize(), e.as_usize());
                if s > e || e > values.len() {
                    return Err(short(e.max(s)));
                }
                Ok(values.slice(s, e - s))
            })
            .collect()
    }
    match a.data_type() {
        DataType::List(_) => Some(rows(name, a.as_list::<i32>())),
        DataType::LargeList(_) => Some(rows(name, a.as_list::<i64>())),
        _ => None,
    }
}

/// A vector column: fixed-size list, list or large list of float32/float64, or a bare float
/// column (one value per row). Variable-length lists must have the same length in every row.
pub fn vectors(name: &str, a: &dyn Array) -> ColumnResult<VectorRows> {
    refuse_nulls(name, a)?;
    let rows: Vec<ArrayRef> = match a.data_type() {
        DataType::Float32 | DataType::Float64 => {
            return Ok(VectorRows {
                dim: 1,
                values: floats(name, a)?,
            })
        }
        DataType::FixedSizeList(_, n) => {
            let dim = usize::try_from(*n).unwrap_or(0);
            let values = floats(name, fixed_list_values(name, a, dim)?.as_ref())?;
            return Ok(VectorRows { dim, values });
        }
        DataType::List(_) | DataType::LargeList(_) => match list_rows(name, a) {
            Some(rows) => rows?,
            None => Vec::new(),
        },
        t => return Err(ColumnError::wrong_type(name, t, "a list of floats")),
    };
    let dim = rows.first().map_or(0, |r| r.len());
    let mut values = Vec::with_capacity(rows.len().saturating_mul(dim));
    for (row, r) in rows.iter().enumerate() {
        if r.len() != dim {
            return Err(ColumnError::new(
                name,
                ColumnErrorKind::RaggedRow {
                    row,
                    values: r.len(),
                    first: dim,
                },
            ));
        }
        values.extend(floats(name, r.as_ref())?);
    }
    Ok(VectorRows { dim, values })
}

/// The flattened leaf values of nested fixed-size lists of exactly `shape` (outermost
/// first), nulls refused at every level.
fn flatten_fixed(name: &str, a: &dyn Array, shape: &[usize]) -> ColumnResult<ArrayRef> {
    refuse_nulls(name, a)?;
    let mut level: Option<ArrayRef> = None;
    for &n in shape {
        let arr: &dyn Array = level.as_deref().unwrap_or(a);
        let child = match arr.data_type() {
            DataType::FixedSizeList(_, m) if usize::try_from(*m) == Ok(n) => {
                fixed_list_values(name, arr, n)?
            }
            t => {
                return Err(ColumnError::wrong_type(
                    name,
                    t,
                    format!("a fixed-size list of {n}"),
                ))
            }
        };
        refuse_nulls(name, child.as_ref())?;
        level = Some(child);
    }
    Ok(level.unwrap_or_else(|| arrow_array::make_array(a.to_data())))
}

/// A column of nested fixed-size lists of `shape` float32 values per row (`[dim]` for a
/// vector, `[horizon, dim]` for an action chunk): `rows × product(shape)` values, row-major.
pub fn fixed_f32(name: &str, a: &dyn Array, shape: &[usize]) -> ColumnResult<Vec<f32>> {
    let v = flatten_fixed(name, a, shape)?;
    match v.data_type() {
        DataType::Float32 => Ok(v.as_primitive::<Float32Type>().values().to_vec()),
        t => Err(ColumnError::wrong_type(name, t, "float32 values")),
    }
}

/// A column of fixed-size lists of `n` booleans per row: `rows × n` values.
pub fn fixed_bools(name: &str, a: &dyn Array, n: usize) -> ColumnResult<Vec<bool>> {
    let v = flatten_fixed(name, a, &[n])?;
    match v.data_type() {
        DataType::Boolean => Ok(v.as_boolean().values().iter().collect()),
        t => Err(ColumnError::wrong_type(name, t, "booleans")),
    }
}

/// What [`for_each_bytes`] calls with each row and its bytes.
type CellVisitor<'a> = dyn FnMut(usize, Option<&[u8]>) -> ColumnResult<()> + 'a;

/// Calls `cell` with each row's bytes (`None` for a null row) of a binary or string column
/// of any offset width or view layout, every offset and view checked against the buffers.
fn for_each_bytes(
    name: &str,
    a: &dyn Array,
    mut cell: impl FnMut(usize, Option<&[u8]>) -> ColumnResult<()>,
) -> ColumnResult<()> {
    fn offsets<T: ByteArrayType>(
        name: &str,
        a: &GenericByteArray<T>,
        cell: &mut CellVisitor<'_>,
    ) -> ColumnResult<()> {
        let (offsets, data) = (a.value_offsets(), a.value_data());
        for i in 0..a.len() {
            if a.is_null(i) {
                cell(i, None)?;
                continue;
            }
            let bytes = match (offsets.get(i), offsets.get(i + 1)) {
                (Some(s), Some(e)) => data.get(s.as_usize()..e.as_usize()),
                _ => None,
            };
            let Some(bytes) = bytes else {
                return Err(ColumnError::new(
                    name,
                    ColumnErrorKind::ShortValues {
                        found: data.len(),
                        expected: offsets.last().map_or(0, |o| o.as_usize()),
                    },
                ));
            };
            cell(i, Some(bytes))?;
        }
        Ok(())
    }
    fn views<T: ByteViewType + ?Sized>(
        name: &str,
        a: &GenericByteViewArray<T>,
        cell: &mut CellVisitor<'_>,
    ) -> ColumnResult<()> {
        // The Arrow view layout: length (low 32 bits); up to 12 bytes inline after it, or a
        // 4-byte prefix, the buffer index and the offset into that buffer.
        const MAX_INLINE: usize = 12;
        let buffers = a.data_buffers();
        for (i, &view) in a.views().iter().enumerate() {
            if a.is_null(i) {
                cell(i, None)?;
                continue;
            }
            let len = view as u32 as usize;
            if len <= MAX_INLINE {
                let raw = view.to_ne_bytes();
                cell(i, Some(&raw[4..4 + len]))?;
                continue;
            }
            let (buffer, offset) = ((view >> 64) as u32 as usize, (view >> 96) as u32 as usize);
            let bytes = buffers
                .get(buffer)
                .and_then(|b| b.get(offset..offset.checked_add(len)?));
            let Some(bytes) = bytes else {
                return Err(ColumnError::new(
                    name,
                    ColumnErrorKind::ShortValues {
                        found: buffers.get(buffer).map_or(0, |b| b.len()),
                        expected: offset.saturating_add(len),
                    },
                ));
            };
            cell(i, Some(bytes))?;
        }
        Ok(())
    }
    let cell: &mut CellVisitor<'_> = &mut cell;
    match a.data_type() {
        DataType::Binary => offsets(name, a.as_binary::<i32>(), cell),
        DataType::LargeBinary => offsets(name, a.as_binary::<i64>(), cell),
        DataType::BinaryView => views(name, a.as_binary_view(), cell),
        DataType::Utf8 => offsets(name, a.as_string::<i32>(), cell),
        DataType::LargeUtf8 => offsets(name, a.as_string::<i64>(), cell),
        DataType::Utf8View => views(name, a.as_string_view(), cell),
        t => Err(ColumnError::wrong_type(name, t, "binary or strings")),
    }
}

/// Any string column (utf8, large utf8, utf8 view) as owned strings (no nulls).
pub fn strings(name: &str, a: &dyn Array) -> ColumnResult<Vec<String>> {
    refuse_nulls(name, a)?;
    if !matches!(
        a.data_type(),
        DataType::Utf8 | DataType::LargeUtf8 | DataType::Utf8View
    ) {
        return Err(ColumnError::wrong_type(name, a.data_type(), "strings"));
    }
    let mut out = Vec::with_capacity(a.len());
    for_each_bytes(name, a, |row, bytes| {
        let s = std::str::from_utf8(bytes.unwrap_or_default())
            .map_err(|_| ColumnError::new(name, ColumnErrorKind::NotUtf8 { row }))?;
        out.push(s.to_owned());
        Ok(())
    })?;
    Ok(out)
}

/// `list<string>` (or large list) per row; a bare string column gives one string per row.
pub fn string_lists(name: &str, a: &dyn Array) -> ColumnResult<Vec<Vec<String>>> {
    match list_rows(name, a) {
        Some(rows) => rows?.iter().map(|r| strings(name, r.as_ref())).collect(),
        None => Ok(strings(name, a)?.into_iter().map(|s| vec![s]).collect()),
    }
}

/// An image column — `struct{bytes, path}` (LeRobot's and `datasets`' `Image`) or bare
/// binary — as each row's encoded bytes; a null cell (or null bytes) is `None`.
pub fn image_cells(name: &str, a: &dyn Array) -> ColumnResult<Vec<Option<Bytes>>> {
    let (bytes, outer): (&dyn Array, Option<&dyn Array>) = match a.data_type() {
        DataType::Struct(_) => {
            let b = a
                .as_struct()
                .column_by_name("bytes")
                .ok_or_else(|| ColumnError::new(name, ColumnErrorKind::NoBytesField))?;
            (b.as_ref(), Some(a))
        }
        _ => (a, None),
    };
    if !matches!(
        bytes.data_type(),
        DataType::Binary | DataType::LargeBinary | DataType::BinaryView
    ) {
        return Err(ColumnError::new(
            name,
            ColumnErrorKind::Type {
                found: bytes.data_type().clone(),
                expected: "binary image bytes".into(),
            },
        ));
    }
    if outer.is_some_and(|o| o.len() != bytes.len()) {
        return Err(ColumnError::new(
            name,
            ColumnErrorKind::ShortValues {
                found: bytes.len(),
                expected: a.len(),
            },
        ));
    }
    let mut out = Vec::with_capacity(bytes.len());
    for_each_bytes(name, bytes, |row, cell| {
        let present = cell.filter(|_| !outer.is_some_and(|o| o.is_null(row)));
        out.push(present.map(Bytes::copy_from_slice));
        Ok(())
    })?;
    Ok(out)
}

/// An image column as each row's encoded bytes, every row required to have them (a null
/// cell is [`ColumnErrorKind::NoImageBytes`]); see [`image_cells`].
pub fn images(name: &str, a: &dyn Array) -> ColumnResult<Vec<Bytes>> {
    image_cells(name, a)?
        .into_iter()
        .enumerate()
        .map(|(row, cell)| {
            cell.ok_or_else(|| ColumnError::new(name, ColumnErrorKind::NoImageBytes { row }))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use std::sync::Arc;

    use arrow_array::{
        BinaryArray, BinaryViewArray, BooleanArray, FixedSizeListArray, Float32Array, Float64Array,
        Int16Array, Int64Array, ListArray, StringArray, StringViewArray, StructArray, UInt64Array,
    };
    use arrow_buffer::{NullBuffer, OffsetBuffer};
    use arrow_schema::{Field, Fields};

    use super::*;

    fn fsl(values: ArrayRef, n: i32) -> ArrayRef {
        let field = Arc::new(Field::new("item", values.data_type().clone(), false));
        Arc::new(FixedSizeListArray::try_new(field, n, values, None).unwrap())
    }

    #[test]
    fn ints_widen_and_refuse() {
        let a = Int16Array::from(vec![-3, 4]);
        assert_eq!(ints("x", &a).unwrap(), vec![-3, 4]);
        let big = UInt64Array::from(vec![1, u64::MAX]);
        let e = ints("x", &big).unwrap_err();
        assert_eq!(
            e.kind,
            ColumnErrorKind::TooLarge {
                row: 1,
                value: u64::MAX
            }
        );
        let e = non_negative_ints("x", &a).unwrap_err();
        assert_eq!(e.to_string(), "column \"x\": -3 < 0");
        let nulls = Int64Array::from(vec![Some(1), None]);
        assert_eq!(ints("x", &nulls).unwrap_err().kind, ColumnErrorKind::Nulls);
        let e = ints("x", &Float32Array::from(vec![1.0])).unwrap_err();
        assert_eq!(
            e.to_string(),
            "column \"x\" is Float32, expected an integer"
        );
    }

    #[test]
    fn vectors_of_every_layout() {
        let flat: ArrayRef = Arc::new(Float64Array::from(vec![1.0, 2.0, 3.0, 4.0]));
        let v = vectors("v", fsl(flat.clone(), 2).as_ref()).unwrap();
        assert_eq!((v.dim, v.values), (2, vec![1.0, 2.0, 3.0, 4.0]));
        // A sliced fixed-size list reads only its own rows.
        let sliced = fsl(flat.clone(), 2).slice(1, 1);
        assert_eq!(
            vectors("v", sliced.as_ref()).unwrap().values,
            vec![3.0, 4.0]
        );
        let field = Arc::new(Field::new("item", DataType::Float64, false));
        let list = ListArray::new(
            field.clone(),
            OffsetBuffer::new(vec![0, 2, 4].into()),
            flat.clone(),
            None,
        );
        assert_eq!(vectors("v", &list).unwrap().dim, 2);
        let ragged = ListArray::new(field, OffsetBuffer::new(vec![0, 1, 4].into()), flat, None);
        let e = vectors("v", &ragged).unwrap_err();
        assert_eq!(
            e.to_string(),
            "column \"v\": row 1 has 3 values, row 0 has 1"
        );
        let bare = vectors("v", &Float32Array::from(vec![5.0])).unwrap();
        assert_eq!((bare.dim, bare.values), (1, vec![5.0]));
    }

    #[test]
    fn fixed_shapes_are_exact() {
        let leaf: ArrayRef = Arc::new(Float32Array::from(
            (0..12).map(|i| i as f32).collect::<Vec<_>>(),
        ));
        let chunk = fsl(fsl(leaf, 2), 3);
        assert_eq!(fixed_f32("a", chunk.as_ref(), &[3, 2]).unwrap().len(), 12);
        let e = fixed_f32("a", chunk.as_ref(), &[2, 3]).unwrap_err();
        assert!(matches!(e.kind, ColumnErrorKind::Type { .. }), "{e}");
        let pad = fsl(
            Arc::new(BooleanArray::from(vec![true, false, false, true])),
            2,
        );
        assert_eq!(
            fixed_bools("p", pad.as_ref(), 2).unwrap(),
            vec![true, false, false, true]
        );
        // The right shape of the wrong leaf type.
        let e = fixed_bools(
            "p",
            fsl(Arc::new(Float32Array::from(vec![0.0; 2])), 2).as_ref(),
            2,
        )
        .unwrap_err();
        assert!(e.to_string().ends_with("expected booleans"), "{e}");
    }

    #[test]
    fn strings_and_string_lists() {
        let s = StringArray::from(vec!["a", "bc"]);
        assert_eq!(strings("s", &s).unwrap(), vec!["a", "bc"]);
        let v = StringViewArray::from(vec!["short", "a string longer than twelve bytes"]);
        assert_eq!(
            strings("s", &v).unwrap()[1],
            "a string longer than twelve bytes"
        );
        assert_eq!(string_lists("s", &s).unwrap(), vec![vec!["a"], vec!["bc"]]);
    }

    #[test]
    fn image_cells_and_required_images() {
        let bytes = BinaryArray::from(vec![Some(&b"png"[..]), None]);
        let fields = Fields::from(vec![
            Field::new("bytes", DataType::Binary, true),
            Field::new("path", DataType::Utf8, true),
        ]);
        let st = StructArray::new(
            fields,
            vec![
                Arc::new(bytes.clone()),
                Arc::new(StringArray::from(vec!["a.png", "b.png"])),
            ],
            Some(NullBuffer::from(vec![true, true])),
        );
        let cells = image_cells("cam", &st).unwrap();
        assert_eq!(cells, vec![Some(Bytes::from_static(b"png")), None]);
        let e = images("cam", &st).unwrap_err();
        assert_eq!(e.kind, ColumnErrorKind::NoImageBytes { row: 1 });
        let view = BinaryViewArray::from(vec![&b"0123456789abcdef"[..], &b"x"[..]]);
        assert_eq!(
            images("cam", &view).unwrap()[0].as_ref(),
            b"0123456789abcdef"
        );
        let e = images("cam", &Int64Array::from(vec![1])).unwrap_err();
        assert!(matches!(e.kind, ColumnErrorKind::Type { .. }));
    }
}
