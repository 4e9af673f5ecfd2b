//! How much each quotient route changes a fresh model's velocity, and what a training step
//! costs with it (DESIGN §15 "The quotient route"): for `tiny` and a `pi05`-shaped model (the
//! real widths, heads and head dims, fewer layers), random weights with every norm gain,
//! bias and adaRMS modulation off its init (as a pretrained model's are), the model bench's
//! batch (two cameras, byte prompts); prints
//! `‖v_q − v_r‖ / ‖v_r‖` at step 0 for `per_layer` and `final` (the block freshly
//! initialized, the expert's prefix projections copied from the VLM's, as loading π0.5 does)
//! and the seconds of one loss + backward.
//!
//! ```sh
//! cargo run --release -p quovla-model --example route_perturbation [-- --layers N]
//! ```

use std::time::Instant;

use candle_core::{Device, Tensor};
use quovla_model::config::Init;
use quovla_model::{ModelConfig, ObjectiveConfig, QuoVla, QuotientRoute, Rng};

type BoxResult<T> = Result<T, Box<dyn std::error::Error>>;

#[path = "../benches/common/batch.rs"]
mod bench_batch;
use bench_batch::batch;

/// Every zero- or one-initialized parameter outside the quotient block gets `N(0, 0.2²)`
/// added, so the model looks pretrained rather than fresh (a fresh expert ignores its prefix).
fn pretrained_like(config: ModelConfig, seed: u64) -> BoxResult<QuoVla> {
    let m = QuoVla::new(config.clone(), seed, &Device::Cpu)?;
    for spec in config.param_specs() {
        if matches!(spec.init, Init::Normal(_)) || spec.name.starts_with("quovla.") {
            continue;
        }
        let base = m.params().get(&spec.name)?;
        let mut rng = Rng::derive(seed ^ 0x9e37, &spec.name);
        let noise = Tensor::from_vec(
            rng.normal_vec(base.elem_count(), 0.2),
            base.shape(),
            &Device::Cpu,
        )?;
        m.params()
            .set(&spec.name, &(base + noise)?, "pretrained-like")?;
    }
    // As loading π0.5 does for the final route: the expert's prefix projections start as
    // the VLM's own.
    for i in 0..config.expert.layers {
        for proj in ["k_proj", "v_proj"] {
            let dst = format!("quovla.expert_prefix.layers.{i}.{proj}.weight");
            if m.params().contains(&dst) {
                let src = format!(
                    "paligemma_with_expert.paligemma.model.language_model.layers.{i}.self_attn.{proj}.weight"
                );
                let v = m.params().get(&src)?.detach();
                m.params().set(&dst, &v, &src)?;
            }
        }
    }
    Ok(m)
}

fn norm(t: &Tensor) -> BoxResult<f32> {
    Ok(t.sqr()?.sum_all()?.sqrt()?.to_scalar::<f32>()?)
}

fn main() -> BoxResult<()> {
    let args: Vec<String> = std::env::args().collect();
    let layers = args
        .iter()
        .position(|a| a == "--layers")
        .and_then(|i| args.get(i + 1))
        .map(|s| s.parse::<usize>())
        .transpose()?
        .unwrap_or(2);
    let mut pi05 = ModelConfig::pi05();
    pi05.preset = format!("pi05-shaped ({layers} layers)");
    pi05.vision.layers = layers;
    pi05.vlm.layers = layers;
    pi05.expert.layers = layers;
    pi05.vocab = 512;
    pi05.max_token_len = 48;
    println!("config\troute\trel_perturbation\tquant_error\tstep_s");
    for (base, b) in [(ModelConfig::tiny(), 8), (pi05, 1)] {
        for route in [QuotientRoute::PerLayer, QuotientRoute::Final] {
            let mut c = base.clone();
            c.quotient.route = route;
            let model = pretrained_like(c, 3)?;
            let (input, flow) = batch(&model, b)?;
            let br = model.branches(&input, &flow, true)?;
            let v_r = br.v_r.as_ref().ok_or("no raw branch")?;
            let rel = norm(&(&br.v_q - v_r)?)? / norm(v_r)?;
            let start = Instant::now();
            let out = model.loss(&input, &flow, &ObjectiveConfig::default())?;
            let _grads = out.loss.backward()?;
            let secs = start.elapsed().as_secs_f64();
            println!(
                "{}\t{route:?}\t{rel:.4}\t{:.4}\t{secs:.2}",
                base.preset, br.quotient.relative_error
            );
        }
    }
    Ok(())
}
