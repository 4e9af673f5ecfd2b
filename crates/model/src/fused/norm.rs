//! RMS normalization and LayerNorm's normalization over the last axis, alone or with the
//! gain (and LayerNorm's bias) in the same node.

use candle_core::{CpuStorage, CustomOp1, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor};

use super::per_column::{ColumnDot, ColumnSum, ScaleColumns};
use super::rows::{binary_fwd, last_dim, rows_map, slice, unary_fwd};

/// `x / sqrt(mean(x²) + eps)` (`centre = false`) or `(x − mean) / sqrt(var + eps)`
/// (`centre = true`) over the last axis.
struct Normalize {
    eps: f32,
    centre: bool,
}

/// The gradient of [`Normalize`]: inputs `(x, grad)`.
struct NormalizeGrad {
    eps: f32,
    centre: bool,
}

/// The row's mean (0 when not centring) and `1 / sqrt(mean((x − mean)²) + eps)`.
fn row_moments(x: &[f32], eps: f32, centre: bool) -> (f32, f32) {
    let n = x.len().max(1) as f32;
    let mean = if centre {
        x.iter().sum::<f32>() / n
    } else {
        0.0
    };
    let ms = x.iter().map(|&v| (v - mean) * (v - mean)).sum::<f32>() / n;
    (mean, 1.0 / (ms + eps).sqrt())
}

impl CustomOp1 for Normalize {
    fn name(&self) -> &'static str {
        if self.centre {
            "quovla-layer-normalize"
        } else {
            "quovla-rms-normalize"
        }
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let (eps, centre) = (self.eps, self.centre);
        unary_fwd(s, l, self.name(), last_dim(l), move |x, y| {
            let (mean, r) = row_moments(x, eps, centre);
            for (y, &x) in y.iter_mut().zip(x) {
                *y = (x - mean) * r;
            }
        })
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let op = NormalizeGrad {
            eps: self.eps,
            centre: self.centre,
        };
        Ok(Some(arg.apply_op2_no_bwd(&grad.contiguous()?, &op)?))
    }
}

impl CustomOp2 for NormalizeGrad {
    fn name(&self) -> &'static str {
        if self.centre {
            "quovla-layer-normalize-grad"
        } else {
            "quovla-rms-normalize-grad"
        }
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (eps, centre) = (self.eps, self.centre);
        binary_fwd(
            s1,
            l1,
            s2,
            l2,
            self.name(),
            last_dim(l1),
            move |x, g, dx| {
                // y = (x − μ)·r: dx = r·(g − mean(g)·[centre] − y·mean(g·y)).
                let n = x.len().max(1) as f32;
                let (mean, r) = row_moments(x, eps, centre);
                let g_mean = if centre {
                    g.iter().sum::<f32>() / n
                } else {
                    0.0
                };
                let gy_mean = x
                    .iter()
                    .zip(g)
                    .map(|(&x, &g)| g * (x - mean) * r)
                    .sum::<f32>()
                    / n;
                for ((dx, &x), &g) in dx.iter_mut().zip(x).zip(g) {
                    let y = (x - mean) * r;
                    *dx = r * (g - g_mean - y * gy_mean);
                }
            },
        )
    }
}

/// [`Normalize`] followed by a per-column gain `g [C]`: `y = x̂ ⊙ g`, one graph node instead
/// of two. Its backward recomputes `x̂` and reuses the kernels above (none of them graph nodes):
/// `dg = Σ_rows grad ⊙ x̂`, `dx` = the normalization's backward of `grad ⊙ g`.
struct NormalizeScaled {
    eps: f32,
    centre: bool,
}

impl CustomOp2 for NormalizeScaled {
    fn name(&self) -> &'static str {
        if self.centre {
            "quovla-layer-norm-gain"
        } else {
            "quovla-rms-norm-gain"
        }
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = slice(s1, l1, CustomOp2::name(self))?;
        let g = slice(s2, l2, CustomOp2::name(self))?;
        let c = last_dim(l1);
        if l2.dims() != [c] {
            candle_core::bail!(
                "{}: gain {:?} for rows of {c}",
                CustomOp2::name(self),
                l2.dims()
            );
        }
        let (eps, centre) = (self.eps, self.centre);
        Ok((
            CpuStorage::F32(rows_map(x, c, |x, y| {
                let (mean, r) = row_moments(x, eps, centre);
                for ((y, &x), &g) in y.iter_mut().zip(x).zip(g) {
                    *y = (x - mean) * r * g;
                }
            })),
            l1.shape().clone(),
        ))
    }

    fn bwd(
        &self,
        x: &Tensor,
        g: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (eps, centre) = (self.eps, self.centre);
        let grad = grad.contiguous()?;
        let normalized = x.apply_op1_no_bwd(&Normalize { eps, centre })?;
        let dg = grad.apply_op2_no_bwd(&normalized, &ColumnDot)?;
        let scaled = grad.apply_op2_no_bwd(g, &ScaleColumns)?;
        let dx = x.apply_op2_no_bwd(&scaled, &NormalizeGrad { eps, centre })?;
        Ok((Some(dx), Some(dg)))
    }
}

/// With a bias `b [C]` as the third input: `y = x̂ ⊙ g + b` (LayerNorm), `db = Σ_rows grad`.
impl CustomOp3 for NormalizeScaled {
    fn name(&self) -> &'static str {
        "quovla-layer-norm-affine"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = slice(s1, l1, "norm-affine")?;
        let g = slice(s2, l2, "norm-affine")?;
        let b = slice(s3, l3, "norm-affine")?;
        let c = last_dim(l1);
        if l2.dims() != [c] || l3.dims() != [c] {
            candle_core::bail!(
                "norm-affine: gain {:?} and bias {:?} for rows of {c}",
                l2.dims(),
                l3.dims()
            );
        }
        let (eps, centre) = (self.eps, self.centre);
        Ok((
            CpuStorage::F32(rows_map(x, c, |x, y| {
                let (mean, r) = row_moments(x, eps, centre);
                for (((y, &x), &g), &b) in y.iter_mut().zip(x).zip(g).zip(b) {
                    *y = (x - mean) * r * g + b;
                }
            })),
            l1.shape().clone(),
        ))
    }

    fn bwd(
        &self,
        x: &Tensor,
        g: &Tensor,
        _b: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (dx, dg) = CustomOp2::bwd(self, x, g, res, grad)?;
        let db = grad.contiguous()?.apply_op1_no_bwd(&ColumnSum)?;
        Ok((dx, dg, Some(db)))
    }
}

/// `rms_normalize(x) ⊙ g` (`centre` false) or `layer_normalize(x) ⊙ g` (`centre` true) for a
/// gain `g [C]`, plus a bias `b [C]` when given, fused (f32 on the CPU).
pub fn normalize_scaled(
    x: &Tensor,
    g: &Tensor,
    b: Option<&Tensor>,
    eps: f64,
    centre: bool,
) -> Result<Tensor> {
    let op = NormalizeScaled {
        eps: eps as f32,
        centre,
    };
    match b {
        Some(b) => x
            .contiguous()?
            .apply_op3(&g.contiguous()?, &b.contiguous()?, op),
        None => x.contiguous()?.apply_op2(&g.contiguous()?, op),
    }
}

/// `x / sqrt(mean(x²) + eps)` over the last axis, fused (`x` f32 on the CPU).
pub fn rms_normalize(x: &Tensor, eps: f64) -> Result<Tensor> {
    x.contiguous()?.apply_op1(Normalize {
        eps: eps as f32,
        centre: false,
    })
}

/// `(x − mean) / sqrt(var + eps)` over the last axis (population variance), fused (`x` f32
/// on the CPU).
pub fn layer_normalize(x: &Tensor, eps: f64) -> Result<Tensor> {
    x.contiguous()?.apply_op1(Normalize {
        eps: eps as f32,
        centre: true,
    })
}
