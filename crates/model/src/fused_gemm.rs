//! CPU ops built on matrix products, each one graph node with a hand-written backward: the
//! linear layer, Gemma's gated GELU and (grouped-query) attention.
//!
//! Composed from candle ops, a linear layer over `[B, L, in]` is five nodes (reshape,
//! transpose of W, matmul, bias, reshape back) and attention a dozen (head reshapes, QKᵀ,
//! scale, mask, softmax, ·V, transposes). candle's backward allocates a zeroed gradient
//! for every node and adds each contribution into it, single-threaded: on the `tiny`
//! preset that accumulation was about a third of the main thread's time. Here each op is
//! one node; its intermediates (the attention probabilities) live inside the op, and the
//! products run on the `gemm` crate candle itself uses, in parallel over independent
//! (batch, head) problems on rayon's pool, the same pool candle's matrix products use.
//!
//! [`crate::ops::linear`] and [`crate::ops::attention`] stay the definition (their composed
//! forms serve every other device and dtype); the tests hold both paths to the same values
//! and gradients.

use std::sync::Mutex;

use candle_core::{CpuStorage, CustomOp2, CustomOp3, Layout, Result, Shape, Storage, Tensor};
use gemm::Parallelism;
use rayon::prelude::*;

use crate::fused::{
    column_sums, exp_f32, gelu_tanh_value, gelu_tanh_value_and_slope, slice, zeroed, PAR_ELEMENTS,
};

// ---------------------------------------------------------------------------------------
// A bounds-checked view of `gemm::gemm`

/// A read-only strided view of a `rows × cols` f32 matrix: element `(i, j)` is
/// `data[i·row_stride + j·col_stride]`.
#[derive(Clone, Copy)]
struct Mat<'a> {
    data: &'a [f32],
    rows: usize,
    cols: usize,
    row_stride: usize,
    col_stride: usize,
}

impl<'a> Mat<'a> {
    /// A row-major `rows × cols` matrix at the start of `data`.
    fn rows(data: &'a [f32], rows: usize, cols: usize) -> Result<Self> {
        Mat {
            data,
            rows,
            cols,
            row_stride: cols,
            col_stride: 1,
        }
        .checked()
    }

    /// The transpose (a view: the strides swap).
    fn t(self) -> Self {
        Mat {
            rows: self.cols,
            cols: self.rows,
            row_stride: self.col_stride,
            col_stride: self.row_stride,
            ..self
        }
    }

    fn checked(self) -> Result<Self> {
        let inside = match last_index(self.rows, self.cols, self.row_stride, self.col_stride) {
            Ok(Some(last)) => last < self.data.len(),
            Ok(None) => true,
            Err(()) => false,
        };
        if !inside {
            candle_core::bail!(
                "matrix view {}×{} (strides {}, {}) past a slice of {}",
                self.rows,
                self.cols,
                self.row_stride,
                self.col_stride,
                self.data.len()
            );
        }
        Ok(self)
    }
}

/// The largest index a strided view touches: `None` when it is empty, an error when it does
/// not fit in `usize`.
fn last_index(
    rows: usize,
    cols: usize,
    row_stride: usize,
    col_stride: usize,
) -> std::result::Result<Option<usize>, ()> {
    if rows == 0 || cols == 0 {
        return Ok(None);
    }
    let along_rows = (rows - 1).checked_mul(row_stride).ok_or(())?;
    let along_cols = (cols - 1).checked_mul(col_stride).ok_or(())?;
    along_rows.checked_add(along_cols).map(Some).ok_or(())
}

/// `dst ← scale · a · b`, or `dst ← dst + scale · a · b` with `accumulate`, for a row-major
/// `dst` of `a.rows × b.cols`. Every index gemm touches is checked against the slices first.
// The workspace denies unsafe code; gemm's entry point takes raw pointers and strides, and
// this is the one place that calls it.
#[allow(unsafe_code)]
fn matmul(
    dst: &mut [f32],
    accumulate: bool,
    a: Mat<'_>,
    b: Mat<'_>,
    scale: f32,
    parallelism: Parallelism,
) -> Result<()> {
    let (m, k, n) = (a.rows, a.cols, b.cols);
    if b.rows != k {
        candle_core::bail!("matmul: {m}×{k} by {}×{n}", b.rows);
    }
    if m.checked_mul(n) != Some(dst.len()) {
        candle_core::bail!("matmul: destination of {} for {m}×{n}", dst.len());
    }
    let (a, b) = (a.checked()?, b.checked()?);
    // gemm takes isize strides. A dimension of length 1 never moves along its stride, so any
    // stride (even one past isize) is replaced by 1 there rather than cast.
    let stride = |len: usize, stride: usize| -> Result<isize> {
        if len <= 1 {
            return Ok(1);
        }
        isize::try_from(stride)
            .map_err(|_| candle_core::Error::Msg(format!("matmul: stride {stride} past isize")))
    };
    let (a_rs, a_cs) = (stride(a.rows, a.row_stride)?, stride(a.cols, a.col_stride)?);
    let (b_rs, b_cs) = (stride(b.rows, b.row_stride)?, stride(b.cols, b.col_stride)?);
    let dst_rs = isize::try_from(n)
        .map_err(|_| candle_core::Error::Msg(format!("matmul: {n} columns past isize")))?;
    if m == 0 || n == 0 {
        return Ok(());
    }
    if k == 0 {
        if !accumulate {
            dst.fill(0.0);
        }
        return Ok(());
    }
    // SAFETY: `a` and `b` were checked to stay inside their slices for every (i, j) of their
    // shapes, and `dst` is exactly `m × n`, row-major (distinct elements never alias); gemm
    // reads `a` (m×k), `b` (k×n) and writes only `dst`, and the `&mut` borrow excludes any
    // other access meanwhile. The strides were converted to isize without wrapping.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            dst_rs,
            accumulate,
            a.data.as_ptr(),
            a_cs,
            a_rs,
            b.data.as_ptr(),
            b_cs,
            b_rs,
            1.0,
            scale,
            false,
            false,
            false,
            parallelism,
        );
    }
    Ok(())
}

/// All of rayon's threads for one large product (gemm itself falls back to one thread on
/// small ones).
const ALL_THREADS: Parallelism = Parallelism::Rayon(0);

/// `scale · a · b` into a fresh row-major buffer, on all threads.
fn product(a: Mat<'_>, b: Mat<'_>, scale: f32) -> Result<Vec<f32>> {
    let mut dst = zeroed(a.rows * b.cols);
    matmul(&mut dst, false, a, b, scale, ALL_THREADS)?;
    Ok(dst)
}

/// Runs `f` on the contiguous f32 data of `t` (a backward pass receives tensors, not
/// storages).
fn with_data<R>(t: &Tensor, op: &str, f: impl FnOnce(&[f32]) -> Result<R>) -> Result<R> {
    let (storage, layout) = t.storage_and_layout();
    match &*storage {
        Storage::Cpu(cpu) => f(slice(cpu, layout, op)?),
        _ => candle_core::bail!("{op}: not on the CPU"),
    }
}

// ---------------------------------------------------------------------------------------
// Linear: y = x · Wᵀ (+ b)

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

// ---------------------------------------------------------------------------------------
// Gated GELU (Gemma's MLP before its down projection)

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

// ---------------------------------------------------------------------------------------
// Attention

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

fn poisoned(op: &str) -> candle_core::Error {
    candle_core::Error::Msg(format!(
        "{op}: a thread panicked while holding its saved activations"
    ))
}

/// Softmax of one row in place, the max subtracted first.
fn softmax_in_place(row: &mut [f32]) {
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

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    #[test]
    fn views_past_their_slice_and_mismatched_products_are_refused() {
        let data = [1f32, 2.0, 3.0, 4.0, 5.0, 6.0];
        assert!(Mat::rows(&data, 2, 3).is_ok());
        assert!(Mat::rows(&data, 3, 3).is_err(), "needs 9 elements");
        assert!(
            Mat::rows(&data, 0, 100).is_ok(),
            "an empty view touches nothing"
        );
        let huge = Mat {
            data: &data,
            rows: 2,
            cols: 2,
            row_stride: usize::MAX,
            col_stride: 1,
        };
        assert!(
            huge.checked().is_err(),
            "an index past usize is refused, not wrapped"
        );
        let a = Mat::rows(&data, 2, 3).unwrap();
        let mut dst = vec![0f32; 4];
        assert!(
            matmul(&mut dst, false, a, a, 1.0, Parallelism::None).is_err(),
            "2×3 by 2×3"
        );
        let mut short = vec![0f32; 3];
        assert!(matmul(&mut short, false, a, a.t(), 1.0, Parallelism::None).is_err());
        // And a product that fits: [[1,2,3],[4,5,6]]·[[1,2,3],[4,5,6]]ᵀ = [[14,32],[32,77]].
        matmul(&mut dst, false, a, a.t(), 1.0, Parallelism::None).unwrap();
        assert_eq!(dst, [14.0, 32.0, 32.0, 77.0]);
        // Accumulating with a scale: dst + 0.5·(a·aᵀ).
        matmul(&mut dst, true, a, a.t(), 0.5, Parallelism::None).unwrap();
        assert_eq!(dst, [21.0, 48.0, 48.0, 115.5]);
    }
}
