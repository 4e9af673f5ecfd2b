//! The image checks: every frame's structure (signature, PNG header size, end marker), and
//! a full decode of the frames that are decoded.

use crate::stats;

/// Cheap structural check of one encoded frame: signature, PNG header size against the
/// feature's shape, and the end marker (a truncated file lacks it).
pub(super) fn check_image_structure(bytes: &[u8], shape: &[u64]) -> Result<(), String> {
    if bytes.starts_with(b"\x89PNG\r\n\x1a\n") {
        let (w, h) = stats::png_size(bytes).ok_or("PNG without a valid IHDR header")?;
        if let [sh, sw, ..] = shape {
            if u64::from(w) != *sw || u64::from(h) != *sh {
                return Err(format!(
                    "PNG is {w}×{h}, the feature says {sw}×{sh} (width×height)"
                ));
            }
        }
        if !bytes.ends_with(&[0, 0, 0, 0, b'I', b'E', b'N', b'D', 0xAE, 0x42, 0x60, 0x82]) {
            return Err("PNG does not end with an IEND chunk (truncated?)".into());
        }
        Ok(())
    } else if bytes.starts_with(&[0xFF, 0xD8, 0xFF]) {
        if !bytes.ends_with(&[0xFF, 0xD9]) {
            return Err("JPEG does not end with an EOI marker (truncated?)".into());
        }
        Ok(())
    } else if bytes.is_empty() {
        Err("empty image".into())
    } else {
        Err("neither PNG nor JPEG (bad signature)".into())
    }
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
