//! The two codecs LeRobot writes (AV1 by default, H.264 on request): one encoder and one
//! decoder each, behind [`VideoCodec`] and [`Decoder`].

pub(crate) mod av1;

/// An encoder's output: each frame's sample with its keyframe flag, and the decoder
/// configuration record.
pub(crate) type Encoded = (Vec<(Vec<u8>, bool)>, Vec<u8>);
pub(crate) mod h264;

use crate::yuv::Yuv420;

/// A video codec quovla reads and writes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum VideoCodec {
    /// AV1 (`av01` in MP4): rav1e encodes, libdav1d decodes.
    Av1,
    /// H.264 / AVC (`avc1` in MP4): OpenH264 encodes (Constrained Baseline) and decodes.
    H264,
}

impl VideoCodec {
    /// The name `info.json` records (`video.codec`) and configs use.
    pub fn name(self) -> &'static str {
        match self {
            VideoCodec::Av1 => "av1",
            VideoCodec::H264 => "h264",
        }
    }

    /// The codec named `name` (`av1`, `h264`, or ffmpeg's `libsvtav1`, `libx264`, `avc1`).
    pub fn from_name(name: &str) -> Option<Self> {
        match name {
            "av1" | "libsvtav1" | "libaom-av1" | "librav1e" | "av01" => Some(VideoCodec::Av1),
            "h264" | "libx264" | "libopenh264" | "avc1" | "avc" => Some(VideoCodec::H264),
            _ => None,
        }
    }

    /// The MP4 sample entry type.
    pub(crate) fn sample_entry(self) -> &'static [u8; 4] {
        match self {
            VideoCodec::Av1 => b"av01",
            VideoCodec::H264 => b"avc1",
        }
    }

    /// The MP4 box holding the decoder configuration.
    pub(crate) fn config_box(self) -> &'static [u8; 4] {
        match self {
            VideoCodec::Av1 => b"av1C",
            VideoCodec::H264 => b"avcC",
        }
    }
}

impl std::fmt::Display for VideoCodec {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

enum Inner {
    Av1(av1::Av1Decoder),
    H264(h264::H264Decoder),
}

/// A decoder of one track's samples, fed in decode order from a keyframe on. Frames come out
/// in presentation order.
pub struct Decoder {
    inner: Inner,
}

impl Decoder {
    /// A decoder for `codec` with the track's configuration record (`av1C` / `avcC` payload).
    pub fn new(codec: VideoCodec, config: &[u8]) -> Result<Self, String> {
        Ok(Decoder {
            inner: match codec {
                VideoCodec::Av1 => Inner::Av1(av1::Av1Decoder::new(config)?),
                VideoCodec::H264 => Inner::H264(h264::H264Decoder::new(config)?),
            },
        })
    }

    /// Decodes one sample; returns the frames that became ready (none, one, or several).
    pub fn decode(&mut self, sample: &[u8]) -> Result<Vec<Yuv420>, String> {
        match &mut self.inner {
            Inner::Av1(d) => d.decode(sample),
            Inner::H264(d) => d.decode(sample),
        }
    }

    /// The frames still held after the last sample.
    pub fn flush(&mut self) -> Result<Vec<Yuv420>, String> {
        match &mut self.inner {
            Inner::Av1(d) => d.flush(),
            Inner::H264(d) => d.flush(),
        }
    }
}
