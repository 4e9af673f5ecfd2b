//! Gemma's gated GELU, `gelu_tanh(x·W_gateᵀ) ⊙ (x·W_upᵀ)`, as one node that keeps both
//! pre-activations for its backward.

use std::sync::Mutex;

use candle_core::{CpuStorage, CustomOp3, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use super::gelu::{gelu_tanh_value, gelu_tanh_value_and_slope};
use super::matmul::{matmul, product, Mat, ALL_THREADS};
use super::poisoned;
use super::rows::{slice, with_data, zeroed, PAR_ELEMENTS};

/// `gelu_tanh(x·W_gateᵀ) ⊙ (x·W_upᵀ)`. Composed, that is four graph nodes as wide as the MLP
/// (two projections, the GELU, the product); here one, with both pre-activations kept for the
/// backward pass.
struct GatedGelu {
    /// `(x·W_gateᵀ, x·W_upᵀ)`, `[rows, mlp]` each, from the forward pass.
    pre: Mutex<Option<(Vec<f32>, Vec<f32>)>>,
}

impl CustomOp3 for GatedGelu {
    fn name(&self) -> &'static str {
        "quovla-gated-gelu"
    }

    fn cpu_fwd(
        &self,
        xs: &CpuStorage,
        xl: &Layout,
        gs: &CpuStorage,
        gl: &Layout,
        us: &CpuStorage,
        ul: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        const OP: &str = "gated-gelu";
        let (x, wg, wu) = (slice(xs, xl, OP)?, slice(gs, gl, OP)?, slice(us, ul, OP)?);
        let (mlp, width) = gl.shape().dims2()?;
        let Some((&x_width, lead)) = xl.dims().split_last() else {
            candle_core::bail!("gated-gelu: a scalar input");
        };
        if x_width != width || ul.dims() != gl.dims() {
            candle_core::bail!(
                "gated-gelu: input {:?}, gate {:?}, up {:?}",
                xl.dims(),
                gl.dims(),
                ul.dims()
            );
        }
        let rows: usize = lead.iter().product();
        let x_mat = Mat::rows(x, rows, width)?;
        let a = product(x_mat, Mat::rows(wg, mlp, width)?.t(), 1.0)?;
        let b = product(x_mat, Mat::rows(wu, mlp, width)?.t(), 1.0)?;
        let mut h = zeroed(rows * mlp);
        h.par_chunks_mut(PAR_ELEMENTS)
            .zip(a.par_chunks(PAR_ELEMENTS).zip(b.par_chunks(PAR_ELEMENTS)))
            .for_each(|(h, (a, b))| {
                for ((h, &a), &b) in h.iter_mut().zip(a).zip(b) {
                    *h = gelu_tanh_value(a) * b;
                }
            });
        *self.pre.lock().map_err(|_| poisoned("gated-gelu"))? = Some((a, b));
        let mut shape = lead.to_vec();
        shape.push(mlp);
        Ok((CpuStorage::F32(h), Shape::from(shape)))
    }

    fn bwd(
        &self,
        x: &Tensor,
        wg: &Tensor,
        wu: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        const OP: &str = "gated-gelu backward";
        let grad = grad.contiguous()?;
        let (mlp, width) = wg.dims2()?;
        let rows: usize = x.dims()[..x.rank().saturating_sub(1)].iter().product();
        let guard = self.pre.lock().map_err(|_| poisoned("gated-gelu"))?;
        let Some((a, b)) = guard.as_ref() else {
            candle_core::bail!("gated-gelu backward before its forward pass");
        };
        // da = g ⊙ b ⊙ gelu'(a), db = g ⊙ gelu(a), in one pass.
        let (mut da, mut db) = (zeroed(rows * mlp), zeroed(rows * mlp));
        with_data(&grad, OP, |g| {
            da.par_chunks_mut(PAR_ELEMENTS)
                .zip(db.par_chunks_mut(PAR_ELEMENTS))
                .zip(g.par_chunks(PAR_ELEMENTS))
                .zip(a.par_chunks(PAR_ELEMENTS).zip(b.par_chunks(PAR_ELEMENTS)))
                .for_each(|(((da, db), g), (a, b))| {
                    for ((((da, db), &g), &a), &b) in
                        da.iter_mut().zip(db.iter_mut()).zip(g).zip(a).zip(b)
                    {
                        let (value, slope) = gelu_tanh_value_and_slope(a);
                        *da = g * b * slope;
                        *db = g * value;
                    }
                });
            Ok(())
        })?;
        drop(guard);
        let (dx, dwg, dwu) = with_data(x, OP, |xs| {
            with_data(wg, OP, |wgs| {
                with_data(wu, OP, |wus| {
                    let (da_mat, db_mat) = (Mat::rows(&da, rows, mlp)?, Mat::rows(&db, rows, mlp)?);
                    let dx = if x.track_op() {
                        let mut dx = product(da_mat, Mat::rows(wgs, mlp, width)?, 1.0)?;
                        matmul(
                            &mut dx,
                            true,
                            db_mat,
                            Mat::rows(wus, mlp, width)?,
                            1.0,
                            ALL_THREADS,
                        )?;
                        Some(dx)
                    } else {
                        None
                    };
                    let x_mat = Mat::rows(xs, rows, width)?;
                    let dwg = product(da_mat.t(), x_mat, 1.0)?;
                    let dwu = product(db_mat.t(), x_mat, 1.0)?;
                    Ok((dx, dwg, dwu))
                })
            })
        })?;
        let device = x.device();
        Ok((
            dx.map(|dx| Tensor::from_vec(dx, x.shape(), device))
                .transpose()?,
            Some(Tensor::from_vec(dwg, wg.shape(), device)?),
            Some(Tensor::from_vec(dwu, wu.shape(), device)?),
        ))
    }
}

/// `gelu_tanh(x·W_gateᵀ) ⊙ (x·W_upᵀ)` for `x [.., in]`, `w_gate`, `w_up [mlp, in]`, fused (f32
/// on the CPU; see [`crate::ops::gated_gelu`]).
pub fn gated_gelu(x: &Tensor, w_gate: &Tensor, w_up: &Tensor) -> Result<Tensor> {
    x.contiguous()?.apply_op3(
        &w_gate.contiguous()?,
        &w_up.contiguous()?,
        GatedGelu {
            pre: Mutex::new(None),
        },
    )
}
