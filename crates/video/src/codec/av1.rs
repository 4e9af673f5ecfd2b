//! AV1: rav1e encodes (one thread per segment; segments run in parallel above); the system's
//! libdav1d (the reference decoder, `libdav1d.so.6`, Debian's `libdav1d6`) decodes, through
//! the few C functions declared in [`ffi`]: the only `unsafe` of the crate, kept in
//! [`Av1Decoder`]. rav1d, its Rust port, was tried first and aborts the process on damaged
//! samples (a panic inside its C API; DESIGN §17).

#![allow(unsafe_code)]

use std::ffi::{c_int, c_void};
use std::ptr::NonNull;

use crate::yuv::Yuv420;

/// rav1e's quantizer index (0–255) for a CRF on svt-av1's and ffmpeg's 0–63 scale, which
/// maps to the AV1 quantizer index ×4 as svt-av1 does.
pub(crate) fn quantizer_for_crf(crf: u8) -> usize {
    (usize::from(crf.min(63)) * 4).min(255)
}

/// Encodes 4:2:0 frames into one AV1 sample per frame (temporal units without their temporal
/// delimiter, as the MP4 binding wants), a keyframe first and every `gop` frames; returns the
/// samples with their keyframe flags and the `av1C` record.
pub(crate) fn encode(
    frames: &[Yuv420],
    crf: u8,
    gop: u32,
    speed: u8,
) -> Result<super::Encoded, String> {
    use rav1e::prelude::*;
    let first = frames.first().ok_or("no frames")?;
    let (width, height) = (first.width, first.height);
    let enc = EncoderConfig {
        width,
        height,
        bit_depth: 8,
        chroma_sampling: ChromaSampling::Cs420,
        pixel_range: PixelRange::Limited,
        min_key_frame_interval: u64::from(gop.max(1)),
        max_key_frame_interval: u64::from(gop.max(1)),
        low_latency: true,
        quantizer: quantizer_for_crf(crf),
        speed_settings: SpeedSettings::from_preset(speed.min(10)),
        ..Default::default()
    };
    let cfg = Config::new().with_encoder_config(enc).with_threads(1);
    let mut ctx: Context<u8> = cfg.new_context().map_err(|e| e.to_string())?;
    let mut config = ctx.container_sequence_header();
    config.truncate(4);
    let (cw, _) = Yuv420::chroma_size(width, height);
    let mut out = Vec::with_capacity(frames.len());
    let drain = |ctx: &mut Context<u8>, out: &mut Vec<(Vec<u8>, bool)>| loop {
        match ctx.receive_packet() {
            Ok(p) => {
                let key = p.frame_type == FrameType::KEY;
                out.push((strip_temporal_delimiter(p.data), key));
            }
            Err(EncoderStatus::Encoded) => continue,
            Err(EncoderStatus::NeedMoreData) | Err(EncoderStatus::LimitReached) => return Ok(()),
            Err(e) => return Err(format!("rav1e: {e}")),
        }
    };
    for f in frames {
        if (f.width, f.height) != (width, height) {
            return Err(format!(
                "frame of {}×{} in a {width}×{height} segment",
                f.width, f.height
            ));
        }
        let mut frame = ctx.new_frame();
        frame.planes[0].copy_from_raw_u8(&f.y, width, 1);
        frame.planes[1].copy_from_raw_u8(&f.u, cw, 1);
        frame.planes[2].copy_from_raw_u8(&f.v, cw, 1);
        ctx.send_frame(frame).map_err(|e| format!("rav1e: {e}"))?;
        drain(&mut ctx, &mut out)?;
    }
    ctx.flush();
    drain(&mut ctx, &mut out)?;
    // The av1C record carries the sequence header as its configOBUs, as ffmpeg writes it.
    let sequence_header = out
        .first()
        .and_then(|(p, _)| sequence_header_obu(p))
        .ok_or("rav1e's first packet has no sequence header")?;
    config.extend_from_slice(sequence_header);
    if out.len() != frames.len() {
        return Err(format!(
            "rav1e gave {} packets for {} frames",
            out.len(),
            frames.len()
        ));
    }
    Ok((out, config))
}

/// Drops a leading temporal delimiter OBU (`0x12 0x00`).
fn strip_temporal_delimiter(mut data: Vec<u8>) -> Vec<u8> {
    if data.starts_with(&[0x12, 0x00]) {
        data.drain(..2);
    }
    data
}

/// OBU type of a sequence header.
const OBU_SEQUENCE_HEADER: u8 = 1;

/// The first sequence header OBU among `obus` (low-overhead format, each with its size
/// field), with its header, as a slice of `obus`; `None` when there is none or a size runs
/// past the end.
fn sequence_header_obu(obus: &[u8]) -> Option<&[u8]> {
    let mut pos = 0;
    while pos < obus.len() {
        let header = obus[pos];
        let kind = (header >> 3) & 0x0f;
        let has_extension = header & 0x04 != 0;
        let has_size = header & 0x02 != 0;
        if header & 0x80 != 0 || !has_size {
            return None;
        }
        let mut at = pos + 1 + usize::from(has_extension);
        let mut size: u64 = 0;
        for i in 0..8 {
            let b = *obus.get(at)?;
            at += 1;
            size |= u64::from(b & 0x7f) << (7 * i);
            if b & 0x80 == 0 {
                break;
            }
        }
        let end = at.checked_add(usize::try_from(size).ok()?)?;
        if end > obus.len() {
            return None;
        }
        if kind == OBU_SEQUENCE_HEADER {
            return Some(&obus[pos..end]);
        }
        pos = end;
    }
    None
}

/// dav1d's C API (dav1d.h, data.h, picture.h of dav1d ≥ 1.0, ABI `libdav1d.so.6`): only the
/// leading fields quovla reads are declared; each struct is given room beyond its real size
/// (dav1d writes whole structs into memory the caller owns).
mod ffi {
    use std::ffi::{c_int, c_void};

    /// `Dav1dSettings` up to its logger (which quovla turns off: errors come back as return
    /// values), then fields left at their defaults.
    #[repr(C, align(16))]
    pub struct Settings {
        pub n_threads: c_int,
        pub max_frame_delay: c_int,
        pub apply_grain: c_int,
        pub operating_point: c_int,
        pub all_layers: c_int,
        pub frame_size_limit: std::ffi::c_uint,
        pub allocator: [*mut c_void; 3],
        pub logger_cookie: *mut c_void,
        pub logger_callback: *mut c_void,
        pub rest: [u8; 1024],
    }

    /// `Dav1dData`: data, size, then the reference and properties dav1d manages.
    #[repr(C, align(16))]
    pub struct Data {
        pub data: *const u8,
        pub sz: usize,
        pub rest: [u8; 256],
    }

    /// `Dav1dPicture`: headers, planes, strides, parameters, then what dav1d manages.
    #[repr(C, align(16))]
    pub struct Picture {
        pub seq_hdr: *mut c_void,
        pub frame_hdr: *mut c_void,
        pub data: [*mut c_void; 3],
        pub stride: [isize; 2],
        pub w: c_int,
        pub h: c_int,
        pub layout: c_int,
        pub bpc: c_int,
        pub rest: [u8; 1024],
    }

    /// `DAV1D_PIXEL_LAYOUT_I420`.
    pub const PIXEL_LAYOUT_I420: c_int = 1;

    extern "C" {
        pub fn dav1d_default_settings(s: *mut Settings);
        pub fn dav1d_open(c_out: *mut *mut c_void, s: *const Settings) -> c_int;
        pub fn dav1d_send_data(c: *mut c_void, data: *mut Data) -> c_int;
        pub fn dav1d_get_picture(c: *mut c_void, out: *mut Picture) -> c_int;
        pub fn dav1d_close(c_out: *mut *mut c_void);
        pub fn dav1d_data_create(data: *mut Data, sz: usize) -> *mut u8;
        pub fn dav1d_data_unref(data: *mut Data);
        pub fn dav1d_picture_unref(p: *mut Picture);
    }
}

/// A dav1d decoder, one thread, no frame delay: each temporal unit gives its frame at once.
pub(crate) struct Av1Decoder {
    ctx: NonNull<c_void>,
    /// A sequence header was sent (a frame before one is refused here, not by dav1d).
    has_sequence_header: bool,
}

// SAFETY: the context is owned by this value alone and used from one thread at a time
// (`&mut self`); dav1d contexts may move between threads.
unsafe impl Send for Av1Decoder {}

/// `-EAGAIN` as dav1d returns it: no picture ready yet / input not consumed.
const DAV1D_EAGAIN: c_int = -libc::EAGAIN;

fn zeroed<T>() -> Box<T> {
    // SAFETY: only used for the ffi structs, plain old data for which all-zero is valid.
    unsafe { Box::new(std::mem::zeroed()) }
}

impl Av1Decoder {
    /// `config` is the `av1C` record: its marker is checked, and the sequence header it
    /// carries is sent before any sample.
    pub(crate) fn new(config: &[u8]) -> Result<Self, String> {
        if config.len() < 4 || config[0] & 0x80 == 0 {
            return Err("av1C record too short or without its marker bit".into());
        }
        let sequence_header = sequence_header_obu(&config[4..]);
        let mut settings = zeroed::<ffi::Settings>();
        let mut ctx: *mut c_void = std::ptr::null_mut();
        // SAFETY: dav1d_default_settings fills the settings it is given (smaller than ours);
        // dav1d_open writes the context pointer.
        let res = unsafe {
            ffi::dav1d_default_settings(&mut *settings);
            settings.n_threads = 1;
            settings.max_frame_delay = 1;
            settings.logger_callback = std::ptr::null_mut();
            ffi::dav1d_open(&mut ctx, &*settings)
        };
        let ctx = NonNull::new(ctx)
            .filter(|_| res == 0)
            .ok_or_else(|| format!("dav1d_open failed ({res})"))?;
        let mut decoder = Av1Decoder {
            ctx,
            has_sequence_header: false,
        };
        if let Some(obu) = sequence_header {
            if !decoder.decode(obu)?.is_empty() {
                return Err("the av1C record holds a picture".into());
            }
        }
        Ok(decoder)
    }

    pub(crate) fn decode(&mut self, sample: &[u8]) -> Result<Vec<Yuv420>, String> {
        if !self.has_sequence_header {
            if sequence_header_obu(sample).is_none() {
                return Err("no AV1 sequence header before the first frame".into());
            }
            self.has_sequence_header = true;
        }
        if sample.is_empty() {
            return Err("an empty sample".into());
        }
        let mut data = zeroed::<ffi::Data>();
        // SAFETY: dav1d_data_create allocates `sample.len()` bytes and points `data` at them;
        // the copy stays inside that allocation.
        unsafe {
            let ptr = ffi::dav1d_data_create(&mut *data, sample.len());
            if ptr.is_null() {
                return Err("dav1d_data_create failed".into());
            }
            std::ptr::copy_nonoverlapping(sample.as_ptr(), ptr, sample.len());
        }
        let mut frames = Vec::new();
        let result = loop {
            // SAFETY: `ctx` is open; `data` is a valid Dav1dData, updated in place.
            let res = unsafe { ffi::dav1d_send_data(self.ctx.as_ptr(), &mut *data) };
            if res == 0 {
                if data.sz == 0 {
                    break Ok(());
                }
                continue;
            }
            if res != DAV1D_EAGAIN {
                break Err(format!("corrupt AV1 data (dav1d error {res})"));
            }
            // The decoder wants its output drained before it takes more.
            match self.picture() {
                Ok(Some(f)) => frames.push(f),
                Ok(None) => break Err("AV1 decoder stalled".into()),
                Err(e) => break Err(e),
            }
        };
        // SAFETY: releases what dav1d_data_create allocated (a no-op once consumed).
        unsafe { ffi::dav1d_data_unref(&mut *data) };
        result?;
        while let Some(f) = self.picture()? {
            frames.push(f);
        }
        Ok(frames)
    }

    pub(crate) fn flush(&mut self) -> Result<Vec<Yuv420>, String> {
        let mut frames = Vec::new();
        while let Some(f) = self.picture()? {
            frames.push(f);
        }
        Ok(frames)
    }

    /// The next decoded picture, copied out, or `None` when none is ready.
    fn picture(&mut self) -> Result<Option<Yuv420>, String> {
        let mut pic = zeroed::<ffi::Picture>();
        // SAFETY: `ctx` is open; `pic` is written by the call.
        let res = unsafe { ffi::dav1d_get_picture(self.ctx.as_ptr(), &mut *pic) };
        if res == DAV1D_EAGAIN {
            return Ok(None);
        }
        if res != 0 {
            return Err(format!("corrupt AV1 data (dav1d error {res})"));
        }
        let out = copy_picture(&pic);
        // SAFETY: `pic` came from dav1d_get_picture and is released once.
        unsafe { ffi::dav1d_picture_unref(&mut *pic) };
        out.map(Some)
    }
}

/// Copies an 8-bit 4:2:0 picture's planes.
fn copy_picture(pic: &ffi::Picture) -> Result<Yuv420, String> {
    if pic.bpc != 8 || pic.layout != ffi::PIXEL_LAYOUT_I420 {
        return Err(format!(
            "unsupported AV1 picture: {} bits, layout {} (quovla reads 8-bit 4:2:0)",
            pic.bpc, pic.layout
        ));
    }
    let (w, h) = (pic.w.max(0) as usize, pic.h.max(0) as usize);
    let (cw, ch) = Yuv420::chroma_size(w, h);
    let copy = |plane: usize, stride: isize, pw: usize, ph: usize| -> Result<Vec<u8>, String> {
        let base = pic.data[plane] as *const u8;
        if base.is_null() || stride < pw as isize {
            return Err("picture without data, or a stride shorter than its width".into());
        }
        let mut out = Vec::with_capacity(pw * ph);
        for row in 0..ph {
            // SAFETY: dav1d's picture planes hold `ph` rows of `stride` bytes, each row at
            // least `pw` pixels wide (checked above).
            let line =
                unsafe { std::slice::from_raw_parts(base.offset(row as isize * stride), pw) };
            out.extend_from_slice(line);
        }
        Ok(out)
    };
    Ok(Yuv420 {
        width: w,
        height: h,
        y: copy(0, pic.stride[0], w, h)?,
        u: copy(1, pic.stride[1], cw, ch)?,
        v: copy(2, pic.stride[1], cw, ch)?,
    })
}

impl Drop for Av1Decoder {
    fn drop(&mut self) {
        let mut ctx = self.ctx.as_ptr();
        // SAFETY: closes the context opened in `new`, once.
        unsafe { ffi::dav1d_close(&mut ctx) };
    }
}
