//! The MP4 reader: the first video track's samples (offset, size, presentation time,
//! keyframe) from its sample table and edit list, and decoding of the frames shown at given
//! times. Only `moov` is read into memory, and only after its size is checked against the
//! file; sample data is read on demand.

use std::collections::HashMap;
use std::fs::File;
use std::io::{Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};

use bytes::Bytes;

use super::boxes::{child, children, fourcc, Cursor};
use crate::codec::{Decoder, VideoCodec};
use crate::error::VideoError;
use crate::segment::{Sample, Segment};

/// The largest `moov` this reader loads (a day of 30 fps video needs ≈ 30 MiB of index).
const MAX_MOOV_BYTES: u64 = 256 << 20;

/// One sample of the track, in decode order.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TrackSample {
    /// Byte offset in the file.
    pub offset: u64,
    /// Size in bytes.
    pub size: u32,
    /// Presentation time in the track's timescale (edit list applied).
    pub pts: i64,
    /// A sync sample.
    pub keyframe: bool,
}

/// The video track of a file.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Track {
    /// The codec.
    pub codec: VideoCodec,
    /// Coded width in pixels (the sample entry's).
    pub width: u32,
    /// Coded height in pixels.
    pub height: u32,
    /// Ticks per second of [`TrackSample::pts`].
    pub timescale: u32,
    /// The decoder configuration record.
    pub config: Bytes,
    /// Samples in decode order.
    pub samples: Vec<TrackSample>,
    /// Duration of the last sample in ticks (for the file's end time).
    pub last_duration: i64,
}

/// An opened MP4 file: its video track, the data read on demand.
#[derive(Debug)]
pub struct VideoFile {
    path: PathBuf,
    file: File,
    track: Track,
    /// Sample indices in presentation order, and their times in seconds.
    by_pts: Vec<(f64, usize)>,
}

fn read_exact_at(
    file: &mut File,
    path: &Path,
    offset: u64,
    buf: &mut [u8],
) -> Result<(), VideoError> {
    file.seek(SeekFrom::Start(offset))
        .and_then(|_| file.read_exact(buf))
        .map_err(|e| {
            if e.kind() == std::io::ErrorKind::UnexpectedEof {
                VideoError::format(
                    path,
                    format!(
                        "truncated: {} bytes at offset {offset} are past the end",
                        buf.len()
                    ),
                )
            } else {
                VideoError::io(path, e)
            }
        })
}

impl VideoFile {
    /// Opens `path` and reads its first video track's index.
    pub fn open(path: &Path) -> Result<VideoFile, VideoError> {
        let mut file = File::open(path).map_err(|e| VideoError::io(path, e))?;
        let len = file.metadata().map_err(|e| VideoError::io(path, e))?.len();
        let moov = find_moov(&mut file, path, len)?;
        let track = parse_moov(&moov, len).map_err(|m| VideoError::format(path, m))?;
        let ts = f64::from(track.timescale);
        let mut by_pts: Vec<(f64, usize)> = track
            .samples
            .iter()
            .enumerate()
            .map(|(i, s)| (s.pts as f64 / ts, i))
            .collect();
        by_pts.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        Ok(VideoFile {
            path: path.to_path_buf(),
            file,
            track,
            by_pts,
        })
    }

    /// The file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The video track.
    pub fn track(&self) -> &Track {
        &self.track
    }

    /// Frames in the file.
    pub fn frames(&self) -> usize {
        self.track.samples.len()
    }

    /// Presentation times of the frames, seconds, ascending.
    pub fn frame_times(&self) -> impl Iterator<Item = f64> + '_ {
        self.by_pts.iter().map(|&(t, _)| t)
    }

    /// End of the last frame, seconds (LeRobot's video duration).
    pub fn duration_s(&self) -> f64 {
        let ts = f64::from(self.track.timescale);
        self.track
            .samples
            .iter()
            .map(|s| s.pts)
            .max()
            .map_or(0.0, |p| (p + self.track.last_duration) as f64 / ts)
    }

    /// Reads sample `i` (decode order).
    pub fn read_sample(&mut self, i: usize) -> Result<Vec<u8>, VideoError> {
        let s = *self
            .track
            .samples
            .get(i)
            .ok_or_else(|| VideoError::format(&self.path, format!("no sample {i}")))?;
        let mut buf = vec![0u8; s.size as usize];
        read_exact_at(&mut self.file, &self.path, s.offset, &mut buf)?;
        Ok(buf)
    }

    /// The sample (decode order) shown nearest to `t` seconds, if within `tolerance_s`.
    pub fn sample_at(&self, t: f64, tolerance_s: f64) -> Result<usize, VideoError> {
        let k = self.by_pts.partition_point(|&(p, _)| p < t);
        let mut best: Option<(f64, usize)> = None;
        for j in [k.wrapping_sub(1), k] {
            if let Some(&(p, i)) = self.by_pts.get(j) {
                if best.is_none_or(|(bp, _)| (p - t).abs() < (bp - t).abs()) {
                    best = Some((p, i));
                }
            }
        }
        match best {
            Some((p, i)) if (p - t).abs() < tolerance_s => Ok(i),
            _ => Err(VideoError::Timestamp {
                path: self.path.clone(),
                timestamp: t,
                nearest: best.map_or(f64::NAN, |b| b.0),
                tolerance_s,
            }),
        }
    }

    /// Decodes the frames shown at `timestamps` (seconds from the file's start; each matched
    /// to the nearest frame within `tolerance_s`, as LeRobot does) into packed RGB8, one per
    /// timestamp, in order. Decoding starts at the keyframe before each needed frame; runs that
    /// overlap are decoded once.
    pub fn frames_at(
        &mut self,
        timestamps: &[f64],
        tolerance_s: f64,
    ) -> Result<Vec<Vec<u8>>, VideoError> {
        let wanted = timestamps
            .iter()
            .map(|&t| self.sample_at(t, tolerance_s))
            .collect::<Result<Vec<_>, _>>()?;
        let track = &self.track;
        let (path, file) = (&self.path, &mut self.file);
        decode_samples(
            track,
            path,
            &mut |i| {
                let s = track.samples[i];
                let mut buf = vec![0u8; s.size as usize];
                read_exact_at(file, path, s.offset, &mut buf)?;
                Ok(buf)
            },
            &wanted,
        )
    }

    /// For each of `timestamps` (matched as [`frames_at`](Self::frames_at) matches them), a
    /// [frame unit](crate::decode_frame_unit): the samples from the keyframe before the frame
    /// up to it, so it decodes on its own.
    pub fn frame_units_at(
        &mut self,
        timestamps: &[f64],
        tolerance_s: f64,
    ) -> Result<Vec<Vec<u8>>, VideoError> {
        let mut out = Vec::with_capacity(timestamps.len());
        for &t in timestamps {
            let s = self.sample_at(t, tolerance_s)?;
            let start = plan_runs(&self.track.samples, &[s], &self.path)?[0].0;
            let mut fed: Vec<usize> = (start..=s).collect();
            fed.sort_by_key(|&i| (self.track.samples[i].pts, i));
            let rank = fed.iter().position(|&i| i == s).unwrap_or(0);
            let samples = (start..=s)
                .map(|i| self.read_sample(i))
                .collect::<Result<Vec<_>, _>>()?;
            let unit = crate::frame_unit::build(
                self.track.codec,
                (self.track.width, self.track.height),
                &self.track.config,
                &samples,
                rank,
            )
            .map_err(|m| VideoError::format(&self.path, format!("frame at {t:.6} s: {m}")))?;
            out.push(unit);
        }
        Ok(out)
    }

    /// The samples shown in `[from_s, to_s)` seconds (half a frame's slack at both ends) as a
    /// segment, copied without decoding; for files without reordering (AV1, and H.264 without
    /// B-frames: every file quovla writes). The first must be a keyframe.
    pub fn segment(&mut self, from_s: f64, to_s: f64) -> Result<Segment, VideoError> {
        let ts = f64::from(self.track.timescale);
        let slack = self.track.last_duration as f64 / ts / 2.0;
        let range: Vec<usize> = (0..self.track.samples.len())
            .filter(|&i| {
                let t = self.track.samples[i].pts as f64 / ts;
                t >= from_s - slack && t < to_s - slack
            })
            .collect();
        if range.windows(2).any(|w| w[1] != w[0] + 1)
            || range
                .windows(2)
                .any(|w| self.track.samples[w[1]].pts <= self.track.samples[w[0]].pts)
        {
            return Err(VideoError::format(
                &self.path,
                "frames are reordered; only files without reordering can be copied",
            ));
        }
        let mut samples = Vec::with_capacity(range.len());
        for &i in &range {
            samples.push(Sample {
                data: Bytes::from(self.read_sample(i)?),
                keyframe: self.track.samples[i].keyframe,
            });
        }
        if !samples.first().is_some_and(|s| s.keyframe) {
            return Err(VideoError::format(
                &self.path,
                format!("no keyframe at {from_s:.6} s, where a segment starts"),
            ));
        }
        Ok(Segment {
            codec: self.track.codec,
            width: self.track.width,
            height: self.track.height,
            config: self.track.config.clone(),
            samples,
        })
    }
}

/// Decodes the samples `wanted` (decode-order indices, any order, repeats allowed) of `track`
/// into packed RGB8, one per entry (`read` gives each sample's bytes): each from the keyframe
/// at or before it, overlapping runs decoded once.
pub(crate) fn decode_samples(
    track: &Track,
    path: &Path,
    read: &mut dyn FnMut(usize) -> Result<Vec<u8>, VideoError>,
    wanted: &[usize],
) -> Result<Vec<Vec<u8>>, VideoError> {
    let mut needed = wanted.to_vec();
    needed.sort_unstable();
    needed.dedup();
    let mut decoded = HashMap::new();
    for run in plan_runs(&track.samples, &needed, path)? {
        decode_run(track, path, read, run, &needed, &mut decoded)?;
    }
    wanted
        .iter()
        .map(|i| {
            decoded.get(i).cloned().ok_or_else(|| VideoError::Decode {
                path: path.to_path_buf(),
                sample: *i,
                codec: track.codec.name(),
                message: "the decoder gave no frame for it".into(),
            })
        })
        .collect()
}

/// Decodes samples `start..=end` of `track` in decode order (`read` gives each sample's bytes)
/// and keeps the RGB of those in `needed` (sorted).
fn decode_run(
    track: &Track,
    path: &Path,
    read: &mut dyn FnMut(usize) -> Result<Vec<u8>, VideoError>,
    (start, end): (usize, usize),
    needed: &[usize],
    out: &mut HashMap<usize, Vec<u8>>,
) -> Result<(), VideoError> {
    let codec = track.codec;
    let err = |sample: usize, message: String| VideoError::Decode {
        path: path.to_path_buf(),
        sample,
        codec: codec.name(),
        message,
    };
    let mut decoder = Decoder::new(codec, &track.config).map_err(|m| err(start, m))?;
    let mut frames = Vec::new();
    for i in start..=end {
        let data = read(i)?;
        frames.extend(decoder.decode(&data).map_err(|m| err(i, m))?);
    }
    frames.extend(decoder.flush().map_err(|m| err(end, m))?);
    // The decoder emits presentation order: the k-th frame out is the k-th earliest fed.
    let mut fed: Vec<usize> = (start..=end).collect();
    fed.sort_by_key(|&i| (track.samples[i].pts, i));
    if frames.len() != fed.len() {
        return Err(err(
            start,
            format!(
                "{} samples from {start} gave {} frames",
                fed.len(),
                frames.len()
            ),
        ));
    }
    for (frame, i) in frames.into_iter().zip(fed) {
        if needed.binary_search(&i).is_err() || out.contains_key(&i) {
            continue;
        }
        if (frame.width, frame.height) != (track.width as usize, track.height as usize) {
            return Err(err(
                i,
                format!(
                    "a {}×{} frame in a {}×{} track",
                    frame.width, frame.height, track.width, track.height
                ),
            ));
        }
        let rgb = frame
            .to_rgb()
            .ok_or_else(|| err(i, "decoded planes shorter than the frame".into()))?;
        out.insert(i, rgb);
    }
    Ok(())
}

/// Decode runs for the samples `needed` (sorted): each from the keyframe at or before it,
/// overlapping runs joined.
fn plan_runs(
    samples: &[TrackSample],
    needed: &[usize],
    path: &Path,
) -> Result<Vec<(usize, usize)>, VideoError> {
    let mut runs: Vec<(usize, usize)> = Vec::new();
    for &s in needed {
        let start = samples[..=s]
            .iter()
            .rposition(|x| x.keyframe)
            .ok_or_else(|| {
                VideoError::format(path, format!("sample {s} has no keyframe before it"))
            })?;
        match runs.last_mut() {
            Some((_, end)) if start <= *end + 1 => *end = s,
            _ => runs.push((start, s)),
        }
    }
    Ok(runs)
}

/// Walks the top-level boxes by their headers and loads `moov`.
fn find_moov(file: &mut File, path: &Path, len: u64) -> Result<Vec<u8>, VideoError> {
    let mut pos = 0u64;
    let mut seen = Vec::new();
    while pos + 8 <= len {
        let mut h = [0u8; 16];
        let header_len = if pos + 16 <= len { 16 } else { 8 };
        read_exact_at(file, path, pos, &mut h[..header_len])?;
        let size32 = u32::from_be_bytes([h[0], h[1], h[2], h[3]]);
        let kind = [h[4], h[5], h[6], h[7]];
        let (header, size) = match size32 {
            0 => (8, len - pos),
            1 if header_len == 16 => {
                let mut b = [0u8; 8];
                b.copy_from_slice(&h[8..16]);
                (16, u64::from_be_bytes(b))
            }
            1 => {
                return Err(VideoError::format(
                    path,
                    format!("truncated box header at offset {pos}"),
                ))
            }
            s => (8, u64::from(s)),
        };
        if size < header || size > len - pos {
            return Err(VideoError::format(
                path,
                format!(
                    "box '{}' at offset {pos} claims {size} bytes, the file has {} left (truncated?)",
                    fourcc(&kind),
                    len - pos
                ),
            ));
        }
        seen.push(fourcc(&kind));
        if &kind == b"moov" {
            let body = size - header;
            if body > MAX_MOOV_BYTES {
                return Err(VideoError::format(
                    path,
                    format!("moov of {body} bytes is larger than this reader takes"),
                ));
            }
            let mut buf = vec![0u8; body as usize];
            read_exact_at(file, path, pos + header, &mut buf)?;
            return Ok(buf);
        }
        pos += size;
    }
    Err(VideoError::format(
        path,
        format!(
            "no 'moov' box (not an MP4 file, or its index was never written); top-level boxes: [{}]",
            seen.join(", ")
        ),
    ))
}

fn need<'a>(
    kids: &[([u8; 4], &'a [u8])],
    kind: &[u8; 4],
    within: &str,
) -> Result<&'a [u8], String> {
    child(kids, kind).ok_or_else(|| format!("{within} has no '{}' box", fourcc(kind)))
}

fn ctx<T>(r: Result<T, String>, what: &str) -> Result<T, String> {
    r.map_err(|m| format!("{what}: {m}"))
}

/// The first video track of a `moov` payload.
fn parse_moov(moov: &[u8], file_len: u64) -> Result<Track, String> {
    let kids = ctx(children(moov), "moov")?;
    let mvhd = need(&kids, b"mvhd", "moov")?;
    let movie_timescale = ctx(header_timescale(mvhd), "mvhd")?.0;
    for (kind, trak) in &kids {
        if kind != b"trak" {
            continue;
        }
        let tk = ctx(children(trak), "trak")?;
        let mdia = ctx(children(need(&tk, b"mdia", "trak")?), "mdia")?;
        let hdlr = need(&mdia, b"hdlr", "mdia")?;
        if hdlr.get(8..12) != Some(b"vide") {
            continue;
        }
        let (timescale, _) = ctx(header_timescale(need(&mdia, b"mdhd", "mdia")?), "mdhd")?;
        if timescale == 0 {
            return Err("mdhd: timescale 0".into());
        }
        let minf = ctx(children(need(&mdia, b"minf", "mdia")?), "minf")?;
        let stbl = ctx(children(need(&minf, b"stbl", "minf")?), "stbl")?;
        let (codec, width, height, config) =
            ctx(sample_entry(need(&stbl, b"stsd", "stbl")?), "stsd")?;
        let shift = match child(&tk, b"edts") {
            Some(edts) => ctx(edit_shift(edts, movie_timescale, timescale), "edts")?,
            None => 0,
        };
        let (samples, last_duration) = ctx(sample_table(&stbl, shift, file_len), "stbl")?;
        return Ok(Track {
            codec,
            width,
            height,
            timescale,
            config,
            samples,
            last_duration,
        });
    }
    Err("no video track".into())
}

/// `(timescale, duration)` of an `mvhd` or `mdhd` payload.
fn header_timescale(p: &[u8]) -> Result<(u32, u64), String> {
    let mut c = Cursor::new(p);
    let (version, _) = c.version_flags()?;
    if version == 1 {
        c.skip(16)?;
        Ok((c.u32()?, c.u64()?))
    } else {
        c.skip(8)?;
        Ok((c.u32()?, u64::from(c.u32()?)))
    }
}

/// The codec, size and configuration of the single sample entry.
fn sample_entry(stsd: &[u8]) -> Result<(VideoCodec, u32, u32, Bytes), String> {
    let mut c = Cursor::new(stsd);
    c.version_flags()?;
    let count = c.u32()?;
    if count == 0 {
        return Err("no sample entry".into());
    }
    let rest = c.bytes(c.remaining())?;
    let entries = children(rest)?;
    let (kind, entry) = entries.first().ok_or("no sample entry")?;
    let codec = match kind {
        b"av01" => VideoCodec::Av1,
        b"avc1" | b"avc3" => VideoCodec::H264,
        other => {
            return Err(format!(
                "sample entry '{}': quovla decodes av01 and avc1",
                fourcc(other)
            ))
        }
    };
    let mut e = Cursor::new(entry);
    e.skip(24)?;
    let width = u32::from(e.u16()?);
    let height = u32::from(e.u16()?);
    e.skip(50)?;
    let boxes = children(e.bytes(e.remaining())?)?;
    let config = child(&boxes, codec.config_box()).ok_or_else(|| {
        format!(
            "sample entry '{}' has no '{}'",
            fourcc(kind),
            fourcc(codec.config_box())
        )
    })?;
    if width == 0 || height == 0 {
        return Err(format!("sample entry of {width}×{height}"));
    }
    Ok((codec, width, height, Bytes::copy_from_slice(config)))
}

/// Presentation shift in media ticks from an edit list: leading empty edits delay, the one
/// media edit's start is subtracted. Anything else (several media edits, rates other than 1)
/// is refused.
fn edit_shift(edts: &[u8], movie_timescale: u32, timescale: u32) -> Result<i64, String> {
    let kids = children(edts)?;
    let Some(elst) = child(&kids, b"elst") else {
        return Ok(0);
    };
    let mut c = Cursor::new(elst);
    let (version, _) = c.version_flags()?;
    let count = c.u32()?;
    let mut t = c.table(count, if version == 1 { 20 } else { 12 })?;
    let mut delay: i64 = 0;
    let mut media_start: Option<i64> = None;
    for _ in 0..count {
        let (duration, media_time) = if version == 1 {
            (c_u64_i64(t.u64()?)?, t.u64()? as i64)
        } else {
            (i64::from(t.u32()?), i64::from(t.u32()? as i32))
        };
        let rate = t.u32()?;
        if media_time == -1 {
            if media_start.is_some() {
                return Err("an empty edit after the media edit".into());
            }
            if movie_timescale == 0 {
                return Err("mvhd timescale 0 with an empty edit".into());
            }
            delay = delay.saturating_add(
                duration.saturating_mul(i64::from(timescale)) / i64::from(movie_timescale),
            );
            continue;
        }
        if media_start.is_some() {
            return Err("more than one media edit".into());
        }
        if rate != 0x0001_0000 || media_time < 0 {
            return Err(format!("an edit at rate {rate:#x} from {media_time}"));
        }
        media_start = Some(media_time);
    }
    Ok(delay - media_start.unwrap_or(0))
}

fn c_u64_i64(v: u64) -> Result<i64, String> {
    i64::try_from(v).map_err(|_| format!("edit duration {v} out of range"))
}

/// The samples of a sample table, decode order, and the last sample's duration.
fn sample_table(
    stbl: &[([u8; 4], &[u8])],
    shift: i64,
    file_len: u64,
) -> Result<(Vec<TrackSample>, i64), String> {
    // Sizes (stsz) fix the sample count; every other table is checked against it.
    let mut c = Cursor::new(need(stbl, b"stsz", "stbl")?);
    c.version_flags()?;
    let fixed = c.u32()?;
    let count = c.u32()?;
    let sizes: Vec<u32> = if fixed != 0 {
        // A fixed size: count is bounded by the file (each sample at least one byte).
        if u64::from(count) > file_len {
            return Err(format!(
                "stsz: {count} samples in a file of {file_len} bytes"
            ));
        }
        vec![fixed; count as usize]
    } else {
        let mut t = c.table(count, 4)?;
        (0..count).map(|_| t.u32()).collect::<Result<_, _>>()?
    };
    let n = sizes.len();

    let mut c = Cursor::new(need(stbl, b"stts", "stbl")?);
    c.version_flags()?;
    let entries = c.u32()?;
    let mut t = c.table(entries, 8)?;
    let mut dts = Vec::with_capacity(n);
    let mut now: i64 = 0;
    let mut last_duration = 0i64;
    for _ in 0..entries {
        let k = t.u32()?;
        let delta = i64::from(t.u32()?);
        for _ in 0..k {
            if dts.len() == n {
                return Err(format!("stts: more than the {n} samples of stsz"));
            }
            dts.push(now);
            now = now.saturating_add(delta);
            last_duration = delta;
        }
    }
    if dts.len() != n {
        return Err(format!("stts: {} samples, stsz {n}", dts.len()));
    }

    let mut offsets_cts = vec![0i64; n];
    if let Some(ctts) = child(stbl, b"ctts") {
        let mut c = Cursor::new(ctts);
        let (version, _) = c.version_flags()?;
        let entries = c.u32()?;
        let mut t = c.table(entries, 8)?;
        let mut i = 0usize;
        for _ in 0..entries {
            let k = t.u32()?;
            let raw = t.u32()?;
            let off = if version == 0 {
                i64::from(raw)
            } else {
                i64::from(raw as i32)
            };
            for _ in 0..k {
                let slot = offsets_cts
                    .get_mut(i)
                    .ok_or("ctts: more samples than stsz")?;
                *slot = off;
                i += 1;
            }
        }
    }

    let mut keyframe = vec![true; n];
    if let Some(stss) = child(stbl, b"stss") {
        keyframe = vec![false; n];
        let mut c = Cursor::new(stss);
        c.version_flags()?;
        let entries = c.u32()?;
        let mut t = c.table(entries, 4)?;
        for _ in 0..entries {
            let k = t.u32()? as usize;
            *keyframe
                .get_mut(k.wrapping_sub(1))
                .ok_or_else(|| format!("stss: sample {k} of {n}"))? = true;
        }
    }

    let chunk_offsets: Vec<u64> = if let Some(stco) = child(stbl, b"stco") {
        let mut c = Cursor::new(stco);
        c.version_flags()?;
        let entries = c.u32()?;
        let mut t = c.table(entries, 4)?;
        (0..entries)
            .map(|_| t.u32().map(u64::from))
            .collect::<Result<_, _>>()?
    } else {
        let mut c = Cursor::new(need(stbl, b"co64", "stbl (no stco)")?);
        c.version_flags()?;
        let entries = c.u32()?;
        let mut t = c.table(entries, 8)?;
        (0..entries).map(|_| t.u64()).collect::<Result<_, _>>()?
    };

    let mut c = Cursor::new(need(stbl, b"stsc", "stbl")?);
    c.version_flags()?;
    let entries = c.u32()?;
    let mut t = c.table(entries, 12)?;
    let mut runs = Vec::with_capacity(entries as usize);
    for _ in 0..entries {
        let first = t.u32()?;
        let per = t.u32()?;
        t.u32()?;
        if first == 0 || runs.last().is_some_and(|&(f, _)| first <= f) {
            return Err(format!("stsc: chunk {first} out of order"));
        }
        runs.push((first, per));
    }
    let mut samples = Vec::with_capacity(n);
    let mut next = 0usize;
    for (ci, &chunk_offset) in chunk_offsets.iter().enumerate() {
        let chunk = ci as u32 + 1;
        let per = runs
            .iter()
            .rev()
            .find(|&&(f, _)| f <= chunk)
            .map_or(0, |&(_, p)| p);
        let mut off = chunk_offset;
        for _ in 0..per {
            let Some(&size) = sizes.get(next) else {
                return Err(format!("stsc/stco: more samples than the {n} of stsz"));
            };
            let end = off.checked_add(u64::from(size)).filter(|&e| e <= file_len).ok_or_else(|| {
                format!("sample {next} ({size} bytes at offset {off}) runs past the end of the file ({file_len} bytes; truncated?)")
            })?;
            samples.push(TrackSample {
                offset: off,
                size,
                pts: dts[next]
                    .saturating_add(offsets_cts[next])
                    .saturating_add(shift),
                keyframe: keyframe[next],
            });
            off = end;
            next += 1;
        }
    }
    if samples.len() != n {
        return Err(format!(
            "stsc/stco place {} of the {n} samples",
            samples.len()
        ));
    }
    Ok((samples, last_duration))
}
