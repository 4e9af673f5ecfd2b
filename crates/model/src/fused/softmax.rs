//! Softmax over the last axis: the op with its backward, and the in-place row softmax the
//! attention op applies to its logits.

use candle_core::{CpuStorage, CustomOp1, CustomOp2, Layout, Result, Shape, Tensor};

use super::exp::exp_f32;
use super::rows::{binary_fwd, last_dim, unary_fwd};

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

/// Softmax of one row in place, the max subtracted first.
pub(super) fn softmax_in_place(row: &mut [f32]) {
    let max = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    for x in row.iter_mut() {
        *x = exp_f32(*x - max);
    }
    let sum: f32 = row.iter().sum();
    let inv = 1.0 / sum;
    for x in row.iter_mut() {
        *x *= inv;
    }
}
