//! The memory plan (`quovla train --plan`, and printed at the start of every run): bytes of
//! parameters, gradients and optimizer state per part of the model, the activations of one
//! step, what the loader holds, and the largest batch that fits a device's memory.
//!
//! Parameters, gradients and AdamW's moments are counted from the parameter shapes (nothing
//! is allocated). Activations are measured, not modelled: [`probe_activations`] runs one
//! forward and backward pass of the same model cut to one and two layers per stack at batch
//! 1 and 2 on the CPU, and reads the heap's peak from [`CountingAlloc`] (which the binary
//! installs as its global allocator). Every layer of a stack is the same shape, and a step's
//! activations are linear in the batch, so four probes give the whole model at any batch.

use std::alloc::{GlobalAlloc, Layout, System};
use std::collections::BTreeSet;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};

use candle_core::{Device, Tensor};
use quovla_model::config::{ModelConfig, ParamPart};
use quovla_model::{
    Execution, FlowNoise, ObjectiveConfig, PrefixInput, QuoVla, Rng, Tokens, TrainInput,
};
use serde::Serialize;

use crate::config::{freeze_alias, TrainConfig, VISION_PREFIX, VLM_PREFIX};
use crate::error::{Error, Result};

/// Bytes of one f32.
const F32: u64 = 4;

/// Heap bytes in use now and at the peak since [`CountingAlloc::reset_peak`].
static LIVE: AtomicU64 = AtomicU64::new(0);
static PEAK: AtomicU64 = AtomicU64::new(0);
/// Set by the first allocation through [`CountingAlloc`]: the counts mean something.
static COUNTING: AtomicBool = AtomicBool::new(false);

/// The system allocator, counting the bytes it hands out. Install it in a binary with
/// `#[global_allocator] static A: CountingAlloc = CountingAlloc;` to give the plan its
/// measured activations (two relaxed atomic additions per allocation).
pub struct CountingAlloc;

impl CountingAlloc {
    /// Whether this process allocates through it.
    pub fn installed() -> bool {
        COUNTING.load(Ordering::Relaxed)
    }

    /// Heap bytes in use.
    pub fn live() -> u64 {
        LIVE.load(Ordering::Relaxed)
    }

    /// The most heap bytes in use since the last [`reset_peak`](Self::reset_peak).
    pub fn peak() -> u64 {
        PEAK.load(Ordering::Relaxed)
    }

    /// Starts a new peak at what is in use now.
    pub fn reset_peak() {
        PEAK.store(LIVE.load(Ordering::Relaxed), Ordering::Relaxed);
    }

    fn add(size: usize) {
        let now = LIVE.fetch_add(size as u64, Ordering::Relaxed) + size as u64;
        // A read first: the peak's cache line is written only when it moves.
        if now > PEAK.load(Ordering::Relaxed) {
            PEAK.fetch_max(now, Ordering::Relaxed);
        }
    }

    fn sub(size: usize) {
        LIVE.fetch_sub(size as u64, Ordering::Relaxed);
    }
}

// The only unsafe code of the crate: `GlobalAlloc` is an unsafe trait. Every call is passed
// to the system allocator unchanged; only the byte counts are added.
#[allow(unsafe_code)]
unsafe impl GlobalAlloc for CountingAlloc {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        COUNTING.store(true, Ordering::Relaxed);
        // SAFETY: forwarded with the caller's layout, as `GlobalAlloc::alloc` requires.
        let p = unsafe { System.alloc(layout) };
        if !p.is_null() {
            Self::add(layout.size());
        }
        p
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        COUNTING.store(true, Ordering::Relaxed);
        // SAFETY: as `alloc`.
        let p = unsafe { System.alloc_zeroed(layout) };
        if !p.is_null() {
            Self::add(layout.size());
        }
        p
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: `ptr` came from this allocator (hence from `System`) with `layout`.
        unsafe { System.dealloc(ptr, layout) };
        Self::sub(layout.size());
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        // SAFETY: `ptr`/`layout` came from this allocator; `new_size` is the caller's.
        let p = unsafe { System.realloc(ptr, layout, new_size) };
        if !p.is_null() {
            Self::sub(layout.size());
            Self::add(new_size);
        }
        p
    }
}

/// Which parameters a run trains, and which get a gradient at all.
#[derive(Debug, Clone, Default)]
pub struct Trained {
    /// Parameters AdamW leaves alone: `freeze`, the image-only parts without cameras, and
    /// what no gradient reaches (π0.5's last VLM layer after its keys/values).
    pub frozen: Vec<String>,
    /// Every VLM parameter is frozen: the VLM's outputs are cut from the graph, the backward
    /// pass skips it.
    pub vlm_frozen: bool,
}

/// The frozen parameters of a run of `config` on a model of `model` with or without
/// cameras; errors name a `freeze` entry that matches nothing.
pub fn trained_parts(config: &TrainConfig, model: &ModelConfig, cameras: bool) -> Result<Trained> {
    let names: Vec<String> = model.param_specs().into_iter().map(|s| s.name).collect();
    let under = |prefix: &str| -> Vec<String> {
        names
            .iter()
            .filter(|n| n.starts_with(prefix))
            .cloned()
            .collect()
    };
    let mut frozen = Vec::new();
    for entry in &config.freeze {
        let prefix = freeze_alias(entry).unwrap_or(entry);
        let matched = under(prefix);
        if matched.is_empty() {
            return Err(Error::Options(format!(
                "freeze: {entry:?} matches no parameter of this model"
            )));
        }
        frozen.extend(matched);
    }
    if model.lora.is_some() {
        // LoRA trains the adapters of the VLM and nothing else of it.
        frozen.extend(
            under(VLM_PREFIX)
                .into_iter()
                .filter(|n| !n.contains(".lora_A.") && !n.contains(".lora_B.")),
        );
    }
    if !cameras {
        // `cameras = []` (state and prompt only): the vision tower and the projector have no
        // path to the loss, and AdamW refuses a parameter without a gradient.
        frozen.extend(under(VISION_PREFIX));
        frozen.extend(under(
            "paligemma_with_expert.paligemma.model.multi_modal_projector.",
        ));
    }
    // π0.5's last VLM layer after its keys/values and the final norm feed nothing the
    // expert reads (DESIGN §15): no gradient reaches them.
    frozen.extend(model.unreached_by_actions());
    let set: BTreeSet<&String> = frozen.iter().collect();
    let vlm = under(VLM_PREFIX);
    let vlm_frozen = !vlm.is_empty() && vlm.iter().all(|n| set.contains(n));
    frozen.sort();
    frozen.dedup();
    Ok(Trained { frozen, vlm_frozen })
}

/// One part's share of the persistent memory.
#[derive(Debug, Clone, Serialize)]
pub struct PartPlan {
    /// The part (`ParamPart`).
    pub part: ParamPart,
    /// Its label.
    pub label: &'static str,
    /// Parameters.
    pub params: u64,
    /// Of them, trained by AdamW.
    pub trained: u64,
    /// Bytes of the weights (f32).
    pub weight_bytes: u64,
    /// Bytes of the gradients the backward pass allocates (every parameter it reaches,
    /// frozen or not, unless the VLM is cut off).
    pub grad_bytes: u64,
    /// Bytes of AdamW's two moments (trained parameters only).
    pub optimizer_bytes: u64,
}

/// What [`probe_activations`] measured.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct Activations {
    /// Bytes a step needs beyond the persistent state whatever the batch.
    pub fixed_bytes: u64,
    /// Bytes per sample of the batch.
    pub per_sample_bytes: u64,
}

impl Activations {
    /// At batch `b`.
    pub fn at(&self, b: usize) -> u64 {
        self.fixed_bytes + self.per_sample_bytes * b as u64
    }
}

/// The whole plan for a run.
#[derive(Debug, Clone, Serialize)]
pub struct MemoryPlan {
    /// The preset.
    pub preset: String,
    /// The batch size planned for.
    pub batch_size: usize,
    /// Weights, gradients and optimizer state are f32.
    pub dtype: &'static str,
    /// Activation checkpointing and the matrix products' precision (the probes ran so).
    pub execution: Execution,
    /// Per part of the model.
    pub parts: Vec<PartPlan>,
    /// The step's activations (None: the counting allocator is not installed).
    pub activations: Option<Activations>,
    /// Host memory of the loader (its shuffle buffer and prefetched batches), measured.
    pub loader_bytes: Option<u64>,
    /// Host memory in use before the model existed (tokenizer, dataset metadata, …).
    pub baseline_bytes: Option<u64>,
}

impl MemoryPlan {
    /// Weights + gradients + optimizer state.
    pub fn persistent_bytes(&self) -> u64 {
        self.parts
            .iter()
            .map(|p| p.weight_bytes + p.grad_bytes + p.optimizer_bytes)
            .sum()
    }

    /// What a device holds at batch `b`: the persistent state and the activations.
    pub fn device_bytes(&self, b: usize) -> u64 {
        self.persistent_bytes() + self.activations.map_or(0, |a| a.at(b))
    }

    /// The whole process on the CPU at the planned batch: the device's share, the loader
    /// and the baseline.
    pub fn cpu_total_bytes(&self) -> u64 {
        self.device_bytes(self.batch_size)
            + self.loader_bytes.unwrap_or(0)
            + self.baseline_bytes.unwrap_or(0)
    }

    /// The largest batch whose device share fits `memory` bytes (None when even batch 1
    /// does not, or the activations are unknown).
    pub fn largest_batch(&self, memory: u64) -> Option<usize> {
        let a = self.activations?;
        let left = memory.checked_sub(self.persistent_bytes() + a.fixed_bytes)?;
        let b = left / a.per_sample_bytes.max(1);
        (b >= 1).then(|| usize::try_from(b).unwrap_or(usize::MAX))
    }
}

/// Whether `name` is a weight LoRA adapts (`….layers.N.<target>.weight` of the VLM's Gemma).
fn lora_base_weight(name: &str) -> bool {
    name.contains(".language_model.layers.")
        && quovla_model::config::LORA_TARGETS
            .iter()
            .any(|t| name.ends_with(&format!("{t}.weight")))
}

/// The persistent part of the plan, from the shapes alone.
pub fn parts(model: &ModelConfig, trained: &Trained) -> Vec<PartPlan> {
    let frozen: BTreeSet<&str> = trained.frozen.iter().map(String::as_str).collect();
    let unreached: BTreeSet<String> = model.unreached_by_actions().into_iter().collect();
    let mut parts: Vec<PartPlan> = ParamPart::ALL
        .iter()
        .map(|&part| PartPlan {
            part,
            label: part.label(),
            params: 0,
            trained: 0,
            weight_bytes: 0,
            grad_bytes: 0,
            optimizer_bytes: 0,
        })
        .collect();
    for spec in model.param_specs() {
        let n = spec.shape.iter().product::<usize>() as u64;
        let part = ParamPart::of(&spec.name);
        let Some(p) = parts.iter_mut().find(|p| p.part == part) else {
            continue;
        };
        let in_vlm = spec.name.starts_with(VLM_PREFIX);
        // LoRA's base weights enter as constants (QuoVla::weight): no gradient.
        let lora_base = model.lora.is_some() && in_vlm && lora_base_weight(&spec.name);
        let cut_off = (trained.vlm_frozen && in_vlm) || lora_base;
        let reached = !unreached.contains(&spec.name) && !cut_off;
        p.params += n;
        p.weight_bytes += n * F32;
        if reached {
            p.grad_bytes += n * F32;
        }
        if !frozen.contains(spec.name.as_str()) {
            p.trained += n;
            p.optimizer_bytes += 2 * n * F32;
        }
    }
    parts.retain(|p| p.params > 0);
    parts
}

/// The shape of a probe's batch.
#[derive(Debug, Clone, Copy)]
pub struct ProbeShape {
    /// Cameras per sample.
    pub cameras: usize,
    /// Real (unpadded) action dims.
    pub real_action_dims: usize,
}

/// Measures a step's activations of `model` (see the module docs): `None` when the counting
/// allocator is not installed. The probes run on the CPU in f32.
pub fn probe_activations(
    model: &ModelConfig,
    shape: ProbeShape,
    objective: &ObjectiveConfig,
    vlm_frozen: bool,
    execution: Execution,
) -> Result<Option<Activations>> {
    if !CountingAlloc::installed() {
        return Ok(None);
    }
    let cut = |vision: usize, layers: usize| {
        let mut c = model.clone();
        c.vision.layers = vision;
        c.vlm.layers = layers;
        c.expert.layers = layers;
        // The embedding's size does not change a step's activations; a small table keeps
        // the probes small.
        c.vocab = c.vocab.min(1024);
        c
    };
    let probe =
        |cut: &ModelConfig, b: usize| probe_step(cut, shape, objective, vlm_frozen, execution, b);
    // A first pass at the largest probe's size grows the matrix products' per-thread scratch
    // buffers, which then stay: measured inside a probe they would count as activations.
    probe(&cut(2, 2), 2)?;
    let base_1 = probe(&cut(1, 1), 1)?;
    let base_2 = probe(&cut(1, 1), 2)?;
    let per_sample = base_2.saturating_sub(base_1);
    let fixed = base_1.saturating_sub(per_sample);
    // Per extra layer, per sample (measured at batch 2).
    let vision_layer = if model.vision.layers > 1 && shape.cameras > 0 {
        probe(&cut(2, 1), 2)?.saturating_sub(base_2) / 2
    } else {
        0
    };
    let layer = if model.vlm.layers > 1 {
        probe(&cut(1, 2), 2)?.saturating_sub(base_2) / 2
    } else {
        0
    };
    let extra_vision = model.vision.layers.saturating_sub(1) as u64;
    let extra_layers = model.vlm.layers.saturating_sub(1) as u64;
    Ok(Some(Activations {
        fixed_bytes: fixed,
        per_sample_bytes: per_sample + extra_vision * vision_layer + extra_layers * layer,
    }))
}

/// One forward and backward pass of a fresh `model` at batch `b`: the heap's peak above what
/// the model and its input hold, less the parameter gradients (counted apart).
fn probe_step(
    model: &ModelConfig,
    shape: ProbeShape,
    objective: &ObjectiveConfig,
    vlm_frozen: bool,
    execution: Execution,
    b: usize,
) -> Result<u64> {
    let device = Device::Cpu;
    let net = QuoVla::new(model.clone(), 0, &device)?.with_execution(execution);
    let mut rng = Rng::derive(0, "memory plan");
    let s = model.vision.image_size;
    let images = (0..shape.cameras)
        .map(|_| Tensor::from_vec(rng.normal_vec(b * 3 * s * s, 0.5), (b, 3, s, s), &device))
        .collect::<candle_core::Result<Vec<_>>>()
        .map_err(|e| Error::Options(format!("memory plan probe: {e}")))?;
    let len = model.max_token_len;
    let tokens = (0..b)
        .map(|_| Tokens {
            ids: (0..len).map(|i| (i % model.vocab) as u32).collect(),
            mask: vec![true; len],
            truncated: false,
            full_len: len,
        })
        .collect();
    let d = model.action_dim;
    let tensor = |values: Vec<f32>, dims: &[usize]| {
        Tensor::from_vec(values, dims, &device)
            .map_err(|e| Error::Options(format!("memory plan probe: {e}")))
    };
    let input = TrainInput {
        prefix: PrefixInput {
            images,
            image_masks: vec![vec![true; b]; shape.cameras],
            tokens,
            state: Some(tensor(rng.normal_vec(b * d, 0.5), &[b, d])?),
        },
        actions: tensor(
            rng.normal_vec(b * model.horizon * d, 0.5),
            &[b, model.horizon, d],
        )?,
        real_action_dims: shape.real_action_dims.min(d),
        vlm_frozen,
    };
    let flow = FlowNoise::draw(&mut rng, b, model.horizon, d, &device)?;
    let before = CountingAlloc::live();
    CountingAlloc::reset_peak();
    let out = net.loss(&input, &flow, objective)?;
    let grads = net.gradients(out.loss, out.tape)?;
    let peak = CountingAlloc::peak();
    let grad_bytes: u64 = net
        .params()
        .vars()
        .iter()
        .filter_map(|(_, v)| grads.get(v.as_tensor()))
        .map(|g| g.elem_count() as u64 * F32)
        .sum();
    Ok(peak.saturating_sub(before).saturating_sub(grad_bytes))
}

/// The loader's host memory: its shuffle buffer of encoded rows (the dataset's mean row
/// size) and the decoded batches in flight (prefetched, being assembled, in use).
pub fn loader_bytes(
    dataset: &quovla_dataset::ChunkDataset,
    options: &crate::LoaderOptions,
    shape: &crate::DataShape,
) -> u64 {
    let info = dataset.info();
    let file_bytes: u64 = [quovla_dataset::Split::Train]
        .iter()
        .flat_map(|&s| dataset.files(s))
        .filter_map(|f| std::fs::metadata(f).ok())
        .map(|m| m.len())
        .sum();
    let train_rows: u64 = info.split.train.len().max(1) as u64;
    let row_bytes = file_bytes / (info.total_rows.max(1)).max(train_rows);
    let side = u64::from(options.image_size);
    let sample = options.cameras.len() as u64 * 3 * side * side * F32
        + (shape.horizon * shape.max_dim + 2 * shape.max_dim + shape.horizon) as u64 * F32;
    let in_flight = options.prefetch as u64 + 2;
    options.shuffle_buffer as u64 * row_bytes + in_flight * options.batch_size as u64 * sample
}

/// `n` bytes for people: `12.3 MiB`.
pub fn human_bytes(n: u64) -> String {
    const UNITS: [&str; 5] = ["B", "KiB", "MiB", "GiB", "TiB"];
    let mut v = n as f64;
    let mut unit = 0;
    while v >= 1024.0 && unit + 1 < UNITS.len() {
        v /= 1024.0;
        unit += 1;
    }
    if unit == 0 {
        format!("{n} B")
    } else {
        format!("{v:.1} {}", UNITS[unit])
    }
}

/// Parses `80GiB`, `24 GB`, `512MiB`, `1000000` (bytes).
pub fn parse_bytes(text: &str) -> Option<u64> {
    let t = text.trim();
    let split = t
        .find(|c: char| !(c.is_ascii_digit() || c == '.'))
        .unwrap_or(t.len());
    let (number, unit) = t.split_at(split);
    let number: f64 = number.parse().ok()?;
    let scale = match unit.trim().to_ascii_lowercase().as_str() {
        "" | "b" => 1.0,
        "kb" => 1e3,
        "mb" => 1e6,
        "gb" => 1e9,
        "tb" => 1e12,
        "kib" | "k" => 1024.0,
        "mib" | "m" => 1024f64.powi(2),
        "gib" | "g" => 1024f64.powi(3),
        "tib" | "t" => 1024f64.powi(4),
        _ => return None,
    };
    let bytes = number * scale;
    (0.0..1.8e19).contains(&bytes).then_some(bytes as u64)
}

/// The plan as lines of text (the CLI prints them).
pub fn render(plan: &MemoryPlan, gpu_memory: Option<u64>) -> Vec<String> {
    let mut lines = vec![format!(
        "memory plan: preset {}, batch {}, {} weights, gradients and AdamW moments{}{}",
        plan.preset,
        plan.batch_size,
        plan.dtype,
        if plan.execution.bf16_matmuls {
            ", bf16 matrix products"
        } else {
            ""
        },
        if plan.execution.recompute_layers {
            ", activation checkpointing"
        } else {
            ""
        }
    )];
    lines.push(format!(
        "  {:<20} {:>13} {:>13} {:>10} {:>10} {:>10}",
        "part", "params", "trained", "weights", "grads", "optimizer"
    ));
    for p in &plan.parts {
        lines.push(format!(
            "  {:<20} {:>13} {:>13} {:>10} {:>10} {:>10}",
            p.label,
            p.params,
            p.trained,
            human_bytes(p.weight_bytes),
            human_bytes(p.grad_bytes),
            human_bytes(p.optimizer_bytes)
        ));
    }
    lines.push(format!(
        "  persistent (weights + grads + optimizer): {}",
        human_bytes(plan.persistent_bytes())
    ));
    match plan.activations {
        Some(a) => lines.push(format!(
            "  activations (measured by probes): {} + {} per sample = {} at batch {}",
            human_bytes(a.fixed_bytes),
            human_bytes(a.per_sample_bytes),
            human_bytes(a.at(plan.batch_size)),
            plan.batch_size
        )),
        None => lines.push("  activations: not measured (no counting allocator)".into()),
    }
    if let (Some(l), Some(b)) = (plan.loader_bytes, plan.baseline_bytes) {
        lines.push(format!(
            "  host: loader {}, process before the model {}; total on the CPU ≈ {}",
            human_bytes(l),
            human_bytes(b),
            human_bytes(plan.cpu_total_bytes())
        ));
    }
    if let Some(memory) = gpu_memory {
        lines.push(match plan.largest_batch(memory) {
            Some(b) => format!(
                "  fits {}: batch up to {b} ({} at batch {b}; the loader and the rest stay on the host)",
                human_bytes(memory),
                human_bytes(plan.device_bytes(b))
            ),
            None => format!(
                "  does not fit {}: even batch 1 needs {}",
                human_bytes(memory),
                human_bytes(plan.device_bytes(1))
            ),
        });
    }
    lines
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn byte_sizes_parse_and_print() {
        assert_eq!(parse_bytes("80GiB"), Some(80 * 1024 * 1024 * 1024));
        assert_eq!(parse_bytes("24 GB"), Some(24_000_000_000));
        assert_eq!(parse_bytes("1.5 MiB"), Some(1_572_864));
        assert_eq!(parse_bytes("512"), Some(512));
        assert_eq!(parse_bytes("12 parsecs"), None);
        assert_eq!(parse_bytes("-1GB"), None);
        assert_eq!(human_bytes(1536), "1.5 KiB");
        assert_eq!(human_bytes(12), "12 B");
    }

    #[test]
    fn the_largest_batch_is_what_fits() {
        let plan = MemoryPlan {
            preset: "t".into(),
            batch_size: 4,
            dtype: "f32",
            execution: Execution::default(),
            parts: vec![PartPlan {
                part: ParamPart::Gemma,
                label: "g",
                params: 10,
                trained: 10,
                weight_bytes: 100,
                grad_bytes: 100,
                optimizer_bytes: 200,
            }],
            activations: Some(Activations {
                fixed_bytes: 50,
                per_sample_bytes: 30,
            }),
            loader_bytes: Some(7),
            baseline_bytes: Some(3),
        };
        assert_eq!(plan.device_bytes(2), 400 + 50 + 60);
        assert_eq!(plan.cpu_total_bytes(), 400 + 50 + 120 + 10);
        assert_eq!(plan.largest_batch(510), Some(2));
        assert_eq!(plan.largest_batch(509), Some(1));
        assert_eq!(plan.largest_batch(470), None);
    }
}
