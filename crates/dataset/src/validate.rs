//! `quovla validate`: checks a frame dataset (LeRobot v3.0, ours or LeRobot's) or a chunk
//! dataset and reports every problem as a [`Finding`] with a severity, the check, the
//! feature, the episode and the frame. CI refuses a dataset with any error.
//!
//! The validator never stops at the first problem and never trusts the files: it reads
//! rows itself (not through [`crate::EpisodeReader`], which stops at the first
//! inconsistency), resynchronizes at every data file, and reports per episode the first bad
//! frame of each check with a count of the others. What each check does, its tolerances and
//! the image sampling are in docs/chunk-dataset.md ("Validation").

use std::collections::{BTreeSet, HashMap};
use std::path::{Path, PathBuf};

use arrow_array::RecordBatch;
use arrow_schema::{DataType, SchemaRef};
use bytes::Bytes;
use serde::Serialize;

use crate::chunk::{self, ChunkDataset, ChunkInfo, ChunkRows, Split};
use crate::layout::{self, FeatureInfo, Info};
use crate::reader::{self, Dataset, EpisodeData, ReadOptions};
use crate::restats::{self, StatsAccumulator};
use crate::sha256::sha256_hex;
use crate::spec::{ACTION_KEY, STATE_KEY};
use crate::stats;

/// Timestamps may deviate this much (seconds) from `frame_index / fps` spacing: LeRobot's
/// own `tolerance_s` default (1e-4 s), which float32 timestamps meet for ~10^4 s episodes.
pub const TIMESTAMP_TOLERANCE_S: f64 = 1e-4;
/// For datasets not written by quovla: `min`, `max`, `mean`, `std` of stored stats may differ
/// from the exact ones by this much relative to `max(1, |exact|)` (float32 vs float64 sums,
/// LeRobot's weighted merge of per-episode moments).
pub const FOREIGN_MOMENT_TOLERANCE: f64 = 1e-6;
/// For datasets not written by quovla: stored quantiles (LeRobot's per-episode histogram
/// estimates, averaged) may differ from the exact ones by this share of the dimension's
/// range before a warning.
pub const FOREIGN_QUANTILE_TOLERANCE: f64 = 0.01;

/// How bad a finding is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Severity {
    /// The dataset is broken: `validate` exits 1.
    Error,
    /// Suspicious but usable (a degenerate dimension, a missing source).
    Warning,
    /// For the record (what was not checked, and why).
    Info,
}

impl Severity {
    /// `error`, `warning`, `info`.
    pub fn as_str(self) -> &'static str {
        match self {
            Severity::Error => "error",
            Severity::Warning => "warning",
            Severity::Info => "info",
        }
    }
}

/// What was validated.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum DatasetKind {
    /// A LeRobot v3.0 frame dataset (`meta/info.json`).
    Frame,
    /// A chunk dataset (`meta/chunk_info.json`).
    Chunk,
}

/// One problem (or note).
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct Finding {
    /// How bad.
    pub severity: Severity,
    /// Which check (`ids`, `timestamps`, `stats`, ...; see docs/chunk-dataset.md).
    pub check: String,
    /// The feature (column), if the finding is about one.
    pub feature: Option<String>,
    /// The episode index, if the finding is about one.
    pub episode: Option<u64>,
    /// The frame within the episode (`frame_index`), if the finding is about one.
    pub frame: Option<u64>,
    /// What is wrong, with the expected and the found value.
    pub message: String,
}

/// The result of [`validate`]; serializes to the `--json` output.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct Report {
    /// The dataset folder, as given.
    pub dataset: String,
    /// What it is; `None` when it is neither kind.
    pub kind: Option<DatasetKind>,
    /// Findings with severity error.
    pub errors: usize,
    /// Findings with severity warning.
    pub warnings: usize,
    /// Every finding, in the order found.
    pub findings: Vec<Finding>,
}

impl Report {
    /// True when there is no error (warnings are allowed).
    pub fn is_ok(&self) -> bool {
        self.errors == 0
    }

    /// The findings of one check.
    pub fn of_check<'a>(&'a self, check: &'a str) -> impl Iterator<Item = &'a Finding> + 'a {
        self.findings.iter().filter(move |f| f.check == check)
    }
}

/// What [`validate`] does beyond the default checks.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct ValidateOptions {
    /// Decode every image fully (default: every image's signature and header, and a full
    /// decode of LeRobot's stats sample of each episode).
    pub deep: bool,
    /// The chunk dataset's source frame dataset, instead of the path its meta records.
    pub source: Option<PathBuf>,
}

/// Which kind of dataset is at `root`, from its meta file.
pub fn detect_kind(root: &Path) -> Option<DatasetKind> {
    if layout::join(root, chunk::CHUNK_INFO_PATH).is_file() {
        Some(DatasetKind::Chunk)
    } else if layout::join(root, layout::INFO_PATH).is_file() {
        Some(DatasetKind::Frame)
    } else {
        None
    }
}

/// Validates the frame or chunk dataset at `root`. Problems are findings, never errors.
pub fn validate(root: &Path, options: &ValidateOptions) -> Report {
    let mut f = Findings::default();
    let kind = detect_kind(root);
    match kind {
        Some(DatasetKind::Frame) => validate_frame(root, options, &mut f),
        Some(DatasetKind::Chunk) => validate_chunk(root, options, &mut f),
        None => f.add(
            Severity::Error,
            "layout",
            None,
            None,
            None,
            format!(
                "{}: neither a frame dataset ({}) nor a chunk dataset ({})",
                root.display(),
                layout::INFO_PATH,
                chunk::CHUNK_INFO_PATH
            ),
        ),
    }
    let findings = f.finish();
    Report {
        dataset: root.display().to_string(),
        kind,
        errors: findings
            .iter()
            .filter(|x| x.severity == Severity::Error)
            .count(),
        warnings: findings
            .iter()
            .filter(|x| x.severity == Severity::Warning)
            .count(),
        findings,
    }
}

/// (severity, check, feature, episode): findings about frames fold on it.
type FoldKey = (Severity, String, Option<String>, u64);

/// Decides whether a numeric difference `(stored, expected)` of a stat (name, dimension) is
/// acceptable.
type Tolerance<'a> = &'a dyn Fn(&str, usize, (f64, f64)) -> bool;

/// Collects findings; findings about a frame are folded per (severity, check, feature,
/// episode): the first frame is kept and the others counted.
#[derive(Default)]
struct Findings {
    list: Vec<Finding>,
    folded: HashMap<FoldKey, (usize, u64)>,
}

impl Findings {
    fn add(
        &mut self,
        severity: Severity,
        check: &str,
        feature: Option<&str>,
        episode: Option<u64>,
        frame: Option<u64>,
        message: String,
    ) {
        if let (Some(e), Some(_)) = (episode, frame) {
            let key = (severity, check.to_string(), feature.map(str::to_owned), e);
            if let Some((_, more)) = self.folded.get_mut(&key) {
                *more += 1;
                return;
            }
            self.folded.insert(key, (self.list.len(), 0));
        }
        self.list.push(Finding {
            severity,
            check: check.into(),
            feature: feature.map(str::to_owned),
            episode,
            frame,
            message,
        });
    }

    fn error(
        &mut self,
        check: &str,
        feature: Option<&str>,
        ep: Option<u64>,
        frame: Option<u64>,
        m: String,
    ) {
        self.add(Severity::Error, check, feature, ep, frame, m);
    }

    fn warn(
        &mut self,
        check: &str,
        feature: Option<&str>,
        ep: Option<u64>,
        frame: Option<u64>,
        m: String,
    ) {
        self.add(Severity::Warning, check, feature, ep, frame, m);
    }

    fn info(&mut self, check: &str, feature: Option<&str>, m: String) {
        self.add(Severity::Info, check, feature, None, None, m);
    }

    fn finish(mut self) -> Vec<Finding> {
        for (idx, more) in self.folded.values() {
            if *more > 0 {
                let f = &mut self.list[*idx];
                f.message.push_str(&format!(
                    " (and {more} more frame{} of this episode)",
                    if *more == 1 { "" } else { "s" }
                ));
            }
        }
        self.list
    }
}

// ---------------------------------------------------------------------------------------
// Shared row checks.

/// Checks one timestamp against the previous one of the same episode.
fn check_timestamp(
    f: &mut Findings,
    fps: u32,
    episode: u64,
    frame: u64,
    ts: f32,
    prev: Option<f32>,
) {
    if !ts.is_finite() {
        f.error(
            "non_finite",
            Some("timestamp"),
            Some(episode),
            Some(frame),
            format!("timestamp is {ts}"),
        );
        return;
    }
    let step = 1.0 / f64::from(fps.max(1));
    match prev {
        None if frame == 0 && f64::from(ts).abs() > TIMESTAMP_TOLERANCE_S => {
            f.error(
                "timestamps",
                Some("timestamp"),
                Some(episode),
                Some(frame),
                format!("first timestamp is {ts}, expected 0 (timestamps restart at 0 in every episode)"),
            );
        }
        None => {}
        Some(p) if p.is_finite() => {
            let dt = f64::from(ts) - f64::from(p);
            if dt <= 0.0 {
                f.error(
                    "timestamps",
                    Some("timestamp"),
                    Some(episode),
                    Some(frame),
                    format!("timestamp {ts} is not after the previous frame's {p}"),
                );
            } else if (dt - step).abs() > TIMESTAMP_TOLERANCE_S {
                f.error(
                    "timestamps",
                    Some("timestamp"),
                    Some(episode),
                    Some(frame),
                    format!(
                        "timestamp {ts} is {dt:.6} s after the previous frame's {p}, expected 1/fps = {step:.6} s (± {TIMESTAMP_TOLERANCE_S} s)"
                    ),
                );
            }
        }
        Some(_) => {}
    }
}

/// Index of the first non-finite value of a row, if any.
fn first_non_finite(row: &[f32]) -> Option<usize> {
    row.iter().position(|v| !v.is_finite())
}

/// Cheap structural check of one encoded frame: signature, PNG header size against the
/// feature's shape, and the end marker (a truncated file lacks it).
fn check_image_structure(bytes: &[u8], shape: &[u64]) -> Result<(), String> {
    if bytes.starts_with(b"\x89PNG\r\n\x1a\n") {
        let (w, h) = stats::png_size(bytes).ok_or("PNG without a valid IHDR header")?;
        if let [sh, sw, ..] = shape {
            if u64::from(w) != *sw || u64::from(h) != *sh {
                return Err(format!(
                    "PNG is {w}×{h}, the feature says {sw}×{sh} (width×height)"
                ));
            }
        }
        if !bytes.ends_with(&[0, 0, 0, 0, b'I', b'E', b'N', b'D', 0xAE, 0x42, 0x60, 0x82]) {
            return Err("PNG does not end with an IEND chunk (truncated?)".into());
        }
        Ok(())
    } else if bytes.starts_with(&[0xFF, 0xD8, 0xFF]) {
        if !bytes.ends_with(&[0xFF, 0xD9]) {
            return Err("JPEG does not end with an EOI marker (truncated?)".into());
        }
        Ok(())
    } else if bytes.is_empty() {
        Err("empty image".into())
    } else {
        Err("neither PNG nor JPEG (bad signature)".into())
    }
}

/// Full decode of one frame, checking its size against the feature's shape.
fn decode_image(bytes: &[u8], shape: &[u64]) -> Result<(Vec<u8>, usize, usize), String> {
    let (rgb, w, h) = stats::decode_rgb(bytes)?;
    if let [sh, sw, ..] = shape {
        if w as u64 != *sw || h as u64 != *sh {
            return Err(format!(
                "image decodes to {w}×{h}, the feature says {sw}×{sh}"
            ));
        }
    }
    Ok((rgb, w, h))
}

/// Whether two Arrow types have the same structure, ignoring nullability and the names
/// of list children (`item` / `element`).
fn same_type(a: &DataType, b: &DataType) -> bool {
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
fn frame_type_ok(f: &FeatureInfo, t: &DataType) -> Result<(), String> {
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

// ---------------------------------------------------------------------------------------
// info.json as JSON, before the typed parse.

fn check_info_json(v: &serde_json::Value, f: &mut Findings) {
    let Some(o) = v.as_object() else {
        f.error(
            "info",
            None,
            None,
            None,
            "info.json is not a JSON object".into(),
        );
        return;
    };
    let mut need = |key: &str, ok: &dyn Fn(&serde_json::Value) -> bool, what: &str| match o.get(key)
    {
        None => f.error(
            "info",
            None,
            None,
            None,
            format!("info.json has no {key:?}"),
        ),
        Some(x) if !ok(x) => f.error(
            "info",
            None,
            None,
            None,
            format!("info.json {key:?} is {x}, expected {what}"),
        ),
        Some(_) => {}
    };
    let uint = |x: &serde_json::Value| x.as_u64().is_some();
    need(
        "codebase_version",
        &|x| x.as_str().is_some_and(|s| s.starts_with("v3.")),
        "a \"v3.x\" string",
    );
    need(
        "fps",
        &|x| x.as_u64().is_some_and(|n| n >= 1),
        "an integer ≥ 1",
    );
    need("total_episodes", &uint, "an integer ≥ 0");
    need("total_frames", &uint, "an integer ≥ 0");
    need("total_tasks", &uint, "an integer ≥ 0");
    need("data_path", &|x| x.is_string(), "a string");
    need("features", &|x| x.is_object(), "an object");
    let opt = |key: &str, ok: &dyn Fn(&serde_json::Value) -> bool, what: &str, f: &mut Findings| {
        if let Some(x) = o.get(key) {
            if !ok(x) {
                f.error(
                    "info",
                    None,
                    None,
                    None,
                    format!("info.json {key:?} is {x}, expected {what}"),
                );
            }
        }
    };
    opt(
        "chunks_size",
        &|x| x.as_u64().is_some_and(|n| n >= 1),
        "an integer ≥ 1",
        f,
    );
    opt(
        "robot_type",
        &|x| x.is_null() || x.is_string(),
        "a string or null",
        f,
    );
    opt(
        "video_path",
        &|x| x.is_null() || x.is_string(),
        "a string or null",
        f,
    );
    opt(
        "splits",
        &|x| {
            x.as_object()
                .is_some_and(|m| m.values().all(|s| s.is_string()))
        },
        "an object of strings",
        f,
    );
    opt(
        "data_files_size_in_mb",
        &|x| x.as_f64().is_some_and(|n| n > 0.0),
        "a positive number",
        f,
    );
    if let Some(serde_json::Value::Object(features)) = o.get("features") {
        for (key, feat) in features {
            let bad = |m: String, f: &mut Findings| f.error("info", Some(key), None, None, m);
            let Some(fo) = feat.as_object() else {
                bad(format!("feature {key:?} is not an object"), f);
                continue;
            };
            if !fo.get("dtype").is_some_and(|d| d.is_string()) {
                bad(format!("feature {key:?} has no string \"dtype\""), f);
            }
            match fo.get("shape").and_then(|s| s.as_array()) {
                Some(s) if !s.is_empty() && s.iter().all(|d| d.as_u64().is_some()) => {}
                _ => bad(
                    format!("feature {key:?}: \"shape\" must be a non-empty list of integers"),
                    f,
                ),
            }
            if let Some(n) = fo.get("names") {
                if !(n.is_null() || n.is_array() || n.is_object()) {
                    bad(
                        format!("feature {key:?}: \"names\" must be null, a list or an object"),
                        f,
                    );
                }
            }
        }
    }
}

/// Feature-level checks of a parsed `info.json`.
fn check_features(info: &Info, f: &mut Findings) {
    for (key, dtype) in [
        ("timestamp", "float32"),
        ("frame_index", "int64"),
        ("episode_index", "int64"),
        ("index", "int64"),
        ("task_index", "int64"),
    ] {
        match info.features.get(key) {
            None => f.error(
                "info",
                Some(key),
                None,
                None,
                format!("info.json features lack {key:?} (LeRobot's default features)"),
            ),
            Some(x) if x.dtype != dtype && !(key == "timestamp" && x.dtype == "float64") => f
                .error(
                    "info",
                    Some(key),
                    None,
                    None,
                    format!("{key} has dtype {:?}, expected {dtype:?}", x.dtype),
                ),
            Some(_) => {}
        }
    }
    for (key, feat) in info.features.iter() {
        if key.contains('/') {
            f.error(
                "info",
                Some(key),
                None,
                None,
                format!("feature key {key:?} contains '/' (LeRobot refuses it)"),
            );
        }
        match feat.dtype.as_str() {
            "float32" | "float64"
                if feat.shape.len() == 1 && !layout::DEFAULT_FEATURE_KEYS.contains(&key) =>
            {
                if let Some(names) = feat.name_list() {
                    if names.len() as u64 != feat.shape[0] {
                        f.warn(
                            "info",
                            Some(key),
                            None,
                            None,
                            format!("{} names for {} dimensions", names.len(), feat.shape[0]),
                        );
                    }
                }
            }
            "image" if feat.shape.len() != 3 => {
                f.error(
                    "info",
                    Some(key),
                    None,
                    None,
                    format!(
                        "image shape {:?} is not [height, width, channels]",
                        feat.shape
                    ),
                );
            }
            "video" => f.info(
                "images",
                Some(key),
                "video feature: its frames are not checked (videos are not decoded)".into(),
            ),
            _ => {}
        }
    }
    if let Some(s) = info.splits.get("train") {
        let want = format!("0:{}", info.total_episodes);
        if *s != want {
            f.warn(
                "info",
                None,
                None,
                None,
                format!("splits.train is {s:?}, expected {want:?}"),
            );
        }
    }
}

// ---------------------------------------------------------------------------------------
// Frame datasets.

/// One episode of the episodes table as the row scan sees it.
struct Span {
    episode: u64,
    from: u64,
    to: u64,
    task: Option<i64>,
    file: (u64, u64),
    seen: u64,
    samples: Option<Vec<usize>>,
    file_reported: bool,
}

/// Columns the row scan reads, by role.
struct FramePlan {
    vectors: Vec<(String, usize)>,
    images: Vec<(String, Vec<u64>)>,
    timestamp: usize,
    vector_acc: Vec<Option<usize>>,
    image_acc: Vec<Option<usize>>,
    int_acc: Vec<(String, Option<usize>)>,
}

fn validate_frame(root: &Path, options: &ValidateOptions, f: &mut Findings) {
    let info_path = layout::join(root, layout::INFO_PATH);
    match std::fs::read(&info_path).map(|b| serde_json::from_slice::<serde_json::Value>(&b)) {
        Ok(Ok(v)) => check_info_json(&v, f),
        Ok(Err(e)) => {
            f.error(
                "info",
                None,
                None,
                None,
                format!("{}: invalid JSON: {e}", info_path.display()),
            );
            return;
        }
        Err(e) => {
            f.error(
                "layout",
                None,
                None,
                None,
                format!("{}: {e}", info_path.display()),
            );
            return;
        }
    }
    let ds = match Dataset::open(root) {
        Ok(ds) => ds,
        Err(e) => {
            f.error(
                "layout",
                None,
                None,
                None,
                format!("cannot open the dataset: {e}"),
            );
            return;
        }
    };
    let info = ds.info().clone();
    check_features(&info, f);
    let ours = ds.episodes().iter().any(|e| e.metadata.is_some());
    let mut spans = check_episode_table(&ds, f);
    let mut acc = match StatsAccumulator::for_info(&info) {
        Ok(a) => Some(a),
        Err(e) => {
            f.info("stats", None, format!("stats not recomputed: {e}"));
            None
        }
    };
    let plan = frame_plan(&info, acc.as_ref());
    scan_frame_rows(&ds, &plan, &mut spans, acc.as_mut(), options, f);
    if let Some(mut acc) = acc {
        acc.start_pass2();
        stats_pass2(&ds, &plan, &mut acc);
        compare_stats(&ds, acc.finish(), ours, f);
    }
}

fn frame_plan(info: &Info, acc: Option<&StatsAccumulator>) -> FramePlan {
    let pos = |k: &str| acc.and_then(|a| a.position(k));
    let mut plan = FramePlan {
        vectors: vec![],
        images: vec![],
        timestamp: 0,
        vector_acc: vec![],
        image_acc: vec![],
        int_acc: vec![],
    };
    for (key, feat) in info.features.iter() {
        if layout::DEFAULT_FEATURE_KEYS.contains(&key) {
            continue;
        }
        match feat.dtype.as_str() {
            "float32" | "float64" if feat.shape.len() == 1 => {
                plan.vectors.push((key.to_string(), feat.shape[0] as usize));
                plan.vector_acc.push(pos(key));
            }
            "image" => {
                plan.images.push((key.to_string(), feat.shape.clone()));
                plan.image_acc.push(pos(key));
            }
            _ => {}
        }
    }
    plan.timestamp = pos("timestamp").unwrap_or(usize::MAX);
    for k in &layout::DEFAULT_FEATURE_KEYS[1..] {
        plan.int_acc.push((k.to_string(), pos(k)));
    }
    plan
}

/// Episodes-table checks; returns the episodes in `dataset_from_index` order.
fn check_episode_table(ds: &Dataset, f: &mut Findings) -> Vec<Span> {
    let info = ds.info();
    let eps = ds.episodes();
    let tasks = ds.tasks();
    if eps.len() as u64 != info.total_episodes {
        f.error(
            "totals",
            None,
            None,
            None,
            format!(
                "info.json total_episodes is {}, the episodes table has {}",
                info.total_episodes,
                eps.len()
            ),
        );
    }
    let frames: u64 = eps.iter().map(|e| e.length).sum();
    if frames != info.total_frames {
        f.error(
            "totals",
            None,
            None,
            None,
            format!(
                "info.json total_frames is {}, the episodes' lengths add up to {frames}",
                info.total_frames
            ),
        );
    }
    if tasks.len() as u64 != info.total_tasks {
        f.error(
            "totals",
            None,
            None,
            None,
            format!(
                "info.json total_tasks is {}, meta/tasks.parquet has {}",
                info.total_tasks,
                tasks.len()
            ),
        );
    }
    let mut next_from = 0u64;
    let mut spans = Vec::with_capacity(eps.len());
    for (i, e) in eps.iter().enumerate() {
        let ep = Some(e.episode_index);
        if e.episode_index != i as u64 {
            f.error(
                "episodes",
                Some("episode_index"),
                ep,
                None,
                format!(
                    "episode indices are not contiguous: {} where {i} was expected",
                    e.episode_index
                ),
            );
        }
        if e.length == 0 {
            f.error("episodes", None, ep, None, "episode has no frames".into());
        }
        if e.dataset_from_index != next_from {
            f.error(
                "episodes",
                Some("dataset_from_index"),
                ep,
                None,
                format!(
                    "dataset_from_index is {}, expected {next_from} (the previous episode's dataset_to_index)",
                    e.dataset_from_index
                ),
            );
        }
        next_from = e.dataset_to_index;
        let task = match e.tasks.first() {
            None => {
                f.warn(
                    "tasks",
                    Some("tasks"),
                    ep,
                    None,
                    "episode has no task".into(),
                );
                None
            }
            Some(t) => match tasks.iter().position(|x| x == t) {
                Some(i) => Some(i as i64),
                None => {
                    f.error(
                        "tasks",
                        Some("tasks"),
                        ep,
                        None,
                        format!("task {t:?} is not in meta/tasks.parquet"),
                    );
                    None
                }
            },
        };
        let path = layout::join(
            ds.root(),
            &layout::format_path(&info.data_path, e.data_chunk_index, e.data_file_index),
        );
        if !path.is_file() {
            f.error(
                "layout",
                None,
                ep,
                None,
                format!("data file {} of this episode is missing", path.display()),
            );
        }
        spans.push(Span {
            episode: e.episode_index,
            from: e.dataset_from_index,
            to: e.dataset_to_index,
            task,
            file: (e.data_chunk_index, e.data_file_index),
            seen: 0,
            samples: None,
            file_reported: false,
        });
    }
    spans.sort_by_key(|s| (s.from, s.episode));
    let episodes_dir = layout::join(ds.root(), layout::EPISODES_DIR);
    let has_table = std::fs::read_dir(&episodes_dir).is_ok_and(|chunks| {
        chunks.flatten().any(|c| {
            std::fs::read_dir(c.path()).is_ok_and(|files| {
                files
                    .flatten()
                    .any(|x| x.path().extension().is_some_and(|e| e == "parquet"))
            })
        })
    });
    if !has_table {
        f.error(
            "layout",
            None,
            None,
            None,
            format!(
                "{} holds no episodes table (chunk-*/file-*.parquet)",
                episodes_dir.display()
            ),
        );
    }
    // Data files nobody points to are not read (LeRobot would not read them either).
    let referenced: BTreeSet<PathBuf> = ds.data_files().into_iter().collect();
    let data_dir = layout::join(ds.root(), layout::DATA_DIR);
    if let Ok(chunks) = std::fs::read_dir(&data_dir) {
        let mut found = Vec::new();
        for c in chunks.flatten() {
            if let Ok(files) = std::fs::read_dir(c.path()) {
                for x in files.flatten() {
                    let p = x.path();
                    if p.extension().is_some_and(|e| e == "parquet") && !referenced.contains(&p) {
                        found.push(p);
                    }
                }
            }
        }
        found.sort();
        for p in found {
            f.warn(
                "layout",
                None,
                None,
                None,
                format!(
                    "{} is not referenced by the episodes table (not read)",
                    p.display()
                ),
            );
        }
    }
    spans
}

/// `(chunk, file)` of every data file the episodes point to, in path order.
fn file_ids(ds: &Dataset) -> Vec<(u64, u64)> {
    let mut ids: Vec<(u64, u64)> = ds
        .episodes()
        .iter()
        .map(|e| (e.data_chunk_index, e.data_file_index))
        .collect();
    ids.sort_unstable();
    ids.dedup();
    ids
}

fn check_frame_schema(path: &Path, schema: &SchemaRef, info: &Info, f: &mut Findings) -> bool {
    let mut ok = true;
    for (key, feat) in info.features.iter() {
        if feat.dtype == "video" {
            continue;
        }
        match schema.field_with_name(key) {
            Err(_) => {
                f.error(
                    "schema",
                    Some(key),
                    None,
                    None,
                    format!("{}: column {key:?} of info.json is missing", path.display()),
                );
                ok = false;
            }
            Ok(field) => {
                if let Err(m) = frame_type_ok(feat, field.data_type()) {
                    f.error(
                        "schema",
                        Some(key),
                        None,
                        None,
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

fn scan_frame_rows(
    ds: &Dataset,
    plan: &FramePlan,
    spans: &mut [Span],
    mut acc: Option<&mut StatsAccumulator>,
    options: &ValidateOptions,
    f: &mut Findings,
) {
    let info = ds.info();
    let ntasks = ds.tasks().len() as i64;
    let wanted: BTreeSet<String> = plan
        .vectors
        .iter()
        .map(|v| v.0.clone())
        .chain(plan.images.iter().map(|i| i.0.clone()))
        .chain(layout::DEFAULT_FEATURE_KEYS.iter().map(|s| s.to_string()))
        .collect();
    let mut total_rows = 0u64;
    let mut cursor: usize;
    let mut prev_ts: Option<(usize, u64, f32)> = None;
    for id in file_ids(ds) {
        let path = layout::join(ds.root(), &layout::format_path(&info.data_path, id.0, id.1));
        // Resynchronize: the file's rows start where its first episode starts, whatever the
        // files before it held, so one bad file does not shift every later report.
        let expected: u64 = spans
            .iter()
            .filter(|s| s.file == id)
            .map(|s| s.to - s.from)
            .sum();
        let mut p = spans
            .iter()
            .filter(|s| s.file == id)
            .map(|s| s.from)
            .min()
            .unwrap_or(total_rows);
        cursor = spans.partition_point(|s| s.to <= p);
        let keep = |n: &str| wanted.contains(n);
        let mut r = match reader::open_parquet(&path, Some(&keep)) {
            Ok(r) => r,
            Err(e) => {
                f.error("layout", None, None, None, format!("{e}"));
                continue;
            }
        };
        use arrow_array::RecordBatchReader;
        if !check_frame_schema(&path, &r.schema(), info, f) {
            continue;
        }
        let mut rows_in_file = 0u64;
        // (first row in the file, its dataset row, count) of rows outside every episode.
        let mut orphans: Option<(u64, u64, u64)> = None;
        loop {
            let batch = match reader::next_batch(&path, &mut r) {
                Ok(Some(b)) => b,
                Ok(None) => break,
                Err(e) => {
                    f.error("layout", None, None, None, format!("{e}"));
                    break;
                }
            };
            let fb = match decode_frame_batch(&path, &batch, plan) {
                Ok(fb) => fb,
                Err(e) => {
                    f.error("schema", None, None, None, format!("{e}"));
                    break;
                }
            };
            let n = batch.num_rows();
            if let Some(acc) = acc.as_deref_mut() {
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
            for row in 0..n {
                let pos = p;
                p += 1;
                rows_in_file += 1;
                while cursor < spans.len() && spans[cursor].to <= pos {
                    cursor += 1;
                }
                let Some(span) = spans.get_mut(cursor).filter(|s| s.from <= pos) else {
                    // Reported once per file below, not once per row.
                    orphans.get_or_insert((rows_in_file - 1, pos, 0)).2 += 1;
                    continue;
                };
                span.seen += 1;
                let e = span.episode;
                let frame = pos - span.from;
                let at = (Some(e), Some(frame));
                if span.file != id && !span.file_reported {
                    span.file_reported = true;
                    f.error(
                        "episodes",
                        None,
                        Some(e),
                        None,
                        format!(
                            "rows of this episode are in {}, the episodes table says chunk {} file {}",
                            path.display(),
                            span.file.0,
                            span.file.1
                        ),
                    );
                }
                let [fi, ei, ix, ti] = [0, 1, 2, 3].map(|k| fb.ints[k][row]);
                if ei != e as i64 {
                    f.error("ids", Some("episode_index"), at.0, at.1, format!("episode_index is {ei}, the episodes table puts this row in episode {e}"));
                }
                if fi != frame as i64 {
                    f.error(
                        "ids",
                        Some("frame_index"),
                        at.0,
                        at.1,
                        format!("frame_index is {fi}, expected {frame}"),
                    );
                }
                if ix != pos as i64 {
                    f.error("ids", Some("index"), at.0, at.1, format!("index is {ix}, expected {pos} (global and contiguous: dataset_from_index + frame)"));
                }
                if !(0..ntasks).contains(&ti) {
                    f.error(
                        "ids",
                        Some("task_index"),
                        at.0,
                        at.1,
                        format!("task_index {ti} is not in the task table (0..{ntasks})"),
                    );
                } else if span.task.is_some_and(|t| t != ti) {
                    f.error(
                        "ids",
                        Some("task_index"),
                        at.0,
                        at.1,
                        format!(
                            "task_index is {ti}, the episode's task is task_index {}",
                            span.task.unwrap_or(-1)
                        ),
                    );
                }
                let prev = match prev_ts {
                    Some((c, fr, t)) if c == cursor && fr + 1 == frame => Some(t),
                    _ => None,
                };
                check_timestamp(f, info.fps, e, frame, fb.ts[row], prev);
                prev_ts = Some((cursor, frame, fb.ts[row]));
                for ((key, _), (dim, values)) in plan.vectors.iter().zip(&fb.vectors) {
                    let r = &values[row * dim..(row + 1) * dim];
                    if let Some(d) = first_non_finite(r) {
                        f.error(
                            "non_finite",
                            Some(key),
                            at.0,
                            at.1,
                            format!("dimension {d} is {}", r[d]),
                        );
                    }
                }
                for (ci, ((key, shape), frames)) in plan.images.iter().zip(&fb.images).enumerate() {
                    let bytes = &frames[row];
                    if let Err(m) = check_image_structure(bytes, shape) {
                        f.error("images", Some(key), at.0, at.1, m);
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
                                if let (Some(acc), Some(a)) =
                                    (acc.as_deref_mut(), plan.image_acc[ci])
                                {
                                    acc.add_image_rgb(a, &rgb, w, h);
                                }
                            }
                        }
                        Err(m) => {
                            f.error(
                                "images",
                                Some(key),
                                at.0,
                                at.1,
                                format!("does not decode: {m}"),
                            );
                            if sampled {
                                if let (Some(acc), Some(a)) =
                                    (acc.as_deref_mut(), plan.image_acc[ci])
                                {
                                    acc.fail(
                                        a,
                                        format!("episode {e} frame {frame} does not decode"),
                                    );
                                }
                            }
                        }
                    }
                }
            }
        }
        if let Some((row, pos, n)) = orphans {
            f.error(
                "ids",
                Some("index"),
                None,
                None,
                format!(
                    "{}: {n} row(s), the first at file row {row} (dataset row {pos}), belong to no episode of the episodes table",
                    path.display()
                ),
            );
        }
        total_rows += rows_in_file;
        if rows_in_file != expected {
            f.error(
                "episodes",
                None,
                None,
                None,
                format!(
                    "{} has {rows_in_file} rows, the episodes table puts {expected} there",
                    path.display()
                ),
            );
        }
    }
    for s in spans.iter() {
        let len = s.to - s.from;
        if s.seen != len {
            f.error(
                "episodes",
                Some("length"),
                Some(s.episode),
                None,
                format!(
                    "{} of the episode's {len} rows were found in its data file",
                    s.seen
                ),
            );
        }
    }
    if total_rows != info.total_frames {
        f.error(
            "totals",
            None,
            None,
            None,
            format!(
                "the data files hold {total_rows} rows, info.json total_frames is {}",
                info.total_frames
            ),
        );
    }
}

fn stats_pass2(ds: &Dataset, plan: &FramePlan, acc: &mut StatsAccumulator) {
    let info = ds.info();
    let mut cols: Vec<(String, usize)> = plan
        .vectors
        .iter()
        .zip(&plan.vector_acc)
        .filter_map(|((k, _), a)| a.filter(|a| acc.wants_pass2(*a)).map(|a| (k.clone(), a)))
        .collect();
    let ts = acc.wants_pass2(plan.timestamp);
    if ts {
        cols.push(("timestamp".into(), plan.timestamp));
    }
    if cols.is_empty() {
        return;
    }
    let names: BTreeSet<String> = cols.iter().map(|c| c.0.clone()).collect();
    for id in file_ids(ds) {
        let path = layout::join(ds.root(), &layout::format_path(&info.data_path, id.0, id.1));
        let keep = |n: &str| names.contains(n);
        let Ok(mut r) = reader::open_parquet(&path, Some(&keep)) else {
            continue;
        };
        while let Ok(Some(b)) = reader::next_batch(&path, &mut r) {
            for (k, a) in &cols {
                let Ok(c) = reader::column(&path, &b, k) else {
                    continue;
                };
                let v = if k == "timestamp" {
                    reader::floats(&path, k, c.as_ref()).ok()
                } else {
                    reader::vectors(&path, k, c.as_ref()).ok().map(|x| x.1)
                };
                if let Some(v) = v {
                    acc.add_floats_pass2(*a, &v);
                }
            }
        }
    }
}

/// Compares `meta/stats.json` (and `meta/norm_stats.json`) with the recomputed stats.
fn compare_stats(ds: &Dataset, computed: restats::DatasetStats, ours: bool, f: &mut Findings) {
    for (key, why) in &computed.failed {
        f.info(
            "stats",
            Some(key),
            format!("stats of {key} were not compared: {why}"),
        );
    }
    for key in [STATE_KEY, ACTION_KEY] {
        if let Some(s) = computed.get(key) {
            for d in restats::degenerate_dims(s) {
                let names = ds.info().features.get(key).and_then(|x| x.name_list());
                let name = names
                    .and_then(|n| n.get(d).cloned())
                    .map(|n| format!(" ({n})"))
                    .unwrap_or_default();
                f.warn(
                    "degenerate",
                    Some(key),
                    None,
                    None,
                    format!(
                        "dimension {d}{name} has q99 − q01 = {} < 1e-6: quantile normalization maps it to 0",
                        s.quantiles[4][d] - s.quantiles[0][d]
                    ),
                );
            }
        }
    }
    let Some(stored) = ds.stats() else {
        f.warn(
            "stats",
            None,
            None,
            None,
            "no meta/stats.json (`quovla stats` writes it)".into(),
        );
        return;
    };
    let Some(stored) = stored.as_object() else {
        f.error(
            "stats",
            None,
            None,
            None,
            "meta/stats.json is not an object".into(),
        );
        return;
    };
    let origin = if ours {
        ""
    } else {
        " (dataset not written by quovla)"
    };
    for (key, image, s) in &computed.features {
        let Some(entry) = stored.get(key) else {
            let sev = if ours {
                Severity::Error
            } else {
                Severity::Warning
            };
            f.add(
                sev,
                "stats",
                Some(key),
                None,
                None,
                format!("meta/stats.json has no entry for {key}{origin}"),
            );
            continue;
        };
        let want = s.to_json(*image);
        if ours {
            if let Some(m) = first_difference(entry, &want, |_, _, _| false) {
                f.error(
                    "stats",
                    Some(key),
                    None,
                    None,
                    format!("meta/stats.json differs from the recomputed stats: {m}"),
                );
            }
            continue;
        }
        // Foreign: moments and counts within a tight tolerance, quantiles within 1 % of
        // the range (LeRobot estimates them), images only as warnings (LeRobot's image
        // std wraps around in uint8).
        let range = |d: usize| {
            (s.max.get(d).copied().unwrap_or(0.0) - s.min.get(d).copied().unwrap_or(0.0)).abs()
        };
        let moments = first_difference(entry, &want, |stat, _, (a, b)| {
            stat.starts_with('q') || (a - b).abs() <= FOREIGN_MOMENT_TOLERANCE * b.abs().max(1.0)
        });
        let quantiles = first_difference(entry, &want, |stat, d, (a, b)| {
            !stat.starts_with('q')
                || (a - b).abs() <= FOREIGN_QUANTILE_TOLERANCE * range(d).max(1e-12)
        });
        if let Some(m) = moments {
            let sev = if *image {
                Severity::Warning
            } else {
                Severity::Error
            };
            f.add(sev, "stats", Some(key), None, None, format!("meta/stats.json differs from the recomputed stats beyond {FOREIGN_MOMENT_TOLERANCE:e} (relative){origin}: {m}"));
        }
        if let Some(m) = quantiles {
            f.warn("stats", Some(key), None, None, format!("stored quantiles differ from the exact ones by more than {}% of the range{origin}: {m}; `quovla stats` recomputes them exactly", FOREIGN_QUANTILE_TOLERANCE * 100.0));
        }
    }
    for key in stored.keys() {
        if computed.get(key).is_none() && !computed.failed.iter().any(|(k, _)| k == key) {
            let feat = ds.info().features.get(key);
            if feat.is_none() {
                f.warn(
                    "stats",
                    Some(key),
                    None,
                    None,
                    format!("meta/stats.json has an entry for {key:?}, which is not a feature"),
                );
            }
        }
    }
    let norm_path = layout::join(ds.root(), restats::NORM_STATS_PATH);
    match std::fs::read(&norm_path) {
        Err(_) => f.info(
            "norm_stats",
            None,
            format!("no {} (`quovla stats` writes it)", restats::NORM_STATS_PATH),
        ),
        Ok(bytes) => match computed.norm_stats() {
            Some(want)
                if computed
                    .failed
                    .iter()
                    .all(|(k, _)| k != STATE_KEY && k != ACTION_KEY) =>
            {
                let want_bytes = restats::norm_stats_json(&want);
                if bytes != want_bytes {
                    let got: Result<serde_json::Value, _> = serde_json::from_slice(&bytes);
                    let m = match got {
                        Err(e) => format!("invalid JSON: {e}"),
                        Ok(v) => {
                            let w = serde_json::to_value(&want).unwrap_or_default();
                            first_difference(&v, &w, |_, _, _| false)
                                .unwrap_or_else(|| "same numbers, different bytes".into())
                        }
                    };
                    f.error(
                        "norm_stats",
                        None,
                        None,
                        None,
                        format!(
                            "{} differs from the recomputed stats: {m}",
                            restats::NORM_STATS_PATH
                        ),
                    );
                }
            }
            _ => {}
        },
    }
}

/// The first difference between a stored JSON value and the expected one, as
/// `path: stored vs expected`; `tolerate(stat, dim, (stored, expected))` forgives a
/// numeric difference.
fn first_difference(
    got: &serde_json::Value,
    want: &serde_json::Value,
    tolerate: impl Fn(&str, usize, (f64, f64)) -> bool,
) -> Option<String> {
    fn walk(
        path: &str,
        stat: &str,
        dim: usize,
        got: &serde_json::Value,
        want: &serde_json::Value,
        tolerate: Tolerance<'_>,
    ) -> Option<String> {
        use serde_json::Value::*;
        match (got, want) {
            (Object(g), Object(w)) => {
                for (k, wv) in w {
                    let p = if path.is_empty() {
                        k.clone()
                    } else {
                        format!("{path}.{k}")
                    };
                    let s = if stat.is_empty() { k.as_str() } else { stat };
                    match g.get(k) {
                        None => return Some(format!("{p} is missing")),
                        Some(gv) => {
                            if let Some(m) = walk(&p, s, dim, gv, wv, tolerate) {
                                return Some(m);
                            }
                        }
                    }
                }
                None
            }
            (Array(g), Array(w)) => {
                if g.len() != w.len() {
                    return Some(format!(
                        "{path} has {} values, expected {}",
                        g.len(),
                        w.len()
                    ));
                }
                for (i, (gv, wv)) in g.iter().zip(w).enumerate() {
                    let d = if matches!(gv, Array(_)) {
                        i
                    } else {
                        i.max(dim)
                    };
                    if let Some(m) = walk(&format!("{path}[{i}]"), stat, d, gv, wv, tolerate) {
                        return Some(m);
                    }
                }
                None
            }
            (Number(g), Number(w)) => {
                let (a, b) = (
                    g.as_f64().unwrap_or(f64::NAN),
                    w.as_f64().unwrap_or(f64::NAN),
                );
                if a == b || tolerate(stat, dim, (a, b)) {
                    None
                } else {
                    Some(format!("{path} is {g}, recomputed {w}"))
                }
            }
            (g, w) if g == w => None,
            (g, w) => Some(format!("{path} is {g}, recomputed {w}")),
        }
    }
    walk("", "", 0, got, want, &tolerate)
}

// ---------------------------------------------------------------------------------------
// Chunk datasets.

/// All rows of one episode of a chunk split.
struct Group {
    episode: u64,
    rows: ChunkRows,
}

/// Groups a split's row batches into episodes (consecutive equal `episode_index`).
struct GroupReader {
    inner: chunk::ChunkRowReader,
    pending: Option<ChunkRows>,
    buffered: Option<ChunkRows>,
    horizon: usize,
    max_dim: usize,
    failed: bool,
}

fn slice_rows(src: &ChunkRows, r: std::ops::Range<usize>, h: usize, d: usize) -> ChunkRows {
    ChunkRows {
        file: src.file.clone(),
        first_row: src.first_row + r.start as u64,
        episode_index: src.episode_index[r.clone()].to_vec(),
        frame_index: src.frame_index[r.clone()].to_vec(),
        index: src.index[r.clone()].to_vec(),
        task_index: src.task_index[r.clone()].to_vec(),
        timestamp: src.timestamp[r.clone()].to_vec(),
        prompt: src.prompt[r.clone()].to_vec(),
        state: src.state[r.start * d..r.end * d].to_vec(),
        actions: src.actions[r.start * h * d..r.end * h * d].to_vec(),
        action_is_pad: src.action_is_pad[r.start * h..r.end * h].to_vec(),
        images: src.images.iter().map(|c| c[r.clone()].to_vec()).collect(),
    }
}

fn append_rows(dst: &mut ChunkRows, src: ChunkRows) {
    dst.episode_index.extend(src.episode_index);
    dst.frame_index.extend(src.frame_index);
    dst.index.extend(src.index);
    dst.task_index.extend(src.task_index);
    dst.timestamp.extend(src.timestamp);
    dst.prompt.extend(src.prompt);
    dst.state.extend(src.state);
    dst.actions.extend(src.actions);
    dst.action_is_pad.extend(src.action_is_pad);
    for (d, s) in dst.images.iter_mut().zip(src.images) {
        d.extend(s);
    }
}

impl GroupReader {
    fn next_group(&mut self) -> Option<crate::Result<Group>> {
        if self.failed {
            return None;
        }
        loop {
            let batch = match self.buffered.take() {
                Some(b) => b,
                None => match self.inner.next() {
                    Some(Ok(b)) => b,
                    Some(Err(e)) => {
                        self.failed = true;
                        return Some(Err(e));
                    }
                    None => {
                        return self.pending.take().map(|rows| {
                            Ok(Group {
                                episode: rows.episode_index.first().copied().unwrap_or(0) as u64,
                                rows,
                            })
                        })
                    }
                },
            };
            if batch.is_empty() {
                continue;
            }
            let e = batch.episode_index[0];
            let same = self
                .pending
                .as_ref()
                .is_none_or(|p| p.episode_index.first() == Some(&e) && p.file == batch.file);
            if !same {
                self.buffered = Some(batch);
                let rows = self.pending.take()?;
                return Some(Ok(Group {
                    episode: rows.episode_index[0] as u64,
                    rows,
                }));
            }
            let n = batch.len();
            let end = batch
                .episode_index
                .iter()
                .position(|&x| x != e)
                .unwrap_or(n);
            let (head, tail) = if end == n {
                (batch, None)
            } else {
                let h = slice_rows(&batch, 0..end, self.horizon, self.max_dim);
                let t = slice_rows(&batch, end..n, self.horizon, self.max_dim);
                (h, Some(t))
            };
            match self.pending.as_mut() {
                Some(p) => append_rows(p, head),
                None => self.pending = Some(head),
            }
            if let Some(t) = tail {
                self.buffered = Some(t);
                let rows = self.pending.take()?;
                return Some(Ok(Group {
                    episode: rows.episode_index[0] as u64,
                    rows,
                }));
            }
        }
    }
}

/// Reads source episodes by index, mostly sequentially.
struct SourceCursor<'a> {
    ds: &'a Dataset,
    iter: Option<crate::EpisodeReader>,
    restarted: bool,
}

impl SourceCursor<'_> {
    fn get(&mut self, e: u64) -> Option<crate::Result<EpisodeData>> {
        self.restarted = false;
        loop {
            let iter = self
                .iter
                .get_or_insert_with(|| self.ds.read_episodes(ReadOptions { images: false }));
            match iter.next() {
                Some(Ok(ep)) if ep.episode_index == e => return Some(Ok(ep)),
                Some(Ok(_)) => continue,
                Some(Err(err)) => {
                    self.iter = None;
                    return Some(Err(err));
                }
                None => {
                    self.iter = None;
                    if self.restarted {
                        return None;
                    }
                    self.restarted = true;
                }
            }
        }
    }
}

fn validate_chunk(root: &Path, options: &ValidateOptions, f: &mut Findings) {
    let cds = match ChunkDataset::open(root) {
        Ok(c) => c,
        Err(e) => {
            f.error("chunk_meta", None, None, None, format!("{e}"));
            return;
        }
    };
    let info = cds.info().clone();
    if !check_chunk_meta(root, &info, f) {
        return;
    }
    // Norm stats: the recorded checksum, the dims, the degenerate dims.
    let norm_path = layout::join(root, &info.normalization.norm_stats_path);
    let norm = match std::fs::read(&norm_path) {
        Err(e) => {
            f.error(
                "norm_stats",
                None,
                None,
                None,
                format!("{}: {e}", norm_path.display()),
            );
            None
        }
        Ok(bytes) => {
            let sha = sha256_hex(&bytes);
            if sha != info.normalization.norm_stats_sha256 {
                f.error(
                    "norm_stats",
                    None,
                    None,
                    None,
                    format!(
                        "{} has sha256 {sha}, chunk_info.json records {}",
                        norm_path.display(),
                        info.normalization.norm_stats_sha256
                    ),
                );
            }
            match serde_json::from_slice(&bytes)
                .map_err(|e| e.to_string())
                .and_then(|n| chunk::normalizers(&n).map_err(|e| e.to_string()))
            {
                Ok(n) => Some(n),
                Err(e) => {
                    f.error(
                        "norm_stats",
                        None,
                        None,
                        None,
                        format!("{}: {e}", norm_path.display()),
                    );
                    None
                }
            }
        }
    };
    if let Some((sn, an)) = &norm {
        for (meta, n, col) in [
            (&info.state, sn, chunk::STATE_COLUMN),
            (&info.actions, an, chunk::ACTIONS_COLUMN),
        ] {
            if n.dims() != meta.dim {
                f.error(
                    "norm_stats",
                    Some(col),
                    None,
                    None,
                    format!(
                        "norm stats have {} dimensions, chunk_info.json says {}",
                        n.dims(),
                        meta.dim
                    ),
                );
                continue;
            }
            let deg: Vec<usize> = (0..n.dims())
                .filter(|&d| quovla_stats::is_degenerate(n.q01[d], n.q99[d]))
                .collect();
            if deg != meta.degenerate_dims {
                f.error(
                    "norm_stats",
                    Some(col),
                    None,
                    None,
                    format!(
                        "degenerate dims are {deg:?} by the norm stats, chunk_info.json lists {:?}",
                        meta.degenerate_dims
                    ),
                );
            }
            for d in deg {
                let name = meta
                    .names
                    .get(d)
                    .map(|n| format!(" ({n})"))
                    .unwrap_or_default();
                f.warn(
                    "degenerate",
                    Some(col),
                    None,
                    None,
                    format!("dimension {d}{name} has q99 − q01 < 1e-6: normalized to 0"),
                );
            }
        }
    }
    let norm = norm.filter(|(s, a)| s.dims() == info.state.dim && a.dims() == info.actions.dim);
    // The source frame dataset.
    let source_path = options
        .source
        .clone()
        .unwrap_or_else(|| PathBuf::from(&info.source.path));
    let source = if !layout::join(&source_path, layout::INFO_PATH).is_file() {
        f.warn(
            "source",
            None,
            None,
            None,
            format!(
                "source frame dataset {} not found: rows are checked against each other only, not against the source frames",
                source_path.display()
            ),
        );
        None
    } else {
        match Dataset::open(&source_path) {
            Err(e) => {
                f.warn("source", None, None, None, format!("source frame dataset unreadable ({e}): rows are checked against each other only"));
                None
            }
            Ok(ds) => {
                check_source_meta(&ds, &info, f);
                Some(ds)
            }
        }
    };
    let all_eps: BTreeSet<u64> = match &source {
        Some(ds) => ds.episodes().iter().map(|e| e.episode_index).collect(),
        None => info
            .split
            .train
            .iter()
            .chain(&info.split.validation)
            .copied()
            .collect(),
    };
    let (t, v) = chunk::split_episodes(
        &all_eps.iter().copied().collect::<Vec<_>>(),
        info.split.val_fraction,
        info.split.seed,
    );
    let set = |x: &[u64]| x.iter().copied().collect::<BTreeSet<u64>>();
    if set(&t) != set(&info.split.train) || set(&v) != set(&info.split.validation) {
        f.error(
            "split",
            None,
            None,
            None,
            format!(
                "the split does not follow {} with seed {} and val_fraction {}: expected validation episodes {:?}, chunk_info.json lists {:?}",
                chunk::SPLIT_METHOD,
                info.split.seed,
                info.split.val_fraction,
                v,
                info.split.validation
            ),
        );
    }
    let mut cursor = source.as_ref().map(|ds| SourceCursor {
        ds,
        iter: None,
        restarted: false,
    });
    let mut total_rows = 0u64;
    for split in Split::ALL {
        let list = info.split.episodes(split).to_vec();
        let mut groups = GroupReader {
            inner: cds.read_rows(split, true),
            pending: None,
            buffered: None,
            horizon: info.horizon,
            max_dim: info.max_dim,
            failed: false,
        };
        let mut j = 0;
        loop {
            let g = match groups.next_group() {
                None => break,
                Some(Err(e)) => {
                    f.error("layout", None, None, None, format!("{e}"));
                    break;
                }
                Some(Ok(g)) => g,
            };
            total_rows += g.rows.len() as u64;
            // Match the group with the split's episode list (rows are in list order).
            match list[j..].iter().position(|&e| e == g.episode) {
                Some(k) => {
                    for missing in &list[j..j + k] {
                        f.error("split", None, Some(*missing), None, format!("episode {missing} of the {} split has no rows (or they are out of order)", split.name()));
                    }
                    j += k + 1;
                }
                None => {
                    f.error(
                        "split",
                        Some("episode_index"),
                        Some(g.episode),
                        None,
                        format!(
                            "{}: rows of episode {} (from row {}) are not expected here in the {} split",
                            g.rows.file.display(),
                            g.episode,
                            g.rows.first_row,
                            split.name()
                        ),
                    );
                    continue;
                }
            }
            let src = match cursor.as_mut().map(|c| c.get(g.episode)) {
                None => None,
                Some(None) => {
                    f.error(
                        "source",
                        None,
                        Some(g.episode),
                        None,
                        "the source dataset has no such episode".into(),
                    );
                    None
                }
                Some(Some(Err(e))) => {
                    f.error(
                        "source",
                        None,
                        Some(g.episode),
                        None,
                        format!("source episode unreadable: {e}"),
                    );
                    None
                }
                Some(Some(Ok(ep))) => Some(ep),
            };
            check_group(&info, &g, src.as_ref(), norm.as_ref(), options, f);
        }
        for missing in &list[j..] {
            f.error(
                "split",
                None,
                Some(*missing),
                None,
                format!(
                    "episode {missing} of the {} split has no rows",
                    split.name()
                ),
            );
        }
    }
    if total_rows != info.total_rows {
        f.error(
            "totals",
            None,
            None,
            None,
            format!(
                "the data files hold {total_rows} rows, chunk_info.json total_rows is {}",
                info.total_rows
            ),
        );
    }
    if let Some(ds) = &source {
        if ds.info().total_frames != total_rows {
            f.error(
                "source",
                None,
                None,
                None,
                format!(
                    "the chunk dataset has {total_rows} rows, the source {} frames",
                    ds.info().total_frames
                ),
            );
        }
    }
}

/// chunk_info.json consistency and the data files' schema. False when rows cannot be read.
fn check_chunk_meta(root: &Path, info: &ChunkInfo, f: &mut Findings) -> bool {
    let mut ok = true;
    let mut bad = |m: String, f: &mut Findings| {
        f.error("chunk_meta", None, None, None, m);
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
                "chunk_meta",
                Some(name),
                None,
                None,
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
            "chunk_meta",
            None,
            None,
            None,
            format!(
                "normalization {:?} (clip {}) is not quantile without clipping",
                info.normalization.method, info.normalization.clip
            ),
        );
    }
    if info.split.method != chunk::SPLIT_METHOD {
        f.error(
            "split",
            None,
            None,
            None,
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
                "split",
                None,
                Some(*e),
                None,
                "episode is in both splits".into(),
            );
        }
    }
    let n = info.split.train.len() + info.split.validation.len();
    if n as u64 != info.total_episodes {
        f.error(
            "totals",
            None,
            None,
            None,
            format!(
                "total_episodes is {}, the split lists {n}",
                info.total_episodes
            ),
        );
    }
    if !ok {
        return false;
    }
    let want = chunk::chunk_schema(info.horizon, info.max_dim, &info.cameras);
    for split in Split::ALL {
        for rel in info.data_files.of(split) {
            let path = layout::join(root, rel);
            if !path.is_file() {
                f.error(
                    "layout",
                    None,
                    None,
                    None,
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
                    f.error("layout", None, None, None, e);
                    ok = false;
                }
                Ok(s) => {
                    for field in want.fields() {
                        match s.field_with_name(field.name()) {
                            Err(_) => {
                                f.error(
                                    "schema",
                                    Some(field.name()),
                                    None,
                                    None,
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
                                    "schema",
                                    Some(field.name()),
                                    None,
                                    None,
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
    for (key, feat) in info.features.iter() {
        if feat.dtype == "image" && !info.cameras.iter().any(|c| c == key) {
            f.error(
                "chunk_meta",
                Some(key),
                None,
                None,
                "image feature not listed in cameras".into(),
            );
        }
    }
    ok
}

fn check_source_meta(ds: &Dataset, info: &ChunkInfo, f: &mut Findings) {
    let info_path = layout::join(ds.root(), layout::INFO_PATH);
    if let Ok(bytes) = std::fs::read(&info_path) {
        let sha = sha256_hex(&bytes);
        if sha != info.source.info_sha256 {
            f.warn(
                "source",
                None,
                None,
                None,
                format!("the source's info.json changed since the chunk dataset was built (sha256 {sha}, recorded {})", info.source.info_sha256),
            );
        }
    }
    if info.normalization.stats_origin == "stored" {
        let stats_path = layout::join(ds.root(), layout::STATS_PATH);
        let sha = std::fs::read(&stats_path).ok().map(|b| sha256_hex(&b));
        if sha != info.source.stats_sha256 {
            f.warn(
                "source",
                None,
                None,
                None,
                "the source's meta/stats.json changed since the chunk dataset was built: rows were normalized with the old stats (meta/norm_stats.json keeps them)".into(),
            );
        }
    }
    if ds.info().fps != info.fps {
        f.error(
            "source",
            None,
            None,
            None,
            format!(
                "the source has fps {}, chunk_info.json {}",
                ds.info().fps,
                info.fps
            ),
        );
    }
    if ds.tasks() != info.tasks.as_slice() {
        f.error(
            "source",
            Some("task_index"),
            None,
            None,
            "the source's task table differs from chunk_info.json's tasks".into(),
        );
    }
}

fn bits_eq(a: &[f32], b: &[f32]) -> bool {
    a.len() == b.len() && a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits())
}

/// Every check of one episode's rows.
fn check_group(
    info: &ChunkInfo,
    g: &Group,
    src: Option<&EpisodeData>,
    norm: Option<&(quovla_stats::Normalizer, quovla_stats::Normalizer)>,
    options: &ValidateOptions,
    f: &mut Findings,
) {
    let (h, d) = (info.horizon, info.max_dim);
    let (sd, ad) = (info.state.dim, info.actions.dim);
    let rows = &g.rows;
    let n = rows.len();
    let e = Some(g.episode);
    let at = |t: usize| Some(t as u64);
    let mut prev: Option<f32> = None;
    for t in 0..n {
        if rows.frame_index[t] != t as i64 {
            f.error(
                "ids",
                Some("frame_index"),
                e,
                at(t),
                format!("frame_index is {}, expected {t}", rows.frame_index[t]),
            );
        }
        if rows.index[t] != rows.index[0] + t as i64 {
            f.error(
                "ids",
                Some("index"),
                e,
                at(t),
                format!(
                    "index is {}, expected {} (contiguous within the episode)",
                    rows.index[t],
                    rows.index[0] + t as i64
                ),
            );
        }
        let ti = rows.task_index[t];
        match usize::try_from(ti).ok().and_then(|i| info.tasks.get(i)) {
            None => f.error(
                "ids",
                Some("task_index"),
                e,
                at(t),
                format!("task_index {ti} is not in chunk_info.json's tasks"),
            ),
            Some(p) if *p != rows.prompt[t] => f.error(
                "ids",
                Some(chunk::PROMPT_COLUMN),
                e,
                at(t),
                format!("prompt {:?} is not task {ti} ({p:?})", rows.prompt[t]),
            ),
            Some(_) => {}
        }
        check_timestamp(f, info.fps, g.episode, t as u64, rows.timestamp[t], prev);
        prev = Some(rows.timestamp[t]);
        let state = &rows.state[t * d..(t + 1) * d];
        if let Some(i) = first_non_finite(state) {
            f.error(
                "non_finite",
                Some(chunk::STATE_COLUMN),
                e,
                at(t),
                format!("dimension {i} is {}", state[i]),
            );
        } else if let Some(i) = (sd..d).find(|&i| state[i] != 0.0) {
            f.error(
                "padding",
                Some(chunk::STATE_COLUMN),
                e,
                at(t),
                format!("padded dimension {i} is {}, expected 0", state[i]),
            );
        } else if let Some(&i) = info
            .state
            .degenerate_dims
            .iter()
            .find(|&&i| state[i] != 0.0)
        {
            f.error(
                "padding",
                Some(chunk::STATE_COLUMN),
                e,
                at(t),
                format!("degenerate dimension {i} is {}, expected 0", state[i]),
            );
        }
        for k in 0..h {
            let a = &rows.actions[(t * h + k) * d..(t * h + k + 1) * d];
            if let Some(i) = first_non_finite(a) {
                f.error(
                    "non_finite",
                    Some(chunk::ACTIONS_COLUMN),
                    e,
                    at(t),
                    format!("step {k} dimension {i} is {}", a[i]),
                );
                break;
            }
            if let Some(i) = (ad..d).find(|&i| a[i] != 0.0) {
                f.error(
                    "padding",
                    Some(chunk::ACTIONS_COLUMN),
                    e,
                    at(t),
                    format!("step {k}: padded dimension {i} is {}, expected 0", a[i]),
                );
                break;
            }
            if let Some(&i) = info.actions.degenerate_dims.iter().find(|&&i| a[i] != 0.0) {
                f.error(
                    "padding",
                    Some(chunk::ACTIONS_COLUMN),
                    e,
                    at(t),
                    format!("step {k}: degenerate dimension {i} is {}, expected 0", a[i]),
                );
                break;
            }
        }
        let pad = &rows.action_is_pad[t * h..(t + 1) * h];
        if let Some(k) = (0..h).find(|&k| pad[k] != (t + k >= n)) {
            f.error(
                "pad_mask",
                Some(chunk::PAD_COLUMN),
                e,
                at(t),
                format!(
                    "step {k} is {}, expected {} (episode has {n} frames)",
                    pad[k],
                    t + k >= n
                ),
            );
        }
    }
    match (src, norm) {
        (Some(src), Some((sn, an))) => compare_with_source(info, g, src, sn, an, f),
        _ => check_windows_internally(info, g, f),
    }
    // Images: structure of every frame; full decode of the sample (or all with --deep).
    let samples = stats::sample_indices(n);
    for (ci, key) in info.cameras.iter().enumerate() {
        let shape = info
            .features
            .get(key)
            .map(|x| x.shape.clone())
            .unwrap_or_default();
        let Some(frames) = rows.images.get(ci) else {
            continue;
        };
        for (t, bytes) in frames.iter().enumerate() {
            if let Err(m) = check_image_structure(bytes, &shape) {
                f.error("images", Some(key), e, at(t), m);
            } else if options.deep || samples.binary_search(&t).is_ok() {
                if let Err(m) = decode_image(bytes, &shape) {
                    f.error(
                        "images",
                        Some(key),
                        e,
                        at(t),
                        format!("does not decode: {m}"),
                    );
                }
            }
        }
    }
}

fn compare_with_source(
    info: &ChunkInfo,
    g: &Group,
    src: &EpisodeData,
    sn: &quovla_stats::Normalizer,
    an: &quovla_stats::Normalizer,
    f: &mut Findings,
) {
    let (h, d) = (info.horizon, info.max_dim);
    let rows = &g.rows;
    let n = rows.len();
    let e = Some(g.episode);
    if src.len() != n {
        f.error(
            "source",
            None,
            e,
            None,
            format!("the episode has {n} rows, the source {} frames", src.len()),
        );
        return;
    }
    let norm = |nz: &quovla_stats::Normalizer, key: &str| -> Option<Vec<f32>> {
        let v = src.vector(key)?;
        let mut out = vec![0.0f32; n * d];
        nz.normalize_rows_into(&v.values, &mut out, d).ok()?;
        Some(out)
    };
    let (Some(state), Some(action)) = (
        norm(sn, &info.state.source_key),
        norm(an, &info.actions.source_key),
    ) else {
        f.error(
            "source",
            None,
            e,
            None,
            "the source episode's state/action cannot be normalized with the chunk's norm stats"
                .into(),
        );
        return;
    };
    let (want_actions, _) = chunk::action_windows(&action, d, h, 0..n);
    for t in 0..n {
        let at = Some(t as u64);
        if rows.index[t] != src.index[t] {
            f.error(
                "source",
                Some("index"),
                e,
                at,
                format!(
                    "index is {}, the source frame's {}",
                    rows.index[t], src.index[t]
                ),
            );
        }
        if rows.timestamp[t].to_bits() != src.timestamps[t].to_bits() {
            f.error(
                "source",
                Some("timestamp"),
                e,
                at,
                format!(
                    "timestamp is {}, the source frame's {}",
                    rows.timestamp[t], src.timestamps[t]
                ),
            );
        }
        if rows.task_index[t] != src.task_index[t] {
            f.error(
                "source",
                Some("task_index"),
                e,
                at,
                format!(
                    "task_index is {}, the source frame's {}",
                    rows.task_index[t], src.task_index[t]
                ),
            );
        }
        let s = &rows.state[t * d..(t + 1) * d];
        if !bits_eq(s, &state[t * d..(t + 1) * d]) {
            let i = (0..d)
                .find(|&i| s[i].to_bits() != state[t * d + i].to_bits())
                .unwrap_or(0);
            f.error(
                "state",
                Some(chunk::STATE_COLUMN),
                e,
                at,
                format!(
                    "dimension {i} is {}, the normalized source state is {}",
                    s[i],
                    state[t * d + i]
                ),
            );
        }
        let a = &rows.actions[t * h * d..(t + 1) * h * d];
        let w = &want_actions[t * h * d..(t + 1) * h * d];
        if !bits_eq(a, w) {
            let i = (0..h * d)
                .find(|&i| a[i].to_bits() != w[i].to_bits())
                .unwrap_or(0);
            let (k, dim) = (i / d, i % d);
            f.error(
                "actions",
                Some(chunk::ACTIONS_COLUMN),
                e,
                at,
                format!(
                    "step {k} dimension {dim} is {}, expected {} (normalized action of source frame {})",
                    a[i],
                    w[i],
                    (t + k).min(n - 1)
                ),
            );
        }
    }
}

/// Without the source: every cell `(t, k)` claims a value for source frame
/// `s = min(t + k, n − 1)`, and all claims must equal row `s`'s step 0. When most claims
/// disagree with row `s` itself, row `s` is blamed rather than its neighbours.
fn check_windows_internally(info: &ChunkInfo, g: &Group, f: &mut Findings) {
    let (h, d, ad) = (info.horizon, info.max_dim, info.actions.dim);
    let rows = &g.rows;
    let n = rows.len();
    if n == 0 {
        return;
    }
    let e = Some(g.episode);
    let cell = |t: usize, k: usize| &rows.actions[(t * h + k) * d..(t * h + k) * d + ad];
    let frame_of = |t: usize, k: usize| (t + k).min(n - 1);
    let mut claims = vec![0u32; n];
    let mut wrong = vec![0u32; n];
    for t in 0..n {
        for k in 1..h {
            let s = frame_of(t, k);
            claims[s] += 1;
            if !bits_eq(cell(t, k), cell(s, 0)) {
                wrong[s] += 1;
            }
        }
    }
    let blamed: Vec<bool> = (0..n)
        .map(|s| claims[s] >= 2 && wrong[s] * 2 > claims[s])
        .collect();
    for (s, &b) in blamed.iter().enumerate() {
        if b {
            f.error(
                "actions",
                Some(chunk::ACTIONS_COLUMN),
                e,
                Some(s as u64),
                format!("step 0 disagrees with {} of the {} other windows that hold this frame's action", wrong[s], claims[s]),
            );
        }
    }
    for t in 0..n {
        for k in 1..h {
            let s = frame_of(t, k);
            if !blamed[s] && !bits_eq(cell(t, k), cell(s, 0)) {
                f.error(
                    "actions",
                    Some(chunk::ACTIONS_COLUMN),
                    e,
                    Some(t as u64),
                    format!(
                        "step {k} differs from frame {s}'s own action (step 0 of its row){}",
                        if t + k >= n {
                            ", which padding repeats"
                        } else {
                            ""
                        }
                    ),
                );
                break;
            }
        }
    }
}

/// Lists the checks and what they cover, for `--help` texts and docs.
pub const CHECKS: &[(&str, &str)] = &[
    ("layout", "files and folders exist and parse"),
    (
        "info",
        "info.json against schemas/frame-dataset-info.schema.json",
    ),
    ("schema", "data-file columns against the features"),
    ("totals", "counts in the meta files against the data"),
    (
        "episodes",
        "the episodes table: contiguous indices and ranges, files, lengths",
    ),
    ("tasks", "episode tasks in the task table"),
    (
        "ids",
        "episode_index, frame_index, index, task_index of every row",
    ),
    (
        "timestamps",
        "restart at 0, increase, 1/fps apart within 1e-4 s",
    ),
    ("non_finite", "NaN/±inf in float columns"),
    ("stats", "stats.json against recomputed stats"),
    (
        "norm_stats",
        "norm_stats.json against recomputed stats / its checksum",
    ),
    ("degenerate", "dimensions with q99 − q01 < 1e-6"),
    (
        "images",
        "PNG/JPEG structure; sampled (or --deep: all) frames decode",
    ),
    ("chunk_meta", "chunk_info.json consistency"),
    (
        "split",
        "the split follows the documented rule; rows per split",
    ),
    ("source", "chunk rows against the source frame dataset"),
    ("state", "normalized state equals the source's"),
    (
        "actions",
        "action windows equal the normalized source actions shifted",
    ),
    (
        "pad_mask",
        "action_is_pad true exactly past the episode end",
    ),
    ("padding", "padded and degenerate dimensions are 0"),
];
