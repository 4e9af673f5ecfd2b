//! The chunk dataset's meta: chunk_info.json's own consistency, its data files' schema,
//! and, when the source frame dataset is there, the source's meta against what
//! chunk_info.json recorded of it.

use std::collections::BTreeSet;
use std::path::Path;

use crate::chunk::{self, ChunkInfo, Split};
use crate::layout;
use crate::reader::{self, Dataset};
use crate::sha256::sha256_hex;

use super::column_types::same_type;
use super::{At, Check, Findings};

/// chunk_info.json consistency and the data files' schema. False when rows cannot be read.
pub(super) fn check_chunk_meta(root: &Path, info: &ChunkInfo, f: &mut Findings) -> bool {
    if !check_chunk_info_fields(info, f) {
        return false;
    }
    let ok = check_chunk_data_files(root, info, f);
    check_cameras_listed(info, f);
    ok
}

/// chunk_info.json's fields: sizes in bounds, dims, fps, the normalization, the split
/// lists. False when a size makes the rows unreadable.
fn check_chunk_info_fields(info: &ChunkInfo, f: &mut Findings) -> bool {
    let mut ok = true;
    let mut bad = |m: String, f: &mut Findings| {
        f.error(Check::ChunkMeta, At::DATASET, m);
        ok = false;
    };
    // The bounds `quovla chunk` accepts; beyond them sizes could overflow.
    if !(1..=100_000).contains(&info.horizon) || !(1..=100_000).contains(&info.max_dim) {
        bad(
            format!(
                "horizon {} and max_dim {} must be in 1..=100000",
                info.horizon, info.max_dim
            ),
            f,
        );
    }
    for (name, m) in [("state", &info.state), ("actions", &info.actions)] {
        if m.dim == 0 || m.dim > info.max_dim {
            bad(
                format!(
                    "{name}.dim {} must be in 1..=max_dim ({})",
                    m.dim, info.max_dim
                ),
                f,
            );
        }
        if m.names.len() != m.dim {
            f.error(
                Check::ChunkMeta,
                At::feature(name),
                format!("{} names for {} dimensions", m.names.len(), m.dim),
            );
        }
        if m.degenerate_dims.iter().any(|&d| d >= m.dim) {
            bad(
                format!(
                    "{name}.degenerate_dims {:?} out of range",
                    m.degenerate_dims
                ),
                f,
            );
        }
    }
    if info.fps == 0 {
        bad("fps is 0".into(), f);
    }
    if info.normalization.method != "quantile" || info.normalization.clip {
        f.error(
            Check::ChunkMeta,
            At::DATASET,
            format!(
                "normalization {:?} (clip {}) is not quantile without clipping",
                info.normalization.method, info.normalization.clip
            ),
        );
    }
    if info.split.method != chunk::SPLIT_METHOD {
        f.error(
            Check::Split,
            At::DATASET,
            format!(
                "split method {:?} is not {:?}",
                info.split.method,
                chunk::SPLIT_METHOD
            ),
        );
    }
    let train = info.split.train.iter().copied().collect::<BTreeSet<u64>>();
    for e in &info.split.validation {
        if train.contains(e) {
            f.error(
                Check::Split,
                At::episode(*e),
                "episode is in both splits".into(),
            );
        }
    }
    let n = info.split.train.len() + info.split.validation.len();
    if n as u64 != info.total_episodes {
        f.error(
            Check::Totals,
            At::DATASET,
            format!(
                "total_episodes is {}, the split lists {n}",
                info.total_episodes
            ),
        );
    }
    ok
}

/// Every data file exists and has the chunk schema. False when one cannot be read.
fn check_chunk_data_files(root: &Path, info: &ChunkInfo, f: &mut Findings) -> bool {
    let mut ok = true;
    let want = chunk::chunk_schema(info.horizon, info.max_dim, &info.cameras);
    for split in Split::ALL {
        for rel in info.data_files.of(split) {
            let path = layout::join(root, rel);
            if !path.is_file() {
                f.error(
                    Check::Layout,
                    At::DATASET,
                    format!("data file {} is missing", path.display()),
                );
                ok = false;
                continue;
            }
            // Guarded like every Parquet call: a damaged footer must not panic.
            let schema = reader::guarded(&path, || {
                let file = std::fs::File::open(&path).map_err(|e| crate::Error::io(&path, e))?;
                parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(file)
                    .map(|b| b.schema().clone())
                    .map_err(|e| crate::Error::parquet(&path, e))
            })
            .map_err(|e| e.to_string());
            match schema {
                Err(e) => {
                    f.error(Check::Layout, At::DATASET, e);
                    ok = false;
                }
                Ok(s) => {
                    for field in want.fields() {
                        match s.field_with_name(field.name()) {
                            Err(_) => {
                                f.error(
                                    Check::Schema,
                                    At::feature(field.name()),
                                    format!(
                                        "{}: column {:?} is missing",
                                        path.display(),
                                        field.name()
                                    ),
                                );
                                ok = false;
                            }
                            Ok(got) if !same_type(got.data_type(), field.data_type()) => {
                                f.error(
                                    Check::Schema,
                                    At::feature(field.name()),
                                    format!(
                                        "{}: column {:?} is {}, expected {}",
                                        path.display(),
                                        field.name(),
                                        got.data_type(),
                                        field.data_type()
                                    ),
                                );
                                ok = false;
                            }
                            Ok(_) => {}
                        }
                    }
                }
            }
        }
    }
    ok
}

/// Every image feature is one of the cameras.
fn check_cameras_listed(info: &ChunkInfo, f: &mut Findings) {
    for (key, feat) in info.features.iter() {
        if feat.dtype == "image" && !info.cameras.iter().any(|c| c == key) {
            f.error(
                Check::ChunkMeta,
                At::feature(key),
                "image feature not listed in cameras".into(),
            );
        }
    }
}

/// The source frame dataset's meta against what chunk_info.json recorded of it.
pub(super) fn check_source_meta(ds: &Dataset, info: &ChunkInfo, f: &mut Findings) {
    let info_path = layout::join(ds.root(), layout::INFO_PATH);
    if let Ok(bytes) = std::fs::read(&info_path) {
        let sha = sha256_hex(&bytes);
        if sha != info.source.info_sha256 {
            f.warn(
                Check::Source,
                At::DATASET,
                format!(
                    "the source's info.json changed since the chunk dataset was built (sha256 {sha}, recorded {})",
                    info.source.info_sha256,
                ),
            );
        }
    }
    if info.normalization.stats_origin == "stored" {
        let stats_path = layout::join(ds.root(), layout::STATS_PATH);
        let sha = std::fs::read(&stats_path).ok().map(|b| sha256_hex(&b));
        if sha != info.source.stats_sha256 {
            f.warn(
                Check::Source,
                At::DATASET,
                "the source's meta/stats.json changed since the chunk dataset was built: rows were normalized with the old stats (meta/norm_stats.json keeps them)".into(),
            );
        }
    }
    if ds.info().fps != info.fps {
        f.error(
            Check::Source,
            At::DATASET,
            format!(
                "the source has fps {}, chunk_info.json {}",
                ds.info().fps,
                info.fps
            ),
        );
    }
    if ds.tasks() != info.tasks.as_slice() {
        f.error(
            Check::Source,
            At::feature("task_index"),
            "the source's task table differs from chunk_info.json's tasks".into(),
        );
    }
}
