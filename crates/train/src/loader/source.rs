//! What a loader reads from: the index of every row — (data file, row group, row) — built
//! once from the Parquet footers, and the reads of one row group at a time, decoded with
//! [`quovla_dataset::columns`].

use std::fs::File;
use std::panic::AssertUnwindSafe;
use std::path::{Path, PathBuf};

use arrow_array::RecordBatch;
use parquet::arrow::arrow_reader::{
    ArrowReaderMetadata, ArrowReaderOptions, ParquetRecordBatchReaderBuilder,
};
use parquet::arrow::ProjectionMask;
use quovla_dataset::chunk::{ACTIONS_COLUMN, PAD_COLUMN, PROMPT_COLUMN, STATE_COLUMN};
use quovla_dataset::columns::{self, Bytes, ColumnError};
use quovla_dataset::{ChunkDataset, Split};

use super::batch::DataShape;
use crate::error::{Error, Result};

/// One row group of one data file.
#[derive(Debug, Clone)]
pub(super) struct Group {
    /// Index into [`Source::files`].
    pub(super) file: usize,
    /// Row group within that file.
    pub(super) row_group: usize,
    /// Its rows.
    pub(super) rows: usize,
}

/// A row: index into the groups, row within the group.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) struct RowRef {
    /// Index into [`Source::groups`].
    pub(super) group: u32,
    /// Row within the group.
    pub(super) row: u32,
}

/// The decoded non-image columns and the encoded images of one row group.
#[derive(Debug)]
pub(super) struct GroupData {
    /// The data file (for errors).
    pub(super) path: PathBuf,
    /// `episode_index` per row.
    pub(super) episode: Vec<i64>,
    /// `frame_index` per row.
    pub(super) frame: Vec<i64>,
    /// `prompt` per row.
    pub(super) prompt: Vec<String>,
    /// `rows × max_dim`.
    pub(super) state: Vec<f32>,
    /// `rows × horizon × max_dim`.
    pub(super) actions: Vec<f32>,
    /// `rows × horizon`.
    pub(super) pad: Vec<bool>,
    /// Per camera, per row: the encoded frame, `None` for a null or empty cell.
    pub(super) images: Vec<Vec<Option<Bytes>>>,
}

/// Everything a loader reads from: the files' footers, the row index, the shapes.
#[derive(Debug)]
pub(super) struct Source {
    /// The split's data files with their footers, read once.
    pub(super) files: Vec<(PathBuf, ArrowReaderMetadata)>,
    /// Every non-empty row group, in file order.
    pub(super) groups: Vec<Group>,
    /// The batches' shapes.
    pub(super) shape: DataShape,
}

/// Runs a Parquet/Arrow call that may panic on a damaged file, as an error naming the file.
pub(super) fn guarded<T>(path: &Path, f: impl FnOnce() -> Result<T>) -> Result<T> {
    match std::panic::catch_unwind(AssertUnwindSafe(f)) {
        Ok(r) => r,
        Err(p) => {
            let what = p
                .downcast_ref::<String>()
                .cloned()
                .or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()))
                .unwrap_or_else(|| "a panic".into());
            Err(Error::format(path, format!("unreadable Parquet ({what})")))
        }
    }
}

impl Source {
    /// Reads the footers of the split's data files and indexes their row groups.
    pub(super) fn open(
        dataset: &ChunkDataset,
        split: Split,
        cameras: &[String],
        image_size: u32,
    ) -> Result<Source> {
        let info = dataset.info();
        for c in cameras {
            if !info.cameras.contains(c) {
                return Err(Error::Options(format!(
                    "camera {c:?} is not a camera column of {}",
                    dataset.root().display()
                )));
            }
        }
        if image_size == 0 {
            return Err(Error::Options("image_size must be at least 1".into()));
        }
        let mut files = Vec::new();
        let mut groups = Vec::new();
        for path in dataset.files(split) {
            let meta = guarded(&path, || {
                let f = File::open(&path).map_err(|e| Error::io(&path, e))?;
                ArrowReaderMetadata::load(&f, ArrowReaderOptions::new())
                    .map_err(|e| Error::format(&path, e.to_string()))
            })?;
            for (i, rg) in meta.metadata().row_groups().iter().enumerate() {
                let rows = usize::try_from(rg.num_rows()).unwrap_or(0);
                if rows > 0 {
                    groups.push(Group {
                        file: files.len(),
                        row_group: i,
                        rows,
                    });
                }
            }
            files.push((path, meta));
        }
        if groups.len() > u32::MAX as usize || groups.iter().any(|g| g.rows > u32::MAX as usize) {
            return Err(Error::Options(
                "too many row groups or rows for the index".into(),
            ));
        }
        Ok(Source {
            files,
            groups,
            shape: DataShape {
                horizon: info.horizon,
                max_dim: info.max_dim,
                state_dim: info.state.dim,
                action_dim: info.actions.dim,
                cameras: cameras.to_vec(),
                image_size,
            },
        })
    }

    /// Rows of the split.
    pub(super) fn total_rows(&self) -> usize {
        self.groups.iter().map(|g| g.rows).sum()
    }

    /// Reads and decodes row group `g` (images stay encoded).
    pub(super) fn load_group(&self, g: usize) -> Result<GroupData> {
        let group = &self.groups[g];
        let (path, meta) = &self.files[group.file];
        guarded(path, || {
            let f = File::open(path).map_err(|e| Error::io(path, e))?;
            let builder = ParquetRecordBatchReaderBuilder::new_with_metadata(f, meta.clone());
            let mut names: Vec<&str> = vec![
                "episode_index",
                "frame_index",
                PROMPT_COLUMN,
                STATE_COLUMN,
                ACTIONS_COLUMN,
                PAD_COLUMN,
            ];
            names.extend(self.shape.cameras.iter().map(String::as_str));
            let schema = builder.schema().clone();
            let mut roots = Vec::with_capacity(names.len());
            for n in &names {
                let i = schema.index_of(n).map_err(|_| {
                    Error::format(path, format!("no column {n:?} (not a chunk data file?)"))
                })?;
                roots.push(i);
            }
            let mask = ProjectionMask::roots(builder.parquet_schema(), roots);
            let reader = builder
                .with_row_groups(vec![group.row_group])
                .with_projection(mask)
                .with_batch_size(group.rows.max(1))
                .build()
                .map_err(|e| Error::format(path, e.to_string()))?;
            let (h, d) = (self.shape.horizon, self.shape.max_dim);
            let mut out = GroupData {
                path: path.clone(),
                episode: Vec::with_capacity(group.rows),
                frame: Vec::with_capacity(group.rows),
                prompt: Vec::with_capacity(group.rows),
                state: Vec::with_capacity(group.rows * d),
                actions: Vec::with_capacity(group.rows * h * d),
                pad: Vec::with_capacity(group.rows * h),
                images: vec![Vec::with_capacity(group.rows); self.shape.cameras.len()],
            };
            for batch in reader {
                let b: RecordBatch = batch.map_err(|e| Error::format(path, e.to_string()))?;
                let at = |e: ColumnError| Error::format(path, e.to_string());
                let col = |n: &str| columns::column(&b, n).map(|c| c.as_ref());
                let ints = |n: &str| col(n).and_then(|c| columns::ints(n, c)).map_err(at);
                out.episode.extend(ints("episode_index")?);
                out.frame.extend(ints("frame_index")?);
                out.prompt.extend(
                    col(PROMPT_COLUMN)
                        .and_then(|c| columns::strings(PROMPT_COLUMN, c))
                        .map_err(at)?,
                );
                out.state.extend(
                    col(STATE_COLUMN)
                        .and_then(|c| columns::fixed_f32(STATE_COLUMN, c, &[d]))
                        .map_err(at)?,
                );
                out.actions.extend(
                    col(ACTIONS_COLUMN)
                        .and_then(|c| columns::fixed_f32(ACTIONS_COLUMN, c, &[h, d]))
                        .map_err(at)?,
                );
                out.pad.extend(
                    col(PAD_COLUMN)
                        .and_then(|c| columns::fixed_bools(PAD_COLUMN, c, h))
                        .map_err(at)?,
                );
                for (c, name) in self.shape.cameras.iter().enumerate() {
                    let cells = col(name)
                        .and_then(|a| columns::image_cells(name, a))
                        .map_err(at)?;
                    // An empty cell is as good as a null one: no image for this camera.
                    out.images[c].extend(cells.into_iter().map(|b| b.filter(|b| !b.is_empty())));
                }
            }
            if out.episode.len() != group.rows {
                return Err(Error::format(
                    path,
                    format!(
                        "row group {} yielded {} rows, its footer says {}",
                        group.row_group,
                        out.episode.len(),
                        group.rows
                    ),
                ));
            }
            Ok(out)
        })
    }
}
