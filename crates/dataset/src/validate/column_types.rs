//! Whether a data file's Arrow column types can hold what the meta says: for the features
//! of a frame dataset, and against the chunk dataset's schema.

use arrow_schema::DataType;

use crate::layout::FeatureInfo;

/// Whether two Arrow types have the same structure, ignoring nullability and the names
/// of list children (`item` / `element`).
pub(super) fn same_type(a: &DataType, b: &DataType) -> bool {
    match (a, b) {
        (DataType::FixedSizeList(x, n), DataType::FixedSizeList(y, m)) => {
            n == m && same_type(x.data_type(), y.data_type())
        }
        (DataType::Struct(x), DataType::Struct(y)) => {
            x.len() == y.len()
                && x.iter()
                    .zip(y.iter())
                    .all(|(p, q)| p.name() == q.name() && same_type(p.data_type(), q.data_type()))
        }
        _ => a == b,
    }
}

fn is_float(t: &DataType) -> bool {
    matches!(t, DataType::Float32 | DataType::Float64)
}

fn is_int(t: &DataType) -> bool {
    t.is_integer()
}

/// Whether a data-file column type can hold a frame-dataset feature, as the reader reads it.
pub(super) fn frame_type_ok(f: &FeatureInfo, t: &DataType) -> Result<(), String> {
    let list_of_floats = |t: &DataType, n: Option<usize>| match t {
        DataType::FixedSizeList(c, m) => {
            is_float(c.data_type()) && n.is_none_or(|n| *m as usize == n)
        }
        DataType::List(c) | DataType::LargeList(c) => is_float(c.data_type()),
        _ => false,
    };
    let ok = match f.dtype.as_str() {
        "float32" | "float64" => {
            let dim = f.shape.iter().product::<u64>() as usize;
            (dim == 1 && is_float(t)) || list_of_floats(t, Some(dim))
        }
        "int64" | "int32" | "int16" | "int8" | "uint8" | "uint16" | "uint32" | "uint64" => {
            is_int(t)
        }
        "image" => match t {
            DataType::Struct(fields) => fields.iter().any(|x| {
                x.name() == "bytes"
                    && matches!(
                        x.data_type(),
                        DataType::Binary | DataType::LargeBinary | DataType::BinaryView
                    )
            }),
            DataType::Binary | DataType::LargeBinary | DataType::BinaryView => true,
            _ => false,
        },
        _ => true,
    };
    if ok {
        Ok(())
    } else {
        Err(format!(
            "column type {t} does not hold a {} feature of shape {:?}",
            f.dtype, f.shape
        ))
    }
}
