//! The quotient block's gated straight-through estimator as one node: forward the quantized
//! value, backward the gate times the gradient.

use candle_core::{CpuStorage, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor};

use super::per_column::ColumnDot;
use super::rows::{last_dim, rows_map, slice};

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
