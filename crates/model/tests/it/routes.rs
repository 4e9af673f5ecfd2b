//! The errors nobody would notice in training curves: the flow-matching pair's signs, the
//! sampler's direction, which prefix the raw route reads, and what each quotient route
//! changes.
#![allow(clippy::unwrap_used)]

use crate::common::{max_abs_diff, perturbed};

use candle_core::{Device, Tensor};
use quovla_model::{
    euler_integrate, FlowNoise, ModelConfig, PrefixInput, PromptFormat, QuoVla, QuotientRoute, Rng,
    Tokenizer,
};

fn values(t: &Tensor) -> Vec<f32> {
    t.flatten_all().unwrap().to_vec1::<f32>().unwrap()
}

#[test]
fn the_flow_pair_has_openpis_signs() {
    let d = Device::Cpu;
    let a = Tensor::new(&[[[1f32, -2.0]], [[0.5, 4.0]]], &d).unwrap();
    let flow = FlowNoise {
        noise: Tensor::new(&[[[10f32, 20.0]], [[-3.0, 7.0]]], &d).unwrap(),
        tau: vec![1.0, 0.25],
    };
    let (x_t, u) = flow.interpolate(&a).unwrap();
    // τ = 1 is pure noise; τ = 0.25 is a quarter noise, three quarters action.
    assert_eq!(
        values(&x_t),
        vec![
            10.0,
            20.0,
            0.25 * -3.0 + 0.75 * 0.5,
            0.25 * 7.0 + 0.75 * 4.0
        ]
    );
    // u = ε − a, so that x_τ − τ·u = a (integrating u from τ back to 0 lands on the action).
    assert_eq!(values(&u), vec![9.0, 22.0, -3.5, 3.0]);
}

#[test]
fn the_sampler_integrates_from_noise_at_one_to_zero() {
    let d = Device::Cpu;
    let noise = Tensor::new(&[3f32, -1.0], &d).unwrap();
    let c = Tensor::new(&[0.5f32, 2.0], &d).unwrap();
    // A constant field: x(0) = x(1) − c exactly, whatever the step count.
    let mut seen = Vec::new();
    let end = euler_integrate(&noise, 4, |_, tau| {
        seen.push(tau);
        Ok(c.clone())
    })
    .unwrap();
    assert_eq!(
        seen,
        vec![1.0, 0.75, 0.5, 0.25],
        "τ from 1 down, openpi's grid"
    );
    assert_eq!(values(&end), vec![2.5, -3.0]);
    // A linear field dx/dτ = x: Euler from τ = 1 to 0 is x(1)·(1 − 1/n)^n.
    let n = 10;
    let end = euler_integrate(&noise, n, |x, _| Ok(x.clone())).unwrap();
    let factor = (1.0f64 - 1.0 / n as f64).powi(n as i32) as f32;
    for (got, x1) in values(&end).iter().zip([3f32, -1.0]) {
        assert!((got - x1 * factor).abs() < 1e-5, "{got} vs {}", x1 * factor);
    }
}

fn observation(model: &QuoVla, b: usize) -> (PrefixInput, Tensor, Vec<f32>) {
    let c = model.config();
    let d = Device::Cpu;
    let s = c.vision.image_size;
    let mut rng = Rng::new(21);
    let image = Tensor::from_vec(rng.normal_vec(b * 3 * s * s, 0.5), (b, 3, s, s), &d).unwrap();
    let tokens = (0..b)
        .map(|i| {
            Tokenizer::Bytes
                .encode(&format!("open drawer {i}"), None, PromptFormat::Plain, 20)
                .unwrap()
        })
        .collect();
    let x_t = Tensor::from_vec(
        rng.normal_vec(b * c.horizon * c.action_dim, 1.0),
        (b, c.horizon, c.action_dim),
        &d,
    )
    .unwrap();
    (
        PrefixInput {
            images: vec![image],
            image_masks: vec![vec![true; b]],
            tokens,
            state: None,
        },
        x_t,
        vec![0.4; b],
    )
}

/// The same weights with the quotient block on (`route`) and off.
fn with_and_without_block(route: QuotientRoute) -> (QuoVla, QuoVla) {
    let mut on = ModelConfig::tiny();
    on.quotient.route = route;
    let on = perturbed(on);
    let mut off = ModelConfig::tiny();
    off.quotient.enabled = false;
    let off = QuoVla::new(off, 0, &Device::Cpu).unwrap();
    for name in off.params().names().map(str::to_string).collect::<Vec<_>>() {
        off.params()
            .set(&name, on.params().get(&name).unwrap(), "copy")
            .unwrap();
    }
    (on, off)
}

#[test]
fn the_raw_route_reads_h_not_h_tilde_on_both_quotient_routes() {
    for route in [QuotientRoute::PerLayer, QuotientRoute::Final] {
        let (on, off) = with_and_without_block(route);
        let (input, x_t, tau) = observation(&on, 2);
        let prefix = on.prefix(&input).unwrap();
        let v_r = on
            .velocity(&on.raw_context(&prefix).unwrap(), &x_t, &tau)
            .unwrap();
        let (q_ctx, stats) = on.quantized_context(&prefix).unwrap();
        let v_q = on.velocity(&q_ctx, &x_t, &tau).unwrap();
        // The raw route of a model with the block is π0.5: the model without the block.
        let off_prefix = off.prefix(&input).unwrap();
        let v_pi05 = off
            .velocity(&off.raw_context(&off_prefix).unwrap(), &x_t, &tau)
            .unwrap();
        assert_eq!(values(&v_r), values(&v_pi05), "{route:?}");
        // The quantized route is not.
        assert!(stats.relative_error > 0.0);
        assert!(max_abs_diff(&v_q, &v_r) > 1e-4, "{route:?}");
    }
}

#[test]
fn without_the_block_both_routes_are_pi05() {
    let (_, off) = with_and_without_block(QuotientRoute::PerLayer);
    let (input, x_t, tau) = observation(&off, 2);
    let prefix = off.prefix(&input).unwrap();
    let (q_ctx, stats) = off.quantized_context(&prefix).unwrap();
    let v_q = off.velocity(&q_ctx, &x_t, &tau).unwrap();
    let v_r = off
        .velocity(&off.raw_context(&prefix).unwrap(), &x_t, &tau)
        .unwrap();
    assert_eq!(values(&v_q), values(&v_r));
    assert_eq!(stats.relative_error, 0.0);
    assert!(off
        .config()
        .param_specs()
        .iter()
        .all(|s| !s.name.starts_with("quovla.")));
}
