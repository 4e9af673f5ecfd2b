//! The columns of the chunk data files: their names, the Arrow schema (with the `datasets`
//! Features JSON), the `features` of `chunk_info.json`, and the fixed Parquet settings that
//! make the files small and byte-identical across runs.

use std::sync::Arc;

use arrow_schema::{DataType, Field, Fields, Schema, SchemaRef};
use parquet::basic::{Compression, Encoding, ZstdLevel};
use parquet::file::properties::{EnabledStatistics, WriterProperties};
use parquet::schema::types::ColumnPath;

use crate::error::{Error, Result};
use crate::layout::{FeatureInfo, Features};

/// Column of the task prompt (openpi's name for the language instruction).
pub const PROMPT_COLUMN: &str = "prompt";
/// Column of the normalized, padded state.
pub const STATE_COLUMN: &str = "state";
/// Column of the normalized, padded action chunk.
pub const ACTIONS_COLUMN: &str = "actions";
/// Column of the pad mask of the action chunk.
pub const PAD_COLUMN: &str = "action_is_pad";
/// The integer id columns, in column order.
pub const ID_COLUMNS: [&str; 4] = ["episode_index", "frame_index", "index", "task_index"];
/// zstd level of every column. Level 1 finds the window-to-window matches as well as level 3
/// (compared on the action column of the `chunk_size` test's dataset) and is the fastest.
const ZSTD_LEVEL: i32 = 1;
/// Data pages of the action column may grow to this size, so that a whole episode is one
/// page (zstd compresses each page on its own; every page restart costs a full window).
const ACTION_PAGE_BYTES: usize = 256 << 20;

/// The Arrow schema of the chunk data files.
pub fn chunk_schema(horizon: usize, max_dim: usize, cameras: &[String]) -> SchemaRef {
    let mut fields: Vec<Field> = ID_COLUMNS
        .iter()
        .map(|k| Field::new(*k, DataType::Int64, false))
        .collect();
    fields.push(Field::new("timestamp", DataType::Float32, false));
    fields.push(Field::new(PROMPT_COLUMN, DataType::Utf8, false));
    fields.push(Field::new(STATE_COLUMN, vector_type(max_dim), false));
    fields.push(Field::new(
        ACTIONS_COLUMN,
        DataType::FixedSizeList(
            Arc::new(Field::new("item", vector_type(max_dim), false)),
            horizon as i32,
        ),
        false,
    ));
    fields.push(Field::new(
        PAD_COLUMN,
        DataType::FixedSizeList(
            Arc::new(Field::new("item", DataType::Boolean, false)),
            horizon as i32,
        ),
        false,
    ));
    for c in cameras {
        fields.push(Field::new(c, image_type(), true));
    }
    let metadata = std::collections::HashMap::from([(
        "huggingface".to_string(),
        hf_metadata(horizon, max_dim, cameras),
    )]);
    Arc::new(Schema::new_with_metadata(fields, metadata))
}

/// A fixed-size list of `dim` float32 values (the state, one action).
pub(super) fn vector_type(dim: usize) -> DataType {
    DataType::FixedSizeList(
        Arc::new(Field::new("item", DataType::Float32, false)),
        dim as i32,
    )
}

/// The fields of a camera column: the frame dataset's image struct.
pub(super) fn image_fields() -> Fields {
    Fields::from(vec![
        Field::new("bytes", DataType::Binary, true),
        Field::new("path", DataType::Utf8, true),
    ])
}

fn image_type() -> DataType {
    DataType::Struct(image_fields())
}

/// The `datasets` Features JSON, so `datasets.load_dataset("parquet", ...)` gives
/// `Image()` camera columns and fixed-length lists, as for the frame dataset.
fn hf_metadata(horizon: usize, max_dim: usize, cameras: &[String]) -> String {
    let value = |t: &str| format!("{{\"dtype\": \"{t}\", \"_type\": \"Value\"}}");
    let list = |inner: String, n: usize| {
        format!("{{\"feature\": {inner}, \"length\": {n}, \"_type\": \"List\"}}")
    };
    let mut parts: Vec<String> = ID_COLUMNS
        .iter()
        .map(|k| format!("\"{k}\": {}", value("int64")))
        .collect();
    parts.push(format!("\"timestamp\": {}", value("float32")));
    parts.push(format!("\"{PROMPT_COLUMN}\": {}", value("string")));
    parts.push(format!(
        "\"{STATE_COLUMN}\": {}",
        list(value("float32"), max_dim)
    ));
    parts.push(format!(
        "\"{ACTIONS_COLUMN}\": {}",
        list(list(value("float32"), max_dim), horizon)
    ));
    parts.push(format!(
        "\"{PAD_COLUMN}\": {}",
        list(value("bool"), horizon)
    ));
    for c in cameras {
        parts.push(format!(
            "{}: {{\"_type\": \"Image\"}}",
            serde_json::Value::String(c.clone())
        ));
    }
    format!("{{\"info\": {{\"features\": {{{}}}}}}}", parts.join(", "))
}

/// The `features` of `chunk_info.json`.
pub(super) fn chunk_features(
    horizon: usize,
    max_dim: usize,
    cameras: &[(String, FeatureInfo)],
) -> Features {
    let f = |dtype: &str, shape: Vec<u64>, names: serde_json::Value| FeatureInfo {
        dtype: dtype.into(),
        shape,
        names,
        extra: Default::default(),
    };
    let (h, d) = (horizon as u64, max_dim as u64);
    let mut out: Vec<(String, FeatureInfo)> = ID_COLUMNS
        .iter()
        .map(|k| (k.to_string(), f("int64", vec![1], serde_json::Value::Null)))
        .collect();
    out.push((
        "timestamp".into(),
        f("float32", vec![1], serde_json::Value::Null),
    ));
    out.push((
        PROMPT_COLUMN.into(),
        f("string", vec![1], serde_json::Value::Null),
    ));
    out.push((
        STATE_COLUMN.into(),
        f("float32", vec![d], serde_json::json!(["dim"])),
    ));
    out.push((
        ACTIONS_COLUMN.into(),
        f("float32", vec![h, d], serde_json::json!(["horizon", "dim"])),
    ));
    out.push((
        PAD_COLUMN.into(),
        f("bool", vec![h], serde_json::json!(["horizon"])),
    ));
    for (k, info) in cameras {
        out.push((
            k.clone(),
            f("image", info.shape.clone(), info.names.clone()),
        ));
    }
    Features(out)
}

/// Fixed Parquet settings (the same input gives the same bytes): zstd everywhere; no
/// dictionaries (they cannot help unique floats and would hide the windows' overlap from
/// zstd) except for the prompt, which repeats; delta encoding for the id columns; one
/// page per episode for the actions; chunk-level statistics only (page indexes of
/// 6400-byte rows are useless and cost time).
pub(super) fn chunk_properties(cameras: &[String]) -> Result<WriterProperties> {
    let zstd = ZstdLevel::try_new(ZSTD_LEVEL).map_err(|e| Error::Spec(e.to_string()))?;
    let path = |parts: &[&str]| ColumnPath::new(parts.iter().map(|s| s.to_string()).collect());
    let mut b = WriterProperties::builder()
        .set_compression(Compression::ZSTD(zstd))
        .set_dictionary_enabled(false)
        .set_statistics_enabled(EnabledStatistics::Chunk)
        .set_max_row_group_row_count(None)
        .set_max_row_group_bytes(None)
        .set_column_dictionary_enabled(path(&[PROMPT_COLUMN]), true)
        .set_column_data_page_size_limit(
            path(&[ACTIONS_COLUMN, "list", "item", "list", "item"]),
            ACTION_PAGE_BYTES,
        )
        .set_column_data_page_row_count_limit(
            path(&[ACTIONS_COLUMN, "list", "item", "list", "item"]),
            usize::MAX,
        );
    for k in ID_COLUMNS {
        b = b.set_column_encoding(path(&[k]), Encoding::DELTA_BINARY_PACKED);
    }
    for c in cameras {
        // Encoded frames do not compress; zstd on them only costs time.
        b = b.set_column_compression(path(&[c, "bytes"]), Compression::UNCOMPRESSED);
    }
    Ok(b.build())
}
