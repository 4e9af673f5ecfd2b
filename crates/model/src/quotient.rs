//! The quantizer `Q_b`, the gated straight-through estimator and the quotient block
//! (DESIGN §6, paper §4.1).

use candle_core::{Tensor, D};

use crate::config::{QuotientConfig, Ste};
use crate::error::Result;
use crate::fused;
use crate::ops;
use crate::params::Params;

/// `Q_b(z) = s · clip(round(z / s), −q_max, q_max)` per token (the last axis), with
/// `q_max = 2^(b−1) − 1` and `s = ‖z‖_∞ / q_max`; a token with `‖z‖_∞ = 0` quantizes to 0.
///
/// The input is detached first: rounding has zero derivative almost everywhere, and the
/// scale `s` must not leak a gradient either, so `Q_b` is never on a gradient path — the
/// gradient reaches `H_att` only through the STE's `g·H_att` term. The result never tracks
/// operations (`track_op()` is false), which the tests check.
pub fn quantize(z: &Tensor, bits: u32) -> Result<Tensor> {
    let z = z.detach();
    let q_max = f64::from((1u32 << (bits - 1)) - 1);
    let amax = z.abs()?.max_keepdim(D::Minus1)?;
    let scale = (&amax / q_max)?;
    // Where the token is all zeros any positive divisor gives round(0) = 0.
    let divisor = amax
        .gt(0.0)?
        .where_cond(&scale, &Tensor::ones_like(&scale)?)?;
    let levels = z.broadcast_div(&divisor)?.round()?.clamp(-q_max, q_max)?;
    Ok(levels.broadcast_mul(&scale)?)
}

/// The gate `g`, a one-element tensor: `g_min + (1 − g_min)·σ(α)` for the gated STE
/// (differentiable in α), the constant 1 for the standard STE.
pub fn gate(params: &Params, config: &QuotientConfig) -> Result<Tensor> {
    match config.ste {
        Ste::Gated => gate_from_alpha(params.get("quovla.quotient.alpha")?, config),
        Ste::Standard => {
            let device = params.get("action_in_proj.weight")?.device().clone();
            Ok(Tensor::ones(1, candle_core::DType::F32, &device)?)
        }
    }
}

/// `g_min + (1 − g_min)·σ(α)`.
pub fn gate_from_alpha(alpha: &Tensor, config: &QuotientConfig) -> Result<Tensor> {
    Ok(((ops::sigmoid(alpha)? * (1.0 - config.g_min))? + config.g_min)?)
}

/// `Ĥ = sg(Q_b(H_att) − g·H_att) + g·H_att`, written as `Q_b(H_att) + (g·H_att − sg(g·H_att))`
/// so the forward value is exactly `Q_b(H_att)` (the bracket is `x − x = 0` in floating
/// point) while the gradient into `H_att` is `g ·` the upstream gradient and the gradient
/// into `g` is `⟨H_att, upstream⟩`. Returns `(Ĥ, Q_b(H_att))`.
pub fn gated_ste(h_att: &Tensor, g: &Tensor, bits: u32) -> Result<(Tensor, Tensor)> {
    let q = quantize(h_att, bits)?;
    if fused::applies(h_att) && fused::applies(g) && g.elem_count() == 1 {
        return Ok((fused::straight_through(h_att, g, &q)?, q));
    }
    gated_ste_composed(h_att, g, q)
}

/// [`gated_ste`] from candle's ops, given `q = Q_b(H_att)`: the definition, and the path on
/// other devices.
pub fn gated_ste_composed(h_att: &Tensor, g: &Tensor, q: Tensor) -> Result<(Tensor, Tensor)> {
    let gh = h_att.broadcast_mul(g)?;
    let h_hat = (&q + (&gh - gh.detach())?)?;
    Ok((h_hat, q))
}

/// What one pass through the quotient block measured.
#[derive(Debug, Clone, Copy, Default)]
pub struct QuotientStats {
    /// `‖Q_b(H_att) − H_att‖ / ‖H_att‖` over the real tokens, averaged over the layers.
    pub relative_error: f32,
}

/// The quotient block: `L_q` layers of `H_att = LN(H + MHA(H))`, `Ĥ = Q_b(H_att)` through the
/// STE, `H̃ = LN(Ĥ + MLP(Ĥ))`. `mask` is `[B, 1, 1, M]` additive over the keys (padding),
/// `valid` `[B, M, 1]` with 1 on real tokens (for the error metric).
pub fn quotient_block(
    params: &Params,
    config: &QuotientConfig,
    h: &Tensor,
    mask: &Tensor,
    valid: &Tensor,
    ln_eps: f64,
) -> Result<(Tensor, QuotientStats)> {
    let g = gate(params, config)?;
    let mut x = h.clone();
    let mut error_sum = 0f32;
    for l in 0..config.layers {
        let p = |n: &str| params.get(&format!("quovla.quotient.layers.{l}.{n}"));
        let lin = |x: &Tensor, n: &str| -> Result<Tensor> {
            Ok(ops::linear(
                x,
                p(&format!("{n}.weight"))?,
                Some(p(&format!("{n}.bias"))?),
            )?)
        };
        let q = ops::split_heads(&lin(&x, "attn.q_proj")?, config.heads)?;
        let k = ops::split_heads(&lin(&x, "attn.k_proj")?, config.heads)?;
        let v = ops::split_heads(&lin(&x, "attn.v_proj")?, config.heads)?;
        let a = ops::attention(&q, &k, &v, Some(mask))?;
        let a = lin(&a, "attn.out_proj")?;
        let h_att = ops::layer_norm(&(&x + a)?, p("ln_attn.weight")?, p("ln_attn.bias")?, ln_eps)?;
        let (h_hat, quantized) = gated_ste(&h_att, &g, config.bits)?;
        error_sum += relative_error(&h_att, &quantized, valid)?;
        let m = lin(&ops::gelu_tanh(&lin(&h_hat, "mlp.fc1")?)?, "mlp.fc2")?;
        x = ops::layer_norm(
            &(&h_hat + m)?,
            p("ln_mlp.weight")?,
            p("ln_mlp.bias")?,
            ln_eps,
        )?;
    }
    let stats = QuotientStats {
        relative_error: error_sum / config.layers.max(1) as f32,
    };
    Ok((x, stats))
}

/// `‖Q_b(H_att) − H_att‖ / ‖H_att‖` (Frobenius, over the rows where `valid` is 1).
pub fn relative_error(h_att: &Tensor, quantized: &Tensor, valid: &Tensor) -> Result<f32> {
    let h = h_att.detach().broadcast_mul(valid)?;
    let diff = (quantized.broadcast_mul(valid)? - &h)?;
    let num = ops::scalar(&diff.sqr()?.sum_all()?)?;
    let den = ops::scalar(&h.sqr()?.sum_all()?)?;
    Ok(if den > 0.0 { (num / den).sqrt() } else { 0.0 })
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;
    use candle_core::{Device, Var};

    #[test]
    fn quantizer_matches_the_formula() {
        let d = Device::Cpu;
        let z = Tensor::new(&[[0.5f32, -1.0, 0.26, 0.0], [0.0, 0.0, 0.0, 0.0]], &d).unwrap();
        // b = 2: q_max = 1, s = 1 per the first token: round(z) clipped to [-1, 1].
        let q = quantize(&z, 2).unwrap().to_vec2::<f32>().unwrap();
        // round-half-away-from-zero: 0.5 → 1.
        assert_eq!(q[0], vec![1.0, -1.0, 0.0, 0.0]);
        assert_eq!(q[1], vec![0.0; 4]);
        let q8 = quantize(&z, 8).unwrap().to_vec2::<f32>().unwrap();
        let s = 1.0f32 / 127.0;
        let want: Vec<f32> = [0.5f32, -1.0, 0.26, 0.0]
            .iter()
            .map(|v| (v / s).round() * s)
            .collect();
        for (a, b) in q8[0].iter().zip(&want) {
            assert!((a - b).abs() < 1e-7);
        }
        assert!(!quantize(&Var::new(&[1f32, 2.0], &d).unwrap(), 8)
            .unwrap()
            .track_op());
    }

    #[test]
    fn ste_forward_is_q_and_gradient_is_g_times_upstream() {
        let d = Device::Cpu;
        let mut rng = crate::Rng::new(5);
        let h = Var::from_vec(rng.normal_vec(2 * 3 * 16, 1.0), (2, 3, 16), &d).unwrap();
        let alpha = Var::new(&[0.7f32], &d).unwrap();
        let g_min = 0.2;
        let g =
            ((ops::sigmoid(alpha.as_tensor()).unwrap() * (1.0 - g_min)).unwrap() + g_min).unwrap();
        let upstream = Tensor::from_vec(rng.normal_vec(2 * 3 * 16, 1.0), (2, 3, 16), &d).unwrap();
        let (h_hat, q) = gated_ste(h.as_tensor(), &g, 4).unwrap();
        // Forward: exactly Q_b.
        let a = h_hat.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let b = quantize(h.as_tensor(), 4)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        assert_eq!(a, b);
        assert!(!q.track_op());
        let loss = (&h_hat * &upstream).unwrap().sum_all().unwrap();
        let grads = loss.backward().unwrap();
        let gv = ops::scalar(&g.reshape(()).unwrap()).unwrap();
        let gh = grads
            .get(h.as_tensor())
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let up = upstream.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        for (x, u) in gh.iter().zip(&up) {
            assert_eq!(*x, gv * u, "exactly g × upstream");
        }
        // dL/dα = ⟨H_att, upstream⟩ · (1 − g_min) σ'(α).
        let dot: f32 = h
            .as_tensor()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap()
            .iter()
            .zip(&up)
            .map(|(a, b)| a * b)
            .sum();
        let sig = 1.0 / (1.0 + (-0.7f32).exp());
        let want = dot * (1.0 - g_min as f32) * sig * (1.0 - sig);
        let got = grads
            .get(alpha.as_tensor())
            .unwrap()
            .to_vec1::<f32>()
            .unwrap()[0];
        assert!(
            (got - want).abs() <= 1e-4 * want.abs().max(1.0),
            "{got} vs {want}"
        );
    }

    #[test]
    fn fused_and_composed_ste_agree_on_value_and_gradients() {
        let d = Device::Cpu;
        let mut rng = crate::Rng::new(6);
        let h = Var::from_vec(rng.normal_vec(3 * 5 * 40, 1.0), (3, 5, 40), &d).unwrap();
        let g = Var::new(&[0.37f32], &d).unwrap();
        let upstream = Tensor::from_vec(rng.normal_vec(3 * 5 * 40, 1.0), (3, 5, 40), &d).unwrap();
        let run = |fused_path: bool| {
            let (h_hat, q) = if fused_path {
                gated_ste(h.as_tensor(), g.as_tensor(), 8).unwrap()
            } else {
                let q = quantize(h.as_tensor(), 8).unwrap();
                gated_ste_composed(h.as_tensor(), g.as_tensor(), q).unwrap()
            };
            let grads = (&h_hat * &upstream)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap();
            let flat = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            (
                flat(&h_hat),
                flat(&q),
                flat(grads.get(h.as_tensor()).unwrap()),
                flat(grads.get(g.as_tensor()).unwrap())[0],
            )
        };
        let (yf, qf, dhf, dgf) = run(true);
        let (yc, qc, dhc, dgc) = run(false);
        assert_eq!(yf, yc, "forward is Q_b exactly on both paths");
        assert_eq!(qf, qc);
        assert_eq!(dhf, dhc, "g × upstream exactly");
        assert!(
            (dgf - dgc).abs() <= 1e-5 * dgc.abs().max(1.0),
            "{dgf} vs {dgc}"
        );
    }
}
