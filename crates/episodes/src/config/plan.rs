//! The compiled form the extractor runs: durations in ns, field paths parsed, names resolved,
//! every camera and state/action part a sampled stream.

use super::spec::{Derive, TimeSource};
use crate::select::PartSel;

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
    /// The topic it samples.
    pub topic: String,
    /// Where its message times come from.
    pub time: TimeSource,
    /// A frame whose message from it is older than this is stale.
    pub max_age_ns: u64,
    /// Interpolated between the messages around the frame time instead of as-of.
    pub interpolate: bool,
    /// A camera or a state/action part.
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
    /// Output format and parameters (raw RGB8 frames for a video camera).
    pub output: crate::image::OutputFormat,
    /// Compression of a video camera.
    pub video: Option<super::spec::VideoOptions>,
}

/// Where the action comes from.
#[derive(Debug, Clone)]
pub(crate) enum ActionPlan {
    /// From the next frame's state.
    Derive(Derive),
    /// Stream indexes.
    Parts(Vec<usize>),
}

/// `[[task.files]]` compiled.
#[derive(Debug, Clone)]
pub(crate) struct TaskFile {
    /// The glob.
    pub pattern: glob::Pattern,
    /// Matched against the whole path (the glob has a `/`), else the file name.
    pub whole_path: bool,
    /// The task text.
    pub text: String,
}

/// The config compiled: durations in ns, paths parsed, names resolved.
#[derive(Debug, Clone)]
pub(crate) struct Plan {
    /// Frames per second.
    pub fps: u32,
    /// Every sampled stream: cameras, then state parts, then action parts.
    pub streams: Vec<StreamPlan>,
    /// The cameras' outputs, in config order.
    pub cameras: Vec<CameraPlan>,
    /// The state parts' stream indexes, in concatenation order.
    pub state_parts: Vec<usize>,
    /// Where the action comes from.
    pub action: ActionPlan,
    /// Names of the state dimensions.
    pub state_names: Vec<String>,
    /// Names of the action dimensions.
    pub action_names: Vec<String>,
    /// The reference topic and its time source (frame times at its messages).
    pub reference: Option<(String, TimeSource)>,
    /// How long frames wait for late header stamps.
    pub reorder_window_ns: u64,
    /// The task file globs, in order.
    pub task_files: Vec<TaskFile>,
    /// A silence longer than this on the gap topics cuts an episode.
    pub max_gap_ns: Option<u64>,
    /// Frames whose images are processed together.
    pub batch_frames: usize,
}
