//! The data files of one split, `data/<split>/file-NNN.parquet`: opened as episodes arrive,
//! rolled over by LeRobot's size rule, finished and synced.

use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use arrow_schema::SchemaRef;
use parquet::arrow::ArrowWriter;
use parquet::file::properties::WriterProperties;

use super::split::Split;
use crate::error::{Error, Result};
use crate::layout;

/// One split's data files, opened as episodes arrive.
pub(super) struct SplitWriter {
    split: Split,
    /// Data files opened so far, relative to the root, in row order.
    files: Vec<String>,
    /// The open file: its writer, its path, rows written to it.
    current: Option<(ArrowWriter<BufWriter<File>>, PathBuf, u64)>,
}

impl SplitWriter {
    pub(super) fn new(split: Split) -> Self {
        SplitWriter {
            split,
            files: Vec::new(),
            current: None,
        }
    }

    /// LeRobot's rolling rule, as the frame writer applies it: a new file when the current
    /// one plus this episode, at its bytes per row so far, would reach the limit.
    pub(super) fn file_for(
        &mut self,
        root: &Path,
        rows: u64,
        limit_mb: f64,
        schema: &SchemaRef,
        props: &WriterProperties,
    ) -> Result<&mut ArrowWriter<BufWriter<File>>> {
        if let Some((w, _, done)) = &self.current {
            let written = w.bytes_written() as f64;
            if *done > 0 && written + written / *done as f64 * rows as f64 >= limit_mb * 1048576.0 {
                self.close()?;
            }
        }
        if self.current.is_none() {
            let rel = format!(
                "{}/{}/file-{:03}.parquet",
                layout::DATA_DIR,
                self.split.name(),
                self.files.len()
            );
            let path = layout::join(root, &rel);
            if let Some(dir) = path.parent() {
                std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
            }
            let f = File::create(&path).map_err(|e| Error::io(&path, e))?;
            let w = ArrowWriter::try_new(BufWriter::new(f), schema.clone(), Some(props.clone()))
                .map_err(|e| Error::parquet(&path, e))?;
            self.files.push(rel);
            self.current = Some((w, path, 0));
        }
        match self.current.as_mut() {
            Some((w, _, _)) => Ok(w),
            None => Err(Error::Spec("no open data file".into())),
        }
    }

    /// Counts `rows` more rows as written to the open file (its bytes per row so far).
    pub(super) fn rows_done(&mut self, rows: u64) {
        if let Some((_, _, done)) = self.current.as_mut() {
            *done += rows;
        }
    }

    /// The open file's path (for errors).
    pub(super) fn path(&self) -> PathBuf {
        self.current
            .as_ref()
            .map(|(_, p, _)| p.clone())
            .unwrap_or_default()
    }

    /// Data files opened, relative to the root, in row order.
    pub(super) fn files(&self) -> &[String] {
        &self.files
    }

    /// Finishes the open file (footer written, synced).
    pub(super) fn close(&mut self) -> Result<()> {
        if let Some((w, path, _)) = self.current.take() {
            let inner = w.into_inner().map_err(|e| Error::parquet(&path, e))?;
            let f = inner
                .into_inner()
                .map_err(|e| Error::io(&path, e.into_error()))?;
            f.sync_all().map_err(|e| Error::io(&path, e))?;
        }
        Ok(())
    }
}
