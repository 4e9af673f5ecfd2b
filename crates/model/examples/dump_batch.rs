//! Writes the `tiny` model's fresh parameters and one training batch (built as
//! `benches/model.rs` builds it) to safetensors files, and prints the objective's pieces for
//! that batch, so `bench/torch_tiny.py --check WEIGHTS INPUTS` can recompute them in PyTorch.
//!
//! ```sh
//! cargo run --release -p quovla-model --example dump_batch -- OUT_DIR [SEED] [--perturb STD]
//! ```
//!
//! The fresh model is used as it is. At init the expert's adaRMS gates are zero, so the
//! expert's output does not depend on the prefix: `v_q = v_r` exactly, `L_tc = 0` with every
//! sample at the hinge's kink, and no gradient reaches the VLM. `--perturb STD` (not the
//! default) overwrites every zero-initialized parameter (adaRMS dense layers, Gemma norms,
//! biases) with `N(0, STD²)` drawn from `Rng::derive(seed, "perturb.<name>")`, so that the
//! whole graph, both branches and the hinge are exercised.
//!
//! `OUT_DIR/weights.safetensors`: every parameter under its `ModelConfig::param_specs()` name
//! (`Params::save`). `OUT_DIR/inputs.safetensors`: the batch (`images` `[C, B, 3, S, S]`,
//! `image_masks` `[C, B]` u8, `token_ids` `[B, L]` i64, `token_mask` `[B, L]` u8, `actions`,
//! `noise` `[B, T, D]`, `tau` `[B]`, `real_action_dims` `[1]` i64), and the Rust side's
//! intermediate values under `ref.` (`ref.hidden` = H, `ref.v_q`, `ref.v_r`) and the gradient
//! of the loss for every parameter under `grad.<name>`, to locate a disagreement.
//! `OUT_DIR/rust_loss.json`: the printed numbers.

use std::collections::HashMap;
use std::path::PathBuf;

use candle_core::{DType, Device, Tensor};
use quovla_model::config::Init;
use quovla_model::{ModelConfig, ObjectiveConfig, QuoVla, Rng};

type BoxResult<T> = Result<T, Box<dyn std::error::Error>>;

#[path = "../benches/common/batch.rs"]
mod bench_batch;
use bench_batch::batch;

fn main() -> BoxResult<()> {
    const USAGE: &str = "usage: dump_batch OUT_DIR [SEED] [--perturb STD]";
    let mut out = None;
    let mut seed: u64 = 0;
    let mut perturb: Option<f64> = None;
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        if a == "--perturb" {
            perturb = Some(args.next().ok_or(USAGE)?.parse()?);
        } else if out.is_none() {
            out = Some(PathBuf::from(a));
        } else {
            seed = a.parse()?;
        }
    }
    let out = out.ok_or(USAGE)?;
    std::fs::create_dir_all(&out)?;
    let d = Device::Cpu;
    let b = 8;
    let config = ModelConfig::tiny();
    let model = QuoVla::new(config.clone(), seed, &d)?;
    if let Some(std) = perturb {
        for spec in config.param_specs() {
            if spec.init == Init::Zeros {
                let n: usize = spec.shape.iter().product();
                let mut rng = Rng::derive(seed, &format!("perturb.{}", spec.name));
                let v = Tensor::from_vec(rng.normal_vec(n, std), spec.shape.as_slice(), &d)?;
                model.params().set(&spec.name, &v, "--perturb")?;
            }
        }
    }
    let (input, flow) = batch(&model, b)?;
    let objective = ObjectiveConfig::default();

    let weights = out.join("weights.safetensors");
    model.params().save(&weights)?;

    let step = model.loss(&input, &flow, &objective)?;
    let grads = step.loss.backward()?;
    let m = step.metrics;

    // The intermediate values (the same functions `loss` calls, on the same batch).
    let prefix = model.prefix(&input.prefix)?;
    let branches = model.branches(&input, &flow, true)?;

    let mut t: HashMap<String, Tensor> = HashMap::new();
    t.insert(
        "images".into(),
        Tensor::stack(&input.prefix.images, 0)?.contiguous()?,
    );
    let cams = input.prefix.image_masks.len();
    let im: Vec<u8> = input
        .prefix
        .image_masks
        .iter()
        .flatten()
        .map(|&x| u8::from(x))
        .collect();
    t.insert("image_masks".into(), Tensor::from_vec(im, (cams, b), &d)?);
    let l = input.prefix.tokens[0].ids.len();
    let ids: Vec<i64> = input
        .prefix
        .tokens
        .iter()
        .flat_map(|t| t.ids.iter().map(|&i| i64::from(i)))
        .collect();
    let mask: Vec<u8> = input
        .prefix
        .tokens
        .iter()
        .flat_map(|t| t.mask.iter().map(|&x| u8::from(x)))
        .collect();
    t.insert("token_ids".into(), Tensor::from_vec(ids, (b, l), &d)?);
    t.insert("token_mask".into(), Tensor::from_vec(mask, (b, l), &d)?);
    t.insert("actions".into(), input.actions.clone());
    t.insert("noise".into(), flow.noise.clone());
    t.insert("tau".into(), Tensor::from_slice(&flow.tau, b, &d)?);
    t.insert(
        "real_action_dims".into(),
        Tensor::from_vec(vec![input.real_action_dims as i64], 1, &d)?,
    );
    t.insert("ref.hidden".into(), prefix.hidden.detach());
    t.insert("ref.v_q".into(), branches.v_q.detach());
    if let Some(v_r) = &branches.v_r {
        t.insert("ref.v_r".into(), v_r.clone());
    }
    let mut missing = Vec::new();
    for (name, var) in model.params().vars() {
        match grads.get(var.as_tensor()) {
            Some(g) => {
                t.insert(format!("grad.{name}"), g.to_dtype(DType::F32)?);
            }
            None => missing.push(name),
        }
    }
    let inputs = out.join("inputs.safetensors");
    candle_core::safetensors::save(&t, &inputs)?;

    let json = serde_json::json!({
        "seed": seed,
        "perturb": perturb,
        "batch": b,
        "loss": m.objective.loss,
        "l_q": m.objective.l_q,
        "l_tc": m.objective.l_tc,
        "l_r": m.objective.l_r,
        "c_q": m.objective.c_q,
        "c_r": m.objective.c_r,
        "hinge_active": m.objective.hinge_active,
        "gate": m.gate,
        "quant_error": m.quant_error,
        "params_without_grad": missing,
    });
    std::fs::write(
        out.join("rust_loss.json"),
        serde_json::to_string_pretty(&json)?,
    )?;
    println!("weights: {}", weights.display());
    println!("inputs:  {}", inputs.display());
    println!(
        "rust  l_q {:.7}  l_tc {:.7}  loss {:.7}  c_q {:.7}  c_r {:.7}  gate {:.6}  quant_error {:.7}",
        m.objective.l_q,
        m.objective.l_tc,
        m.objective.loss,
        m.objective.c_q,
        m.objective.c_r.unwrap_or(f32::NAN),
        m.gate,
        m.quant_error
    );
    if !missing.is_empty() {
        println!("parameters without a gradient: {missing:?}");
    }
    Ok(())
}
