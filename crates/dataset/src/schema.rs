//! Arrow schemas of the files we write, and the `features` of `info.json`.
//!
//! The data-file schema is what `datasets.Features(...).arrow_schema` gives for LeRobot's
//! `get_hf_features_from_features`: `Value` → primitive, `Sequence(length=N)` → fixed-size
//! list with a nullable `item` child, `Image()` → `struct{bytes: binary, path: string}`,
//! every field nullable. The same Features, as JSON, go in the `huggingface` schema
//! metadata key (`{"info": {"features": ...}}`), which is how `datasets` rebuilds `Image()`
//! columns from a bare Parquet file.

use std::collections::HashMap;
use std::sync::Arc;

use arrow_schema::{DataType, Field, Fields, Schema, SchemaRef};

use crate::layout::{FeatureInfo, Features, DEFAULT_FEATURE_KEYS};
use crate::spec::DatasetSpec;

/// Arrow type of a float32 vector column of `dim` values (a scalar for `dim == 1`,
/// because LeRobot maps shape `(1,)` to `Value`, not to a list).
pub(crate) fn vector_type(dim: usize) -> DataType {
    if dim == 1 {
        DataType::Float32
    } else {
        DataType::FixedSizeList(
            Arc::new(Field::new("item", DataType::Float32, true)),
            dim as i32,
        )
    }
}

/// `datasets.Image()`'s storage type.
pub(crate) fn image_type() -> DataType {
    DataType::Struct(Fields::from(vec![
        Field::new("bytes", DataType::Binary, true),
        Field::new("path", DataType::Utf8, true),
    ]))
}

/// The `features` of `info.json`: user features first, then LeRobot's five defaults (the
/// order `LeRobotDatasetMetadata.create` gives).
pub(crate) fn info_features(spec: &DatasetSpec) -> Features {
    let mut out = Vec::new();
    for v in spec.vectors() {
        out.push((
            v.key.clone(),
            FeatureInfo {
                dtype: "float32".into(),
                shape: vec![v.dim() as u64],
                names: serde_json::json!(v.names),
                extra: Default::default(),
            },
        ));
    }
    for c in &spec.cameras {
        let mut extra = std::collections::BTreeMap::new();
        if let Some(v) = &c.video {
            // LeRobot's `info` block of a video feature (get_video_info), as it writes it.
            extra.insert(
                "info".to_string(),
                serde_json::json!({
                    "video.height": c.height,
                    "video.width": c.width,
                    "video.codec": v.codec.name(),
                    "video.pix_fmt": "yuv420p",
                    "video.is_depth_map": false,
                    "video.fps": spec.fps,
                    "video.channels": c.channels,
                    "has_audio": false,
                }),
            );
        }
        out.push((
            c.key.clone(),
            FeatureInfo {
                dtype: if c.video.is_some() { "video" } else { "image" }.into(),
                shape: vec![c.height.into(), c.width.into(), c.channels.into()],
                names: serde_json::json!(["height", "width", "channels"]),
                extra,
            },
        ));
    }
    for key in DEFAULT_FEATURE_KEYS {
        out.push((
            key.to_string(),
            FeatureInfo {
                dtype: if key == "timestamp" {
                    "float32"
                } else {
                    "int64"
                }
                .into(),
                shape: vec![1],
                names: serde_json::Value::Null,
                extra: Default::default(),
            },
        ));
    }
    Features(out)
}

/// JSON of one `datasets` feature, keys in the order `datasets` itself writes them.
fn hf_feature_json(f: &FeatureInfo) -> String {
    let value = |dtype: &str| format!("{{\"dtype\": {}, \"_type\": \"Value\"}}", json_str(dtype));
    if f.dtype == "image" {
        "{\"_type\": \"Image\"}".to_string()
    } else if f.shape == [1] {
        value(&f.dtype)
    } else {
        format!(
            "{{\"feature\": {}, \"length\": {}, \"_type\": \"List\"}}",
            value(&f.dtype),
            f.shape.first().copied().unwrap_or(0)
        )
    }
}

fn json_str(s: &str) -> String {
    serde_json::Value::String(s.to_string()).to_string()
}

/// The `huggingface` schema-metadata value for the data files.
pub(crate) fn hf_metadata(features: &Features) -> String {
    let body: Vec<String> = features
        .iter()
        .filter(|(_, f)| f.dtype != "video")
        .map(|(k, f)| format!("{}: {}", json_str(k), hf_feature_json(f)))
        .collect();
    format!("{{\"info\": {{\"features\": {{{}}}}}}}", body.join(", "))
}

/// Schema of the data files, with the `huggingface` metadata.
pub(crate) fn data_schema(spec: &DatasetSpec) -> SchemaRef {
    let mut fields = Vec::new();
    for v in spec.vectors() {
        fields.push(Field::new(&v.key, vector_type(v.dim()), true));
    }
    // Video cameras have no column: their frames are in the MP4 files.
    for c in spec.cameras.iter().filter(|c| c.video.is_none()) {
        fields.push(Field::new(&c.key, image_type(), true));
    }
    fields.push(Field::new("timestamp", DataType::Float32, true));
    for key in &DEFAULT_FEATURE_KEYS[1..] {
        fields.push(Field::new(*key, DataType::Int64, true));
    }
    let metadata = HashMap::from([("huggingface".to_string(), hf_metadata(&info_features(spec)))]);
    Arc::new(Schema::new_with_metadata(fields, metadata))
}
