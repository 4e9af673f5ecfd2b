//! How a step runs ([`Execution`]): with activation checkpointing, a step whose vision and
//! VLM layers are run again in the backward pass has the loss and the gradients of the step
//! that keeps every activation; with bf16 matrix products, the step's numbers are rounded
//! but close to f32's, and every gradient is still there, in f32.
#![allow(clippy::unwrap_used)]

use candle_core::{DType, Tensor};
use quovla_model::config::{LoraConfig, ModelConfig};
use quovla_model::{Execution, ObjectiveConfig, QuoVla, QuotientRoute, RawRoute};

use crate::common::{batch, perturbed, rel_diff};

/// Loss and every parameter's gradient of one step, by name.
fn step(
    model: &QuoVla,
    objective: &ObjectiveConfig,
    frozen: bool,
) -> (f32, Vec<(String, Option<Tensor>)>) {
    let (mut input, flow) = batch(model, 7);
    input.vlm_frozen = frozen;
    let out = model.loss(&input, &flow, objective).unwrap();
    let loss = out.metrics.objective.loss;
    // Frozen, the VLM's layers drop their activations as they go; the quotient route's
    // still train, and are checkpointed.
    assert_eq!(
        out.tape.is_empty(),
        !model.execution().recompute_layers,
        "a tape exactly when layers are checkpointed"
    );
    let grads = model.gradients(out.loss, out.tape).unwrap();
    let by_name = model
        .params()
        .vars()
        .into_iter()
        .map(|(name, var)| (name, grads.get(var.as_tensor()).cloned()))
        .collect();
    (loss, by_name)
}

/// The worst relative gradient difference between a checkpointed step and a plain one, and
/// how many gradients were compared; panics when their losses or gradient sets differ.
fn compare(config: ModelConfig, objective: &ObjectiveConfig, frozen: bool) -> (f32, usize) {
    let plain = perturbed(config);
    let checkpointed = plain.clone().with_execution(Execution {
        recompute_layers: true,
        ..Execution::default()
    });
    let (loss_p, grads_p) = step(&plain, objective, frozen);
    let (loss_c, grads_c) = step(&checkpointed, objective, frozen);
    assert_eq!(
        loss_p.to_bits(),
        loss_c.to_bits(),
        "loss {loss_p} vs {loss_c}"
    );
    let mut worst = 0f32;
    let mut compared = 0;
    for ((name, gp), (_, gc)) in grads_p.iter().zip(&grads_c) {
        match (gp, gc) {
            (Some(gp), Some(gc)) => {
                // The floor: the attention key biases' gradients are zero but for rounding
                // (softmax ignores a constant per row), 1e-10 either way.
                worst = worst.max(rel_diff(gc, gp, 1e-4));
                compared += 1;
            }
            (None, None) => {}
            _ => panic!("{name}: a gradient with checkpointing or without it only"),
        }
    }
    (worst, compared)
}

#[test]
fn checkpointed_layers_give_the_same_loss_and_gradients() {
    let base = ModelConfig::tiny();
    let mut final_route = base.clone();
    final_route.quotient.route = QuotientRoute::Final;
    let mut lora = base.clone();
    lora.lora = Some(LoraConfig {
        rank: 4,
        alpha: 8.0,
    });
    let trained_raw = ObjectiveConfig {
        raw_route: RawRoute::Trained,
        ..ObjectiveConfig::default()
    };
    let cases = [
        (
            "per-layer route",
            base.clone(),
            ObjectiveConfig::default(),
            100,
        ),
        ("final route", final_route, ObjectiveConfig::default(), 110),
        ("raw route trained", base.clone(), trained_raw, 100),
        ("LoRA", lora, ObjectiveConfig::default(), 110),
    ];
    for (what, config, objective, at_least) in cases {
        let (worst, compared) = compare(config, &objective, false);
        // Observed: the final route bit for bit; the others ≤ 2.6e-6 of the largest (sums
        // over several backward passes added in another order).
        assert!(
            worst <= 1e-5,
            "{what}: gradients differ by {worst} of their largest"
        );
        assert!(compared >= at_least, "{what}: only {compared} gradients");
        eprintln!("{what}: {compared} gradients, worst relative difference {worst:e}");
    }
    // A frozen VLM: only the quotient route is recorded.
    let (worst, compared) = compare(base, &ObjectiveConfig::default(), true);
    assert!(worst <= 1e-5, "frozen VLM: gradients differ by {worst}");
    assert!(compared >= 30, "frozen VLM: only {compared} gradients");
}

#[test]
fn bf16_matrix_products_round_and_stay_close_to_f32() {
    let f32_model = perturbed(ModelConfig::tiny());
    let bf16 = Execution {
        bf16_matmuls: true,
        ..Execution::default()
    };
    let bf16_model = f32_model.clone().with_execution(bf16);
    let objective = ObjectiveConfig::default();
    let (loss_f, grads_f) = step(&f32_model, &objective, false);
    let (loss_b, grads_b) = step(&bf16_model, &objective, false);
    // Rounded (bf16 keeps 8 significant bits), but close.
    assert_ne!(loss_f.to_bits(), loss_b.to_bits(), "bf16 changed nothing");
    let off = (loss_f - loss_b).abs() / loss_f.abs();
    assert!(off <= 1e-2, "loss {loss_b} in bf16 vs {loss_f}: {off}");
    let mut worst = (0f32, String::new());
    for ((name, gf), (_, gb)) in grads_f.iter().zip(&grads_b) {
        match (gf, gb) {
            (Some(gf), Some(gb)) => {
                assert_eq!(
                    gb.dtype(),
                    DType::F32,
                    "{name}: the master weight's gradient"
                );
                let r = rel_diff(gb, gf, 1e-4);
                if r > worst.0 {
                    worst = (r, name.clone());
                }
            }
            (None, None) => {}
            _ => panic!("{name}: a gradient in one precision only"),
        }
    }
    // Observed: ≤ 3 % of a gradient's largest entry.
    assert!(
        worst.0 <= 0.1,
        "{}: gradients differ by {}",
        worst.1,
        worst.0
    );
    eprintln!(
        "bf16: loss {loss_b} vs {loss_f}; worst gradient {} ({})",
        worst.0, worst.1
    );
    // Checkpointing recomputes the same rounded numbers.
    let both = f32_model.with_execution(Execution {
        recompute_layers: true,
        ..bf16
    });
    let (loss_both, _) = step(&both, &objective, false);
    assert_eq!(loss_both.to_bits(), loss_b.to_bits());
}
