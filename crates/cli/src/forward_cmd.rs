//! `quovla forward`: one pass of a model over tensors a user supplies (the prefix, the
//! velocity at a given `(x_τ, τ)`, sampled actions from a given noise), written to a
//! safetensors file — to hold a model or a converted π0.5 checkpoint against another
//! implementation on the same numbers (docs/pi05.md).

use std::collections::HashMap;
use std::io::Write;
use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{bail, Context};
use quovla_model::{ModelConfig, QuoVla};

use crate::objective_cmd::save_safetensors_atomically;

/// Arguments of `quovla forward`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// The model's sizes: a preset name (`tiny`, `pi05`) or a JSON file of a model config
    /// (the `model` object of a checkpoint's `policy.json` has this form).
    #[arg(long, default_value = "pi05")]
    pub model: String,
    /// A folder of weights (openpi, LeRobot or PaliGemma `model.safetensors`); without it
    /// the model is freshly initialized from `--seed`.
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// Seed of a fresh model (and of the parameters a checkpoint does not hold).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// safetensors with `images`, `image_masks`, `token_ids`, `token_mask`, `x_t`, `tau`,
    /// `noise` (docs/pi05.md lists shapes).
    #[arg(long)]
    pub inputs: PathBuf,
    /// Where to write `prefix.*`, `v_raw`, `v_quantized` and `actions`.
    #[arg(long)]
    pub output: PathBuf,
    /// Euler steps of the sampler.
    #[arg(long, default_value_t = 10)]
    pub steps: usize,
}

/// Runs `quovla forward`.
pub fn run(args: &Args) -> anyhow::Result<ExitCode> {
    let config = match ModelConfig::preset(&args.model) {
        Some(c) => c,
        None => {
            let text = std::fs::read_to_string(&args.model).with_context(|| {
                format!(
                    "--model {}: neither a preset (tiny, pi05) nor a readable JSON file",
                    args.model
                )
            })?;
            serde_json::from_str(&text)
                .with_context(|| format!("{}: not a model config", args.model))?
        }
    };
    if args.steps == 0 {
        bail!("--steps must be at least 1");
    }
    let device = candle_core::Device::Cpu;
    let model = QuoVla::new(config, args.seed, &device).context("building the model")?;
    if let Some(w) = &args.weights {
        let report = quovla_model::weights::load_pretrained(&model, w)
            .with_context(|| format!("loading {}", w.display()))?;
        eprintln!(
            "loaded {} tensors from {} ({} fresh)",
            report.loaded,
            w.display(),
            report.fresh.len()
        );
    }
    let tensors: HashMap<String, candle_core::Tensor> =
        candle_core::safetensors::load(&args.inputs, &device)
            .with_context(|| format!("reading {}", args.inputs.display()))?;
    let out = quovla_model::forward::run(&model, &tensors, args.steps)
        .with_context(|| format!("{}", args.inputs.display()))?;
    let out: HashMap<String, candle_core::Tensor> = out.into_iter().collect();
    save_safetensors_atomically(&out, &args.output)?;
    writeln!(std::io::stdout().lock(), "wrote {}", args.output.display())?;
    Ok(ExitCode::SUCCESS)
}
