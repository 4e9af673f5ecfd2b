//! The QuoVLA model: SigLIP + Gemma prefix, the quotient block, the shared action expert,
//! both branches of the objective, and sampling.

use candle_core::backprop::GradStore;
use candle_core::{DType, Device, Tensor, Var, D};
use serde::Serialize;

use crate::config::{
    lora_names, GemmaConfig, ModelConfig, ObjectiveConfig, QuotientRoute, RawRoute,
};
use crate::error::{ModelError, Result};
use crate::objective::{self, ObjectiveMetrics};
use crate::ops;
use crate::params::Params;
use crate::quotient::{self, QuotientStats};
use crate::recompute::{Layer, LayerGraph, QuotientLayer, Tape};
use crate::tokenizer::Tokens;
use crate::Rng;

const VT: &str = "paligemma_with_expert.paligemma.model.vision_tower.vision_model";
const LM: &str = "paligemma_with_expert.paligemma.model.language_model";
const EX: &str = "paligemma_with_expert.gemma_expert.model";

/// What the prefix is computed from.
#[derive(Debug, Clone)]
pub struct PrefixInput {
    /// Per camera, `[B, 3, S, S]` in [-1, 1], `S` the preset's image size.
    pub images: Vec<Tensor>,
    /// Per camera, per sample: whether the image is real (absent images are masked out).
    pub image_masks: Vec<Vec<bool>>,
    /// Per sample, the tokenized prompt (all the same length).
    pub tokens: Vec<Tokens>,
    /// `[B, D]` normalized, zero-padded state: required by a model with
    /// [`ModelConfig::state_cond`], ignored otherwise.
    pub state: Option<Tensor>,
}

/// The VLM's output for a batch.
#[derive(Debug, Clone)]
pub struct Prefix {
    /// `H`, the final-layer hidden states after Gemma's final norm, `[B, M, d]`.
    pub hidden: Tensor,
    /// `x_ℓ`, the residual stream entering each VLM layer `ℓ`, `[B, M, d]` (layer 0's is the
    /// embeddings): what the `per_layer` quotient route quantizes.
    pub layer_inputs: Vec<Tensor>,
    /// Per VLM layer, the prefix's keys (with RoPE) and values, `[B, kv_heads, M, head_dim]`:
    /// what π0.5's action expert layer `ℓ` attends to (openpi's KV cache).
    pub kv: Vec<(Tensor, Tensor)>,
    /// Per sample, per prefix token: real (not padding, not a missing image).
    pub valid: Vec<Vec<bool>>,
    /// Per sample, the RoPE position of each prefix token (`cumsum(valid) − 1`).
    pub positions: Vec<Vec<i64>>,
    /// `quovla.state_proj · state`, `[B, expert width]`, for a model with
    /// [`ModelConfig::state_cond`].
    pub state_cond: Option<Tensor>,
    /// The VLM is frozen ([`Prefix::vlm_detached`]): its outputs are off the graph, and the
    /// quotient route reads its layers' norms and projections as constants.
    pub vlm_frozen: bool,
}

impl Prefix {
    fn key_mask(&self, extra: usize, device: &Device) -> Result<Tensor> {
        let rows: Vec<Vec<Vec<bool>>> = self
            .valid
            .iter()
            .map(|v| {
                let mut row = v.clone();
                row.extend(std::iter::repeat_n(true, extra));
                vec![row]
            })
            .collect();
        Ok(ops::additive_mask(&rows, device)?)
    }

    fn valid_column(&self, device: &Device) -> Result<Tensor> {
        let b = self.valid.len();
        let m = self.valid.first().map_or(0, Vec::len);
        let v: Vec<f32> = self
            .valid
            .iter()
            .flatten()
            .map(|&x| f32::from(u8::from(x)))
            .collect();
        Ok(Tensor::from_vec(v, (b, m, 1), device)?)
    }

    /// Number of real tokens per sample.
    pub fn lengths(&self) -> Vec<i64> {
        self.valid
            .iter()
            .map(|v| v.iter().filter(|&&x| x).count() as i64)
            .collect()
    }
}

impl Prefix {
    /// The VLM's outputs cut from the graph (`state_cond` is quovla's projection, not the
    /// VLM's, and stays on it).
    pub fn vlm_detached(&self) -> Prefix {
        Prefix {
            hidden: self.hidden.detach(),
            layer_inputs: self.layer_inputs.iter().map(Tensor::detach).collect(),
            kv: self
                .kv
                .iter()
                .map(|(k, v)| (k.detach(), v.detach()))
                .collect(),
            vlm_frozen: true,
            ..self.clone()
        }
    }
}

/// The expert's view of one prefix: per expert layer, the prefix keys (with RoPE) and values
/// it attends to beside its own.
#[derive(Debug, Clone)]
pub struct ExpertContext {
    kv: Vec<(Tensor, Tensor)>,
    mask: Tensor,
    action_positions: Vec<Vec<i64>>,
    state_cond: Option<Tensor>,
}

impl ExpertContext {
    /// The same context cut from the graph (the stop-gradient reference's view).
    pub fn detached(&self) -> ExpertContext {
        ExpertContext {
            kv: self
                .kv
                .iter()
                .map(|(k, v)| (k.detach(), v.detach()))
                .collect(),
            mask: self.mask.clone(),
            action_positions: self.action_positions.clone(),
            state_cond: self.state_cond.as_ref().map(Tensor::detach),
        }
    }
}

/// What the VLM's decoder computed: `H` and, per layer, its input and the prefix keys/values.
#[derive(Debug, Clone)]
pub struct DecoderOutput {
    /// The final norm's output, `[B, L, d]`.
    pub hidden: Tensor,
    /// The residual stream entering each layer.
    pub layer_inputs: Vec<Tensor>,
    /// Each layer's keys (with RoPE) and values.
    pub kv: Vec<(Tensor, Tensor)>,
}

/// A training batch as the model consumes it.
#[derive(Debug, Clone)]
pub struct TrainInput {
    /// Images and prompts.
    pub prefix: PrefixInput,
    /// Normalized, padded action chunks `[B, T, D]`.
    pub actions: Tensor,
    /// How many leading action dims are real (the rest is padding and enters no loss term).
    pub real_action_dims: usize,
    /// The VLM (PaliGemma: vision tower, projector, Gemma) gets no update: its outputs enter
    /// the quotient block and the expert cut from the graph, so the backward pass never walks
    /// it and its activations are freed after the forward. The values are the same.
    pub vlm_frozen: bool,
}

/// Everything one training step measured.
#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct StepMetrics {
    /// The objective's pieces.
    #[serde(flatten)]
    pub objective: ObjectiveMetrics,
    /// The STE gate g.
    pub gate: f32,
    /// `‖Q_b(H_att) − H_att‖ / ‖H_att‖`.
    pub quant_error: f32,
}

/// One training step's loss (on the graph) and numbers.
#[derive(Debug, Clone)]
pub struct StepOutput {
    /// `L`.
    pub loss: Tensor,
    /// The numbers.
    pub metrics: StepMetrics,
    /// The checkpointed layers ([`Execution::recompute_layers`]): [`QuoVla::gradients`]
    /// runs them again in the backward pass. Empty without checkpointing.
    pub tape: Tape,
}

/// The two branches' outputs for one batch.
#[derive(Debug, Clone)]
pub struct Branches {
    /// `v_q = G(x_τ, τ | H̃)`, on the graph, `[B, T, D]`.
    pub v_q: Tensor,
    /// `v_r = sg[G(x_τ, τ | H)]`, π0.5's velocity detached (absent when the raw branch is off): what the
    /// hinge compares against.
    pub v_r: Option<Tensor>,
    /// `G(x_τ, τ | H)` on the graph, for the raw route's own flow-matching loss `L_r`
    /// (present with [`RawRoute::Trained`] only).
    pub v_r_trained: Option<Tensor>,
    /// The flow-matching target `u = ε − a`.
    pub u: Tensor,
    /// What the quotient block measured.
    pub quotient: QuotientStats,
    /// The prefix's checkpointed layers (empty without checkpointing).
    pub tape: Tape,
}

/// The flow-matching draws for one batch, made by the caller from its saved [`Rng`] so a
/// resumed run repeats them exactly.
#[derive(Debug, Clone)]
pub struct FlowNoise {
    /// `ε [B, T, D]`.
    pub noise: Tensor,
    /// `τ` per sample.
    pub tau: Vec<f32>,
}

impl FlowNoise {
    /// openpi's flow-matching pair for actions `a [B, T, D]`: the noisy actions
    /// `x_τ = τ·ε + (1 − τ)·a` and the target velocity `u = ε − a` (τ = 1 is pure noise).
    pub fn interpolate(&self, a: &Tensor) -> Result<(Tensor, Tensor)> {
        let b = a.dim(0)?;
        let tau = Tensor::from_slice(&self.tau, (b, 1, 1), a.device())?;
        let x_t = (self.noise.broadcast_mul(&tau)? + a.broadcast_mul(&(tau.neg()? + 1.0)?)?)?;
        let u = (&self.noise - a)?;
        Ok((x_t, u))
    }

    /// openpi's draws: `ε ~ N(0, I)`, `τ ~ Beta(1.5, 1)·0.999 + 0.001`.
    pub fn draw(rng: &mut Rng, b: usize, t: usize, d: usize, device: &Device) -> Result<FlowNoise> {
        let noise = Tensor::from_vec(rng.normal_vec(b * t * d, 1.0), (b, t, d), device)?;
        let tau = (0..b)
            .map(|_| (rng.beta_a1(1.5) * 0.999 + 0.001) as f32)
            .collect();
        Ok(FlowNoise { noise, tau })
    }
}

/// How a model runs a step, apart from what it computes: not part of its config, so not of
/// its checkpoint.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct Execution {
    /// Activation checkpointing per vision-tower layer, VLM layer and `per_layer` quotient
    /// block (see [`crate::recompute`]):
    /// a training step keeps each layer's inputs and outputs only and runs the layer again
    /// in the backward pass.
    pub recompute_layers: bool,
    /// The linear layers' matrix products (the vision tower's, both Gemmas', the projector
    /// and the action heads) in bf16 with f32 accumulation ([`ops::linear_bf16`]); the
    /// attention products, the quotient block and LoRA's `B·A` stay f32.
    pub bf16_matmuls: bool,
}

/// The model: config and parameters.
#[derive(Debug, Clone)]
pub struct QuoVla {
    config: ModelConfig,
    params: Params,
    device: Device,
    execution: Execution,
}

impl QuoVla {
    /// A freshly initialized model.
    pub fn new(config: ModelConfig, seed: u64, device: &Device) -> Result<QuoVla> {
        config.check().map_err(ModelError::Config)?;
        let params = Params::init(&config.param_specs(), seed, device)?;
        Ok(QuoVla {
            config,
            params,
            device: device.clone(),
            execution: Execution::default(),
        })
    }

    /// The same model running steps as `execution` says.
    pub fn with_execution(mut self, execution: Execution) -> QuoVla {
        self.execution = execution;
        self
    }

    /// How steps run.
    pub fn execution(&self) -> Execution {
        self.execution
    }

    /// The gradients of a step's `loss`: its backward pass, then the checkpointed layers of
    /// its `tape` run again (the loss's graph is dropped first, so the two never coexist).
    /// What candle's `backward` returns for the parameters, with or without checkpointing.
    pub fn gradients(&self, loss: Tensor, tape: Tape) -> Result<GradStore> {
        let mut grads = loss.backward()?;
        drop(loss);
        if !tape.is_empty() {
            let params: Vec<Var> = self.params.vars().into_iter().map(|(_, v)| v).collect();
            tape.backward(&mut grads, &params, |layer, inputs| {
                self.run_layer(layer, inputs)
            })?;
        }
        Ok(grads)
    }

    /// One checkpointable layer's forward.
    fn run_layer(&self, layer: &Layer, inputs: &[Tensor]) -> Result<Vec<Tensor>> {
        let [x] = inputs else {
            return Err(ModelError::Input(format!(
                "a layer takes one input, {} given",
                inputs.len()
            )));
        };
        match layer {
            Layer::Vision(i) => Ok(vec![self.vision_layer(x, *i)?]),
            Layer::Quotient { index, under } => self.quotient_layer(x, *index, under),
            Layer::Vlm {
                index,
                cos,
                sin,
                mask,
            } => {
                let (next, k, v) = self.vlm_layer(
                    x,
                    &format!("{LM}.layers.{index}"),
                    &self.config.vlm,
                    cos,
                    sin,
                    mask,
                )?;
                Ok(vec![next, k, v])
            }
        }
    }

    /// The configuration.
    pub fn config(&self) -> &ModelConfig {
        &self.config
    }

    /// The parameters.
    pub fn params(&self) -> &Params {
        &self.params
    }

    /// The device the parameters live on.
    pub fn device(&self) -> &Device {
        &self.device
    }

    fn p(&self, name: &str) -> Result<&Tensor> {
        self.params.get(name)
    }

    fn lin(&self, x: &Tensor, prefix: &str, bias: bool) -> Result<Tensor> {
        let w = self.weight(prefix)?;
        let b = if bias {
            Some(self.p(&format!("{prefix}.bias"))?)
        } else {
            None
        };
        self.linear(x, &w, b)
    }

    /// `x · Wᵀ + b` in the precision of [`Execution::bf16_matmuls`].
    fn linear(&self, x: &Tensor, w: &Tensor, b: Option<&Tensor>) -> Result<Tensor> {
        Ok(if self.execution.bf16_matmuls {
            ops::linear_bf16(x, w, b)?
        } else {
            ops::linear(x, w, b)?
        })
    }

    /// `{prefix}.weight`, with its LoRA update `(alpha / r) · B·A` added when it has adapters.
    fn weight(&self, prefix: &str) -> Result<Tensor> {
        let w = self.p(&format!("{prefix}.weight"))?;
        let Some(lora) = self.config.lora else {
            return Ok(w.clone());
        };
        let (a, b) = lora_names(prefix);
        if !self.params.contains(&a) {
            return Ok(w.clone());
        }
        let update = (self.p(&b)?.matmul(self.p(&a)?)? * lora.scale())?;
        // The base weight is frozen under LoRA: a constant, so no gradient is made for it.
        Ok((w.detach() + update)?)
    }

    /// The same model with every LoRA update merged into its weight and no adapters (what
    /// sampling and serving run, and what an export holds): its outputs equal this model's
    /// to rounding. A model without adapters is returned as is.
    pub fn merged_lora(&self) -> Result<QuoVla> {
        if self.config.lora.is_none() {
            return Ok(self.clone());
        }
        let config = ModelConfig {
            lora: None,
            ..self.config.clone()
        };
        let merged = QuoVla::new(config, 0, &self.device)?;
        let names: Vec<String> = merged.params.names().map(str::to_string).collect();
        for name in names {
            let value = match name.strip_suffix(".weight") {
                Some(prefix) => self.weight(prefix)?,
                None => self.p(&name)?.clone(),
            };
            merged.params.set(&name, &value, "the LoRA merge")?;
        }
        Ok(merged)
    }

    /// SigLIP over `[N, 3, S, S]` images, then the projector: `[N, tokens, d]`.
    pub fn embed_images(&self, images: &Tensor) -> Result<Tensor> {
        self.embed_images_on(images, &mut LayerGraph::Kept)
    }

    fn embed_images_on(&self, images: &Tensor, graph: &mut LayerGraph) -> Result<Tensor> {
        let x = self.vision_tower_on(images, graph)?;
        self.lin(
            &x,
            "paligemma_with_expert.paligemma.model.multi_modal_projector.linear",
            true,
        )
    }

    /// The SigLIP tower alone over `[N, 3, S, S]` images: the output of its
    /// `post_layernorm`, `[N, tokens, vision width]`, before the projector (what Hugging
    /// Face's `SiglipVisionModel` returns as `last_hidden_state`).
    pub fn vision_tower(&self, images: &Tensor) -> Result<Tensor> {
        self.vision_tower_on(images, &mut LayerGraph::Kept)
    }

    fn vision_tower_on(&self, images: &Tensor, graph: &mut LayerGraph) -> Result<Tensor> {
        let v = &self.config.vision;
        let (n, c, h, w) = images.dims4()?;
        if c != 3 || h != v.image_size || w != v.image_size {
            return Err(ModelError::Input(format!(
                "images are {c}×{h}×{w}, the model takes 3×{s}×{s}",
                s = v.image_size
            )));
        }
        let g = v.image_size / v.patch_size;
        let p = v.patch_size;
        let patches = images
            .reshape((n, 3, g, p, g, p))?
            .permute((0, 2, 4, 1, 3, 5))?
            .contiguous()?
            .reshape((n, g * g, 3 * p * p))?;
        let kernel = self
            .p(&format!("{VT}.embeddings.patch_embedding.weight"))?
            .reshape((v.width, 3 * p * p))?;
        let mut x = self.linear(
            &patches,
            &kernel,
            Some(self.p(&format!("{VT}.embeddings.patch_embedding.bias"))?),
        )?;
        x = x.broadcast_add(self.p(&format!("{VT}.embeddings.position_embedding.weight"))?)?;
        for i in 0..v.layers {
            x = graph
                .run(Layer::Vision(i), &[x], |layer, inputs| {
                    self.run_layer(layer, inputs)
                })?
                .remove(0);
        }
        let eps = self.config.ln_eps;
        Ok(ops::layer_norm(
            &x,
            self.p(&format!("{VT}.post_layernorm.weight"))?,
            self.p(&format!("{VT}.post_layernorm.bias"))?,
            eps,
        )?)
    }

    /// SigLIP encoder layer `i` over `x [N, tokens, width]`.
    fn vision_layer(&self, x: &Tensor, i: usize) -> Result<Tensor> {
        let v = &self.config.vision;
        let eps = self.config.ln_eps;
        let l = format!("{VT}.encoder.layers.{i}");
        let ln = |x: &Tensor, name: &str| -> Result<Tensor> {
            Ok(ops::layer_norm(
                x,
                self.p(&format!("{l}.{name}.weight"))?,
                self.p(&format!("{l}.{name}.bias"))?,
                eps,
            )?)
        };
        let h = ln(x, "layer_norm1")?;
        let q = ops::split_heads(
            &self.lin(&h, &format!("{l}.self_attn.q_proj"), true)?,
            v.heads,
        )?;
        let k = ops::split_heads(
            &self.lin(&h, &format!("{l}.self_attn.k_proj"), true)?,
            v.heads,
        )?;
        let vv = ops::split_heads(
            &self.lin(&h, &format!("{l}.self_attn.v_proj"), true)?,
            v.heads,
        )?;
        let a = ops::attention(&q, &k, &vv, None)?;
        let x = (x + self.lin(&a, &format!("{l}.self_attn.out_proj"), true)?)?;
        let h = ln(&x, "layer_norm2")?;
        let m = self.lin(
            &ops::gelu_tanh(&self.lin(&h, &format!("{l}.mlp.fc1"), true)?)?,
            &format!("{l}.mlp.fc2"),
            true,
        )?;
        Ok((x + m)?)
    }

    /// Token embeddings × √d, `[B, L, d]`.
    pub fn embed_tokens(&self, ids: &[Vec<u32>]) -> Result<Tensor> {
        let b = ids.len();
        let l = ids.first().map_or(0, Vec::len);
        let flat: Vec<u32> = ids.iter().flatten().copied().collect();
        if let Some(&bad) = flat.iter().find(|&&i| i as usize >= self.config.vocab) {
            return Err(ModelError::Input(format!(
                "token id {bad} outside the vocabulary of {}",
                self.config.vocab
            )));
        }
        let idx = Tensor::from_vec(flat, b * l, &self.device)?;
        let table = self.p("paligemma_with_expert.paligemma.lm_head.weight")?;
        let e = table
            .index_select(&idx, 0)?
            .reshape((b, l, self.config.vlm.width))?;
        Ok((e * (self.config.vlm.width as f64).sqrt())?)
    }

    /// The VLM over `[images ; prompt]`, bidirectional over real tokens: `H`.
    pub fn prefix(&self, input: &PrefixInput) -> Result<Prefix> {
        self.prefix_on(input, &mut LayerGraph::Kept)
    }

    /// [`QuoVla::prefix`] with the vision tower's and the VLM's layers run as `graph` says.
    fn prefix_on(&self, input: &PrefixInput, graph: &mut LayerGraph) -> Result<Prefix> {
        let b = input.tokens.len();
        if input.images.len() != input.image_masks.len() {
            return Err(ModelError::Input("one image mask per camera".into()));
        }
        let mut parts = Vec::new();
        let mut valid = vec![Vec::new(); b];
        if !input.images.is_empty() {
            let all = Tensor::cat(&input.images, 0)?;
            let emb = self.embed_images_on(&all, graph)?;
            let n = self.config.vision.tokens();
            for (c, mask) in input.image_masks.iter().enumerate() {
                if mask.len() != b {
                    return Err(ModelError::Input(format!(
                        "camera {c}: {} masks for {b} samples",
                        mask.len()
                    )));
                }
                parts.push(emb.narrow(0, c * b, b)?);
                for (s, &present) in mask.iter().enumerate() {
                    valid[s].extend(std::iter::repeat_n(present, n));
                }
            }
        }
        let state_cond = if self.config.state_cond {
            let state = input.state.as_ref().ok_or_else(|| {
                ModelError::Input("this model is conditioned on the state: no state given".into())
            })?;
            if state.dims() != [b, self.config.action_dim] {
                return Err(ModelError::Input(format!(
                    "state {:?}, expected [{b}, {}]",
                    state.dims(),
                    self.config.action_dim
                )));
            }
            Some(self.lin(state, "quovla.state_proj", true)?)
        } else {
            None
        };
        let ids: Vec<Vec<u32>> = input.tokens.iter().map(|t| t.ids.clone()).collect();
        if ids.iter().any(|r| r.len() != ids[0].len()) {
            return Err(ModelError::Input(
                "prompts of different token lengths".into(),
            ));
        }
        parts.push(self.embed_tokens(&ids)?);
        for (s, t) in input.tokens.iter().enumerate() {
            valid[s].extend_from_slice(&t.mask);
        }
        let x = Tensor::cat(&parts, 1)?;
        let positions: Vec<Vec<i64>> = valid
            .iter()
            .map(|v| {
                let mut c = -1i64;
                v.iter()
                    .map(|&ok| {
                        c += i64::from(ok);
                        c.max(0)
                    })
                    .collect()
            })
            .collect();
        let prefix = Prefix {
            hidden: Tensor::zeros(1, DType::F32, &self.device)?,
            layer_inputs: Vec::new(),
            kv: Vec::new(),
            valid,
            positions,
            state_cond,
            vlm_frozen: false,
        };
        let mask = prefix.key_mask(0, &self.device)?;
        let out = self.vlm_decoder_on(&x, &prefix.positions, &mask, graph)?;
        Ok(Prefix {
            hidden: out.hidden,
            layer_inputs: out.layer_inputs,
            kv: out.kv,
            ..prefix
        })
    }

    /// The VLM's Gemma decoder alone: every layer over `x [B, L, d]` (the embeddings as they
    /// enter the first layer — [`QuoVla::prefix`] passes image tokens unscaled and text
    /// embeddings × √d), RoPE at `positions [B][L]`, attention under the additive `mask
    /// [B, 1, L, L]` (0 = may attend, [`ops::MASKED`] = may not; see [`ops::additive_mask`]),
    /// then the final RMSNorm: `[B, L, d]`. [`QuoVla::prefix`] is this with its bidirectional
    /// mask over real tokens; a causal mask gives Hugging Face's `GemmaModel` hidden states.
    pub fn vlm_decoder(&self, x: &Tensor, positions: &[Vec<i64>], mask: &Tensor) -> Result<Tensor> {
        Ok(self.vlm_decoder_layers(x, positions, mask)?.hidden)
    }

    /// [`QuoVla::vlm_decoder`] with what each layer saw: its input and its keys/values.
    pub fn vlm_decoder_layers(
        &self,
        x: &Tensor,
        positions: &[Vec<i64>],
        mask: &Tensor,
    ) -> Result<DecoderOutput> {
        self.vlm_decoder_on(x, positions, mask, &mut LayerGraph::Kept)
    }

    fn vlm_decoder_on(
        &self,
        x: &Tensor,
        positions: &[Vec<i64>],
        mask: &Tensor,
        graph: &mut LayerGraph,
    ) -> Result<DecoderOutput> {
        let g = &self.config.vlm;
        let (cos, sin) =
            ops::rope_tables(positions, g.head_dim, self.config.rope_theta, &self.device)?;
        let mut x = x.clone();
        let mut layer_inputs = Vec::with_capacity(g.layers);
        let mut kv = Vec::with_capacity(g.layers);
        for index in 0..g.layers {
            let layer = Layer::Vlm {
                index,
                cos: cos.clone(),
                sin: sin.clone(),
                mask: mask.clone(),
            };
            let out = graph.run(layer, std::slice::from_ref(&x), |layer, inputs| {
                self.run_layer(layer, inputs)
            })?;
            let [next, k, v]: [Tensor; 3] = out.try_into().map_err(|_| {
                ModelError::Input("a VLM layer gives its output, keys and values".into())
            })?;
            layer_inputs.push(x);
            kv.push((k, v));
            x = next;
        }
        let hidden = ops::gemma_rms_norm(
            &x,
            self.p(&format!("{LM}.norm.weight"))?,
            self.config.rms_eps,
        )?;
        Ok(DecoderOutput {
            hidden,
            layer_inputs,
            kv,
        })
    }

    /// VLM layer `l`'s input norm and key/value projections of `x`: `(normed x, keys with
    /// RoPE, values)`.
    /// `frozen`: the layer's weights enter as constants (a frozen VLM's layer on the quotient
    /// route gets no gradient).
    fn vlm_layer_kv(
        &self,
        x: &Tensor,
        l: &str,
        g: &GemmaConfig,
        (cos, sin): (&Tensor, &Tensor),
        frozen: bool,
    ) -> Result<(Tensor, Tensor, Tensor)> {
        let eps = self.config.rms_eps;
        let norm = self.p(&format!("{l}.input_layernorm.weight"))?;
        let norm = if frozen { norm.detach() } else { norm.clone() };
        let h = ops::gemma_rms_norm(x, &norm, eps)?;
        let (k, v) = self.kv_projection(
            &h,
            &format!("{l}.self_attn"),
            g.kv_heads,
            (cos, sin),
            frozen,
        )?;
        Ok((h, k, v))
    }

    /// `h`'s keys (with RoPE) and values by the `{p}.k_proj` and `{p}.v_proj` matrices
    /// (`frozen`: as constants).
    fn kv_projection(
        &self,
        h: &Tensor,
        p: &str,
        kv_heads: usize,
        (cos, sin): (&Tensor, &Tensor),
        frozen: bool,
    ) -> Result<(Tensor, Tensor)> {
        let project = |name: &str| -> Result<Tensor> {
            let w = self.weight(&format!("{p}.{name}"))?;
            let w = if frozen { w.detach() } else { w };
            Ok(ops::split_heads(&self.linear(h, &w, None)?, kv_heads)?)
        };
        let k = ops::apply_rope(&project("k_proj")?, cos, sin)?;
        let v = project("v_proj")?;
        Ok((k, v))
    }

    /// One VLM layer: `(output, keys with RoPE, values)`.
    fn vlm_layer(
        &self,
        x: &Tensor,
        l: &str,
        g: &GemmaConfig,
        cos: &Tensor,
        sin: &Tensor,
        mask: &Tensor,
    ) -> Result<(Tensor, Tensor, Tensor)> {
        let eps = self.config.rms_eps;
        let (h, k, v) = self.vlm_layer_kv(x, l, g, (cos, sin), false)?;
        let q = ops::apply_rope(
            &ops::split_heads(
                &self.lin(&h, &format!("{l}.self_attn.q_proj"), false)?,
                g.heads,
            )?,
            cos,
            sin,
        )?;
        let a = ops::attention(&q, &k, &v, Some(mask))?;
        let x = (x + self.lin(&a, &format!("{l}.self_attn.o_proj"), false)?)?;
        let h = ops::gemma_rms_norm(
            &x,
            self.p(&format!("{l}.post_attention_layernorm.weight"))?,
            eps,
        )?;
        Ok(((&x + self.geglu(&h, l)?)?, k, v))
    }

    fn geglu(&self, h: &Tensor, l: &str) -> Result<Tensor> {
        let gate = self.weight(&format!("{l}.mlp.gate_proj"))?;
        let up = self.weight(&format!("{l}.mlp.up_proj"))?;
        let hidden = if self.execution.bf16_matmuls {
            ops::gated_gelu_bf16(h, &gate, &up)?
        } else {
            ops::gated_gelu(h, &gate, &up)?
        };
        self.lin(&hidden, &format!("{l}.mlp.down_proj"), false)
    }

    /// The quotient block over one `[B, M, d]` prefix sequence: `(H̃, stats)`.
    fn quotient_block(&self, prefix: &Prefix, hidden: &Tensor) -> Result<(Tensor, QuotientStats)> {
        let mask = prefix.key_mask(0, &self.device)?;
        let valid = prefix.valid_column(&self.device)?;
        self.quotient_block_under(hidden, &mask, &valid)
    }

    /// [`QuoVla::quotient_block`] under the prefix's key mask and valid-token column.
    fn quotient_block_under(
        &self,
        hidden: &Tensor,
        mask: &Tensor,
        valid: &Tensor,
    ) -> Result<(Tensor, QuotientStats)> {
        quotient::quotient_block(
            &self.params,
            &self.config.quotient,
            hidden,
            mask,
            valid,
            self.config.ln_eps,
        )
    }

    /// The `per_layer` quotient route at VLM layer `index`: the block over the layer's input
    /// `x`, then that layer's input norm and key/value projections (`frozen`: as constants):
    /// `(keys, values, the block's relative error as a one-element tensor)`.
    fn quotient_layer(
        &self,
        x: &Tensor,
        index: usize,
        under: &QuotientLayer,
    ) -> Result<Vec<Tensor>> {
        let (x_tilde, stats) = self.quotient_block_under(x, &under.mask, &under.valid)?;
        let (_, k, v) = self.vlm_layer_kv(
            &x_tilde,
            &format!("{LM}.layers.{index}"),
            &self.config.vlm,
            (&under.cos, &under.sin),
            under.frozen,
        )?;
        let error = Tensor::new(&[stats.relative_error], &self.device)?;
        Ok(vec![k, v, error])
    }

    /// The gate g's current value (1 without the gated STE or the block).
    pub fn gate_value(&self) -> Result<f32> {
        if !self.config.quotient.enabled {
            return Ok(1.0);
        }
        let g = quotient::gate(&self.params, &self.config.quotient)?;
        Ok(ops::scalar(&g.reshape(())?)?)
    }

    /// The raw route's view of the prefix, π0.5's: expert layer `ℓ` attends to VLM layer
    /// `ℓ`'s own keys and values (openpi's KV cache). Computed once per prefix and reused
    /// for all denoising steps.
    pub fn raw_context(&self, prefix: &Prefix) -> Result<ExpertContext> {
        if prefix.kv.len() != self.config.expert.layers {
            return Err(ModelError::Input(format!(
                "the prefix holds {} layers of keys/values, the expert has {} layers",
                prefix.kv.len(),
                self.config.expert.layers
            )));
        }
        self.context_from(prefix.kv.clone(), prefix)
    }

    /// The quantized route's view of the prefix (DESIGN §15 "The quotient route"): with the
    /// block off, the raw route's; `per_layer`, the block (one set of weights) over each VLM
    /// layer's input `x_ℓ`, then that VLM layer's own input norm and key/value projections;
    /// `final`, the block over `H` and the expert's own per-layer projections
    /// (`quovla.expert_prefix.*`).
    pub fn quantized_context(&self, prefix: &Prefix) -> Result<(ExpertContext, QuotientStats)> {
        self.quantized_context_on(prefix, &mut LayerGraph::Kept)
    }

    /// [`QuoVla::quantized_context`] with the `per_layer` route's layers run as `graph` says.
    fn quantized_context_on(
        &self,
        prefix: &Prefix,
        graph: &mut LayerGraph,
    ) -> Result<(ExpertContext, QuotientStats)> {
        let q = &self.config.quotient;
        if !q.enabled {
            return Ok((self.raw_context(prefix)?, QuotientStats::default()));
        }
        let e = &self.config.expert;
        let (cos, sin) = ops::rope_tables(
            &prefix.positions,
            e.head_dim,
            self.config.rope_theta,
            &self.device,
        )?;
        let mut kv = Vec::with_capacity(e.layers);
        let mut error = 0f32;
        match q.route {
            QuotientRoute::PerLayer => {
                if prefix.layer_inputs.len() != e.layers {
                    return Err(ModelError::Input(format!(
                        "the prefix holds {} layer inputs, the expert has {} layers",
                        prefix.layer_inputs.len(),
                        e.layers
                    )));
                }
                let under = QuotientLayer {
                    cos: cos.clone(),
                    sin: sin.clone(),
                    mask: prefix.key_mask(0, &self.device)?,
                    valid: prefix.valid_column(&self.device)?,
                    frozen: prefix.vlm_frozen,
                };
                for (index, x) in prefix.layer_inputs.iter().enumerate() {
                    let layer = Layer::Quotient {
                        index,
                        under: under.clone(),
                    };
                    let out = graph.run(layer, std::slice::from_ref(x), |layer, inputs| {
                        self.run_layer(layer, inputs)
                    })?;
                    let [k, v, layer_error]: [Tensor; 3] = out.try_into().map_err(|_| {
                        ModelError::Input(
                            "a quotient layer gives keys, values and its error".into(),
                        )
                    })?;
                    error += ops::scalar(&layer_error.reshape(())?)?;
                    kv.push((k, v));
                }
                error /= e.layers.max(1) as f32;
            }
            QuotientRoute::Final => {
                let (h_tilde, stats) = self.quotient_block(prefix, &prefix.hidden)?;
                error = stats.relative_error;
                for i in 0..e.layers {
                    let p = format!("quovla.expert_prefix.layers.{i}");
                    kv.push(self.kv_projection(&h_tilde, &p, e.kv_heads, (&cos, &sin), false)?);
                }
            }
        }
        Ok((
            self.context_from(kv, prefix)?,
            QuotientStats {
                relative_error: error,
            },
        ))
    }

    fn context_from(&self, kv: Vec<(Tensor, Tensor)>, prefix: &Prefix) -> Result<ExpertContext> {
        let t = self.config.horizon;
        let action_positions = prefix
            .lengths()
            .iter()
            .map(|&n| (0..t as i64).map(|s| n + s).collect())
            .collect();
        Ok(ExpertContext {
            kv,
            mask: prefix.key_mask(t, &self.device)?,
            action_positions,
            state_cond: prefix.state_cond.clone(),
        })
    }

    /// The time conditioning `swish(W2 swish(W1 posemb(τ)))`, `[B, width]`.
    fn time_cond(&self, tau: &[f32]) -> Result<Tensor> {
        let w = self.config.expert.width;
        let pe = ops::posemb_sincos(tau, w, 4e-3, 4.0, &self.device)?;
        let h = ops::swish(&self.lin(&pe, "time_mlp_in", true)?)?;
        Ok(ops::swish(&self.lin(&h, "time_mlp_out", true)?)?)
    }

    /// adaRMS: `rmsnorm(x)·(1 + scale) + shift` and the residual gate, from `cond [B, w]`.
    fn ada_rms(&self, x: &Tensor, cond: &Tensor, name: &str) -> Result<(Tensor, Tensor)> {
        let w = self.config.expert.width;
        let m = self
            .lin(cond, &format!("{name}.dense"), true)?
            .unsqueeze(1)?; // [B, 1, 3w]
        let scale = m.narrow(D::Minus1, 0, w)?;
        let shift = m.narrow(D::Minus1, w, w)?;
        let gate = m.narrow(D::Minus1, 2 * w, w)?;
        let y = ops::rms_normalize(x, self.config.rms_eps)?
            .broadcast_mul(&(scale + 1.0)?)?
            .broadcast_add(&shift)?;
        Ok((y, gate))
    }

    /// The action expert: velocity `v [B, T, D]` for noisy actions `x_τ [B, T, D]` at times τ.
    pub fn velocity(&self, ctx: &ExpertContext, x_t: &Tensor, tau: &[f32]) -> Result<Tensor> {
        let e = &self.config.expert;
        let cond = match &ctx.state_cond {
            Some(s) => (self.time_cond(tau)? + s)?,
            None => self.time_cond(tau)?,
        };
        let d = x_t.dim(D::Minus1)?;
        let x_in = match self.config.action_input_dims {
            Some(n) if n < d => x_t
                .narrow(D::Minus1, 0, n)?
                .pad_with_zeros(D::Minus1, 0, d - n)?,
            _ => x_t.clone(),
        };
        let mut x = self.lin(&x_in, "action_in_proj", true)?;
        let (cos, sin) = ops::rope_tables(
            &ctx.action_positions,
            e.head_dim,
            self.config.rope_theta,
            &self.device,
        )?;
        for (i, (pk, pv)) in ctx.kv.iter().enumerate() {
            let l = format!("{EX}.layers.{i}");
            let (h, gate) = self.ada_rms(&x, &cond, &format!("{l}.input_layernorm"))?;
            let q = ops::apply_rope(
                &ops::split_heads(
                    &self.lin(&h, &format!("{l}.self_attn.q_proj"), false)?,
                    e.heads,
                )?,
                &cos,
                &sin,
            )?;
            let k = ops::apply_rope(
                &ops::split_heads(
                    &self.lin(&h, &format!("{l}.self_attn.k_proj"), false)?,
                    e.kv_heads,
                )?,
                &cos,
                &sin,
            )?;
            let v = ops::split_heads(
                &self.lin(&h, &format!("{l}.self_attn.v_proj"), false)?,
                e.kv_heads,
            )?;
            let keys = Tensor::cat(&[pk, &k], 2)?;
            let values = Tensor::cat(&[pv, &v], 2)?;
            let a = ops::attention(&q, &keys, &values, Some(&ctx.mask))?;
            let a = self.lin(&a, &format!("{l}.self_attn.o_proj"), false)?;
            x = (x + a.broadcast_mul(&gate)?)?;
            let (h, gate) = self.ada_rms(&x, &cond, &format!("{l}.post_attention_layernorm"))?;
            x = (&x + self.geglu(&h, &l)?.broadcast_mul(&gate)?)?;
        }
        let (y, _) = self.ada_rms(&x, &cond, &format!("{EX}.norm"))?;
        self.lin(&y, "action_out_proj", true)
    }

    /// The training objective for one batch (DESIGN §6, §15): `v_q` through the quantized
    /// route on the graph; with the dual branch, `v_r` through the raw route — its own
    /// flow-matching loss `L_r` on the graph ([`RawRoute::Trained`]) and, detached, the
    /// hinge's reference: `L = L_q + L_r + λ_tc·L_tc` (`L_r` absent for
    /// [`RawRoute::Reference`]).
    pub fn loss(
        &self,
        input: &TrainInput,
        flow: &FlowNoise,
        objective: &ObjectiveConfig,
    ) -> Result<StepOutput> {
        let a = &input.actions;
        let (b, t, d) = a.dims3()?;
        if t != self.config.horizon || d != self.config.action_dim || flow.tau.len() != b {
            return Err(ModelError::Input(format!(
                "actions {:?} (model: horizon {}, action dim {}), {} τ",
                a.dims(),
                self.config.horizon,
                self.config.action_dim,
                flow.tau.len()
            )));
        }
        let raw_branch = self.config.quotient.enabled && objective.dual_branch;
        let br = self.branches_for(input, flow, raw_branch, objective.raw_route)?;
        let real = input.real_action_dims;
        let v_r_real = br
            .v_r
            .as_ref()
            .map(|v| objective::real_dims(v, real))
            .transpose()?;
        let u_real = objective::real_dims(&br.u, real)?;
        let mut out = objective::objective(
            &objective::real_dims(&br.v_q, real)?,
            v_r_real.as_ref(),
            &u_real,
            &ObjectiveConfig {
                dual_branch: raw_branch,
                ..objective.clone()
            },
        )?;
        if let Some(v) = &br.v_r_trained {
            let l_r = (objective::real_dims(v, real)? - &u_real)?
                .sqr()?
                .mean_all()?;
            out.metrics.l_r = Some(ops::scalar(&l_r)?);
            out.loss = (out.loss + l_r)?;
            out.metrics.loss = ops::scalar(&out.loss)?;
        }
        Ok(StepOutput {
            loss: out.loss,
            metrics: StepMetrics {
                objective: out.metrics,
                gate: self.gate_value()?,
                quant_error: br.quotient.relative_error,
            },
            tape: br.tape,
        })
    }

    /// Both branches' velocities for a batch with the raw route as a stop-gradient reference
    /// only ([`RawRoute::Reference`]).
    pub fn branches(
        &self,
        input: &TrainInput,
        flow: &FlowNoise,
        raw_branch: bool,
    ) -> Result<Branches> {
        self.branches_for(input, flow, raw_branch, RawRoute::Reference)
    }

    /// Both branches' velocities for a batch (what [`QuoVla::loss`] feeds the objective).
    pub fn branches_for(
        &self,
        input: &TrainInput,
        flow: &FlowNoise,
        raw_branch: bool,
        raw_route: RawRoute,
    ) -> Result<Branches> {
        let (x_t, u) = flow.interpolate(&input.actions)?;
        let mut tape = Tape::default();
        let prefix = if input.vlm_frozen {
            // No gradient enters the VLM: each layer's activations go as it returns.
            self.prefix_on(&input.prefix, &mut LayerGraph::Dropped)?
                .vlm_detached()
        } else if self.execution.recompute_layers {
            self.prefix_on(&input.prefix, &mut LayerGraph::Recomputed(&mut tape))?
        } else {
            self.prefix(&input.prefix)?
        };
        let (ctx_q, quotient) = if self.execution.recompute_layers {
            self.quantized_context_on(&prefix, &mut LayerGraph::Recomputed(&mut tape))?
        } else {
            self.quantized_context(&prefix)?
        };
        let v_q = self.velocity(&ctx_q, &x_t, &flow.tau)?;
        let (v_r, v_r_trained) = if raw_branch {
            let ctx_r = self.raw_context(&prefix)?;
            match raw_route {
                RawRoute::Trained => {
                    // One pass on the graph serves both: L_r trains through it, and its
                    // detached copy is the hinge's sg[v_r].
                    let v = self.velocity(&ctx_r, &x_t, &flow.tau)?;
                    (Some(v.detach()), Some(v))
                }
                RawRoute::Reference => {
                    // sg[G(x_τ, τ | H)]: the prefix detached on the way in and the output on
                    // the way out, so neither the VLM nor the expert receives gradient
                    // through this branch.
                    let v = self.velocity(&ctx_r.detached(), &x_t, &flow.tau)?;
                    (Some(v.detach()), None)
                }
            }
        } else {
            (None, None)
        };
        Ok(Branches {
            v_q,
            v_r,
            v_r_trained,
            u,
            quotient,
            tape,
        })
    }

    /// π0.5 sampling: the prefix (and the expert's view of it) computed once, then `steps`
    /// Euler steps from τ = 1 (pure noise) to τ = 0. Returns normalized, padded actions
    /// `[B, T, D]`; un-normalizing is the caller's (it holds the norm stats).
    pub fn sample_actions(
        &self,
        input: &PrefixInput,
        noise: &Tensor,
        steps: usize,
    ) -> Result<Tensor> {
        // The prefix's graph (every VLM activation) is dropped before the Euler steps.
        let ctx = {
            let prefix = self.prefix_on(input, &mut LayerGraph::Dropped)?;
            self.quantized_context(&prefix)?.0.detached()
        };
        let b = noise.dim(0)?;
        euler_integrate(noise, steps, |x, tau| {
            Ok(self.velocity(&ctx, x, &vec![tau; b])?.detach())
        })
    }
}

/// openpi's sampler: `steps` Euler steps of `dx/dτ = v(x, τ)` from `x = noise` at τ = 1 to
/// τ = 0, `dt = −1/steps`, `τ_s = 1 + s·dt` (the same f32 values openpi computes).
pub fn euler_integrate(
    noise: &Tensor,
    steps: usize,
    mut velocity: impl FnMut(&Tensor, f32) -> Result<Tensor>,
) -> Result<Tensor> {
    let steps = steps.max(1);
    let dt = -1.0 / steps as f64;
    let mut x = noise.clone();
    for s in 0..steps {
        let tau = 1.0 + s as f64 * dt;
        let v = velocity(&x, tau as f32)?;
        x = (x + (v * dt)?)?.detach();
    }
    Ok(x)
}
