//! The linear layer `x·Wᵀ + b` as one node over all leading dims flattened.

use candle_core::{CpuStorage, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use super::matmul::{matmul, product, Mat, ALL_THREADS};
use super::per_column::column_sums;
use super::rows::{slice, with_data, zeroed};

/// `x [.., in] · Wᵀ` for `W [out, in]`, plus `b [out]` when given as the third argument.
struct Linear;

impl Linear {
    fn forward(
        x: (&CpuStorage, &Layout),
        w: (&CpuStorage, &Layout),
        b: Option<(&CpuStorage, &Layout)>,
    ) -> Result<(CpuStorage, Shape)> {
        const OP: &str = "linear";
        let xs = slice(x.0, x.1, OP)?;
        let ws = slice(w.0, w.1, OP)?;
        let (out, width) = w.1.shape().dims2()?;
        let Some((&x_width, lead)) = x.1.dims().split_last() else {
            candle_core::bail!("linear: a scalar input");
        };
        if x_width != width {
            candle_core::bail!("linear: input width {x_width} for a weight of {out}×{width}");
        }
        let rows: usize = lead.iter().product();
        // The bias (when there is one) seeds the destination and gemm adds the product to
        // it, so the output is written once, not zeroed, filled and added to.
        let mut y = match b {
            Some((bs, bl)) => {
                let bias = slice(bs, bl, OP)?;
                if bias.len() != out {
                    candle_core::bail!("linear: bias of {} for {out} outputs", bias.len());
                }
                let mut y = zeroed(rows * out);
                if out > 0 {
                    y.par_chunks_mut(out * 64).for_each(|rows| {
                        for row in rows.chunks_mut(out) {
                            row.copy_from_slice(bias);
                        }
                    });
                }
                y
            }
            None => zeroed(rows * out),
        };
        let x_mat = Mat::rows(xs, rows, width)?;
        let w_t = Mat::rows(ws, out, width)?.t();
        matmul(&mut y, b.is_some(), x_mat, w_t, 1.0, ALL_THREADS)?;
        let mut shape = lead.to_vec();
        shape.push(out);
        Ok((CpuStorage::F32(y), Shape::from(shape)))
    }

    /// `dx = g · W`, `dW = gᵀ · x`, `db = Σ_rows g`; `dx` only when `x` is on the graph (the
    /// raw branch's detached prefix, pixels, noisy actions and time embeddings are not).
    fn backward(
        x: &Tensor,
        w: &Tensor,
        grad: &Tensor,
        with_bias: bool,
    ) -> Result<(Option<Tensor>, Tensor, Option<Tensor>)> {
        const OP: &str = "linear backward";
        let grad = grad.contiguous()?;
        let (out, width) = w.dims2()?;
        let rows: usize = x.dims()[..x.rank().saturating_sub(1)].iter().product();
        let (dx, dw, db) = with_data(&grad, OP, |g| {
            with_data(x, OP, |xs| {
                with_data(w, OP, |ws| {
                    let g_mat = Mat::rows(g, rows, out)?;
                    let dx = x
                        .track_op()
                        .then(|| product(g_mat, Mat::rows(ws, out, width)?, 1.0))
                        .transpose()?;
                    let dw = product(g_mat.t(), Mat::rows(xs, rows, width)?, 1.0)?;
                    let db = with_bias.then(|| column_sums(g, out));
                    Ok((dx, dw, db))
                })
            })
        })?;
        let device = x.device();
        Ok((
            dx.map(|dx| Tensor::from_vec(dx, x.shape(), device))
                .transpose()?,
            Tensor::from_vec(dw, w.shape(), device)?,
            db.map(|db| Tensor::from_vec(db, out, device)).transpose()?,
        ))
    }
}

impl CustomOp2 for Linear {
    fn name(&self) -> &'static str {
        "quovla-linear"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        Linear::forward((s1, l1), (s2, l2), None)
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (dx, dw, _) = Linear::backward(x, w, grad, false)?;
        Ok((dx, Some(dw)))
    }
}

impl CustomOp3 for Linear {
    fn name(&self) -> &'static str {
        "quovla-linear-bias"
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
        Linear::forward((s1, l1), (s2, l2), Some((s3, l3)))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (dx, dw, db) = Linear::backward(x, w, grad, true)?;
        Ok((dx, Some(dw), db))
    }
}

/// `x · Wᵀ + b` for `x [.., in]`, `w [out, in]`, `b [out]`, fused (f32 on the CPU; see
/// [`crate::ops::linear`]).
pub fn linear(x: &Tensor, w: &Tensor, b: Option<&Tensor>) -> Result<Tensor> {
    let x = x.contiguous()?;
    let w = w.contiguous()?;
    match b {
        Some(b) => x.apply_op3(&w, &b.contiguous()?, Linear),
        None => x.apply_op2(&w, Linear),
    }
}
