//! AdamW over named candle [`Var`]s, with a state that can be saved and loaded so a resumed
//! run continues bit for bit (candle-nn's `AdamW` keeps its moments private).
//!
//! One update, for every parameter `p` with gradient `g` (optax's `adamw` after
//! `clip_by_global_norm`, openpi's optimizer):
//!
//! ```text
//! n = ‖(g_1, …, g_k)‖₂ over all parameters;  g ← g · clip / n  when n > clip
//! t ← t + 1
//! m ← β1·m + (1 − β1)·g          v ← β2·v + (1 − β2)·g²
//! m̂ = m / (1 − β1^t)             v̂ = v / (1 − β2^t)
//! p ← p − lr·(m̂ / (√v̂ + ε) + wd·p)      (wd = 0 where decays(name) is false)
//! ```
//!
//! Moments are float32 whatever the parameter's dtype; the update is computed in float32 and
//! cast back to the parameter's dtype.

use std::collections::HashMap;
use std::path::Path;

use candle_core::backprop::GradStore;
use candle_core::{DType, Tensor, Var};

use crate::config::OptimizerConfig;
use crate::error::{CandleExt, Error, Result};

/// The quotient gate's logit, the parameter `alpha_lr_scale` applies to.
pub const ALPHA: &str = "quovla.quotient.alpha";

/// Name of the step-count tensor in the state file (`int64`, shape `[1]`).
pub const STEP_TENSOR: &str = "step";

/// Hyperparameters of [`AdamW`] (the learning rate is given per step).
#[derive(Debug, Clone, PartialEq)]
pub struct AdamWOptions {
    /// β1.
    pub beta1: f64,
    /// β2.
    pub beta2: f64,
    /// ε.
    pub eps: f64,
    /// Decoupled weight decay, applied to the parameters [`decays`] accepts.
    pub weight_decay: f64,
    /// Global gradient-norm limit (`None`: no clipping).
    pub clip_norm: Option<f64>,
    /// A parameter without a gradient is skipped (left as it is, moments too) instead of
    /// being an error.
    pub allow_missing_grads: bool,
    /// Per-parameter learning-rate multipliers, by exact name (the quotient gate's α).
    pub lr_scales: Vec<(String, f64)>,
}

impl Default for AdamWOptions {
    fn default() -> Self {
        AdamWOptions::from_config(&OptimizerConfig::default())
    }
}

impl AdamWOptions {
    /// The options of `[optimizer]`.
    pub fn from_config(c: &OptimizerConfig) -> AdamWOptions {
        AdamWOptions {
            beta1: c.beta1,
            beta2: c.beta2,
            eps: c.eps,
            weight_decay: c.weight_decay,
            clip_norm: Some(c.clip_norm),
            allow_missing_grads: false,
            lr_scales: if c.alpha_lr_scale == 1.0 {
                Vec::new()
            } else {
                vec![(ALPHA.to_string(), c.alpha_lr_scale)]
            },
        }
    }
}

/// What one [`AdamW::step`] did.
#[derive(Debug, Clone, PartialEq)]
pub struct StepStats {
    /// The global gradient norm before clipping.
    pub grad_norm: f64,
    /// Whether the gradients were scaled down.
    pub clipped: bool,
    /// Parameters without a gradient, skipped (only with `allow_missing_grads`).
    pub skipped: Vec<String>,
}

/// Whether weight decay applies to a parameter, by its dotted name. No decay for exactly:
///
/// - biases: the last segment is `bias` or ends in `_bias`;
/// - norm gains: the last segment is `weight`, `scale` or `gain` and the one before it is a
///   norm (contains `norm` — `layernorm`, `input_layernorm`, `norm1`, `final_norm`, … — or is
///   `ln`, `ln_<x>` or `ln<digits>`);
/// - gains and gates: the last segment is `gain`, `scale` or `gate`, or contains `alpha` (the
///   quotient gate logit α).
///
/// Everything else decays — matrices, embeddings, `gate_proj` (a Gemma MLP matrix; only a
/// segment that *is* `gate` counts as a gate) and the adaRMS modulation matrices
/// `…layernorm.dense.weight` (a dense layer inside a norm, ≈ 116 M parameters at pi05).
/// openpi (JAX and PyTorch) and LeRobot's PI05 decay every parameter (DESIGN §15).
pub fn decays(name: &str) -> bool {
    let lower = name.to_ascii_lowercase();
    let segments: Vec<&str> = lower.split('.').collect();
    let last = segments.last().copied().unwrap_or("");
    if last == "bias" || last.ends_with("_bias") {
        return false;
    }
    let is_norm = |s: &str| {
        s.contains("norm")
            || s == "ln"
            || s.starts_with("ln_")
            || (s.len() > 2 && s.starts_with("ln") && s[2..].bytes().all(|b| b.is_ascii_digit()))
    };
    let parent = segments.len().checked_sub(2).map(|i| segments[i]);
    if matches!(last, "weight" | "scale" | "gain") && parent.is_some_and(is_norm) {
        return false;
    }
    if matches!(last, "gain" | "scale" | "gate") || last.contains("alpha") {
        return false;
    }
    true
}

/// AdamW state: the first and second moments of each parameter, by name, and the number of
/// updates applied.
#[derive(Debug, Clone)]
pub struct AdamW {
    options: AdamWOptions,
    names: Vec<String>,
    m: Vec<Tensor>,
    v: Vec<Tensor>,
    step: u64,
    /// Parameters left as they are (`freeze` in the train config; not part of the saved
    /// state: the config sets it on every start). Their moments are not kept (an empty
    /// tensor stands in) and not saved: a frozen VLM's would be twice its weights.
    frozen: std::collections::BTreeSet<String>,
}

/// The stand-in for the moments of a frozen (or, in a loaded state, unsaved) parameter.
fn no_moments(device: &candle_core::Device) -> Result<Tensor> {
    Tensor::zeros(0, DType::F32, device).ctx(|| "an empty moment".into())
}

/// One AdamW update's scalars.
struct Coefficients {
    clip: Option<f64>,
    beta1: f64,
    beta2: f64,
    bc1: f64,
    bc2: f64,
    eps: f64,
    lr: f64,
    weight_decay: f64,
}

/// The update of one f32 CPU parameter in a single pass over `(p, g, m, v)` instead of a
/// dozen tensor ops that each allocate and sweep the whole parameter. It performs the very
/// f32 operations of the tensor path in the same order (candle's `affine(a, b)` is
/// `x·a + b` with `a`, `b` cast to f32), so both give the same bits. Returns the new moments.
fn update_in_one_pass(
    p: &Var,
    g: &Tensor,
    m: &Tensor,
    v: &Tensor,
    c: &Coefficients,
) -> candle_core::Result<(Tensor, Tensor)> {
    let shape = p.shape().clone();
    let device = p.device().clone();
    let read = |t: &Tensor| t.flatten_all()?.to_dtype(DType::F32)?.to_vec1::<f32>();
    let (mut pv, gv, mut mv, mut vv) = (read(p.as_tensor())?, read(g)?, read(m)?, read(v)?);
    if gv.len() != pv.len() || mv.len() != pv.len() || vv.len() != pv.len() {
        candle_core::bail!("parameter, gradient and moments differ in size");
    }
    let f = |x: f64| x as f32;
    let (b1, one_b1, b2, one_b2) = (f(c.beta1), f(1.0 - c.beta1), f(c.beta2), f(1.0 - c.beta2));
    let (inv_bc1, inv_bc2, eps) = (f(1.0 / c.bc1), f(1.0 / c.bc2), f(c.eps));
    let (keep, lr) = (f(1.0 - c.lr * c.weight_decay), f(c.lr));
    let clip = c.clip.map(f);
    // candle's affine, element by element (`+ 0.0` included: it turns −0 into +0).
    let affine = |x: f32, a: f32, b: f32| x * a + b;
    for j in 0..pv.len() {
        let g = match clip {
            Some(s) => affine(gv[j], s, 0.0),
            None => gv[j],
        };
        let m = affine(mv[j], b1, 0.0) + affine(g, one_b1, 0.0);
        let v = affine(vv[j], b2, 0.0) + affine(g * g, one_b2, 0.0);
        let m_hat = affine(m, inv_bc1, 0.0);
        let denom = affine(affine(v, inv_bc2, 0.0).sqrt(), 1.0, eps);
        let update = m_hat / denom;
        pv[j] = affine(pv[j], keep, 0.0) - affine(update, lr, 0.0);
        mv[j] = m;
        vv[j] = v;
    }
    p.set(&Tensor::from_vec(pv, shape.clone(), &device)?)?;
    Ok((
        Tensor::from_vec(mv, shape.clone(), &device)?,
        Tensor::from_vec(vv, shape, &device)?,
    ))
}

/// Parameter names must be sorted and unique, so the state file and the update order are
/// the same whatever order a model builds its parameters in.
fn check_names(params: &[(String, Var)]) -> Result<()> {
    for w in params.windows(2) {
        if w[0].0 >= w[1].0 {
            return Err(Error::param(
                &w[1].0,
                format!(
                    "parameters must be sorted by name and unique; it follows {:?}",
                    w[0].0
                ),
            ));
        }
    }
    Ok(())
}

impl AdamW {
    /// Zero moments for `params` (sorted by name, unique).
    pub fn new(params: &[(String, Var)], options: AdamWOptions) -> Result<AdamW> {
        Self::with_frozen(params, options, &[])
    }

    /// [`AdamW::new`] with `frozen` left alone from the start: no moments are allocated for
    /// them. Unknown names are an error.
    pub fn with_frozen(
        params: &[(String, Var)],
        options: AdamWOptions,
        frozen: &[String],
    ) -> Result<AdamW> {
        check_names(params)?;
        let names: Vec<String> = params.iter().map(|(n, _)| n.clone()).collect();
        let frozen: std::collections::BTreeSet<String> = frozen.iter().cloned().collect();
        if let Some(unknown) = frozen.iter().find(|n| names.binary_search(n).is_err()) {
            return Err(Error::param(unknown, "no such parameter to freeze"));
        }
        let mut m = Vec::with_capacity(params.len());
        let mut v = Vec::with_capacity(params.len());
        for (name, p) in params {
            let z = if frozen.contains(name) {
                no_moments(p.device())?
            } else {
                Tensor::zeros(p.shape(), DType::F32, p.device())
                    .ctx(|| format!("zero moments of {name}"))?
            };
            m.push(z.clone());
            v.push(z);
        }
        Ok(AdamW {
            options,
            names,
            m,
            v,
            step: 0,
            frozen,
        })
    }

    /// Leaves these parameters untouched from now on (their moments are dropped); their
    /// gradients do not count towards the clipped global norm. Unknown names are an error.
    pub fn freeze(&mut self, names: impl IntoIterator<Item = String>) -> Result<()> {
        for name in names {
            let Ok(i) = self.names.binary_search(&name) else {
                return Err(Error::param(&name, "no such parameter to freeze"));
            };
            let empty = no_moments(self.m[i].device())?;
            self.m[i] = empty.clone();
            self.v[i] = empty;
            self.frozen.insert(name);
        }
        Ok(())
    }

    /// Updates applied so far.
    pub fn step_count(&self) -> u64 {
        self.step
    }

    /// The hyperparameters.
    pub fn options(&self) -> &AdamWOptions {
        &self.options
    }

    /// Parameter names, sorted.
    pub fn names(&self) -> &[String] {
        &self.names
    }

    fn check_params(&self, params: &[(String, Var)]) -> Result<()> {
        if params.len() != self.names.len() {
            return Err(Error::Options(format!(
                "the optimizer holds {} parameters, {} were given",
                self.names.len(),
                params.len()
            )));
        }
        for ((name, p), (own, m)) in params.iter().zip(self.names.iter().zip(&self.m)) {
            if name != own {
                return Err(Error::param(
                    name,
                    format!("expected parameter {own:?} at this place (names must match the optimizer's, sorted)"),
                ));
            }
            if self.frozen.contains(own) {
                continue;
            }
            if m.elem_count() == 0 && p.elem_count() > 0 {
                return Err(Error::param(
                    name,
                    "no optimizer state: it was frozen when the state was saved",
                ));
            }
            if p.dims() != m.dims() {
                return Err(Error::param(
                    name,
                    format!(
                        "shape {:?}, the optimizer state has {:?}",
                        p.dims(),
                        m.dims()
                    ),
                ));
            }
        }
        Ok(())
    }

    /// One update with learning rate `lr`; returns the pre-clip gradient norm. A parameter
    /// without a gradient in `grads` is an error naming it (a cut graph), unless
    /// `allow_missing_grads`.
    pub fn step(
        &mut self,
        params: &[(String, Var)],
        grads: &GradStore,
        lr: f64,
    ) -> Result<StepStats> {
        self.step_with(params, grads, lr, true)
    }

    /// [`AdamW::step`]; `one_pass = false` forces the tensor-op path every device has (the
    /// tests hold the two to the same bits).
    fn step_with(
        &mut self,
        params: &[(String, Var)],
        grads: &GradStore,
        lr: f64,
        one_pass: bool,
    ) -> Result<StepStats> {
        self.check_params(params)?;
        let mut gs: Vec<Option<Tensor>> = Vec::with_capacity(params.len());
        let mut skipped = Vec::new();
        let mut sum_sq = 0f64;
        for (name, p) in params {
            if self.frozen.contains(name) {
                gs.push(None);
                continue;
            }
            match grads.get(p.as_tensor()) {
                Some(g) => {
                    if g.dims() != p.dims() {
                        return Err(Error::param(
                            name,
                            format!("gradient of shape {:?} for shape {:?}", g.dims(), p.dims()),
                        ));
                    }
                    let g = g
                        .to_dtype(DType::F32)
                        .ctx(|| format!("gradient of {name}"))?;
                    let s = g
                        .sqr()
                        .and_then(|s| s.sum_all())
                        .and_then(|s| s.to_scalar::<f32>())
                        .ctx(|| format!("norm of the gradient of {name}"))?;
                    sum_sq += f64::from(s);
                    gs.push(Some(g));
                }
                None if self.options.allow_missing_grads => {
                    skipped.push(name.clone());
                    gs.push(None);
                }
                None => {
                    return Err(Error::param(
                        name,
                        "no gradient: the loss does not depend on it (a cut graph?)",
                    ))
                }
            }
        }
        let grad_norm = sum_sq.sqrt();
        if !grad_norm.is_finite() {
            return Err(Error::Options(format!(
                "the gradient norm is {grad_norm}: a NaN or infinite gradient"
            )));
        }
        let scale = match self.options.clip_norm {
            Some(c) if grad_norm > c => Some(c / grad_norm),
            _ => None,
        };
        self.step += 1;
        let t = self.step as i32;
        let o = &self.options;
        let bc1 = 1.0 - o.beta1.powi(t);
        let bc2 = 1.0 - o.beta2.powi(t);
        for (i, ((name, p), g)) in params.iter().zip(gs).enumerate() {
            let Some(mut g) = g else { continue };
            let ctx = || format!("AdamW update of {name}");
            let wd = if decays(name) { o.weight_decay } else { 0.0 };
            let lr = o
                .lr_scales
                .iter()
                .find(|(n, _)| n == name)
                .map_or(lr, |(_, s)| lr * s);
            if one_pass && p.device().is_cpu() && p.dtype() == DType::F32 {
                let c = Coefficients {
                    clip: scale,
                    beta1: o.beta1,
                    beta2: o.beta2,
                    bc1,
                    bc2,
                    eps: o.eps,
                    lr,
                    weight_decay: wd,
                };
                let (m, v) = update_in_one_pass(p, &g, &self.m[i], &self.v[i], &c).ctx(ctx)?;
                self.m[i] = m;
                self.v[i] = v;
                continue;
            }
            if let Some(s) = scale {
                g = g.affine(s, 0.0).ctx(ctx)?;
            }
            let m = (self.m[i].affine(o.beta1, 0.0).ctx(ctx)?
                + g.affine(1.0 - o.beta1, 0.0).ctx(ctx)?)
            .ctx(ctx)?;
            let v = (self.v[i].affine(o.beta2, 0.0).ctx(ctx)?
                + g.sqr().ctx(ctx)?.affine(1.0 - o.beta2, 0.0).ctx(ctx)?)
            .ctx(ctx)?;
            let m_hat = m.affine(1.0 / bc1, 0.0).ctx(ctx)?;
            let denom = v
                .affine(1.0 / bc2, 0.0)
                .and_then(|x| x.sqrt())
                .and_then(|x| x.affine(1.0, o.eps))
                .ctx(ctx)?;
            let update = (m_hat / denom).ctx(ctx)?;
            let p32 = p.as_tensor().to_dtype(DType::F32).ctx(ctx)?;
            let new = (p32.affine(1.0 - lr * wd, 0.0).ctx(ctx)?
                - update.affine(lr, 0.0).ctx(ctx)?)
            .ctx(ctx)?
            .to_dtype(p.dtype())
            .ctx(ctx)?;
            p.set(&new).ctx(ctx)?;
            self.m[i] = m;
            self.v[i] = v;
        }
        Ok(StepStats {
            grad_norm,
            clipped: scale.is_some(),
            skipped,
        })
    }

    /// Writes the state to a safetensors file: `m.<name>`, `v.<name>` (float32) and
    /// [`STEP_TENSOR`].
    pub fn save(&self, path: &Path) -> Result<()> {
        let mut map: HashMap<String, Tensor> = HashMap::with_capacity(2 * self.names.len() + 1);
        for ((name, m), v) in self.names.iter().zip(&self.m).zip(&self.v) {
            if self.frozen.contains(name) {
                continue;
            }
            map.insert(format!("m.{name}"), m.clone());
            map.insert(format!("v.{name}"), v.clone());
        }
        let step = i64::try_from(self.step).unwrap_or(i64::MAX);
        let device = self.m.first().map(|t| t.device().clone());
        let step = Tensor::new(&[step], &device.unwrap_or(candle_core::Device::Cpu))
            .ctx(|| "step tensor".into())?;
        map.insert(STEP_TENSOR.into(), step);
        candle_core::safetensors::save(&map, path).map_err(|e| Error::format(path, e.to_string()))
    }

    /// Reads a state written by [`AdamW::save`] for `params` (sorted by name): a parameter's
    /// moments have its shape, or are both absent (it was frozen; stepping it without
    /// freezing it again is an error), and the file holds nothing else; errors name the file
    /// and the tensor.
    pub fn load(path: &Path, params: &[(String, Var)], options: AdamWOptions) -> Result<AdamW> {
        check_names(params)?;
        if !path.is_file() {
            return Err(Error::Missing {
                path: path.to_path_buf(),
            });
        }
        let device = params
            .first()
            .map(|(_, p)| p.device().clone())
            .unwrap_or(candle_core::Device::Cpu);
        let mut map = candle_core::safetensors::load(path, &device)
            .map_err(|e| Error::format(path, e.to_string()))?;
        let step_t = map
            .remove(STEP_TENSOR)
            .ok_or_else(|| Error::format(path, format!("no {STEP_TENSOR:?} tensor")))?;
        let step = step_t
            .to_dtype(DType::I64)
            .and_then(|t| t.flatten_all())
            .and_then(|t| t.to_vec1::<i64>())
            .map_err(|e| Error::format(path, format!("tensor {STEP_TENSOR:?}: {e}")))?;
        let step = match step.as_slice() {
            [s] if *s >= 0 => *s as u64,
            _ => {
                return Err(Error::format(
                    path,
                    format!("tensor {STEP_TENSOR:?} must hold one non-negative integer"),
                ))
            }
        };
        let mut m = Vec::with_capacity(params.len());
        let mut v = Vec::with_capacity(params.len());
        for (name, p) in params {
            let (mk, vk) = (format!("m.{name}"), format!("v.{name}"));
            if !map.contains_key(&mk) && !map.contains_key(&vk) {
                m.push(no_moments(&device)?);
                v.push(no_moments(&device)?);
                continue;
            }
            for (prefix, out) in [("m", &mut m), ("v", &mut v)] {
                let key = format!("{prefix}.{name}");
                let t = map.remove(&key).ok_or_else(|| {
                    Error::format(path, format!("no tensor {key:?} for parameter {name:?}"))
                })?;
                if t.dims() != p.dims() || t.dtype() != DType::F32 {
                    return Err(Error::format(
                        path,
                        format!(
                            "tensor {key:?} is {:?} {:?}, parameter {name:?} needs float32 {:?}",
                            t.dtype(),
                            t.dims(),
                            p.dims()
                        ),
                    ));
                }
                out.push(t);
            }
        }
        if let Some(extra) = map.keys().min() {
            return Err(Error::format(
                path,
                format!("tensor {extra:?} belongs to no parameter of the model"),
            ));
        }
        Ok(AdamW {
            options,
            names: params.iter().map(|(n, _)| n.clone()).collect(),
            m,
            v,
            step,
            frozen: Default::default(),
        })
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;
    use candle_core::Device;

    #[test]
    fn decay_rule() {
        for name in [
            "vlm.layers.0.attn.q_proj.weight",
            "expert.layers.3.mlp.gate_proj.weight",
            "embed_tokens.weight",
            "action_in_proj.weight",
            "lnx.weight",
            "paligemma_with_expert.gemma_expert.model.layers.0.input_layernorm.dense.weight",
            "paligemma_with_expert.gemma_expert.model.norm.dense.weight",
        ] {
            assert!(decays(name), "{name}");
        }
        for name in [
            "action_in_proj.bias",
            "siglip.layers.0.layernorm1.weight",
            "gemma.layers.2.input_layernorm.weight",
            "gemma.final_norm.weight",
            "quotient.blocks.0.ln1.weight",
            "quotient.blocks.0.ln_2.weight",
            "quotient.alpha",
            "quotient.gate",
            "expert.time_mlp.gain",
            "head.out_bias",
            "paligemma_with_expert.gemma_expert.model.layers.0.input_layernorm.dense.bias",
            "paligemma_with_expert.paligemma.model.language_model.norm.weight",
            "paligemma_with_expert.paligemma.model.vision_tower.vision_model.post_layernorm.weight",
            "quovla.quotient.layers.0.ln_attn.weight",
            "quovla.quotient.alpha",
        ] {
            assert!(!decays(name), "{name}");
        }
    }

    /// `loss = Σ_i ½ c_i (p_i − t_i)²` over two parameters: `w` (decays) and `norm.scale`
    /// (does not); its gradient is `c (p − t)`.
    struct Quadratic {
        c: [Vec<f64>; 2],
        t: [Vec<f64>; 2],
    }

    impl Quadratic {
        fn new() -> Quadratic {
            Quadratic {
                c: [vec![1.0, 2.0, 0.5], vec![3.0, 0.25]],
                t: [vec![0.5, -1.0, 2.0], vec![-0.3, 1.5]],
            }
        }

        fn params(&self, init: &[Vec<f64>; 2]) -> Vec<(String, Var)> {
            let dev = Device::Cpu;
            let mk = |v: &Vec<f64>| {
                let f: Vec<f32> = v.iter().map(|&x| x as f32).collect();
                Var::from_tensor(&Tensor::new(f.as_slice(), &dev).unwrap()).unwrap()
            };
            vec![
                ("norm.scale".to_string(), mk(&init[1])),
                ("w".to_string(), mk(&init[0])),
            ]
        }

        fn grads(&self, params: &[(String, Var)]) -> GradStore {
            let dev = Device::Cpu;
            let mut loss = Tensor::zeros((), DType::F32, &dev).unwrap();
            for (k, (_, p)) in [1usize, 0].iter().zip(params) {
                let c: Vec<f32> = self.c[*k].iter().map(|&x| x as f32).collect();
                let t: Vec<f32> = self.t[*k].iter().map(|&x| x as f32).collect();
                let d = (p.as_tensor() - Tensor::new(t.as_slice(), &dev).unwrap()).unwrap();
                let term = (d.sqr().unwrap() * Tensor::new(c.as_slice(), &dev).unwrap())
                    .unwrap()
                    .affine(0.5, 0.0)
                    .unwrap()
                    .sum_all()
                    .unwrap();
                loss = (loss + term).unwrap();
            }
            loss.backward().unwrap()
        }
    }

    fn values(params: &[(String, Var)]) -> Vec<Vec<f32>> {
        params
            .iter()
            .map(|(_, p)| p.as_tensor().to_vec1::<f32>().unwrap())
            .collect()
    }

    /// The same updates in f64, by hand.
    fn reference(
        q: &Quadratic,
        init: &[Vec<f64>; 2],
        o: &AdamWOptions,
        lrs: &[f64],
    ) -> Vec<Vec<f64>> {
        let mut p = init.clone();
        let mut m = [vec![0.0; 3], vec![0.0; 2]];
        let mut v = m.clone();
        for (step, &lr) in lrs.iter().enumerate() {
            let t = step as i32 + 1;
            let mut g: Vec<Vec<f64>> = (0..2)
                .map(|k| {
                    (0..p[k].len())
                        .map(|i| q.c[k][i] * (p[k][i] - q.t[k][i]))
                        .collect()
                })
                .collect();
            let norm = g.iter().flatten().map(|x| x * x).sum::<f64>().sqrt();
            if let Some(c) = o.clip_norm {
                if norm > c {
                    g.iter_mut().flatten().for_each(|x| *x *= c / norm);
                }
            }
            for k in 0..2 {
                let wd = if k == 0 { o.weight_decay } else { 0.0 };
                for i in 0..p[k].len() {
                    m[k][i] = o.beta1 * m[k][i] + (1.0 - o.beta1) * g[k][i];
                    v[k][i] = o.beta2 * v[k][i] + (1.0 - o.beta2) * g[k][i] * g[k][i];
                    let mh = m[k][i] / (1.0 - o.beta1.powi(t));
                    let vh = v[k][i] / (1.0 - o.beta2.powi(t));
                    p[k][i] -= lr * (mh / (vh.sqrt() + o.eps) + wd * p[k][i]);
                }
            }
        }
        // In the parameter order: norm.scale, w.
        vec![p[1].clone(), p[0].clone()]
    }

    #[test]
    fn matches_an_f64_reference() {
        let q = Quadratic::new();
        let init = [vec![0.1, 0.2, -0.4], vec![1.0, -2.0]];
        let lrs = [0.01, 0.05, 0.1, 0.1, 0.07, 0.03];
        for clip in [None, Some(0.5)] {
            let o = AdamWOptions {
                weight_decay: 0.1,
                clip_norm: clip,
                ..AdamWOptions::default()
            };
            let params = q.params(&init);
            let mut opt = AdamW::new(&params, o.clone()).unwrap();
            let mut clipped = false;
            for &lr in &lrs {
                let s = opt.step(&params, &q.grads(&params), lr).unwrap();
                clipped |= s.clipped;
            }
            assert_eq!(clipped, clip.is_some());
            assert_eq!(opt.step_count(), lrs.len() as u64);
            let want = reference(&q, &init, &o, &lrs);
            for (got, want) in values(&params).iter().zip(&want) {
                for (g, w) in got.iter().zip(want) {
                    assert!(
                        (f64::from(*g) - w).abs() < 1e-6,
                        "clip {clip:?}: {g} vs {w}"
                    );
                }
            }
        }
    }

    #[test]
    fn reports_the_pre_clip_norm() {
        let q = Quadratic::new();
        let init = [vec![0.0, 0.0, 0.0], vec![0.0, 0.0]];
        let params = q.params(&init);
        let mut opt = AdamW::new(&params, AdamWOptions::default()).unwrap();
        let s = opt.step(&params, &q.grads(&params), 1e-3).unwrap();
        // g = −c·t: (−0.5, −2, −1) and (0.9, −0.375).
        let want = (0.25f64 + 4.0 + 1.0 + 0.81 + 0.140625).sqrt();
        assert!((s.grad_norm - want).abs() < 1e-6, "{}", s.grad_norm);
        assert!(s.clipped);
    }

    #[test]
    fn save_load_continue_is_bit_identical() {
        let dir = std::env::temp_dir().join(format!("quovla-adamw-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let q = Quadratic::new();
        let init = [vec![0.1, 0.2, -0.4], vec![1.0, -2.0]];
        let o = AdamWOptions {
            weight_decay: 0.05,
            ..AdamWOptions::default()
        };
        let lrs = [0.02, 0.04, 0.06, 0.05, 0.03];

        let straight = q.params(&init);
        let mut opt = AdamW::new(&straight, o.clone()).unwrap();
        for &lr in &lrs {
            opt.step(&straight, &q.grads(&straight), lr).unwrap();
        }

        let first = q.params(&init);
        let mut opt1 = AdamW::new(&first, o.clone()).unwrap();
        for &lr in &lrs[..2] {
            opt1.step(&first, &q.grads(&first), lr).unwrap();
        }
        let path = dir.join("opt.safetensors");
        opt1.save(&path).unwrap();
        let saved: Vec<Vec<f32>> = values(&first);
        drop((first, opt1));

        let resumed = q.params(&[vec![0.0; 3], vec![0.0; 2]]);
        for ((_, p), v) in resumed.iter().zip(&saved) {
            p.set(&Tensor::new(v.as_slice(), &Device::Cpu).unwrap())
                .unwrap();
        }
        let mut opt2 = AdamW::load(&path, &resumed, o.clone()).unwrap();
        assert_eq!(opt2.step_count(), 2);
        for &lr in &lrs[2..] {
            opt2.step(&resumed, &q.grads(&resumed), lr).unwrap();
        }
        let bits =
            |v: Vec<Vec<f32>>| -> Vec<u32> { v.iter().flatten().map(|x| x.to_bits()).collect() };
        assert_eq!(bits(values(&straight)), bits(values(&resumed)));

        // Loading checks names and shapes, naming the tensor.
        let other = vec![
            (
                "norm.scale".to_string(),
                Var::zeros(2, DType::F32, &Device::Cpu).unwrap(),
            ),
            (
                "w".to_string(),
                Var::zeros(4, DType::F32, &Device::Cpu).unwrap(),
            ),
        ];
        let e = AdamW::load(&path, &other, o.clone())
            .unwrap_err()
            .to_string();
        assert!(e.contains("\"m.w\""), "{e}");
        let fewer = vec![(
            "w".to_string(),
            Var::zeros(3, DType::F32, &Device::Cpu).unwrap(),
        )];
        let e = AdamW::load(&path, &fewer, o.clone())
            .unwrap_err()
            .to_string();
        assert!(e.contains("m.norm.scale"), "{e}");
        let e = AdamW::load(&dir.join("none.safetensors"), &fewer, o)
            .unwrap_err()
            .to_string();
        assert!(e.contains("none.safetensors"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn missing_gradients_and_bad_names() {
        let dev = Device::Cpu;
        let a = Var::new(&[1f32, 2.0], &dev).unwrap();
        let b = Var::new(&[3f32], &dev).unwrap();
        let params = vec![("a".to_string(), a.clone()), ("b".to_string(), b.clone())];
        let grads = a
            .as_tensor()
            .sqr()
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        let mut opt = AdamW::new(&params, AdamWOptions::default()).unwrap();
        let e = opt.step(&params, &grads, 0.1).unwrap_err().to_string();
        assert!(e.contains("\"b\"") && e.contains("no gradient"), "{e}");
        let mut lenient = AdamW::new(
            &params,
            AdamWOptions {
                allow_missing_grads: true,
                ..AdamWOptions::default()
            },
        )
        .unwrap();
        let s = lenient.step(&params, &grads, 0.1).unwrap();
        assert_eq!(s.skipped, vec!["b".to_string()]);
        assert_eq!(b.as_tensor().to_vec1::<f32>().unwrap(), vec![3.0]);
        assert_ne!(a.as_tensor().to_vec1::<f32>().unwrap(), vec![1.0, 2.0]);

        let unsorted = vec![("b".to_string(), b), ("a".to_string(), a)];
        let e = AdamW::new(&unsorted, AdamWOptions::default())
            .unwrap_err()
            .to_string();
        assert!(e.contains("\"a\"") && e.contains("sorted"), "{e}");
    }

    #[test]
    fn alpha_gets_its_own_learning_rate() {
        let dev = Device::Cpu;
        let params = vec![
            (ALPHA.to_string(), Var::new(&[0.0f32], &dev).unwrap()),
            ("w".to_string(), Var::new(&[0.0f32], &dev).unwrap()),
        ];
        let loss = (params[0].1.as_tensor() + params[1].1.as_tensor())
            .unwrap()
            .sum_all()
            .unwrap();
        let grads = loss.backward().unwrap();
        let config = OptimizerConfig {
            weight_decay: 0.0,
            alpha_lr_scale: 40.0,
            ..OptimizerConfig::default()
        };
        let mut opt = AdamW::new(&params, AdamWOptions::from_config(&config)).unwrap();
        opt.step(&params, &grads, 1e-3).unwrap();
        let moved = |i: usize| params[i].1.as_tensor().to_vec1::<f32>().unwrap()[0];
        let ratio = moved(0) / moved(1);
        assert!((ratio - 40.0).abs() < 1e-3, "{ratio}");
    }

    #[test]
    fn the_one_pass_update_equals_the_tensor_path_bit_for_bit() {
        let dev = Device::Cpu;
        let mut rng = quovla_model::Rng::new(3);
        let make = |rng: &mut quovla_model::Rng| {
            vec![
                (
                    "a.norm.weight".to_string(),
                    Var::from_vec(rng.normal_vec(37, 1.0), 37, &dev).unwrap(),
                ),
                (
                    "b.weight".to_string(),
                    Var::from_vec(rng.normal_vec(6 * 5, 0.3), (6, 5), &dev).unwrap(),
                ),
            ]
        };
        let fast = make(&mut rng);
        let mut rng2 = quovla_model::Rng::new(3);
        let slow = make(&mut rng2);
        let options = AdamWOptions {
            clip_norm: Some(0.5),
            ..AdamWOptions::default()
        };
        let mut of = AdamW::new(&fast, options.clone()).unwrap();
        let mut os = AdamW::new(&slow, options).unwrap();
        for step in 0..4 {
            let loss = |ps: &[(String, Var)]| {
                let x = ps[0].1.as_tensor().sqr().unwrap().sum_all().unwrap();
                let y = ps[1].1.as_tensor().powf(3.0).unwrap().sum_all().unwrap();
                (x + y).unwrap().backward().unwrap()
            };
            let lr = 1e-2 / f64::from(step + 1);
            of.step_with(&fast, &loss(&fast), lr, true).unwrap();
            os.step_with(&slow, &loss(&slow), lr, false).unwrap();
            for ((_, a), (_, b)) in fast.iter().zip(&slow) {
                let a = a
                    .as_tensor()
                    .flatten_all()
                    .unwrap()
                    .to_vec1::<f32>()
                    .unwrap();
                let b = b
                    .as_tensor()
                    .flatten_all()
                    .unwrap()
                    .to_vec1::<f32>()
                    .unwrap();
                assert_eq!(a, b, "step {step}");
            }
        }
        for (a, b) in of.m.iter().chain(&of.v).zip(os.m.iter().chain(&os.v)) {
            let a = a.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            let b = b.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            assert_eq!(a, b);
        }
    }

    #[test]
    fn frozen_parameters_stay_and_leave_the_norm() {
        let dev = Device::Cpu;
        let a = Var::new(&[1f32, 2.0], &dev).unwrap();
        let b = Var::new(&[3f32], &dev).unwrap();
        let params = vec![("a".to_string(), a.clone()), ("b".to_string(), b.clone())];
        let loss = (a.as_tensor().sqr().unwrap().sum_all().unwrap()
            + b.as_tensor().sqr().unwrap().sum_all().unwrap())
        .unwrap();
        let grads = loss.backward().unwrap();
        let mut opt = AdamW::new(&params, AdamWOptions::default()).unwrap();
        assert!(opt.freeze(["c".to_string()]).is_err());
        opt.freeze(["b".to_string()]).unwrap();
        let s = opt.step(&params, &grads, 0.1).unwrap();
        assert_eq!(b.as_tensor().to_vec1::<f32>().unwrap(), vec![3.0]);
        assert_ne!(a.as_tensor().to_vec1::<f32>().unwrap(), vec![1.0, 2.0]);
        // Only a's gradient (2, 4) counts: √20.
        assert!((s.grad_norm - 20f64.sqrt()).abs() < 1e-5, "{}", s.grad_norm);
    }

    #[test]
    fn frozen_parameters_have_no_moments_saved_or_kept() {
        let dev = Device::Cpu;
        let a = Var::new(&[1f32, 2.0], &dev).unwrap();
        let b = Var::new(&[3f32, 4.0, 5.0], &dev).unwrap();
        let params = vec![("a".to_string(), a.clone()), ("b".to_string(), b.clone())];
        let grads = |params: &[(String, Var)]| {
            params
                .iter()
                .map(|(_, p)| p.as_tensor().sqr().unwrap().sum_all().unwrap())
                .reduce(|x, y| (x + y).unwrap())
                .unwrap()
                .backward()
                .unwrap()
        };
        assert!(AdamW::with_frozen(&params, AdamWOptions::default(), &["c".into()]).is_err());
        let mut opt = AdamW::with_frozen(&params, AdamWOptions::default(), &["b".into()]).unwrap();
        assert_eq!(opt.m[1].elem_count() + opt.v[1].elem_count(), 0);
        opt.step(&params, &grads(&params), 0.1).unwrap();
        assert_eq!(b.as_tensor().to_vec1::<f32>().unwrap(), vec![3.0, 4.0, 5.0]);
        let dir = std::env::temp_dir().join(format!("quovla-adamw-frozen-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("opt.safetensors");
        opt.save(&path).unwrap();
        let saved = candle_core::safetensors::load(&path, &dev).unwrap();
        let mut keys: Vec<&String> = saved.keys().collect();
        keys.sort();
        assert_eq!(
            keys,
            [
                &"m.a".to_string(),
                &STEP_TENSOR.to_string(),
                &"v.a".to_string()
            ]
        );
        // Resumed with b frozen again: fine. Resumed with b trainable: an error naming it.
        let mut again = AdamW::load(&path, &params, AdamWOptions::default()).unwrap();
        again.freeze(["b".to_string()]).unwrap();
        again.step(&params, &grads(&params), 0.1).unwrap();
        let mut thawed = AdamW::load(&path, &params, AdamWOptions::default()).unwrap();
        let e = thawed
            .step(&params, &grads(&params), 0.1)
            .unwrap_err()
            .to_string();
        assert!(e.contains('b') && e.contains("frozen"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
