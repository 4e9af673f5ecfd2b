//! RGB ↔ YUV 4:2:0 (8-bit, BT.601, limited range): the conversion ffmpeg's swscale applies
//! to untagged video, so frames quovla encodes and LeRobot decodes (and the reverse) agree.

/// One 8-bit 4:2:0 picture, planes tightly packed.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Yuv420 {
    /// Width in pixels.
    pub width: usize,
    /// Height in pixels.
    pub height: usize,
    /// Luma, `width × height`.
    pub y: Vec<u8>,
    /// Cb, `ceil(width/2) × ceil(height/2)`.
    pub u: Vec<u8>,
    /// Cr, same size as `u`.
    pub v: Vec<u8>,
}

impl Yuv420 {
    /// Chroma plane width and height.
    pub fn chroma_size(width: usize, height: usize) -> (usize, usize) {
        (width.div_ceil(2), height.div_ceil(2))
    }

    /// The picture as packed RGB8 ([`yuv420_to_rgb`] of its tightly packed planes); `None`
    /// when a plane is shorter than its size.
    pub fn to_rgb(&self) -> Option<Vec<u8>> {
        let (cw, _) = Self::chroma_size(self.width, self.height);
        yuv420_to_rgb(
            [&self.y, &self.u, &self.v],
            [self.width, cw, cw],
            self.width,
            self.height,
        )
    }
}

fn clamp_u8(v: i32) -> u8 {
    v.clamp(0, 255) as u8
}

/// Converts packed RGB8 (`width × height × 3` bytes, row-major) to 4:2:0; chroma from the
/// mean of each 2×2 block. `None` when `rgb` is not exactly that long.
pub fn rgb_to_yuv420(rgb: &[u8], width: usize, height: usize) -> Option<Yuv420> {
    if width == 0 || height == 0 || rgb.len() != width.checked_mul(height)?.checked_mul(3)? {
        return None;
    }
    let mut y = vec![0u8; width * height];
    for (dst, px) in y.iter_mut().zip(rgb.chunks_exact(3)) {
        let (r, g, b) = (px[0] as i32, px[1] as i32, px[2] as i32);
        *dst = clamp_u8(((66 * r + 129 * g + 25 * b + 128) >> 8) + 16);
    }
    let (cw, ch) = Yuv420::chroma_size(width, height);
    let mut u = vec![0u8; cw * ch];
    let mut v = vec![0u8; cw * ch];
    for cy in 0..ch {
        for cx in 0..cw {
            let (mut r, mut g, mut b, mut n) = (0i32, 0i32, 0i32, 0i32);
            for yy in (2 * cy)..(2 * cy + 2).min(height) {
                for xx in (2 * cx)..(2 * cx + 2).min(width) {
                    let p = (yy * width + xx) * 3;
                    r += rgb[p] as i32;
                    g += rgb[p + 1] as i32;
                    b += rgb[p + 2] as i32;
                    n += 1;
                }
            }
            let (r, g, b) = ((r + n / 2) / n, (g + n / 2) / n, (b + n / 2) / n);
            u[cy * cw + cx] = clamp_u8(((-38 * r - 74 * g + 112 * b + 128) >> 8) + 128);
            v[cy * cw + cx] = clamp_u8(((112 * r - 94 * g - 18 * b + 128) >> 8) + 128);
        }
    }
    Some(Yuv420 {
        width,
        height,
        y,
        u,
        v,
    })
}

/// Converts 4:2:0 planes with the given strides to packed RGB8 (chroma repeated over its
/// 2×2 block). `None` when a plane is too short for its stride and size.
pub fn yuv420_to_rgb(
    planes: [&[u8]; 3],
    strides: [usize; 3],
    width: usize,
    height: usize,
) -> Option<Vec<u8>> {
    let (cw, ch) = Yuv420::chroma_size(width, height);
    let fits = |plane: &[u8], stride: usize, w: usize, h: usize| {
        h == 0
            || (stride >= w
                && (h - 1).checked_mul(stride).and_then(|v| v.checked_add(w)) <= Some(plane.len()))
    };
    if !fits(planes[0], strides[0], width, height)
        || !fits(planes[1], strides[1], cw, ch)
        || !fits(planes[2], strides[2], cw, ch)
    {
        return None;
    }
    let mut rgb = vec![0u8; width * height * 3];
    for row in 0..height {
        let yrow = &planes[0][row * strides[0]..row * strides[0] + width];
        let urow = &planes[1][(row / 2) * strides[1]..(row / 2) * strides[1] + cw];
        let vrow = &planes[2][(row / 2) * strides[2]..(row / 2) * strides[2] + cw];
        let out = &mut rgb[row * width * 3..(row + 1) * width * 3];
        for (col, px) in out.chunks_exact_mut(3).enumerate() {
            let c = 298 * (yrow[col] as i32 - 16);
            let d = urow[col / 2] as i32 - 128;
            let e = vrow[col / 2] as i32 - 128;
            px[0] = clamp_u8((c + 409 * e + 128) >> 8);
            px[1] = clamp_u8((c - 100 * d - 208 * e + 128) >> 8);
            px[2] = clamp_u8((c + 516 * d + 128) >> 8);
        }
    }
    Some(rgb)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_of_flat_colours_is_close() {
        for &(r, g, b) in &[
            (0u8, 0u8, 0u8),
            (255, 255, 255),
            (200, 30, 90),
            (12, 240, 7),
        ] {
            let rgb: Vec<u8> = std::iter::repeat_n([r, g, b], 5 * 3).flatten().collect();
            let yuv = rgb_to_yuv420(&rgb, 5, 3).expect("size");
            assert_eq!((yuv.u.len(), yuv.v.len()), (6, 6));
            let back = yuv420_to_rgb([&yuv.y, &yuv.u, &yuv.v], [5, 3, 3], 5, 3).expect("planes");
            for (a, b) in rgb.iter().zip(&back) {
                assert!((*a as i32 - *b as i32).abs() <= 3, "{rgb:?} → {back:?}");
            }
        }
    }

    #[test]
    fn wrong_sizes_are_refused() {
        assert!(rgb_to_yuv420(&[0; 11], 2, 2).is_none());
        assert!(rgb_to_yuv420(&[], 0, 0).is_none());
        assert!(yuv420_to_rgb([&[0; 3], &[0; 1], &[0; 1]], [2, 1, 1], 2, 2).is_none());
    }
}
