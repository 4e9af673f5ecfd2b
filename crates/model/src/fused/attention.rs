//! (Grouped-query) attention as one node: per (batch, kv head) problem, the query heads
//! sharing that kv head stacked, the probabilities kept for the backward.

use std::sync::Mutex;

use candle_core::{CpuStorage, CustomOp3, Layout, Result, Shape, Tensor};
use gemm::Parallelism;
use rayon::prelude::*;

use super::matmul::{matmul, Mat, ALL_THREADS};
use super::poisoned;
use super::rows::{slice, with_data, zeroed};
use super::softmax::softmax_in_place;

/// `softmax(q·kᵀ/√hd + mask)·v` per head, the query heads that share a key/value head
/// stacked into one problem. The probabilities are kept for the backward pass.
struct Attention {
    /// The additive mask `[B, 1, Lq or 1, Lk]`, a constant (detached, contiguous).
    mask: Option<Tensor>,
    /// `P [B, Hkv, group·Lq, Lk]` from the forward pass.
    probs: Mutex<Option<Vec<f32>>>,
}

/// The sizes of one attention call.
#[derive(Clone, Copy)]
struct AttentionDims {
    batch: usize,
    q_heads: usize,
    kv_heads: usize,
    q_len: usize,
    k_len: usize,
    head_dim: usize,
}

impl AttentionDims {
    fn new(q: &Layout, k: &Layout, v: &Layout) -> Result<Self> {
        let (batch, q_heads, q_len, head_dim) = q.shape().dims4()?;
        let (kb, kv_heads, k_len, khd) = k.shape().dims4()?;
        if (kb, khd) != (batch, head_dim) || v.dims() != k.dims() {
            candle_core::bail!(
                "attention: q {:?}, k {:?}, v {:?}",
                q.dims(),
                k.dims(),
                v.dims()
            );
        }
        if [batch, q_heads, q_len, head_dim, kv_heads, k_len].contains(&0) {
            candle_core::bail!("attention: an empty dimension");
        }
        if q_heads % kv_heads != 0 {
            candle_core::bail!("attention: {q_heads} query heads over {kv_heads} kv heads");
        }
        Ok(AttentionDims {
            batch,
            q_heads,
            kv_heads,
            q_len,
            k_len,
            head_dim,
        })
    }

    fn group(&self) -> usize {
        self.q_heads / self.kv_heads
    }

    /// Query rows of one (batch, kv head) problem.
    fn group_rows(&self) -> usize {
        self.group() * self.q_len
    }

    fn problems(&self) -> usize {
        self.batch * self.kv_heads
    }

    fn scale(&self) -> f32 {
        1.0 / (self.head_dim as f32).sqrt()
    }

    /// Parallel over problems when there are enough of them for every thread, else each
    /// product uses all threads.
    fn parallelism(&self) -> Parallelism {
        if self.problems() >= 2 * rayon::current_num_threads() {
            Parallelism::None
        } else {
            ALL_THREADS
        }
    }

    /// Copies one problem's rows of the `[B, Lq, Hq·hd]` layout into its head-major
    /// `[group·Lq, hd]` block.
    fn gather_heads(&self, flat: &[f32], problem: usize, block: &mut [f32]) {
        let (b, kvh) = (problem / self.kv_heads, problem % self.kv_heads);
        let hd = self.head_dim;
        let row = self.q_heads * hd;
        for h in 0..self.group() {
            let head = kvh * self.group() + h;
            for l in 0..self.q_len {
                let src = (b * self.q_len + l) * row + head * hd;
                let dst = (h * self.q_len + l) * hd;
                block[dst..dst + hd].copy_from_slice(&flat[src..src + hd]);
            }
        }
    }
}

impl Attention {
    /// Runs `f` with the mask's rows and how many there are per batch entry (`Lq`, or 1 for
    /// a key mask shared by every query), or `None` without a mask.
    fn with_mask<R>(
        &self,
        dims: &AttentionDims,
        f: impl FnOnce(Option<(&[f32], usize)>) -> Result<R>,
    ) -> Result<R> {
        let Some(mask) = &self.mask else {
            return f(None);
        };
        let rows = match mask.dims() {
            &[b, 1, rows, lk] if b == dims.batch && lk == dims.k_len => rows,
            _ => 0,
        };
        if rows != 1 && rows != dims.q_len {
            candle_core::bail!(
                "attention: mask {:?} for {}×{} logits",
                mask.dims(),
                dims.q_len,
                dims.k_len
            );
        }
        with_data(mask, "attention mask", |m| f(Some((m, rows))))
    }
}

impl CustomOp3 for Attention {
    fn name(&self) -> &'static str {
        "quovla-attention"
    }

    fn cpu_fwd(
        &self,
        qs: &CpuStorage,
        ql: &Layout,
        ks: &CpuStorage,
        kl: &Layout,
        vs: &CpuStorage,
        vl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        const OP: &str = "attention";
        let dims = AttentionDims::new(ql, kl, vl)?;
        let (q, k, v) = (slice(qs, ql, OP)?, slice(ks, kl, OP)?, slice(vs, vl, OP)?);
        let (rows, lk, hd) = (dims.group_rows(), dims.k_len, dims.head_dim);
        let kv_block = lk * hd;
        let par = dims.parallelism();
        let mut probs = zeroed(dims.problems() * rows * lk);
        let mut heads = zeroed(dims.problems() * rows * hd);
        self.with_mask(&dims, |mask| {
            probs
                .par_chunks_mut(rows * lk)
                .zip(heads.par_chunks_mut(rows * hd))
                .enumerate()
                .try_for_each(|(p, (pr, out))| -> Result<()> {
                    let b = p / dims.kv_heads;
                    let qg = Mat::rows(&q[p * rows * hd..], rows, hd)?;
                    let kg = Mat::rows(&k[p * kv_block..], lk, hd)?;
                    let vg = Mat::rows(&v[p * kv_block..], lk, hd)?;
                    matmul(pr, false, qg, kg.t(), dims.scale(), par)?;
                    for (r, logits) in pr.chunks_mut(lk).enumerate() {
                        if let Some((mask, mask_rows)) = mask {
                            let l = (r % dims.q_len) % mask_rows;
                            let m = &mask[(b * mask_rows + l) * lk..][..lk];
                            for (x, &m) in logits.iter_mut().zip(m) {
                                *x += m;
                            }
                        }
                        softmax_in_place(logits);
                    }
                    matmul(out, false, Mat::rows(pr, rows, lk)?, vg, 1.0, par)
                })
        })?;
        // Head-major blocks back to `[B, Lq, Hq·hd]`.
        let row = dims.q_heads * hd;
        let mut y = zeroed(dims.batch * dims.q_len * row);
        y.par_chunks_mut(dims.q_len * row)
            .enumerate()
            .for_each(|(b, yb)| {
                for kvh in 0..dims.kv_heads {
                    let block = &heads[(b * dims.kv_heads + kvh) * rows * hd..][..rows * hd];
                    for h in 0..dims.group() {
                        let head = kvh * dims.group() + h;
                        for l in 0..dims.q_len {
                            let src = (h * dims.q_len + l) * hd;
                            let dst = l * row + head * hd;
                            yb[dst..dst + hd].copy_from_slice(&block[src..src + hd]);
                        }
                    }
                }
            });
        *self.probs.lock().map_err(|_| poisoned("attention"))? = Some(probs);
        Ok((
            CpuStorage::F32(y),
            Shape::from((dims.batch, dims.q_len, row)),
        ))
    }

    fn bwd(
        &self,
        q: &Tensor,
        k: &Tensor,
        v: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        const OP: &str = "attention backward";
        let dims = AttentionDims::new(q.layout(), k.layout(), v.layout())?;
        let grad = grad.contiguous()?;
        let guard = self.probs.lock().map_err(|_| poisoned("attention"))?;
        let Some(probs) = guard.as_ref() else {
            candle_core::bail!("attention backward before its forward pass");
        };
        let (rows, lk, hd) = (dims.group_rows(), dims.k_len, dims.head_dim);
        let kv_block = lk * hd;
        let par = dims.parallelism();
        let scale = dims.scale();
        let mut dq = zeroed(q.elem_count());
        let mut dk = zeroed(k.elem_count());
        let mut dv = zeroed(v.elem_count());
        with_data(&grad, OP, |g| {
            with_data(q, OP, |q| {
                with_data(k, OP, |k| {
                    with_data(v, OP, |v| {
                        dq.par_chunks_mut(rows * hd)
                            .zip(dk.par_chunks_mut(kv_block))
                            .zip(dv.par_chunks_mut(kv_block))
                            .enumerate()
                            .try_for_each(|(p, ((dq, dk), dv))| -> Result<()> {
                                let pr = Mat::rows(&probs[p * rows * lk..], rows, lk)?;
                                let qg = Mat::rows(&q[p * rows * hd..], rows, hd)?;
                                let kg = Mat::rows(&k[p * kv_block..], lk, hd)?;
                                let vg = Mat::rows(&v[p * kv_block..], lk, hd)?;
                                let mut g_heads = vec![0f32; rows * hd];
                                dims.gather_heads(g, p, &mut g_heads);
                                let go = Mat::rows(&g_heads, rows, hd)?;
                                // dV = Pᵀ·dO
                                matmul(dv, false, pr.t(), go, 1.0, par)?;
                                // dP = dO·Vᵀ, then dS = P ⊙ (dP − Σ dP·P), row by row.
                                let mut ds = vec![0f32; rows * lk];
                                matmul(&mut ds, false, go, vg.t(), 1.0, par)?;
                                for (d, p) in ds.chunks_mut(lk).zip(pr.data.chunks(lk)) {
                                    let dot: f32 = d.iter().zip(p).map(|(d, p)| d * p).sum();
                                    for (d, &p) in d.iter_mut().zip(p) {
                                        *d = p * (*d - dot);
                                    }
                                }
                                let ds = Mat::rows(&ds, rows, lk)?;
                                // The logits were scale·Q·Kᵀ.
                                matmul(dq, false, ds, kg, scale, par)?;
                                matmul(dk, false, ds.t(), qg, scale, par)
                            })
                    })
                })
            })
        })?;
        drop(guard);
        let device = q.device();
        Ok((
            Some(Tensor::from_vec(dq, q.shape(), device)?),
            Some(Tensor::from_vec(dk, k.shape(), device)?),
            Some(Tensor::from_vec(dv, v.shape(), device)?),
        ))
    }
}

/// Attention on projected `q [B, Hq, Lq, hd]`, `k`, `v [B, Hkv, Lk, hd]` under the additive
/// `mask [B, 1, Lq, Lk]` (or `[B, 1, 1, Lk]`, one row for every query), fused (f32 on the CPU; see [`crate::ops::attention`]). Returns
/// `[B, Lq, Hq·hd]`.
pub fn attention(q: &Tensor, k: &Tensor, v: &Tensor, mask: Option<&Tensor>) -> Result<Tensor> {
    let mask = mask.map(|m| m.detach().contiguous()).transpose()?;
    q.contiguous()?.apply_op3(
        &k.contiguous()?,
        &v.contiguous()?,
        Attention {
            mask,
            probs: Mutex::new(None),
        },
    )
}
