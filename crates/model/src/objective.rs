//! The dual-branch objective (DESIGN §6): flow matching on the quantized branch, the
//! relative temporal-complexity hinge against the stop-gradient raw branch.
//!
//! These functions are what the trainer calls and what `quovla objective` calls, so anyone
//! can check the numbers against their own reading of the equations.

use candle_core::{Tensor, D};
use serde::Serialize;

use crate::config::ObjectiveConfig;
use crate::error::{ModelError, Result};
use crate::ops;

/// `N(v)`: per sample, each action dim standardized over the horizon,
/// `(v − mean_t) / (std_t + eps)` with the population std (`eps` 1e-6 in DESIGN §6). `v` is
/// `[B, T, D]` with only real dims. The std is `sqrt(var + 1e-12)` so a dim constant over
/// the horizon has a finite gradient (a difference below 1e-6 of the std itself).
pub fn standardize(v: &Tensor, eps: f64) -> Result<Tensor> {
    let mean = v.mean_keepdim(1)?;
    let centred = v.broadcast_sub(&mean)?;
    let std = (centred.sqr()?.mean_keepdim(1)? + 1e-12)?.sqrt()?;
    Ok(centred.broadcast_div(&(std + eps)?)?)
}

/// `C(v)` per sample, `[B]`: `λ1 · Σ_t ‖v_{t+1} − v_t‖² / ((T−1)·D) + λ2 · Σ_t ‖v_{t+2} −
/// 2v_{t+1} + v_t‖² / ((T−2)·D)`.
pub fn temporal_complexity(v: &Tensor, lambda1: f64, lambda2: f64) -> Result<Tensor> {
    let (_, t, d) = v.dims3()?;
    if t < 3 {
        return Err(ModelError::Input(format!(
            "C(v) needs a horizon of at least 3, got {t}"
        )));
    }
    let first = (v.narrow(1, 1, t - 1)? - v.narrow(1, 0, t - 1)?)?;
    let second = (first.narrow(1, 1, t - 2)? - first.narrow(1, 0, t - 2)?)?;
    let c1 = (first.sqr()?.sum((1, 2))? * (lambda1 / ((t - 1) * d) as f64))?;
    let c2 = (second.sqr()?.sum((1, 2))? * (lambda2 / ((t - 2) * d) as f64))?;
    Ok((c1 + c2)?)
}

/// The objective's value and its pieces for one batch.
#[derive(Debug, Clone)]
pub struct ObjectiveOutput {
    /// `L = L_q + λ_tc · L_tc` (a scalar tensor on the graph).
    pub loss: Tensor,
    /// The numbers, for logs and `quovla objective`.
    pub metrics: ObjectiveMetrics,
}

/// The objective's numbers for one batch.
#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct ObjectiveMetrics {
    /// `L`.
    pub loss: f32,
    /// `L_q`, the flow-matching loss of the quantized branch.
    pub l_q: f32,
    /// `L_tc`, the batch mean of the hinge (0 without a raw branch).
    pub l_tc: f32,
    /// `L_r`, the raw route's own flow-matching loss (`None` unless the raw route trains).
    pub l_r: Option<f32>,
    /// Batch mean of `C(N(v_q))`.
    pub c_q: f32,
    /// Batch mean of `C(N(v_r))` (`None` without a raw branch).
    pub c_r: Option<f32>,
    /// Fraction of samples with `C(N(v_q)) > C(N(v_r))`, where the hinge is active.
    pub hinge_active: f32,
}

/// Evaluates the objective. `v_q`, `u` `[B, T, D]` and `v_r` (if the raw branch runs) hold
/// real action dims only — the caller narrows away padding, so padded dims enter no term.
/// `v_r` must not track gradients (it is `sg[·]` by definition); passing one that does is an
/// error, so a caller cannot silently train through the reference.
pub fn objective(
    v_q: &Tensor,
    v_r: Option<&Tensor>,
    u: &Tensor,
    config: &ObjectiveConfig,
) -> Result<ObjectiveOutput> {
    if v_q.dims() != u.dims() {
        return Err(ModelError::Input(format!(
            "v_q {:?} and u {:?} differ in shape",
            v_q.dims(),
            u.dims()
        )));
    }
    let l_q = (v_q - u)?.sqr()?.mean_all()?;
    let cq = temporal_complexity(
        &standardize(v_q, config.std_eps)?,
        config.lambda1,
        config.lambda2,
    )?;
    let c_q = ops::scalar(&cq.mean_all()?)?;
    let mut metrics = ObjectiveMetrics {
        l_q: ops::scalar(&l_q)?,
        c_q,
        ..Default::default()
    };
    let loss = match v_r {
        Some(v_r) if config.dual_branch => {
            if v_r.track_op() {
                return Err(ModelError::Input(
                    "v_r must be detached (it is a stop-gradient reference)".into(),
                ));
            }
            if v_r.dims() != v_q.dims() {
                return Err(ModelError::Input(format!(
                    "v_r {:?} and v_q {:?} differ in shape",
                    v_r.dims(),
                    v_q.dims()
                )));
            }
            let cr = temporal_complexity(
                &standardize(v_r, config.std_eps)?,
                config.lambda1,
                config.lambda2,
            )?;
            // max(d, 0) as d·[d > 0] with a constant mask: where C(N(v_q)) ties C(N(v_r))
            // (a fresh model whose two branches agree) the gradient is 0, as PyTorch's and
            // JAX's relu give; candle's relu passes slope 1 at 0.
            let d = (&cq - &cr)?;
            let mask = d.gt(0.0)?.to_dtype(d.dtype())?;
            let hinge = (&d * &mask)?;
            let l_tc = hinge.mean_all()?;
            let active = mask.mean_all()?;
            metrics.c_r = Some(ops::scalar(&cr.mean_all()?)?);
            metrics.l_tc = ops::scalar(&l_tc)?;
            metrics.hinge_active = ops::scalar(&active)?;
            (l_q + (l_tc * config.lambda_tc)?)?
        }
        _ => l_q,
    };
    metrics.loss = ops::scalar(&loss)?;
    Ok(ObjectiveOutput { loss, metrics })
}

/// Keeps the first `real` entries of the last axis (the unpadded action dims).
pub fn real_dims(x: &Tensor, real: usize) -> Result<Tensor> {
    let d = x.dim(D::Minus1)?;
    if real == 0 || real > d {
        return Err(ModelError::Input(format!("{real} real dims of {d}")));
    }
    Ok(x.narrow(D::Minus1, 0, real)?)
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;
    use candle_core::{Device, Var};

    /// A plain f64 reading of DESIGN §6 for one sample `v[t][d]` (indexed loops on purpose:
    /// they transcribe the sums).
    #[allow(clippy::needless_range_loop)]
    fn c_of_n(v: &[Vec<f64>], l1: f64, l2: f64) -> f64 {
        let t = v.len();
        let d = v[0].len();
        let mut n = vec![vec![0.0; d]; t];
        for j in 0..d {
            let mean = v.iter().map(|r| r[j]).sum::<f64>() / t as f64;
            let var = v.iter().map(|r| (r[j] - mean).powi(2)).sum::<f64>() / t as f64;
            for i in 0..t {
                n[i][j] = (v[i][j] - mean) / (var.sqrt() + 1e-6);
            }
        }
        let mut s1 = 0.0;
        let mut s2 = 0.0;
        for i in 0..t - 1 {
            for j in 0..d {
                s1 += (n[i + 1][j] - n[i][j]).powi(2);
            }
        }
        for i in 0..t - 2 {
            for j in 0..d {
                s2 += (n[i + 2][j] - 2.0 * n[i + 1][j] + n[i][j]).powi(2);
            }
        }
        l1 * s1 / ((t - 1) * d) as f64 + l2 * s2 / ((t - 2) * d) as f64
    }

    #[test]
    fn pieces_match_a_plain_reading_of_the_equations() {
        let d = Device::Cpu;
        let (b, t, dim) = (3, 7, 2);
        let mut rng = crate::Rng::new(9);
        let vq = rng.normal_vec(b * t * dim, 1.0);
        let vr = rng.normal_vec(b * t * dim, 0.5);
        let u = rng.normal_vec(b * t * dim, 1.0);
        let tq = Tensor::from_vec(vq.clone(), (b, t, dim), &d).unwrap();
        let tr = Tensor::from_vec(vr.clone(), (b, t, dim), &d).unwrap();
        let tu = Tensor::from_vec(u.clone(), (b, t, dim), &d).unwrap();
        let cfg = ObjectiveConfig {
            dual_branch: true,
            lambda_tc: 0.3,
            lambda1: 1.0,
            lambda2: 0.5,
            std_eps: crate::config::DEFAULT_STD_EPS,
            ..Default::default()
        };
        let out = objective(&tq, Some(&tr), &tu, &cfg).unwrap();
        let rows = |v: &[f32], s: usize| -> Vec<Vec<f64>> {
            (0..t)
                .map(|i| {
                    (0..dim)
                        .map(|j| f64::from(v[s * t * dim + i * dim + j]))
                        .collect()
                })
                .collect()
        };
        let mut hinge = 0.0;
        let mut cq = 0.0;
        let mut cr = 0.0;
        let mut active = 0.0;
        for s in 0..b {
            let a = c_of_n(&rows(&vq, s), 1.0, 0.5);
            let r = c_of_n(&rows(&vr, s), 1.0, 0.5);
            cq += a / b as f64;
            cr += r / b as f64;
            hinge += (a - r).max(0.0) / b as f64;
            if a > r {
                active += 1.0 / b as f64;
            }
        }
        let lq = vq
            .iter()
            .zip(&u)
            .map(|(a, b)| f64::from(a - b).powi(2))
            .sum::<f64>()
            / (b * t * dim) as f64;
        let m = out.metrics;
        let close = |x: f32, y: f64| {
            assert!(
                (f64::from(x) - y).abs() < 1e-4 * y.abs().max(1.0),
                "{x} vs {y}"
            )
        };
        close(m.l_q, lq);
        close(m.c_q, cq);
        close(m.c_r.unwrap(), cr);
        close(m.l_tc, hinge);
        close(m.hinge_active, active);
        close(m.loss, lq + 0.3 * hinge);
    }

    #[test]
    fn a_tied_hinge_has_zero_gradient() {
        // v_r a detached copy of v_q: C(N(v_q)) = C(N(v_r)) exactly, so the hinge sits at its
        // kink and must contribute nothing (PyTorch's and JAX's relu give 0 there).
        let d = Device::Cpu;
        let mut rng = crate::Rng::new(4);
        let vq = Var::from_vec(rng.normal_vec(2 * 6 * 3, 1.0), (2, 6, 3), &d).unwrap();
        let vr = vq.as_tensor().detach().copy().unwrap();
        let u = Tensor::from_vec(rng.normal_vec(2 * 6 * 3, 1.0), (2, 6, 3), &d).unwrap();
        let with = ObjectiveConfig {
            dual_branch: true,
            lambda_tc: 0.3,
            ..Default::default()
        };
        let without = ObjectiveConfig {
            dual_branch: false,
            ..with.clone()
        };
        let out = objective(vq.as_tensor(), Some(&vr), &u, &with).unwrap();
        assert_eq!(out.metrics.hinge_active, 0.0);
        let g_with = out.loss.backward().unwrap();
        let plain = objective(vq.as_tensor(), None, &u, &without).unwrap();
        let g_without = plain.loss.backward().unwrap();
        let a = g_with.get(vq.as_tensor()).unwrap().flatten_all().unwrap();
        let b = g_without
            .get(vq.as_tensor())
            .unwrap()
            .flatten_all()
            .unwrap();
        assert_eq!(a.to_vec1::<f32>().unwrap(), b.to_vec1::<f32>().unwrap());
    }

    #[test]
    fn the_reference_must_be_detached_and_gets_no_gradient() {
        let d = Device::Cpu;
        let mut rng = crate::Rng::new(2);
        let vq = Var::from_vec(rng.normal_vec(2 * 5 * 3, 1.0), (2, 5, 3), &d).unwrap();
        let vr = Var::from_vec(rng.normal_vec(2 * 5 * 3, 3.0), (2, 5, 3), &d).unwrap();
        let u = Tensor::zeros((2, 5, 3), candle_core::DType::F32, &d).unwrap();
        let cfg = ObjectiveConfig::default();
        assert!(objective(vq.as_tensor(), Some(vr.as_tensor()), &u, &cfg).is_err());
        let out = objective(vq.as_tensor(), Some(&vr.as_tensor().detach()), &u, &cfg).unwrap();
        let grads = out.loss.backward().unwrap();
        assert!(grads.get(vr.as_tensor()).is_none());
        assert!(grads.get(vq.as_tensor()).is_some());
        // Without the dual branch the loss is L_q alone.
        let plain = objective(
            vq.as_tensor(),
            Some(&vr.as_tensor().detach()),
            &u,
            &ObjectiveConfig {
                dual_branch: false,
                ..cfg
            },
        )
        .unwrap();
        assert_eq!(plain.metrics.loss, plain.metrics.l_q);
        assert_eq!(plain.metrics.c_r, None);
    }
}

/// Options of [`evaluate_pieces`] (`quovla objective`'s flags).
#[derive(Debug, Clone, Copy)]
pub struct PiecesOptions {
    /// Quantizer bits.
    pub bits: u32,
    /// α of the gate.
    pub alpha: f64,
    /// `g_min`.
    pub g_min: f64,
    /// λ1.
    pub lambda1: f64,
    /// λ2.
    pub lambda2: f64,
    /// The ε of `N(v)`.
    pub std_eps: f64,
}

impl Default for PiecesOptions {
    fn default() -> Self {
        PiecesOptions {
            bits: 8,
            alpha: 0.0,
            g_min: 0.1,
            lambda1: 1.0,
            lambda2: 1.0,
            std_eps: crate::config::DEFAULT_STD_EPS,
        }
    }
}

/// The objective's pieces on given tensors, as `quovla objective` prints them.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct Pieces {
    /// `g = g_min + (1 − g_min)·σ(α)`.
    pub gate: f32,
    /// `L_q` of `v_q` against `u`.
    pub l_q: f32,
    /// Batch mean of `C(N(v_q))`.
    pub c_q: f32,
    /// Batch mean of `C(N(v_r))`.
    pub c_r: f32,
    /// Batch mean of `[C(N(v_q)) − C(N(v_r))]_+`.
    pub l_tc: f32,
}

/// Evaluates the objective's pieces on `h_att [B,M,d]`, `grad_out [B,M,d]`, `v_q`, `v_r`,
/// `u [B,T,D]` with exactly the functions training uses: returns the numbers, `Ĥ =
/// Q_b(h_att)` through the gated STE, and the gradient reaching `h_att` when `grad_out`
/// flows into `Ĥ`.
pub fn evaluate_pieces(
    tensors: &std::collections::HashMap<String, Tensor>,
    options: &PiecesOptions,
) -> Result<(Pieces, Tensor, Tensor)> {
    let get = |name: &str| -> Result<Tensor> {
        let t = tensors
            .get(name)
            .ok_or_else(|| ModelError::Input(format!("tensor `{name}` is missing")))?;
        Ok(t.to_dtype(candle_core::DType::F32)?)
    };
    let h_att = candle_core::Var::from_tensor(&get("h_att")?)?;
    let grad_out = get("grad_out")?;
    if h_att.dims() != grad_out.dims() || h_att.rank() != 3 {
        return Err(ModelError::Input(format!(
            "h_att {:?} and grad_out {:?} must be the same [B, M, d]",
            h_att.dims(),
            grad_out.dims()
        )));
    }
    let (v_q, v_r, u) = (get("v_q")?, get("v_r")?, get("u")?);
    for (n, t) in [("v_q", &v_q), ("v_r", &v_r), ("u", &u)] {
        if t.rank() != 3 || t.dims() != u.dims() {
            return Err(ModelError::Input(format!(
                "`{n}` is {:?}; v_q, v_r and u must be the same [B, T, D]",
                t.dims()
            )));
        }
    }
    if !(2..=16).contains(&options.bits) {
        return Err(ModelError::Input(format!(
            "bits {} outside 2..=16",
            options.bits
        )));
    }
    let config = crate::config::QuotientConfig {
        enabled: true,
        route: crate::config::QuotientRoute::PerLayer,
        layers: 1,
        heads: 1,
        mlp: 1,
        bits: options.bits,
        ste: crate::config::Ste::Gated,
        g_min: options.g_min,
        alpha_init: options.alpha,
    };
    let alpha = Tensor::from_vec(vec![options.alpha as f32], 1, h_att.device())?;
    let g = crate::quotient::gate_from_alpha(&alpha, &config)?;
    let (h_hat, _) = crate::quotient::gated_ste(h_att.as_tensor(), &g, options.bits)?;
    let grads = (&h_hat * &grad_out)?.sum_all()?.backward()?;
    let grad_h_att = grads
        .get(h_att.as_tensor())
        .cloned()
        .ok_or_else(|| ModelError::Input("no gradient reached h_att".into()))?;
    let cfg = ObjectiveConfig {
        dual_branch: true,
        lambda_tc: 1.0,
        lambda1: options.lambda1,
        lambda2: options.lambda2,
        std_eps: options.std_eps,
        ..Default::default()
    };
    let out = objective(&v_q, Some(&v_r), &u, &cfg)?;
    let pieces = Pieces {
        gate: ops::scalar(&g.reshape(())?)?,
        l_q: out.metrics.l_q,
        c_q: out.metrics.c_q,
        c_r: out.metrics.c_r.unwrap_or(f32::NAN),
        l_tc: out.metrics.l_tc,
    };
    Ok((pieces, h_hat.detach(), grad_h_att))
}
