//! The image checks: every frame's structure (signature, PNG header size, end marker; a video
//! frame unit's layout), and a full decode of the frames that are decoded.

use crate::stats;

/// Cheap structural check of one encoded frame ([`quovla_image::check_encoded`]) and a PNG's
/// header size against the feature's shape.
pub(super) fn check_image_structure(bytes: &[u8], shape: &[u64]) -> Result<(), String> {
    if quovla_video::is_frame_unit(bytes) {
        let (w, h) = quovla_video::check_frame_unit(bytes)?;
        if let [sh, sw, ..] = shape {
            if u64::from(w) != *sw || u64::from(h) != *sh {
                return Err(format!(
                    "video frame unit is {w}×{h}, the feature says {sw}×{sh} (width×height)"
                ));
            }
        }
        return Ok(());
    }
    let png_size = quovla_image::check_encoded(bytes)?;
    if let (Some((w, h)), [sh, sw, ..]) = (png_size, shape) {
        if u64::from(w) != *sw || u64::from(h) != *sh {
            return Err(format!(
                "PNG is {w}×{h}, the feature says {sw}×{sh} (width×height)"
            ));
        }
    }
    Ok(())
}

/// Full decode of one frame, checking its size against the feature's shape.
pub(super) fn decode_image(bytes: &[u8], shape: &[u64]) -> Result<(Vec<u8>, usize, usize), String> {
    let (rgb, w, h) = stats::decode_rgb(bytes)?;
    if let [sh, sw, ..] = shape {
        if w as u64 != *sw || h as u64 != *sh {
            return Err(format!(
                "image decodes to {w}×{h}, the feature says {sw}×{sh}"
            ));
        }
    }
    Ok((rgb, w, h))
}
