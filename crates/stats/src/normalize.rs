//! Quantile normalization (openpi / LeRobot `QUANTILES`) and zero-padding to `max_dim`.

use crate::StatsError;

/// The default width state and action vectors are padded to (DESIGN §5).
pub const DEFAULT_MAX_DIM: usize = 32;

/// The `+ 1e-6` of the formula and the threshold below which a dimension counts as
/// constant, in f64 like openpi's (its norm stats are float64 arrays).
pub const EPSILON: f64 = 1e-6;

/// Whether a dimension is degenerate: `q99 − q01 < 1e-6`, computed in f64.
pub fn is_degenerate(q01: f64, q99: f64) -> bool {
    // Written as "not at least" so that a NaN bound also counts as degenerate.
    !matches!(
        (q99 - q01).partial_cmp(&EPSILON),
        Some(std::cmp::Ordering::Greater | std::cmp::Ordering::Equal)
    )
}

/// Maps each dimension to about `[-1, 1]` by its 1 % and 99 % quantiles:
/// `x̂ = (x − q01) / (q99 − q01 + 1e-6) · 2 − 1`, and back:
/// `x = (x̂ + 1) / 2 · (q99 − q01 + 1e-6) + q01`.
///
/// Arithmetic: openpi's. It loads `norm_stats.json` into float64 arrays, so numpy computes
/// `(x - q01) / (q99 - q01 + 1e-6) * 2.0 - 1.0` in f64 on the float32 data, operation by
/// operation in that order, and the result is rounded to f32 once. The quantiles are kept
/// as the f64 values the JSON text gives (as openpi parses them). In f32 a dimension with a
/// large offset and a small spread (values ≈ 10⁴, `q99 − q01` ≈ 0.04) lost up to 1e-2 of
/// the normalized value (DESIGN §15).
///
/// A degenerate dimension ([`is_degenerate`]) normalizes to 0 and denormalizes to `q01`
/// whatever the input: for a constant dimension that is the constant itself, and 0 keeps
/// the model's input free of the `±1e6`-scale noise the formula would make of it.
///
/// `clip` clamps the normalized values to `[-1, 1]`; it is off by default in DESIGN §5.
#[derive(Clone, Debug, PartialEq)]
pub struct Normalizer {
    /// 1 % quantile per real dimension.
    pub q01: Vec<f64>,
    /// 99 % quantile per real dimension.
    pub q99: Vec<f64>,
    /// Clamp normalized values to `[-1, 1]`.
    pub clip: bool,
}

impl Normalizer {
    /// Number of real (unpadded) dimensions.
    pub fn dims(&self) -> usize {
        self.q01.len()
    }

    fn check(&self) -> Result<usize, StatsError> {
        if self.q01.len() != self.q99.len() {
            return Err(StatsError::NormalizerShape {
                q01: self.q01.len(),
                q99: self.q99.len(),
            });
        }
        Ok(self.q01.len())
    }

    /// Normalizes one frame `x` (the real dims) into `out`, whose length is `max_dim`:
    /// the first `dims` entries get the normalized values, the rest zeros.
    pub fn normalize_into(&self, x: &[f32], out: &mut [f32]) -> Result<(), StatsError> {
        let dims = self.check()?;
        if x.len() != dims {
            return Err(StatsError::DimMismatch {
                expected: dims,
                got: x.len(),
            });
        }
        if dims > out.len() {
            return Err(StatsError::DimExceedsMax {
                dims,
                max_dim: out.len(),
            });
        }
        let (real, pad) = out.split_at_mut(dims);
        for (((o, &v), &lo), &hi) in real.iter_mut().zip(x).zip(&self.q01).zip(&self.q99) {
            *o = normalize_one(v, lo, hi, self.clip);
        }
        pad.fill(0.0);
        Ok(())
    }

    /// Normalizes `rows × dims` row-major frames into `rows × max_dim` (zero-padded).
    pub fn normalize_rows_into(
        &self,
        rows: &[f32],
        out: &mut [f32],
        max_dim: usize,
    ) -> Result<(), StatsError> {
        let dims = self.check()?;
        if dims > max_dim {
            return Err(StatsError::DimExceedsMax { dims, max_dim });
        }
        if dims == 0 || !rows.len().is_multiple_of(dims) {
            return Err(StatsError::RaggedBatch {
                len: rows.len(),
                dims,
            });
        }
        let n = rows.len() / dims;
        if out.len() != n * max_dim {
            return Err(StatsError::OutputLength {
                len: out.len(),
                expected: n * max_dim,
            });
        }
        for (x, o) in rows.chunks_exact(dims).zip(out.chunks_exact_mut(max_dim)) {
            self.normalize_into(x, o)?;
        }
        Ok(())
    }

    /// The inverse of [`Self::normalize_into`] for one frame: `xhat` may be padded (its
    /// first `dims` entries are used); `out` gets the `dims` real values.
    pub fn denormalize_into(&self, xhat: &[f32], out: &mut [f32]) -> Result<(), StatsError> {
        let dims = self.check()?;
        if xhat.len() < dims {
            return Err(StatsError::DimMismatch {
                expected: dims,
                got: xhat.len(),
            });
        }
        if out.len() != dims {
            return Err(StatsError::OutputLength {
                len: out.len(),
                expected: dims,
            });
        }
        for (((o, &v), &lo), &hi) in out.iter_mut().zip(xhat).zip(&self.q01).zip(&self.q99) {
            *o = denormalize_one(v, lo, hi);
        }
        Ok(())
    }

    /// [`Self::denormalize_into`] into a new vector of `dims` values.
    pub fn denormalize(&self, xhat: &[f32]) -> Result<Vec<f32>, StatsError> {
        let mut out = vec![0.0; self.check()?];
        self.denormalize_into(xhat, &mut out)?;
        Ok(out)
    }
}

/// One value: `(x − q01) / (q99 − q01 + 1e-6) · 2 − 1` in f64, rounded to f32 once; 0 for
/// a degenerate dim.
#[inline]
pub fn normalize_one(x: f32, q01: f64, q99: f64, clip: bool) -> f32 {
    if is_degenerate(q01, q99) {
        return 0.0;
    }
    let y = ((f64::from(x) - q01) / (q99 - q01 + EPSILON) * 2.0 - 1.0) as f32;
    if clip {
        y.clamp(-1.0, 1.0)
    } else {
        y
    }
}

/// One value: `(x̂ + 1) / 2 · (q99 − q01 + 1e-6) + q01` in f64, rounded to f32 once (openpi's
/// `Unnormalize` on float64 stats); `q01` for a degenerate dim.
#[inline]
pub fn denormalize_one(xhat: f32, q01: f64, q99: f64) -> f32 {
    if is_degenerate(q01, q99) {
        return q01 as f32;
    }
    ((f64::from(xhat) + 1.0) / 2.0 * (q99 - q01 + EPSILON) + q01) as f32
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pads_and_refuses_too_wide() {
        let n = Normalizer {
            q01: vec![0.0, 5.0],
            q99: vec![2.0, 5.0],
            clip: false,
        };
        let mut out = [9.0f32; 4];
        n.normalize_into(&[1.0, 7.0], &mut out).expect("normalize");
        assert_eq!(out[1..], [0.0, 0.0, 0.0]);
        assert!((out[0] - 0.0).abs() < 1e-6);
        let back = n.denormalize(&out).expect("denormalize");
        assert!((back[0] - 1.0).abs() < 1e-6);
        assert_eq!(back[1], 5.0);
        let mut narrow = [0.0f32; 1];
        assert!(matches!(
            n.normalize_into(&[1.0, 7.0], &mut narrow),
            Err(StatsError::DimExceedsMax {
                dims: 2,
                max_dim: 1
            })
        ));
    }

    #[test]
    fn clip_clamps() {
        let n = Normalizer {
            q01: vec![0.0],
            q99: vec![1.0],
            clip: true,
        };
        let mut out = [0.0f32; 1];
        n.normalize_into(&[10.0], &mut out).expect("normalize");
        assert_eq!(out[0], 1.0);
        n.normalize_into(&[-10.0], &mut out).expect("normalize");
        assert_eq!(out[0], -1.0);
    }

    #[test]
    fn degenerate_threshold_is_f32() {
        assert!(is_degenerate(1.0, 1.0));
        assert!(is_degenerate(0.0, 0.9e-6));
        assert!(!is_degenerate(0.0, 1e-6));
        assert!(!is_degenerate(0.0, 1.0));
    }
}
