//! Reading a chunk dataset back: [`ChunkDataset`] (its meta files and data files per
//! split) and [`ChunkRowReader`], which yields the rows of a split as [`ChunkRows`] batches,
//! decoded with [`crate::columns`]; and [`parquet_column_bytes`], the bytes each column
//! takes on disk (what the size tests measure).

use std::collections::BTreeMap;
use std::fs::File;
use std::path::{Path, PathBuf};

use arrow_array::RecordBatch;
use bytes::Bytes;
use quovla_stats::OpenpiNormStatsFile;

use super::meta::ChunkInfo;
use super::schema::{ACTIONS_COLUMN, PAD_COLUMN, PROMPT_COLUMN, STATE_COLUMN};
use super::split::Split;
use crate::columns::{self, ColumnError};
use crate::error::{Error, Result};
use crate::layout;
use crate::reader;

/// Compressed bytes per top-level column of a Parquet file (column chunks with their page
/// headers, summed over row groups), from the footer.
pub fn parquet_column_bytes(path: &Path) -> Result<BTreeMap<String, u64>> {
    use parquet::file::reader::{FileReader, SerializedFileReader};
    reader::guarded(path, || {
        let f = File::open(path).map_err(|e| Error::io(path, e))?;
        let r = SerializedFileReader::new(f).map_err(|e| Error::parquet(path, e))?;
        let mut out = BTreeMap::new();
        for rg in r.metadata().row_groups() {
            for c in rg.columns() {
                let top = c.column_path().parts().first().cloned().unwrap_or_default();
                *out.entry(top).or_insert(0u64) += c.compressed_size().max(0) as u64;
            }
        }
        Ok(out)
    })
}

/// Rows of a chunk data file, column by column, as [`ChunkDataset::read_rows`] yields them.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ChunkRows {
    /// The data file.
    pub file: PathBuf,
    /// Row number of the first row within the file.
    pub first_row: u64,
    /// `episode_index` per row.
    pub episode_index: Vec<i64>,
    /// `frame_index` per row.
    pub frame_index: Vec<i64>,
    /// `index` per row (the source frame's global index).
    pub index: Vec<i64>,
    /// `task_index` per row.
    pub task_index: Vec<i64>,
    /// `timestamp` per row.
    pub timestamp: Vec<f32>,
    /// `prompt` per row.
    pub prompt: Vec<String>,
    /// `rows × max_dim`, row-major.
    pub state: Vec<f32>,
    /// `rows × horizon × max_dim`, row-major.
    pub actions: Vec<f32>,
    /// `rows × horizon`.
    pub action_is_pad: Vec<bool>,
    /// Encoded frames per camera (in `chunk_info.json` order), when asked for.
    pub images: Vec<Vec<Bytes>>,
}

impl ChunkRows {
    /// Rows held.
    pub fn len(&self) -> usize {
        self.episode_index.len()
    }

    /// True without rows.
    pub fn is_empty(&self) -> bool {
        self.episode_index.is_empty()
    }
}

/// An opened chunk dataset.
#[derive(Debug, Clone)]
pub struct ChunkDataset {
    root: PathBuf,
    info: ChunkInfo,
}

impl ChunkDataset {
    /// Reads `meta/chunk_info.json`.
    pub fn open(root: &Path) -> Result<ChunkDataset> {
        Ok(ChunkDataset {
            root: root.to_path_buf(),
            info: ChunkInfo::read(root)?,
        })
    }

    /// The folder.
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// `meta/chunk_info.json`.
    pub fn info(&self) -> &ChunkInfo {
        &self.info
    }

    /// The data files of a split, in row order.
    pub fn files(&self, split: Split) -> Vec<PathBuf> {
        self.info
            .data_files
            .of(split)
            .iter()
            .map(|f| layout::join(&self.root, f))
            .collect()
    }

    /// `meta/norm_stats.json`, parsed.
    pub fn norm_stats(&self) -> Result<OpenpiNormStatsFile> {
        let path = layout::join(&self.root, &self.info.normalization.norm_stats_path);
        let bytes = std::fs::read(&path).map_err(|e| Error::io(&path, e))?;
        serde_json::from_slice(&bytes).map_err(|source| Error::Json {
            path,
            cause: source,
        })
    }

    /// Reads the rows of a split in batches (images only when asked).
    pub fn read_rows(&self, split: Split, images: bool) -> ChunkRowReader {
        ChunkRowReader {
            files: self.files(split).into(),
            horizon: self.info.horizon,
            max_dim: self.info.max_dim,
            cameras: if images {
                self.info.cameras.clone()
            } else {
                vec![]
            },
            current: None,
            failed: false,
        }
    }
}

/// Iterator over [`ChunkRows`] batches; see [`ChunkDataset::read_rows`].
pub struct ChunkRowReader {
    files: std::collections::VecDeque<PathBuf>,
    horizon: usize,
    max_dim: usize,
    cameras: Vec<String>,
    current: Option<(
        PathBuf,
        parquet::arrow::arrow_reader::ParquetRecordBatchReader,
        u64,
    )>,
    failed: bool,
}

impl std::fmt::Debug for ChunkRowReader {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ChunkRowReader")
            .field("files_left", &self.files.len())
            .finish()
    }
}

impl ChunkRowReader {
    fn step(&mut self) -> Result<Option<ChunkRows>> {
        loop {
            if self.current.is_none() {
                let Some(path) = self.files.pop_front() else {
                    return Ok(None);
                };
                let cameras = self.cameras.clone();
                // Camera columns are most of the bytes: read only those asked for.
                let keep = move |name: &str| {
                    !name.starts_with(crate::spec::IMAGE_KEY_PREFIX)
                        || cameras.iter().any(|c| c == name)
                };
                let r = reader::open_parquet(&path, Some(&keep))?;
                self.current = Some((path, r, 0));
            }
            let Some((path, r, first)) = self.current.as_mut() else {
                continue;
            };
            let path = path.clone();
            let Some(b) = reader::next_batch(&path, r)? else {
                self.current = None;
                continue;
            };
            let first_row = *first;
            *first += b.num_rows() as u64;
            return self.convert(&path, first_row, &b).map(Some);
        }
    }

    fn convert(&self, path: &Path, first_row: u64, b: &RecordBatch) -> Result<ChunkRows> {
        let at = |e: ColumnError| e.in_file(path);
        let col = |name: &str| columns::column(b, name).map(|c| c.as_ref());
        let int = |name: &str| col(name).and_then(|c| columns::ints(name, c)).map_err(at);
        // The state is read as any vector column, so a width other than `max_dim` is
        // reported as such rather than as a type mismatch.
        let state = col(STATE_COLUMN)
            .and_then(|c| columns::vectors(STATE_COLUMN, c))
            .map_err(at)?;
        if state.dim != self.max_dim && b.num_rows() > 0 {
            return Err(Error::format(
                path,
                format!(
                    "column \"state\" has {} values per row, max_dim is {}",
                    state.dim, self.max_dim
                ),
            ));
        }
        let mut images = Vec::new();
        for c in &self.cameras {
            images.push(col(c).and_then(|a| columns::images(c, a)).map_err(at)?);
        }
        Ok(ChunkRows {
            file: path.to_path_buf(),
            first_row,
            episode_index: int("episode_index")?,
            frame_index: int("frame_index")?,
            index: int("index")?,
            task_index: int("task_index")?,
            timestamp: col("timestamp")
                .and_then(|c| columns::floats("timestamp", c))
                .map_err(at)?,
            prompt: col(PROMPT_COLUMN)
                .and_then(|c| columns::strings(PROMPT_COLUMN, c))
                .map_err(at)?,
            state: state.values,
            actions: col(ACTIONS_COLUMN)
                .and_then(|c| columns::fixed_f32(ACTIONS_COLUMN, c, &[self.horizon, self.max_dim]))
                .map_err(at)?,
            action_is_pad: col(PAD_COLUMN)
                .and_then(|c| columns::fixed_bools(PAD_COLUMN, c, self.horizon))
                .map_err(at)?,
            images,
        })
    }
}

impl Iterator for ChunkRowReader {
    type Item = Result<ChunkRows>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.failed {
            return None;
        }
        match self.step() {
            Ok(Some(r)) => Some(Ok(r)),
            Ok(None) => None,
            Err(e) => {
                self.failed = true;
                Some(Err(e))
            }
        }
    }
}
