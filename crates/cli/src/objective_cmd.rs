//! `quovla objective`: evaluates the QuoVLA objective's pieces (DESIGN §6) on tensors a user
//! supplies, through the same functions the trainer calls, so anyone can check them against
//! their own reading of the equations.

use std::collections::HashMap;
use std::io::Write;
use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use quovla_model::objective::{evaluate_pieces, PiecesOptions};

/// Arguments of `quovla objective`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// float32 safetensors with `h_att [B,M,d]`, `grad_out [B,M,d]`, `v_q`, `v_r`, `u [B,T,D]`
    /// (real action dims only).
    #[arg(long)]
    pub input: PathBuf,
    /// Where to write `h_hat` (= Q_b(h_att) through the gated STE) and `grad_h_att` (the
    /// gradient reaching h_att when grad_out flows into h_hat).
    #[arg(long)]
    pub output: PathBuf,
    /// Quantizer bits b.
    #[arg(long, default_value_t = 8)]
    pub bits: u32,
    /// The gate parameter α.
    #[arg(long, default_value_t = 0.0, allow_negative_numbers = true)]
    pub alpha: f64,
    /// The gate's lower bound g_min.
    #[arg(long = "g-min", default_value_t = 0.1)]
    pub g_min: f64,
    /// λ1 (first differences in C(v)).
    #[arg(long, default_value_t = 1.0)]
    pub lambda1: f64,
    /// λ2 (second differences in C(v)).
    #[arg(long, default_value_t = 1.0)]
    pub lambda2: f64,
    /// The ε of N(v) = (v − mean_t) / (std_t + ε).
    #[arg(long = "std-eps", default_value_t = quovla_model::config::DEFAULT_STD_EPS)]
    pub std_eps: f64,
    /// Print one JSON object (the default prints the same numbers as text).
    #[arg(long)]
    pub json: bool,
}

/// Writes `tensors` to `path` beside it and renames, so a failure leaves no half file.
pub fn save_safetensors_atomically(
    tensors: &HashMap<String, candle_core::Tensor>,
    path: &std::path::Path,
) -> anyhow::Result<()> {
    quovla_atomic::replace_file(path, |tmp| {
        candle_core::safetensors::save(tensors, tmp).map_err(std::io::Error::other)
    })
    .with_context(|| format!("writing {}", path.display()))
}

/// Runs `quovla objective`.
pub fn run(args: &Args) -> anyhow::Result<ExitCode> {
    let tensors: HashMap<String, candle_core::Tensor> =
        candle_core::safetensors::load(&args.input, &candle_core::Device::Cpu)
            .with_context(|| format!("reading {}", args.input.display()))?;
    let options = PiecesOptions {
        bits: args.bits,
        alpha: args.alpha,
        g_min: args.g_min,
        lambda1: args.lambda1,
        lambda2: args.lambda2,
        std_eps: args.std_eps,
    };
    let (pieces, h_hat, grad) =
        evaluate_pieces(&tensors, &options).with_context(|| format!("{}", args.input.display()))?;
    let out: HashMap<String, candle_core::Tensor> = [
        ("h_hat".to_string(), h_hat),
        ("grad_h_att".to_string(), grad),
    ]
    .into();
    save_safetensors_atomically(&out, &args.output)?;
    let mut stdout = std::io::stdout().lock();
    if args.json {
        serde_json::to_writer(&mut stdout, &pieces)?;
        writeln!(stdout)?;
    } else {
        writeln!(
            stdout,
            "gate {:.6}  l_q {:.6}  c_q {:.6}  c_r {:.6}  l_tc {:.6}\nwrote h_hat and grad_h_att to {}",
            pieces.gate,
            pieces.l_q,
            pieces.c_q,
            pieces.c_r,
            pieces.l_tc,
            args.output.display()
        )?;
    }
    Ok(ExitCode::SUCCESS)
}
