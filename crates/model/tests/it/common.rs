//! What the model's integration tests share.
// Each test module uses a part of it.
#![allow(dead_code, clippy::unwrap_used)]

use candle_core::{Device, Tensor};
use quovla_model::config::{Init, ModelConfig};
use quovla_model::params::fresh;
use quovla_model::QuoVla;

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
