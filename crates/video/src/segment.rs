//! A segment: one episode's frames of one camera, compressed. The unit the dataset writer
//! appends to a file, and merge copies between files without decoding.

use bytes::Bytes;

use crate::codec::{av1, h264, VideoCodec};
use crate::error::VideoError;
use crate::mp4::read::{decode_samples, Track, TrackSample};
use crate::yuv::rgb_to_yuv420;

/// How frames are compressed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct EncodeSettings {
    /// The codec.
    pub codec: VideoCodec,
    /// Constant rate factor: 0–63 for AV1 (svt-av1's scale; LeRobot's default 30), the fixed
    /// quantizer 0–51 for H.264 (default 23). Lower is better quality and bigger files.
    pub crf: u8,
    /// Frames from one keyframe to the next (LeRobot's `g`, default 2): random access decodes
    /// at most this many frames.
    pub gop: u32,
    /// rav1e's speed preset 0–10 (10 fastest); unused for H.264.
    pub speed: u8,
}

impl Default for EncodeSettings {
    fn default() -> Self {
        EncodeSettings {
            codec: VideoCodec::H264,
            crf: 23,
            gop: 2,
            speed: 10,
        }
    }
}

/// One compressed frame.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Sample {
    /// The sample as MP4 stores it (an AV1 temporal unit, or length-prefixed H.264 NAL units).
    pub data: Bytes,
    /// A sync sample: decoding can start here.
    pub keyframe: bool,
}

/// Consecutive frames of one camera, compressed: one sample per frame, in presentation order
/// (= decode order), the first a keyframe.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Segment {
    /// The codec.
    pub codec: VideoCodec,
    /// Frame width in pixels.
    pub width: u32,
    /// Frame height in pixels.
    pub height: u32,
    /// The decoder configuration record (`av1C` / `avcC` payload).
    pub config: Bytes,
    /// The frames.
    pub samples: Vec<Sample>,
}

impl Segment {
    /// Frames in the segment.
    pub fn len(&self) -> usize {
        self.samples.len()
    }

    /// True without frames.
    pub fn is_empty(&self) -> bool {
        self.samples.is_empty()
    }

    /// Compressed bytes of all samples.
    pub fn bytes(&self) -> u64 {
        self.samples.iter().map(|s| s.data.len() as u64).sum()
    }

    /// Decodes the frames at `indices` (any order, repeats allowed) into packed RGB8.
    pub fn frames(&self, indices: &[usize]) -> Result<Vec<Vec<u8>>, VideoError> {
        let path = std::path::Path::new("<segment>");
        let track = Track {
            codec: self.codec,
            width: self.width,
            height: self.height,
            timescale: 1,
            config: self.config.clone(),
            samples: self
                .samples
                .iter()
                .enumerate()
                .map(|(i, s)| TrackSample {
                    offset: 0,
                    size: s.data.len() as u32,
                    pts: i as i64,
                    keyframe: s.keyframe,
                })
                .collect(),
            last_duration: 1,
        };
        if let Some(&i) = indices.iter().find(|&&i| i >= self.samples.len()) {
            return Err(VideoError::format(
                path,
                format!("no frame {i} in a segment of {}", self.samples.len()),
            ));
        }
        decode_samples(
            &track,
            path,
            &mut |i| Ok(self.samples[i].data.to_vec()),
            indices,
        )
    }
}

/// Compresses packed RGB8 frames (`width × height × 3` bytes each) into a segment.
pub fn encode_segment(
    settings: &EncodeSettings,
    width: u32,
    height: u32,
    frames: &[&[u8]],
) -> Result<Segment, VideoError> {
    let codec = settings.codec.name();
    let bad = |message: String| VideoError::Encode { codec, message };
    if frames.is_empty() {
        return Err(bad("a segment needs at least one frame".into()));
    }
    if !width.is_multiple_of(2) || !height.is_multiple_of(2) {
        return Err(bad(format!(
            "4:2:0 video needs an even frame size, not {width}×{height}"
        )));
    }
    let yuv = frames
        .iter()
        .enumerate()
        .map(|(i, f)| {
            rgb_to_yuv420(f, width as usize, height as usize).ok_or_else(|| {
                bad(format!(
                    "frame {i} has {} bytes, not {width}×{height}×3",
                    f.len()
                ))
            })
        })
        .collect::<Result<Vec<_>, _>>()?;
    let (samples, config) = match settings.codec {
        VideoCodec::Av1 => av1::encode(&yuv, settings.crf, settings.gop, settings.speed),
        VideoCodec::H264 => h264::encode(&yuv, settings.crf, settings.gop),
    }
    .map_err(bad)?;
    if !samples.first().is_some_and(|s| s.1) {
        return Err(bad("the encoder's first frame is not a keyframe".into()));
    }
    Ok(Segment {
        codec: settings.codec,
        width,
        height,
        config: Bytes::from(config),
        samples: samples
            .into_iter()
            .map(|(data, keyframe)| Sample {
                data: Bytes::from(data),
                keyframe,
            })
            .collect(),
    })
}
