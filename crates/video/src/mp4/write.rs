//! The MP4 writer: `ftyp`, one `mdat` the samples stream into, and `moov` at the end with
//! one video track at a constant frame rate.

use std::fs::File;
use std::io::{BufWriter, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

use super::boxes::{put_box, put_full_box};
use crate::codec::VideoCodec;
use crate::error::VideoError;
use crate::segment::Segment;

/// The track's timescale for `fps`, as ffmpeg's MP4 muxer picks it: `fps` doubled until it is
/// at least 10000 (10 fps → 10240, 30 fps → 15360). Each frame lasts `timescale / fps` ticks, a
/// power of two, so frame `i` is presented at exactly `i / fps` seconds.
pub(crate) fn timescale_for(fps: u32) -> u32 {
    let mut t = fps;
    while t < 10_000 {
        t *= 2;
    }
    t
}

/// The movie header's timescale (milliseconds).
const MOVIE_TIMESCALE: u32 = 1000;

/// Appends [`Segment`]s to one MP4 file. Nothing is readable until [`finish`](Self::finish)
/// writes the index; the caller builds the file under a temporary name (the dataset writer's
/// staging folder).
pub struct Mp4Writer {
    path: PathBuf,
    out: BufWriter<File>,
    codec: VideoCodec,
    width: u32,
    height: u32,
    fps: u32,
    config: Option<bytes::Bytes>,
    /// File offset of the `mdat` box header.
    mdat_start: u64,
    /// File offset where the next sample goes.
    pos: u64,
    sizes: Vec<u32>,
    offsets: Vec<u64>,
    /// 1-based numbers of the sync samples.
    keyframes: Vec<u32>,
}

impl std::fmt::Debug for Mp4Writer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Mp4Writer")
            .field("path", &self.path)
            .field("frames", &self.sizes.len())
            .finish()
    }
}

impl Mp4Writer {
    /// Creates `path` for `width × height` video at `fps` frames per second.
    pub fn create(
        path: &Path,
        codec: VideoCodec,
        width: u32,
        height: u32,
        fps: u32,
    ) -> Result<Self, VideoError> {
        let io = |e| VideoError::io(path, e);
        if fps == 0 || fps > 1_000_000 || width > 0xffff || height > 0xffff {
            return Err(VideoError::Encode {
                codec: codec.name(),
                message: format!("cannot write {width}×{height} at {fps} fps"),
            });
        }
        let mut out = BufWriter::new(File::create(path).map_err(io)?);
        let mut head = Vec::new();
        let mut ftyp = Vec::new();
        ftyp.extend_from_slice(b"isom");
        ftyp.extend_from_slice(&0x200u32.to_be_bytes());
        for brand in [b"isom", b"iso2", codec.sample_entry(), b"mp41"] {
            ftyp.extend_from_slice(brand);
        }
        put_box(&mut head, b"ftyp", &ftyp);
        let mdat_start = head.len() as u64;
        // A 64-bit mdat header; its size is filled in by `finish`.
        head.extend_from_slice(&1u32.to_be_bytes());
        head.extend_from_slice(b"mdat");
        head.extend_from_slice(&0u64.to_be_bytes());
        out.write_all(&head).map_err(io)?;
        Ok(Mp4Writer {
            path: path.to_path_buf(),
            out,
            codec,
            width,
            height,
            fps,
            config: None,
            mdat_start,
            pos: head.len() as u64,
            sizes: Vec::new(),
            offsets: Vec::new(),
            keyframes: Vec::new(),
        })
    }

    /// The file being written.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Frames written so far.
    pub fn frames(&self) -> u64 {
        self.sizes.len() as u64
    }

    /// Sample bytes written so far (what LeRobot's file-size rule counts, near enough: the
    /// index adds a few bytes per frame).
    pub fn bytes(&self) -> u64 {
        self.pos - self.mdat_start
    }

    /// Appends a segment; returns the index of its first frame in the file. The segment must
    /// match the file's codec, size and (after the first) decoder configuration, and start
    /// with a keyframe.
    pub fn append(&mut self, segment: &Segment) -> Result<u64, VideoError> {
        let bad = |message: String| VideoError::Encode {
            codec: self.codec.name(),
            message: format!("{}: {message}", self.path.display()),
        };
        if segment.codec != self.codec
            || (segment.width, segment.height) != (self.width, self.height)
        {
            return Err(bad(format!(
                "a {} {}×{} segment in a {} {}×{} file",
                segment.codec, segment.width, segment.height, self.codec, self.width, self.height
            )));
        }
        match &self.config {
            None => self.config = Some(segment.config.clone()),
            Some(c) if *c == segment.config => {}
            Some(_) => {
                return Err(bad(
                    "the segment's decoder configuration differs from the file's".into(),
                ))
            }
        }
        if !segment.samples.first().is_some_and(|s| s.keyframe) {
            return Err(bad("a segment must start with a keyframe".into()));
        }
        if self.sizes.len() + segment.samples.len() > u32::MAX as usize {
            return Err(bad("too many frames for one file".into()));
        }
        let first = self.frames();
        for s in &segment.samples {
            let size = u32::try_from(s.data.len())
                .map_err(|_| bad(format!("a sample of {} bytes", s.data.len())))?;
            self.out
                .write_all(&s.data)
                .map_err(|e| VideoError::io(&self.path, e))?;
            self.offsets.push(self.pos);
            self.sizes.push(size);
            if s.keyframe {
                self.keyframes.push(self.sizes.len() as u32);
            }
            self.pos += u64::from(size);
        }
        Ok(first)
    }

    /// Writes the index (`moov`), fills in the `mdat` size and syncs the file.
    pub fn finish(mut self) -> Result<(), VideoError> {
        let moov = self.moov();
        let io = |e| VideoError::io(&self.path, e);
        self.out.write_all(&moov).map_err(io)?;
        self.out
            .seek(SeekFrom::Start(self.mdat_start + 8))
            .map_err(io)?;
        self.out
            .write_all(&(self.pos - self.mdat_start).to_be_bytes())
            .map_err(io)?;
        let file = self
            .out
            .into_inner()
            .map_err(|e| VideoError::io(&self.path, e.into_error()))?;
        file.sync_all().map_err(|e| VideoError::io(&self.path, e))
    }

    fn moov(&self) -> Vec<u8> {
        let n = self.sizes.len() as u64;
        let timescale = timescale_for(self.fps);
        let ticks_per_frame = timescale / self.fps;
        let media_duration = n * u64::from(ticks_per_frame);
        let movie_duration = (n * u64::from(MOVIE_TIMESCALE)).div_ceil(u64::from(self.fps));
        let mut moov = Vec::new();
        put_full_box(&mut moov, b"mvhd", 1, 0, &mvhd(movie_duration));
        let mut trak = Vec::new();
        put_full_box(
            &mut trak,
            b"tkhd",
            1,
            3,
            &tkhd(movie_duration, self.width, self.height),
        );
        let mut mdia = Vec::new();
        put_full_box(&mut mdia, b"mdhd", 1, 0, &mdhd(timescale, media_duration));
        let mut hdlr = vec![0u8; 4];
        hdlr.extend_from_slice(b"vide");
        hdlr.extend_from_slice(&[0; 12]);
        hdlr.extend_from_slice(b"VideoHandler\0");
        put_full_box(&mut mdia, b"hdlr", 0, 0, &hdlr);
        let mut minf = Vec::new();
        put_full_box(&mut minf, b"vmhd", 0, 1, &[0; 8]);
        let mut dref = Vec::new();
        dref.extend_from_slice(&1u32.to_be_bytes());
        put_full_box(&mut dref, b"url ", 0, 1, &[]);
        let mut dinf = Vec::new();
        put_full_box(&mut dinf, b"dref", 0, 0, &dref);
        put_box(&mut minf, b"dinf", &dinf);
        put_box(&mut minf, b"stbl", &self.stbl());
        put_box(&mut mdia, b"minf", &minf);
        put_box(&mut trak, b"mdia", &mdia);
        put_box(&mut moov, b"trak", &trak);
        let mut out = Vec::new();
        put_box(&mut out, b"moov", &moov);
        out
    }

    fn stbl(&self) -> Vec<u8> {
        let n = self.sizes.len() as u32;
        let mut stbl = Vec::new();
        let mut stsd = 1u32.to_be_bytes().to_vec();
        put_box(&mut stsd, self.codec.sample_entry(), &self.sample_entry());
        put_full_box(&mut stbl, b"stsd", 0, 0, &stsd);
        let mut stts = Vec::new();
        if n > 0 {
            stts.extend_from_slice(&1u32.to_be_bytes());
            stts.extend_from_slice(&n.to_be_bytes());
            stts.extend_from_slice(&(timescale_for(self.fps) / self.fps).to_be_bytes());
        } else {
            stts.extend_from_slice(&0u32.to_be_bytes());
        }
        put_full_box(&mut stbl, b"stts", 0, 0, &stts);
        if self.keyframes.len() < self.sizes.len() {
            let mut stss = (self.keyframes.len() as u32).to_be_bytes().to_vec();
            for k in &self.keyframes {
                stss.extend_from_slice(&k.to_be_bytes());
            }
            put_full_box(&mut stbl, b"stss", 0, 0, &stss);
        }
        // One chunk per sample: the chunk table is then the sample offsets.
        let mut stsc = Vec::new();
        if n > 0 {
            stsc.extend_from_slice(&1u32.to_be_bytes());
            for v in [1u32, 1, 1] {
                stsc.extend_from_slice(&v.to_be_bytes());
            }
        } else {
            stsc.extend_from_slice(&0u32.to_be_bytes());
        }
        put_full_box(&mut stbl, b"stsc", 0, 0, &stsc);
        let mut stsz = 0u32.to_be_bytes().to_vec();
        stsz.extend_from_slice(&n.to_be_bytes());
        for s in &self.sizes {
            stsz.extend_from_slice(&s.to_be_bytes());
        }
        put_full_box(&mut stbl, b"stsz", 0, 0, &stsz);
        let wide = self
            .offsets
            .last()
            .is_some_and(|&o| o > u64::from(u32::MAX));
        let mut co = n.to_be_bytes().to_vec();
        for &o in &self.offsets {
            if wide {
                co.extend_from_slice(&o.to_be_bytes());
            } else {
                co.extend_from_slice(&(o as u32).to_be_bytes());
            }
        }
        put_full_box(&mut stbl, if wide { b"co64" } else { b"stco" }, 0, 0, &co);
        stbl
    }

    /// The visual sample entry (ISO/IEC 14496-12 §12.1.3) with the codec's configuration.
    fn sample_entry(&self) -> Vec<u8> {
        let mut e = vec![0u8; 6];
        e.extend_from_slice(&1u16.to_be_bytes()); // data_reference_index
        e.extend_from_slice(&[0; 16]); // pre_defined, reserved
        e.extend_from_slice(&(self.width as u16).to_be_bytes());
        e.extend_from_slice(&(self.height as u16).to_be_bytes());
        e.extend_from_slice(&0x0048_0000u32.to_be_bytes()); // 72 dpi
        e.extend_from_slice(&0x0048_0000u32.to_be_bytes());
        e.extend_from_slice(&[0; 4]);
        e.extend_from_slice(&1u16.to_be_bytes()); // frame_count
        let mut name = [0u8; 32];
        let label = b"quovla";
        name[0] = label.len() as u8;
        name[1..1 + label.len()].copy_from_slice(label);
        e.extend_from_slice(&name);
        e.extend_from_slice(&0x0018u16.to_be_bytes()); // depth
        e.extend_from_slice(&(-1i16).to_be_bytes());
        put_box(
            &mut e,
            self.codec.config_box(),
            self.config.as_deref().unwrap_or(&[]),
        );
        e
    }
}

const MATRIX: [u32; 9] = [0x0001_0000, 0, 0, 0, 0x0001_0000, 0, 0, 0, 0x4000_0000];

fn mvhd(duration: u64) -> Vec<u8> {
    let mut p = Vec::new();
    p.extend_from_slice(&[0; 16]); // creation, modification (v1: 64-bit each)
    p.extend_from_slice(&MOVIE_TIMESCALE.to_be_bytes());
    p.extend_from_slice(&duration.to_be_bytes());
    p.extend_from_slice(&0x0001_0000u32.to_be_bytes()); // rate 1.0
    p.extend_from_slice(&0x0100u16.to_be_bytes()); // volume 1.0
    p.extend_from_slice(&[0; 10]);
    for m in MATRIX {
        p.extend_from_slice(&m.to_be_bytes());
    }
    p.extend_from_slice(&[0; 24]);
    p.extend_from_slice(&2u32.to_be_bytes()); // next_track_ID
    p
}

fn tkhd(duration: u64, width: u32, height: u32) -> Vec<u8> {
    let mut p = Vec::new();
    p.extend_from_slice(&[0; 16]);
    p.extend_from_slice(&1u32.to_be_bytes()); // track_ID
    p.extend_from_slice(&[0; 4]);
    p.extend_from_slice(&duration.to_be_bytes());
    p.extend_from_slice(&[0; 8]);
    p.extend_from_slice(&[0; 8]); // layer, alternate_group, volume, reserved
    for m in MATRIX {
        p.extend_from_slice(&m.to_be_bytes());
    }
    p.extend_from_slice(&(width << 16).to_be_bytes());
    p.extend_from_slice(&(height << 16).to_be_bytes());
    p
}

fn mdhd(timescale: u32, duration: u64) -> Vec<u8> {
    let mut p = Vec::new();
    p.extend_from_slice(&[0; 16]);
    p.extend_from_slice(&timescale.to_be_bytes());
    p.extend_from_slice(&duration.to_be_bytes());
    p.extend_from_slice(&0x55c4u16.to_be_bytes()); // language "und"
    p.extend_from_slice(&[0; 2]);
    p
}
