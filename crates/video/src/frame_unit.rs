//! A frame unit: what one video frame needs to be decoded on its own — the samples from the
//! keyframe before it up to it (decode order), the codec and its configuration — in one byte
//! string. The chunk dataset stores a video feature's frames as frame units, so a training
//! sample decodes at most a group of pictures (LeRobot's `g = 2`: one or two samples) instead
//! of a PNG per frame being stored.
//!
//! Layout (big-endian): `QVF1`, codec (u8: 0 AV1, 1 H.264), width (u16), height (u16), the
//! target's rank among the samples in presentation order (u16), configuration length (u32) and
//! bytes, sample count (u16), then per sample its length (u32) and bytes.

use crate::codec::{Decoder, VideoCodec};
use crate::error::VideoError;
use crate::mp4::boxes::Cursor;
use crate::yuv::Yuv420;

/// The first bytes of a frame unit.
pub const FRAME_UNIT_MAGIC: &[u8; 4] = b"QVF1";

/// The most samples a unit holds: a group of pictures longer than this is refused (the chunk
/// dataset would store it once per frame).
pub const MAX_UNIT_SAMPLES: usize = 256;

/// True when `bytes` start like a frame unit.
pub fn is_frame_unit(bytes: &[u8]) -> bool {
    bytes.starts_with(FRAME_UNIT_MAGIC)
}

/// Builds a frame unit from its parts (`samples` in decode order, the first a keyframe).
pub(crate) fn build(
    codec: VideoCodec,
    (width, height): (u32, u32),
    config: &[u8],
    samples: &[Vec<u8>],
    target_rank: usize,
) -> Result<Vec<u8>, String> {
    if samples.is_empty() || samples.len() > MAX_UNIT_SAMPLES || target_rank >= samples.len() {
        return Err(format!(
            "a frame unit of {} samples (1 to {MAX_UNIT_SAMPLES}: the keyframe interval is too long)",
            samples.len()
        ));
    }
    let mut out =
        Vec::with_capacity(20 + config.len() + samples.iter().map(|s| s.len() + 4).sum::<usize>());
    out.extend_from_slice(FRAME_UNIT_MAGIC);
    out.push(match codec {
        VideoCodec::Av1 => 0,
        VideoCodec::H264 => 1,
    });
    out.extend_from_slice(&(width as u16).to_be_bytes());
    out.extend_from_slice(&(height as u16).to_be_bytes());
    out.extend_from_slice(&(target_rank as u16).to_be_bytes());
    out.extend_from_slice(&(config.len() as u32).to_be_bytes());
    out.extend_from_slice(config);
    out.extend_from_slice(&(samples.len() as u16).to_be_bytes());
    for s in samples {
        out.extend_from_slice(&(s.len() as u32).to_be_bytes());
        out.extend_from_slice(s);
    }
    Ok(out)
}

/// A parsed frame unit, borrowing its bytes.
struct Unit<'a> {
    codec: VideoCodec,
    width: u32,
    height: u32,
    target_rank: usize,
    config: &'a [u8],
    samples: Vec<&'a [u8]>,
}

fn parse(bytes: &[u8]) -> Result<Unit<'_>, String> {
    let mut c = Cursor::new(bytes);
    if c.bytes(4)? != FRAME_UNIT_MAGIC {
        return Err("not a frame unit".into());
    }
    let codec = match c.u8()? {
        0 => VideoCodec::Av1,
        1 => VideoCodec::H264,
        other => return Err(format!("frame unit of unknown codec {other}")),
    };
    let width = u32::from(c.u16()?);
    let height = u32::from(c.u16()?);
    let target_rank = usize::from(c.u16()?);
    let config_len = c.u32()? as usize;
    let config = c.bytes(config_len)?;
    let n = usize::from(c.u16()?);
    if n == 0 || n > MAX_UNIT_SAMPLES || target_rank >= n {
        return Err(format!("frame unit of {n} samples, target {target_rank}"));
    }
    let mut samples = Vec::with_capacity(n);
    for _ in 0..n {
        let len = c.u32()? as usize;
        samples.push(c.bytes(len)?);
    }
    if c.remaining() != 0 {
        return Err(format!(
            "{} bytes after the frame unit's last sample",
            c.remaining()
        ));
    }
    if width == 0 || height == 0 {
        return Err(format!("frame unit of {width}×{height}"));
    }
    Ok(Unit {
        codec,
        width,
        height,
        target_rank,
        config,
        samples,
    })
}

/// The structure of a frame unit (no decoding): its frame's `(width, height)`.
pub fn check_frame_unit(bytes: &[u8]) -> Result<(u32, u32), String> {
    parse(bytes).map(|u| (u.width, u.height))
}

/// Decodes a frame unit's frame into packed RGB8, with its width and height.
pub fn decode_frame_unit(bytes: &[u8]) -> Result<(Vec<u8>, u32, u32), VideoError> {
    let path = std::path::Path::new("<frame unit>");
    let unit = parse(bytes).map_err(|m| VideoError::format(path, m))?;
    let err = |sample: usize, message: String| VideoError::Decode {
        path: path.to_path_buf(),
        sample,
        codec: unit.codec.name(),
        message,
    };
    let mut decoder = Decoder::new(unit.codec, unit.config).map_err(|m| err(0, m))?;
    let mut frames: Vec<Yuv420> = Vec::with_capacity(unit.samples.len());
    for (i, s) in unit.samples.iter().enumerate() {
        frames.extend(decoder.decode(s).map_err(|m| err(i, m))?);
    }
    frames.extend(decoder.flush().map_err(|m| err(unit.samples.len(), m))?);
    let frame = frames.get(unit.target_rank).ok_or_else(|| {
        err(
            unit.target_rank,
            format!(
                "{} samples gave {} frames",
                unit.samples.len(),
                frames.len()
            ),
        )
    })?;
    if (frame.width, frame.height) != (unit.width as usize, unit.height as usize) {
        return Err(err(
            unit.target_rank,
            format!(
                "a {}×{} frame in a {}×{} unit",
                frame.width, frame.height, unit.width, unit.height
            ),
        ));
    }
    let rgb = frame.to_rgb().ok_or_else(|| {
        err(
            unit.target_rank,
            "decoded planes shorter than the frame".into(),
        )
    })?;
    Ok((rgb, unit.width, unit.height))
}
