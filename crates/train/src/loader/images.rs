//! One camera frame as the model sees it: decoded (PNG/JPEG, or a video frame unit of the
//! chunk dataset), `resize_with_pad` to the model's square side, optionally augmented, scaled
//! to `[-1, 1]`, channels first. The decoding and resizing come from the image and video
//! crates; this is the one place the loader calls them.

use quovla_image::{decode_rgb, resize_with_pad, ImageInput};
use quovla_model::Rng;

use super::augment::{augment_image, Image};
use crate::config::AugmentConfig;

/// What the model sees of an encoded (PNG/JPEG) camera frame at inference: decoded,
/// `resize_with_pad` to `side`, CHW values in `[-1, 1]` (no augmentation).
pub fn preprocess_image(bytes: &[u8], side: u32) -> std::result::Result<Vec<f32>, String> {
    process_image(bytes, side, None)
}

/// As [`preprocess_image`] for pixels already decoded (a policy server's arrays).
pub fn preprocess_rgb(
    rgb: &quovla_image::RgbImage,
    side: u32,
) -> std::result::Result<Vec<f32>, String> {
    process_rgb(rgb, side, None)
}

/// Decode, resize with padding, augment, scale: CHW values in `[-1, 1]`.
pub(super) fn process_image(
    bytes: &[u8],
    side: u32,
    augment: Option<(&AugmentConfig, bool, Rng)>,
) -> std::result::Result<Vec<f32>, String> {
    let rgb = if quovla_video::is_frame_unit(bytes) {
        // A video feature's frame in a chunk dataset: its group of pictures, decoded here.
        let (rgb, w, h) = quovla_video::decode_frame_unit(bytes).map_err(|e| e.to_string())?;
        quovla_image::RgbImage::from_raw(w, h, rgb).ok_or("decoded frame of the wrong size")?
    } else {
        decode_rgb(&ImageInput::Compressed {
            format: "",
            data: bytes,
        })
        .map_err(|e| e.to_string())?
    };
    process_rgb(&rgb, side, augment)
}

/// Resize with padding, augment, scale: CHW values in `[-1, 1]`.
fn process_rgb(
    rgb: &quovla_image::RgbImage,
    side: u32,
    augment: Option<(&AugmentConfig, bool, Rng)>,
) -> std::result::Result<Vec<f32>, String> {
    let rgb = resize_with_pad(rgb, side, side).map_err(|e| e.to_string())?;
    let mut img = Image {
        w: side as usize,
        h: side as usize,
        px: rgb.as_raw().iter().map(|&v| f32::from(v) / 255.0).collect(),
    };
    if let Some((cfg, wrist, mut rng)) = augment {
        img = augment_image(img, cfg, wrist, &mut rng);
    }
    Ok(to_chw_signed(&img))
}

/// `[0, 1]` HWC → `[-1, 1]` CHW, the layout and range the model takes.
fn to_chw_signed(img: &Image) -> Vec<f32> {
    let n = img.w * img.h;
    let mut out = vec![0f32; 3 * n];
    for (i, p) in img.px.chunks_exact(3).enumerate() {
        for c in 0..3 {
            out[c * n + i] = p[c] * 2.0 - 1.0;
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn undecodable_bytes_are_an_error() {
        // An error, not a panic.
        assert!(process_image(b"not an image", 8, None).is_err());
    }
}
