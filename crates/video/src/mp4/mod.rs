//! ISO BMFF (MP4) for one video track: the writer quovla uses and a reader for what quovla,
//! ffmpeg and PyAV write.

pub(crate) mod boxes;
pub mod read;
pub mod write;
