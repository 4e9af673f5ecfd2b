//! The building blocks every layer is made of, written only with candle ops that have a
//! backward pass.
//!
//! candle-nn's fused `softmax_last_dim`, `rms_norm`, `layer_norm`, `rope` and `sdpa` kernels
//! have no backward implementation and silently return no gradient for their inputs; a
//! model built on them trains only the layers after the last fused op. Everything here is
//! composed of elementwise ops, reductions and matmuls instead. On the CPU in f32, GELU,
//! softmax, the two normalizations and RoPE take the fused kernels of [`crate::fused`], which carry
//! their own backward; the composed `*_composed` forms are the definition and every other
//! device's path.

use candle_core::{DType, Device, Result, Tensor, D};

use crate::fused;

/// `x · Wᵀ + b` for `x [.., in]`, `w [out, in]` (PyTorch's layout), `b [out]`.
pub fn linear(x: &Tensor, w: &Tensor, b: Option<&Tensor>) -> Result<Tensor> {
    if fused::applies(x)
        && fused::applies(w)
        && x.rank() >= 1
        && w.rank() == 2
        && b.is_none_or(|b| fused::applies(b) && b.rank() == 1)
    {
        return fused::linear(x, w, b);
    }
    linear_composed(x, w, b)
}

/// [`linear`] from candle's matmul: the definition, and the path on other devices.
pub fn linear_composed(x: &Tensor, w: &Tensor, b: Option<&Tensor>) -> Result<Tensor> {
    // One `[rows, in] × [in, out]` product over all leading dims rather than a broadcast
    // batched matmul: the weight gradient is then a single matmul, not one per batch entry
    // followed by a sum.
    let dims = x.dims();
    let y = match dims.split_last() {
        Some((&width, lead)) if lead.len() > 1 => {
            let rows: usize = lead.iter().product();
            let mut out_shape = lead.to_vec();
            out_shape.push(w.dim(0)?);
            x.reshape((rows, width))?
                .matmul(&w.t()?)?
                .reshape(out_shape)?
        }
        _ => x.broadcast_matmul(&w.t()?)?,
    };
    match b {
        Some(b) => add_bias(&y, b),
        None => Ok(y),
    }
}

/// [`linear`] with bf16 operands and a bf16 product, accumulated in f32 (a GPU's tensor
/// cores; candle's CPU matmul widens bf16 to f32, multiplies and narrows back, the same
/// numbers), widened to f32 before the bias. The backward pass's two products are bf16
/// too; the gradients reaching `x`, `w` and `b` are f32, so `w` stays an f32 master
/// weight.
pub fn linear_bf16(x: &Tensor, w: &Tensor, b: Option<&Tensor>) -> Result<Tensor> {
    let y = linear_composed(&x.to_dtype(DType::BF16)?, &w.to_dtype(DType::BF16)?, None)?
        .to_dtype(x.dtype())?;
    match b {
        Some(b) => add_bias(&y, b),
        None => Ok(y),
    }
}

/// [`gated_gelu`] with its two products by [`linear_bf16`] (the GELU and the product in
/// f32).
pub fn gated_gelu_bf16(x: &Tensor, w_gate: &Tensor, w_up: &Tensor) -> Result<Tensor> {
    gelu_tanh(&linear_bf16(x, w_gate, None)?)? * linear_bf16(x, w_up, None)?
}

/// Gemma's gated MLP before the down projection: `gelu_tanh(x·W_gateᵀ) ⊙ (x·W_upᵀ)`.
pub fn gated_gelu(x: &Tensor, w_gate: &Tensor, w_up: &Tensor) -> Result<Tensor> {
    if [x, w_gate, w_up].iter().all(|t| fused::applies(t))
        && x.rank() >= 1
        && w_gate.rank() == 2
        && w_gate.dims() == w_up.dims()
    {
        return fused::gated_gelu(x, w_gate, w_up);
    }
    gated_gelu_composed(x, w_gate, w_up)
}

/// [`gated_gelu`] as two linear layers, a GELU and a product.
pub fn gated_gelu_composed(x: &Tensor, w_gate: &Tensor, w_up: &Tensor) -> Result<Tensor> {
    gelu_tanh(&linear_composed(x, w_gate, None)?)? * linear_composed(x, w_up, None)?
}

/// Softmax over the last axis. The max is subtracted for stability and detached: the
/// softmax is invariant to it, so its gradient contribution is exactly zero anyway.
pub fn softmax_last(x: &Tensor) -> Result<Tensor> {
    if fused::applies(x) {
        return fused::softmax_last(x);
    }
    softmax_last_composed(x)
}

/// [`softmax_last`] from candle's elementwise ops: the definition, and the path on devices
/// without a fused kernel.
pub fn softmax_last_composed(x: &Tensor) -> Result<Tensor> {
    let max = x.max_keepdim(D::Minus1)?.detach();
    let e = x.broadcast_sub(&max)?.exp()?;
    let sum = e.sum_keepdim(D::Minus1)?;
    e.broadcast_div(&sum)
}

/// `x / sqrt(mean(x²) + eps)` over the last axis.
pub fn rms_normalize(x: &Tensor, eps: f64) -> Result<Tensor> {
    if fused::applies(x) {
        return fused::rms_normalize(x, eps);
    }
    rms_normalize_composed(x, eps)
}

/// [`rms_normalize`] from candle's elementwise ops.
pub fn rms_normalize_composed(x: &Tensor, eps: f64) -> Result<Tensor> {
    let ms = x.sqr()?.mean_keepdim(D::Minus1)?;
    x.broadcast_div(&(ms + eps)?.sqrt()?)
}

/// Gemma's RMSNorm: `rms_normalize(x) · (1 + w)`.
pub fn gemma_rms_norm(x: &Tensor, w: &Tensor, eps: f64) -> Result<Tensor> {
    let gain = (w + 1.0)?;
    if fused::applies(x) && fused::applies(&gain) && gain.rank() == 1 {
        return fused::normalize_scaled(x, &gain, None, eps, false);
    }
    scale_columns(&rms_normalize(x, eps)?, &gain)
}

/// LayerNorm over the last axis with gain and bias (population variance, as PyTorch).
pub fn layer_norm(x: &Tensor, w: &Tensor, b: &Tensor, eps: f64) -> Result<Tensor> {
    if [x, w, b].iter().all(|t| fused::applies(t)) && w.rank() == 1 && b.rank() == 1 {
        return fused::normalize_scaled(x, w, Some(b), eps, true);
    }
    add_bias(&scale_columns(&layer_normalize(x, eps)?, w)?, b)
}

/// `x ⊙ g` for a gain `g [C]` over the last axis of `x [.., C]`.
pub fn scale_columns(x: &Tensor, g: &Tensor) -> Result<Tensor> {
    if fused::applies(x) && fused::applies(g) && g.rank() == 1 {
        return fused::scale_columns(x, g);
    }
    x.broadcast_mul(g)
}

/// `x + b` for a bias `b [C]` over the last axis of `x [.., C]`.
pub fn add_bias(x: &Tensor, b: &Tensor) -> Result<Tensor> {
    if fused::applies(x) && fused::applies(b) && b.rank() == 1 {
        return fused::add_bias(x, b);
    }
    x.broadcast_add(b)
}

/// `(x − mean) / sqrt(var + eps)` over the last axis: LayerNorm without gain and bias.
pub fn layer_normalize(x: &Tensor, eps: f64) -> Result<Tensor> {
    if fused::applies(x) {
        return fused::layer_normalize(x, eps);
    }
    layer_normalize_composed(x, eps)
}

/// [`layer_normalize`] from candle's elementwise ops.
pub fn layer_normalize_composed(x: &Tensor, eps: f64) -> Result<Tensor> {
    let mean = x.mean_keepdim(D::Minus1)?;
    let centred = x.broadcast_sub(&mean)?;
    let var = centred.sqr()?.mean_keepdim(D::Minus1)?;
    centred.broadcast_div(&(var + eps)?.sqrt()?)
}

/// The tanh approximation of GELU (`gelu_pytorch_tanh`), as Gemma and SigLIP use.
pub fn gelu_tanh(x: &Tensor) -> Result<Tensor> {
    if fused::applies(x) {
        return fused::gelu_tanh(x);
    }
    gelu_tanh_composed(x)
}

/// [`gelu_tanh`] as candle's own op (whose backward is composed of elementwise ops).
pub fn gelu_tanh_composed(x: &Tensor) -> Result<Tensor> {
    x.gelu()
}

/// `x · σ(x)`.
pub fn swish(x: &Tensor) -> Result<Tensor> {
    x.silu()
}

/// `σ(x) = 1 / (1 + e^(−x))`.
pub fn sigmoid(x: &Tensor) -> Result<Tensor> {
    (x.neg()?.exp()? + 1.0)?.recip()
}

/// Rotary embedding tables for integer positions `[B, L]`: `(cos, sin)`, each `[B, 1, L,
/// head_dim]`, in the half-split layout of Hugging Face's Gemma (`rotate_half`).
pub fn rope_tables(
    positions: &[Vec<i64>],
    head_dim: usize,
    theta: f64,
    device: &Device,
) -> Result<(Tensor, Tensor)> {
    let half = head_dim / 2;
    let b = positions.len();
    let l = positions.first().map_or(0, Vec::len);
    let inv: Vec<f64> = (0..half)
        .map(|i| 1.0 / theta.powf(2.0 * i as f64 / head_dim as f64))
        .collect();
    // Each distinct position's angles once: a batch repeats the same few hundred positions
    // in every sample, and sin/cos in f64 per token are costly (bench/README.md).
    let (lo, hi) = positions
        .iter()
        .flatten()
        .fold((i64::MAX, i64::MIN), |(lo, hi), &p| (lo.min(p), hi.max(p)));
    let span = if lo <= hi { (hi - lo) as usize + 1 } else { 0 };
    let angles = |p: i64, cos: &mut Vec<f32>, sin: &mut Vec<f32>| {
        for f in &inv {
            let a = p as f64 * f;
            cos.push(a.cos() as f32);
            sin.push(a.sin() as f32);
        }
    };
    let (mut table_cos, mut table_sin) = (Vec::new(), Vec::new());
    let tabled = span <= b * l;
    if tabled {
        table_cos.reserve(span * half);
        table_sin.reserve(span * half);
        for p in lo..=hi {
            angles(p, &mut table_cos, &mut table_sin);
        }
    }
    let mut cos = Vec::with_capacity(b * l * head_dim);
    let mut sin = Vec::with_capacity(b * l * head_dim);
    let (mut row_cos, mut row_sin) = (Vec::with_capacity(half), Vec::with_capacity(half));
    for &p in positions.iter().flatten() {
        let (c, s) = if tabled {
            let at = (p - lo) as usize * half;
            (&table_cos[at..at + half], &table_sin[at..at + half])
        } else {
            row_cos.clear();
            row_sin.clear();
            angles(p, &mut row_cos, &mut row_sin);
            (&row_cos[..], &row_sin[..])
        };
        // The half-split layout repeats the frequencies: [f₀ … f_{h−1}, f₀ … f_{h−1}].
        for _ in 0..2 {
            cos.extend_from_slice(c);
            sin.extend_from_slice(s);
        }
    }
    let shape = (b, 1, l, head_dim);
    Ok((
        Tensor::from_vec(cos, shape, device)?,
        Tensor::from_vec(sin, shape, device)?,
    ))
}

/// Applies rotary embeddings to `x [B, H, L, head_dim]`: `x·cos + rotate_half(x)·sin`.
pub fn apply_rope(x: &Tensor, cos: &Tensor, sin: &Tensor) -> Result<Tensor> {
    let per_sample_tables = match x.dims() {
        &[b, _, l, hd] => cos.dims() == [b, 1, l, hd] && sin.dims() == [b, 1, l, hd],
        _ => false,
    };
    if fused::applies(x) && per_sample_tables {
        return fused::apply_rope(x, cos, sin);
    }
    apply_rope_composed(x, cos, sin)
}

/// [`apply_rope`] from candle's ops.
pub fn apply_rope_composed(x: &Tensor, cos: &Tensor, sin: &Tensor) -> Result<Tensor> {
    let hd = x.dim(D::Minus1)?;
    let half = hd / 2;
    let x1 = x.narrow(D::Minus1, 0, half)?;
    let x2 = x.narrow(D::Minus1, half, hd - half)?;
    let rotated = Tensor::cat(&[&x2.neg()?, &x1], D::Minus1)?;
    x.broadcast_mul(cos)? + rotated.broadcast_mul(sin)?
}

/// An additive attention mask `[B, 1, Lq, Lk]` from a boolean "may attend" table
/// (`allowed[b][q][k]`): 0 where allowed, a large negative number elsewhere.
pub fn additive_mask(allowed: &[Vec<Vec<bool>>], device: &Device) -> Result<Tensor> {
    let b = allowed.len();
    let lq = allowed.first().map_or(0, Vec::len);
    let lk = allowed.first().and_then(|a| a.first()).map_or(0, Vec::len);
    let mut v = Vec::with_capacity(b * lq * lk);
    for per_b in allowed {
        for per_q in per_b {
            v.extend(per_q.iter().map(|&ok| if ok { 0f32 } else { MASKED }));
        }
    }
    Tensor::from_vec(v, (b, 1, lq, lk), device)
}

/// The additive value of a masked attention logit: large enough that `exp` gives exactly
/// zero after the max is subtracted, small enough to stay finite in f32 sums.
pub const MASKED: f32 = -1e9;

/// Multi-head attention on already-projected tensors: `q [B, Hq, Lq, hd]`, `k`, `v`
/// `[B, Hkv, Lk, hd]` with `Hq` a multiple of `Hkv` (grouped-query attention), `mask`
/// additive `[B, 1, Lq, Lk]`. Returns `[B, Lq, Hq·hd]`.
pub fn attention(q: &Tensor, k: &Tensor, v: &Tensor, mask: Option<&Tensor>) -> Result<Tensor> {
    let mask_fits = match mask {
        None => true,
        Some(m) => {
            fused::applies(m)
                && q.rank() == 4
                && k.rank() == 4
                && (m.dims() == [q.dims()[0], 1, q.dims()[2], k.dims()[2]]
                    || m.dims() == [q.dims()[0], 1, 1, k.dims()[2]])
        }
    };
    if mask_fits
        && [q, k, v]
            .iter()
            .all(|t| fused::applies(t) && t.elem_count() > 0)
    {
        return fused::attention(q, k, v, mask);
    }
    attention_composed(q, k, v, mask)
}

/// [`attention`] from candle's ops: the definition, and the path on other devices.
pub fn attention_composed(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    mask: Option<&Tensor>,
) -> Result<Tensor> {
    let (b, hq, lq, hd) = q.dims4()?;
    let hkv = k.dim(1)?;
    let lk = k.dim(2)?;
    let group = hq / hkv;
    // [B, Hkv, group·Lq, hd]: the query heads that share a KV head stacked along the
    // sequence, so one batched matmul serves them all without copying K and V.
    let qg = q.reshape((b, hkv, group * lq, hd))?;
    let scale = 1.0 / (hd as f64).sqrt();
    let logits = (qg.matmul(&k.t()?)? * scale)?; // [B, Hkv, group·Lq, Lk]
    let logits = match mask {
        Some(m) => logits
            .reshape((b, hkv, group, lq, lk))?
            .broadcast_add(&m.unsqueeze(1)?)?
            .reshape((b, hkv, group * lq, lk))?,
        None => logits,
    };
    let probs = softmax_last(&logits)?;
    let out = probs.matmul(v)?; // [B, Hkv, group·Lq, hd]
    out.reshape((b, hq, lq, hd))?
        .transpose(1, 2)?
        .reshape((b, lq, hq * hd))
}

/// Splits `x [B, L, H·hd]` into heads `[B, H, L, hd]`.
pub fn split_heads(x: &Tensor, heads: usize) -> Result<Tensor> {
    if fused::applies(x) && x.rank() == 3 && heads > 0 && x.dim(2)? % heads == 0 {
        return fused::split_heads(x, heads);
    }
    split_heads_composed(x, heads)
}

/// [`split_heads`] as a reshape, a transpose and a copy.
pub fn split_heads_composed(x: &Tensor, heads: usize) -> Result<Tensor> {
    let (b, l, w) = x.dims3()?;
    x.reshape((b, l, heads, w / heads))?
        .transpose(1, 2)?
        .contiguous()
}

/// The sinusoidal embedding of flow-matching times `τ [B]` into `[B, dim]`, openpi's
/// `posemb_sincos`: periods spaced geometrically from `min_period` to `max_period`,
/// `[sin ; cos]`.
pub fn posemb_sincos(
    tau: &[f32],
    dim: usize,
    min_period: f64,
    max_period: f64,
    device: &Device,
) -> Result<Tensor> {
    let half = dim / 2;
    let mut v = Vec::with_capacity(tau.len() * dim);
    for &t in tau {
        let mut sin = Vec::with_capacity(half);
        let mut cos = Vec::with_capacity(half);
        for i in 0..half {
            let fraction = if half > 1 {
                i as f64 / (half - 1) as f64
            } else {
                0.0
            };
            let period = min_period * (max_period / min_period).powf(fraction);
            let x = f64::from(t) * std::f64::consts::TAU / period;
            sin.push(x.sin() as f32);
            cos.push(x.cos() as f32);
        }
        v.extend(sin);
        v.extend(cos);
    }
    Tensor::from_vec(v, (tau.len(), dim), device)
}

/// A scalar f32 tensor's value.
pub fn scalar(t: &Tensor) -> Result<f32> {
    t.to_dtype(DType::F32)?.to_scalar::<f32>()
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;
    use candle_core::Var;

    fn close(a: &[f32], b: &[f32], tol: f32) {
        assert_eq!(a.len(), b.len());
        for (i, (x, y)) in a.iter().zip(b).enumerate() {
            assert!((x - y).abs() <= tol, "[{i}] {x} vs {y}");
        }
    }

    #[test]
    fn softmax_and_norms_match_hand_values() {
        let d = Device::Cpu;
        let x = Tensor::new(&[[1f32, 2.0, 3.0], [0.0, 0.0, 0.0]], &d).unwrap();
        let s = softmax_last(&x).unwrap().to_vec2::<f32>().unwrap();
        let e: Vec<f32> = [1f32, 2.0, 3.0].iter().map(|v| v.exp()).collect();
        let z: f32 = e.iter().sum();
        close(&s[0], &[e[0] / z, e[1] / z, e[2] / z], 1e-6);
        close(&s[1], &[1.0 / 3.0; 3], 1e-6);

        let w = Tensor::new(&[0.5f32, 0.0, -0.5], &d).unwrap();
        let r = gemma_rms_norm(&x, &w, 1e-6)
            .unwrap()
            .to_vec2::<f32>()
            .unwrap();
        let rms = ((1.0f32 + 4.0 + 9.0) / 3.0 + 1e-6).sqrt();
        close(&r[0], &[1.5 / rms, 2.0 / rms, 0.5 * 3.0 / rms], 1e-5);

        let b = Tensor::new(&[0.1f32, 0.2, 0.3], &d).unwrap();
        let g = Tensor::new(&[1f32, 2.0, 3.0], &d).unwrap();
        let ln = layer_norm(&x, &g, &b, 1e-5)
            .unwrap()
            .to_vec2::<f32>()
            .unwrap();
        let sd = (2.0f32 / 3.0 + 1e-5).sqrt();
        close(&ln[0], &[0.1 - 1.0 / sd, 0.2, 0.3 + 3.0 / sd], 1e-5);
        close(&ln[1], &[0.1, 0.2, 0.3], 1e-6);
    }

    #[test]
    fn every_op_passes_gradient() {
        // Gradients of softmax, norms, rope and attention w.r.t. their inputs are non-zero
        // and match central finite differences.
        let d = Device::Cpu;
        let mut rng = crate::Rng::new(3);
        let x = Var::from_vec(rng.normal_vec(2 * 3 * 4 * 8, 1.0), (2, 3, 4, 8), &d).unwrap();
        let w = Var::from_vec(rng.normal_vec(8, 0.3), 8, &d).unwrap();
        let (cos, sin) =
            rope_tables(&[vec![0, 1, 2, 3], vec![5, 6, 7, 8]], 8, 10_000.0, &d).unwrap();
        let f = |x: &Tensor, w: &Tensor| -> Tensor {
            let n = gemma_rms_norm(x, w, 1e-6).unwrap();
            let r = apply_rope(&n, &cos, &sin).unwrap();
            let k = r.narrow(1, 0, 1).unwrap();
            let o = attention(&r, &k, &k, None).unwrap();
            let wts = Tensor::arange(0f32, o.elem_count() as f32, &d)
                .unwrap()
                .reshape(o.shape())
                .unwrap();
            let l = layer_norm(
                &o,
                &Tensor::ones(24, DType::F32, &d).unwrap(),
                &Tensor::zeros(24, DType::F32, &d).unwrap(),
                1e-5,
            )
            .unwrap();
            (l * wts.sin().unwrap()).unwrap().sum_all().unwrap()
        };
        let loss = f(x.as_tensor(), w.as_tensor());
        let grads = loss.backward().unwrap();
        let gx = grads
            .get(x.as_tensor())
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let gw = grads.get(w.as_tensor()).unwrap().to_vec1::<f32>().unwrap();
        assert!(gx.iter().any(|v| v.abs() > 1e-4));
        assert!(gw.iter().all(|v| v.abs() > 1e-6));
        // Finite differences in f64 would be nicer; f32 with a coarse step is enough to
        // catch a missing or wrong backward.
        let xv = x
            .as_tensor()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        for &i in &[0usize, 17, 95, 150] {
            let h = 1e-2f32;
            let mut plus = xv.clone();
            plus[i] += h;
            let mut minus = xv.clone();
            minus[i] -= h;
            let tp = Tensor::from_vec(plus, (2, 3, 4, 8), &d).unwrap();
            let tm = Tensor::from_vec(minus, (2, 3, 4, 8), &d).unwrap();
            let fd = (scalar(&f(&tp, w.as_tensor())).unwrap()
                - scalar(&f(&tm, w.as_tensor())).unwrap())
                / (2.0 * h);
            assert!(
                (fd - gx[i]).abs() <= 0.05 * fd.abs().max(1.0),
                "x[{i}]: fd {fd} vs {}",
                gx[i]
            );
        }
    }

    #[test]
    fn grouped_attention_equals_repeated_kv() {
        let d = Device::Cpu;
        let mut rng = crate::Rng::new(4);
        let q = Tensor::from_vec(rng.normal_vec(4 * 3 * 8, 1.0), (1, 4, 3, 8), &d).unwrap();
        let k = Tensor::from_vec(rng.normal_vec(2 * 5 * 8, 1.0), (1, 2, 5, 8), &d).unwrap();
        let v = Tensor::from_vec(rng.normal_vec(2 * 5 * 8, 1.0), (1, 2, 5, 8), &d).unwrap();
        let allowed = vec![vec![vec![true, true, false, true, true]; 3]];
        let mask = additive_mask(&allowed, &d).unwrap();
        let grouped = attention(&q, &k, &v, Some(&mask)).unwrap();
        // Reference: each query head h uses kv head h / 2, computed head by head.
        let mut outs = Vec::new();
        for h in 0..4 {
            let qh = q.narrow(1, h, 1).unwrap();
            let kh = k.narrow(1, h / 2, 1).unwrap();
            let vh = v.narrow(1, h / 2, 1).unwrap();
            let logits = (qh.matmul(&kh.t().unwrap()).unwrap() / (8f64).sqrt()).unwrap();
            let logits = logits.broadcast_add(&mask).unwrap();
            let p = softmax_last(&logits).unwrap();
            outs.push(p.matmul(&vh).unwrap());
        }
        let reference = Tensor::cat(&outs, 1)
            .unwrap()
            .transpose(1, 2)
            .unwrap()
            .reshape((1, 3, 32))
            .unwrap();
        let a = grouped.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let b = reference.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        close(&a, &b, 1e-5);
    }
}
