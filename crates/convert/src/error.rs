//! Why a conversion failed. Each variant names the log, the folder or the feature; the
//! underlying error is the [`source`](std::error::Error::source), not repeated in the
//! message.

use std::path::PathBuf;

/// Why a conversion failed.
#[derive(Debug, thiserror::Error)]
pub enum ConvertError {
    /// An input path does not exist or a folder could not be listed.
    #[error("{}: {what}", path.display())]
    Input {
        /// The input or folder.
        path: PathBuf,
        /// What was being done (`no such log or folder`, `reading`).
        what: &'static str,
        /// What the operating system said.
        #[source]
        source: std::io::Error,
    },
    /// The inputs hold no log.
    #[error("no logs (.mcap, .bag, ROS2 bag folders) found in the inputs")]
    NoLogs,
    /// `--shard` is not `K/N` with 1 ≤ K ≤ N.
    #[error("--shard {text:?}: {problem}")]
    Shard {
        /// What was given.
        text: String,
        /// What is wrong.
        problem: &'static str,
    },
    /// The config's features cannot be written as a dataset.
    #[error("{0}")]
    Features(String),
    /// The worker pool could not be started.
    #[error("starting worker threads")]
    Pool(#[source] rayon::ThreadPoolBuildError),
    /// A log could not be turned into episodes.
    #[error(transparent)]
    Episode(#[from] quovla_episodes::EpisodeError),
    /// A log's extraction thread ended without saying how.
    #[error("{}: the extraction thread stopped unexpectedly", .0.display())]
    ExtractionStopped(PathBuf),
    /// An episode of this log could not be written.
    #[error("{}: writing an episode", path.display())]
    Write {
        /// The log the episode came from.
        path: PathBuf,
        /// The writer's error.
        #[source]
        source: quovla_dataset::Error,
    },
    /// A camera without `resize` has frames of another size than the dataset's first frame
    /// of that camera fixed.
    #[error(
        "{}: episode {episode} (first frame at log time {first_frame_ns} ns): camera {camera} is {}×{}, \
         but the dataset's first frame of it was {}×{} (one size per camera: set `resize` for it in the config)",
        path.display(), got.0, got.1, expected.0, expected.1
    )]
    CameraSize {
        /// The log.
        path: PathBuf,
        /// The episode's index among the log's episodes.
        episode: usize,
        /// Its first frame's log time.
        first_frame_ns: u64,
        /// The camera's name.
        camera: String,
        /// `(width, height)` the first frame fixed.
        expected: (u32, u32),
        /// `(width, height)` of this episode's frames.
        got: (u32, u32),
    },
    /// No input gave an episode.
    #[error("no episode with a complete frame in any input; nothing to write (see the config's sync settings)")]
    NoEpisodes,
    /// The dataset could not be created, finished or read.
    #[error(transparent)]
    Dataset(#[from] quovla_dataset::Error),
    /// The chunk dataset the config asks for could not be built.
    #[error("building the chunk dataset {}", target.display())]
    Chunk {
        /// Its folder.
        target: PathBuf,
        /// The builder's error.
        #[source]
        source: quovla_dataset::ChunkError,
    },
}
