//! The row scan of a frame dataset: every data file once, every row checked against the
//! episodes table (ids, timestamps, finite values, images), and fed to the stats
//! accumulator on the way.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use arrow_array::{RecordBatch, RecordBatchReader};
use arrow_schema::SchemaRef;
use bytes::Bytes;

use crate::layout::{self, Info};
use crate::reader::{self, Dataset};
use crate::restats::StatsAccumulator;
use crate::stats;

use super::column_types::frame_type_ok;
use super::frame::{file_ids, FramePlan, Span};
use super::images::{check_image_structure, decode_image};
use super::row_checks::{check_timestamp, first_non_finite};
use super::{At, Check, Findings, ValidateOptions};

/// Reads every row of every data file the episodes point to and checks it; feeds the
/// stats' first pass. Rows are matched to episodes by their global position, resynchronized
/// at each file.
pub(super) fn scan_frame_rows(
    ds: &Dataset,
    plan: &FramePlan,
    spans: &mut [Span],
    acc: Option<&mut StatsAccumulator>,
    options: &ValidateOptions,
    f: &mut Findings,
) {
    let mut scan = RowScan {
        ds,
        plan,
        options,
        wanted: columns_read(plan),
        ntasks: ds.tasks().len() as i64,
        spans,
        acc,
        prev_ts: None,
        total_rows: 0,
    };
    for id in file_ids(ds) {
        scan.scan_data_file(id, f);
    }
    check_rows_per_episode(scan.spans, f);
    check_total_rows(scan.total_rows, ds.info(), f);
}

/// The columns the scan reads: the plan's and LeRobot's default features.
fn columns_read(plan: &FramePlan) -> BTreeSet<String> {
    plan.vectors
        .iter()
        .map(|v| v.0.clone())
        .chain(plan.images.iter().map(|i| i.0.clone()))
        .chain(layout::DEFAULT_FEATURE_KEYS.iter().map(|s| s.to_string()))
        .collect()
}

/// What the scan of every data file shares.
struct RowScan<'a> {
    ds: &'a Dataset,
    plan: &'a FramePlan,
    options: &'a ValidateOptions,
    wanted: BTreeSet<String>,
    /// Rows of the task table: valid `task_index` values are `0..ntasks`.
    ntasks: i64,
    spans: &'a mut [Span],
    acc: Option<&'a mut StatsAccumulator>,
    /// (span, frame, timestamp) of the last row read: a timestamp is compared with the
    /// previous frame's only when that was the row before it.
    prev_ts: Option<(usize, u64, f32)>,
    /// Rows read from all files so far.
    total_rows: u64,
}

/// Where the scan is within one data file.
struct FilePosition {
    /// The file's `(chunk, file)`.
    id: (u64, u64),
    path: PathBuf,
    /// The dataset row (global index) of the file's next row.
    pos: u64,
    /// The span the next row should belong to.
    span: usize,
    /// Rows of the file read so far.
    rows: u64,
    /// (first row in the file, its dataset row, count) of rows outside every episode.
    orphans: Option<(u64, u64, u64)>,
}

/// One row of a batch, placed in its episode.
struct Row<'b> {
    batch: &'b FrameBatch,
    /// The row within the batch.
    i: usize,
    /// Its dataset row (global index).
    pos: u64,
    episode: u64,
    /// Its frame within the episode.
    frame: u64,
}

impl Row<'_> {
    fn at(&self) -> At<'static> {
        At::frame(self.episode, self.frame)
    }
}

impl RowScan<'_> {
    /// Every row of one data file, then the file's row count against the episodes table.
    fn scan_data_file(&mut self, id: (u64, u64), f: &mut Findings) {
        let info = self.ds.info();
        let path = layout::join(
            self.ds.root(),
            &layout::format_path(&info.data_path, id.0, id.1),
        );
        let expected: u64 = self
            .spans
            .iter()
            .filter(|s| s.file == id)
            .map(|s| s.to - s.from)
            .sum();
        let mut at = self.resynchronize(id, path);
        let keep = |n: &str| self.wanted.contains(n);
        let mut r = match reader::open_parquet(&at.path, Some(&keep)) {
            Ok(r) => r,
            Err(e) => {
                f.error(Check::Layout, At::DATASET, format!("{e}"));
                return;
            }
        };
        if !check_frame_schema(&at.path, &r.schema(), info, f) {
            return;
        }
        loop {
            let batch = match reader::next_batch(&at.path, &mut r) {
                Ok(Some(b)) => b,
                Ok(None) => break,
                Err(e) => {
                    f.error(Check::Layout, At::DATASET, format!("{e}"));
                    break;
                }
            };
            let fb = match decode_frame_batch(&at.path, &batch, self.plan) {
                Ok(fb) => fb,
                Err(e) => {
                    f.error(Check::Schema, At::DATASET, format!("{e}"));
                    break;
                }
            };
            self.accumulate_stats(&fb);
            for i in 0..batch.num_rows() {
                self.check_row(&mut at, &fb, i, f);
            }
        }
        report_orphans(&at, f);
        self.total_rows += at.rows;
        if at.rows != expected {
            f.error(
                Check::Episodes,
                At::DATASET,
                format!(
                    "{} has {} rows, the episodes table puts {expected} there",
                    at.path.display(),
                    at.rows
                ),
            );
        }
    }

    /// Resynchronize: the file's rows start where its first episode starts, whatever the
    /// files before it held, so one bad file does not shift every later report.
    fn resynchronize(&self, id: (u64, u64), path: PathBuf) -> FilePosition {
        let pos = self
            .spans
            .iter()
            .filter(|s| s.file == id)
            .map(|s| s.from)
            .min()
            .unwrap_or(self.total_rows);
        FilePosition {
            id,
            path,
            pos,
            span: self.spans.partition_point(|s| s.to <= pos),
            rows: 0,
            orphans: None,
        }
    }

    /// The stats' first pass over a batch.
    fn accumulate_stats(&mut self, fb: &FrameBatch) {
        let plan = self.plan;
        if let Some(acc) = self.acc.as_deref_mut() {
            for (i, (_, v)) in fb.vectors.iter().enumerate() {
                if let Some(a) = plan.vector_acc[i] {
                    // A refusal is reported by the non_finite check, row by row.
                    let _ = acc.add_floats(a, v);
                }
            }
            let _ = acc.add_floats(plan.timestamp, &fb.ts);
            for (i, (_, a)) in plan.int_acc.iter().enumerate() {
                if let Some(a) = a {
                    acc.add_ints(*a, &fb.ints[i]);
                }
            }
        }
    }

    /// Places row `i` of the batch in its episode and runs every row check on it.
    fn check_row(&mut self, at: &mut FilePosition, fb: &FrameBatch, i: usize, f: &mut Findings) {
        let pos = at.pos;
        at.pos += 1;
        at.rows += 1;
        while at.span < self.spans.len() && self.spans[at.span].to <= pos {
            at.span += 1;
        }
        let Some(span) = self.spans.get_mut(at.span).filter(|s| s.from <= pos) else {
            // Reported once per file, not once per row.
            at.orphans.get_or_insert((at.rows - 1, pos, 0)).2 += 1;
            return;
        };
        span.seen += 1;
        let row = Row {
            batch: fb,
            i,
            pos,
            episode: span.episode,
            frame: pos - span.from,
        };
        check_row_file(span, at, f);
        check_row_ids(span, &row, self.ntasks, f);
        let prev = match self.prev_ts {
            Some((c, fr, t)) if c == at.span && fr + 1 == row.frame => Some(t),
            _ => None,
        };
        let ts = fb.ts[i];
        check_timestamp(f, self.ds.info().fps, row.episode, row.frame, ts, prev);
        self.prev_ts = Some((at.span, row.frame, ts));
        check_row_vectors(self.plan, &row, f);
        check_row_images(
            self.plan,
            self.options,
            span,
            &row,
            self.acc.as_deref_mut(),
            f,
        );
    }
}

/// Rows of an episode found in another data file than the table's (once per episode).
fn check_row_file(span: &mut Span, at: &FilePosition, f: &mut Findings) {
    if span.file != at.id && !span.file_reported {
        span.file_reported = true;
        f.error(
            Check::Episodes,
            At::episode(span.episode),
            format!(
                "rows of this episode are in {}, the episodes table says chunk {} file {}",
                at.path.display(),
                span.file.0,
                span.file.1
            ),
        );
    }
}

/// `episode_index`, `frame_index`, `index` and `task_index` against the episodes table.
fn check_row_ids(span: &Span, row: &Row<'_>, ntasks: i64, f: &mut Findings) {
    let (e, frame, pos, at) = (row.episode, row.frame, row.pos, row.at());
    let [fi, ei, ix, ti] = [0, 1, 2, 3].map(|k| row.batch.ints[k][row.i]);
    if ei != e as i64 {
        f.error(
            Check::Ids,
            at.on("episode_index"),
            format!("episode_index is {ei}, the episodes table puts this row in episode {e}"),
        );
    }
    if fi != frame as i64 {
        f.error(
            Check::Ids,
            at.on("frame_index"),
            format!("frame_index is {fi}, expected {frame}"),
        );
    }
    if ix != pos as i64 {
        f.error(
            Check::Ids,
            at.on("index"),
            format!(
                "index is {ix}, expected {pos} (global and contiguous: dataset_from_index + frame)"
            ),
        );
    }
    if !(0..ntasks).contains(&ti) {
        f.error(
            Check::Ids,
            at.on("task_index"),
            format!("task_index {ti} is not in the task table (0..{ntasks})"),
        );
    } else if span.task.is_some_and(|t| t != ti) {
        f.error(
            Check::Ids,
            at.on("task_index"),
            format!(
                "task_index is {ti}, the episode's task is task_index {}",
                span.task.unwrap_or(-1)
            ),
        );
    }
}

/// NaN/±inf in the row's float vectors.
fn check_row_vectors(plan: &FramePlan, row: &Row<'_>, f: &mut Findings) {
    for ((key, _), (dim, values)) in plan.vectors.iter().zip(&row.batch.vectors) {
        let r = &values[row.i * dim..(row.i + 1) * dim];
        if let Some(d) = first_non_finite(r) {
            f.error(
                Check::NonFinite,
                row.at().on(key),
                format!("dimension {d} is {}", r[d]),
            );
        }
    }
}

/// Every image's structure; a full decode of LeRobot's stats sample of the episode (or of
/// every frame with `--deep`), whose pixels feed the image stats.
fn check_row_images(
    plan: &FramePlan,
    options: &ValidateOptions,
    span: &mut Span,
    row: &Row<'_>,
    mut acc: Option<&mut StatsAccumulator>,
    f: &mut Findings,
) {
    let (e, frame, at) = (row.episode, row.frame, row.at());
    for (ci, ((key, shape), frames)) in plan.images.iter().zip(&row.batch.images).enumerate() {
        let bytes = &frames[row.i];
        if let Err(m) = check_image_structure(bytes, shape) {
            f.error(Check::Images, at.on(key), m);
            if let (Some(acc), Some(a)) = (acc.as_deref_mut(), plan.image_acc[ci]) {
                acc.fail(a, format!("episode {e} frame {frame} is not a valid image"));
            }
            continue;
        }
        let len = (span.to - span.from) as usize;
        let sampled = span
            .samples
            .get_or_insert_with(|| stats::sample_indices(len))
            .binary_search(&(frame as usize))
            .is_ok();
        if !(sampled || options.deep) {
            continue;
        }
        match decode_image(bytes, shape) {
            Ok((rgb, w, h)) => {
                if sampled {
                    if let (Some(acc), Some(a)) = (acc.as_deref_mut(), plan.image_acc[ci]) {
                        acc.add_image_rgb(a, &rgb, w, h);
                    }
                }
            }
            Err(m) => {
                f.error(Check::Images, at.on(key), format!("does not decode: {m}"));
                if sampled {
                    if let (Some(acc), Some(a)) = (acc.as_deref_mut(), plan.image_acc[ci]) {
                        acc.fail(a, format!("episode {e} frame {frame} does not decode"));
                    }
                }
            }
        }
    }
}

/// Rows of a data file that fall in no episode of the table, once per file.
fn report_orphans(at: &FilePosition, f: &mut Findings) {
    if let Some((row, pos, n)) = at.orphans {
        f.error(
            Check::Ids,
            At::feature("index"),
            format!(
                "{}: {n} row(s), the first at file row {row} (dataset row {pos}), belong to no episode of the episodes table",
                at.path.display()
            ),
        );
    }
}

/// Every episode's rows were found, as many as its table row says.
fn check_rows_per_episode(spans: &[Span], f: &mut Findings) {
    for s in spans.iter() {
        let len = s.to - s.from;
        if s.seen != len {
            f.error(
                Check::Episodes,
                At::episode(s.episode).on("length"),
                format!(
                    "{} of the episode's {len} rows were found in its data file",
                    s.seen
                ),
            );
        }
    }
}

/// All data files' rows against info.json's total_frames.
fn check_total_rows(total_rows: u64, info: &Info, f: &mut Findings) {
    if total_rows != info.total_frames {
        f.error(
            Check::Totals,
            At::DATASET,
            format!(
                "the data files hold {total_rows} rows, info.json total_frames is {}",
                info.total_frames
            ),
        );
    }
}

/// A data file's columns against info.json's features; false when its rows cannot be read.
fn check_frame_schema(path: &Path, schema: &SchemaRef, info: &Info, f: &mut Findings) -> bool {
    let mut ok = true;
    for (key, feat) in info.features.iter() {
        if feat.dtype == "video" {
            continue;
        }
        match schema.field_with_name(key) {
            Err(_) => {
                f.error(
                    Check::Schema,
                    At::feature(key),
                    format!("{}: column {key:?} of info.json is missing", path.display()),
                );
                ok = false;
            }
            Ok(field) => {
                if let Err(m) = frame_type_ok(feat, field.data_type()) {
                    f.error(
                        Check::Schema,
                        At::feature(key),
                        format!("{}: {m}", path.display()),
                    );
                    ok = false;
                }
            }
        }
    }
    ok
}

/// The columns of one batch, decoded.
struct FrameBatch {
    ts: Vec<f32>,
    ints: Vec<Vec<i64>>,
    vectors: Vec<(usize, Vec<f32>)>,
    images: Vec<Vec<Bytes>>,
}

/// Decodes the columns the scan reads; an error when one does not hold what the plan says.
fn decode_frame_batch(path: &Path, b: &RecordBatch, plan: &FramePlan) -> crate::Result<FrameBatch> {
    let col = |n: &str| reader::column(path, b, n);
    let mut ints = Vec::new();
    for (k, _) in &plan.int_acc {
        ints.push(reader::ints(path, k, col(k)?.as_ref())?);
    }
    let mut vectors = Vec::new();
    for (k, dim) in &plan.vectors {
        let (d, v) = reader::vectors(path, k, col(k)?.as_ref())?;
        if d != *dim && b.num_rows() > 0 {
            return Err(crate::Error::format(
                path,
                format!("column {k:?} has {d} values per row, info.json says {dim}"),
            ));
        }
        vectors.push((*dim, v));
    }
    let mut images = Vec::new();
    for (k, _) in &plan.images {
        images.push(reader::images(path, k, col(k)?.as_ref())?);
    }
    Ok(FrameBatch {
        ts: reader::floats(path, "timestamp", col("timestamp")?.as_ref())?,
        ints,
        vectors,
        images,
    })
}
