//! H.264: OpenH264 (built from source) encodes Constrained Baseline with a fixed quantizer and
//! decodes; MP4 carries length-prefixed NAL units with SPS/PPS in `avcC`, OpenH264 speaks
//! Annex B (start codes), so samples are converted at both ends.

use openh264::decoder::{DecodedYUV, Decoder, DecoderConfig, Flush};
use openh264::encoder::{
    Encoder, EncoderConfig, IntraFramePeriod, QpRange, RateControlMode, UsageType,
};
use openh264::formats::{YUVSlices, YUVSource};
use openh264::OpenH264API;

use crate::yuv::Yuv420;

const START_CODE: [u8; 4] = [0, 0, 0, 1];
const NAL_IDR: u8 = 5;
const NAL_SPS: u8 = 7;
const NAL_PPS: u8 = 8;

/// The NAL units of an Annex B byte stream (start codes of 3 or 4 bytes), without them.
fn annex_b_units(stream: &[u8]) -> Vec<&[u8]> {
    let mut starts = Vec::new();
    let mut i = 0;
    while i + 3 <= stream.len() {
        if stream[i] == 0 && stream[i + 1] == 0 && stream[i + 2] == 1 {
            starts.push(i + 3);
            i += 3;
        } else {
            i += 1;
        }
    }
    let mut units = Vec::with_capacity(starts.len());
    for (k, &s) in starts.iter().enumerate() {
        let mut end = starts.get(k + 1).map_or(stream.len(), |&n| n - 3);
        // A 4-byte start code leaves a zero byte before the next unit's 3-byte one.
        while end > s && stream[end - 1] == 0 && k + 1 < starts.len() {
            end -= 1;
        }
        if end > s {
            units.push(&stream[s..end]);
        }
    }
    units
}

/// Encodes 4:2:0 frames at quantizer `crf` (0–51), an IDR every `gop` frames; returns one
/// sample per frame (4-byte length-prefixed NAL units) with its keyframe flag, and `avcC`.
pub(crate) fn encode(frames: &[Yuv420], crf: u8, gop: u32) -> Result<super::Encoded, String> {
    let first = frames.first().ok_or("no frames")?;
    let (width, height) = (first.width, first.height);
    if !width.is_multiple_of(2) || !height.is_multiple_of(2) {
        return Err(format!(
            "H.264 needs an even frame size, not {width}×{height}"
        ));
    }
    let qp = crf.min(51);
    let config = EncoderConfig::new()
        .usage_type(UsageType::CameraVideoRealTime)
        .rate_control_mode(RateControlMode::Off)
        .qp(QpRange::new(qp, qp))
        .skip_frames(false)
        .scene_change_detect(false)
        .background_detection(false)
        .adaptive_quantization(false)
        .intra_frame_period(IntraFramePeriod::from_num_frames(gop.max(1)))
        .num_threads(1);
    let mut encoder = Encoder::with_api_config(OpenH264API::from_source(), config)
        .map_err(|e| format!("openh264: {e}"))?;
    let (cw, _) = Yuv420::chroma_size(width, height);
    let mut samples = Vec::with_capacity(frames.len());
    let (mut sps, mut pps): (Option<Vec<u8>>, Option<Vec<u8>>) = (None, None);
    for (i, f) in frames.iter().enumerate() {
        if (f.width, f.height) != (width, height) {
            return Err(format!(
                "frame of {}×{} in a {width}×{height} segment",
                f.width, f.height
            ));
        }
        let src = YUVSlices::new((&f.y, &f.u, &f.v), (width, height), (width, cw, cw));
        if (i as u64).is_multiple_of(u64::from(gop.max(1))) {
            encoder.force_intra_frame();
        }
        let stream = encoder
            .encode(&src)
            .map_err(|e| format!("openh264 frame {i}: {e}"))?
            .to_vec();
        let mut sample = Vec::with_capacity(stream.len());
        let mut key = false;
        for nal in annex_b_units(&stream) {
            match nal[0] & 0x1f {
                NAL_SPS => check_same(&mut sps, nal, "SPS")?,
                NAL_PPS => check_same(&mut pps, nal, "PPS")?,
                t => {
                    key |= t == NAL_IDR;
                    sample.extend_from_slice(&(nal.len() as u32).to_be_bytes());
                    sample.extend_from_slice(nal);
                }
            }
        }
        if sample.is_empty() {
            return Err(format!("openh264 gave no picture for frame {i}"));
        }
        samples.push((sample, key));
    }
    let (Some(sps), Some(pps)) = (sps, pps) else {
        return Err("openh264 wrote no SPS/PPS".into());
    };
    Ok((samples, avc_config(&sps, &pps)?))
}

/// Keeps the first parameter set seen; a different one later is an error (one `avcC` per file).
fn check_same(slot: &mut Option<Vec<u8>>, nal: &[u8], what: &str) -> Result<(), String> {
    match slot {
        None => {
            *slot = Some(nal.to_vec());
            Ok(())
        }
        Some(s) if s.as_slice() == nal => Ok(()),
        Some(_) => Err(format!("openh264 changed its {what} within a segment")),
    }
}

/// The `avcC` record (ISO/IEC 14496-15) for one SPS and one PPS, 4-byte NAL lengths.
fn avc_config(sps: &[u8], pps: &[u8]) -> Result<Vec<u8>, String> {
    if sps.len() < 4 || sps.len() > 0xffff || pps.len() > 0xffff {
        return Err("implausible SPS/PPS".into());
    }
    let mut c = vec![1, sps[1], sps[2], sps[3], 0xff, 0xe1];
    c.extend_from_slice(&(sps.len() as u16).to_be_bytes());
    c.extend_from_slice(sps);
    c.push(1);
    c.extend_from_slice(&(pps.len() as u16).to_be_bytes());
    c.extend_from_slice(pps);
    Ok(c)
}

/// What an `avcC` record says: NAL length size and the parameter sets.
struct AvcConfig {
    length_size: usize,
    parameter_sets: Vec<Vec<u8>>,
}

fn parse_avc_config(c: &[u8]) -> Result<AvcConfig, String> {
    let mut cur = crate::mp4::boxes::Cursor::new(c);
    let bad = |m: String| format!("avcC: {m}");
    let version = cur.u8().map_err(bad)?;
    if version != 1 {
        return Err(format!("avcC version {version}, expected 1"));
    }
    cur.skip(3).map_err(bad)?;
    let length_size = usize::from(cur.u8().map_err(bad)? & 0x03) + 1;
    let mut parameter_sets = Vec::new();
    let sps = cur.u8().map_err(bad)? & 0x1f;
    for _ in 0..sps {
        let n = cur.u16().map_err(bad)?;
        parameter_sets.push(cur.bytes(n.into()).map_err(bad)?.to_vec());
    }
    let pps = cur.u8().map_err(bad)?;
    for _ in 0..pps {
        let n = cur.u16().map_err(bad)?;
        parameter_sets.push(cur.bytes(n.into()).map_err(bad)?.to_vec());
    }
    Ok(AvcConfig {
        length_size,
        parameter_sets,
    })
}

/// An OpenH264 decoder fed MP4 samples; output in presentation order (its reorder buffer is
/// drained at [`flush`](Self::flush)).
pub(crate) struct H264Decoder {
    decoder: Decoder,
    config: AvcConfig,
    /// Parameter sets not yet sent (they go before the first sample).
    pending_parameter_sets: bool,
}

fn copy_frame(f: &DecodedYUV<'_>) -> Result<Yuv420, String> {
    let (w, h) = f.dimensions();
    let (sy, su, sv) = f.strides();
    let (cw, ch) = Yuv420::chroma_size(w, h);
    let plane = |data: &[u8], stride: usize, pw: usize, ph: usize| -> Result<Vec<u8>, String> {
        let mut out = Vec::with_capacity(pw * ph);
        for row in 0..ph {
            let line = data
                .get(row * stride..row * stride + pw)
                .ok_or("decoded plane shorter than its size")?;
            out.extend_from_slice(line);
        }
        Ok(out)
    };
    Ok(Yuv420 {
        width: w,
        height: h,
        y: plane(f.y(), sy, w, h)?,
        u: plane(f.u(), su, cw, ch)?,
        v: plane(f.v(), sv, cw, ch)?,
    })
}

impl H264Decoder {
    pub(crate) fn new(config: &[u8]) -> Result<Self, String> {
        let config = parse_avc_config(config)?;
        let decoder = Decoder::with_api_config(
            OpenH264API::from_source(),
            DecoderConfig::new().flush_after_decode(Flush::NoFlush),
        )
        .map_err(|e| format!("openh264: {e}"))?;
        Ok(H264Decoder {
            decoder,
            config,
            pending_parameter_sets: true,
        })
    }

    pub(crate) fn decode(&mut self, sample: &[u8]) -> Result<Vec<Yuv420>, String> {
        let mut stream = Vec::with_capacity(sample.len() + 64);
        if std::mem::take(&mut self.pending_parameter_sets) {
            for ps in &self.config.parameter_sets {
                stream.extend_from_slice(&START_CODE);
                stream.extend_from_slice(ps);
            }
        }
        let n = self.config.length_size;
        let mut pos = 0;
        while pos < sample.len() {
            let len_bytes = sample
                .get(pos..pos + n)
                .ok_or("a NAL length runs past the sample")?;
            let len = len_bytes.iter().fold(0usize, |a, &b| (a << 8) | b as usize);
            pos += n;
            let nal = sample
                .get(pos..pos.saturating_add(len))
                .ok_or_else(|| format!("a NAL of {len} bytes runs past the sample"))?;
            stream.extend_from_slice(&START_CODE);
            stream.extend_from_slice(nal);
            pos += len;
        }
        match self.decoder.decode(&stream) {
            Ok(Some(f)) => Ok(vec![copy_frame(&f)?]),
            Ok(None) => Ok(Vec::new()),
            Err(e) => Err(format!("corrupt H.264 data ({e})")),
        }
    }

    pub(crate) fn flush(&mut self) -> Result<Vec<Yuv420>, String> {
        let frames = self
            .decoder
            .flush_remaining()
            .map_err(|e| format!("openh264 flush: {e}"))?;
        frames.iter().map(copy_frame).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn annex_b_splits_on_both_start_codes() {
        let s = [
            0, 0, 0, 1, 0x67, 1, 2, 0, 0, 1, 0x68, 3, 0, 0, 0, 1, 0x65, 4,
        ];
        let u = annex_b_units(&s);
        assert_eq!(u, vec![&[0x67, 1, 2][..], &[0x68, 3][..], &[0x65, 4][..]]);
    }

    #[test]
    fn avc_config_round_trips() {
        let c = avc_config(&[0x67, 0x42, 0xc0, 0x1e, 9], &[0x68, 1]).expect("config");
        let p = parse_avc_config(&c).expect("parse");
        assert_eq!(p.length_size, 4);
        assert_eq!(
            p.parameter_sets,
            vec![vec![0x67, 0x42, 0xc0, 0x1e, 9], vec![0x68, 1]]
        );
        assert!(parse_avc_config(&c[..7]).is_err());
    }
}
