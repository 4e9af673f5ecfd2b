//! What extraction produces: an in-memory [`Episode`] ready for the dataset writer, and the
//! [`SyncReport`] that says how it was made (DESIGN §3: frames kept, dropped and why, max age
//! seen).

use std::collections::BTreeMap;
use std::path::PathBuf;

use serde::Serialize;

/// One episode: synchronized frames of state, action and camera images.
#[derive(Debug, Clone, PartialEq)]
pub struct Episode {
    /// The log it came from, as given.
    pub source: PathBuf,
    /// Its index among the episodes the log was cut into (counting skipped ones, so it
    /// identifies the same stretch of the log whatever was skipped).
    pub index_in_source: usize,
    /// The task prompt.
    pub task: String,
    /// Frame times, ns since the Unix epoch, in the streams' common clock.
    pub frame_times_ns: Vec<u64>,
    /// Seconds from the first frame (grid frames: exactly `k / fps`; LeRobot's `timestamp`).
    pub timestamps: Vec<f32>,
    /// Row-major `len() × state_names.len()`.
    pub state: Vec<f32>,
    /// Row-major `len() × action_names.len()`.
    pub action: Vec<f32>,
    /// Names of the state dimensions.
    pub state_names: Vec<String>,
    /// Names of the action dimensions.
    pub action_names: Vec<String>,
    /// Feature keys of the cameras (`observation.images.main`), in config order.
    pub image_keys: Vec<String>,
    /// Per camera, per frame: the encoded PNG or JPEG.
    pub images: Vec<Vec<Vec<u8>>>,
    /// Per camera: `(width, height)` of every one of its frames (the log's first image of
    /// that camera fixes it; frames of another size are an error or dropped, per policy).
    pub image_sizes: Vec<Option<(u32, u32)>>,
    /// Start of the stretch of log this episode covers (log time, ns).
    pub start_ns: u64,
    /// End of that stretch: the log time of its last message read (ns).
    pub end_ns: u64,
}

impl Episode {
    /// Number of frames.
    pub fn len(&self) -> usize {
        self.frame_times_ns.len()
    }

    /// Whether it has no frames (never true for an episode extraction returns).
    pub fn is_empty(&self) -> bool {
        self.frame_times_ns.is_empty()
    }

    /// The state of frame `i`.
    pub fn state_row(&self, i: usize) -> Option<&[f32]> {
        let d = self.state_names.len();
        self.state.get(i * d..(i + 1) * d)
    }

    /// The action of frame `i`.
    pub fn action_row(&self, i: usize) -> Option<&[f32]> {
        let d = self.action_names.len();
        self.action.get(i * d..(i + 1) * d)
    }
}

/// How one episode was synchronized. Serializes to the JSON of the conversion's sync report.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SyncReport {
    /// The log.
    pub source: PathBuf,
    /// The episode's index in the log.
    pub episode: usize,
    /// Whether the episode was kept (`false`: skipped, see `skipped`).
    pub kept: bool,
    /// Why it was skipped (empty episode, no task).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub skipped: Option<String>,
    /// `grid` or `reference`.
    pub frame_times: &'static str,
    /// Span of the log it covers, log time ns.
    pub start_ns: u64,
    /// End of that span.
    pub end_ns: u64,
    /// The first grid time (the episode start: when every stream has had a message).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub sync_start_ns: Option<u64>,
    /// Frame times considered between the first and the last complete frame.
    pub frames_considered: usize,
    /// Frames in the episode.
    pub frames_kept: usize,
    /// Frames considered but dropped.
    pub frames_dropped: usize,
    /// Dropped frames by reason: `stale`, `corrupt_image`, `non_finite`, `length_change`,
    /// `no_next_state`, `last_frame` (each frame counted once, under its first reason).
    pub dropped: BTreeMap<String, usize>,
    /// Incomplete frame times before the first complete one (not counted as drops).
    pub leading: usize,
    /// Incomplete frame times after the last complete one (streams ending at different times).
    pub trailing: usize,
    /// Reference messages before the episode start.
    pub before_start: usize,
    /// Places where kept frames are not consecutive frame times (holes left by drops).
    pub holes: usize,
    /// The task prompt.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub task: Option<String>,
    /// Where it came from: `topic`, `metadata`, `files`, `text`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub task_source: Option<&'static str>,
    /// Other texts the task topic carried during the episode (the episode keeps `task`).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub other_tasks: Vec<String>,
    /// Per stream.
    pub streams: Vec<StreamReport>,
    /// The first dropped frames (at most 20), for a quick look.
    pub drops: Vec<DropRecord>,
}

/// One stream of an episode.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct StreamReport {
    /// `camera main`, `state.parts[0]`, `action.parts[0]`.
    pub name: String,
    /// Its topic.
    pub topic: String,
    /// `log` or `header`.
    pub time: &'static str,
    /// Its bound, ns.
    pub max_age_ns: u64,
    /// Whether it is interpolated.
    pub interpolate: bool,
    /// Messages it received in the episode.
    pub messages: u64,
    /// Messages whose values were unusable (`non_finite`, `length_change`), skipped.
    pub bad_messages: BTreeMap<String, u64>,
    /// Messages that arrived after frames at their time were made (skipped).
    pub late_messages: u64,
    /// Stream time of its first message in the episode.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub first_ns: Option<u64>,
    /// Stream time of its last message.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub last_ns: Option<u64>,
    /// The largest age of the message a kept frame used, ns.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub max_age_used_ns: Option<u64>,
    /// Mean age over kept frames, ns.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub mean_age_used_ns: Option<u64>,
    /// Frames (between the first and last complete frame) for which it was stale.
    pub stale_frames: usize,
}

/// A dropped frame.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct DropRecord {
    /// Frame time, ns.
    pub frame_ns: u64,
    /// The reason (`stale`, …).
    pub reason: &'static str,
    /// The stream at fault, if one.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub stream: Option<String>,
}

/// What extraction says about one episode.
// Moved once per episode: the size difference costs nothing worth a box.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone, PartialEq)]
pub enum EpisodeOutcome {
    /// An episode with its report.
    Kept(Episode, SyncReport),
    /// An episode skipped under an `on_error` = `skip` policy; the report says why.
    Skipped(SyncReport),
}

/// Everything extraction found in one log.
#[derive(Debug, Clone, PartialEq)]
pub struct LogExtraction {
    /// The log.
    pub source: PathBuf,
    /// The kept episodes, in log order.
    pub episodes: Vec<(Episode, SyncReport)>,
    /// Reports of skipped episodes.
    pub skipped: Vec<SyncReport>,
    /// Set when the whole log was skipped (`on_error.missing_topic = "skip"`): why.
    pub skipped_log: Option<String>,
}
