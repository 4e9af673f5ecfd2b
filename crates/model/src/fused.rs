//! CPU kernels with a hand-written backward for the ops whose composed form dominates a
//! training step: GELU (tanh), softmax over the last axis, RMS normalization, LayerNorm's
//! normalization and the rotary embedding.
//!
//! Composed from candle's elementwise ops, each of these builds five to twelve graph nodes,
//! and candle's generic backward then allocates and sweeps memory once per node (GELU's
//! backward alone evaluates `powf` and `tanh` again). Here each is one pass forward and one
//! pass backward over contiguous f32 rows. The composed forms in [`crate::ops`] stay the
//! definition: they serve every other device and dtype, and the tests hold the two to the
//! same values and gradients.

use candle_core::{
    CpuStorage, CustomOp1, CustomOp2, CustomOp3, DType, Layout, Result, Shape, Tensor,
};
use rayon::prelude::*;

/// Whether `x` takes the fused path: f32 on the CPU.
pub fn applies(x: &Tensor) -> bool {
    x.device().is_cpu() && x.dtype() == DType::F32
}

/// Elements per parallel task: small tensors stay on one thread (the pool's wake-up costs
/// more than the work).
pub(crate) const PAR_ELEMENTS: usize = 1 << 14;

/// `n` zeros, written in parallel when `n` is large: the kernels' outputs are allocated on
/// the calling thread, and one thread's memset was a sixth of the main thread's time.
pub(crate) fn zeroed(n: usize) -> Vec<f32> {
    if n < PAR_ELEMENTS {
        return vec![0f32; n];
    }
    let mut v = Vec::with_capacity(n);
    v.par_extend(rayon::iter::repeat_n(0f32, n));
    v
}

/// The contiguous f32 slice a layout describes, or an error naming the op.
pub(crate) fn slice<'a>(storage: &'a CpuStorage, layout: &Layout, op: &str) -> Result<&'a [f32]> {
    let data = storage.as_slice::<f32>()?;
    match layout.contiguous_offsets() {
        Some((start, end)) => Ok(&data[start..end]),
        None => candle_core::bail!("{op}: input is not contiguous"),
    }
}

/// Runs `f(row_in, row_out)` over rows of `width`, in parallel when the tensor is large.
fn rows_map(input: &[f32], width: usize, f: impl Fn(&[f32], &mut [f32]) + Sync) -> Vec<f32> {
    let mut out = zeroed(input.len());
    if width == 0 {
        return out;
    }
    if input.len() >= PAR_ELEMENTS {
        let rows_per_task = (PAR_ELEMENTS / width).max(1);
        out.par_chunks_mut(rows_per_task * width)
            .zip(input.par_chunks(rows_per_task * width))
            .for_each(|(o, i)| {
                for (o, i) in o.chunks_mut(width).zip(i.chunks(width)) {
                    f(i, o);
                }
            });
    } else {
        for (o, i) in out.chunks_mut(width).zip(input.chunks(width)) {
            f(i, o);
        }
    }
    out
}

/// Like [`rows_map`] over two inputs of the same shape.
fn rows_map2(
    a: &[f32],
    b: &[f32],
    width: usize,
    f: impl Fn(&[f32], &[f32], &mut [f32]) + Sync,
) -> Vec<f32> {
    let mut out = zeroed(a.len());
    if width == 0 {
        return out;
    }
    if a.len() >= PAR_ELEMENTS {
        let rows_per_task = (PAR_ELEMENTS / width).max(1);
        let n = rows_per_task * width;
        out.par_chunks_mut(n)
            .zip(a.par_chunks(n).zip(b.par_chunks(n)))
            .for_each(|(o, (a, b))| {
                for ((o, a), b) in o
                    .chunks_mut(width)
                    .zip(a.chunks(width))
                    .zip(b.chunks(width))
                {
                    f(a, b, o);
                }
            });
    } else {
        for ((o, a), b) in out
            .chunks_mut(width)
            .zip(a.chunks(width))
            .zip(b.chunks(width))
        {
            f(a, b, o);
        }
    }
    out
}

/// The last dimension of a layout (1 for a scalar).
fn last_dim(layout: &Layout) -> usize {
    layout.dims().last().copied().unwrap_or(1)
}

/// A unary row kernel: forward `fwd(x_row, y_row)`, backward through `Grad`.
fn unary_fwd(
    storage: &CpuStorage,
    layout: &Layout,
    op: &'static str,
    width: usize,
    f: impl Fn(&[f32], &mut [f32]) + Sync,
) -> Result<(CpuStorage, Shape)> {
    let x = slice(storage, layout, op)?;
    Ok((
        CpuStorage::F32(rows_map(x, width, f)),
        layout.shape().clone(),
    ))
}

/// A binary row kernel (used by the backward passes: `(saved, grad) → grad of input`).
fn binary_fwd(
    s1: &CpuStorage,
    l1: &Layout,
    s2: &CpuStorage,
    l2: &Layout,
    op: &'static str,
    width: usize,
    f: impl Fn(&[f32], &[f32], &mut [f32]) + Sync,
) -> Result<(CpuStorage, Shape)> {
    if l1.shape() != l2.shape() {
        candle_core::bail!("{op}: shapes {:?} and {:?} differ", l1.shape(), l2.shape());
    }
    let a = slice(s1, l1, op)?;
    let b = slice(s2, l2, op)?;
    Ok((
        CpuStorage::F32(rows_map2(a, b, width, f)),
        l1.shape().clone(),
    ))
}

// ---------------------------------------------------------------------------------------
// GELU, tanh approximation

const GELU_K: f32 = 0.797_884_6; // sqrt(2/π)
const GELU_C: f32 = 0.044_715;

/// `tanh(u)` as `1 − 2 / (e^(2u) + 1)`: libm's `tanhf` costs several times `expf`, and the
/// absolute error here (≤ 2·10⁻⁷) is below what GELU's `0.5·x·(1 + t)` can show in f32.
/// Saturates to ±1 without NaN (e^(2u) = ∞ gives 1, 0 gives −1).
#[inline]
fn tanh_via_exp(u: f32) -> f32 {
    1.0 - 2.0 / (exp_f32(2.0 * u) + 1.0)
}

/// `e^x` in f32 without a libm call, so the loops calling it vectorize: `x = n·ln 2 + r`
/// with `|r| ≤ ln 2 / 2`, Cephes' degree-6 polynomial for `e^r` (relative error ≈ 2·10⁻⁷,
/// like libm's `expf` to within a couple of ulp), and `2^n` built from its exponent bits.
/// Branch-free: 0 below −87.3 (where `2^n` would be subnormal), +∞ above 88.0, NaN stays NaN.
/// Softmax and GELU spent most of their time in `expf` (5 % and 4 % of a `tiny` step).
#[inline]
pub fn exp_f32(x: f32) -> f32 {
    const LO: f32 = -87.336_55;
    const HI: f32 = 88.0;
    // 1.5·2^23: adding it rounds to an integer held in the low mantissa bits.
    const ROUND: f32 = 12_582_912.0;
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    let xc = x.clamp(LO, HI);
    let shifted = xc * std::f32::consts::LOG2_E + ROUND;
    let n = shifted - ROUND;
    let n_bits = (shifted.to_bits() as i32).wrapping_sub(ROUND.to_bits() as i32);
    let r = xc - n * LN2_HI - n * LN2_LO;
    let mut p = 1.987_569_2e-4_f32;
    p = p * r + 1.398_2e-3;
    p = p * r + 8.333_452e-3;
    p = p * r + 4.166_579_6e-2;
    p = p * r + 1.666_666_5e-1;
    p = p * r + 0.5;
    let er = p * r * r + r + 1.0;
    let two_n = f32::from_bits((n_bits.wrapping_add(127) as u32) << 23);
    let y = er * two_n;
    if x < LO {
        0.0
    } else if x > HI {
        f32::INFINITY
    } else {
        y
    }
}

struct GeluTanh;
struct GeluTanhGrad;

/// GELU (tanh approximation) of one value.
#[inline]
pub(crate) fn gelu_tanh_value(x: f32) -> f32 {
    let t = tanh_via_exp(GELU_K * (x + GELU_C * x * x * x));
    0.5 * x * (1.0 + t)
}

/// GELU (tanh approximation) of one value and its derivative.
#[inline]
pub(crate) fn gelu_tanh_value_and_slope(x: f32) -> (f32, f32) {
    let x2 = x * x;
    let t = tanh_via_exp(GELU_K * (x + GELU_C * x2 * x));
    let dt = (1.0 - t * t) * GELU_K * (1.0 + 3.0 * GELU_C * x2);
    (0.5 * x * (1.0 + t), 0.5 * (1.0 + t) + 0.5 * x * dt)
}

impl CustomOp1 for GeluTanh {
    fn name(&self) -> &'static str {
        "quovla-gelu-tanh"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        unary_fwd(s, l, self.name(), PAR_ELEMENTS, |x, y| {
            for (y, &x) in y.iter_mut().zip(x) {
                *y = gelu_tanh_value(x);
            }
        })
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(
            arg.apply_op2_no_bwd(&grad.contiguous()?, &GeluTanhGrad)?,
        ))
    }
}

impl CustomOp2 for GeluTanhGrad {
    fn name(&self) -> &'static str {
        "quovla-gelu-tanh-grad"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        binary_fwd(s1, l1, s2, l2, self.name(), PAR_ELEMENTS, |x, g, dx| {
            for ((dx, &x), &g) in dx.iter_mut().zip(x).zip(g) {
                *dx = g * gelu_tanh_value_and_slope(x).1;
            }
        })
    }
}

/// GELU with the tanh approximation, fused (`x` f32 on the CPU).
pub fn gelu_tanh(x: &Tensor) -> Result<Tensor> {
    x.contiguous()?.apply_op1(GeluTanh)
}

// ---------------------------------------------------------------------------------------
// Softmax over the last axis

struct SoftmaxLast;
struct SoftmaxLastGrad;

impl CustomOp1 for SoftmaxLast {
    fn name(&self) -> &'static str {
        "quovla-softmax-last"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        unary_fwd(s, l, self.name(), last_dim(l), |x, y| {
            let max = x.iter().copied().fold(f32::NEG_INFINITY, f32::max);
            // Two loops: the exponentials vectorize, the (ordered) sum would stop that.
            for (y, &x) in y.iter_mut().zip(x) {
                *y = exp_f32(x - max);
            }
            let sum: f32 = y.iter().sum();
            let inv = 1.0 / sum;
            for y in y.iter_mut() {
                *y *= inv;
            }
        })
    }

    fn bwd(&self, _arg: &Tensor, res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        // dx = y ⊙ (g − Σ g·y): needs the output, not the input.
        Ok(Some(
            res.apply_op2_no_bwd(&grad.contiguous()?, &SoftmaxLastGrad)?,
        ))
    }
}

impl CustomOp2 for SoftmaxLastGrad {
    fn name(&self) -> &'static str {
        "quovla-softmax-last-grad"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        binary_fwd(s1, l1, s2, l2, self.name(), last_dim(l1), |y, g, dx| {
            let dot: f32 = y.iter().zip(g).map(|(y, g)| y * g).sum();
            for ((dx, &y), &g) in dx.iter_mut().zip(y).zip(g) {
                *dx = y * (g - dot);
            }
        })
    }
}

/// Softmax over the last axis, fused (`x` f32 on the CPU).
pub fn softmax_last(x: &Tensor) -> Result<Tensor> {
    x.contiguous()?.apply_op1(SoftmaxLast)
}

// ---------------------------------------------------------------------------------------
// RMS normalization and LayerNorm's normalization (no gain, no bias)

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

// ---------------------------------------------------------------------------------------
// Rotary embedding

/// `y = x·cos + rotate_half(x)·sin` over `x [B, H, L, hd]` with tables `[B, 1, L, hd]`
/// (`inverse = false`), or its transpose (`inverse = true`), which is the backward:
/// `dx[j] = g[j]·cos[j] + (g·sin)[j + hd/2]` for `j < hd/2`, `g[j]·cos[j] − (g·sin)[j − hd/2]`
/// above. The tables are the op's second and third inputs, read in place.
struct Rope {
    inverse: bool,
}

impl CustomOp3 for Rope {
    fn name(&self) -> &'static str {
        if self.inverse {
            "quovla-rope-transpose"
        } else {
            "quovla-rope"
        }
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
        let (x, cos, sin) = (
            slice(s1, l1, self.name())?,
            slice(s2, l2, self.name())?,
            slice(s3, l3, self.name())?,
        );
        let dims = l1.dims();
        let &[b, h, l, hd] = dims else {
            candle_core::bail!("rope: expected [B, H, L, hd], got {dims:?}");
        };
        if l2.dims() != [b, 1, l, hd] || l3.dims() != [b, 1, l, hd] || hd % 2 != 0 {
            candle_core::bail!("rope: tables {:?} do not match {dims:?}", l2.dims());
        }
        let half = hd / 2;
        let inverse = self.inverse;
        let row = |r: usize, x: &[f32], y: &mut [f32]| {
            let t = ((r / (h * l)) * l + r % l) * hd;
            let (c, s) = (&cos[t..t + hd], &sin[t..t + hd]);
            for j in 0..half {
                if inverse {
                    y[j] = x[j] * c[j] + x[j + half] * s[j + half];
                    y[j + half] = x[j + half] * c[j + half] - x[j] * s[j];
                } else {
                    y[j] = x[j] * c[j] - x[j + half] * s[j];
                    y[j + half] = x[j + half] * c[j + half] + x[j] * s[j + half];
                }
            }
        };
        let mut out = zeroed(x.len());
        let rows_per_task = (PAR_ELEMENTS / hd.max(1)).max(1);
        out.par_chunks_mut(rows_per_task * hd)
            .zip(x.par_chunks(rows_per_task * hd))
            .enumerate()
            .for_each(|(task, (o, i))| {
                for (k, (o, i)) in o.chunks_mut(hd).zip(i.chunks(hd)).enumerate() {
                    row(task * rows_per_task + k, i, o);
                }
            });
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }

    fn bwd(
        &self,
        _x: &Tensor,
        cos: &Tensor,
        sin: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let transpose = Rope {
            inverse: !self.inverse,
        };
        let dx = grad.contiguous()?.apply_op3_no_bwd(cos, sin, &transpose)?;
        // The tables are constants: no gradient.
        Ok((Some(dx), None, None))
    }
}

/// Rotary embedding of `x [B, H, L, hd]` with constant tables `cos`, `sin` `[B, 1, L, hd]`
/// (half-split layout), fused (`x` f32 on the CPU).
pub fn apply_rope(x: &Tensor, cos: &Tensor, sin: &Tensor) -> Result<Tensor> {
    let table = |t: &Tensor| t.detach().to_dtype(DType::F32)?.contiguous();
    x.contiguous()?
        .apply_op3(&table(cos)?, &table(sin)?, Rope { inverse: false })
}

// ---------------------------------------------------------------------------------------
// Bias addition over rows

/// `y = x + b` for `x [.., C]` and `b [C]`. candle's `broadcast_add` backward reduces the
/// gradient to `b`'s shape with a strided single-threaded sum over every leading dim, the
/// largest part of the reductions in a `tiny` step; here the bias gradient is a column sum
/// over row blocks.
struct AddBias;

/// `y[r, c] = f(x[r, c], v[c])` for `x [.., C]` and a per-column vector `v [C]` (a bias, a
/// gain: `vector` names it in the error for a `v` of another shape).
fn per_column_fwd(
    op: &str,
    vector: &str,
    (xs, xl): (&CpuStorage, &Layout),
    (vs, vl): (&CpuStorage, &Layout),
    f: impl Fn(f32, f32) -> f32 + Sync,
) -> Result<(CpuStorage, Shape)> {
    let x = slice(xs, xl, op)?;
    let v = slice(vs, vl, op)?;
    let c = last_dim(xl);
    if vl.dims() != [c] {
        candle_core::bail!("{op}: {vector} {:?} for rows of {c}", vl.dims());
    }
    Ok((
        CpuStorage::F32(rows_map(x, c, |x, y| {
            for ((y, &x), &v) in y.iter_mut().zip(x).zip(v) {
                *y = f(x, v);
            }
        })),
        xl.shape().clone(),
    ))
}

/// Column sums of `g [rows, C]` into `[C]`.
struct ColumnSum;

/// Rows per block of [`ColumnSum`]: fixed, so the partial sums (and their order) do not
/// depend on the thread count and the result is the same bits on every run.
const COLUMN_SUM_ROWS: usize = 64;

impl CustomOp2 for AddBias {
    fn name(&self) -> &'static str {
        "quovla-add-bias"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        per_column_fwd(self.name(), "bias", (s1, l1), (s2, l2), |x, b| x + b)
    }

    fn bwd(
        &self,
        _x: &Tensor,
        _b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let db = grad.contiguous()?.apply_op1_no_bwd(&ColumnSum)?;
        Ok((Some(grad.clone()), Some(db)))
    }
}

impl CustomOp1 for ColumnSum {
    fn name(&self) -> &'static str {
        "quovla-column-sum"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let g = slice(s, l, self.name())?;
        let c = last_dim(l);
        Ok((CpuStorage::F32(column_sums(g, c)), Shape::from(c)))
    }
}

/// Column sums of `g`, rows of `c`, over fixed blocks of [`COLUMN_SUM_ROWS`] rows (in
/// parallel when large) added in order: the same bits whatever the thread count.
pub(crate) fn column_sums(g: &[f32], c: usize) -> Vec<f32> {
    column_sums_weighted(g, None, c)
}

/// [`column_sums`] of `g ⊙ w` when `w` (the same shape) is given.
fn column_sums_weighted(g: &[f32], w: Option<&[f32]>, c: usize) -> Vec<f32> {
    if c == 0 {
        return Vec::new();
    }
    let block = COLUMN_SUM_ROWS * c;
    let add_rows = |(i, rows): (usize, &[f32])| {
        let mut acc = vec![0f32; c];
        match w {
            Some(w) => {
                let w = &w[i * block..][..rows.len()];
                for (row, wrow) in rows.chunks(c).zip(w.chunks(c)) {
                    for ((a, &v), &u) in acc.iter_mut().zip(row).zip(wrow) {
                        *a += v * u;
                    }
                }
            }
            None => {
                for row in rows.chunks(c) {
                    for (a, &v) in acc.iter_mut().zip(row) {
                        *a += v;
                    }
                }
            }
        }
        acc
    };
    let partials: Vec<Vec<f32>> = if g.len() >= PAR_ELEMENTS {
        g.par_chunks(block).enumerate().map(add_rows).collect()
    } else {
        g.chunks(block).enumerate().map(add_rows).collect()
    };
    let mut sum = vec![0f32; c];
    for p in &partials {
        for (s, &v) in sum.iter_mut().zip(p) {
            *s += v;
        }
    }
    sum
}

// ---------------------------------------------------------------------------------------
// Per-column gain

/// `y = x ⊙ g` for `x [.., C]` and `g [C]` (a normalization's gain). As with the bias,
/// candle's `broadcast_mul` backward reduced the gain's gradient with a strided
/// single-threaded sum; here it is a blocked column sum of `dy ⊙ x`.
struct ScaleColumns;

/// `Σ_rows a ⊙ b` over rows of `C`: the gain's gradient.
struct ColumnDot;

impl CustomOp2 for ScaleColumns {
    fn name(&self) -> &'static str {
        "quovla-scale-columns"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        per_column_fwd(self.name(), "gain", (s1, l1), (s2, l2), |x, g| x * g)
    }

    fn bwd(
        &self,
        x: &Tensor,
        g: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let grad = grad.contiguous()?;
        let dx = grad.apply_op2_no_bwd(g, &ScaleColumns)?;
        let dg = grad.apply_op2_no_bwd(x, &ColumnDot)?;
        Ok((Some(dx), Some(dg)))
    }
}

impl CustomOp2 for ColumnDot {
    fn name(&self) -> &'static str {
        "quovla-column-dot"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        if l1.shape() != l2.shape() {
            candle_core::bail!("column-dot: shapes {:?} and {:?}", l1.dims(), l2.dims());
        }
        let a = slice(s1, l1, self.name())?;
        let b = slice(s2, l2, self.name())?;
        let c = last_dim(l1);
        Ok((
            CpuStorage::F32(column_sums_weighted(a, Some(b), c)),
            Shape::from(c),
        ))
    }
}

/// `x ⊙ g` with `g [C]` multiplying every row of `x [.., C]`, fused (f32 on the CPU).
pub fn scale_columns(x: &Tensor, g: &Tensor) -> Result<Tensor> {
    x.contiguous()?.apply_op2(&g.contiguous()?, ScaleColumns)
}

/// `x + b` with `b [C]` added to every row of `x [.., C]`, fused (f32 on the CPU).
pub fn add_bias(x: &Tensor, b: &Tensor) -> Result<Tensor> {
    x.contiguous()?.apply_op2(&b.contiguous()?, AddBias)
}

// ---------------------------------------------------------------------------------------
// Head split

/// `[B, L, H·hd] → [B, H, L, hd]` (with `heads` H) in one pass, and its inverse. Composed,
/// the split is a reshape, a transpose and a copy: three graph nodes, each with its own
/// zeroed gradient and addition in candle's backward.
struct Heads {
    heads: usize,
    /// `true`: split `[B, L, H·hd]` into `[B, H, L, hd]`; `false`: merge back.
    split: bool,
}

impl CustomOp1 for Heads {
    fn name(&self) -> &'static str {
        if self.split {
            "quovla-split-heads"
        } else {
            "quovla-merge-heads"
        }
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = slice(s, l, self.name())?;
        let h = self.heads;
        let (len, hd, out_shape) = if self.split {
            let (b, len, w) = l.shape().dims3()?;
            if h == 0 || w % h != 0 {
                candle_core::bail!("split-heads: width {w} into {h} heads");
            }
            (len, w / h, Shape::from((b, h, len, w / h)))
        } else {
            let (b, hh, len, hd) = l.shape().dims4()?;
            if hh != h {
                candle_core::bail!("merge-heads: {hh} heads, expected {h}");
            }
            (len, hd, Shape::from((b, len, h * hd)))
        };
        let mut y = zeroed(x.len());
        if !y.is_empty() {
            // One task per batch entry; inside it, the head-major and token-major blocks.
            let block = len * h * hd;
            let per_entry = |(xb, yb): (&[f32], &mut [f32])| {
                for t in 0..len {
                    for head in 0..h {
                        let token_major = (t * h + head) * hd;
                        let head_major = (head * len + t) * hd;
                        let (src, dst) = if self.split {
                            (token_major, head_major)
                        } else {
                            (head_major, token_major)
                        };
                        yb[dst..dst + hd].copy_from_slice(&xb[src..src + hd]);
                    }
                }
            };
            if x.len() >= PAR_ELEMENTS {
                x.par_chunks(block)
                    .zip(y.par_chunks_mut(block))
                    .for_each(per_entry);
            } else {
                x.chunks(block).zip(y.chunks_mut(block)).for_each(per_entry);
            }
        }
        Ok((CpuStorage::F32(y), out_shape))
    }

    fn bwd(&self, _arg: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let inverse = Heads {
            heads: self.heads,
            split: !self.split,
        };
        Ok(Some(grad.contiguous()?.apply_op1_no_bwd(&inverse)?))
    }
}

/// Splits `x [B, L, H·hd]` into heads `[B, H, L, hd]`, fused (f32 on the CPU).
pub fn split_heads(x: &Tensor, heads: usize) -> Result<Tensor> {
    x.contiguous()?.apply_op1(Heads { heads, split: true })
}

// ---------------------------------------------------------------------------------------
// The gated straight-through estimator

/// `Ĥ = Q_b(H) + (g·H − sg(g·H))` with the quantized `Q_b(H)` given (it never carries a
/// gradient): forward exactly `Q_b(H)`, backward `dH = g·grad`, `dg = Σ grad ⊙ H`. Composed
/// that is three graph nodes as large as `H` and a strided single-threaded reduction for `dg`.
struct StraightThrough;

/// `g · grad` for a one-element `g`.
struct ScaleBy;

impl CustomOp3 for StraightThrough {
    fn name(&self) -> &'static str {
        "quovla-straight-through"
    }

    fn cpu_fwd(
        &self,
        _s1: &CpuStorage,
        l1: &Layout,
        _s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        if l3.shape() != l1.shape() || l2.shape().elem_count() != 1 {
            candle_core::bail!(
                "straight-through: h {:?}, g {:?}, quantized {:?}",
                l1.dims(),
                l2.dims(),
                l3.dims()
            );
        }
        let q = slice(s3, l3, self.name())?;
        Ok((
            CpuStorage::F32(rows_map(q, last_dim(l3), |q, y| y.copy_from_slice(q))),
            l1.shape().clone(),
        ))
    }

    fn bwd(
        &self,
        h: &Tensor,
        g: &Tensor,
        _q: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let grad = grad.contiguous()?;
        let dh = grad.apply_op2_no_bwd(&g.contiguous()?, &ScaleBy)?;
        // Per-column sums of grad ⊙ H in fixed blocks, then those in order: deterministic.
        let dg = grad
            .apply_op2_no_bwd(h, &ColumnDot)?
            .sum_all()?
            .reshape(g.shape())?;
        Ok((Some(dh), Some(dg), None))
    }
}

impl CustomOp2 for ScaleBy {
    fn name(&self) -> &'static str {
        "quovla-scale-by"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = slice(s1, l1, self.name())?;
        let &[g] = slice(s2, l2, self.name())? else {
            candle_core::bail!("scale-by: a factor of {:?}", l2.dims());
        };
        Ok((
            CpuStorage::F32(rows_map(x, last_dim(l1), |x, y| {
                for (y, &x) in y.iter_mut().zip(x) {
                    *y = g * x;
                }
            })),
            l1.shape().clone(),
        ))
    }
}

/// The gated straight-through estimator's `Ĥ` from `h`, the gate `g` (one element) and the
/// quantized `q = Q_b(h)` (detached), fused (f32 on the CPU; see
/// [`crate::quotient::gated_ste`]).
pub fn straight_through(h: &Tensor, g: &Tensor, q: &Tensor) -> Result<Tensor> {
    h.contiguous()?
        .apply_op3(&g.contiguous()?, &q.detach().contiguous()?, StraightThrough)
}
