//! The convert config (TOML; `schemas/convert.schema.json` describes it, `docs/convert.md`
//! explains it): what the user writes ([`ConfigSpec`]), how it is checked, and the compiled
//! form the extractor runs ([`Plan`]).

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::error::ConfigError;
use crate::select::{FieldSel, PartSel};
use crate::time::secs_to_ns;
use crate::toml_location::{locate, parse_error};

/// Where a stream's time comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum TimeSource {
    /// The log (receive) time the recorder stored (the default).
    #[default]
    Log,
    /// The message's `header.stamp` (sensor time).
    Header,
}

impl TimeSource {
    /// `log` or `header`.
    pub fn as_str(self) -> &'static str {
        match self {
            TimeSource::Log => "log",
            TimeSource::Header => "header",
        }
    }
}

/// What to do with one kind of bad data.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Policy {
    /// Stop with an error naming the file, topic and time.
    Error,
    /// Drop what is affected (a frame, a message, an episode, a log) and count it in the report.
    Skip,
}

/// Encoded image format of a camera feature.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ImageFormat {
    /// PNG, lossless (the default).
    #[default]
    Png,
    /// JPEG at `quality`.
    Jpeg,
}

impl ImageFormat {
    /// `png` or `jpeg`.
    pub fn as_str(self) -> &'static str {
        match self {
            ImageFormat::Png => "png",
            ImageFormat::Jpeg => "jpeg",
        }
    }
}

/// PNG compression effort.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PngCompression {
    /// Fastest (the default: the codec is the cost of a conversion).
    #[default]
    Fast,
    /// zlib's default level.
    Default,
    /// Smallest files, slowest.
    Best,
}

/// How an action is derived from the state.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Derive {
    /// `a[t] = s[t+1]`.
    Next,
    /// `a[t] = s[t+1] − s[t]`.
    Delta,
}

/// When a marker message starts a new episode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum MarkerWhen {
    /// Every message on the marker topic starts an episode (the default).
    #[default]
    Every,
    /// Only a message whose content differs from the previous marker message (e.g. a task
    /// topic that republishes the same prompt every second).
    Change,
}

fn default_fps() -> u32 {
    10
}
fn default_max_age() -> f64 {
    0.25
}
fn default_reorder_window() -> f64 {
    0.5
}
fn default_task_field() -> String {
    "data".into()
}
fn default_min_frames() -> usize {
    1
}
fn default_quality() -> u8 {
    90
}
fn default_batch() -> usize {
    32
}

/// The whole config as written (`deny_unknown_fields` everywhere: a typo is an error).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ConfigSpec {
    /// Frames per second: the grid step, and the `fps` of the dataset (default 10).
    #[serde(default = "default_fps")]
    pub fps: u32,
    /// Frame times and stream defaults.
    #[serde(default)]
    pub sync: SyncSpec,
    /// Where each episode's task prompt comes from.
    pub task: TaskSpec,
    /// Cameras, each becoming `observation.images.<name>`.
    #[serde(default)]
    pub cameras: Vec<CameraSpec>,
    /// `observation.state`.
    pub state: StateSpec,
    /// `action`.
    pub action: ActionSpec,
    /// How a log is cut into episodes.
    #[serde(default)]
    pub episodes: EpisodesSpec,
    /// What to do with each kind of bad data.
    #[serde(default)]
    pub on_error: OnErrorSpec,
    /// Image work in parallel.
    #[serde(default)]
    pub images: ImagesSpec,
    /// `[chunk]`: also build the training chunk dataset once the frame dataset is written.
    #[serde(default)]
    pub chunk: Option<ChunkSpec>,
}

/// `[chunk]`: the chunk dataset `convert` builds after the frame dataset (docs/chunk-dataset.md).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ChunkSpec {
    /// Where to write it; relative paths are relative to the frame dataset's parent folder.
    /// Default: `<output>-chunks` beside the frame dataset.
    #[serde(default)]
    pub output: Option<std::path::PathBuf>,
    /// Actions per chunk (default 50).
    #[serde(default = "default_horizon")]
    pub horizon: usize,
    /// State and action padding (default 32).
    #[serde(default = "default_max_dim")]
    pub max_dim: usize,
    /// Fraction of episodes held out for validation (default 0.1).
    #[serde(default = "default_val_fraction")]
    pub val_fraction: f64,
    /// Seed of the train/validation split (default 0).
    #[serde(default)]
    pub seed: u64,
}

fn default_horizon() -> usize {
    50
}

fn default_max_dim() -> usize {
    32
}

fn default_val_fraction() -> f64 {
    0.1
}

/// `[sync]`: frame times and the defaults of every stream.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SyncSpec {
    /// Frame times at this topic's messages instead of the fixed grid.
    #[serde(default)]
    pub reference: Option<String>,
    /// Time source of the reference topic (default: `time`).
    #[serde(default)]
    pub reference_time: Option<TimeSource>,
    /// Default time source of every stream.
    #[serde(default)]
    pub time: TimeSource,
    /// Default `max_age` of every stream, seconds (0.25).
    #[serde(default = "default_max_age")]
    pub max_age: f64,
    /// How far, in seconds, a `header` stamp may lag behind the log time (0.5): frames wait
    /// that long for late stamps, and a message later than that is `time_backwards`.
    #[serde(default = "default_reorder_window")]
    pub reorder_window: f64,
}

impl Default for SyncSpec {
    fn default() -> Self {
        SyncSpec {
            reference: None,
            reference_time: None,
            time: TimeSource::Log,
            max_age: default_max_age(),
            reorder_window: default_reorder_window(),
        }
    }
}

/// `[task]`: the prompt, tried in this order: `topic`, `metadata_key`, `files`, `text`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TaskSpec {
    /// A string topic (`std_msgs/String`); the latest message at or before the episode's
    /// first frame, else the first one in the episode.
    #[serde(default)]
    pub topic: Option<String>,
    /// The string field of `topic` (default `data`).
    #[serde(default = "default_task_field")]
    pub field: String,
    /// A key of the log's metadata (MCAP metadata records, ROS2 `custom_data`).
    #[serde(default)]
    pub metadata_key: Option<String>,
    /// Only this MCAP metadata record (by name); default any.
    #[serde(default)]
    pub metadata_record: Option<String>,
    /// Texts by log path glob, first match wins.
    #[serde(default)]
    pub files: Vec<TaskFileSpec>,
    /// The text when nothing else gives one.
    #[serde(default)]
    pub text: Option<String>,
}

/// `[[task.files]]`: a text for logs whose path matches a glob.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TaskFileSpec {
    /// Matched against the whole path when it contains `/`, else against the last component.
    pub glob: String,
    /// The task text.
    pub text: String,
}

/// `[[cameras]]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraSpec {
    /// Feature name: `observation.images.<name>`.
    pub name: String,
    /// A `sensor_msgs/Image` or `sensor_msgs/CompressedImage` topic.
    pub topic: String,
    /// Resize with openpi's `resize_with_pad` to this size (aspect kept, centred, black
    /// padding); default: keep the size of the log.
    #[serde(default)]
    pub resize: Option<SizeSpec>,
    /// Output encoding.
    #[serde(default)]
    pub format: ImageFormat,
    /// JPEG quality 1–100 (default 90); only with `format = "jpeg"`.
    #[serde(default)]
    pub quality: Option<u8>,
    /// PNG compression; only with `format = "png"`.
    #[serde(default)]
    pub png_compression: Option<PngCompression>,
    /// Time source (default `sync.time`).
    #[serde(default)]
    pub time: Option<TimeSource>,
    /// Seconds (default `sync.max_age`).
    #[serde(default)]
    pub max_age: Option<f64>,
}

/// An image size.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SizeSpec {
    /// Pixels.
    pub width: u32,
    /// Pixels.
    pub height: u32,
}

/// `[state]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StateSpec {
    /// Concatenated in this order.
    pub parts: Vec<PartSpec>,
}

/// `[action]`: either `derive` or `parts`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ActionSpec {
    /// Derive from the state.
    #[serde(default)]
    pub derive: Option<Derive>,
    /// Names of a derived action's dimensions (default: the state's, with `.delta` for
    /// `delta`).
    #[serde(default)]
    pub names: Option<Vec<String>>,
    /// From topics (as-of), concatenated in this order.
    #[serde(default)]
    pub parts: Vec<PartSpec>,
}

/// One piece of the state or action vector, from one topic.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PartSpec {
    /// The topic.
    pub topic: String,
    /// Field paths: `gripper`, `pose.position.x`, `position[2]`, `joint_delta[0:7]`.
    #[serde(default)]
    pub fields: Option<Vec<String>>,
    /// Joint names, picked from the `name` array, in this order.
    #[serde(default)]
    pub joints: Option<Vec<String>>,
    /// With `joints`: the array field (`position`, `velocity`, `effort`); default `position`.
    #[serde(default)]
    pub field: Option<String>,
    /// Dimension names (default from the paths or joints).
    #[serde(default)]
    pub names: Option<Vec<String>>,
    /// Time source (default `sync.time`).
    #[serde(default)]
    pub time: Option<TimeSource>,
    /// Seconds (default `sync.max_age`).
    #[serde(default)]
    pub max_age: Option<f64>,
    /// Linear interpolation between the messages around the frame time instead of as-of.
    #[serde(default)]
    pub interpolate: bool,
}

/// `[episodes]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EpisodesSpec {
    /// A message on this topic starts a new episode.
    #[serde(default)]
    pub marker: Option<String>,
    /// Which marker messages cut.
    #[serde(default)]
    pub marker_when: MarkerWhen,
    /// With `marker_when = "change"`: compare this field (default: the whole payload).
    #[serde(default)]
    pub marker_field: Option<String>,
    /// A silence longer than this (seconds, log time) on the gap topics cuts an episode.
    #[serde(default)]
    pub max_gap: Option<f64>,
    /// The topics whose silence counts (default: every topic the config reads).
    #[serde(default)]
    pub gap_topics: Option<Vec<String>>,
    /// Fewer complete frames than this make an empty episode (default 1).
    #[serde(default = "default_min_frames")]
    pub min_frames: usize,
}

impl Default for EpisodesSpec {
    fn default() -> Self {
        EpisodesSpec {
            marker: None,
            marker_when: MarkerWhen::Every,
            marker_field: None,
            max_gap: None,
            gap_topics: None,
            min_frames: default_min_frames(),
        }
    }
}

fn skip() -> Policy {
    Policy::Skip
}
fn error() -> Policy {
    Policy::Error
}

/// `[on_error]`: one policy per kind of bad data.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OnErrorSpec {
    /// A frame whose stream is older than `max_age` (default `skip`: DESIGN §3 drops and
    /// counts such frames).
    #[serde(default = "skip")]
    pub stale: Policy,
    /// An image that does not decode or whose size does not match its data (default `error`).
    #[serde(default = "error")]
    pub corrupt_image: Policy,
    /// NaN or ±inf in a state or action dimension (default `error`).
    #[serde(default = "error")]
    pub non_finite: Policy,
    /// A message that lacks configured elements (short array, missing joint) (default `error`).
    #[serde(default = "error")]
    pub length_change: Policy,
    /// A stream time earlier than frames already made (default `error`).
    #[serde(default = "error")]
    pub time_backwards: Policy,
    /// An episode without enough complete frames (default `error`).
    #[serde(default = "error")]
    pub empty_episode: Policy,
    /// A configured topic missing from a log (default `error`; `skip` skips the log).
    #[serde(default = "error")]
    pub missing_topic: Policy,
    /// No task text for an episode (default `error`).
    #[serde(default = "error")]
    pub missing_task: Policy,
}

impl Default for OnErrorSpec {
    fn default() -> Self {
        OnErrorSpec {
            stale: Policy::Skip,
            corrupt_image: Policy::Error,
            non_finite: Policy::Error,
            length_change: Policy::Error,
            time_backwards: Policy::Error,
            empty_episode: Policy::Error,
            missing_topic: Policy::Error,
            missing_task: Policy::Error,
        }
    }
}

/// `[images]`: how image work is scheduled (it does not change the output).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ImagesSpec {
    /// Frames whose images are decoded, resized and encoded together in parallel (32): the
    /// bound on raw images held at once.
    #[serde(default = "default_batch")]
    pub batch_frames: usize,
}

impl Default for ImagesSpec {
    fn default() -> Self {
        ImagesSpec {
            batch_frames: default_batch(),
        }
    }
}

// ---------------------------------------------------------------------------------------
// The compiled plan.

/// What a stream feeds.
#[derive(Debug, Clone)]
pub(crate) enum StreamKind {
    /// `cameras[i]`.
    Camera(usize),
    /// A state or action part.
    Vector(PartSel),
}

/// One sampled stream: a camera or a state/action part.
#[derive(Debug, Clone)]
pub(crate) struct StreamPlan {
    /// `camera main`, `state.parts[0]`, `action.parts[1]` (reports and errors).
    pub role: String,
    pub topic: String,
    pub time: TimeSource,
    pub max_age_ns: u64,
    pub interpolate: bool,
    pub kind: StreamKind,
    /// Names of its dimensions (vector parts).
    pub names: Vec<String>,
}

/// A camera's output.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraPlan {
    /// Feature name (`main`).
    pub name: String,
    /// `observation.images.<name>`.
    pub key: String,
    /// The topic.
    pub topic: String,
    /// Output size when resized.
    pub resize: Option<(u32, u32)>,
    /// Output format and parameters.
    pub output: crate::image::OutputFormat,
}

#[derive(Debug, Clone)]
pub(crate) enum ActionPlan {
    Derive(Derive),
    /// Stream indexes.
    Parts(Vec<usize>),
}

#[derive(Debug, Clone)]
pub(crate) struct TaskFile {
    pub pattern: glob::Pattern,
    pub whole_path: bool,
    pub text: String,
}

/// The config compiled: durations in ns, paths parsed, names resolved.
#[derive(Debug, Clone)]
pub(crate) struct Plan {
    pub fps: u32,
    pub streams: Vec<StreamPlan>,
    pub cameras: Vec<CameraPlan>,
    pub state_parts: Vec<usize>,
    pub action: ActionPlan,
    pub state_names: Vec<String>,
    pub action_names: Vec<String>,
    pub reference: Option<(String, TimeSource)>,
    pub reorder_window_ns: u64,
    pub task_files: Vec<TaskFile>,
    pub max_gap_ns: Option<u64>,
    pub batch_frames: usize,
}

/// A loaded, validated convert config.
#[derive(Debug, Clone)]
pub struct ConvertConfig {
    spec: ConfigSpec,
    pub(crate) plan: Plan,
}

/// One output feature, as the dataset writer needs it before any log is read.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FeatureSpec {
    /// `observation.state`, `action`, `observation.images.<name>`.
    pub key: String,
    /// `float32` or `image`.
    pub dtype: String,
    /// `[dim]` for vectors; `[height, width, 3]` for images (empty when the size is only
    /// known from the log, i.e. a camera without `resize`).
    pub shape: Vec<usize>,
    /// Dimension names for vectors; `["height", "width", "channels"]` for images.
    pub names: Vec<String>,
    /// Images: `png` or `jpeg`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub image_format: Option<ImageFormat>,
}

/// Every output feature plus the fps, in a stable order: state, action, cameras.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Features {
    /// Frames per second.
    pub fps: u32,
    /// The features.
    pub features: Vec<FeatureSpec>,
}

impl Features {
    /// The `features` object of LeRobot's `meta/info.json` for these features (the writer adds
    /// `timestamp`, `frame_index` and the other bookkeeping columns). Cameras without a fixed
    /// size have no `shape` here.
    pub fn to_lerobot_json(&self) -> serde_json::Value {
        let mut map = serde_json::Map::new();
        for f in &self.features {
            let mut o = serde_json::Map::new();
            o.insert("dtype".into(), f.dtype.clone().into());
            if !f.shape.is_empty() {
                o.insert("shape".into(), f.shape.clone().into());
            }
            o.insert("names".into(), f.names.clone().into());
            map.insert(f.key.clone(), o.into());
        }
        map.into()
    }
}

impl ConvertConfig {
    /// Parses and validates TOML text; `source_name` is what errors call it (a path).
    pub fn from_toml_str(text: &str, source_name: &str) -> Result<ConvertConfig, ConfigError> {
        let spec: ConfigSpec =
            toml::from_str(text).map_err(|e| parse_error(text, source_name, &e))?;
        Self::build(spec, source_name, Some(text))
    }

    /// Reads and validates a TOML file.
    pub fn load(path: &Path) -> Result<ConvertConfig, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        Self::from_toml_str(&text, &path.display().to_string())
    }

    /// Validates a config built in code (errors carry no line).
    pub fn from_spec(spec: ConfigSpec) -> Result<ConvertConfig, ConfigError> {
        Self::build(spec, "<config>", None)
    }

    fn build(
        spec: ConfigSpec,
        source_name: &str,
        text: Option<&str>,
    ) -> Result<ConvertConfig, ConfigError> {
        let plan = compile(&spec).map_err(|(key, message)| ConfigError::Invalid {
            source_name: source_name.to_owned(),
            line: text.map(|t| locate(t, &key)).unwrap_or(0),
            key,
            message,
        })?;
        Ok(ConvertConfig { spec, plan })
    }

    /// The config as written (with defaults filled in).
    pub fn spec(&self) -> &ConfigSpec {
        &self.spec
    }

    /// Frames per second of the dataset.
    pub fn fps(&self) -> u32 {
        self.plan.fps
    }

    /// Names of the `observation.state` dimensions.
    pub fn state_names(&self) -> &[String] {
        &self.plan.state_names
    }

    /// Names of the `action` dimensions.
    pub fn action_names(&self) -> &[String] {
        &self.plan.action_names
    }

    /// The cameras, in config order (the order of [`Episode::images`](crate::Episode::images)).
    pub fn cameras(&self) -> &[CameraPlan] {
        &self.plan.cameras
    }

    /// The output features, known before any log is read.
    pub fn features(&self) -> Features {
        let vector = |key: &str, names: &[String]| FeatureSpec {
            key: key.into(),
            dtype: "float32".into(),
            shape: vec![names.len()],
            names: names.to_vec(),
            image_format: None,
        };
        let mut features = vec![
            vector("observation.state", &self.plan.state_names),
            vector("action", &self.plan.action_names),
        ];
        for c in &self.plan.cameras {
            features.push(FeatureSpec {
                key: c.key.clone(),
                dtype: "image".into(),
                shape: c
                    .resize
                    .map(|(w, h)| vec![h as usize, w as usize, 3])
                    .unwrap_or_default(),
                names: vec!["height".into(), "width".into(), "channels".into()],
                image_format: Some(c.output.format()),
            });
        }
        Features {
            fps: self.plan.fps,
            features,
        }
    }
}

type Invalid = (String, String);

fn invalid(key: impl Into<String>, message: impl Into<String>) -> Invalid {
    (key.into(), message.into())
}

/// Seconds bounded to (0, a day] (or [0, a day] when zero is allowed).
fn check_secs(key: &str, v: f64, zero_ok: bool) -> Result<u64, Invalid> {
    let ok = v.is_finite() && v <= 86_400.0 && if zero_ok { v >= 0.0 } else { v > 0.0 };
    if !ok {
        return Err(invalid(
            key,
            format!(
                "{v} is not a duration in seconds: expected {} and at most 86400",
                if zero_ok { "≥ 0" } else { "> 0" }
            ),
        ));
    }
    Ok(secs_to_ns(v))
}

fn check_topic(key: &str, topic: &str) -> Result<(), Invalid> {
    if topic.trim().is_empty() {
        return Err(invalid(key, "a topic name must not be empty"));
    }
    Ok(())
}

fn compile(spec: &ConfigSpec) -> Result<Plan, Invalid> {
    if spec.fps == 0 || spec.fps > 1000 {
        return Err(invalid(
            "fps",
            format!("{} frames per second: expected 1 to 1000", spec.fps),
        ));
    }
    let default_age = check_secs("sync.max_age", spec.sync.max_age, false)?;
    let reorder_window_ns = check_secs("sync.reorder_window", spec.sync.reorder_window, true)?;
    let reference = match &spec.sync.reference {
        Some(t) => {
            check_topic("sync.reference", t)?;
            Some((
                t.clone(),
                spec.sync.reference_time.unwrap_or(spec.sync.time),
            ))
        }
        None => {
            if spec.sync.reference_time.is_some() {
                return Err(invalid(
                    "sync.reference_time",
                    "only meaningful with `sync.reference`",
                ));
            }
            None
        }
    };

    // Task sources.
    let t = &spec.task;
    if t.topic.is_none() && t.metadata_key.is_none() && t.files.is_empty() && t.text.is_none() {
        return Err(invalid(
            "task",
            "no task source: give at least one of `topic`, `metadata_key`, `files` or `text`",
        ));
    }
    if let Some(topic) = &t.topic {
        check_topic("task.topic", topic)?;
    }
    crate::select::check_path_syntax(&t.field).map_err(|m| invalid("task.field", m))?;
    if t.metadata_record.is_some() && t.metadata_key.is_none() {
        return Err(invalid(
            "task.metadata_record",
            "only meaningful with `task.metadata_key`",
        ));
    }
    if matches!(&t.text, Some(s) if s.trim().is_empty()) {
        return Err(invalid("task.text", "the task text must not be empty"));
    }
    let mut task_files = Vec::new();
    for (i, f) in t.files.iter().enumerate() {
        let pattern = glob::Pattern::new(&f.glob)
            .map_err(|e| invalid(format!("task.files[{i}].glob"), format!("not a glob: {e}")))?;
        if f.text.trim().is_empty() {
            return Err(invalid(
                format!("task.files[{i}].text"),
                "the task text must not be empty",
            ));
        }
        task_files.push(TaskFile {
            pattern,
            whole_path: f.glob.contains('/'),
            text: f.text.clone(),
        });
    }

    let mut streams = Vec::new();
    // Cameras.
    let mut cameras = Vec::new();
    for (i, c) in spec.cameras.iter().enumerate() {
        let key = |k: &str| format!("cameras[{i}].{k}");
        if c.name.is_empty()
            || !c
                .name
                .bytes()
                .all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-')
        {
            return Err(invalid(
                key("name"),
                format!(
                    "`{}` is not a camera name: expected letters, digits, `_` or `-` (it becomes \
                     the feature `observation.images.<name>`)",
                    c.name
                ),
            ));
        }
        if spec.cameras[..i].iter().any(|o| o.name == c.name) {
            return Err(invalid(
                key("name"),
                format!("camera `{}` is defined twice", c.name),
            ));
        }
        check_topic(&key("topic"), &c.topic)?;
        let resize = match c.resize {
            Some(SizeSpec { width, height }) => {
                for (k, v) in [("resize.width", width), ("resize.height", height)] {
                    if v == 0 || v > 8192 {
                        return Err(invalid(key(k), format!("{v} pixels: expected 1 to 8192")));
                    }
                }
                Some((width, height))
            }
            None => None,
        };
        let output = match c.format {
            ImageFormat::Png => {
                if c.quality.is_some() {
                    return Err(invalid(
                        key("quality"),
                        "`quality` applies to `format = \"jpeg\"` only (PNG is lossless; see \
                         `png_compression`)",
                    ));
                }
                crate::image::OutputFormat::Png(c.png_compression.unwrap_or_default())
            }
            ImageFormat::Jpeg => {
                if c.png_compression.is_some() {
                    return Err(invalid(
                        key("png_compression"),
                        "`png_compression` applies to `format = \"png\"` only",
                    ));
                }
                let q = c.quality.unwrap_or_else(default_quality);
                if !(1..=100).contains(&q) {
                    return Err(invalid(key("quality"), format!("{q}: expected 1 to 100")));
                }
                crate::image::OutputFormat::Jpeg(q)
            }
        };
        let max_age_ns = match c.max_age {
            Some(a) => check_secs(&key("max_age"), a, false)?,
            None => default_age,
        };
        streams.push(StreamPlan {
            role: format!("camera {}", c.name),
            topic: c.topic.clone(),
            time: c.time.unwrap_or(spec.sync.time),
            max_age_ns,
            interpolate: false,
            kind: StreamKind::Camera(i),
            names: Vec::new(),
        });
        cameras.push(CameraPlan {
            name: c.name.clone(),
            key: format!("observation.images.{}", c.name),
            topic: c.topic.clone(),
            resize,
            output,
        });
    }

    // State.
    if spec.state.parts.is_empty() {
        return Err(invalid(
            "state.parts",
            "the state needs at least one part ([[state.parts]] with a topic and fields or joints)",
        ));
    }
    let mut state_parts = Vec::new();
    let mut state_names = Vec::new();
    for (i, p) in spec.state.parts.iter().enumerate() {
        let (plan, names) = compile_part(p, &format!("state.parts[{i}]"), spec, default_age)?;
        state_parts.push(streams.len());
        state_names.extend(names);
        streams.push(plan);
    }
    check_unique_names("state", &state_names, &spec.state.parts, "state.parts")?;

    // Action.
    let a = &spec.action;
    let (action, action_names) = match (a.derive, a.parts.is_empty()) {
        (Some(_), false) => {
            return Err(invalid(
                "action.derive",
                "give either `derive` or `[[action.parts]]`, not both",
            ))
        }
        (None, true) => {
            return Err(invalid(
                "action",
                "no action: give `derive = \"next\"` or `\"delta\"`, or [[action.parts]] from a \
                 command topic",
            ))
        }
        (Some(d), true) => {
            let names = match &a.names {
                Some(n) => {
                    if n.len() != state_names.len() {
                        return Err(invalid(
                            "action.names",
                            format!(
                                "{} names for a derived action of {} dimensions (the state's)",
                                n.len(),
                                state_names.len()
                            ),
                        ));
                    }
                    n.clone()
                }
                None => match d {
                    Derive::Next => state_names.clone(),
                    Derive::Delta => state_names.iter().map(|n| format!("{n}.delta")).collect(),
                },
            };
            (ActionPlan::Derive(d), names)
        }
        (None, false) => {
            if a.names.is_some() {
                return Err(invalid(
                    "action.names",
                    "with [[action.parts]], name the dimensions in each part's `names`",
                ));
            }
            let mut idx = Vec::new();
            let mut names = Vec::new();
            for (i, p) in a.parts.iter().enumerate() {
                let (plan, n) = compile_part(p, &format!("action.parts[{i}]"), spec, default_age)?;
                idx.push(streams.len());
                names.extend(n);
                streams.push(plan);
            }
            (ActionPlan::Parts(idx), names)
        }
    };
    if matches!(action, ActionPlan::Derive(_)) {
        let mut seen = std::collections::HashSet::new();
        if let Some(dup) = action_names.iter().find(|n| !seen.insert(*n)) {
            return Err(invalid(
                "action.names",
                format!("the name `{dup}` is used twice"),
            ));
        }
    } else {
        check_unique_names("action", &action_names, &a.parts, "action.parts")?;
    }

    // Episodes.
    let e = &spec.episodes;
    if let Some(m) = &e.marker {
        check_topic("episodes.marker", m)?;
    } else {
        if e.marker_when != MarkerWhen::Every {
            return Err(invalid(
                "episodes.marker_when",
                "only meaningful with `episodes.marker`",
            ));
        }
        if e.marker_field.is_some() {
            return Err(invalid(
                "episodes.marker_field",
                "only meaningful with `episodes.marker`",
            ));
        }
    }
    if let Some(f) = &e.marker_field {
        if e.marker_when != MarkerWhen::Change {
            return Err(invalid(
                "episodes.marker_field",
                "only meaningful with `marker_when = \"change\"`",
            ));
        }
        crate::select::check_path_syntax(f).map_err(|m| invalid("episodes.marker_field", m))?;
    }
    let max_gap_ns = match e.max_gap {
        Some(g) => Some(check_secs("episodes.max_gap", g, false)?),
        None => {
            if e.gap_topics.is_some() {
                return Err(invalid(
                    "episodes.gap_topics",
                    "only meaningful with `episodes.max_gap`",
                ));
            }
            None
        }
    };
    if let Some(topics) = &e.gap_topics {
        if topics.is_empty() {
            return Err(invalid(
                "episodes.gap_topics",
                "an empty list: omit the key to use every topic the config reads",
            ));
        }
        for (i, t) in topics.iter().enumerate() {
            check_topic(&format!("episodes.gap_topics[{i}]"), t)?;
        }
    }
    if e.min_frames == 0 {
        return Err(invalid("episodes.min_frames", "0: expected at least 1"));
    }
    if spec.images.batch_frames == 0 || spec.images.batch_frames > 4096 {
        return Err(invalid(
            "images.batch_frames",
            format!("{}: expected 1 to 4096", spec.images.batch_frames),
        ));
    }

    Ok(Plan {
        fps: spec.fps,
        streams,
        cameras,
        state_parts,
        action,
        state_names,
        action_names,
        reference,
        reorder_window_ns,
        task_files,
        max_gap_ns,
        batch_frames: spec.images.batch_frames,
    })
}

fn compile_part(
    p: &PartSpec,
    key: &str,
    spec: &ConfigSpec,
    default_age: u64,
) -> Result<(StreamPlan, Vec<String>), Invalid> {
    let k = |s: &str| format!("{key}.{s}");
    check_topic(&k("topic"), &p.topic)?;
    let sel = match (&p.fields, &p.joints) {
        (Some(_), Some(_)) => {
            return Err(invalid(
                k("joints"),
                "give either `fields` or `joints`, not both (use two parts for both)",
            ))
        }
        (None, None) => return Err(invalid(
            key,
            "a part needs `fields = [...]` (field paths) or `joints = [...]` (JointState names)",
        )),
        (Some(fields), None) => {
            if p.field.is_some() {
                return Err(invalid(
                    k("field"),
                    "`field` goes with `joints`; with `fields`, write full paths",
                ));
            }
            if fields.is_empty() {
                return Err(invalid(k("fields"), "an empty list"));
            }
            let mut sels = Vec::new();
            for (i, f) in fields.iter().enumerate() {
                sels.push(
                    FieldSel::parse(f).map_err(|m| invalid(format!("{key}.fields[{i}]"), m))?,
                );
            }
            PartSel::Fields(sels)
        }
        (None, Some(joints)) => {
            if joints.is_empty() {
                return Err(invalid(k("joints"), "an empty list"));
            }
            for (i, j) in joints.iter().enumerate() {
                if j.is_empty() {
                    return Err(invalid(format!("{key}.joints[{i}]"), "an empty joint name"));
                }
                if joints[..i].contains(j) {
                    return Err(invalid(
                        format!("{key}.joints[{i}]"),
                        format!("joint `{j}` is listed twice"),
                    ));
                }
            }
            let field = p.field.clone().unwrap_or_else(|| "position".into());
            crate::select::check_path_syntax(&field).map_err(|m| invalid(k("field"), m))?;
            PartSel::Joints {
                joints: joints.clone(),
                field,
            }
        }
    };
    let names = match &p.names {
        Some(n) => {
            if n.len() != sel.dim() {
                return Err(invalid(
                    k("names"),
                    format!(
                        "{} names for {} dimensions (the fields/joints select {})",
                        n.len(),
                        sel.dim(),
                        sel.dim()
                    ),
                ));
            }
            if let Some(i) = n.iter().position(|s| s.is_empty()) {
                return Err(invalid(format!("{key}.names[{i}]"), "an empty name"));
            }
            n.clone()
        }
        None => sel.default_names(),
    };
    let max_age_ns = match p.max_age {
        Some(a) => check_secs(&k("max_age"), a, false)?,
        None => default_age,
    };
    Ok((
        StreamPlan {
            role: key.to_owned(),
            topic: p.topic.clone(),
            time: p.time.unwrap_or(spec.sync.time),
            max_age_ns,
            interpolate: p.interpolate,
            kind: StreamKind::Vector(sel),
            names: names.clone(),
        },
        names,
    ))
}

/// Names become info.json `names` and column meanings: they must be unique in a vector.
fn check_unique_names(
    what: &str,
    names: &[String],
    parts: &[PartSpec],
    parts_key: &str,
) -> Result<(), Invalid> {
    let mut seen = std::collections::HashMap::new();
    // Which part each dimension comes from, for the key of the error.
    let mut owner = Vec::new();
    for (i, p) in parts.iter().enumerate() {
        let dim = match (&p.fields, &p.joints) {
            (Some(f), _) => f
                .iter()
                .map(|s| FieldSel::parse(s).map(|f| f.dim()).unwrap_or(1))
                .sum(),
            (_, Some(j)) => j.len(),
            _ => 0,
        };
        owner.extend(std::iter::repeat_n(i, dim));
    }
    for (d, n) in names.iter().enumerate() {
        if let Some(prev) = seen.insert(n.as_str(), d) {
            let part = owner.get(d).copied().unwrap_or(0);
            return Err(invalid(
                format!("{parts_key}[{part}]"),
                format!(
                    "{what} dimensions {prev} and {d} are both named `{n}`; give the parts \
                     distinct `names`"
                ),
            ));
        }
    }
    Ok(())
}
