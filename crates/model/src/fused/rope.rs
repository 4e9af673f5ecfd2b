//! The rotary embedding (half-split layout) with constant tables; its backward is the
//! transposed rotation.

use candle_core::{CpuStorage, CustomOp3, DType, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use super::rows::{slice, zeroed, PAR_ELEMENTS};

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
