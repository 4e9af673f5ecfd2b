//! Model sizes (the `tiny` and `pi05` presets), the quotient block and objective switches,
//! and the list of every parameter with its shape — the one source of truth that
//! initialization, weight loading, checkpoints and the parameter count all read.

use serde::{Deserialize, Serialize};

/// SigLIP vision tower sizes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VisionConfig {
    /// Input side in pixels (square).
    pub image_size: usize,
    /// Patch side in pixels.
    pub patch_size: usize,
    /// Hidden width.
    pub width: usize,
    /// Encoder layers.
    pub layers: usize,
    /// Attention heads.
    pub heads: usize,
    /// MLP hidden width.
    pub mlp: usize,
}

impl VisionConfig {
    /// Tokens per image.
    pub fn tokens(&self) -> usize {
        (self.image_size / self.patch_size).pow(2)
    }
}

/// A Gemma decoder's sizes (the VLM or the action expert).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GemmaConfig {
    /// Hidden width.
    pub width: usize,
    /// Decoder layers.
    pub layers: usize,
    /// Query heads.
    pub heads: usize,
    /// Key/value heads (grouped-query attention).
    pub kv_heads: usize,
    /// Width of one head.
    pub head_dim: usize,
    /// GeGLU hidden width.
    pub mlp: usize,
}

/// The straight-through estimator used for the quantizer.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Ste {
    /// `g = g_min + (1 − g_min)·σ(α)`, α trainable (the paper's).
    Gated,
    /// `g ≡ 1` (Table 5's "standard STE").
    Standard,
}

/// Where the quotient block sits on a per-layer action expert (DESIGN §15 "The quotient
/// route").
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum QuotientRoute {
    /// The block (one set of weights) over each VLM layer's input `x_ℓ`; expert layer `ℓ`
    /// attends to the keys/values VLM layer `ℓ`'s own norm and projections make of it.
    #[default]
    PerLayer,
    /// The block over the final prefix `H`; expert layer `ℓ` attends to keys/values of its
    /// own projections `quovla.expert_prefix.layers.ℓ` (initialized from VLM layer `ℓ`'s).
    Final,
}

/// What the raw route does in training (DESIGN §15 "Two routes trained").
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RawRoute {
    /// The raw route has its own flow-matching loss `L_r = ‖G(x_τ, τ | H) − u‖²` through
    /// the shared expert, and enters the hinge under stop-gradient: `L = L_q + L_r +
    /// λ_tc·L_tc` (the paper's "train both quantized and non-quantized action routes").
    #[default]
    Trained,
    /// The raw route is only the hinge's stop-gradient reference: `L = L_q + λ_tc·L_tc`.
    Reference,
}

/// The quotient block between the VLM prefix and the action expert.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct QuotientConfig {
    /// `false`: no block at all, `H̃ = H` and the raw branch is off (Table 5's "w/o quant").
    pub enabled: bool,
    /// Which prefix states the block quantizes.
    #[serde(default)]
    pub route: QuotientRoute,
    /// `L_q`, the number of blocks (the quantizer sits in every block).
    pub layers: usize,
    /// Attention heads of the block's MHA.
    pub heads: usize,
    /// MLP hidden width (the block is a standard post-LN Transformer layer around Q_b).
    pub mlp: usize,
    /// Quantizer bits `b`.
    pub bits: u32,
    /// Which STE.
    pub ste: Ste,
    /// Lower bound of the gate.
    pub g_min: f64,
    /// Initial α.
    pub alpha_init: f64,
}

/// The objective's switches and weights (DESIGN §6); also the train config's `[objective]`
/// table, so unknown keys are refused and missing ones take the defaults.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ObjectiveConfig {
    /// `false`: `L = L_q` and no raw branch is computed (Table 5's "w/o dual branch").
    pub dual_branch: bool,
    /// λ_tc (0 = Table 5's "w/o constraint").
    pub lambda_tc: f64,
    /// λ1, weight of the first-difference term of C(v).
    pub lambda1: f64,
    /// λ2, weight of the second-difference term of C(v).
    pub lambda2: f64,
    /// The ε of `N(v) = (v − mean_t) / (std_t + ε)`: 1e-6 (DESIGN §6) by default. A dim
    /// nearly constant over the horizon (a held action's velocity near τ = 0) has a std near
    /// 0, and `N` blows its rounding noise up to unit variance, so `C` (and its gradient,
    /// ∝ 1/(std + ε)) measures noise; a larger ε (0.1 in normalized action units) leaves
    /// such dims near 0. DESIGN §11 "The `tiny` demo".
    pub std_eps: f64,
    /// Whether the raw route also trains (its own `L_r`) or is only the hinge's reference.
    pub raw_route: RawRoute,
}

impl Default for ObjectiveConfig {
    fn default() -> Self {
        ObjectiveConfig {
            raw_route: RawRoute::default(),
            dual_branch: true,
            lambda_tc: 0.3,
            lambda1: 1.0,
            lambda2: 1.0,
            std_eps: DEFAULT_STD_EPS,
        }
    }
}

/// The paper's (our DESIGN §6 reading's) ε in `N(v)`.
pub const DEFAULT_STD_EPS: f64 = 1e-6;

/// The whole model.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelConfig {
    /// Preset name this came from (`tiny`, `pi05`).
    pub preset: String,
    /// Vision tower.
    pub vision: VisionConfig,
    /// The VLM's Gemma.
    pub vlm: GemmaConfig,
    /// Token vocabulary size of the VLM.
    pub vocab: usize,
    /// The action expert's Gemma.
    pub expert: GemmaConfig,
    /// Quotient block.
    pub quotient: QuotientConfig,
    /// Action chunk length `T`.
    pub horizon: usize,
    /// Padded action (and state) dimension `D`.
    pub action_dim: usize,
    /// Prompt tokens (padded/truncated to this many).
    pub max_token_len: usize,
    /// The continuous, normalized state also conditions the action expert: projected by
    /// `quovla.state_proj` to the expert's width and added to the time conditioning that
    /// drives every adaRMS, in addition to whatever the prompt carries. Off in both presets
    /// (π0.5 reads the state from the prompt's bins only); DESIGN §11.
    #[serde(default)]
    pub state_cond: bool,
    /// Only the first this many dims of the noisy actions `x_τ` reach `action_in_proj`; the
    /// rest are zeroed. The padded dims of `x_τ` are pure noise (`τ·ε`, the action being 0
    /// there) that a model trained from scratch must first learn to ignore; openpi feeds them,
    /// so `None` (every dim) in both presets. DESIGN §11.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub action_input_dims: Option<usize>,
    /// RMSNorm epsilon of both Gemmas.
    pub rms_eps: f64,
    /// LayerNorm epsilon of SigLIP and the quotient block.
    pub ln_eps: f64,
    /// RoPE base.
    pub rope_theta: f64,
    /// LoRA adapters on the VLM's Gemma projections (`None`: none, both presets).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lora: Option<LoraConfig>,
}

/// Low-rank adapters `W + (alpha / rank) · B·A` on each of the VLM's Gemma projections
/// ([`LORA_TARGETS`]): `A [rank, in]` starts Normal(0, 1/√in), `B [out, rank]` at zero, so a
/// fresh adapter changes nothing (DESIGN §21).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LoraConfig {
    /// The adapters' rank `r`.
    pub rank: usize,
    /// The scale's numerator: the update is `(alpha / rank) · B·A`.
    pub alpha: f64,
}

impl LoraConfig {
    /// `alpha / rank`.
    pub fn scale(&self) -> f64 {
        self.alpha / self.rank.max(1) as f64
    }
}

/// The Gemma projections of the VLM that LoRA adapts (openpi's `gemma_2b_lora`: attention and
/// MLP).
pub const LORA_TARGETS: [&str; 7] = [
    "self_attn.q_proj",
    "self_attn.k_proj",
    "self_attn.v_proj",
    "self_attn.o_proj",
    "mlp.gate_proj",
    "mlp.up_proj",
    "mlp.down_proj",
];

/// The adapter tensors' names beside `{prefix}.weight`.
pub fn lora_names(prefix: &str) -> (String, String) {
    (
        format!("{prefix}.lora_A.weight"),
        format!("{prefix}.lora_B.weight"),
    )
}

impl ModelConfig {
    /// The preset of that name.
    pub fn preset(name: &str) -> Option<ModelConfig> {
        match name {
            "tiny" => Some(Self::tiny()),
            "pi05" => Some(Self::pi05()),
            _ => None,
        }
    }

    /// A few million parameters: trains on two CPU cores in minutes.
    pub fn tiny() -> ModelConfig {
        ModelConfig {
            preset: "tiny".into(),
            vision: VisionConfig {
                image_size: 64,
                patch_size: 8,
                width: 128,
                layers: 2,
                heads: 4,
                mlp: 256,
            },
            vlm: GemmaConfig {
                width: 256,
                layers: 2,
                heads: 4,
                kv_heads: 1,
                head_dim: 64,
                mlp: 768,
            },
            vocab: crate::tokenizer::BYTE_VOCAB,
            expert: GemmaConfig {
                width: 128,
                layers: 2,
                heads: 4,
                kv_heads: 1,
                head_dim: 64,
                mlp: 512,
            },
            quotient: QuotientConfig {
                enabled: true,
                route: QuotientRoute::PerLayer,
                layers: 1,
                heads: 8,
                mlp: 1024,
                bits: 8,
                ste: Ste::Gated,
                g_min: 0.1,
                alpha_init: 0.0,
            },
            horizon: 50,
            action_dim: 32,
            max_token_len: 96,
            state_cond: false,
            action_input_dims: None,
            rms_eps: 1e-6,
            ln_eps: 1e-6,
            rope_theta: 10_000.0,
            lora: None,
        }
    }

    /// π0.5's real sizes (openpi): SigLIP So400m/14, Gemma 2B, Gemma-300M action expert.
    pub fn pi05() -> ModelConfig {
        ModelConfig {
            preset: "pi05".into(),
            vision: VisionConfig {
                image_size: 224,
                patch_size: 14,
                width: 1152,
                layers: 27,
                heads: 16,
                mlp: 4304,
            },
            vlm: GemmaConfig {
                width: 2048,
                layers: 18,
                heads: 8,
                kv_heads: 1,
                head_dim: 256,
                mlp: 16_384,
            },
            vocab: 257_152,
            expert: GemmaConfig {
                width: 1024,
                layers: 18,
                heads: 8,
                kv_heads: 1,
                head_dim: 256,
                mlp: 4096,
            },
            quotient: QuotientConfig {
                enabled: true,
                route: QuotientRoute::PerLayer,
                layers: 1,
                heads: 8,
                mlp: 8192,
                bits: 8,
                ste: Ste::Gated,
                g_min: 0.1,
                alpha_init: 0.0,
            },
            horizon: 50,
            action_dim: 32,
            max_token_len: 200,
            state_cond: false,
            action_input_dims: None,
            rms_eps: 1e-6,
            ln_eps: 1e-6,
            rope_theta: 10_000.0,
            lora: None,
        }
    }

    /// Checks the sizes fit together (head splits, the expert's prefix projections).
    pub fn check(&self) -> Result<(), String> {
        if let Some(n) = self.action_input_dims {
            if n == 0 || n > self.action_dim {
                return Err(format!(
                    "action_input_dims {n} must be in 1..={}",
                    self.action_dim
                ));
            }
        }
        let v = &self.vision;
        if v.patch_size == 0 || !v.image_size.is_multiple_of(v.patch_size) {
            return Err(format!(
                "vision.image_size {} is not a multiple of patch_size {}",
                v.image_size, v.patch_size
            ));
        }
        if v.heads == 0 || !v.width.is_multiple_of(v.heads) {
            return Err(format!(
                "vision.width {} not divisible by heads {}",
                v.width, v.heads
            ));
        }
        for (name, g) in [("vlm", &self.vlm), ("expert", &self.expert)] {
            if g.kv_heads == 0 || g.heads % g.kv_heads != 0 {
                return Err(format!(
                    "{name}.heads {} not a multiple of kv_heads {}",
                    g.heads, g.kv_heads
                ));
            }
            if g.head_dim % 2 != 0 {
                return Err(format!(
                    "{name}.head_dim {} must be even (RoPE)",
                    g.head_dim
                ));
            }
        }
        // π0.5's expert layer ℓ attends to VLM layer ℓ's keys and values beside its own.
        if self.expert.layers != self.vlm.layers
            || self.expert.kv_heads != self.vlm.kv_heads
            || self.expert.head_dim != self.vlm.head_dim
        {
            return Err(format!(
                "the expert's layers, kv_heads and head_dim ({}, {}, {}) must equal the VLM's ({}, {}, {}): each expert layer attends to its VLM layer's keys and values",
                self.expert.layers,
                self.expert.kv_heads,
                self.expert.head_dim,
                self.vlm.layers,
                self.vlm.kv_heads,
                self.vlm.head_dim
            ));
        }
        let q = &self.quotient;
        if q.enabled {
            if q.layers == 0 {
                return Err("quotient.layers must be at least 1".into());
            }
            if q.heads == 0 || !self.vlm.width.is_multiple_of(q.heads) {
                return Err(format!(
                    "quotient.heads {} must divide the VLM width {}",
                    q.heads, self.vlm.width
                ));
            }
            if !(2..=16).contains(&q.bits) {
                return Err(format!("quotient.bits {} outside 2..=16", q.bits));
            }
            if !(0.0..=1.0).contains(&q.g_min) {
                return Err(format!("quotient.g_min {} outside [0, 1]", q.g_min));
            }
        }
        if self.horizon < 3 {
            return Err("horizon must be at least 3 (C(v) uses second differences)".into());
        }
        if let Some(l) = self.lora {
            if l.rank == 0 || !(l.alpha.is_finite() && l.alpha > 0.0) {
                return Err(format!(
                    "lora: rank {} must be at least 1 and alpha {} positive",
                    l.rank, l.alpha
                ));
            }
        }
        Ok(())
    }

    /// Every parameter: name, shape and how a fresh model initializes it, in name order.
    pub fn param_specs(&self) -> Vec<ParamSpec> {
        let mut s = Specs::default();
        let v = &self.vision;
        let vt = "paligemma_with_expert.paligemma.model.vision_tower.vision_model";
        s.add(
            format!("{vt}.embeddings.patch_embedding.weight"),
            &[v.width, 3, v.patch_size, v.patch_size],
            Init::Normal(0.02),
        );
        s.add(
            format!("{vt}.embeddings.patch_embedding.bias"),
            &[v.width],
            Init::Zeros,
        );
        s.add(
            format!("{vt}.embeddings.position_embedding.weight"),
            &[v.tokens(), v.width],
            Init::Normal(0.02),
        );
        for i in 0..v.layers {
            let p = format!("{vt}.encoder.layers.{i}");
            for proj in ["q_proj", "k_proj", "v_proj", "out_proj"] {
                s.linear(&format!("{p}.self_attn.{proj}"), v.width, v.width, true);
            }
            s.layer_norm(&format!("{p}.layer_norm1"), v.width);
            s.layer_norm(&format!("{p}.layer_norm2"), v.width);
            s.linear(&format!("{p}.mlp.fc1"), v.width, v.mlp, true);
            s.linear(&format!("{p}.mlp.fc2"), v.mlp, v.width, true);
        }
        s.layer_norm(&format!("{vt}.post_layernorm"), v.width);
        s.linear(
            "paligemma_with_expert.paligemma.model.multi_modal_projector.linear",
            v.width,
            self.vlm.width,
            true,
        );
        s.add(
            "paligemma_with_expert.paligemma.lm_head.weight".into(),
            &[self.vocab, self.vlm.width],
            Init::Normal(0.02),
        );
        let lm = "paligemma_with_expert.paligemma.model.language_model";
        for i in 0..self.vlm.layers {
            gemma_layer(&mut s, &format!("{lm}.layers.{i}"), &self.vlm, None);
            if let Some(l) = self.lora {
                let g = &self.vlm;
                let (q, kv) = (g.heads * g.head_dim, g.kv_heads * g.head_dim);
                for (target, fan_in, fan_out) in [
                    ("self_attn.q_proj", g.width, q),
                    ("self_attn.k_proj", g.width, kv),
                    ("self_attn.v_proj", g.width, kv),
                    ("self_attn.o_proj", q, g.width),
                    ("mlp.gate_proj", g.width, g.mlp),
                    ("mlp.up_proj", g.width, g.mlp),
                    ("mlp.down_proj", g.mlp, g.width),
                ] {
                    let (a, b) = lora_names(&format!("{lm}.layers.{i}.{target}"));
                    s.add(
                        a,
                        &[l.rank, fan_in],
                        Init::Normal(1.0 / (fan_in as f64).sqrt()),
                    );
                    s.add(b, &[fan_out, l.rank], Init::Zeros);
                }
            }
        }
        s.add(format!("{lm}.norm.weight"), &[self.vlm.width], Init::Zeros);

        let e = &self.expert;
        let ex = "paligemma_with_expert.gemma_expert.model";
        let final_route = self.quotient.enabled && self.quotient.route == QuotientRoute::Final;
        for i in 0..e.layers {
            gemma_layer(&mut s, &format!("{ex}.layers.{i}"), e, Some(e.width));
            if final_route {
                // The expert's own projections of H̃ (DESIGN §15).
                let kv = e.kv_heads * e.head_dim;
                s.linear(
                    &format!("quovla.expert_prefix.layers.{i}.k_proj"),
                    self.vlm.width,
                    kv,
                    false,
                );
                s.linear(
                    &format!("quovla.expert_prefix.layers.{i}.v_proj"),
                    self.vlm.width,
                    kv,
                    false,
                );
            }
        }
        s.linear(&format!("{ex}.norm.dense"), e.width, 3 * e.width, true);
        s.set_init(&format!("{ex}.norm.dense.weight"), Init::Zeros);
        s.linear("action_in_proj", self.action_dim, e.width, true);
        s.linear("action_out_proj", e.width, self.action_dim, true);
        s.linear("time_mlp_in", e.width, e.width, true);
        s.linear("time_mlp_out", e.width, e.width, true);

        if self.state_cond {
            s.linear(
                "quovla.state_proj",
                self.action_dim,
                self.expert.width,
                true,
            );
        }

        let q = &self.quotient;
        if q.enabled {
            let d = self.vlm.width;
            for l in 0..q.layers {
                let p = format!("quovla.quotient.layers.{l}");
                for proj in ["q_proj", "k_proj", "v_proj", "out_proj"] {
                    s.linear(&format!("{p}.attn.{proj}"), d, d, true);
                }
                s.layer_norm(&format!("{p}.ln_attn"), d);
                s.linear(&format!("{p}.mlp.fc1"), d, q.mlp, true);
                s.linear(&format!("{p}.mlp.fc2"), q.mlp, d, true);
                s.layer_norm(&format!("{p}.ln_mlp"), d);
                // Residual branches start at zero (DESIGN §15): a fresh block is
                // LN(Q_b(LN(x))), the least a quantizer between two norms can change.
                s.set_init(&format!("{p}.attn.out_proj.weight"), Init::Zeros);
                s.set_init(&format!("{p}.mlp.fc2.weight"), Init::Zeros);
            }
            if q.ste == Ste::Gated {
                s.add(
                    "quovla.quotient.alpha".into(),
                    &[1],
                    Init::Constant(q.alpha_init),
                );
            }
        }
        s.0.sort_by(|a, b| a.name.cmp(&b.name));
        s.0
    }

    /// Parameters the action loss cannot reach: with the expert reading each VLM layer's
    /// keys/values (π0.5; the quotient off or on its `per_layer` route), the last VLM layer's
    /// query, attention output and MLP and the final norm compute nothing the expert sees
    /// (in openpi they serve only the language head). The trainer leaves them as loaded.
    pub fn unreached_by_actions(&self) -> Vec<String> {
        let final_route = self.quotient.enabled && self.quotient.route == QuotientRoute::Final;
        if final_route || self.vlm.layers == 0 {
            return Vec::new();
        }
        let lm = "paligemma_with_expert.paligemma.model.language_model";
        let last = format!("{lm}.layers.{}", self.vlm.layers - 1);
        let mut names: Vec<String> = [
            "self_attn.q_proj.weight",
            "self_attn.o_proj.weight",
            "post_attention_layernorm.weight",
            "mlp.gate_proj.weight",
            "mlp.up_proj.weight",
            "mlp.down_proj.weight",
        ]
        .iter()
        .map(|p| format!("{last}.{p}"))
        .collect();
        if self.lora.is_some() {
            for target in [
                "self_attn.q_proj",
                "self_attn.o_proj",
                "mlp.gate_proj",
                "mlp.up_proj",
                "mlp.down_proj",
            ] {
                let (a, b) = lora_names(&format!("{last}.{target}"));
                names.extend([a, b]);
            }
        }
        names.push(format!("{lm}.norm.weight"));
        names
    }

    /// Parameter counts by part, computed from the shapes alone (nothing allocated).
    pub fn param_count(&self) -> ParamCount {
        let mut c = ParamCount::default();
        for spec in self.param_specs() {
            let n: usize = spec.shape.iter().product();
            *c.part_mut(ParamPart::of(&spec.name)) += n as u64;
        }
        c
    }
}

/// The part of the model a parameter belongs to, by its name.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum ParamPart {
    /// SigLIP.
    Vision,
    /// The linear projector.
    Projector,
    /// The (tied) token embedding.
    TokenEmbedding,
    /// Gemma layers and final norm.
    Gemma,
    /// The action expert's layers (attention and MLP).
    Expert,
    /// The expert's adaRMS modulation dense layers.
    ExpertAdarms,
    /// The expert's projections of the prefix (quovla's addition).
    ExpertPrefix,
    /// `action_in_proj`, `action_out_proj`, `time_mlp_*`, `quovla.state_proj`.
    ActionHeads,
    /// The quotient block(s) and α.
    Quotient,
    /// LoRA adapters on the VLM.
    Lora,
}

impl ParamPart {
    /// Every part, in the order reports list them.
    pub const ALL: [ParamPart; 10] = [
        ParamPart::Vision,
        ParamPart::Projector,
        ParamPart::TokenEmbedding,
        ParamPart::Gemma,
        ParamPart::Expert,
        ParamPart::ExpertAdarms,
        ParamPart::ExpertPrefix,
        ParamPart::ActionHeads,
        ParamPart::Quotient,
        ParamPart::Lora,
    ];

    /// The part of the parameter `name`.
    pub fn of(name: &str) -> ParamPart {
        if name.contains(".lora_A.") || name.contains(".lora_B.") {
            ParamPart::Lora
        } else if name.contains(".vision_tower.") {
            ParamPart::Vision
        } else if name.contains("multi_modal_projector") {
            ParamPart::Projector
        } else if name.ends_with("lm_head.weight") {
            ParamPart::TokenEmbedding
        } else if name.contains(".language_model.") {
            ParamPart::Gemma
        } else if name.starts_with("quovla.expert_prefix.") {
            ParamPart::ExpertPrefix
        } else if name.contains(".gemma_expert.") && name.contains(".dense.") {
            ParamPart::ExpertAdarms
        } else if name.contains(".gemma_expert.") {
            ParamPart::Expert
        } else if name.starts_with("quovla.quotient.") {
            ParamPart::Quotient
        } else {
            ParamPart::ActionHeads
        }
    }

    /// Its name in reports.
    pub fn label(self) -> &'static str {
        match self {
            ParamPart::Vision => "vision tower",
            ParamPart::Projector => "projector",
            ParamPart::TokenEmbedding => "token embedding",
            ParamPart::Gemma => "gemma (VLM)",
            ParamPart::Expert => "action expert",
            ParamPart::ExpertAdarms => "expert adaRMS",
            ParamPart::ExpertPrefix => "expert prefix proj.",
            ParamPart::ActionHeads => "action heads",
            ParamPart::Quotient => "quotient block",
            ParamPart::Lora => "LoRA adapters",
        }
    }
}

/// Parameter counts by part (see [`ModelConfig::param_count`]).
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize)]
pub struct ParamCount {
    /// SigLIP.
    pub vision: u64,
    /// The linear projector.
    pub projector: u64,
    /// The (tied) token embedding.
    pub token_embedding: u64,
    /// Gemma layers and final norm.
    pub gemma: u64,
    /// The action expert's layers (attention and MLP).
    pub expert: u64,
    /// The expert's adaRMS modulation dense layers.
    pub expert_adarms: u64,
    /// The expert's projections of the prefix (quovla's addition).
    pub expert_prefix: u64,
    /// `action_in_proj`, `action_out_proj`, `time_mlp_in`, `time_mlp_out`.
    pub action_heads: u64,
    /// The quotient block(s) and α.
    pub quotient: u64,
    /// LoRA adapters.
    pub lora: u64,
}

impl ParamCount {
    fn part_mut(&mut self, part: ParamPart) -> &mut u64 {
        match part {
            ParamPart::Vision => &mut self.vision,
            ParamPart::Projector => &mut self.projector,
            ParamPart::TokenEmbedding => &mut self.token_embedding,
            ParamPart::Gemma => &mut self.gemma,
            ParamPart::Expert => &mut self.expert,
            ParamPart::ExpertAdarms => &mut self.expert_adarms,
            ParamPart::ExpertPrefix => &mut self.expert_prefix,
            ParamPart::ActionHeads => &mut self.action_heads,
            ParamPart::Quotient => &mut self.quotient,
            ParamPart::Lora => &mut self.lora,
        }
    }

    /// Everything.
    pub fn total(&self) -> u64 {
        self.vision
            + self.projector
            + self.token_embedding
            + self.gemma
            + self.expert
            + self.expert_adarms
            + self.expert_prefix
            + self.action_heads
            + self.quotient
            + self.lora
    }
}

/// How a fresh parameter starts.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Init {
    /// Normal with this standard deviation.
    Normal(f64),
    /// All zeros.
    Zeros,
    /// All ones.
    Ones,
    /// One value everywhere.
    Constant(f64),
}

/// One parameter.
#[derive(Debug, Clone, PartialEq)]
pub struct ParamSpec {
    /// Its name (openpi's PyTorch key where openpi has the tensor, `quovla.*` otherwise).
    pub name: String,
    /// Its shape.
    pub shape: Vec<usize>,
    /// Its fresh value.
    pub init: Init,
}

#[derive(Default)]
struct Specs(Vec<ParamSpec>);

impl Specs {
    fn add(&mut self, name: String, shape: &[usize], init: Init) {
        self.0.push(ParamSpec {
            name,
            shape: shape.to_vec(),
            init,
        });
    }

    fn linear(&mut self, prefix: &str, fan_in: usize, fan_out: usize, bias: bool) {
        // Normal(0, 1/√fan_in): unit-variance outputs for unit-variance inputs.
        let std = 1.0 / (fan_in as f64).sqrt();
        self.add(
            format!("{prefix}.weight"),
            &[fan_out, fan_in],
            Init::Normal(std),
        );
        if bias {
            self.add(format!("{prefix}.bias"), &[fan_out], Init::Zeros);
        }
    }

    fn layer_norm(&mut self, prefix: &str, width: usize) {
        self.add(format!("{prefix}.weight"), &[width], Init::Ones);
        self.add(format!("{prefix}.bias"), &[width], Init::Zeros);
    }

    fn set_init(&mut self, name: &str, init: Init) {
        if let Some(s) = self.0.iter_mut().find(|s| s.name == name) {
            s.init = init;
        }
    }
}

/// One Gemma decoder layer; `cond` = Some(width of the conditioning) for adaRMS norms.
fn gemma_layer(s: &mut Specs, p: &str, g: &GemmaConfig, cond: Option<usize>) {
    let q = g.heads * g.head_dim;
    let kv = g.kv_heads * g.head_dim;
    s.linear(&format!("{p}.self_attn.q_proj"), g.width, q, false);
    s.linear(&format!("{p}.self_attn.k_proj"), g.width, kv, false);
    s.linear(&format!("{p}.self_attn.v_proj"), g.width, kv, false);
    s.linear(&format!("{p}.self_attn.o_proj"), q, g.width, false);
    s.linear(&format!("{p}.mlp.gate_proj"), g.width, g.mlp, false);
    s.linear(&format!("{p}.mlp.up_proj"), g.width, g.mlp, false);
    s.linear(&format!("{p}.mlp.down_proj"), g.mlp, g.width, false);
    for norm in ["input_layernorm", "post_attention_layernorm"] {
        match cond {
            // openpi initializes the modulation to zero: scale = shift = gate = 0, so each
            // expert layer starts as the identity.
            Some(c) => {
                s.linear(&format!("{p}.{norm}.dense"), c, 3 * g.width, true);
                s.set_init(&format!("{p}.{norm}.dense.weight"), Init::Zeros);
            }
            None => s.add(format!("{p}.{norm}.weight"), &[g.width], Init::Zeros),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pi05_parameter_count_matches_openpi() {
        let c = ModelConfig::pi05().param_count();
        // openpi's π0.5 PyTorch checkpoint, by part (millions, one decimal).
        // SigLIP So400m/14 without its pooling head: 412.4 M.
        assert_eq!(c.vision, 412_442_352);
        // 1152 → 2048 with bias: 2.4 M.
        assert_eq!(c.projector, 2_361_344);
        // 257 152 × 2048 = 526.65 M (the "526.7 M").
        assert_eq!(c.token_embedding, 526_647_296);
        // 18 × (attention 9 437 184 + GeGLU 100 663 296 + two norms) + final norm: 1981.9 M.
        assert_eq!(c.gemma, 1_981_884_416);
        assert_eq!(c.expert, 311_427_072); // 18 × (attention 4 718 592 + MLP 12 582 912)
                                           // Two adaRMS dense layers per expert layer plus the final norm's: 1024 → 3·1024.
        assert_eq!(c.expert_adarms, 37 * (1024 * 3072 + 3072));
        assert_eq!(c.expert_prefix, 0, "the default per-layer route has none");
        let mut f = ModelConfig::pi05();
        f.quotient.route = QuotientRoute::Final;
        assert_eq!(f.param_count().expert_prefix, 18 * 2 * 2048 * 256);
        assert_eq!(
            c.action_heads,
            (32 * 1024 + 1024) + (1024 * 32 + 32) + 2 * (1024 * 1024 + 1024)
        );
    }

    #[test]
    fn tiny_has_a_few_million_parameters_and_checks() {
        let t = ModelConfig::tiny();
        t.check().expect("tiny is consistent");
        ModelConfig::pi05().check().expect("pi05 is consistent");
        let n = t.param_count().total();
        assert!((1_000_000..10_000_000).contains(&n), "{n}");
        let specs = t.param_specs();
        let mut names: Vec<&str> = specs.iter().map(|s| s.name.as_str()).collect();
        names.dedup();
        assert_eq!(names.len(), specs.len(), "parameter names are unique");
    }

    #[test]
    fn ablations_change_the_parameter_list() {
        let mut t = ModelConfig::tiny();
        t.quotient.ste = Ste::Standard;
        assert!(!t
            .param_specs()
            .iter()
            .any(|s| s.name == "quovla.quotient.alpha"));
        t.quotient.enabled = false;
        assert!(!t
            .param_specs()
            .iter()
            .any(|s| s.name.starts_with("quovla.quotient.")));
        let mut six = ModelConfig::tiny();
        six.quotient.layers = 6;
        assert!(six
            .param_specs()
            .iter()
            .any(|s| s.name.starts_with("quovla.quotient.layers.5.")));
        t.quotient.heads = 3;
        t.quotient.enabled = true;
        assert!(t.check().is_err());
    }
}
