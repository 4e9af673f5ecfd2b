//! Helpers of the chunk, stats and validation tests: a realistic synthetic dataset and
//! ways to damage a dataset's files.

#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow_array::{ArrayRef, RecordBatch};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::arrow::ArrowWriter;
use quovla_dataset::*;

/// A deterministic uniform draw in [0, 1) per (stream, i).
pub fn uniform(stream: u64, i: u64) -> f64 {
    let x = chunk::splitmix64(chunk::splitmix64(stream) ^ i);
    (x >> 11) as f64 / (1u64 << 53) as f64
}

/// Approximately standard normal noise (sum of four uniforms, rescaled).
pub fn noise(stream: u64, i: u64) -> f32 {
    let s: f64 = (0..4).map(|k| uniform(stream * 4 + k, i)).sum();
    ((s - 2.0) * (3.0f64).sqrt()) as f32
}

/// A robot-like episode: 6 joints moving smoothly (sines with episode-dependent phase and
/// frequency) plus sensor noise, a gripper that opens and closes (±1), and the action =
/// the next frame's joint targets (with command noise) and the gripper command.
pub fn robot_episode(e: usize, n: usize, dim: usize, fps: u32, task: &str) -> Episode {
    let mut state = Vec::with_capacity(n * dim);
    let mut action = Vec::with_capacity(n * dim);
    let joint = |d: usize, t: f64| -> f64 {
        let f = 0.05 + 0.02 * d as f64 + 0.01 * (e % 5) as f64;
        let phase = uniform(1000 + d as u64, e as u64) * std::f64::consts::TAU;
        (0.8 - 0.05 * d as f64) * (std::f64::consts::TAU * f * t + phase).sin() + 0.1 * d as f64
    };
    let gripper = |f: usize| {
        if (f / 60).is_multiple_of(2) {
            -1.0f32
        } else {
            1.0
        }
    };
    for f in 0..n {
        let t = f as f64 / fps as f64;
        for d in 0..dim {
            let i = (e * 100_000 + f * dim + d) as u64;
            if d == dim - 1 {
                state.push(gripper(f) * 0.04);
                action.push(gripper(f + 1));
            } else {
                state.push(joint(d, t) as f32 + 0.002 * noise(1, i));
                action.push(joint(d, t + 1.0 / fps as f64) as f32 + 0.005 * noise(2, i));
            }
        }
    }
    Episode {
        task: task.into(),
        timestamps: (0..n).map(|f| f as f32 / fps as f32).collect(),
        state,
        action,
        ..Default::default()
    }
}

/// A camera-free spec with `dim`-dimensional state and action.
pub fn robot_spec(dim: usize, fps: u32) -> DatasetSpec {
    DatasetSpec {
        fps,
        robot_type: Some("synthetic".into()),
        state: Some(VectorFeature::state((0..dim).map(|i| format!("q{i}")))),
        action: Some(VectorFeature::action((0..dim).map(|i| format!("u{i}")))),
        extra: vec![],
        cameras: vec![],
    }
}

/// Writes `episodes` robot episodes of `len(e)` frames.
pub fn write_robot(target: &Path, episodes: usize, len: impl Fn(usize) -> usize, dim: usize) {
    let tasks = ["pick up the bowl", "open the drawer", "stack the blocks"];
    let mut w = DatasetWriter::create(target, robot_spec(dim, 10), WriteOptions::default())
        .expect("create");
    for e in 0..episodes {
        w.write_episode(&robot_episode(e, len(e), dim, 10, tasks[e % 3]))
            .expect("write");
    }
    w.finish().expect("finish");
}

/// Rewrites a Parquet file with `edit` applied to its columns (same schema and metadata),
/// as a damaged or hand-edited file would look.
pub fn rewrite_parquet(path: &Path, edit: impl Fn(&str, &ArrayRef, usize) -> ArrayRef) {
    let f = std::fs::File::open(path).expect("open parquet");
    let reader = ParquetRecordBatchReaderBuilder::try_new(f)
        .expect("parquet")
        .build()
        .expect("reader");
    let batches: Vec<RecordBatch> = reader.map(|b| b.expect("batch")).collect();
    let schema = batches[0].schema();
    let mut out = Vec::new();
    let mut first_row = 0;
    for b in &batches {
        let cols: Vec<ArrayRef> = schema
            .fields()
            .iter()
            .zip(b.columns())
            .map(|(f, c)| edit(f.name(), c, first_row))
            .collect();
        first_row += b.num_rows();
        out.push(RecordBatch::try_new(schema.clone(), cols).expect("edited batch"));
    }
    let f = std::fs::File::create(path).expect("create");
    let mut w = ArrowWriter::try_new(f, schema, None).expect("writer");
    for b in &out {
        w.write(b).expect("write");
    }
    w.close().expect("close");
}

/// A float32 column (scalar, fixed-size list, or nested fixed-size lists) with
/// `values[flat] = f(flat, old)` applied.
pub fn map_floats(c: &ArrayRef, f: impl Fn(usize, f32) -> f32) -> ArrayRef {
    use arrow_array::cast::AsArray;
    use arrow_array::types::Float32Type;
    use arrow_array::{Array, FixedSizeListArray, Float32Array};
    match c.data_type() {
        arrow_schema::DataType::Float32 => {
            let v = c.as_primitive::<Float32Type>();
            Arc::new(Float32Array::from(
                v.values()
                    .iter()
                    .enumerate()
                    .map(|(i, &x)| f(i, x))
                    .collect::<Vec<_>>(),
            ))
        }
        arrow_schema::DataType::FixedSizeList(field, n) => {
            let l = c.as_fixed_size_list();
            let child = map_floats(l.values(), f);
            Arc::new(
                FixedSizeListArray::try_new(field.clone(), *n, child, l.nulls().cloned())
                    .expect("list"),
            )
        }
        t => panic!("not a float column: {t}"),
    }
}

/// An int64 column with `f(row, old)` applied.
pub fn map_ints(c: &ArrayRef, f: impl Fn(usize, i64) -> i64) -> ArrayRef {
    use arrow_array::cast::AsArray;
    use arrow_array::types::Int64Type;
    let v = c.as_primitive::<Int64Type>();
    Arc::new(arrow_array::Int64Array::from(
        v.values()
            .iter()
            .enumerate()
            .map(|(i, &x)| f(i, x))
            .collect::<Vec<_>>(),
    ))
}

/// The data files of a frame dataset.
pub fn data_files(root: &Path) -> Vec<PathBuf> {
    Dataset::open(root).expect("open").data_files()
}

/// Bytes of the frame dataset's `observation.state` and `action` columns.
pub fn frame_state_action_bytes(root: &Path) -> u64 {
    data_files(root)
        .iter()
        .map(|p| {
            let b = chunk::parquet_column_bytes(p).expect("column bytes");
            b.get(STATE_KEY).copied().unwrap_or(0) + b.get(ACTION_KEY).copied().unwrap_or(0)
        })
        .sum()
}

/// An image column (`struct{bytes, path}`) with `bytes[row] = f(row, old)`.
pub fn map_images(c: &ArrayRef, f: impl Fn(usize, &[u8]) -> Vec<u8>) -> ArrayRef {
    use arrow_array::cast::AsArray;
    use arrow_array::{Array, BinaryArray, StructArray};
    let s = c.as_struct();
    let bytes = s.column_by_name("bytes").expect("bytes").as_binary::<i32>();
    let new: Vec<Vec<u8>> = (0..bytes.len()).map(|i| f(i, bytes.value(i))).collect();
    let new = BinaryArray::from_iter_values(new.iter().map(|b| b.as_slice()));
    let path = s.column_by_name("path").expect("path").clone();
    Arc::new(
        StructArray::try_new(
            s.fields().clone(),
            vec![Arc::new(new), path],
            s.nulls().cloned(),
        )
        .expect("struct"),
    )
}

/// Edits a JSON file in place.
pub fn edit_json(path: &Path, edit: impl FnOnce(&mut serde_json::Value)) {
    let mut v: serde_json::Value =
        serde_json::from_slice(&std::fs::read(path).expect("read json")).expect("json");
    edit(&mut v);
    std::fs::write(path, serde_json::to_vec_pretty(&v).expect("serialize")).expect("write json");
}
