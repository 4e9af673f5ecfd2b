//! The config as written: every TOML table and key with its default, and the small enums
//! (time source, bad-data policy, derived action, marker cuts) the keys take.

use serde::{Deserialize, Serialize};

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

pub use quovla_image::{ImageFormat, PngCompression};

/// `format` of a camera: an image encoding per frame, or video.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum CameraFormat {
    /// PNG per frame, lossless (the default).
    #[default]
    Png,
    /// JPEG per frame at `quality`.
    Jpeg,
    /// MP4 video (LeRobot's `video` feature) with `codec`, `crf` and `gop`.
    Video,
}

/// `codec` of a video camera.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum VideoCodecSpec {
    /// AV1 (LeRobot's default; rav1e without its assembly encodes slowly: bench/README.md).
    Av1,
    /// H.264 (quovla's default: OpenH264 encodes ~100× faster than rav1e here).
    #[default]
    H264,
}

/// A video camera's compression, resolved from the config with its defaults.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct VideoOptions {
    /// The codec.
    pub codec: VideoCodecSpec,
    /// AV1: CRF 0–63 (default 30, LeRobot's); H.264: the fixed quantizer 0–51 (default 23).
    pub crf: u8,
    /// Frames between keyframes (default 2, LeRobot's `g`).
    pub gop: u32,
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
    pub format: CameraFormat,
    /// Video codec; only with `format = "video"`.
    #[serde(default)]
    pub codec: Option<VideoCodecSpec>,
    /// Video quality (AV1 CRF 0–63, H.264 QP 0–51); only with `format = "video"`.
    #[serde(default)]
    pub crf: Option<u8>,
    /// Frames between keyframes; only with `format = "video"`.
    #[serde(default)]
    pub gop: Option<u32>,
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
