//! Gradients reach every parameter, never through the raw branch, and every ablation of the
//! paper's Table 5 is a switch that changes what it should.
#![allow(clippy::unwrap_used)]

use crate::common::{max_abs_diff, perturbed};

use candle_core::{DType, Device, Tensor};
use quovla_model::config::{ModelConfig, Ste};
use quovla_model::{
    FlowNoise, ObjectiveConfig, PrefixInput, PromptFormat, QuoVla, RawRoute, Rng, Tokenizer,
    TrainInput,
};

/// A batch with two cameras (the second camera missing for sample 1) and byte prompts.
fn batch(model: &QuoVla, b: usize, seed: u64) -> (TrainInput, FlowNoise) {
    let c = model.config();
    let d = Device::Cpu;
    let s = c.vision.image_size;
    let mut rng = Rng::new(seed);
    let img = |rng: &mut Rng| {
        Tensor::from_vec(rng.normal_vec(b * 3 * s * s, 0.5), (b, 3, s, s), &d)
            .unwrap()
            .clamp(-1.0, 1.0)
            .unwrap()
    };
    let images = vec![img(&mut rng), img(&mut rng)];
    let image_masks = vec![vec![true; b], (0..b).map(|i| i != 1).collect()];
    let tok = Tokenizer::Bytes;
    let tokens = (0..b)
        .map(|i| {
            tok.encode(
                &format!("move to the block {i}"),
                None,
                PromptFormat::Plain,
                c.max_token_len.min(24),
            )
            .unwrap()
        })
        .map(|mut t| {
            for id in &mut t.ids {
                *id %= c.vocab as u32;
            }
            t
        })
        .collect();
    let actions = Tensor::from_vec(
        rng.normal_vec(b * c.horizon * c.action_dim, 0.5),
        (b, c.horizon, c.action_dim),
        &d,
    )
    .unwrap();
    let flow = FlowNoise::draw(&mut rng, b, c.horizon, c.action_dim, &d).unwrap();
    (
        TrainInput {
            prefix: PrefixInput {
                images,
                image_masks,
                tokens,
                state: Some(
                    Tensor::from_vec(rng.normal_vec(b * c.action_dim, 0.5), (b, c.action_dim), &d)
                        .unwrap(),
                ),
            },
            actions,
            real_action_dims: 7,
            vlm_frozen: false,
        },
        flow,
    )
}

fn assert_every_parameter_learns(model: &QuoVla, objective: &ObjectiveConfig) {
    let (input, flow) = batch(model, 2, 3);
    let out = model.loss(&input, &flow, objective).unwrap();
    assert!(out.metrics.objective.loss.is_finite());
    let grads = out.loss.backward().unwrap();
    let unreached = model.config().unreached_by_actions();
    let mut dead = Vec::new();
    for (name, var) in model.params().vars() {
        if unreached.contains(&name) {
            // π0.5's last VLM layer after its keys/values and the final norm: exactly these
            // get nothing.
            if let Some(g) = grads.get(var.as_tensor()) {
                let v = g.flatten_all().unwrap().to_vec1::<f32>().unwrap();
                assert!(v.iter().all(|&x| x == 0.0), "{name} is listed as unreached");
            }
            continue;
        }
        match grads.get(var.as_tensor()) {
            None => dead.push(format!("{name}: no gradient")),
            Some(g) => {
                let v = g.flatten_all().unwrap().to_vec1::<f32>().unwrap();
                if v.iter().any(|x| !x.is_finite()) {
                    dead.push(format!("{name}: non-finite gradient"));
                } else if v.iter().all(|&x| x == 0.0) {
                    dead.push(format!("{name}: zero gradient"));
                }
            }
        }
    }
    assert!(
        dead.is_empty(),
        "{} parameters do not learn:\n{}",
        dead.len(),
        dead.join("\n")
    );
}

#[test]
fn every_tiny_parameter_receives_a_finite_nonzero_gradient() {
    assert_every_parameter_learns(&perturbed(ModelConfig::tiny()), &ObjectiveConfig::default());
}

#[test]
fn every_pi05_shaped_parameter_receives_a_finite_nonzero_gradient() {
    // The pi05 preset's widths, heads and head dims, one layer of each stack, a small
    // vocabulary and small images so the test runs in seconds on a CPU: every kind of
    // parameter pi05 has, with its real shape apart from layer count, vocabulary and the
    // position table.
    let mut c = ModelConfig::pi05();
    c.vision.layers = 1;
    c.vision.image_size = 28;
    c.vlm.layers = 1;
    c.expert.layers = 1;
    c.vocab = 300;
    c.max_token_len = 16;
    c.horizon = 10;
    assert_every_parameter_learns(&perturbed(c), &ObjectiveConfig::default());
}

#[test]
fn every_parameter_learns_under_each_ablation() {
    let mut standard = ModelConfig::tiny();
    standard.quotient.ste = Ste::Standard;
    let mut two = ModelConfig::tiny();
    two.quotient.layers = 2;
    two.quotient.bits = 4;
    let mut none = ModelConfig::tiny();
    none.quotient.enabled = false;
    let mut state_cond = ModelConfig::tiny();
    state_cond.state_cond = true;
    for c in [standard, two, none, state_cond] {
        assert_every_parameter_learns(&perturbed(c), &ObjectiveConfig::default());
    }
    let no_dual = ObjectiveConfig {
        dual_branch: false,
        ..Default::default()
    };
    assert_every_parameter_learns(&perturbed(ModelConfig::tiny()), &no_dual);
}

/// The parameter `name` of `model`.
fn var(model: &QuoVla, name: &str) -> candle_core::Var {
    model
        .params()
        .vars()
        .into_iter()
        .find(|(n, _)| n == name)
        .unwrap()
        .1
}

/// The objective on the batch's 7 real dims with `v_r` replaced by a plain tensor of its
/// values (no graph at all).
fn hinge_against_a_plain_copy(
    br: &quovla_model::model::Branches,
    cfg: &ObjectiveConfig,
) -> quovla_model::objective::ObjectiveOutput {
    let v_r = br.v_r.as_ref().unwrap();
    let constant = Tensor::from_vec(
        v_r.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
        v_r.dims(),
        &Device::Cpu,
    )
    .unwrap();
    let real = |t: &Tensor| t.narrow(2, 0, 7).unwrap();
    quovla_model::objective::objective(&real(&br.v_q), Some(&real(&constant)), &real(&br.u), cfg)
        .unwrap()
}

#[test]
fn the_raw_branch_is_a_constant_reference() {
    let model = perturbed(ModelConfig::tiny());
    let (input, flow) = batch(&model, 2, 5);
    let br = model.branches(&input, &flow, true).unwrap();
    let v_r = br.v_r.clone().unwrap();
    assert!(!v_r.track_op(), "v_r carries no graph");
    assert!(br.v_q.track_op());
    // The loss through the model equals the objective with v_r replaced by a plain tensor
    // of the same values, and so do all gradients: nothing flows through the raw branch.
    let cfg = ObjectiveConfig {
        lambda_tc: 5.0,
        raw_route: RawRoute::Reference,
        ..Default::default()
    };
    let out = model.loss(&input, &flow, &cfg).unwrap();
    assert!(out.metrics.objective.c_r.is_some());
    assert_eq!(out.metrics.objective.l_r, None);
    let manual = hinge_against_a_plain_copy(&br, &cfg);
    assert_eq!(out.metrics.objective.loss, manual.metrics.loss);
    let g1 = out.loss.backward().unwrap();
    let g2 = manual.loss.backward().unwrap();
    for (name, var) in model.params().vars() {
        let a = g1
            .get(var.as_tensor())
            .map(|g| g.flatten_all().unwrap().to_vec1::<f32>().unwrap());
        let b = g2
            .get(var.as_tensor())
            .map(|g| g.flatten_all().unwrap().to_vec1::<f32>().unwrap());
        assert_eq!(a, b, "{name}");
    }
}

#[test]
fn switches_do_what_table_5_says() {
    // No quantization: H̃ = H, no raw branch, L = L_q.
    let mut c = ModelConfig::tiny();
    c.quotient.enabled = false;
    let model = QuoVla::new(c, 1, &Device::Cpu).unwrap();
    let (input, flow) = batch(&model, 2, 1);
    let m = model
        .loss(&input, &flow, &ObjectiveConfig::default())
        .unwrap()
        .metrics;
    assert_eq!(m.objective.c_r, None);
    assert_eq!(m.objective.loss, m.objective.l_q);
    assert_eq!(m.gate, 1.0);
    assert_eq!(m.quant_error, 0.0);
    // Standard STE: g ≡ 1.
    let mut c = ModelConfig::tiny();
    c.quotient.ste = Ste::Standard;
    assert_eq!(
        QuoVla::new(c, 1, &Device::Cpu)
            .unwrap()
            .gate_value()
            .unwrap(),
        1.0
    );
    // Gated: g = g_min + (1 − g_min) σ(0) = 0.55 at α = 0, g_min = 0.1.
    let model = QuoVla::new(ModelConfig::tiny(), 1, &Device::Cpu).unwrap();
    assert!((model.gate_value().unwrap() - 0.55).abs() < 1e-6);
    // No constraint: λ_tc = 0 leaves both routes' flow matching, L = L_q + L_r; with the
    // raw route only a reference, L = L_q although the raw branch runs.
    let (input, flow) = batch(&model, 2, 1);
    let no_constraint = ObjectiveConfig {
        lambda_tc: 0.0,
        ..Default::default()
    };
    let m = model.loss(&input, &flow, &no_constraint).unwrap().metrics;
    assert!(m.objective.c_r.is_some());
    let l_r = m.objective.l_r.expect("the raw route trains by default");
    assert_eq!(m.objective.loss, m.objective.l_q + l_r);
    let reference = ObjectiveConfig {
        raw_route: RawRoute::Reference,
        ..no_constraint.clone()
    };
    let m = model.loss(&input, &flow, &reference).unwrap().metrics;
    assert_eq!(m.objective.loss, m.objective.l_q);
    // Fewer bits quantize more coarsely.
    let mut errors = Vec::new();
    for bits in [4, 8, 16] {
        let mut c = ModelConfig::tiny();
        c.quotient.bits = bits;
        let model = QuoVla::new(c, 1, &Device::Cpu).unwrap();
        let (input, flow) = batch(&model, 2, 1);
        errors.push(
            model
                .loss(&input, &flow, &ObjectiveConfig::default())
                .unwrap()
                .metrics
                .quant_error,
        );
    }
    assert!(
        errors[0] > errors[1] && errors[1] > errors[2] && errors[2] > 0.0,
        "{errors:?}"
    );
}

#[test]
fn sampling_is_deterministic_and_shaped() {
    let model = perturbed(ModelConfig::tiny());
    let (input, _) = batch(&model, 2, 8);
    let c = model.config();
    let noise = Tensor::from_vec(
        Rng::new(4).normal_vec(2 * c.horizon * c.action_dim, 1.0),
        (2, c.horizon, c.action_dim),
        &Device::Cpu,
    )
    .unwrap();
    let a = model.sample_actions(&input.prefix, &noise, 10).unwrap();
    let b = model.sample_actions(&input.prefix, &noise, 10).unwrap();
    assert_eq!(a.dims(), &[2, c.horizon, c.action_dim]);
    assert!(!a.track_op());
    let (va, vb) = (
        a.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
        b.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
    );
    assert_eq!(va, vb);
    assert!(va.iter().all(|x| x.is_finite()));
    assert_ne!(va, noise.flatten_all().unwrap().to_vec1::<f32>().unwrap());
}

#[test]
fn gradient_descent_on_one_batch_lowers_the_loss() {
    let model = QuoVla::new(ModelConfig::tiny(), 2, &Device::Cpu).unwrap();
    let (input, flow) = batch(&model, 2, 6);
    let cfg = ObjectiveConfig::default();
    let first = model
        .loss(&input, &flow, &cfg)
        .unwrap()
        .metrics
        .objective
        .l_q;
    for _ in 0..15 {
        let out = model.loss(&input, &flow, &cfg).unwrap();
        let grads = out.loss.backward().unwrap();
        for (_, var) in model.params().vars() {
            if let Some(g) = grads.get(var.as_tensor()) {
                var.set(&(var.as_tensor() - (g * 0.02).unwrap()).unwrap())
                    .unwrap();
            }
        }
    }
    let last = model
        .loss(&input, &flow, &cfg)
        .unwrap()
        .metrics
        .objective
        .l_q;
    assert!(last < 0.8 * first, "L_q {first} → {last}");
    let _ = DType::F32;
}

#[test]
fn a_state_conditioned_model_needs_the_state() {
    let mut c = ModelConfig::tiny();
    c.state_cond = true;
    let model = QuoVla::new(c, 3, &Device::Cpu).unwrap();
    let (mut input, flow) = batch(&model, 2, 8);
    assert!(model
        .loss(&input, &flow, &ObjectiveConfig::default())
        .is_ok());
    input.prefix.state = Some(Tensor::zeros((2, 5), DType::F32, &Device::Cpu).unwrap());
    let err = model.loss(&input, &flow, &ObjectiveConfig::default());
    assert!(err.unwrap_err().to_string().contains("state"));
    input.prefix.state = None;
    let err = model.loss(&input, &flow, &ObjectiveConfig::default());
    assert!(err.unwrap_err().to_string().contains("no state given"));
}

#[test]
fn sampled_actions_depend_on_the_observation() {
    let mut c = ModelConfig::tiny();
    c.state_cond = true;
    let model = perturbed(c);
    let (input, _) = batch(&model, 2, 8);
    let (other, _) = batch(&model, 2, 9);
    let noise = Tensor::from_vec(
        Rng::new(1).normal_vec(2 * 50 * 32, 1.0),
        (2, 50, 32),
        &Device::Cpu,
    )
    .unwrap();
    let a = model.sample_actions(&input.prefix, &noise, 4).unwrap();
    let b = model.sample_actions(&other.prefix, &noise, 4).unwrap();
    let diff = max_abs_diff(&a, &b);
    assert!(diff > 1e-3, "the observation changes the sample by {diff}");
}

#[test]
fn zeroed_action_padding_makes_the_velocity_blind_to_the_padded_noise() {
    let velocity_change = |action_input_dims: Option<usize>| {
        let mut c = ModelConfig::tiny();
        c.action_input_dims = action_input_dims;
        let model = perturbed(c);
        let (input, flow) = batch(&model, 2, 12);
        let d = Device::Cpu;
        let prefix = model.prefix(&input.prefix).unwrap();
        let ctx = model.raw_context(&prefix).unwrap();
        let x_t =
            Tensor::from_vec(Rng::new(3).normal_vec(2 * 50 * 32, 1.0), (2, 50, 32), &d).unwrap();
        // Other values in dims 7..32 only: what padding carries.
        let real = x_t.narrow(2, 0, 7).unwrap();
        let other_pad =
            Tensor::from_vec(Rng::new(4).normal_vec(2 * 50 * 25, 1.0), (2, 50, 25), &d).unwrap();
        let x_other = Tensor::cat(&[&real, &other_pad], 2).unwrap();
        let v = model.velocity(&ctx, &x_t, &flow.tau).unwrap();
        let w = model.velocity(&ctx, &x_other, &flow.tau).unwrap();
        max_abs_diff(&v, &w)
    };
    assert_eq!(velocity_change(Some(7)), 0.0);
    assert!(
        velocity_change(None) > 1e-3,
        "openpi's default feeds every dim"
    );
    let mut c = ModelConfig::tiny();
    c.action_input_dims = Some(33);
    assert!(c.check().unwrap_err().contains("action_input_dims"));
}

#[test]
fn the_trained_raw_route_adds_its_flow_loss_and_keeps_the_hinge_reference_constant() {
    let model = perturbed(ModelConfig::tiny());
    let (input, flow) = batch(&model, 2, 6);
    let cfg = ObjectiveConfig {
        lambda_tc: 5.0,
        ..Default::default()
    };
    assert_eq!(cfg.raw_route, RawRoute::Trained);
    let out = model.loss(&input, &flow, &cfg).unwrap();
    let br = model
        .branches_for(&input, &flow, true, RawRoute::Trained)
        .unwrap();
    let v_r_graph = br.v_r_trained.clone().unwrap();
    assert!(v_r_graph.track_op(), "L_r trains through the raw route");
    let v_r = br.v_r.clone().unwrap();
    assert!(!v_r.track_op());
    // By hand: the hinge against a plain tensor of v_r's values, plus L_r on the graph.
    let hinge = hinge_against_a_plain_copy(&br, &cfg);
    let real = |t: &Tensor| t.narrow(2, 0, 7).unwrap();
    let l_r = (real(&v_r_graph) - real(&br.u))
        .unwrap()
        .sqr()
        .unwrap()
        .mean_all()
        .unwrap();
    let manual = (hinge.loss + &l_r).unwrap();
    assert_eq!(
        out.metrics.objective.l_r,
        Some(l_r.to_scalar::<f32>().unwrap())
    );
    assert_eq!(
        out.metrics.objective.loss,
        manual.to_scalar::<f32>().unwrap()
    );
    let g1 = out.loss.backward().unwrap();
    let g2 = manual.backward().unwrap();
    for (name, var) in model.params().vars() {
        match (g1.get(var.as_tensor()), g2.get(var.as_tensor())) {
            (Some(a), Some(b)) => {
                let d = max_abs_diff(a, b);
                let scale = b
                    .abs()
                    .unwrap()
                    .max_all()
                    .unwrap()
                    .to_scalar::<f32>()
                    .unwrap();
                assert!(d <= 1e-5 * scale.max(1e-3), "{name}: {d} of {scale}");
            }
            (None, None) => {}
            _ => panic!("{name}: a gradient on one side only"),
        }
    }
}

#[test]
fn no_dual_branch_and_no_constraint_are_different_ablations() {
    let model = perturbed(ModelConfig::tiny());
    let (input, flow) = batch(&model, 2, 8);
    let grads = |cfg: &ObjectiveConfig| {
        let out = model.loss(&input, &flow, cfg).unwrap();
        (out.metrics.objective.loss, out.loss.backward().unwrap())
    };
    let (l_dual, g_dual) = grads(&ObjectiveConfig {
        dual_branch: false,
        ..Default::default()
    });
    let (l_constraint, g_constraint) = grads(&ObjectiveConfig {
        lambda_tc: 0.0,
        ..Default::default()
    });
    assert_ne!(l_dual, l_constraint, "L_q vs L_q + L_r");
    let name = "paligemma_with_expert.gemma_expert.model.layers.0.mlp.up_proj.weight";
    let var = var(&model, name);
    let d = max_abs_diff(
        g_dual.get(var.as_tensor()).unwrap(),
        g_constraint.get(var.as_tensor()).unwrap(),
    );
    assert!(d > 1e-6, "the expert's gradient differs by {d}");
}

#[test]
fn the_standard_ste_changes_the_vlm_update_direction_not_only_its_scale() {
    // Under Adam a gradient scaled by a constant gives the same update; with the raw route
    // trained the VLM gets L_r's gradient unscaled beside g × the quantized route's, so the
    // gate changes the direction of the VLM's gradient, not only its size.
    let direction = |ste: Ste| {
        let mut c = ModelConfig::tiny();
        c.quotient.ste = ste;
        let model = perturbed(c);
        let (input, flow) = batch(&model, 2, 9);
        let out = model
            .loss(&input, &flow, &ObjectiveConfig::default())
            .unwrap();
        let grads = out.loss.backward().unwrap();
        let name =
            "paligemma_with_expert.paligemma.model.language_model.layers.0.mlp.up_proj.weight";
        let var = var(&model, name);
        let g = grads.get(var.as_tensor()).unwrap();
        let norm = g.sqr().unwrap().sum_all().unwrap().sqrt().unwrap();
        g.broadcast_div(&norm).unwrap()
    };
    let d = max_abs_diff(&direction(Ste::Gated), &direction(Ste::Standard));
    assert!(d > 1e-4, "the directions differ by {d}");
}

/// `vlm_frozen`: the same loss bit for bit, no gradient reaches any VLM parameter, and every
/// other parameter gets the gradient it gets with the VLM on the graph.
#[test]
fn a_frozen_vlm_gets_no_gradient_and_the_rest_the_same() {
    let model = perturbed(ModelConfig::tiny());
    let objective = ObjectiveConfig::default();
    let (mut input, flow) = batch(&model, 2, 3);
    let on_graph = model.loss(&input, &flow, &objective).unwrap();
    let all = on_graph.loss.backward().unwrap();
    input.vlm_frozen = true;
    let frozen = model.loss(&input, &flow, &objective).unwrap();
    assert_eq!(
        on_graph.metrics.objective.loss.to_bits(),
        frozen.metrics.objective.loss.to_bits()
    );
    let grads = frozen.loss.backward().unwrap();
    let values = |g: &Tensor| g.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let (mut vlm, mut trained) = (0, 0);
    for (name, var) in model.params().vars() {
        let g = grads.get(var.as_tensor());
        if name.starts_with("paligemma_with_expert.paligemma.") {
            assert!(g.is_none(), "{name} got a gradient with the VLM frozen");
            vlm += 1;
            continue;
        }
        let (Some(g), Some(want)) = (g, all.get(var.as_tensor())) else {
            panic!("{name}: no gradient with the VLM frozen");
        };
        let (g, want) = (values(g), values(want));
        let scale = want.iter().fold(0f32, |m, x| m.max(x.abs())).max(1e-12);
        let worst = g
            .iter()
            .zip(&want)
            .fold(0f32, |m, (a, b)| m.max((a - b).abs()));
        assert!(worst <= 1e-5 * scale, "{name}: {worst} of {scale}");
        trained += 1;
    }
    assert!(vlm > 0 && trained > 0);
}

/// LoRA: the adapters and everything outside the VLM get gradients, the adapted base weights
/// none (they enter as constants); merging the adapters into the weights changes the loss
/// only by rounding.
#[test]
fn lora_adapters_train_the_base_stays_and_merging_keeps_the_outputs() {
    let mut config = ModelConfig::tiny();
    config.lora = Some(quovla_model::config::LoraConfig {
        rank: 4,
        alpha: 8.0,
    });
    // Perturbed: B starts at zero in a fresh model; here every adapter already acts.
    let model = perturbed(config);
    let objective = ObjectiveConfig::default();
    let (input, flow) = batch(&model, 2, 5);
    let out = model.loss(&input, &flow, &objective).unwrap();
    let grads = out.loss.backward().unwrap();
    let unreached = model.config().unreached_by_actions();
    let (mut adapters, mut bases) = (0, 0);
    for (name, var) in model.params().vars() {
        let g = grads.get(var.as_tensor());
        let adapted_base = name.contains(".language_model.layers.")
            && quovla_model::config::LORA_TARGETS
                .iter()
                .any(|t| name.ends_with(&format!("{t}.weight")));
        if adapted_base {
            assert!(g.is_none(), "{name}: an adapted base weight got a gradient");
            bases += 1;
        } else if name.contains(".lora_") && !unreached.contains(&name) {
            let g = g.unwrap_or_else(|| panic!("{name}: no gradient"));
            let v = g.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            assert!(v.iter().any(|&x| x != 0.0), "{name}: zero gradient");
            adapters += 1;
        }
    }
    // tiny: 2 layers × 7 projections, an A and a B each; the last layer's q, o and MLP
    // adapters feed nothing (as their base weights).
    assert_eq!(bases, 14);
    assert_eq!(adapters, 2 * 14 - 2 * 5);
    let merged = model.merged_lora().unwrap();
    assert!(merged.config().lora.is_none());
    assert!(!merged.params().names().any(|n| n.contains(".lora_")));
    let again = merged.loss(&input, &flow, &objective).unwrap();
    let (a, b) = (out.metrics.objective.loss, again.metrics.objective.loss);
    assert!((a - b).abs() <= 1e-5 * a.abs().max(1.0), "{a} vs {b}");
}
