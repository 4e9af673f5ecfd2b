//! What the model's integration tests share.
// Each test module uses a part of it.
#![allow(dead_code, clippy::unwrap_used)]

use candle_core::{Device, Tensor};
use quovla_model::config::{Init, ModelConfig};
use quovla_model::params::fresh;
use quovla_model::{FlowNoise, PrefixInput, PromptFormat, QuoVla, Rng, Tokenizer, TrainInput};

/// `max |a − b|` over all elements.
pub fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
    (a - b)
        .unwrap()
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap()
}

/// A fresh model whose zero-initialized modulation and norm weights are moved off zero (a
/// "trained" state): at openpi's initialization the adaRMS gates are 0, so the expert's
/// attention and MLP weights get no gradient on the first step by design.
pub fn perturbed(config: ModelConfig) -> QuoVla {
    let model = QuoVla::new(config.clone(), 11, &Device::Cpu).unwrap();
    for spec in config.param_specs() {
        if matches!(spec.init, Init::Zeros | Init::Ones | Init::Constant(_))
            && spec.name != "quovla.quotient.alpha"
        {
            let mut s = spec.clone();
            s.init = Init::Normal(0.05);
            let noise = fresh(&s, 99, &Device::Cpu).unwrap();
            let base = model.params().get(&spec.name).unwrap().detach();
            model
                .params()
                .set(&spec.name, &(base + noise).unwrap(), "test")
                .unwrap();
        }
    }
    model
}

/// A batch of two samples for `model` (two cameras, byte prompts, state).
pub fn batch(model: &QuoVla, seed: u64) -> (TrainInput, FlowNoise) {
    let c = model.config();
    let (d, b, s) = (Device::Cpu, 2, c.vision.image_size);
    let mut rng = Rng::new(seed);
    let mut img = || {
        Tensor::from_vec(rng.normal_vec(b * 3 * s * s, 0.5), (b, 3, s, s), &d)
            .unwrap()
            .clamp(-1.0, 1.0)
            .unwrap()
    };
    let images = vec![img(), img()];
    let tokens = (0..b)
        .map(|i| {
            let mut t = Tokenizer::Bytes
                .encode(&format!("stack block {i}"), None, PromptFormat::Plain, 16)
                .unwrap();
            for id in &mut t.ids {
                *id %= c.vocab as u32;
            }
            t
        })
        .collect();
    let mut rng = Rng::new(seed + 1);
    let actions = Tensor::from_vec(
        rng.normal_vec(b * c.horizon * c.action_dim, 0.5),
        (b, c.horizon, c.action_dim),
        &d,
    )
    .unwrap();
    let state =
        Tensor::from_vec(rng.normal_vec(b * c.action_dim, 0.5), (b, c.action_dim), &d).unwrap();
    let flow = FlowNoise::draw(&mut rng, b, c.horizon, c.action_dim, &d).unwrap();
    let input = TrainInput {
        prefix: PrefixInput {
            images,
            image_masks: vec![vec![true; b], vec![true, false]],
            tokens,
            state: Some(state),
        },
        actions,
        real_action_dims: c.action_dim - 1,
        vlm_frozen: false,
    };
    (input, flow)
}

/// `max |a − b| / max(max |b|, floor)`.
pub fn rel_diff(a: &Tensor, b: &Tensor, floor: f32) -> f32 {
    let diff = (a - b).unwrap().abs().unwrap().max_all().unwrap();
    let scale = b.abs().unwrap().max_all().unwrap();
    diff.to_scalar::<f32>().unwrap() / scale.to_scalar::<f32>().unwrap().max(floor)
}
