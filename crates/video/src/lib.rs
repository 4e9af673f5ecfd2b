//! Camera video for quovla's datasets: the MP4 files of LeRobot v3.0's `videos/` folder.
//!
//! - [`encode_segment`]: RGB frames of one episode → a [`Segment`] of compressed samples
//!   (AV1 by rav1e, or H.264 by OpenH264), one sample per frame, no reordering, a keyframe
//!   first and every [`EncodeSettings::gop`] frames.
//! - [`Mp4Writer`]: appends segments to one MP4 file (one video track, `moov` at the end,
//!   constant frame rate with presentation time exactly `i / fps`).
//! - [`VideoFile`]: opens an MP4 written by quovla or by LeRobot (ffmpeg, PyAV): its one video
//!   track's sample table, edit list and codec configuration; decodes the frames shown at given
//!   timestamps ([`VideoFile::frames_at`]), picking as LeRobot does the frame nearest to each
//!   timestamp within a tolerance.
//! - [`VideoFile::frame_units_at`] / [`decode_frame_unit`]: one frame with the samples it
//!   needs, decodable on its own (the chunk dataset's form of a video frame).
//! - [`rgb_to_yuv420`] / [`yuv420_to_rgb`]: BT.601 limited range, what ffmpeg assumes for
//!   untagged 8-bit video.
//!
//! The MP4 reader checks every box size, table length and sample range against the file
//! before it allocates or reads; damage is a [`VideoError`] naming the file, never a panic.

mod codec;
mod error;
mod frame_unit;
mod mp4;
mod segment;
mod yuv;

pub use codec::{Decoder, VideoCodec};
pub use error::VideoError;
pub use frame_unit::{
    check_frame_unit, decode_frame_unit, is_frame_unit, FRAME_UNIT_MAGIC, MAX_UNIT_SAMPLES,
};
pub use mp4::read::{Track, TrackSample, VideoFile};
pub use mp4::write::Mp4Writer;
pub use segment::{encode_segment, EncodeSettings, Sample, Segment};
pub use yuv::{rgb_to_yuv420, yuv420_to_rgb, Yuv420};

/// LeRobot's tolerance when it matches a query timestamp to a decoded frame (`tolerance_s`,
/// 1e-4 s): a frame further than this from every asked timestamp is not found.
pub const DEFAULT_TOLERANCE_S: f64 = 1e-4;

/// Result with [`VideoError`].
pub type Result<T, E = VideoError> = std::result::Result<T, E>;
