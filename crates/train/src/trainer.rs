//! The training loop: the dual-branch objective of `quovla-model` over batches of a chunk
//! dataset, AdamW with warmup + cosine, JSONL metrics, validation (flow-matching loss and the
//! MSE of sampled, un-normalized actions), checkpoints, and resuming bit for bit.

use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use candle_core::{Device, Tensor};
use quovla_dataset::{ChunkDataset, Split};
use quovla_model::weights::load_pretrained;
use quovla_model::{
    Execution, FlowNoise, ModelConfig, PrefixInput, QuoVla, Rng, Tokenizer, TrainInput,
};
use quovla_stats::Normalizer;
use serde::Serialize;

use crate::checkpoint::{self, Checkpoint, CheckpointState};
use crate::config::{Precision, Preset, PromptFormat, Ste, TrainConfig};
use crate::error::{CandleExt, Error, Result};
use crate::loader::{Batch, DataShape, LoaderOptions, LoaderState, TrainLoader, ValidationLoader};
use crate::plan::{self, CountingAlloc, MemoryPlan, ProbeShape, Trained};
use crate::{AdamW, AdamWOptions, Schedule};

/// The model's configuration for a train config and a dataset's shape: the preset's sizes,
/// the quotient switches of the config, horizon and padded action dim of the dataset.
pub fn model_config(config: &TrainConfig, shape: &DataShape) -> Result<ModelConfig> {
    let mut m = match config.preset {
        Preset::Tiny => ModelConfig::tiny(),
        Preset::Pi05 => ModelConfig::pi05(),
    };
    let q = &config.quotient;
    m.quotient.enabled = q.enabled;
    m.quotient.route = q.route;
    m.quotient.layers = q.layers;
    m.quotient.heads = q.heads;
    m.quotient.bits = q.bits;
    m.quotient.ste = match q.ste {
        Ste::Gated => quovla_model::Ste::Gated,
        Ste::Standard => quovla_model::Ste::Standard,
    };
    m.quotient.g_min = q.g_min;
    m.quotient.alpha_init = q.alpha_init;
    m.vision.image_size = config.image_size() as usize;
    m.state_cond = config.state_cond;
    if let Some(p) = config.patch_size {
        m.vision.patch_size = p as usize;
    }
    if config.zero_action_padding {
        m.action_input_dims = Some(shape.action_dim);
    }
    if let Some(n) = config.max_token_len {
        m.max_token_len = n;
    }
    m.lora = config.lora.map(|l| l.model());
    m.horizon = shape.horizon;
    m.action_dim = shape.max_dim;
    m.check()
        .map_err(|e| Error::Options(format!("model: {e}")))?;
    Ok(m)
}

/// The tokenizer a preset uses: bytes for `tiny`, `tokenizer.json` from the weights folder
/// for `pi05`.
pub fn tokenizer(config: &TrainConfig) -> Result<Tokenizer> {
    match config.preset {
        Preset::Tiny => Ok(Tokenizer::Bytes),
        Preset::Pi05 => {
            let folder = config
                .tokenizer
                .as_ref()
                .or(config.weights.as_ref())
                .ok_or_else(|| {
                    Error::Options(
                        "the pi05 preset needs `weights` or `tokenizer` (a folder with tokenizer.json)"
                            .into(),
                    )
                })?;
            Ok(Tokenizer::from_folder(folder)?)
        }
    }
}

fn prompt_format(config: &TrainConfig) -> quovla_model::PromptFormat {
    match config.prompt_format {
        PromptFormat::Pi05 => quovla_model::PromptFormat::Pi05,
        PromptFormat::Plain => quovla_model::PromptFormat::Plain,
    }
}

/// Turns a loader batch into the model's input (tokenizing the prompts, with the state for
/// π0.5's prompt format).
pub fn model_input(
    batch: &Batch,
    model: &QuoVla,
    tokenizer: &Tokenizer,
    format: quovla_model::PromptFormat,
    shape: &DataShape,
) -> Result<TrainInput> {
    let state = batch
        .state
        .narrow(1, 0, shape.state_dim)
        .and_then(|s| s.to_vec2::<f32>())
        .ctx(|| "reading the batch's state".into())?;
    let mut tokens = Vec::with_capacity(batch.len());
    for (prompt, s) in batch.prompts.iter().zip(&state) {
        tokens.push(tokenizer.encode(prompt, Some(s), format, model.config().max_token_len)?);
    }
    Ok(TrainInput {
        prefix: PrefixInput {
            images: batch.images.clone(),
            image_masks: batch.image_masks.clone(),
            tokens,
            state: Some(batch.state.clone()),
        },
        actions: batch.actions.clone(),
        real_action_dims: shape.action_dim,
        vlm_frozen: false,
    })
}

/// One line of `metrics.jsonl`.
#[derive(Debug, Clone, Serialize)]
pub struct StepRecord {
    /// Steps done (1 after the first).
    pub step: u64,
    /// The objective's numbers, the gate and the quantization error.
    #[serde(flatten)]
    pub metrics: quovla_model::StepMetrics,
    /// Learning rate used.
    pub lr: f64,
    /// Global gradient norm before clipping.
    pub grad_norm: f64,
    /// Samples per second of this step (data wait included).
    pub samples_per_s: f64,
    /// Seconds waiting for the loader, in the forward pass, backward pass, optimizer.
    pub time_data_s: f64,
    /// Forward seconds.
    pub time_forward_s: f64,
    /// Backward seconds.
    pub time_backward_s: f64,
    /// Optimizer seconds.
    pub time_optimizer_s: f64,
    /// Prompts of this batch cut to the preset's `max_token_len` (should stay 0).
    pub truncated_prompts: usize,
    /// Tokens of this batch's longest prompt before any cut.
    pub longest_prompt_tokens: usize,
}

/// A validation pass's numbers.
#[derive(Debug, Clone, Serialize)]
pub struct ValidationRecord {
    /// Steps done when it ran.
    pub step: u64,
    /// Mean flow-matching loss `L_q` on the validation split (fixed noise and times).
    pub flow_loss: f64,
    /// MSE of sampled, un-normalized actions against the ground truth (real dims, steps
    /// inside the episode).
    pub action_mse: f64,
    /// MSE of the trivial baseline: the training set's mean action for every step.
    pub baseline_mse: f64,
    /// Samples evaluated.
    pub samples: usize,
}

/// Progress events for the CLI (bars, logs).
#[derive(Debug, Clone)]
pub enum Event<'a> {
    /// Training starts (or resumes) at this step.
    Start {
        /// First step to run.
        step: u64,
        /// Last step.
        total: u64,
        /// Model parameters.
        parameters: usize,
    },
    /// A step finished.
    Step(&'a StepRecord),
    /// A validation pass finished.
    Validation(&'a ValidationRecord),
    /// This run validates nothing (sent once, before the first step).
    ValidationOff(ValidationOff),
    /// A checkpoint was written.
    Checkpoint(&'a Path),
    /// The memory plan, before the model is made (sent once).
    Plan(&'a MemoryPlan),
}

/// Why a run has no validation.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum ValidationOff {
    /// `[validation] every = 0`.
    Disabled,
    /// The chunk dataset's validation split is empty (`quovla chunk --val-fraction 0`, or too
    /// few episodes to hold one out).
    NoValidationSplit,
}

impl std::fmt::Display for ValidationOff {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            ValidationOff::Disabled => "validation is off ([validation] every = 0)",
            ValidationOff::NoValidationSplit => {
                "the chunk dataset has no validation split, so validation is off \
                 (chunk with --val-fraction > 0 and at least two episodes to hold some out)"
            }
        })
    }
}

/// How to run [`train`].
#[derive(Debug, Clone)]
pub struct TrainOptions {
    /// Continue from the latest checkpoint under the output folder.
    pub resume: bool,
    /// Stop after this many steps in total even if the config asks for more (a checkpoint is
    /// written there), e.g. to test resuming.
    pub stop_at: Option<u64>,
    /// Write no checkpoint, not even the last (benchmarks: π0.5's weights and AdamW moments
    /// are ≈ 37 GB).
    pub no_checkpoints: bool,
    /// Where the tensors live.
    pub device: Device,
}

/// What a run did.
#[derive(Debug, Clone, Serialize)]
pub struct TrainSummary {
    /// Steps done.
    pub steps: u64,
    /// The last step's record.
    pub last: Option<StepRecord>,
    /// The last validation.
    pub validation: Option<ValidationRecord>,
    /// Why there was none, when validation was off.
    pub validation_off: Option<ValidationOff>,
    /// Prompts cut to the model's `max_token_len` over the steps this process ran.
    pub prompts_cut: u64,
    /// Tokens of the longest prompt seen, before any cut.
    pub longest_prompt_tokens: usize,
    /// The model's `max_token_len`.
    pub max_token_len: usize,
    /// The last checkpoint folder.
    pub checkpoint: Option<PathBuf>,
    /// Seconds.
    pub seconds: f64,
    /// The plan printed at the start.
    pub plan: MemoryPlan,
    /// The heap's peak over the run, bytes (when the counting allocator is installed).
    pub peak_heap_bytes: Option<u64>,
}

/// The memory plan of a run (see [`crate::plan`]): shapes, probes, the loader's buffers.
pub fn memory_plan(
    config: &TrainConfig,
    dataset: &ChunkDataset,
    loader_options: &LoaderOptions,
    shape: &DataShape,
    model_cfg: &ModelConfig,
    trained: &Trained,
) -> Result<MemoryPlan> {
    let baseline = CountingAlloc::installed().then(CountingAlloc::live);
    let activations = plan::probe_activations(
        model_cfg,
        ProbeShape {
            cameras: loader_options.cameras.len(),
            real_action_dims: shape.action_dim,
        },
        &config.objective,
        trained.vlm_frozen,
        execution(config),
    )?;
    Ok(MemoryPlan {
        preset: model_cfg.preset.clone(),
        batch_size: config.batch_size,
        dtype: "f32",
        execution: execution(config),
        parts: plan::parts(model_cfg, trained),
        activations,
        loader_bytes: Some(plan::loader_bytes(dataset, loader_options, shape)),
        baseline_bytes: baseline,
    })
}

/// How the config's steps run: activation checkpointing and the matrix products' precision.
pub fn execution(config: &TrainConfig) -> Execution {
    Execution {
        recompute_layers: config.activation_checkpointing,
        bf16_matmuls: config.precision == Precision::Bf16,
    }
}

/// The memory plan of a config, without training (`quovla train --plan`).
pub fn plan_only(config: &TrainConfig) -> Result<MemoryPlan> {
    config.validate()?;
    let dataset = ChunkDataset::open(&config.dataset)?;
    let run = RunShape::of(config, &dataset, &Device::Cpu)?;
    memory_plan(
        config,
        &dataset,
        &run.loader_options,
        &run.shape,
        &run.model_cfg,
        &run.trained,
    )
}

/// What a run of a config on a dataset is made of, before any model exists.
struct RunShape {
    loader_options: LoaderOptions,
    shape: DataShape,
    model_cfg: ModelConfig,
    trained: Trained,
}

impl RunShape {
    fn of(config: &TrainConfig, dataset: &ChunkDataset, device: &Device) -> Result<RunShape> {
        let loader_options = LoaderOptions::from_config(config, dataset.info())?;
        let probe = ValidationLoader::new(dataset, &loader_options, Some(0), device)?;
        let shape = probe.shape().clone();
        let model_cfg = model_config(config, &shape)?;
        let trained = plan::trained_parts(config, &model_cfg, !loader_options.cameras.is_empty())?;
        Ok(RunShape {
            loader_options,
            shape,
            model_cfg,
            trained,
        })
    }
}

/// Runs (or resumes) training as the config says.
pub fn train(
    config: &TrainConfig,
    options: &TrainOptions,
    mut on_event: impl FnMut(Event<'_>),
) -> Result<TrainSummary> {
    config.validate()?;
    let started = Instant::now();
    let device = &options.device;
    let dataset = ChunkDataset::open(&config.dataset)?;
    let norm_stats_path = checkpoint::dataset_norm_stats(&dataset);
    let resume_from = if options.resume {
        Checkpoint::latest(&config.output)?
    } else {
        None
    };

    let RunShape {
        loader_options,
        shape,
        model_cfg,
        trained,
    } = RunShape::of(config, &dataset, device)?;
    let memory = memory_plan(
        config,
        &dataset,
        &loader_options,
        &shape,
        &model_cfg,
        &trained,
    )?;
    on_event(Event::Plan(&memory));
    // The run's peak from here (the probes had their own).
    CountingAlloc::reset_peak();
    let model = QuoVla::new(model_cfg, config.seed, device)?.with_execution(execution(config));
    let tokenizer = tokenizer(config)?;
    let format = prompt_format(config);
    let objective = config.objective.clone();
    let params = model.params().vars();
    let adam_options = AdamWOptions::from_config(&config.optimizer);

    let (mut optimizer, mut rngs, loader_state, mut step) = match &resume_from {
        Some(ck) => {
            ck.restore_model(&model, device)?;
            let opt = ck.load_optimizer(&params, adam_options.clone())?;
            (opt, ck.state.rngs.clone(), ck.state.loader, ck.state.step)
        }
        None => {
            if let Some(folder) = &config.weights {
                load_pretrained(&model, folder)?;
            }
            let mut rngs = BTreeMap::new();
            rngs.insert("flow".to_string(), Rng::derive(config.seed, "flow"));
            (
                AdamW::with_frozen(&params, adam_options.clone(), &trained.frozen)?,
                rngs,
                LoaderState::default(),
                0,
            )
        }
    };
    optimizer.freeze(trained.frozen.clone())?;
    let vlm_frozen = trained.vlm_frozen;
    let mut loader = TrainLoader::new(&dataset, loader_options.clone(), loader_state, device)?;
    let schedule = Schedule::new(&config.optimizer, &config.schedule);
    let total = options
        .stop_at
        .map_or(config.steps, |s| s.min(config.steps));
    std::fs::create_dir_all(&config.output).map_err(|e| Error::io(&config.output, e))?;
    let metrics_path = config.output.join("metrics.jsonl");
    let mut metrics_file = open_metrics(&metrics_path, step)?;
    on_event(Event::Start {
        step,
        total,
        parameters: model.params().count(),
    });

    let validation_off = if config.validation.every == 0 {
        Some(ValidationOff::Disabled)
    } else if dataset.info().split.validation.is_empty() {
        Some(ValidationOff::NoValidationSplit)
    } else {
        None
    };
    if let Some(reason) = validation_off {
        on_event(Event::ValidationOff(reason));
    }

    let baseline = training_mean_action(&dataset, &shape)?;
    let mut summary = TrainSummary {
        steps: step,
        last: None,
        validation: None,
        validation_off,
        prompts_cut: 0,
        longest_prompt_tokens: 0,
        max_token_len: model.config().max_token_len,
        checkpoint: None,
        seconds: 0.0,
        plan: memory,
        peak_heap_bytes: None,
    };
    while step < total {
        let t0 = Instant::now();
        let batch = loader.next_batch()?;
        let mut input = model_input(&batch, &model, &tokenizer, format, &shape)?;
        input.vlm_frozen = vlm_frozen;
        let flow_rng = rngs
            .get_mut("flow")
            .ok_or_else(|| Error::Options("no flow RNG".into()))?;
        let flow = FlowNoise::draw(flow_rng, batch.len(), shape.horizon, shape.max_dim, device)?;
        let t1 = Instant::now();
        let out = model.loss(&input, &flow, &objective)?;
        let t2 = Instant::now();
        // The graph (every activation) goes before the optimizer step, not after it.
        let metrics = out.metrics;
        let grads = model.gradients(out.loss, out.tape)?;
        let t3 = Instant::now();
        let lr = schedule.lr(step);
        let stats = optimizer.step(&params, &grads, lr)?;
        // The gradient store holds more than the parameters' gradients: gone before a
        // validation pass or a checkpoint allocates.
        drop(grads);
        let t4 = Instant::now();
        step += 1;
        if !metrics.objective.loss.is_finite() {
            return Err(Error::Options(format!(
                "the loss is {} at step {step}",
                metrics.objective.loss
            )));
        }
        let secs = (t4 - t0).as_secs_f64();
        let record = StepRecord {
            step,
            metrics,
            lr,
            grad_norm: stats.grad_norm,
            samples_per_s: batch.len() as f64 / secs.max(1e-9),
            time_data_s: (t1 - t0).as_secs_f64(),
            time_forward_s: (t2 - t1).as_secs_f64(),
            time_backward_s: (t3 - t2).as_secs_f64(),
            time_optimizer_s: (t4 - t3).as_secs_f64(),
            truncated_prompts: input.prefix.tokens.iter().filter(|t| t.truncated).count(),
            longest_prompt_tokens: input
                .prefix
                .tokens
                .iter()
                .map(|t| t.full_len)
                .max()
                .unwrap_or(0),
        };
        if step % config.log_every.max(1) == 0 || step == total {
            serde_json::to_writer(&mut metrics_file, &record)
                .map_err(|e| Error::format(&metrics_path, e.to_string()))?;
            writeln!(metrics_file).map_err(|e| Error::io(&metrics_path, e))?;
        }
        summary.prompts_cut += record.truncated_prompts as u64;
        summary.longest_prompt_tokens = summary
            .longest_prompt_tokens
            .max(record.longest_prompt_tokens);
        on_event(Event::Step(&record));
        summary.last = Some(record);
        let validate_now =
            (config.validation.every > 0 && step % config.validation.every == 0) || step == total;
        if validate_now && validation_off.is_none() {
            let v = validate(
                &model,
                &dataset,
                &loader_options,
                config,
                &shape,
                &tokenizer,
                &baseline,
                step,
            )?;
            let line = serde_json::json!({"validation": &v});
            writeln!(metrics_file, "{line}").map_err(|e| Error::io(&metrics_path, e))?;
            on_event(Event::Validation(&v));
            summary.validation = Some(v);
        }
        let checkpoint_now = !options.no_checkpoints
            && ((config.checkpoint.every > 0 && step % config.checkpoint.every == 0)
                || step == total);
        if checkpoint_now {
            metrics_file
                .flush()
                .map_err(|e| Error::io(&metrics_path, e))?;
            let state = CheckpointState::new(step, loader.state(), rngs.clone());
            let tensors: Vec<(String, Tensor)> = params
                .iter()
                .map(|(n, v)| (n.clone(), v.as_tensor().detach()))
                .collect();
            let dir = checkpoint::save(
                &config.output,
                &tensors,
                &optimizer,
                config,
                &norm_stats_path,
                &shape,
                &state,
            )?;
            checkpoint::prune(&config.output, config.checkpoint.keep.max(1))?;
            on_event(Event::Checkpoint(&dir));
            summary.checkpoint = Some(dir);
        }
    }
    summary.steps = step;
    summary.seconds = started.elapsed().as_secs_f64();
    summary.peak_heap_bytes = CountingAlloc::installed().then(CountingAlloc::peak);
    Ok(summary)
}

/// Opens `metrics.jsonl` for appending, dropping lines past `step` (a run resumed from a
/// checkpoint older than the last logged step rewrites those steps).
fn open_metrics(path: &Path, step: u64) -> Result<std::io::BufWriter<std::fs::File>> {
    let kept = match std::fs::read_to_string(path) {
        Ok(text) if step > 0 => text
            .lines()
            .filter(|l| {
                let v: serde_json::Value = serde_json::from_str(l).unwrap_or_default();
                let s = v
                    .get("step")
                    .or_else(|| v.get("validation").and_then(|x| x.get("step")));
                s.and_then(|s| s.as_u64()).is_some_and(|s| s <= step)
            })
            .map(|l| format!("{l}\n"))
            .collect::<String>(),
        _ => String::new(),
    };
    std::fs::write(path, kept).map_err(|e| Error::io(path, e))?;
    let f = std::fs::OpenOptions::new()
        .append(true)
        .open(path)
        .map_err(|e| Error::io(path, e))?;
    Ok(std::io::BufWriter::new(f))
}

/// The action normalizer of the dataset's norm stats.
pub fn action_normalizer(dataset: &ChunkDataset) -> Result<Normalizer> {
    let (_, actions) = quovla_dataset::chunk::normalizers(&dataset.norm_stats()?)?;
    Ok(actions)
}

/// The mean un-normalized action over the training split's frames (each frame's own action,
/// `actions[0]`): the trivial baseline a policy must beat.
pub fn training_mean_action(dataset: &ChunkDataset, shape: &DataShape) -> Result<Vec<f64>> {
    let norm = action_normalizer(dataset)?;
    let mut sum = vec![0f64; shape.action_dim];
    let mut n = 0u64;
    for rows in dataset.read_rows(Split::Train, false) {
        let rows = rows?;
        let per_row = shape.horizon * shape.max_dim;
        for r in 0..rows.len() {
            let a = norm.denormalize(&rows.actions[r * per_row..r * per_row + shape.max_dim])?;
            for (s, v) in sum.iter_mut().zip(a) {
                *s += f64::from(v);
            }
            n += 1;
        }
    }
    if n == 0 {
        return Err(Error::Options("the training split has no rows".into()));
    }
    Ok(sum.into_iter().map(|s| s / n as f64).collect())
}

/// Sum of squared errors of un-normalized `[B, T, D]` predictions against the ground truth
/// over the real dims and the steps inside the episode; also returns the count.
fn action_errors(
    predicted: &Tensor,
    batch: &Batch,
    norm: &Normalizer,
    shape: &DataShape,
    baseline: &[f64],
) -> Result<(f64, f64, u64)> {
    let pred = predicted
        .to_vec3::<f32>()
        .ctx(|| "reading sampled actions".into())?;
    let truth = batch
        .actions
        .to_vec3::<f32>()
        .ctx(|| "reading actions".into())?;
    let pad = batch
        .action_is_pad
        .to_vec2::<f32>()
        .ctx(|| "reading action_is_pad".into())?;
    let (mut model_se, mut base_se, mut n) = (0f64, 0f64, 0u64);
    for ((p, t), pad) in pred.iter().zip(&truth).zip(&pad) {
        for ((ps, ts), &is_pad) in p.iter().zip(t).zip(pad) {
            if is_pad > 0.5 {
                continue;
            }
            let pu = norm.denormalize(ps)?;
            let tu = norm.denormalize(ts)?;
            for d in 0..shape.action_dim {
                model_se += (f64::from(pu[d]) - f64::from(tu[d])).powi(2);
                base_se += (baseline[d] - f64::from(tu[d])).powi(2);
                n += 1;
            }
        }
    }
    Ok((model_se, base_se, n))
}

/// Validation: `L_q` with fixed noise and times, and sampled-action MSE vs the baseline.
#[allow(clippy::too_many_arguments)]
pub fn validate(
    model: &QuoVla,
    dataset: &ChunkDataset,
    options: &LoaderOptions,
    config: &TrainConfig,
    shape: &DataShape,
    tokenizer: &Tokenizer,
    baseline: &[f64],
    step: u64,
) -> Result<ValidationRecord> {
    let norm = action_normalizer(dataset)?;
    let device = model.device();
    let loader = ValidationLoader::new(dataset, options, Some(config.validation.batches), device)?;
    // The same draws at every validation, so the numbers are comparable across steps.
    let mut rng = Rng::derive(config.seed, "validation");
    let objective = quovla_model::ObjectiveConfig {
        dual_branch: false,
        ..config.objective.clone()
    };
    let (mut flow_sum, mut batches, mut samples) = (0f64, 0usize, 0usize);
    let (mut model_se, mut base_se, mut n) = (0f64, 0f64, 0u64);
    for batch in loader {
        let batch = batch?;
        let input = model_input(&batch, model, tokenizer, prompt_format(config), shape)?;
        let flow = FlowNoise::draw(&mut rng, batch.len(), shape.horizon, shape.max_dim, device)?;
        // Only the number: the loss's graph goes before sampling allocates its own.
        let l_q = model.loss(&input, &flow, &objective)?.metrics.objective.l_q;
        flow_sum += f64::from(l_q);
        let noise =
            FlowNoise::draw(&mut rng, batch.len(), shape.horizon, shape.max_dim, device)?.noise;
        let sampled = model.sample_actions(&input.prefix, &noise, config.sample_steps)?;
        let (m, b, k) = action_errors(&sampled, &batch, &norm, shape, baseline)?;
        model_se += m;
        base_se += b;
        n += k;
        batches += 1;
        samples += batch.len();
    }
    if batches == 0 || n == 0 {
        return Err(Error::Options(
            "the validation split has no rows (chunk with --val-fraction > 0)".into(),
        ));
    }
    Ok(ValidationRecord {
        step,
        flow_loss: flow_sum / batches as f64,
        action_mse: model_se / n as f64,
        baseline_mse: base_se / n as f64,
        samples,
    })
}
