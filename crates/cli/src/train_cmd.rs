//! `quovla train` and `quovla sample`: train a QuoVLA policy on a chunk dataset, and sample
//! an action chunk from a checkpoint.

use std::io::{IsTerminal, Write};
use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use candle_core::Device;
use quovla_train::policy::{dataset_frame, Policy};
use quovla_train::trainer::{train, Event, TrainOptions};
use quovla_train::TrainConfig;

/// Arguments of `quovla train`.
#[derive(clap::Args, Debug)]
pub struct TrainArgs {
    /// The train config (TOML; schemas/train.schema.json).
    #[arg(long)]
    pub config: PathBuf,
    /// Continue from the latest checkpoint in the run's output folder.
    #[arg(long)]
    pub resume: bool,
    /// Stop after this many steps in total (a checkpoint is written there).
    #[arg(long)]
    pub stop_at: Option<u64>,
    /// Write no checkpoint, not even at the end (benchmarks, dry runs).
    #[arg(long)]
    pub no_checkpoints: bool,
    /// `cpu`, or `cuda:N` when built with the `cuda` feature.
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// No progress bar, no per-validation lines.
    #[arg(long)]
    pub quiet: bool,
    /// Print the summary as one JSON object.
    #[arg(long)]
    pub json: bool,
    /// Print the memory plan (parameters, gradients, optimizer state per part, measured
    /// activations, the loader) and exit without training.
    #[arg(long)]
    pub plan: bool,
    /// With the plan: the largest batch whose weights, gradients, optimizer state and
    /// activations fit this much device memory (`80GiB`, `24GB`).
    #[arg(long, value_name = "BYTES")]
    pub gpu_memory: Option<String>,
}

/// Arguments of `quovla sample`.
#[derive(clap::Args, Debug)]
pub struct SampleArgs {
    /// A checkpoint folder, or a run folder (its latest checkpoint).
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// A chunk dataset to take the observation (and the ground truth) from.
    #[arg(long)]
    pub dataset: PathBuf,
    /// Episode index (default: the first validation episode).
    #[arg(long)]
    pub episode: Option<i64>,
    /// Frame index within the episode (default: its first frame).
    #[arg(long)]
    pub frame: Option<i64>,
    /// Seed of the initial noise.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// `cpu`, or `cuda:N` when built with the `cuda` feature.
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// Print one JSON object.
    #[arg(long)]
    pub json: bool,
}

/// The device a `--device` flag names.
pub fn device(name: &str) -> anyhow::Result<Device> {
    if name == "cpu" {
        return Ok(Device::Cpu);
    }
    if let Some(n) = name.strip_prefix("cuda:") {
        let ordinal: usize = n
            .parse()
            .with_context(|| format!("--device {name}: expected cuda:N"))?;
        return cuda(ordinal);
    }
    anyhow::bail!("--device {name}: expected cpu or cuda:N")
}

#[cfg(feature = "cuda")]
fn cuda(ordinal: usize) -> anyhow::Result<Device> {
    Device::new_cuda(ordinal).with_context(|| format!("opening cuda:{ordinal}"))
}

#[cfg(not(feature = "cuda"))]
fn cuda(ordinal: usize) -> anyhow::Result<Device> {
    anyhow::bail!("--device cuda:{ordinal}: this quovla was built without the `cuda` feature (cargo build --release --features cuda)")
}

/// Runs `quovla train`.
pub fn run_train(args: &TrainArgs) -> anyhow::Result<ExitCode> {
    // Each step frees and reallocates the same tensors: keep the memory (bench/README.md).
    crate::process::keep_freed_memory();
    // One pool of worker threads, not two spinning against each other (bench/README.md).
    crate::process::share_one_pool();
    let config = TrainConfig::load(&args.config)?;
    let gpu_memory = args
        .gpu_memory
        .as_deref()
        .map(|t| {
            quovla_train::plan::parse_bytes(t)
                .with_context(|| format!("--gpu-memory {t:?}: expected a size like 80GiB or 24GB"))
        })
        .transpose()?;
    if args.plan {
        let plan = quovla_model::threads::on_worker(|| quovla_train::trainer::plan_only(&config))
            .with_context(|| format!("planning {}", args.config.display()))?;
        let mut out = std::io::stdout().lock();
        if args.json {
            let largest = gpu_memory.and_then(|m| plan.largest_batch(m));
            serde_json::to_writer(
                &mut out,
                &serde_json::json!({"plan": plan, "cpu_total_bytes": plan.cpu_total_bytes(), "largest_batch": largest}),
            )?;
            writeln!(out)?;
        } else {
            for line in quovla_train::plan::render(&plan, gpu_memory) {
                writeln!(out, "{line}")?;
            }
        }
        return Ok(ExitCode::SUCCESS);
    }
    crate::stale::clean_inside(
        &config
            .output
            .join(quovla_train::checkpoint::CHECKPOINTS_DIR),
    );
    let options = TrainOptions {
        resume: args.resume,
        stop_at: args.stop_at,
        no_checkpoints: args.no_checkpoints,
        device: device(&args.device)?,
    };
    let show = !args.quiet && std::io::stderr().is_terminal();
    let bar = indicatif::ProgressBar::hidden();
    let mut lines = Vec::new();
    // The whole run on a rayon worker, so the products' parallel calls do not cross threads.
    let summary = quovla_model::threads::on_worker(|| train(&config, &options, |event| match event {
        Event::Start { step, total, parameters } => {
            if show {
                bar.set_draw_target(indicatif::ProgressDrawTarget::stderr());
                bar.set_length(total);
                bar.set_position(step);
                bar.set_style(
                    indicatif::ProgressStyle::with_template("{bar:30} {pos}/{len} steps {msg} [{elapsed} < {eta}]")
                        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
                );
            }
            if !args.quiet {
                eprintln!("training {} ({parameters} parameters) from step {step} to {total}", config.dataset.display());
            }
        }
        Event::Step(r) => {
            bar.set_position(r.step);
            bar.set_message(format!(
                "loss {:.4} l_q {:.4} l_tc {:.4} g {:.3} lr {:.2e} {:.1} samples/s",
                r.metrics.objective.loss, r.metrics.objective.l_q, r.metrics.objective.l_tc, r.metrics.gate, r.lr, r.samples_per_s
            ));
        }
        Event::Validation(v) => {
            let line = format!(
                "step {:>6}  validation: flow loss {:.4}  action MSE {:.5}  (mean-action baseline {:.5})",
                v.step, v.flow_loss, v.action_mse, v.baseline_mse
            );
            if !args.quiet {
                bar.suspend(|| eprintln!("{line}"));
            }
            lines.push(line);
        }
        Event::Plan(plan) => {
            if !args.quiet {
                for line in quovla_train::plan::render(plan, gpu_memory) {
                    eprintln!("{line}");
                }
            }
        }
        Event::ValidationOff(reason) => {
            bar.suspend(|| eprintln!("warning: {reason}"));
        }
        Event::Checkpoint(dir) => {
            if !args.quiet {
                bar.suspend(|| eprintln!("checkpoint {}", dir.display()));
            }
        }
    }))
    .with_context(|| format!("training with {}", args.config.display()))?;
    bar.finish_and_clear();
    if summary.prompts_cut > 0 {
        eprintln!(
            "warning: {} prompts were cut to the model's max_token_len of {} tokens; the longest has {} (raise `max_token_len` in the train config)",
            summary.prompts_cut, summary.max_token_len, summary.longest_prompt_tokens
        );
    }
    let mut out = std::io::stdout().lock();
    if args.json {
        serde_json::to_writer(&mut out, &summary)?;
        writeln!(out)?;
    } else {
        writeln!(
            out,
            "trained {} steps in {:.1} s",
            summary.steps, summary.seconds
        )?;
        if let Some(v) = &summary.validation {
            let ratio = v.baseline_mse / v.action_mse.max(1e-12);
            let verdict = if ratio >= 1.0 {
                format!("{ratio:.1}× below the baseline")
            } else {
                format!("{:.1}× above the baseline", 1.0 / ratio.max(1e-12))
            };
            writeln!(
                out,
                "validation action MSE {:.5} vs mean-action baseline {:.5} ({verdict}), flow loss {:.4}",
                v.action_mse, v.baseline_mse, v.flow_loss
            )?;
        }
        if let Some(c) = &summary.checkpoint {
            writeln!(out, "checkpoint {}", c.display())?;
        }
    }
    Ok(ExitCode::SUCCESS)
}

/// Runs `quovla sample`.
pub fn run_sample(args: &SampleArgs) -> anyhow::Result<ExitCode> {
    crate::process::share_one_pool();
    let device = device(&args.device)?;
    let policy = Policy::load(&args.checkpoint, &device)
        .with_context(|| format!("loading {}", args.checkpoint.display()))?;
    let frame = dataset_frame(
        &policy,
        &args.dataset,
        args.episode,
        args.frame.or(args.episode.map(|_| 0)),
    )?;
    let predicted =
        policy.sample_normalized(&frame.images, &frame.state, &frame.prompt, args.seed)?;
    let mse = {
        let (mut se, mut n) = (0f64, 0u64);
        for ((p, t), pad) in predicted
            .iter()
            .zip(&frame.actions)
            .zip(&frame.action_is_pad)
        {
            if !pad {
                for (a, b) in p.iter().zip(t) {
                    se += (f64::from(*a) - f64::from(*b)).powi(2);
                    n += 1;
                }
            }
        }
        se / n.max(1) as f64
    };
    let mut out = std::io::stdout().lock();
    if args.json {
        let doc = serde_json::json!({
            "checkpoint_step": policy.step(),
            "episode": frame.episode,
            "frame": frame.frame,
            "prompt": frame.prompt,
            "actions": predicted,
            "ground_truth": frame.actions,
            "action_is_pad": frame.action_is_pad,
            "mse": mse,
        });
        serde_json::to_writer(&mut out, &doc)?;
        writeln!(out)?;
    } else {
        writeln!(
            out,
            "episode {} frame {}: {:?} (checkpoint step {})",
            frame.episode,
            frame.frame,
            frame.prompt,
            policy.step()
        )?;
        writeln!(out, "step  predicted | ground truth")?;
        for (k, (p, t)) in predicted.iter().zip(&frame.actions).enumerate() {
            let fmt = |v: &[f32]| {
                v.iter()
                    .map(|x| format!("{x:8.4}"))
                    .collect::<Vec<_>>()
                    .join(" ")
            };
            let pad = if frame.action_is_pad[k] {
                "  (past the episode end)"
            } else {
                ""
            };
            writeln!(out, "{k:>4}  {} | {}{pad}", fmt(p), fmt(t))?;
        }
        writeln!(out, "MSE over steps inside the episode: {mse:.5}")?;
    }
    Ok(ExitCode::SUCCESS)
}
