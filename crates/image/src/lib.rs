//! Camera frames, the one image path of the workspace: decode (`sensor_msgs/Image` raw
//! encodings, JPEG/PNG bytes), resize with openpi's `resize_with_pad` semantics, encode PNG or
//! JPEG.
//!
//! The converter (logs → frames), the dataset's stats and validator (frames → pixels), the
//! trainer's loader and the policy server all decode and resize through this crate, so a frame
//! means the same pixels everywhere. Every function works on one image; callers run frames in
//! parallel. [`codec_floor`] runs the per-frame work over a list of images so a benchmark can
//! compare a conversion with the bare codec cost.

use std::io::Cursor;

use image::codecs::png::{CompressionType, FilterType as PngFilter, PngEncoder};
use image::{ExtendedColorType, ImageEncoder, ImageReader, Limits};
/// The pixel buffer every function here takes and returns (the `image` crate's).
pub use image::{Rgb, RgbImage};
use rayon::prelude::*;

use serde::{Deserialize, Serialize};

/// Encoded image format of a camera feature.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ImageFormat {
    /// PNG, lossless (the default).
    #[default]
    Png,
    /// JPEG at `quality`.
    Jpeg,
}

impl ImageFormat {
    /// `png` or `jpeg`.
    pub fn as_str(self) -> &'static str {
        match self {
            ImageFormat::Png => "png",
            ImageFormat::Jpeg => "jpeg",
        }
    }

    /// File extension of a frame (`png`, `jpg`: the `path` field of a LeRobot image struct).
    pub fn extension(self) -> &'static str {
        match self {
            ImageFormat::Png => "png",
            ImageFormat::Jpeg => "jpg",
        }
    }
}

/// PNG compression effort.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PngCompression {
    /// Fastest (the default: the codec is the cost of a conversion).
    #[default]
    Fast,
    /// zlib's default level.
    Default,
    /// Smallest files, slowest.
    Best,
}

/// The largest side accepted, so a damaged header cannot size a huge allocation.
pub const MAX_SIDE: u32 = 16_384;

/// Why an image could not be converted.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ImageError {
    /// A raw encoding we do not convert (depth images, Bayer, YUV, …).
    #[error("encoding `{encoding}` is not supported: {why}")]
    UnsupportedEncoding {
        /// The `encoding` field.
        encoding: String,
        /// Why, and what is supported.
        why: String,
    },
    /// A raw image whose size fields do not fit its data.
    #[error("{width}×{height} image with step {step}: {problem}")]
    Geometry {
        /// `width`.
        width: u32,
        /// `height`.
        height: u32,
        /// `step` (bytes per row).
        step: u32,
        /// What does not fit.
        problem: String,
    },
    /// Compressed data that does not decode.
    #[error("{format} data does not decode: {message}")]
    Decode {
        /// `jpeg`, `png`, or what the `format` field said.
        format: String,
        /// The decoder's message.
        message: String,
    },
    /// Resizing failed (should not happen for valid RGB buffers).
    #[error("resize failed: {message}")]
    Resize {
        /// The resizer's message.
        message: String,
    },
    /// The encoder failed (should not happen for valid RGB buffers).
    #[error("{format} encoding failed: {message}")]
    Encode {
        /// `png` or `jpeg`.
        format: String,
        /// The encoder's message.
        message: String,
    },
}

/// One camera frame as a message carries it.
#[derive(Debug, Clone, Copy)]
pub enum ImageInput<'a> {
    /// `sensor_msgs/Image`.
    Raw {
        /// Pixels per row.
        width: u32,
        /// Rows.
        height: u32,
        /// `rgb8`, `bgr8`, `rgba8`, `bgra8`, `mono8`, `mono16`.
        encoding: &'a str,
        /// Bytes per row.
        step: u32,
        /// For `mono16`: most significant byte first.
        big_endian: bool,
        /// `step × height` bytes.
        data: &'a [u8],
    },
    /// `sensor_msgs/CompressedImage`.
    Compressed {
        /// The `format` field (`jpeg`, `png`, `rgb8; jpeg compressed bgr8`, …).
        format: &'a str,
        /// The encoded bytes.
        data: &'a [u8],
    },
}

/// Output encoding and its parameter.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OutputFormat {
    /// PNG with this compression effort.
    Png(PngCompression),
    /// JPEG with this quality (1–100).
    Jpeg(u8),
    /// Packed RGB8, no container: frames a video encoder compresses downstream.
    Raw,
}

impl OutputFormat {
    /// The image format without its parameter (`None` for raw frames).
    pub fn format(self) -> Option<ImageFormat> {
        match self {
            OutputFormat::Png(_) => Some(ImageFormat::Png),
            OutputFormat::Jpeg(_) => Some(ImageFormat::Jpeg),
            OutputFormat::Raw => None,
        }
    }
}

/// Decodes any supported input to 8-bit RGB: alpha is dropped, grey is replicated, 16-bit
/// grey is scaled to 8 bits (`round(v / 257)`, full range), BGR is swapped.
pub fn decode_rgb(input: &ImageInput<'_>) -> Result<RgbImage, ImageError> {
    match *input {
        ImageInput::Raw {
            width,
            height,
            encoding,
            step,
            big_endian,
            data,
        } => decode_raw(width, height, encoding, step, big_endian, data),
        ImageInput::Compressed { format, data } => decode_compressed(format, data),
    }
}

fn decode_raw(
    width: u32,
    height: u32,
    encoding: &str,
    step: u32,
    big_endian: bool,
    data: &[u8],
) -> Result<RgbImage, ImageError> {
    let geometry = |problem: String| ImageError::Geometry {
        width,
        height,
        step,
        problem,
    };
    let bpp: usize = match encoding {
        "rgb8" | "bgr8" => 3,
        "rgba8" | "bgra8" => 4,
        "mono8" | "8UC1" => 1,
        "mono16" => 2,
        "16UC1" | "32FC1" | "16SC1" => {
            return Err(ImageError::UnsupportedEncoding {
                encoding: encoding.into(),
                why: "depth images are not camera features here (their units are not colours); \
                      supported: rgb8, bgr8, rgba8, bgra8, mono8, mono16"
                    .into(),
            })
        }
        _ => {
            return Err(ImageError::UnsupportedEncoding {
                encoding: encoding.into(),
                why: "supported: rgb8, bgr8, rgba8, bgra8, mono8, mono16".into(),
            })
        }
    };
    if width == 0 || height == 0 || width > MAX_SIDE || height > MAX_SIDE {
        return Err(geometry(format!("sides must be 1 to {MAX_SIDE} pixels")));
    }
    let (w, h, step_us) = (width as usize, height as usize, step as usize);
    let row = w * bpp;
    if step_us < row {
        return Err(geometry(format!(
            "step is smaller than width × {bpp} bytes ({row})"
        )));
    }
    let expected = step_us * h;
    if data.len() != expected {
        return Err(geometry(format!(
            "data has {} bytes, step × height is {expected}",
            data.len()
        )));
    }
    let mut out = Vec::with_capacity(w * h * 3);
    for r in data.chunks_exact(step_us) {
        let px = &r[..row];
        match encoding {
            "rgb8" => out.extend_from_slice(px),
            "bgr8" => px
                .chunks_exact(3)
                .for_each(|p| out.extend_from_slice(&[p[2], p[1], p[0]])),
            "rgba8" => px
                .chunks_exact(4)
                .for_each(|p| out.extend_from_slice(&p[..3])),
            "bgra8" => px
                .chunks_exact(4)
                .for_each(|p| out.extend_from_slice(&[p[2], p[1], p[0]])),
            "mono16" => px.chunks_exact(2).for_each(|p| {
                let v = if big_endian {
                    u16::from_be_bytes([p[0], p[1]])
                } else {
                    u16::from_le_bytes([p[0], p[1]])
                };
                let g = ((u32::from(v) * 255 + 32_767) / 65_535) as u8;
                out.extend_from_slice(&[g, g, g]);
            }),
            // mono8 / 8UC1
            _ => px.iter().for_each(|&g| out.extend_from_slice(&[g, g, g])),
        }
    }
    RgbImage::from_raw(width, height, out)
        .ok_or_else(|| geometry("internal: buffer size mismatch".into()))
}

fn decode_compressed(format: &str, data: &[u8]) -> Result<RgbImage, ImageError> {
    let lower = format.to_ascii_lowercase();
    if lower.contains("compresseddepth") {
        return Err(ImageError::UnsupportedEncoding {
            encoding: format.into(),
            why: "compressed depth images are not camera features here".into(),
        });
    }
    // The bytes decide, not the `format` text: image_transport writes `bgr8; jpeg compressed
    // bgr8`, and some drivers leave it empty.
    let fmt = match image::guess_format(data) {
        Ok(f @ (image::ImageFormat::Jpeg | image::ImageFormat::Png)) => f,
        _ => {
            return Err(ImageError::Decode {
                format: if format.is_empty() {
                    "compressed".into()
                } else {
                    format.into()
                },
                message: "the data is neither a JPEG nor a PNG (no magic bytes)".into(),
            })
        }
    };
    let name = if fmt == image::ImageFormat::Jpeg {
        "jpeg"
    } else {
        "png"
    };
    if fmt == image::ImageFormat::Jpeg {
        // The JPEG decoder fills a truncated scan with grey rather than failing (as libjpeg
        // does with a warning); a complete JPEG ends with the EOI marker, possibly followed by
        // zero padding.
        let end = data.iter().rposition(|&b| b != 0).map_or(0, |i| i + 1);
        if !data[..end].ends_with(&[0xff, 0xd9]) {
            return Err(ImageError::Decode {
                format: name.into(),
                message: "truncated: no end-of-image marker (FF D9)".into(),
            });
        }
    }
    let mut reader = ImageReader::with_format(Cursor::new(data), fmt);
    let mut limits = Limits::default();
    limits.max_image_width = Some(MAX_SIDE);
    limits.max_image_height = Some(MAX_SIDE);
    limits.max_alloc = Some(1 << 30);
    reader.limits(limits);
    let img = reader.decode().map_err(|e| ImageError::Decode {
        format: name.into(),
        message: e.to_string(),
    })?;
    Ok(img.into_rgb8())
}

/// Width and height from a PNG's IHDR header, without decoding.
pub fn png_size(bytes: &[u8]) -> Option<(u32, u32)> {
    if bytes.len() < 24 || !bytes.starts_with(PNG_SIGNATURE) || &bytes[12..16] != b"IHDR" {
        return None;
    }
    let w = u32::from_be_bytes([bytes[16], bytes[17], bytes[18], bytes[19]]);
    let h = u32::from_be_bytes([bytes[20], bytes[21], bytes[22], bytes[23]]);
    Some((w, h))
}

const PNG_SIGNATURE: &[u8] = b"\x89PNG\r\n\x1a\n";
const PNG_IEND: &[u8] = &[0, 0, 0, 0, b'I', b'E', b'N', b'D', 0xAE, 0x42, 0x60, 0x82];

/// A cheap structural check of encoded PNG or JPEG bytes, without decoding: the signature,
/// a PNG's IHDR header, and the end marker (a truncated file lacks it). Returns a PNG's size
/// (a JPEG's needs its frame header parsed: `None`).
pub fn check_encoded(bytes: &[u8]) -> Result<Option<(u32, u32)>, String> {
    if bytes.starts_with(PNG_SIGNATURE) {
        let size = png_size(bytes).ok_or("PNG without a valid IHDR header")?;
        if !bytes.ends_with(PNG_IEND) {
            return Err("PNG does not end with an IEND chunk (truncated?)".into());
        }
        Ok(Some(size))
    } else if bytes.starts_with(&[0xFF, 0xD8, 0xFF]) {
        if !bytes.ends_with(&[0xFF, 0xD9]) {
            return Err("JPEG does not end with an EOI marker (truncated?)".into());
        }
        Ok(None)
    } else if bytes.is_empty() {
        Err("empty image".into())
    } else {
        Err("neither PNG nor JPEG (bad signature)".into())
    }
}

/// Decodes PNG or JPEG bytes (the format read from the bytes, as in a dataset's image column)
/// to 8-bit RGB, with [`decode_rgb`]'s conversions and checks.
pub fn decode_encoded(data: &[u8]) -> Result<RgbImage, ImageError> {
    decode_compressed("", data)
}

/// openpi's `resize_with_pad`: scale by `max(w / W, h / H)` so the image fits inside `W×H`
/// with its aspect kept (sides truncated to integers, as openpi's `int()` does), then centre it
/// on black, the odd pixel of padding going to the bottom/right. Scaling is Pillow's
/// `Image.resize(..., BILINEAR)` (what openpi calls): a triangle filter whose support widens
/// when shrinking, i.e. antialiased linear like `jax.image.resize(..., "linear")`, in Pillow's
/// fixed-point arithmetic (`fast_image_resize`, whose SIMD paths give the same bytes as its
/// scalar one). An image already `W×H` is returned unchanged.
pub fn resize_with_pad(img: &RgbImage, width: u32, height: u32) -> Result<RgbImage, ImageError> {
    let (cw, ch) = img.dimensions();
    if (cw, ch) == (width, height) {
        return Ok(img.clone());
    }
    let (rw, rh) = resized_size(cw, ch, width, height);
    let scaled;
    let src = if (rw, rh) == (cw, ch) {
        img
    } else {
        scaled = scale_bilinear(img, rw, rh)?;
        &scaled
    };
    if (rw, rh) == (width, height) {
        return Ok(src.clone());
    }
    let (w, rw, rh) = (width as usize, rw as usize, rh as usize);
    let left = (w - rw) / 2;
    let top = (height as usize - rh) / 2;
    let mut out = vec![0u8; w * height as usize * 3];
    for (y, row) in src.as_raw().chunks_exact(rw * 3).enumerate() {
        let at = ((top + y) * w + left) * 3;
        out[at..at + rw * 3].copy_from_slice(row);
    }
    RgbImage::from_raw(width, height, out).ok_or_else(|| resize_error("buffer size mismatch"))
}

fn resize_error(message: impl std::fmt::Display) -> ImageError {
    ImageError::Resize {
        message: message.to_string(),
    }
}

/// Pillow's BILINEAR convolution resize of an RGB image.
fn scale_bilinear(img: &RgbImage, width: u32, height: u32) -> Result<RgbImage, ImageError> {
    use fast_image_resize as fir;
    let src = fir::images::ImageRef::new(
        img.width(),
        img.height(),
        img.as_raw(),
        fir::PixelType::U8x3,
    )
    .map_err(resize_error)?;
    let mut dst = fir::images::Image::new(width, height, fir::PixelType::U8x3);
    let options = fir::ResizeOptions::new()
        .resize_alg(fir::ResizeAlg::Convolution(fir::FilterType::Bilinear));
    fir::Resizer::new()
        .resize(&src, &mut dst, &options)
        .map_err(resize_error)?;
    RgbImage::from_raw(width, height, dst.into_vec())
        .ok_or_else(|| resize_error("buffer size mismatch"))
}

/// The size the image is scaled to before padding (openpi's arithmetic, in f64 like Python).
pub fn resized_size(cw: u32, ch: u32, width: u32, height: u32) -> (u32, u32) {
    let ratio = f64::max(
        f64::from(cw) / f64::from(width),
        f64::from(ch) / f64::from(height),
    );
    let rw = (f64::from(cw) / ratio) as u32;
    let rh = (f64::from(ch) / ratio) as u32;
    (rw.clamp(1, width), rh.clamp(1, height))
}

/// Encodes an RGB image.
pub fn encode(img: &RgbImage, output: OutputFormat) -> Result<Vec<u8>, ImageError> {
    let (w, h) = img.dimensions();
    let mut buf = Vec::new();
    let result =
        match output {
            OutputFormat::Png(c) => {
                let compression = match c {
                    PngCompression::Fast => CompressionType::Fast,
                    PngCompression::Default => CompressionType::Default,
                    PngCompression::Best => CompressionType::Best,
                };
                PngEncoder::new_with_quality(&mut buf, compression, PngFilter::Adaptive)
                    .write_image(img.as_raw(), w, h, ExtendedColorType::Rgb8)
            }
            OutputFormat::Jpeg(q) => return encode_jpeg(img, q),
            OutputFormat::Raw => return Ok(img.as_raw().clone()),
        };
    result.map_err(|e| ImageError::Encode {
        format: output.format().map_or("raw", ImageFormat::as_str).into(),
        message: e.to_string(),
    })?;
    Ok(buf)
}

/// Baseline JPEG with the IJG quality scaling of the standard tables and no chroma
/// subsampling (4:4:4 at every quality, as image's encoder wrote before). `jpeg-encoder`, whose
/// AVX2 colour conversion and DCT are picked at run time: deterministic on one machine whatever
/// the thread count, but a CPU without AVX2 (or aarch64) writes slightly different bytes.
fn encode_jpeg(img: &RgbImage, quality: u8) -> Result<Vec<u8>, ImageError> {
    let err = |message: String| ImageError::Encode {
        format: "jpeg".into(),
        message,
    };
    let (w, h) = img.dimensions();
    let side = |v: u32| u16::try_from(v).map_err(|_| err(format!("{w}×{h} is too large")));
    let (w16, h16) = (side(w)?, side(h)?);
    let mut buf = Vec::with_capacity(img.as_raw().len() / 8);
    let mut encoder = jpeg_encoder::Encoder::new(&mut buf, quality.clamp(1, 100));
    encoder.set_sampling_factor(jpeg_encoder::SamplingFactor::F_1_1);
    encoder
        .encode(img.as_raw(), w16, h16, jpeg_encoder::ColorType::Rgb)
        .map_err(|e| err(e.to_string()))?;
    Ok(buf)
}

/// An encoded frame image.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct EncodedImage {
    /// PNG or JPEG bytes.
    pub bytes: Vec<u8>,
    /// Output width.
    pub width: u32,
    /// Output height.
    pub height: u32,
}

/// The per-frame work: decode, optionally `resize_with_pad` to `(width, height)`, encode.
pub fn process_image(
    input: &ImageInput<'_>,
    resize: Option<(u32, u32)>,
    output: OutputFormat,
) -> Result<EncodedImage, ImageError> {
    let rgb = decode_rgb(input)?;
    let rgb = match resize {
        Some((w, h)) => resize_with_pad(&rgb, w, h)?,
        None => rgb,
    };
    let bytes = encode(&rgb, output)?;
    Ok(EncodedImage {
        bytes,
        width: rgb.width(),
        height: rgb.height(),
    })
}

/// The bare codec floor for a benchmark: [`process_image`] over every input, in parallel on
/// rayon's pool exactly as the extractor schedules frames, with no log reading or sync.
pub fn codec_floor(
    inputs: &[ImageInput<'_>],
    resize: Option<(u32, u32)>,
    output: OutputFormat,
) -> Vec<Result<EncodedImage, ImageError>> {
    inputs
        .par_iter()
        .map(|i| process_image(i, resize, output))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn raw<'a>(w: u32, h: u32, enc: &'a str, step: u32, data: &'a [u8]) -> ImageInput<'a> {
        ImageInput::Raw {
            width: w,
            height: h,
            encoding: enc,
            step,
            big_endian: false,
            data,
        }
    }

    #[test]
    fn raw_encodings_become_rgb() {
        let px = |img: &RgbImage, x, y| img.get_pixel(x, y).0;
        let rgb = decode_rgb(&raw(2, 1, "rgb8", 6, &[1, 2, 3, 4, 5, 6])).expect("rgb8");
        assert_eq!((px(&rgb, 0, 0), px(&rgb, 1, 0)), ([1, 2, 3], [4, 5, 6]));
        let bgr = decode_rgb(&raw(2, 1, "bgr8", 6, &[1, 2, 3, 4, 5, 6])).expect("bgr8");
        assert_eq!((px(&bgr, 0, 0), px(&bgr, 1, 0)), ([3, 2, 1], [6, 5, 4]));
        let bgra = decode_rgb(&raw(1, 1, "bgra8", 4, &[1, 2, 3, 99])).expect("bgra8");
        assert_eq!(px(&bgra, 0, 0), [3, 2, 1]);
        let rgba = decode_rgb(&raw(1, 1, "rgba8", 4, &[1, 2, 3, 99])).expect("rgba8");
        assert_eq!(px(&rgba, 0, 0), [1, 2, 3]);
        // Row padding (step > width × bpp) is skipped.
        let mono = decode_rgb(&raw(1, 2, "mono8", 2, &[7, 0, 9, 0])).expect("mono8");
        assert_eq!((px(&mono, 0, 0), px(&mono, 0, 1)), ([7, 7, 7], [9, 9, 9]));
        let m16 = [0xff, 0xff, 0x00, 0x80, 0x01, 0x01];
        let le = decode_rgb(&raw(3, 1, "mono16", 6, &m16)).expect("mono16");
        // 65535 → 255, 0x8000 → 128, 0x0101 (257) → 1.
        assert_eq!(
            (px(&le, 0, 0), px(&le, 1, 0), px(&le, 2, 0)),
            ([255; 3], [128; 3], [1; 3])
        );
        let be = decode_rgb(&ImageInput::Raw {
            width: 1,
            height: 1,
            encoding: "mono16",
            step: 2,
            big_endian: true,
            data: &[0x80, 0x00],
        })
        .expect("mono16 be");
        assert_eq!(px(&be, 0, 0), [128; 3]);
    }

    #[test]
    fn bad_raw_images_are_refused() {
        let e = decode_rgb(&raw(2, 2, "rgb8", 6, &[0; 11])).expect_err("short");
        assert!(
            e.to_string()
                .contains("data has 11 bytes, step × height is 12"),
            "{e}"
        );
        let e = decode_rgb(&raw(2, 2, "rgb8", 5, &[0; 10])).expect_err("step");
        assert!(e.to_string().contains("step is smaller"), "{e}");
        let e = decode_rgb(&raw(1, 1, "16UC1", 2, &[0; 2])).expect_err("depth");
        assert!(e.to_string().contains("depth"), "{e}");
        let e = decode_rgb(&raw(1, 1, "yuv422", 2, &[0; 2])).expect_err("yuv");
        assert!(e.to_string().contains("supported: rgb8"), "{e}");
        let e = decode_rgb(&raw(0, 1, "rgb8", 0, &[])).expect_err("empty");
        assert!(matches!(e, ImageError::Geometry { .. }));
    }

    #[test]
    fn compressed_round_trip_and_corruption() {
        let mut img = RgbImage::new(8, 4);
        img.put_pixel(1, 1, image::Rgb([200, 10, 10]));
        let png = encode(&img, OutputFormat::Png(PngCompression::Fast)).expect("png");
        let back = decode_rgb(&ImageInput::Compressed {
            format: "png",
            data: &png,
        })
        .expect("decode png");
        assert_eq!(back, img);
        let jpeg = encode(&img, OutputFormat::Jpeg(90)).expect("jpeg");
        assert_eq!(&jpeg[..2], &[0xff, 0xd8]);
        let back = decode_rgb(&ImageInput::Compressed {
            format: "rgb8; jpeg compressed bgr8",
            data: &jpeg,
        })
        .expect("decode jpeg");
        assert_eq!(back.dimensions(), (8, 4));
        for cut in [jpeg.len() - 1, jpeg.len() * 2 / 3, 40] {
            let e = decode_rgb(&ImageInput::Compressed {
                format: "jpeg",
                data: &jpeg[..cut],
            })
            .expect_err("truncated");
            assert!(
                e.to_string().contains("truncated") || e.to_string().contains("Not enough"),
                "{e}"
            );
        }
        let mut padded = jpeg.clone();
        padded.extend([0, 0, 0]);
        assert!(decode_rgb(&ImageInput::Compressed {
            format: "jpeg",
            data: &padded,
        })
        .is_ok());
        let truncated_png = &png[..png.len() - 20];
        assert!(decode_rgb(&ImageInput::Compressed {
            format: "png",
            data: truncated_png,
        })
        .is_err());
        let e = decode_rgb(&ImageInput::Compressed {
            format: "jpeg",
            data: b"not an image at all",
        })
        .expect_err("garbage");
        assert!(e.to_string().contains("neither a JPEG nor a PNG"), "{e}");
    }

    #[test]
    fn resize_with_pad_geometry() {
        // openpi's arithmetic, checked against Python: (w, h, W, H) -> (rw, rh).
        assert_eq!(resized_size(80, 60, 96, 96), (96, 72));
        assert_eq!(resized_size(64, 64, 96, 96), (96, 96));
        assert_eq!(resized_size(640, 480, 224, 224), (224, 168));
        assert_eq!(resized_size(100, 30, 50, 50), (50, 15));
        // A wide white image on a square canvas: white band centred vertically, black above
        // and below; the odd padding row goes to the bottom.
        let white = RgbImage::from_pixel(100, 30, image::Rgb([255, 255, 255]));
        let out = resize_with_pad(&white, 50, 50).expect("resize");
        assert_eq!(out.dimensions(), (50, 50));
        // 35 rows of padding: 17 on top, 18 below.
        let row_is = |y: u32, v: u8| (0..50).all(|x| out.get_pixel(x, y).0 == [v, v, v]);
        assert!(row_is(16, 0) && !row_is(17, 0));
        assert!(row_is(17, 255) && row_is(31, 255));
        assert!(row_is(32, 0) && row_is(49, 0));
        // A tall image pads left and right.
        let tall = RgbImage::from_pixel(30, 60, image::Rgb([255, 255, 255]));
        let out = resize_with_pad(&tall, 40, 40).expect("resize");
        // scaled to 20×40, 10 columns of black each side.
        let col_is = |x: u32, v: u8| (0..40).all(|y| out.get_pixel(x, y).0 == [v, v, v]);
        assert!(col_is(9, 0) && col_is(10, 255) && col_is(29, 255) && col_is(30, 0));
        // Same size: unchanged.
        assert_eq!(resize_with_pad(&tall, 30, 60).expect("resize"), tall);
    }

    #[test]
    fn process_and_floor_agree() {
        let data: Vec<u8> = (0..80 * 60 * 3).map(|i| (i % 251) as u8).collect();
        let input = raw(80, 60, "rgb8", 240, &data);
        let one = process_image(
            &input,
            Some((64, 64)),
            OutputFormat::Png(PngCompression::Fast),
        )
        .expect("process");
        assert_eq!((one.width, one.height), (64, 64));
        let floor = codec_floor(
            &[input, input],
            Some((64, 64)),
            OutputFormat::Png(PngCompression::Fast),
        );
        assert_eq!(floor.len(), 2);
        for r in floor {
            assert_eq!(r.expect("floor"), one);
        }
    }
}
