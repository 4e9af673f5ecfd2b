//! openpi's training augmentation (`preprocess_observation`, after its PyTorch port; see
//! the module doc of `loader`) on a `[0, 1]` HWC float image: crop and resize back, rotate,
//! colour jitter.

use quovla_model::Rng;

use crate::config::AugmentConfig;

/// An HWC float image.
#[derive(Debug, Clone, PartialEq)]
pub(super) struct Image {
    /// Width.
    pub(super) w: usize,
    /// Height.
    pub(super) h: usize,
    /// `h × w × 3` values, row-major.
    pub(super) px: Vec<f32>,
}

impl Image {
    /// Channel `c` of pixel (`x`, `y`).
    pub(super) fn at(&self, x: usize, y: usize, c: usize) -> f32 {
        self.px[(y * self.w + x) * 3 + c]
    }
}

/// openpi's training augmentation on a `[0, 1]` HWC image (see the module doc). Draws, in
/// order: crop top, crop left, angle (all three only for non-wrist cameras), then the
/// brightness, contrast and saturation factors.
pub(super) fn augment_image(
    mut img: Image,
    cfg: &AugmentConfig,
    wrist: bool,
    rng: &mut Rng,
) -> Image {
    if !wrist {
        let ch = ((img.h as f64 * cfg.crop_scale) as usize).max(1);
        let cw = ((img.w as f64 * cfg.crop_scale) as usize).max(1);
        let top = rng.below((img.h - ch) as u64 + 1) as usize;
        let left = rng.below((img.w - cw) as u64 + 1) as usize;
        let angle = rng.uniform_range(-cfg.rotate_deg, cfg.rotate_deg);
        if (ch, cw) != (img.h, img.w) {
            img = crop_resize(&img, top, left, ch, cw);
        }
        if angle != 0.0 {
            img = rotate(&img, angle);
        }
    }
    let brightness = rng.uniform_range(1.0 - cfg.brightness, 1.0 + cfg.brightness) as f32;
    let contrast = rng.uniform_range(1.0 - cfg.contrast, 1.0 + cfg.contrast) as f32;
    let saturation = rng.uniform_range(1.0 - cfg.saturation, 1.0 + cfg.saturation) as f32;
    color_jitter(&mut img, brightness, contrast, saturation);
    img
}

/// Crops `ch × cw` at (`top`, `left`) and resizes back to the image's size, bilinearly with
/// half-pixel centres (`interpolate(mode="bilinear", align_corners=False)`).
fn crop_resize(img: &Image, top: usize, left: usize, ch: usize, cw: usize) -> Image {
    let (w, h) = (img.w, img.h);
    let mut px = vec![0f32; w * h * 3];
    let src = |dst: usize, out: usize, inp: usize| -> (usize, usize, f32) {
        let s = ((dst as f64 + 0.5) * inp as f64 / out as f64 - 0.5).max(0.0);
        let i0 = (s.floor() as usize).min(inp - 1);
        let i1 = (i0 + 1).min(inp - 1);
        (i0, i1, (s - i0 as f64) as f32)
    };
    for y in 0..h {
        let (y0, y1, fy) = src(y, h, ch);
        for x in 0..w {
            let (x0, x1, fx) = src(x, w, cw);
            for c in 0..3 {
                let a = img.at(left + x0, top + y0, c);
                let b = img.at(left + x1, top + y0, c);
                let d = img.at(left + x0, top + y1, c);
                let e = img.at(left + x1, top + y1, c);
                let top_row = a + (b - a) * fx;
                let bottom = d + (e - d) * fx;
                px[(y * w + x) * 3 + c] = top_row + (bottom - top_row) * fy;
            }
        }
    }
    Image { w, h, px }
}

/// Rotates by `deg` degrees (counter-clockwise on screen for positive angles) about the centre:
/// each output pixel samples the input bilinearly at its rotated position; outside is black.
fn rotate(img: &Image, deg: f64) -> Image {
    let (w, h) = (img.w, img.h);
    let (sin, cos) = deg.to_radians().sin_cos();
    let (cx, cy) = ((w as f64 - 1.0) / 2.0, (h as f64 - 1.0) / 2.0);
    let mut px = vec![0f32; w * h * 3];
    let get = |x: i64, y: i64, c: usize| -> f32 {
        if x < 0 || y < 0 || x >= w as i64 || y >= h as i64 {
            0.0
        } else {
            img.at(x as usize, y as usize, c)
        }
    };
    for y in 0..h {
        for x in 0..w {
            let (dx, dy) = (x as f64 - cx, y as f64 - cy);
            // Inverse rotation: where this output pixel comes from (y grows downwards).
            let sx = cx + dx * cos - dy * sin;
            let sy = cy + dx * sin + dy * cos;
            let (x0, y0) = (sx.floor(), sy.floor());
            let (fx, fy) = ((sx - x0) as f32, (sy - y0) as f32);
            let (x0, y0) = (x0 as i64, y0 as i64);
            for c in 0..3 {
                let a = get(x0, y0, c);
                let b = get(x0 + 1, y0, c);
                let d = get(x0, y0 + 1, c);
                let e = get(x0 + 1, y0 + 1, c);
                let t = a + (b - a) * fx;
                let u = d + (e - d) * fx;
                px[(y * w + x) * 3 + c] = t + (u - t) * fy;
            }
        }
    }
    Image { w, h, px }
}

/// Brightness, contrast, saturation, clamp (in that order).
fn color_jitter(img: &mut Image, brightness: f32, contrast: f32, saturation: f32) {
    img.px.iter_mut().for_each(|v| *v *= brightness);
    let mean =
        (img.px.iter().map(|&v| f64::from(v)).sum::<f64>() / img.px.len().max(1) as f64) as f32;
    img.px
        .iter_mut()
        .for_each(|v| *v = (*v - mean) * contrast + mean);
    for p in img.px.chunks_exact_mut(3) {
        let gray = (p[0] + p[1] + p[2]) / 3.0;
        for v in p.iter_mut() {
            *v = (gray + (*v - gray) * saturation).clamp(0.0, 1.0);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn image_ops() {
        let mut rng = Rng::new(1);
        let img = Image {
            w: 4,
            h: 3,
            px: (0..36).map(|_| rng.uniform() as f32).collect(),
        };
        // A crop of the whole image resized to itself is the identity; rotating by 0 too.
        assert_eq!(crop_resize(&img, 0, 0, 3, 4), img);
        let r0 = rotate(&img, 0.0);
        for (a, b) in r0.px.iter().zip(&img.px) {
            assert!((a - b).abs() < 1e-6);
        }
        // A quarter turn of a square image moves pixels around the centre.
        let sq = Image {
            w: 3,
            h: 3,
            px: (0..27).map(|i| (i / 3) as f32 / 9.0).collect(),
        };
        let q = rotate(&sq, 90.0);
        // Output (x=2, y=1) samples input (x=1, y=2) for +90°: sx = cx + dx cos − dy sin.
        assert!((q.at(2, 1, 0) - sq.at(1, 2, 0)).abs() < 1e-5);
        assert!((q.at(1, 1, 0) - sq.at(1, 1, 0)).abs() < 1e-6);
        // A 2×2 crop of a 4×4 ramp resized back doubles it (half-pixel centres).
        let ramp = Image {
            w: 4,
            h: 4,
            px: (0..48).map(|i| ((i / 3) % 4) as f32).collect(),
        };
        let c = crop_resize(&ramp, 0, 0, 2, 2);
        let row: Vec<f32> = (0..4).map(|x| c.at(x, 0, 0)).collect();
        assert_eq!(row, vec![0.0, 0.25, 0.75, 1.0]);
        // Colour jitter: factors 1 change nothing; brightness scales; saturation 0 is grey.
        let mut j = img.clone();
        color_jitter(&mut j, 1.0, 1.0, 1.0);
        for (a, b) in j.px.iter().zip(&img.px) {
            assert!((a - b).abs() < 1e-6);
        }
        let mut d = img.clone();
        color_jitter(&mut d, 0.5, 1.0, 1.0);
        assert!((d.px[5] - img.px[5] * 0.5).abs() < 1e-6);
        let mut g = img.clone();
        color_jitter(&mut g, 1.0, 1.0, 0.0);
        for p in g.px.chunks_exact(3) {
            assert!((p[0] - p[1]).abs() < 1e-6 && (p[1] - p[2]).abs() < 1e-6);
        }
        // Wrist cameras: no geometry, so a uniform image stays uniform (only colour changes).
        let flat = Image {
            w: 8,
            h: 8,
            px: vec![0.5; 192],
        };
        let cfg = AugmentConfig::default();
        let w = augment_image(flat.clone(), &cfg, true, &mut Rng::new(2));
        assert!(w.px.iter().all(|&v| (v - w.px[0]).abs() < 1e-6));
        // Others get rotated: darker corners appear (black comes in from outside).
        let o = augment_image(flat, &cfg, false, &mut Rng::new(2));
        let (lo, hi) =
            o.px.iter()
                .fold((f32::MAX, f32::MIN), |(a, b), &v| (a.min(v), b.max(v)));
        assert!(hi - lo > 1e-3, "{lo} {hi}");
        assert!(o.px.iter().all(|&v| (0.0..=1.0).contains(&v)));
    }
}
