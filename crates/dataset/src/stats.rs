//! Per-feature statistics in LeRobot's shape: `min, max, mean, std, count, q01, q10, q50,
//! q90, q99`.
//!
//! Numbers: exact, and quantiles are numpy's default ("linear") quantiles of the whole
//! dataset — not LeRobot's histogram estimate, not an average of per-episode quantiles
//! (DESIGN §5). Float columns (state, action, extra vectors, timestamp) go through
//! `quovla-stats` (exact two-pass, bounded memory); the integer index columns are kept as
//! runs ([`IntStats`]); images are 8-bit, so a 256-bin histogram per channel
//! ([`ImageStats`]) is exact and merges exactly across episodes.

use crate::error::{Error, Result};

/// Quantile keys and levels, LeRobot's `DEFAULT_QUANTILES`.
pub const QUANTILES: [(&str, f64); 5] = [
    ("q01", 0.01),
    ("q10", 0.10),
    ("q50", 0.50),
    ("q90", 0.90),
    ("q99", 0.99),
];

/// Statistics of one feature, one value per dimension (per channel for images).
#[derive(Debug, Clone, PartialEq)]
pub struct FeatureStats {
    /// Per-dimension minimum.
    pub min: Vec<f64>,
    /// Per-dimension maximum.
    pub max: Vec<f64>,
    /// Per-dimension mean.
    pub mean: Vec<f64>,
    /// Per-dimension population standard deviation.
    pub std: Vec<f64>,
    /// Frames counted (for images: frames sampled, as LeRobot counts them).
    pub count: u64,
    /// `q01, q10, q50, q90, q99`, each per dimension.
    pub quantiles: [Vec<f64>; 5],
}

impl FeatureStats {
    /// The stats as named lists in LeRobot's order; `image` wraps each value as `[[v]]`
    /// (shape `(3,1,1)`).
    pub fn to_json(&self, image: bool) -> serde_json::Value {
        let wrap = |v: &[f64]| -> serde_json::Value {
            if image {
                serde_json::Value::Array(
                    v.iter()
                        .map(|x| serde_json::json!([[json_f64(*x)]]))
                        .collect(),
                )
            } else {
                serde_json::Value::Array(v.iter().map(|x| json_f64(*x)).collect())
            }
        };
        let mut m = serde_json::Map::new();
        m.insert("min".into(), wrap(&self.min));
        m.insert("max".into(), wrap(&self.max));
        m.insert("mean".into(), wrap(&self.mean));
        m.insert("std".into(), wrap(&self.std));
        m.insert("count".into(), serde_json::json!([self.count]));
        for (i, (k, _)) in QUANTILES.iter().enumerate() {
            m.insert((*k).into(), wrap(&self.quantiles[i]));
        }
        serde_json::Value::Object(m)
    }

    /// `(name, values)` in LeRobot's order, `count` excluded.
    pub fn named(&self) -> Vec<(&'static str, &[f64])> {
        let mut out: Vec<(&'static str, &[f64])> = vec![
            ("min", &self.min),
            ("max", &self.max),
            ("mean", &self.mean),
            ("std", &self.std),
        ];
        for (i, (k, _)) in QUANTILES.iter().enumerate() {
            out.push((k, &self.quantiles[i]));
        }
        out
    }
}

fn json_f64(x: f64) -> serde_json::Value {
    // Inputs are checked finite, so this only guards sums that overflow to infinity.
    serde_json::Number::from_f64(x)
        .map(serde_json::Value::Number)
        .unwrap_or(serde_json::Value::Null)
}

impl From<quovla_stats::Stats> for FeatureStats {
    fn from(s: quovla_stats::Stats) -> Self {
        FeatureStats {
            min: s.min,
            max: s.max,
            mean: s.mean,
            std: s.std,
            count: s.count,
            quantiles: [s.q01, s.q10, s.q50, s.q90, s.q99],
        }
    }
}

/// Exact stats of one episode's float column (`rows × dim`, row-major), by `quovla-stats`.
pub(crate) fn float_stats(values: &[f32], dim: usize) -> Result<FeatureStats, String> {
    quovla_stats::Stats::exact_from_slice(values, dim)
        .map(FeatureStats::from)
        .map_err(|e| e.to_string())
}

/// Exact stats of an integer column held as runs: `len` consecutive values from `start`,
/// each `mult` times. Every default integer column of an episode is one run
/// (`frame_index` 0..len, `index` from..to, `episode_index` and `task_index` constant), so
/// the dataset's stats cost one run per episode instead of one value per frame.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct IntStats {
    runs: Vec<(i64, u64, u64)>,
}

impl IntStats {
    /// Adds `start, start+1, …, start+len−1`, each `mult` times.
    pub fn add_run(&mut self, start: i64, len: u64, mult: u64) {
        if len > 0 && mult > 0 {
            self.runs.push((start, len, mult));
        }
    }

    /// Adds another accumulator's values.
    pub fn merge(&mut self, other: &IntStats) {
        self.runs.extend_from_slice(&other.runs);
    }

    fn count_le(&self, v: i64) -> u64 {
        self.runs
            .iter()
            .map(|&(start, len, mult)| {
                let below = (i128::from(v) - i128::from(start) + 1).clamp(0, i128::from(len));
                below as u64 * mult
            })
            .sum()
    }

    /// The statistics; `None` when empty.
    pub fn finish(&self) -> Option<FeatureStats> {
        let n: u64 = self.runs.iter().map(|&(_, len, mult)| len * mult).sum();
        if n == 0 {
            return None;
        }
        let min = self.runs.iter().map(|r| r.0).min()?;
        let max = self.runs.iter().map(|r| r.0 + r.1 as i64 - 1).max()?;
        // Σx and Σx² in i128 from the closed forms of arithmetic series: exact.
        let (mut sum, mut sumsq) = (0i128, 0i128);
        for &(start, len, mult) in &self.runs {
            let (a, l, m) = (i128::from(start), i128::from(len), i128::from(mult));
            let s1 = l * (l - 1) / 2;
            let s2 = (l - 1) * l * (2 * l - 1) / 6;
            sum += m * (l * a + s1);
            sumsq += m * (l * a * a + 2 * a * s1 + s2);
        }
        let nn = i128::from(n);
        let mean = sum as f64 / n as f64;
        let var = (nn * sumsq - sum * sum) as f64 / (n as f64 * n as f64);
        let kth = |k: u64| -> f64 {
            // Smallest v with more than k values ≤ v.
            let (mut lo, mut hi) = (min, max);
            while lo < hi {
                let mid = lo + (hi - lo) / 2;
                if self.count_le(mid) > k {
                    hi = mid;
                } else {
                    lo = mid + 1;
                }
            }
            lo as f64
        };
        let mut s = FeatureStats {
            min: vec![min as f64],
            max: vec![max as f64],
            mean: vec![mean],
            std: vec![var.max(0.0).sqrt()],
            count: n,
            quantiles: Default::default(),
        };
        for (i, (_, q)) in QUANTILES.iter().enumerate() {
            s.quantiles[i].push(linear_quantile(kth, n, *q));
        }
        Some(s)
    }
}

/// numpy's default quantile (method "linear") of `n` sorted values given by `at(k)`.
fn linear_quantile(at: impl Fn(u64) -> f64, n: u64, q: f64) -> f64 {
    let pos = q * (n - 1) as f64;
    let lo = pos.floor();
    let t = pos - lo;
    let lo = lo as u64;
    let hi = (lo + 1).min(n - 1);
    let (a, b) = (at(lo), at(hi));
    // numpy's _lerp: the second form for t ≥ 0.5 keeps the result monotone in t.
    if t >= 0.5 {
        b - (b - a) * (1.0 - t)
    } else {
        a + (b - a) * t
    }
}

/// Exact per-channel statistics of 8-bit RGB pixels, reported scaled to `[0, 1]`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ImageStats {
    /// One 256-bin histogram per channel (R, G, B).
    histograms: Vec<[u64; 256]>,
    frames: u64,
}

impl Default for ImageStats {
    fn default() -> Self {
        ImageStats {
            histograms: vec![[0; 256]; 3],
            frames: 0,
        }
    }
}

impl ImageStats {
    /// Adds one decoded frame (interleaved RGB8, `width × height × 3`), downsampled as LeRobot
    /// does before its stats (`auto_downsample_height_width`).
    pub fn add_frame(&mut self, rgb: &[u8], width: usize, height: usize) {
        let step = downsample_step(width, height);
        for y in (0..height).step_by(step) {
            for x in (0..width).step_by(step) {
                let p = (y * width + x) * 3;
                if let Some(px) = rgb.get(p..p + 3) {
                    for (h, &v) in self.histograms.iter_mut().zip(px) {
                        h[v as usize] += 1;
                    }
                }
            }
        }
        self.frames += 1;
    }

    /// Adds another accumulator's pixels and frames.
    pub fn merge(&mut self, other: &ImageStats) {
        for (a, b) in self.histograms.iter_mut().zip(&other.histograms) {
            for (x, y) in a.iter_mut().zip(b) {
                *x += y;
            }
        }
        self.frames += other.frames;
    }

    /// The statistics (3 channels); `None` before any frame was added.
    pub fn finish(&self) -> Option<FeatureStats> {
        let n: u64 = self.histograms[0].iter().sum();
        if n == 0 {
            return None;
        }
        let mut s = FeatureStats {
            min: vec![],
            max: vec![],
            mean: vec![],
            std: vec![],
            count: self.frames,
            quantiles: Default::default(),
        };
        for h in &self.histograms {
            let min = h.iter().position(|&c| c > 0).unwrap_or(0);
            let max = h.iter().rposition(|&c| c > 0).unwrap_or(0);
            let sum: f64 = h
                .iter()
                .enumerate()
                .map(|(v, &c)| v as f64 * c as f64)
                .sum();
            let mean = sum / n as f64;
            let var = h
                .iter()
                .enumerate()
                .map(|(v, &c)| (v as f64 - mean).powi(2) * c as f64)
                .sum::<f64>()
                / n as f64;
            let kth = |k: u64| -> f64 {
                let mut acc = 0u64;
                for (v, &c) in h.iter().enumerate() {
                    acc += c;
                    if acc > k {
                        return v as f64;
                    }
                }
                max as f64
            };
            s.min.push(min as f64 / 255.0);
            s.max.push(max as f64 / 255.0);
            s.mean.push(mean / 255.0);
            s.std.push(var.sqrt() / 255.0);
            for (i, (_, q)) in QUANTILES.iter().enumerate() {
                s.quantiles[i].push(linear_quantile(kth, n, *q) / 255.0);
            }
        }
        Some(s)
    }
}

/// LeRobot's `auto_downsample_height_width`: frames whose larger side is 300 px or more are
/// strided to about 150 px.
fn downsample_step(width: usize, height: usize) -> usize {
    if width.max(height) < 300 {
        return 1;
    }
    let factor = if width > height {
        width / 150
    } else {
        height / 150
    };
    factor.max(1)
}

/// LeRobot's `sample_indices`: which frames of an episode feed the image stats.
pub fn sample_indices(len: usize) -> Vec<usize> {
    if len == 0 {
        return vec![];
    }
    let min = 100.min(len);
    let num = ((len as f64).powf(0.75) as usize).clamp(0, 10_000).max(min);
    if num == 1 {
        return vec![0];
    }
    // np.round(np.linspace(0, len-1, num)): i·step, then round half to even.
    let step = (len - 1) as f64 / (num - 1) as f64;
    (0..num)
        .map(|i| {
            if i == num - 1 {
                len - 1
            } else {
                round_half_even(i as f64 * step) as usize
            }
        })
        .collect()
}

fn round_half_even(x: f64) -> f64 {
    let r = x.round();
    if (x - x.trunc()).abs() == 0.5 {
        2.0 * (x / 2.0).round()
    } else {
        r
    }
}

/// Decodes a PNG or JPEG frame to interleaved RGB8 (as LeRobot's `convert("RGB")`), with
/// the decoder the converter uses ([`quovla_image::decode_encoded`]).
pub fn decode_rgb(bytes: &[u8]) -> std::result::Result<(Vec<u8>, usize, usize), String> {
    if quovla_video::is_frame_unit(bytes) {
        let (rgb, w, h) = quovla_video::decode_frame_unit(bytes).map_err(|e| e.to_string())?;
        return Ok((rgb, w as usize, h as usize));
    }
    let rgb = quovla_image::decode_encoded(bytes).map_err(|e| e.to_string())?;
    let (w, h) = (rgb.width() as usize, rgb.height() as usize);
    Ok((rgb.into_raw(), w, h))
}

/// Width and height from a PNG header without decoding (every frame is checked this way;
/// only the sampled ones are decoded).
pub use quovla_image::png_size;

/// Checks one episode's camera frames and accumulates the stats of the sampled ones.
pub(crate) fn camera_episode_stats(
    episode: u64,
    camera: &crate::spec::CameraFeature,
    frames: &[bytes::Bytes],
) -> Result<ImageStats> {
    let err = |frame: usize, message: String| Error::Image {
        episode,
        camera: camera.key.clone(),
        frame,
        message,
    };
    for (i, f) in frames.iter().enumerate() {
        match camera.image_format {
            crate::spec::ImageFormat::Png => match png_size(f) {
                Some((w, h)) if w == camera.width && h == camera.height => {}
                Some((w, h)) => {
                    return Err(err(
                        i,
                        format!(
                            "PNG is {w}×{h}, the feature says {}×{}",
                            camera.width, camera.height
                        ),
                    ))
                }
                None => return Err(err(i, "not a PNG".into())),
            },
            crate::spec::ImageFormat::Jpeg => {
                if !f.starts_with(&[0xFF, 0xD8]) {
                    return Err(err(i, "not a JPEG".into()));
                }
            }
        }
    }
    let mut stats = ImageStats::default();
    for i in sample_indices(frames.len()) {
        let (rgb, w, h) = decode_rgb(&frames[i]).map_err(|m| err(i, m))?;
        if w != camera.width as usize || h != camera.height as usize {
            return Err(err(
                i,
                format!(
                    "image is {w}×{h}, the feature says {}×{}",
                    camera.width, camera.height
                ),
            ));
        }
        stats.add_frame(&rgb, w, h);
    }
    Ok(stats)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn float_quantiles_match_numpy_linear() {
        let f = float_stats(&[3.0f32, 1.0, 4.0, 1.0, 5.0, 9.0, 2.0, 6.0], 1).expect("stats");
        // np.quantile([3,1,4,1,5,9,2,6], [.01,.1,.5,.9,.99])
        let want = [1.0, 1.0, 3.5, 6.9, 8.79];
        for (i, w) in want.iter().enumerate() {
            assert!(
                (f.quantiles[i][0] - w).abs() < 1e-12,
                "{i}: {}",
                f.quantiles[i][0]
            );
        }
        assert_eq!((f.min[0], f.max[0], f.count), (1.0, 9.0, 8));
        assert!((f.mean[0] - 3.875).abs() < 1e-12);
        assert!((f.std[0] - 2.5708704751503917).abs() < 1e-12); // np.std
    }

    #[test]
    fn int_runs_match_numpy() {
        // frame_index of episodes of 5, 3 and 4 frames.
        let mut s = IntStats::default();
        for len in [5, 3, 4] {
            s.add_run(0, len, 1);
        }
        let f = s.finish().expect("values");
        // np.quantile([0,1,2,3,4,0,1,2,0,1,2,3], [.01,.1,.5,.9,.99]); np.mean; np.std
        let want = [0.0, 0.0, 1.5, 3.0, 3.89];
        for (i, w) in want.iter().enumerate() {
            assert!(
                (f.quantiles[i][0] - w).abs() < 1e-12,
                "{i}: {}",
                f.quantiles[i][0]
            );
        }
        assert!((f.mean[0] - 1.5833333333333333).abs() < 1e-12);
        assert!((f.std[0] - 1.2555432644432802).abs() < 1e-12);
        assert_eq!((f.min[0], f.max[0], f.count), (0.0, 4.0, 12));
        // A constant column: episode_index 7 for 4 frames.
        let mut c = IntStats::default();
        c.add_run(7, 1, 4);
        let f = c.finish().expect("values");
        assert_eq!((f.mean[0], f.std[0], f.quantiles[4][0]), (7.0, 0.0, 7.0));
    }

    #[test]
    fn image_histogram_quantiles() {
        let mut s = ImageStats::default();
        let px: Vec<u8> = (0..4u8).flat_map(|v| [v * 10, 255, 0]).collect();
        s.add_frame(&px, 2, 2);
        let f = s.finish().expect("a frame was added");
        assert_eq!(f.count, 1);
        // channel 0 values 0,10,20,30: median 15
        assert!((f.quantiles[2][0] - 15.0 / 255.0).abs() < 1e-12);
        assert_eq!(f.min[1], 1.0);
        assert_eq!(f.max[2], 0.0);
    }

    #[test]
    fn sampling_matches_lerobot() {
        // sample_indices(5) -> [0,1,2,3,4]; sample_indices(1000): 177 samples.
        assert_eq!(sample_indices(5), vec![0, 1, 2, 3, 4]);
        let s = sample_indices(1000);
        assert_eq!(s.len(), 177);
        assert_eq!(s[0], 0);
        assert_eq!(s[176], 999);
        // np.round(np.linspace(0, 999, 177))[1] == 6 (5.675 rounds up), [2] == 11 (11.35)
        assert_eq!(s[1], 6);
        assert_eq!(s[2], 11);
        assert_eq!(sample_indices(150).len(), 100);
        assert_eq!(sample_indices(1), vec![0]);
    }
}
