//! The train config: TOML, described by `schemas/train.schema.json`. Every key but `dataset`
//! has a default; unknown keys are errors (`deny_unknown_fields` everywhere), and errors name
//! the key path and its line. Relative paths are relative to the working directory.
//!
//! ```toml
//! dataset = "out/fixtures-chunks"   # a chunk dataset (docs/chunk-dataset.md)
//! preset = "tiny"
//! steps = 300
//! [optimizer]
//! lr = 2e-3
//! [schedule]
//! warmup_steps = 50
//! decay_steps = 300
//! decay_lr = 2e-4
//! ```

use std::path::{Path, PathBuf};

use quovla_config::toml_location::{locate, parse_error};
use serde::{Deserialize, Serialize};

/// Why a config could not be loaded: the convert config's error type (file, line, key path).
pub use quovla_config::ConfigError;

/// Model size.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Preset {
    /// A few million parameters; trains on the CPU in minutes (the demo, the tests).
    #[default]
    Tiny,
    /// π0.5's real sizes (DESIGN §7), loading weights from `weights`.
    Pi05,
}

impl Preset {
    /// The image side the preset's vision tower takes: 224 for `pi05` (SigLIP So400m/14),
    /// 64 for `tiny` (the fixtures' camera size).
    pub fn image_size(self) -> u32 {
        match self {
            Preset::Tiny => 64,
            Preset::Pi05 => 224,
        }
    }
}

/// How the prompt is built (DESIGN §7).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PromptFormat {
    /// `"Task: {prompt}, State: {bins};\nAction: "` with the normalized state in 256 bins.
    #[default]
    Pi05,
    /// The task prompt alone (openpi's LIBERO setting).
    Plain,
}

/// The number format of the linear layers' matrix products (DESIGN §21 "bf16").
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    /// Everything in f32.
    #[default]
    F32,
    /// bf16 operands and results, f32 accumulation (a GPU's tensor cores; the CPU computes
    /// the same numbers); weights, gradients and AdamW stay f32.
    Bf16,
}

/// The straight-through estimator of the quantizer (DESIGN §6).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Ste {
    /// `g = g_min + (1 − g_min)·σ(α)` scales the gradient into the quantizer input.
    #[default]
    Gated,
    /// `g ≡ 1`.
    Standard,
}

fn default_output() -> PathBuf {
    PathBuf::from("runs/quovla")
}
fn default_steps() -> u64 {
    30_000
}
fn default_batch_size() -> usize {
    32
}
fn default_seed() -> u64 {
    42
}
fn default_log_every() -> u64 {
    100
}
fn default_sample_steps() -> usize {
    10
}

/// The whole train config (DESIGN §6–7).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    /// The chunk dataset folder (required).
    pub dataset: PathBuf,
    /// The run folder; checkpoints go to `<output>/checkpoints/` (default `runs/quovla`).
    #[serde(default = "default_output")]
    pub output: PathBuf,
    /// `tiny` (default) or `pi05`.
    #[serde(default)]
    pub preset: Preset,
    /// A local folder with pretrained weights (and the tokenizer for `pi05`); none: random
    /// initialization.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub weights: Option<PathBuf>,
    /// The folder holding `tokenizer.json` for `pi05` when it is not `weights` (a `pi05`
    /// model trained from random weights still tokenizes its prompts).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tokenizer: Option<PathBuf>,
    /// Optimizer steps (default 30000).
    #[serde(default = "default_steps")]
    pub steps: u64,
    /// Samples per step (default 32).
    #[serde(default = "default_batch_size")]
    pub batch_size: usize,
    /// Seed of initialization, data order, augmentation and noise (default 42).
    #[serde(default = "default_seed")]
    pub seed: u64,
    /// Chunk-dataset cameras in the model's image-slot order (`main` or
    /// `observation.images.main`); default: every camera of `chunk_info.json`, in its order.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cameras: Option<Vec<String>>,
    /// `pi05` (default) or `plain`.
    #[serde(default)]
    pub prompt_format: PromptFormat,
    /// Also condition the action expert on the normalized state: a learned projection
    /// (`quovla.state_proj`, fresh even with pretrained weights) added to the time
    /// conditioning of every adaRMS; default false (π0.5 reads the state from the prompt's
    /// bins only).
    #[serde(default)]
    pub state_cond: bool,
    /// Parameter-name prefixes left untrained (openpi's freeze filter), e.g. the vision tower
    /// `paligemma_with_expert.paligemma.model.vision_tower.`; each must match a parameter.
    /// `"vision"` names the vision tower and `"vlm"` the whole VLM (PaliGemma: vision tower,
    /// projector, Gemma; the expert, the quotient block and the action heads train). With the
    /// whole VLM frozen, the backward pass skips it.
    #[serde(default)]
    pub freeze: Vec<String>,
    /// Prompt tokens per sample (padded or cut); default: the preset's (tiny 96, pi05 200).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_token_len: Option<usize>,
    /// LoRA adapters of rank `rank` on the VLM's Gemma projections; the rest of the VLM is
    /// then frozen (the expert, quotient block and action heads train as usual). Sampling
    /// and serving merge the adapters into the weights.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lora: Option<LoraSettings>,
    /// Activation checkpointing: the vision tower's and the VLM's layers keep only their
    /// inputs and outputs, and run again in the backward pass (less memory for about one
    /// more forward pass of them per step); default false.
    #[serde(default)]
    pub activation_checkpointing: bool,
    /// `f32` (default) or `bf16`: the linear layers' matrix products in bf16 with f32
    /// accumulation; weights, gradients and optimizer state stay f32.
    #[serde(default)]
    pub precision: Precision,
    /// The quotient block.
    #[serde(default)]
    pub quotient: QuotientConfig,
    /// The dual-branch objective.
    #[serde(default)]
    pub objective: ObjectiveConfig,
    /// AdamW.
    #[serde(default)]
    pub optimizer: OptimizerConfig,
    /// Learning-rate schedule.
    #[serde(default)]
    pub schedule: ScheduleConfig,
    /// Image augmentation.
    #[serde(default)]
    pub augment: AugmentConfig,
    /// Data loading.
    #[serde(default)]
    pub loader: LoaderConfig,
    /// Checkpoints.
    #[serde(default)]
    pub checkpoint: CheckpointConfig,
    /// Validation loss.
    #[serde(default)]
    pub validation: ValidationConfig,
    /// Log the training loss every this many steps (default 100).
    #[serde(default = "default_log_every")]
    pub log_every: u64,
    /// Euler steps when sampling actions (default 10).
    #[serde(default = "default_sample_steps")]
    pub sample_steps: usize,
    /// Square image side fed to the model; default: the preset's ([`Preset::image_size`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub image_size: Option<u32>,
    /// Vision patch side in pixels; default: the preset's (tiny 8, pi05 14). `image_size`
    /// must be a multiple of it. Tiny's 16 gives 16 tokens per 64-pixel image instead of 64.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub patch_size: Option<u32>,
    /// Feed the padded action dims of `x_τ` to the expert as zeros instead of noise
    /// (default false: openpi feeds the noise, and pretrained weights expect it).
    #[serde(default)]
    pub zero_action_padding: bool,
}

/// `[quotient]`: the quantized quotient block (DESIGN §6).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct QuotientConfig {
    /// Off: `H̃ = H`, no raw branch (the "no quantization" ablation). Default true.
    pub enabled: bool,
    /// Which prefix states the block quantizes: `per_layer` (default; every VLM layer's
    /// input, read through that layer's own key/value projections) or `final` (the final
    /// prefix, read through the expert's own projections). DESIGN §15.
    pub route: quovla_model::QuotientRoute,
    /// Layers `L_q` (default 1).
    pub layers: usize,
    /// Attention heads (default 8).
    pub heads: usize,
    /// Quantizer bits `b`, 2 to 16 (default 8).
    pub bits: u32,
    /// `gated` (default) or `standard`.
    pub ste: Ste,
    /// Lower bound of the gate (default 0.1).
    pub g_min: f64,
    /// Initial gate logit α (default 0).
    pub alpha_init: f64,
}

impl Default for QuotientConfig {
    fn default() -> Self {
        QuotientConfig {
            enabled: true,
            route: quovla_model::QuotientRoute::PerLayer,
            layers: 1,
            heads: 8,
            bits: 8,
            ste: Ste::Gated,
            g_min: 0.1,
            alpha_init: 0.0,
        }
    }
}

/// `[objective]`: `L = L_q + λ_tc · L_tc` (DESIGN §6), the model's own objective config.
pub use quovla_model::ObjectiveConfig;

/// `[optimizer]`: AdamW with global-norm clipping (openpi's defaults but weight decay).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OptimizerConfig {
    /// Peak learning rate (default 2.5e-5).
    pub lr: f64,
    /// β1 (default 0.9).
    pub beta1: f64,
    /// β2 (default 0.95).
    pub beta2: f64,
    /// ε (default 1e-8).
    pub eps: f64,
    /// Decoupled weight decay (default 0.01).
    pub weight_decay: f64,
    /// Global gradient-norm limit (default 1).
    pub clip_norm: f64,
    /// Learning-rate multiplier of the quotient gate's logit α (default 1). Under Adam an
    /// update of α is at most about the learning rate, so over the pi05 schedule (2.5e-5)
    /// the gate barely moves at 1; DESIGN §15 "Switches that switch".
    pub alpha_lr_scale: f64,
}

impl Default for OptimizerConfig {
    fn default() -> Self {
        OptimizerConfig {
            alpha_lr_scale: 1.0,
            lr: 2.5e-5,
            beta1: 0.9,
            beta2: 0.95,
            eps: 1e-8,
            weight_decay: 0.01,
            clip_norm: 1.0,
        }
    }
}

/// `[schedule]`: openpi's `CosineDecaySchedule` (see [`crate::schedule`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ScheduleConfig {
    /// Linear warmup steps (default 1000).
    pub warmup_steps: u64,
    /// Step at which the cosine reaches `decay_lr`, warmup included (default 30000).
    pub decay_steps: u64,
    /// Final learning rate (default 2.5e-6).
    pub decay_lr: f64,
}

impl Default for ScheduleConfig {
    fn default() -> Self {
        ScheduleConfig {
            warmup_steps: 1000,
            decay_steps: 30_000,
            decay_lr: 2.5e-6,
        }
    }
}

/// `[augment]`: openpi's training augmentation (see [`crate::loader`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AugmentConfig {
    /// Augment training batches (default true; validation is never augmented).
    pub enabled: bool,
    /// Cameras that get colour jitter only (no crop, no rotation); default: every camera
    /// whose name contains `wrist`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub wrist: Option<Vec<String>>,
    /// Crop side as a fraction of the image side (default 0.95).
    pub crop_scale: f64,
    /// Rotation drawn from ±this many degrees (default 5).
    pub rotate_deg: f64,
    /// Brightness factor drawn from `1 ± brightness` (default 0.3).
    pub brightness: f64,
    /// Contrast factor drawn from `1 ± contrast` (default 0.4).
    pub contrast: f64,
    /// Saturation factor drawn from `1 ± saturation` (default 0.5).
    pub saturation: f64,
}

impl Default for AugmentConfig {
    fn default() -> Self {
        AugmentConfig {
            enabled: true,
            wrist: None,
            crop_scale: 0.95,
            rotate_deg: 5.0,
            brightness: 0.3,
            contrast: 0.4,
            saturation: 0.5,
        }
    }
}

impl AugmentConfig {
    /// Whether `camera` (a column name or a short name) is a wrist camera: listed in `wrist`,
    /// or, without a list, its name contains `wrist`.
    pub fn is_wrist(&self, camera: &str) -> bool {
        let short = short_camera_name(camera);
        match &self.wrist {
            Some(list) => list.iter().any(|w| short_camera_name(w) == short),
            None => short.contains("wrist"),
        }
    }
}

/// `main` for `observation.images.main`; other names unchanged.
pub fn short_camera_name(name: &str) -> &str {
    name.strip_prefix(quovla_dataset::IMAGE_KEY_PREFIX)
        .unwrap_or(name)
}

/// `[loader]`: how batches are read.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LoaderConfig {
    /// Rows shuffled together: whole row groups (episodes) are taken in a shuffled order until
    /// this many rows are held, then those rows are shuffled (default 4096).
    pub shuffle_buffer: usize,
    /// Batches prepared ahead by the prefetch thread (default 2).
    pub prefetch: usize,
}

impl Default for LoaderConfig {
    fn default() -> Self {
        LoaderConfig {
            shuffle_buffer: 4096,
            prefetch: 2,
        }
    }
}

/// `[checkpoint]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CheckpointConfig {
    /// Save every this many steps, and at the last step (default 1000).
    pub every: u64,
    /// Keep the newest this many checkpoints (default 3).
    pub keep: usize,
}

impl Default for CheckpointConfig {
    fn default() -> Self {
        CheckpointConfig {
            every: 1000,
            keep: 3,
        }
    }
}

/// `[lora]`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LoraSettings {
    /// The adapters' rank (1 to 1024).
    pub rank: usize,
    /// The update is `(alpha / rank) · B·A`; default `alpha = rank` (openpi's).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub alpha: Option<f64>,
}

impl LoraSettings {
    /// The model's form.
    pub fn model(&self) -> quovla_model::config::LoraConfig {
        quovla_model::config::LoraConfig {
            rank: self.rank,
            alpha: self.alpha.unwrap_or(self.rank as f64),
        }
    }
}

/// The VLM's parameters (PaliGemma) share this prefix.
pub const VLM_PREFIX: &str = "paligemma_with_expert.paligemma.";

/// The vision tower's parameters share this prefix.
pub const VISION_PREFIX: &str = "paligemma_with_expert.paligemma.model.vision_tower.";

/// The prefix a `freeze` alias stands for: `"vision"`, `"vlm"`.
pub fn freeze_alias(name: &str) -> Option<&'static str> {
    match name {
        "vision" => Some(VISION_PREFIX),
        "vlm" => Some(VLM_PREFIX),
        _ => None,
    }
}

/// `[validation]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ValidationConfig {
    /// Compute the validation loss every this many steps and at the last step (default
    /// 1000); 0 turns validation off (a train-on-everything run).
    pub every: u64,
    /// Over at most this many batches of the validation split (default 10).
    pub batches: usize,
}

impl Default for ValidationConfig {
    fn default() -> Self {
        ValidationConfig {
            every: 1000,
            batches: 10,
        }
    }
}

impl TrainConfig {
    /// Parses and validates TOML text; `source_name` is what errors call it (a path).
    pub fn from_toml_str(text: &str, source_name: &str) -> Result<TrainConfig, ConfigError> {
        let config: TrainConfig =
            toml::from_str(text).map_err(|e| parse_error(text, source_name, &e))?;
        config
            .check()
            .map_err(|(key, message)| ConfigError::Invalid {
                source_name: source_name.to_owned(),
                line: locate(text, &key),
                key,
                message,
            })?;
        Ok(config)
    }

    /// Reads and validates a TOML file.
    pub fn load(path: &Path) -> Result<TrainConfig, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Io {
            path: path.to_path_buf(),
            cause: source,
        })?;
        Self::from_toml_str(&text, &path.display().to_string())
    }

    /// Validates a config built in code (errors carry no line).
    pub fn validate(&self) -> Result<(), ConfigError> {
        self.check().map_err(|(key, message)| ConfigError::Invalid {
            source_name: "<config>".into(),
            line: 0,
            key,
            message,
        })
    }

    /// The config as TOML, every default written out (what a checkpoint stores as
    /// `train.toml`; [`TrainConfig::from_toml_str`] reads it back to an equal config).
    pub fn to_toml(&self) -> String {
        // Every field serializes (paths as UTF-8 strings; a non-UTF-8 path is lossy).
        toml::to_string(self).unwrap_or_else(|e| format!("# not serializable: {e}\n"))
    }

    /// The image side fed to the model: `image_size`, else the preset's.
    pub fn image_size(&self) -> u32 {
        self.image_size.unwrap_or_else(|| self.preset.image_size())
    }

    /// `<output>/checkpoints`.
    pub fn checkpoints_dir(&self) -> PathBuf {
        self.output.join(crate::checkpoint::CHECKPOINTS_DIR)
    }

    fn check(&self) -> Result<(), Invalid> {
        if let Some(l) = &self.lora {
            if !(1..=1024).contains(&l.rank) {
                return Err(invalid(
                    "lora.rank",
                    format!("{}: expected 1 to 1024", l.rank),
                ));
            }
            if l.alpha.is_some_and(|a| !(a.is_finite() && a > 0.0)) {
                return Err(invalid("lora.alpha", "expected a positive number"));
            }
        }
        if self.dataset.as_os_str().is_empty() {
            return Err(invalid("dataset", "must name a chunk dataset folder"));
        }
        if self.output.as_os_str().is_empty() {
            return Err(invalid("output", "must name a run folder"));
        }
        at_least("steps", self.steps, 1)?;
        at_least("batch_size", self.batch_size as u64, 1)?;
        at_least("log_every", self.log_every, 1)?;
        at_least("sample_steps", self.sample_steps as u64, 1)?;
        if let Some(s) = self.image_size {
            if !(1..=4096).contains(&s) {
                return Err(invalid("image_size", format!("{s}: expected 1 to 4096")));
            }
        }
        if let Some(p) = self.patch_size {
            let side = self.image_size();
            if p == 0 || !side.is_multiple_of(p) {
                return Err(invalid(
                    "patch_size",
                    format!("{p}: expected a divisor of the image side {side}"),
                ));
            }
        }
        if let Some(cams) = &self.cameras {
            check_names("cameras", cams)?;
        }
        for (i, prefix) in self.freeze.iter().enumerate() {
            if prefix.trim().is_empty() {
                return Err(invalid(
                    format!("freeze[{i}]"),
                    "a prefix must not be empty",
                ));
            }
        }
        if let Some(n) = self.max_token_len {
            if !(1..=4096).contains(&n) {
                return Err(invalid("max_token_len", format!("{n}: expected 1 to 4096")));
            }
        }

        let q = &self.quotient;
        at_least("quotient.layers", q.layers as u64, 1)?;
        at_least("quotient.heads", q.heads as u64, 1)?;
        if !(2..=16).contains(&q.bits) {
            return Err(invalid(
                "quotient.bits",
                format!("{}: expected 2 to 16", q.bits),
            ));
        }
        range("quotient.g_min", q.g_min, 0.0, 1.0, true)?;
        finite("quotient.alpha_init", q.alpha_init)?;

        let o = &self.objective;
        if !q.enabled && o.dual_branch {
            return Err(invalid(
                "objective.dual_branch",
                "must be false when quotient.enabled is false: without the quotient block the raw \
                 branch is the trained branch (the no-quantization ablation turns both off)",
            ));
        }
        non_negative("objective.lambda_tc", o.lambda_tc)?;
        non_negative("objective.lambda1", o.lambda1)?;
        non_negative("objective.lambda2", o.lambda2)?;
        positive("objective.std_eps", o.std_eps)?;

        let p = &self.optimizer;
        positive("optimizer.lr", p.lr)?;
        positive("optimizer.alpha_lr_scale", p.alpha_lr_scale)?;
        range("optimizer.beta1", p.beta1, 0.0, 1.0, false)?;
        range("optimizer.beta2", p.beta2, 0.0, 1.0, false)?;
        positive("optimizer.eps", p.eps)?;
        non_negative("optimizer.weight_decay", p.weight_decay)?;
        positive("optimizer.clip_norm", p.clip_norm)?;

        let s = &self.schedule;
        if s.decay_steps <= s.warmup_steps {
            return Err(invalid(
                "schedule.decay_steps",
                format!(
                    "{} must be greater than schedule.warmup_steps ({}): decay_steps counts the warmup",
                    s.decay_steps, s.warmup_steps
                ),
            ));
        }
        non_negative("schedule.decay_lr", s.decay_lr)?;
        if s.decay_lr > p.lr {
            return Err(invalid(
                "schedule.decay_lr",
                format!("{} is above optimizer.lr ({})", s.decay_lr, p.lr),
            ));
        }

        let a = &self.augment;
        if let Some(w) = &a.wrist {
            check_names("augment.wrist", w)?;
        }
        if !(a.crop_scale > 0.0 && a.crop_scale <= 1.0) {
            return Err(invalid(
                "augment.crop_scale",
                format!("{}: expected a fraction in (0, 1]", a.crop_scale),
            ));
        }
        range("augment.rotate_deg", a.rotate_deg, 0.0, 180.0, true)?;
        range("augment.brightness", a.brightness, 0.0, 1.0, true)?;
        range("augment.contrast", a.contrast, 0.0, 1.0, true)?;
        range("augment.saturation", a.saturation, 0.0, 1.0, true)?;

        at_least(
            "loader.shuffle_buffer",
            self.loader.shuffle_buffer as u64,
            1,
        )?;
        if !(1..=64).contains(&self.loader.prefetch) {
            return Err(invalid(
                "loader.prefetch",
                format!("{}: expected 1 to 64 batches", self.loader.prefetch),
            ));
        }
        at_least("checkpoint.every", self.checkpoint.every, 1)?;
        at_least("checkpoint.keep", self.checkpoint.keep as u64, 1)?;
        at_least("validation.batches", self.validation.batches as u64, 1)?;
        Ok(())
    }
}

type Invalid = (String, String);

fn invalid(key: impl Into<String>, message: impl Into<String>) -> Invalid {
    (key.into(), message.into())
}

fn at_least(key: &str, v: u64, min: u64) -> Result<(), Invalid> {
    if v < min {
        return Err(invalid(key, format!("{v}: expected at least {min}")));
    }
    Ok(())
}

fn finite(key: &str, v: f64) -> Result<(), Invalid> {
    if !v.is_finite() {
        return Err(invalid(key, format!("{v} is not a finite number")));
    }
    Ok(())
}

fn positive(key: &str, v: f64) -> Result<(), Invalid> {
    if !(v.is_finite() && v > 0.0) {
        return Err(invalid(key, format!("{v}: expected a number > 0")));
    }
    Ok(())
}

fn non_negative(key: &str, v: f64) -> Result<(), Invalid> {
    if !(v.is_finite() && v >= 0.0) {
        return Err(invalid(key, format!("{v}: expected a number ≥ 0")));
    }
    Ok(())
}

/// `lo ≤ v < hi`, or `lo ≤ v ≤ hi` with `hi_inclusive`.
fn range(key: &str, v: f64, lo: f64, hi: f64, hi_inclusive: bool) -> Result<(), Invalid> {
    let ok = v.is_finite() && v >= lo && if hi_inclusive { v <= hi } else { v < hi };
    if !ok {
        let close = if hi_inclusive { ']' } else { ')' };
        return Err(invalid(key, format!("{v}: expected [{lo}, {hi}{close}")));
    }
    Ok(())
}

fn check_names(key: &str, names: &[String]) -> Result<(), Invalid> {
    for (i, n) in names.iter().enumerate() {
        if n.trim().is_empty() {
            return Err(invalid(
                format!("{key}[{i}]"),
                "a camera name must not be empty",
            ));
        }
        if names[..i]
            .iter()
            .any(|m| short_camera_name(m) == short_camera_name(n))
        {
            return Err(invalid(
                format!("{key}[{i}]"),
                format!("{n:?} is listed twice"),
            ));
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    fn parse(text: &str) -> Result<TrainConfig, ConfigError> {
        TrainConfig::from_toml_str(text, "t.toml")
    }

    #[test]
    fn defaults_fill_everything_but_dataset() {
        let c = parse("dataset = \"d\"\n").unwrap();
        assert_eq!(c.dataset, PathBuf::from("d"));
        assert_eq!(c.output, PathBuf::from("runs/quovla"));
        assert_eq!(c.preset, Preset::Tiny);
        assert_eq!((c.steps, c.batch_size, c.seed), (30_000, 32, 42));
        assert_eq!(c.quotient, QuotientConfig::default());
        assert_eq!(c.quotient.bits, 8);
        assert_eq!(c.quotient.g_min, 0.1);
        assert_eq!(c.objective.lambda_tc, 0.3);
        assert_eq!(c.optimizer.lr, 2.5e-5);
        assert_eq!(c.optimizer.beta2, 0.95);
        assert_eq!(c.optimizer.weight_decay, 0.01);
        assert_eq!(c.schedule.warmup_steps, 1000);
        assert_eq!(c.schedule.decay_lr, 2.5e-6);
        assert_eq!(c.augment.crop_scale, 0.95);
        assert_eq!(c.sample_steps, 10);
        assert_eq!(c.image_size(), 64);
        let p = parse("dataset = \"d\"\npreset = \"pi05\"\n").unwrap();
        assert_eq!(p.image_size(), 224);
        let o = parse("dataset = \"d\"\npreset = \"pi05\"\nimage_size = 112\n").unwrap();
        assert_eq!(o.image_size(), 112);
    }

    #[test]
    fn the_patch_size_must_divide_the_image_side() {
        let ok = parse("dataset = \"d\"\npatch_size = 16\nzero_action_padding = true\n").unwrap();
        assert_eq!(ok.patch_size, Some(16));
        assert!(ok.zero_action_padding);
        let e = parse("dataset = \"d\"\npatch_size = 24\n")
            .unwrap_err()
            .to_string();
        assert!(e.contains("patch_size") && e.contains("64"), "{e}");
        for bad in ["\"big\"", "0.0", "-1.0"] {
            let e = parse(&format!("dataset = \"d\"\n[objective]\nstd_eps = {bad}\n"))
                .unwrap_err()
                .to_string();
            assert!(e.contains("std_eps"), "{bad}: {e}");
        }
    }

    #[test]
    fn missing_dataset_and_unknown_keys_are_errors() {
        let e = parse("steps = 3\n").unwrap_err().to_string();
        assert!(e.contains("dataset"), "{e}");
        let e = parse("dataset = \"d\"\n\n[quotient]\nbitz = 4\n")
            .unwrap_err()
            .to_string();
        assert!(e.starts_with("t.toml:4:"), "{e}");
        assert!(e.contains("bitz"), "{e}");
        let e = parse("dataset = \"d\"\n[optimizer]\nlr = \"fast\"\n")
            .unwrap_err()
            .to_string();
        assert!(e.starts_with("t.toml:3:"), "{e}");
        assert!(e.contains("`optimizer.lr`"), "{e}");
    }

    #[test]
    fn invalid_values_name_the_key_and_line() {
        let cases = [
            ("[quotient]\nbits = 1\n", "quotient.bits", 3),
            ("[quotient]\nbits = 17\n", "quotient.bits", 3),
            ("[quotient]\nlayers = 0\n", "quotient.layers", 3),
            ("[optimizer]\nlr = 0.0\n", "optimizer.lr", 3),
            ("[optimizer]\nbeta2 = 1.0\n", "optimizer.beta2", 3),
            (
                "[schedule]\nwarmup_steps = 10\ndecay_steps = 10\n",
                "schedule.decay_steps",
                4,
            ),
            ("[augment]\ncrop_scale = 1.5\n", "augment.crop_scale", 3),
            (
                "cameras = [\"a\", \"observation.images.a\"]\n",
                "cameras[1]",
                2,
            ),
            ("batch_size = 0\n", "batch_size", 2),
            ("[checkpoint]\nkeep = 0\n", "checkpoint.keep", 3),
        ];
        for (body, key, line) in cases {
            let text = format!("dataset = \"d\"\n{body}");
            match parse(&text) {
                Err(ConfigError::Invalid {
                    key: k, line: l, ..
                }) => {
                    assert_eq!((k.as_str(), l), (key, line), "{body}")
                }
                other => panic!("{body}: {other:?}"),
            }
        }
        // A default inconsistent with a set value: no line of its own, so the table's.
        let e = parse("dataset = \"d\"\n[optimizer]\nlr = 1e-6\n").unwrap_err();
        assert!(e.to_string().contains("schedule.decay_lr"), "{e}");
    }

    #[test]
    fn wrist_rule() {
        let a = AugmentConfig::default();
        assert!(a.is_wrist("observation.images.left_wrist"));
        assert!(!a.is_wrist("observation.images.main"));
        let b = AugmentConfig {
            wrist: Some(vec!["hand".into()]),
            ..AugmentConfig::default()
        };
        assert!(b.is_wrist("observation.images.hand"));
        assert!(!b.is_wrist("observation.images.wrist"));
    }

    #[test]
    fn to_toml_round_trips() {
        let c = parse(
            "dataset = \"d\"\ncameras = [\"main\"]\nweights = \"w\"\n[augment]\nwrist = []\n",
        )
        .unwrap();
        let again = parse(&c.to_toml()).unwrap();
        assert_eq!(c, again);
        let d = parse("dataset = \"d\"\n").unwrap();
        assert_eq!(parse(&d.to_toml()).unwrap(), d);
    }
}
