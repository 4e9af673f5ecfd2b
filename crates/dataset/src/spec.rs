//! What a dataset holds (its features) and what one episode hands the writer.

use std::collections::BTreeMap;

use bytes::Bytes;

use crate::error::{Error, Result};

/// Feature key of the robot state, as LeRobot and openpi name it.
pub const STATE_KEY: &str = "observation.state";
/// Feature key of the action.
pub const ACTION_KEY: &str = "action";
/// Prefix of every camera feature key.
pub const IMAGE_KEY_PREFIX: &str = "observation.images.";

/// A float32 vector feature (`observation.state`, `action`, or an extra one).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct VectorFeature {
    /// Column name, e.g. `observation.state`.
    pub key: String,
    /// One name per dimension (joint names); the dimension is `names.len()`.
    pub names: Vec<String>,
}

impl VectorFeature {
    /// `observation.state` with the given dimension names.
    pub fn state(names: impl IntoIterator<Item = impl Into<String>>) -> Self {
        Self::new(STATE_KEY, names)
    }

    /// `action` with the given dimension names.
    pub fn action(names: impl IntoIterator<Item = impl Into<String>>) -> Self {
        Self::new(ACTION_KEY, names)
    }

    /// Any vector feature.
    pub fn new(key: impl Into<String>, names: impl IntoIterator<Item = impl Into<String>>) -> Self {
        VectorFeature {
            key: key.into(),
            names: names.into_iter().map(Into::into).collect(),
        }
    }

    /// Number of dimensions.
    pub fn dim(&self) -> usize {
        self.names.len()
    }
}

/// How camera frames are encoded inside the Parquet files.
pub use quovla_image::ImageFormat;

/// A camera: an `image` feature (`struct{bytes, path}` per frame in the data files) or, with
/// [`video`](Self::video) set, a `video` feature (MP4 files under `videos/`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CameraFeature {
    /// Column name, `observation.images.<name>`.
    pub key: String,
    /// Frame height in pixels.
    pub height: u32,
    /// Frame width in pixels.
    pub width: u32,
    /// Channels (3 for RGB; LeRobot's stats assume 3).
    pub channels: u32,
    /// Encoding of the frames the caller hands in (image features).
    pub image_format: ImageFormat,
    /// Stored as video, compressed with these settings: the caller hands in packed RGB8
    /// frames (`height × width × 3` bytes each) or an already compressed
    /// [`Episode::videos`] segment.
    pub video: Option<quovla_video::EncodeSettings>,
}

impl CameraFeature {
    /// An RGB camera `observation.images.<name>`.
    pub fn rgb(name: &str, height: u32, width: u32, image_format: ImageFormat) -> Self {
        CameraFeature {
            key: format!("{IMAGE_KEY_PREFIX}{name}"),
            height,
            width,
            channels: 3,
            image_format,
            video: None,
        }
    }

    /// An RGB camera `observation.images.<name>` stored as video.
    pub fn video(
        name: &str,
        height: u32,
        width: u32,
        settings: quovla_video::EncodeSettings,
    ) -> Self {
        CameraFeature {
            video: Some(settings),
            ..Self::rgb(name, height, width, ImageFormat::Png)
        }
    }

    /// Bytes of one packed RGB8 frame.
    pub fn rgb_frame_bytes(&self) -> usize {
        self.height as usize * self.width as usize * 3
    }
}

/// The features of a dataset, fixed when it is created.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DatasetSpec {
    /// Frame rate; timestamps are expected on its grid (LeRobot checks `delta_timestamps` against it).
    pub fps: u32,
    /// Free-form robot name for `info.json` (`null` when unknown).
    pub robot_type: Option<String>,
    /// The `observation.state` feature, if any.
    pub state: Option<VectorFeature>,
    /// The `action` feature, if any.
    pub action: Option<VectorFeature>,
    /// Further float32 vector features (e.g. `observation.environment_state`), in column order.
    pub extra: Vec<VectorFeature>,
    /// Cameras, in column order.
    pub cameras: Vec<CameraFeature>,
}

impl DatasetSpec {
    /// Vector features in column order: state, action, then the extras.
    pub fn vectors(&self) -> impl Iterator<Item = &VectorFeature> {
        self.state
            .iter()
            .chain(self.action.iter())
            .chain(self.extra.iter())
    }

    /// Checks keys and sizes; called by the writer before anything is written.
    pub fn validate(&self) -> Result<()> {
        if self.fps == 0 {
            return Err(Error::Spec("fps must be positive".into()));
        }
        let mut seen = std::collections::BTreeSet::new();
        for reserved in crate::layout::DEFAULT_FEATURE_KEYS {
            seen.insert(reserved.to_string());
        }
        let keys = self
            .vectors()
            .map(|v| (v.key.as_str(), v.dim() == 0))
            .chain(self.cameras.iter().map(|c| (c.key.as_str(), false)));
        for (key, empty) in keys {
            if key.is_empty() || key.contains('/') {
                // LeRobot refuses '/' in feature names: it flattens stats with '/'.
                return Err(Error::Spec(format!(
                    "feature key {key:?} must be non-empty and contain no '/'"
                )));
            }
            if !seen.insert(key.to_string()) {
                return Err(Error::Spec(format!(
                    "feature key {key:?} is used twice or is reserved"
                )));
            }
            if empty {
                return Err(Error::Spec(format!("vector feature {key:?} has no names")));
            }
        }
        if let Some(s) = &self.state {
            if s.key != STATE_KEY {
                return Err(Error::Spec(format!("state key must be {STATE_KEY:?}")));
            }
        }
        if let Some(a) = &self.action {
            if a.key != ACTION_KEY {
                return Err(Error::Spec(format!("action key must be {ACTION_KEY:?}")));
            }
        }
        for c in &self.cameras {
            if !c.key.starts_with(IMAGE_KEY_PREFIX) || c.key.len() == IMAGE_KEY_PREFIX.len() {
                return Err(Error::Spec(format!(
                    "camera key {:?} must be {IMAGE_KEY_PREFIX}<name>",
                    c.key
                )));
            }
            if c.height == 0 || c.width == 0 || c.channels == 0 {
                return Err(Error::Spec(format!("camera {:?} has a zero size", c.key)));
            }
            if c.video.is_some()
                && (!c.height.is_multiple_of(2) || !c.width.is_multiple_of(2) || c.channels != 3)
            {
                return Err(Error::Spec(format!(
                    "video camera {:?} is {}×{}×{}: 4:2:0 video needs an even width and height and 3 channels",
                    c.key, c.width, c.height, c.channels
                )));
            }
        }
        Ok(())
    }
}

/// One episode as the writer takes it: all frames, columns flattened row-major.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Episode {
    /// Language instruction (LeRobot's `task`).
    pub task: String,
    /// Seconds since the episode's first frame; `timestamps[0] == 0`, strictly increasing.
    pub timestamps: Vec<f32>,
    /// `frames × state.dim()` values, row-major; empty when the spec has no state.
    pub state: Vec<f32>,
    /// `frames × action.dim()` values, row-major; empty when the spec has no action.
    pub action: Vec<f32>,
    /// One `frames × dim` vector per `DatasetSpec::extra` feature, same order.
    pub extra: Vec<Vec<f32>>,
    /// Per camera (spec order), per frame: the encoded PNG or JPEG bytes; for a video camera
    /// packed RGB8 frames, or nothing when [`videos`](Self::videos) holds its segment.
    pub images: Vec<Vec<Bytes>>,
    /// Per camera (spec order; may be shorter, or `None`): a video camera's frames already
    /// compressed (merge copies them this way; otherwise the writer compresses `images`).
    pub videos: Vec<Option<quovla_video::Segment>>,
    /// Provenance (source log, start/end ns, ...); written to the episodes table as one
    /// JSON column `quovla/metadata`.
    pub metadata: BTreeMap<String, serde_json::Value>,
}

impl Episode {
    /// Number of frames.
    pub fn len(&self) -> usize {
        self.timestamps.len()
    }

    /// True when the episode has no frames (the writer rejects such episodes).
    pub fn is_empty(&self) -> bool {
        self.timestamps.is_empty()
    }
}

/// How the writer lays out files.
#[derive(Debug, Clone, PartialEq)]
pub struct WriteOptions {
    /// Replace an existing target (atomically: the old one is moved aside, then removed).
    pub overwrite: bool,
    /// Roll to a new data file once the current one would reach this size (MiB, LeRobot's
    /// `data_files_size_in_mb`, default 100). Fractions are allowed (tests use tiny limits).
    pub data_files_size_in_mb: f64,
    /// Files per `chunk-NNN` folder (LeRobot's `chunks_size`, default 1000).
    pub chunks_size: u32,
    /// Roll to a new video file once the current one plus the next episode would reach this
    /// size (MiB, LeRobot's `video_files_size_in_mb`, default 200).
    pub video_files_size_in_mb: f64,
}

impl Default for WriteOptions {
    fn default() -> Self {
        WriteOptions {
            overwrite: false,
            data_files_size_in_mb: crate::layout::DEFAULT_DATA_FILE_SIZE_IN_MB as f64,
            chunks_size: crate::layout::DEFAULT_CHUNK_SIZE,
            video_files_size_in_mb: crate::layout::DEFAULT_VIDEO_FILE_SIZE_IN_MB as f64,
        }
    }
}
