//! GELU with the tanh approximation: the per-value function (shared with the gated GELU)
//! and the elementwise op with its backward.

use candle_core::{CpuStorage, CustomOp1, CustomOp2, Layout, Result, Shape, Tensor};

use super::exp::exp_f32;
use super::rows::{binary_fwd, unary_fwd, PAR_ELEMENTS};

const GELU_K: f32 = 0.797_884_6; // sqrt(2/π)
const GELU_C: f32 = 0.044_715;

/// `tanh(u)` as `1 − 2 / (e^(2u) + 1)`, on [`exp_f32`] rather than libm's slower `tanhf`
/// (bench/README.md); the absolute error here (≤ 2·10⁻⁷) is below what GELU's
/// `0.5·x·(1 + t)` can show in f32.
/// Saturates to ±1 without NaN (e^(2u) = ∞ gives 1, 0 gives −1).
#[inline]
fn tanh_via_exp(u: f32) -> f32 {
    1.0 - 2.0 / (exp_f32(2.0 * u) + 1.0)
}

struct GeluTanh;
struct GeluTanhGrad;

/// GELU (tanh approximation) of one value.
#[inline]
pub(super) fn gelu_tanh_value(x: f32) -> f32 {
    let t = tanh_via_exp(GELU_K * (x + GELU_C * x * x * x));
    0.5 * x * (1.0 + t)
}

/// GELU (tanh approximation) of one value and its derivative.
#[inline]
pub(super) fn gelu_tanh_value_and_slope(x: f32) -> (f32, f32) {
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
