//! The driver: one pass over a log's messages in log-time order, cutting episodes, feeding
//! stream buffers, deciding frames as soon as their streams are complete, and handing the
//! images of decided frames to rayon in batches. Memory is bounded by one episode's output
//! (encoded images, state and action rows) plus a batch of raw images and the reorder window.

use std::collections::{BTreeMap, HashMap, HashSet};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use bytes::Bytes;
use quovla_logs::{Channel, Decoder, Log, Message, OpenOptions};
use quovla_rosmsg::{PathType, Primitive, Value};
use rayon::prelude::*;

use crate::config::{
    ActionPlan, ConvertConfig, Derive, MarkerWhen, OnErrorSpec, Plan, Policy, StreamKind,
    TimeSource,
};
use crate::episode::{
    DropRecord, Episode, EpisodeOutcome, LogExtraction, StreamReport, SyncReport,
};
use crate::error::{fmt_secs, EpisodeError};
use crate::image::{process_image, EncodedImage, ImageError, ImageMsg, OutputFormat, RawFields};
use crate::select::{extract, JointCache};
use crate::sync::{lerp, Pick, Sample, StreamBuf};
use crate::time::{fmt_ns, header_stamp};

/// How to read logs.
#[derive(Debug, Clone, Default)]
pub struct ExtractOptions {
    /// Options for opening logs; its `msg_path` also serves the decoder (bags without
    /// embedded definitions).
    pub open: OpenOptions,
    /// The rayon pool the image batches run on; `None`: the current one (the global pool when
    /// the extraction runs outside any pool). An extraction that blocks in its sink (a bounded
    /// channel to a writer) should run on a plain thread with this set, never as a task of the
    /// pool itself: a pool worker blocked in a sink could hold up other tasks it has stolen.
    pub pool: Option<Arc<rayon::ThreadPool>>,
}

/// Opens a log and returns its kept episodes, each with its sync report. Skipped episodes and
/// logs (under `skip` policies) are left out; [`extract_log`] returns them too.
pub fn extract_episodes(
    log_path: &Path,
    config: &ConvertConfig,
    options: &ExtractOptions,
) -> Result<Vec<(Episode, SyncReport)>, EpisodeError> {
    let log = open(log_path, options)?;
    Ok(extract_log(&log, config, options)?.episodes)
}

/// Opens a log with the options' open settings.
pub fn open(log_path: &Path, options: &ExtractOptions) -> Result<Log, EpisodeError> {
    quovla_logs::open_with(log_path, &options.open).map_err(|source| EpisodeError::Log {
        path: log_path.to_path_buf(),
        source: Box::new(source),
    })
}

/// Extracts every episode of an opened log, kept and skipped.
pub fn extract_log(
    log: &Log,
    config: &ConvertConfig,
    options: &ExtractOptions,
) -> Result<LogExtraction, EpisodeError> {
    let mut out = LogExtraction {
        source: log.path().to_path_buf(),
        episodes: Vec::new(),
        skipped: Vec::new(),
        skipped_log: None,
    };
    let mut sink = |o: EpisodeOutcome| {
        match o {
            EpisodeOutcome::Kept(e, r) => out.episodes.push((e, r)),
            EpisodeOutcome::Skipped(r) => out.skipped.push(r),
        }
        Ok(())
    };
    let skipped_log = stream_episodes(log, config, options, &mut sink)?;
    out.skipped_log = skipped_log;
    Ok(out)
}

/// The streaming form: each episode is handed to `sink` as soon as it is complete, so memory
/// holds one episode at a time. Returns `Some(reason)` when the whole log was skipped
/// (`on_error.missing_topic = "skip"`). An error from `sink` stops the extraction.
pub fn stream_episodes(
    log: &Log,
    config: &ConvertConfig,
    options: &ExtractOptions,
    sink: &mut dyn FnMut(EpisodeOutcome) -> Result<(), EpisodeError>,
) -> Result<Option<String>, EpisodeError> {
    let mut run = Run::new(log, config, options)?;
    if let Some(reason) = run.skipped_log.take() {
        return Ok(Some(reason));
    }
    let topics: HashSet<String> = run.routes.keys().cloned().collect();
    let stream = log
        .messages_on(Some(&topics))
        .map_err(|source| EpisodeError::Log {
            path: run.path.clone(),
            source: Box::new(source),
        })?;
    // Reading (chunk decompression) runs on its own thread, a bounded number of messages
    // ahead, so it overlaps with decoding, sync and the image batches. A plain thread, not a
    // rayon task: this function may itself run on a rayon worker (logs converted in parallel),
    // and blocking on a channel fed by another rayon task could starve the pool.
    std::thread::scope(|scope| {
        let (tx, rx) = std::sync::mpsc::sync_channel(READ_AHEAD);
        scope.spawn(move || {
            for item in stream {
                let failed = item.is_err();
                // The receiver is gone when extraction stopped early: stop reading.
                if tx.send(item).is_err() || failed {
                    break;
                }
            }
        });
        let read = || -> Result<(), EpisodeError> {
            for item in rx {
                let msg = item.map_err(|source| EpisodeError::Log {
                    path: run.path.clone(),
                    source: Box::new(source),
                })?;
                run.message(&msg, sink)?;
            }
            run.close_segment(sink)
        };
        // A failure in an image batch still in flight was queued before this error: report it
        // first, as if the batch had run in place.
        read().map_err(|e| run.drain_batches().err().unwrap_or(e))
    })?;
    Ok(None)
}

/// Messages read ahead of the sync. Each may keep its decompressed chunk alive, so this bounds
/// the memory of the read-ahead (a few chunks).
const READ_AHEAD: usize = 128;

/// What a topic feeds.
#[derive(Debug, Default, Clone)]
struct Routes {
    streams: Vec<usize>,
    reference: bool,
    task: bool,
    marker: bool,
    gap: bool,
}

/// A buffered value of a stream.
#[derive(Debug, Clone)]
enum Val {
    Num(Arc<[f64]>),
    /// A message whose values are unusable, kept so that frames using it are dropped rather
    /// than silently given an older message.
    Bad(&'static str),
    Img(Arc<ImageMsg>),
}

/// What one frame time got from one stream.
#[derive(Debug, Clone, Copy)]
enum Age {
    Fresh(u64),
    Stale(Option<u64>),
    Bad,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum DropReason {
    Stale(usize),
    Bad(&'static str, usize),
    CorruptImage(usize),
    ImageSize(usize),
    NoNextState,
    LastFrame,
}

impl DropReason {
    fn name(self) -> &'static str {
        match self {
            DropReason::Stale(_) => "stale",
            DropReason::Bad(kind, _) => kind,
            DropReason::CorruptImage(_) => "corrupt_image",
            DropReason::ImageSize(_) => "length_change",
            DropReason::NoNextState => "no_next_state",
            DropReason::LastFrame => "last_frame",
        }
    }

    fn stream(self) -> Option<usize> {
        match self {
            DropReason::Stale(s)
            | DropReason::Bad(_, s)
            | DropReason::CorruptImage(s)
            | DropReason::ImageSize(s) => Some(s),
            DropReason::NoNextState | DropReason::LastFrame => None,
        }
    }
}

/// A frame time and what its streams gave.
#[derive(Debug)]
struct Candidate {
    t: u64,
    /// Grid index (timestamps are `k / fps`); reference frames use their time.
    k: u64,
    drop: Option<DropReason>,
    state: Option<Vec<f32>>,
    action: Option<Vec<f32>>,
    images: Vec<Option<Vec<u8>>>,
    ages: Vec<Age>,
}

/// One image to process: the message, its camera's resize and output format.
type ImageWork = (Arc<ImageMsg>, Option<(u32, u32)>, OutputFormat);

fn process_all(work: &[ImageWork]) -> Vec<Result<EncodedImage, ImageError>> {
    work.par_iter()
        .map(|(img, resize, output)| process_image(&img.input(), *resize, *output))
        .collect()
}

/// Image batches handed to the pool and not yet applied, beyond the newest one: one more
/// batch queued keeps the pool busy while the sync reads the next.
const BATCHES_IN_FLIGHT: usize = 2;

type BatchResults = std::thread::Result<Vec<Result<EncodedImage, ImageError>>>;

/// A batch of image jobs running on the pool.
struct Batch {
    jobs: Vec<Job>,
    /// Per job, its index in the batch's unique images.
    which: Vec<usize>,
    results: std::sync::mpsc::Receiver<BatchResults>,
}

struct Job {
    cand: usize,
    cam: usize,
    stream: usize,
    log_t: u64,
    img: Arc<ImageMsg>,
}

/// One episode in the making.
struct Segment {
    index: usize,
    start_ns: u64,
    end_ns: u64,
    streams: Vec<StreamBuf<Val>>,
    reference: Option<StreamBuf<()>>,
    start: Option<u64>,
    next_k: u64,
    last_ref_t: Option<u64>,
    before_start: usize,
    candidates: Vec<Candidate>,
    bad: Vec<BTreeMap<String, u64>>,
    late: Vec<u64>,
    /// Latest task message before the segment, then the segment's own (consecutive repeats
    /// collapsed).
    carried_task: Option<(u64, String)>,
    tasks: Vec<(u64, String)>,
    /// Per camera stream: the last buffered image picked and its detached copy.
    detached: HashMap<usize, (Arc<ImageMsg>, Arc<ImageMsg>)>,
    jobs: Vec<Job>,
    job_frames: usize,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum CameraKind {
    Raw,
    Compressed,
}

struct Run<'l> {
    log: &'l Log,
    path: PathBuf,
    plan: &'l Plan,
    policies: OnErrorSpec,
    spec: &'l crate::config::ConfigSpec,
    decoder: Decoder,
    routes: HashMap<String, Routes>,
    checked: HashMap<u64, Option<CameraKind>>,
    joint_caches: Vec<JointCache>,
    skipped_log: Option<String>,
    segment: Option<Segment>,
    next_index: usize,
    now: u64,
    last_gap_t: Option<u64>,
    last_marker: Option<Vec<u8>>,
    task_state: Option<(u64, String)>,
    camera_sizes: Vec<Option<(u32, u32)>>,
    max_window: u64,
    /// Log-level task fallback (metadata, file glob, text), resolved once.
    fallback_task: Option<(String, &'static str)>,
    /// Where the image batches run (`ExtractOptions::pool`).
    pool: Option<Arc<rayon::ThreadPool>>,
    /// Image batches of the current segment still running, oldest first.
    in_flight: std::collections::VecDeque<Batch>,
}

impl<'l> Run<'l> {
    fn new(
        log: &'l Log,
        config: &'l ConvertConfig,
        options: &ExtractOptions,
    ) -> Result<Run<'l>, EpisodeError> {
        let plan = &config.plan;
        let spec = config.spec();
        let path = log.path().to_path_buf();
        let mut routes: HashMap<String, Routes> = HashMap::new();
        for (i, s) in plan.streams.iter().enumerate() {
            routes.entry(s.topic.clone()).or_default().streams.push(i);
        }
        if let Some((t, _)) = &plan.reference {
            routes.entry(t.clone()).or_default().reference = true;
        }
        // Gap topics default to the sampled streams (not the task or marker topics, which may
        // keep publishing while the robot is idle).
        let gap_topics: Vec<String> = match &spec.episodes.gap_topics {
            Some(t) => t.clone(),
            None if plan.max_gap_ns.is_some() => routes.keys().cloned().collect(),
            None => Vec::new(),
        };
        for t in &gap_topics {
            routes.entry(t.clone()).or_default().gap = true;
        }
        if let Some(t) = &spec.task.topic {
            routes.entry(t.clone()).or_default().task = true;
        }
        if let Some(t) = &spec.episodes.marker {
            routes.entry(t.clone()).or_default().marker = true;
        }

        let any_header = plan
            .streams
            .iter()
            .map(|s| s.time)
            .chain(plan.reference.iter().map(|r| r.1))
            .any(|t| t == TimeSource::Header);
        let max_window = if any_header {
            plan.reorder_window_ns
        } else {
            0
        };

        let mut run = Run {
            log,
            path,
            plan,
            policies: spec.on_error,
            spec,
            decoder: Decoder::with_msg_path(options.open.msg_path.clone()),
            routes,
            checked: HashMap::new(),
            joint_caches: plan.streams.iter().map(|_| JointCache::default()).collect(),
            skipped_log: None,
            segment: None,
            next_index: 0,
            now: 0,
            last_gap_t: None,
            last_marker: None,
            task_state: None,
            camera_sizes: vec![None; plan.cameras.len()],
            max_window,
            fallback_task: None,
            pool: options.pool.clone(),
            in_flight: std::collections::VecDeque::new(),
        };
        run.fallback_task = run.fallback_task();
        run.check_topics()?;
        Ok(run)
    }

    /// Every configured topic must be in the log; the task topic only when nothing else can
    /// give the task.
    fn check_topics(&mut self) -> Result<(), EpisodeError> {
        let channels = self.log.channels();
        let present: HashSet<&str> = channels.iter().map(|c| c.topic.as_str()).collect();
        let mut missing: Option<(String, String)> = None;
        let mut roles: Vec<(String, String)> = Vec::new();
        for s in &self.plan.streams {
            roles.push((s.topic.clone(), s.role.clone()));
        }
        if let Some((t, _)) = &self.plan.reference {
            roles.push((t.clone(), "sync.reference".into()));
        }
        if let Some(t) = &self.spec.episodes.marker {
            roles.push((t.clone(), "episodes.marker".into()));
        }
        if let Some(ts) = &self.spec.episodes.gap_topics {
            for t in ts {
                roles.push((t.clone(), "episodes.gap_topics".into()));
            }
        }
        if let Some(t) = &self.spec.task.topic {
            if self.fallback_task.is_none() {
                roles.push((t.clone(), "task.topic".into()));
            }
        }
        for (topic, role) in roles {
            if !present.contains(topic.as_str()) {
                missing = Some((topic, role));
                break;
            }
        }
        if let Some((topic, role)) = missing {
            let mut names: Vec<&str> = present.iter().copied().collect();
            names.sort_unstable();
            let err = EpisodeError::MissingTopic {
                path: self.path.clone(),
                topic,
                role,
                present: names.join(", "),
            };
            return match self.policies.missing_topic {
                Policy::Error => Err(err),
                Policy::Skip => {
                    self.skipped_log = Some(err.to_string());
                    Ok(())
                }
            };
        }
        for c in channels {
            if self.routes.contains_key(&c.topic) {
                self.check_channel(&c)?;
            }
        }
        Ok(())
    }

    /// Checks a channel's type and every field path the config reads on it, once.
    fn check_channel(&mut self, channel: &Channel) -> Result<Option<CameraKind>, EpisodeError> {
        if let Some(kind) = self.checked.get(&channel.id) {
            return Ok(*kind);
        }
        let routes = self.routes.get(&channel.topic).cloned().unwrap_or_default();
        let schema = self
            .decoder
            .schema(channel)
            .map_err(|source| EpisodeError::Log {
                path: self.path.clone(),
                source: Box::new(source),
            })?;
        let field_err = |role: &str, field_path: &str, message: String| EpisodeError::FieldPath {
            path: self.path.clone(),
            topic: format!("{} ({})", channel.topic, channel.message_type),
            role: role.to_owned(),
            message: format!("field path `{field_path}`: {message}"),
        };
        let header_ok = schema.path_type("header.stamp").is_ok();
        let mut camera = None;
        for &i in &routes.streams {
            let s = &self.plan.streams[i];
            if s.time == TimeSource::Header && !header_ok {
                return Err(field_err(
                    &s.role,
                    "header.stamp",
                    "the message has no header stamp; use time = \"log\" for this stream".into(),
                ));
            }
            match &s.kind {
                StreamKind::Camera(_) => {
                    let normalized = quovla_rosmsg::normalize_type_name(&channel.message_type)
                        .unwrap_or_default();
                    camera = Some(match normalized.as_str() {
                        "sensor_msgs/Image" => CameraKind::Raw,
                        "sensor_msgs/CompressedImage" => CameraKind::Compressed,
                        _ => {
                            return Err(EpisodeError::WrongType {
                                path: self.path.clone(),
                                topic: channel.topic.clone(),
                                role: s.role.clone(),
                                found: channel.message_type.clone(),
                                expected: "sensor_msgs/Image or sensor_msgs/CompressedImage".into(),
                            })
                        }
                    });
                }
                StreamKind::Vector(sel) => {
                    sel.check(&schema)
                        .map_err(|(p, m)| field_err(&s.role, &p, m))?;
                }
            }
        }
        if routes.reference {
            if let Some((_, TimeSource::Header)) = &self.plan.reference {
                if !header_ok {
                    return Err(field_err(
                        "sync.reference",
                        "header.stamp",
                        "the message has no header stamp; use reference_time = \"log\"".into(),
                    ));
                }
            }
        }
        if routes.task {
            let f = &self.spec.task.field;
            match schema.path_type(f) {
                Ok(PathType::Primitive(Primitive::String | Primitive::WString)) => {}
                Ok(_) => return Err(field_err("task.topic", f, "is not a string".into())),
                Err(e) => return Err(field_err("task.topic", f, e.to_string())),
            }
        }
        if routes.marker {
            if let Some(f) = &self.spec.episodes.marker_field {
                schema
                    .path_type(f)
                    .map_err(|e| field_err("episodes.marker_field", f, e.to_string()))?;
            }
        }
        self.checked.insert(channel.id, camera);
        Ok(camera)
    }

    /// The task from the log's metadata, the file globs or the text, whichever comes first.
    fn fallback_task(&self) -> Option<(String, &'static str)> {
        let t = &self.spec.task;
        if let Some(key) = &t.metadata_key {
            for rec in self.log.details().metadata {
                if t.metadata_record.as_ref().is_some_and(|r| *r != rec.name) {
                    continue;
                }
                if let Some(v) = rec.entries.get(key).filter(|v| !v.trim().is_empty()) {
                    return Some((v.clone(), "metadata"));
                }
            }
        }
        for f in &self.plan.task_files {
            let hit = if f.whole_path {
                f.pattern.matches_path(&self.path)
            } else {
                self.path
                    .file_name()
                    .and_then(|n| n.to_str())
                    .is_some_and(|n| f.pattern.matches(n))
            };
            if hit {
                return Some((f.text.clone(), "files"));
            }
        }
        t.text.clone().map(|s| (s, "text"))
    }

    fn new_segment(&mut self, start_ns: u64) -> Segment {
        let plan = self.plan;
        let index = self.next_index;
        self.next_index += 1;
        Segment {
            index,
            start_ns,
            end_ns: start_ns,
            streams: plan
                .streams
                .iter()
                .map(|s| {
                    let window = match s.time {
                        TimeSource::Log => 0,
                        TimeSource::Header => plan.reorder_window_ns,
                    };
                    StreamBuf::new(window, s.max_age_ns, s.interpolate)
                })
                .collect(),
            reference: plan.reference.as_ref().map(|(_, time)| {
                let window = match time {
                    TimeSource::Log => 0,
                    TimeSource::Header => plan.reorder_window_ns,
                };
                StreamBuf::new(window, u64::MAX, false)
            }),
            start: None,
            next_k: 0,
            last_ref_t: None,
            before_start: 0,
            candidates: Vec::new(),
            bad: vec![BTreeMap::new(); plan.streams.len()],
            late: vec![0; plan.streams.len()],
            carried_task: self.task_state.clone(),
            tasks: Vec::new(),
            detached: HashMap::new(),
            jobs: Vec::new(),
            job_frames: 0,
        }
    }

    fn message(
        &mut self,
        msg: &Message,
        sink: &mut dyn FnMut(EpisodeOutcome) -> Result<(), EpisodeError>,
    ) -> Result<(), EpisodeError> {
        let topic = msg.channel.topic.as_str();
        let Some(routes) = self.routes.get(topic).cloned() else {
            return Ok(());
        };
        let log_t = msg.log_time_ns;
        if log_t < self.now {
            // The readers merge by log time, so this means a damaged or hand-made log.
            let err = EpisodeError::TimeBackwards {
                path: self.path.clone(),
                topic: topic.to_owned(),
                log_time_ns: log_t,
                detail: format!(
                    "log time went backwards from {} (the log is not in log-time order)",
                    fmt_ns(self.now)
                ),
            };
            match self.policies.time_backwards {
                Policy::Error => return Err(err),
                Policy::Skip => {
                    if let Some(seg) = &mut self.segment {
                        for &i in &routes.streams {
                            seg.late[i] += 1;
                        }
                    }
                    return Ok(());
                }
            }
        }
        self.now = log_t;
        let camera = self.check_channel(&msg.channel)?;
        let value = self
            .decoder
            .decode(msg)
            .map_err(|source| EpisodeError::Decode {
                path: self.path.clone(),
                source: Box::new(source),
            })?;

        // Cuts first, so a marker message belongs to the episode it starts.
        if routes.marker {
            let key = match &self.spec.episodes.marker_field {
                Some(f) => value
                    .path(f)
                    .map(|v| serde_json::to_vec(v.as_ref()).unwrap_or_default())
                    .unwrap_or_default(),
                None => msg.data.to_vec(),
            };
            let cut = match self.spec.episodes.marker_when {
                MarkerWhen::Every => true,
                MarkerWhen::Change => self.last_marker.as_ref() != Some(&key),
            };
            self.last_marker = Some(key);
            if cut {
                self.close_segment(sink)?;
                self.segment = Some(self.new_segment(log_t));
                self.last_gap_t = None;
            }
        }
        if routes.gap {
            if let (Some(last), Some(gap)) = (self.last_gap_t, self.plan.max_gap_ns) {
                if log_t - last > gap && self.segment.is_some() {
                    self.close_segment(sink)?;
                    self.segment = Some(self.new_segment(log_t));
                }
            }
            self.last_gap_t = Some(log_t);
        }
        if self.segment.is_none() && self.spec.episodes.marker.is_none() {
            self.segment = Some(self.new_segment(log_t));
        }

        if routes.task {
            if let Some(text) = value.path(&self.spec.task.field).and_then(|v| {
                v.as_str()
                    .map(str::trim)
                    .filter(|s| !s.is_empty())
                    .map(str::to_owned)
            }) {
                if let Some(seg) = &mut self.segment {
                    // A prompt republished every second is one event.
                    if seg.tasks.last().is_none_or(|(_, t)| *t != text) {
                        seg.tasks.push((log_t, text.clone()));
                    }
                }
                self.task_state = Some((log_t, text));
            }
        }

        // Before the first marker nothing belongs to an episode.
        if self.segment.is_none() {
            return Ok(());
        }
        if let Some(seg) = &mut self.segment {
            seg.end_ns = log_t;
        }
        for &i in &routes.streams {
            self.ingest(i, msg, &value, camera)?;
        }
        if routes.reference {
            let t = self.stream_time(msg, &value, self.plan.reference.as_ref().map(|r| r.1))?;
            let seg = self
                .segment
                .as_mut()
                .ok_or_else(|| unreachable_err(&self.path))?;
            if let Some(r) = seg.reference.as_mut() {
                if r.push(Sample { t, log_t, v: () }).is_err() {
                    let topic = msg.channel.topic.clone();
                    self.late_message(&topic, log_t, t, None)?;
                }
            }
        }
        self.advance(false)?;
        Ok(())
    }

    fn stream_time(
        &self,
        msg: &Message,
        value: &Value<'_>,
        time: Option<TimeSource>,
    ) -> Result<u64, EpisodeError> {
        match time {
            Some(TimeSource::Header) => match header_stamp(value) {
                Some(Ok(t)) => Ok(t),
                Some(Err(stamp)) => Err(EpisodeError::BadStamp {
                    path: self.path.clone(),
                    topic: msg.channel.topic.clone(),
                    log_time_ns: msg.log_time_ns,
                    stamp,
                }),
                None => Err(EpisodeError::FieldPath {
                    path: self.path.clone(),
                    topic: format!("{} ({})", msg.channel.topic, msg.channel.message_type),
                    role: "time = \"header\"".into(),
                    message: "field path `header.stamp`: the message has no readable header stamp"
                        .into(),
                }),
            },
            _ => Ok(msg.log_time_ns),
        }
    }

    /// A message later than frames already made: an error, or counted and ignored.
    fn late_message(
        &mut self,
        topic: &str,
        log_t: u64,
        t: u64,
        stream: Option<usize>,
    ) -> Result<(), EpisodeError> {
        let sealed = self
            .segment
            .as_ref()
            .and_then(|s| s.candidates.last().map(|c| c.t))
            .unwrap_or(t);
        match self.policies.time_backwards {
            Policy::Error => Err(EpisodeError::TimeBackwards {
                path: self.path.clone(),
                topic: topic.to_owned(),
                log_time_ns: log_t,
                detail: format!(
                    "its time {} is at or before the frame at {} already made: it arrived more \
                     than sync.reorder_window ({}) after its stamp, or its stamps go backwards; \
                     raise sync.reorder_window or set on_error.time_backwards = \"skip\"",
                    fmt_ns(t),
                    fmt_ns(sealed),
                    fmt_secs(self.plan.reorder_window_ns)
                ),
            }),
            Policy::Skip => {
                if let (Some(i), Some(seg)) = (stream, self.segment.as_mut()) {
                    seg.late[i] += 1;
                }
                Ok(())
            }
        }
    }

    fn ingest(
        &mut self,
        i: usize,
        msg: &Message,
        value: &Value<'_>,
        camera: Option<CameraKind>,
    ) -> Result<(), EpisodeError> {
        let plan = self.plan;
        let s = &plan.streams[i];
        let log_t = msg.log_time_ns;
        let t = self.stream_time(msg, value, Some(s.time))?;
        let v = match &s.kind {
            StreamKind::Camera(_) => Val::Img(Arc::new(image_msg(value, camera, &msg.data))),
            StreamKind::Vector(sel) => {
                let mut out = Vec::with_capacity(sel.dim());
                match extract(sel, value, &mut self.joint_caches[i], &mut out) {
                    Err(detail) => match self.policies.length_change {
                        Policy::Error => {
                            return Err(EpisodeError::LengthChange {
                                path: self.path.clone(),
                                topic: s.topic.clone(),
                                log_time_ns: log_t,
                                detail: format!(
                                    "{} ({}): {detail}",
                                    s.role, msg.channel.message_type
                                ),
                            })
                        }
                        Policy::Skip => Val::Bad("length_change"),
                    },
                    Ok(()) => {
                        // The dataset stores float32: a value finite in f64 but not in f32 is
                        // just as unusable.
                        match out.iter().position(|x| !(*x as f32).is_finite()) {
                            Some(d) => match self.policies.non_finite {
                                Policy::Error => {
                                    return Err(EpisodeError::NonFinite {
                                        path: self.path.clone(),
                                        topic: s.topic.clone(),
                                        log_time_ns: log_t,
                                        dimension: s.names.get(d).cloned().unwrap_or_default(),
                                        value: out[d],
                                    })
                                }
                                Policy::Skip => Val::Bad("non_finite"),
                            },
                            None => Val::Num(out.into()),
                        }
                    }
                }
            }
        };
        let seg = self
            .segment
            .as_mut()
            .ok_or_else(|| unreachable_err(&self.path))?;
        if let Val::Bad(kind) = v {
            *seg.bad[i].entry(kind.to_owned()).or_default() += 1;
        }
        if seg.streams[i].push(Sample { t, log_t, v }).is_err() {
            let topic = s.topic.clone();
            self.late_message(&topic, log_t, t, Some(i))?;
        }
        Ok(())
    }

    /// Decides every frame whose streams are complete.
    fn advance(&mut self, end: bool) -> Result<(), EpisodeError> {
        let now = self.now;
        let plan = self.plan;
        let max_window = self.max_window;
        let Some(seg) = self.segment.as_mut() else {
            return Ok(());
        };
        if seg.start.is_none() {
            let all = seg.streams.iter().all(|s| !s.is_empty());
            if all {
                let cand = seg
                    .streams
                    .iter()
                    .filter_map(|s| s.first_t)
                    .max()
                    .unwrap_or(0);
                if seg
                    .streams
                    .iter()
                    .all(|s| s.complete_until(now, end) >= cand)
                {
                    seg.start = Some(cand);
                }
            }
            if seg.start.is_none() {
                if !end {
                    // Waiting for a stream that has not started: keep only what a frame at or
                    // after the waited-for stream's first message could use.
                    let bound = now.saturating_sub(max_window).saturating_sub(1);
                    for s in &mut seg.streams {
                        s.drop_before(bound);
                    }
                    if let Some(r) = seg.reference.as_mut() {
                        while r.pop_front_if(|s| s.t < bound).is_some() {
                            seg.before_start += 1;
                        }
                    }
                }
                return Ok(());
            }
        }
        let start = seg.start.unwrap_or(0);
        let last_any = seg
            .streams
            .iter()
            .filter_map(|s| s.last_t)
            .max()
            .unwrap_or(0);
        loop {
            let (t, k) = match seg.reference.as_mut() {
                None => {
                    let k = seg.next_k;
                    let offset = (u128::from(k) * 1_000_000_000 + u128::from(plan.fps) / 2)
                        / u128::from(plan.fps);
                    let t = start.saturating_add(u64::try_from(offset).unwrap_or(u64::MAX));
                    if end && t > last_any {
                        break;
                    }
                    (t, k)
                }
                Some(r) => {
                    let c = r.complete_until(now, end);
                    let Some(t) = r.front_t() else { break };
                    if t > c {
                        break;
                    }
                    if t < start || seg.last_ref_t.is_some_and(|l| t <= l) {
                        r.pop_front_if(|_| true);
                        if t < start {
                            seg.before_start += 1;
                        }
                        continue;
                    }
                    (t, t)
                }
            };
            if !seg
                .streams
                .iter()
                .all(|s| s.decidable(t, s.complete_until(now, end)))
            {
                break;
            }
            if let Some(r) = seg.reference.as_mut() {
                r.pop_front_if(|_| true);
                r.seal(t);
                seg.last_ref_t = Some(t);
            } else {
                seg.next_k += 1;
            }
            decide(seg, plan, t, k);
            for s in &mut seg.streams {
                s.seal(t);
            }
        }
        if seg.job_frames >= plan.batch_frames || (end && !seg.jobs.is_empty()) {
            self.run_jobs()?;
        }
        Ok(())
    }

    /// Decodes, resizes and encodes the queued images in parallel. Outside the pool's own
    /// threads the batch is handed to the pool and the sync goes on reading while it runs (at
    /// most [`BATCHES_IN_FLIGHT`] batches, their results applied in order); on a pool thread it
    /// runs in place.
    fn run_jobs(&mut self) -> Result<(), EpisodeError> {
        let plan = self.plan;
        let Some(seg) = self.segment.as_mut() else {
            return Ok(());
        };
        let jobs = std::mem::take(&mut seg.jobs);
        seg.job_frames = 0;
        if jobs.is_empty() {
            return Ok(());
        }
        // A slow camera gives consecutive frames the same message: encode it once.
        let mut unique: Vec<ImageWork> = Vec::new();
        let mut seen: HashMap<(usize, usize), usize> = HashMap::new();
        let mut which = Vec::with_capacity(jobs.len());
        for j in &jobs {
            let key = (j.cam, Arc::as_ptr(&j.img) as usize);
            let u = *seen.entry(key).or_insert_with(|| {
                let c = &plan.cameras[j.cam];
                unique.push((j.img.clone(), c.resize, c.output));
                unique.len() - 1
            });
            which.push(u);
        }
        let in_place = match &self.pool {
            Some(pool) => pool.current_thread_index().is_some(),
            None => rayon::current_thread_index().is_some(),
        };
        if in_place {
            let results = process_all(&unique);
            return self.apply_batch(&jobs, &which, &results);
        }
        let (tx, rx) = std::sync::mpsc::sync_channel(1);
        let work = move || {
            let results =
                std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| process_all(&unique)));
            // The receiver is gone when the extraction failed meanwhile.
            let _ = tx.send(results);
        };
        match &self.pool {
            Some(pool) => pool.spawn(work),
            None => rayon::spawn(work),
        }
        self.in_flight.push_back(Batch {
            jobs,
            which,
            results: rx,
        });
        while self.in_flight.len() > BATCHES_IN_FLIGHT {
            self.collect_batch()?;
        }
        Ok(())
    }

    /// Waits for the oldest batch in flight and applies its results.
    fn collect_batch(&mut self) -> Result<(), EpisodeError> {
        let Some(batch) = self.in_flight.pop_front() else {
            return Ok(());
        };
        let results = match batch.results.recv() {
            Ok(Ok(results)) => results,
            // The batch panicked: as if it had run in place.
            Ok(Err(panic)) => std::panic::resume_unwind(panic),
            Err(_) => return Err(unreachable_err(&self.path)),
        };
        self.apply_batch(&batch.jobs, &batch.which, &results)
    }

    /// Waits for every batch in flight.
    fn drain_batches(&mut self) -> Result<(), EpisodeError> {
        while !self.in_flight.is_empty() {
            self.collect_batch()?;
        }
        Ok(())
    }

    /// Puts a batch's images into their candidates (in job order, so the first size seen and
    /// the first failure do not depend on timing).
    fn apply_batch(
        &mut self,
        jobs: &[Job],
        which: &[usize],
        results: &[Result<EncodedImage, ImageError>],
    ) -> Result<(), EpisodeError> {
        let plan = self.plan;
        let Some(seg) = self.segment.as_mut() else {
            return Err(unreachable_err(&self.path));
        };
        for (j, &u) in jobs.iter().zip(which) {
            let cand = &mut seg.candidates[j.cand];
            match &results[u] {
                Ok(enc) => {
                    let size = (enc.width, enc.height);
                    match self.camera_sizes[j.cam] {
                        None => self.camera_sizes[j.cam] = Some(size),
                        Some(prev) if prev != size => match self.policies.length_change {
                            Policy::Error => {
                                return Err(EpisodeError::LengthChange {
                                    path: self.path.clone(),
                                    topic: plan.streams[j.stream].topic.clone(),
                                    log_time_ns: j.log_t,
                                    detail: format!(
                                        "camera {}: image size changed from {}×{} to {}×{}; \
                                             set `resize` to give every frame one size",
                                        plan.cameras[j.cam].name, prev.0, prev.1, size.0, size.1
                                    ),
                                })
                            }
                            Policy::Skip => {
                                cand.drop.get_or_insert(DropReason::ImageSize(j.stream));
                                continue;
                            }
                        },
                        Some(_) => {}
                    }
                    cand.images[j.cam] = Some(enc.bytes.clone());
                }
                Err(e) => match self.policies.corrupt_image {
                    Policy::Error => {
                        return Err(EpisodeError::CorruptImage {
                            path: self.path.clone(),
                            topic: plan.streams[j.stream].topic.clone(),
                            log_time_ns: j.log_t,
                            source: e.clone(),
                        })
                    }
                    Policy::Skip => {
                        cand.drop.get_or_insert(DropReason::CorruptImage(j.stream));
                    }
                },
            }
        }
        Ok(())
    }

    /// Finishes the current episode and hands it to the sink.
    fn close_segment(
        &mut self,
        sink: &mut dyn FnMut(EpisodeOutcome) -> Result<(), EpisodeError>,
    ) -> Result<(), EpisodeError> {
        if self.segment.is_none() {
            return Ok(());
        }
        self.advance(true)?;
        self.run_jobs()?;
        self.drain_batches()?;
        let Some(seg) = self.segment.take() else {
            return Ok(());
        };
        let outcome = self.finish(seg)?;
        sink(outcome)
    }

    fn finish(&self, mut seg: Segment) -> Result<EpisodeOutcome, EpisodeError> {
        let plan = self.plan;
        let n = seg.candidates.len();
        let complete: Vec<usize> = (0..n)
            .filter(|&i| seg.candidates[i].drop.is_none())
            .collect();
        let span = complete.first().zip(complete.last()).map(|(&a, &b)| (a, b));
        let (first, last) = span.unwrap_or((n, 0));

        // Stale frames between complete frames are drops; before the first or after the last
        // they are the streams starting and ending at different times.
        if span.is_some() && self.policies.stale == Policy::Error {
            if let Some(c) = seg.candidates[first..=last]
                .iter()
                .find(|c| matches!(c.drop, Some(DropReason::Stale(_))))
            {
                let Some(DropReason::Stale(i)) = c.drop else {
                    return Err(unreachable_err(&self.path));
                };
                let age_ns = match c.ages[i] {
                    Age::Stale(a) => a,
                    _ => None,
                };
                return Err(EpisodeError::Stale {
                    path: self.path.clone(),
                    episode: seg.index,
                    stream: plan.streams[i].role.clone(),
                    topic: plan.streams[i].topic.clone(),
                    frame_ns: c.t,
                    age_ns,
                    max_age_ns: plan.streams[i].max_age_ns,
                });
            }
        }

        if let (ActionPlan::Derive(d), Some(_)) = (&plan.action, span) {
            for i in first..=last {
                if seg.candidates[i].drop.is_some() {
                    continue;
                }
                let next = (i < last)
                    .then(|| seg.candidates[i + 1].state.clone())
                    .flatten();
                let c = &mut seg.candidates[i];
                match (next, &c.state) {
                    (Some(nx), Some(s)) => {
                        c.action = Some(match d {
                            Derive::Next => nx,
                            Derive::Delta => nx.iter().zip(s).map(|(a, b)| a - b).collect(),
                        })
                    }
                    _ => {
                        c.drop = Some(if i == last {
                            DropReason::LastFrame
                        } else {
                            DropReason::NoNextState
                        })
                    }
                }
            }
        }

        let kept: Vec<usize> = if span.is_some() {
            (first..=last)
                .filter(|&i| seg.candidates[i].drop.is_none())
                .collect()
        } else {
            Vec::new()
        };

        // The report.
        let mut dropped: BTreeMap<String, usize> = BTreeMap::new();
        let mut drops = Vec::new();
        let mut stale_frames = vec![0usize; plan.streams.len()];
        if span.is_some() {
            for c in &seg.candidates[first..=last] {
                for (i, a) in c.ages.iter().enumerate() {
                    if matches!(a, Age::Stale(_)) {
                        stale_frames[i] += 1;
                    }
                }
                if let Some(r) = c.drop {
                    *dropped.entry(r.name().to_owned()).or_default() += 1;
                    if drops.len() < 20 {
                        drops.push(DropRecord {
                            frame_ns: c.t,
                            reason: r.name(),
                            stream: r.stream().map(|s| plan.streams[s].role.clone()),
                        });
                    }
                }
            }
        }
        let streams: Vec<StreamReport> = plan
            .streams
            .iter()
            .enumerate()
            .map(|(i, s)| {
                let ages: Vec<u64> = kept
                    .iter()
                    .filter_map(|&k| match seg.candidates[k].ages[i] {
                        Age::Fresh(a) => Some(a),
                        _ => None,
                    })
                    .collect();
                let buf = &seg.streams[i];
                StreamReport {
                    name: s.role.clone(),
                    topic: s.topic.clone(),
                    time: s.time.as_str(),
                    max_age_ns: s.max_age_ns,
                    interpolate: s.interpolate,
                    messages: buf.messages + seg.late[i],
                    bad_messages: seg.bad[i].clone(),
                    late_messages: seg.late[i],
                    first_ns: buf.first_t,
                    last_ns: buf.last_t,
                    max_age_used_ns: ages.iter().copied().max(),
                    mean_age_used_ns: (!ages.is_empty())
                        .then(|| ages.iter().sum::<u64>() / ages.len() as u64),
                    stale_frames: stale_frames[i],
                }
            })
            .collect();
        let holes = kept.windows(2).filter(|w| w[1] != w[0] + 1).count();
        let considered = if span.is_some() { last - first + 1 } else { 0 };
        let mut report = SyncReport {
            source: self.path.clone(),
            episode: seg.index,
            kept: false,
            skipped: None,
            frame_times: if plan.reference.is_some() {
                "reference"
            } else {
                "grid"
            },
            start_ns: seg.start_ns,
            end_ns: seg.end_ns,
            sync_start_ns: seg.start,
            frames_considered: considered,
            frames_kept: kept.len(),
            frames_dropped: considered - kept.len(),
            dropped,
            leading: if span.is_some() { first } else { n },
            trailing: if span.is_some() { n - 1 - last } else { 0 },
            before_start: seg.before_start,
            holes,
            task: None,
            task_source: None,
            other_tasks: Vec::new(),
            streams,
            drops,
        };

        let min_frames = self.spec.episodes.min_frames;
        if kept.len() < min_frames {
            let why = if seg.start.is_none() {
                let silent: Vec<&str> = plan
                    .streams
                    .iter()
                    .zip(&seg.streams)
                    .filter(|(_, b)| b.first_t.is_none())
                    .map(|(p, _)| p.role.as_str())
                    .collect();
                if silent.is_empty() {
                    "no frame time had every stream".to_owned()
                } else {
                    format!("no message from {}", silent.join(", "))
                }
            } else if report.dropped.is_empty() {
                format!("{n} frame time(s), none complete")
            } else {
                format!(
                    "dropped: {}",
                    report
                        .dropped
                        .iter()
                        .map(|(k, v)| format!("{k} {v}"))
                        .collect::<Vec<_>>()
                        .join(", ")
                )
            };
            let err = EpisodeError::EmptyEpisode {
                path: self.path.clone(),
                episode: seg.index,
                start_ns: seg.start_ns,
                end_ns: seg.end_ns,
                frames: kept.len(),
                min_frames,
                why,
            };
            return match self.policies.empty_episode {
                Policy::Error => Err(err),
                Policy::Skip => {
                    report.skipped = Some(err.to_string());
                    Ok(EpisodeOutcome::Skipped(report))
                }
            };
        }

        // The task: the episode's own task message as of its first frame, else its first one
        // (a prompt published just after the start), else the latest before the episode (a
        // latched prompt published once), else the fallbacks. The episode's own messages come
        // first because a marker cut and the prompt that comes with it share a log time while
        // header-stamped frames may start a few ms earlier.
        let t0 = seg.candidates[kept[0]].t;
        let from_topic = seg
            .tasks
            .iter()
            .rev()
            .find(|(t, _)| *t <= t0)
            .or(seg.tasks.first())
            .or(seg.carried_task.as_ref())
            .map(|(_, s)| s.clone());
        let (task, source) = match from_topic {
            Some(s) => (s, "topic"),
            None => match &self.fallback_task {
                Some((s, src)) => (s.clone(), *src),
                None => {
                    let err = EpisodeError::NoTask {
                        path: self.path.clone(),
                        episode: seg.index,
                        why: format!(
                            "no message on {} before or during the episode and no metadata_key, \
                             files or text fallback matched",
                            self.spec.task.topic.as_deref().unwrap_or("the task topic")
                        ),
                    };
                    return match self.policies.missing_task {
                        Policy::Error => Err(err),
                        Policy::Skip => {
                            report.skipped = Some(err.to_string());
                            Ok(EpisodeOutcome::Skipped(report))
                        }
                    };
                }
            },
        };
        let t_end = seg.candidates[kept[kept.len() - 1]].t;
        let mut other: Vec<String> = Vec::new();
        for (t, s) in &seg.tasks {
            if *t <= t_end && *s != task && !other.contains(s) {
                other.push(s.clone());
            }
        }
        report.task = Some(task.clone());
        report.task_source = Some(source);
        report.other_tasks = other;
        report.kept = true;

        // The episode.
        let k0 = seg.candidates[kept[0]].k;
        let mut ep = Episode {
            source: self.path.clone(),
            index_in_source: seg.index,
            task,
            frame_times_ns: Vec::with_capacity(kept.len()),
            timestamps: Vec::with_capacity(kept.len()),
            state: Vec::with_capacity(kept.len() * plan.state_names.len()),
            action: Vec::with_capacity(kept.len() * plan.action_names.len()),
            state_names: plan.state_names.clone(),
            action_names: plan.action_names.clone(),
            image_keys: plan.cameras.iter().map(|c| c.key.clone()).collect(),
            images: vec![Vec::with_capacity(kept.len()); plan.cameras.len()],
            start_ns: seg.start_ns,
            end_ns: seg.end_ns,
        };
        for &i in &kept {
            let c = &mut seg.candidates[i];
            ep.frame_times_ns.push(c.t);
            ep.timestamps.push(if plan.reference.is_some() {
                ((c.t - t0) as f64 * 1e-9) as f32
            } else {
                ((c.k - k0) as f64 / f64::from(plan.fps)) as f32
            });
            let (Some(s), Some(a)) = (c.state.take(), c.action.take()) else {
                return Err(unreachable_err(&self.path));
            };
            ep.state.extend(s);
            ep.action.extend(a);
            for (cam, img) in c.images.iter_mut().enumerate() {
                ep.images[cam].push(img.take().unwrap_or_default());
            }
        }
        Ok(EpisodeOutcome::Kept(ep, report))
    }
}

/// Samples every stream at `t` and records the frame time (images are queued, not yet
/// processed).
fn decide(seg: &mut Segment, plan: &Plan, t: u64, k: u64) {
    let ci = seg.candidates.len();
    let n = plan.streams.len();
    let mut ages = Vec::with_capacity(n);
    let mut drop = None;
    let mut values: Vec<Option<Vec<f64>>> = vec![None; n];
    let mut picked_images: Vec<(usize, usize, u64, Arc<ImageMsg>)> = Vec::new();
    for (i, s) in plan.streams.iter().enumerate() {
        let age = match seg.streams[i].pick(t) {
            Pick::Stale { age } => {
                drop.get_or_insert(DropReason::Stale(i));
                Age::Stale(age)
            }
            Pick::One { s: sample, age } => match (&sample.v, &s.kind) {
                (Val::Num(v), _) => {
                    values[i] = Some(v.to_vec());
                    Age::Fresh(age)
                }
                (Val::Bad(kind), _) => {
                    drop.get_or_insert(DropReason::Bad(kind, i));
                    Age::Bad
                }
                (Val::Img(img), StreamKind::Camera(cam)) => {
                    picked_images.push((*cam, i, sample.log_t, img.clone()));
                    Age::Fresh(age)
                }
                (Val::Img(_), StreamKind::Vector(_)) => Age::Bad,
            },
            Pick::Two { a, b, w, age } => match (&a.v, &b.v) {
                (Val::Num(x), Val::Num(y)) => {
                    values[i] = Some(lerp(x, y, w));
                    Age::Fresh(age)
                }
                (Val::Bad(kind), _) | (_, Val::Bad(kind)) => {
                    drop.get_or_insert(DropReason::Bad(kind, i));
                    Age::Bad
                }
                _ => Age::Bad,
            },
        };
        ages.push(age);
    }
    let concat = |parts: &[usize]| -> Option<Vec<f32>> {
        let mut out = Vec::new();
        for &p in parts {
            out.extend(values[p].as_ref()?.iter().map(|&x| x as f32));
        }
        Some(out)
    };
    let state = concat(&plan.state_parts);
    let action = match &plan.action {
        ActionPlan::Parts(p) => concat(p),
        ActionPlan::Derive(_) => None,
    };
    let complete = drop.is_none();
    if complete {
        seg.job_frames += 1;
        for (cam, stream, log_t, img) in picked_images {
            // Copy the picked image out of its chunk once; later frames picking the same
            // message share the copy.
            let detached = match seg.detached.get(&stream) {
                Some((orig, d)) if Arc::ptr_eq(orig, &img) => d.clone(),
                _ => {
                    let d = Arc::new(img.detach());
                    // The original is held too, so its address cannot be reused by a later
                    // message while the comparison above may still see it.
                    seg.detached.insert(stream, (img, d.clone()));
                    d
                }
            };
            seg.jobs.push(Job {
                cand: ci,
                cam,
                stream,
                log_t,
                img: detached,
            });
        }
    }
    seg.candidates.push(Candidate {
        t,
        k,
        drop,
        state,
        action,
        images: vec![None; plan.cameras.len()],
        ages,
    });
}

/// The image fields of a camera message; a structural problem shows up later as a corrupt
/// image (with the file, topic and time).
fn image_msg(value: &Value<'_>, kind: Option<CameraKind>, payload: &Bytes) -> ImageMsg {
    let num = |f: &str| value.field(f).and_then(Value::as_u64).unwrap_or(0);
    let data = value.field("data").and_then(Value::as_bytes).unwrap_or(&[]);
    // A zero-copy slice of the chunk while buffered; `detach` copies it when a frame uses it.
    let inside = {
        let (p, d) = (payload.as_ptr() as usize, data.as_ptr() as usize);
        d >= p && d + data.len() <= p + payload.len()
    };
    let data = if data.is_empty() {
        Bytes::new()
    } else if inside {
        payload.slice_ref(data)
    } else {
        Bytes::copy_from_slice(data)
    };
    match kind {
        Some(CameraKind::Compressed) => ImageMsg {
            raw: None,
            format: value
                .field("format")
                .and_then(Value::as_str)
                .unwrap_or("")
                .to_owned(),
            data,
        },
        _ => ImageMsg {
            raw: Some(RawFields {
                width: u32::try_from(num("width")).unwrap_or(u32::MAX),
                height: u32::try_from(num("height")).unwrap_or(u32::MAX),
                encoding: value
                    .field("encoding")
                    .and_then(Value::as_str)
                    .unwrap_or("")
                    .to_owned(),
                step: u32::try_from(num("step")).unwrap_or(u32::MAX),
                big_endian: num("is_bigendian") != 0,
            }),
            format: String::new(),
            data,
        },
    }
}

/// Internal invariants broken: reported as an error rather than a panic (DESIGN §2).
fn unreachable_err(path: &Path) -> EpisodeError {
    EpisodeError::Log {
        path: path.to_path_buf(),
        source: Box::new(quovla_logs::LogError::Bag {
            path: path.to_path_buf(),
            message: "internal error in episode extraction (please report)".into(),
        }),
    }
}
