//! The fused CPU kernels against their composed definitions: same values, same gradients,
//! on odd widths, several rows, inputs that are not contiguous, and masked softmax rows.
#![allow(clippy::unwrap_used)]

use candle_core::{Device, Tensor, Var, D};
use quovla_model::{fused, ops, Rng};

type Op = fn(&Tensor) -> candle_core::Result<Tensor>;

/// Inputs to try: `[rows, width]` tensors and a transposed (non-contiguous) one.
fn inputs(seed: u64) -> Vec<Tensor> {
    let d = Device::Cpu;
    let mut rng = Rng::new(seed);
    let mut out = Vec::new();
    for (rows, width) in [(1, 1), (3, 7), (5, 64), (40, 129), (300, 96)] {
        let v = rng.normal_vec(rows * width, 2.0);
        out.push(Tensor::from_vec(v, (rows, width), &d).unwrap());
    }
    let v = rng.normal_vec(2 * 9 * 33, 1.5);
    let t = Tensor::from_vec(v, (2, 33, 9), &d).unwrap();
    out.push(t.transpose(1, 2).unwrap());
    out
}

/// `max |a − b|` relative to `max |b|` (or absolute when `b` is tiny).
fn max_rel_diff(a: &Tensor, b: &Tensor) -> f32 {
    let a = a.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let b = b.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    assert_eq!(a.len(), b.len());
    let scale = b.iter().fold(1e-3f32, |m, v| m.max(v.abs()));
    a.iter()
        .zip(&b)
        .map(|(x, y)| (x - y).abs() / scale)
        .fold(0.0, f32::max)
}

/// Value and gradient of `sum(op(x) · w)` for a fixed random `w`.
fn value_and_grad(op: Op, x: &Tensor, seed: u64) -> (Tensor, Tensor) {
    // A non-contiguous input is the transposed view of a contiguous variable, so the
    // gradient flows through the view as it does in the model.
    let (var, input) = if x.is_contiguous() {
        let var = Var::from_tensor(x).unwrap();
        let input = var.as_tensor().clone();
        (var, input)
    } else {
        let var = Var::from_tensor(&x.transpose(1, 2).unwrap().contiguous().unwrap()).unwrap();
        let input = var.as_tensor().transpose(1, 2).unwrap();
        assert!(!input.is_contiguous());
        (var, input)
    };
    let y = op(&input).unwrap();
    let mut rng = Rng::new(seed);
    let w = Tensor::from_vec(rng.normal_vec(y.elem_count(), 1.0), y.shape(), &Device::Cpu).unwrap();
    let loss = (&y * &w).unwrap().sum_all().unwrap();
    let grads = loss.backward().unwrap();
    (y, grads.get(var.as_tensor()).unwrap().clone())
}

fn check(name: &str, fused_op: Op, composed: Op) {
    for (i, x) in inputs(7).iter().enumerate() {
        let (yf, gf) = value_and_grad(fused_op, x, 11 + i as u64);
        let (yc, gc) = value_and_grad(composed, x, 11 + i as u64);
        let dy = max_rel_diff(&yf, &yc);
        let dg = max_rel_diff(&gf, &gc);
        assert!(dy < 1e-5, "{name}: forward differs by {dy} on input {i}");
        assert!(dg < 1e-4, "{name}: gradient differs by {dg} on input {i}");
    }
}

#[test]
fn gelu_tanh_matches_candle() {
    check("gelu", fused::gelu_tanh, ops::gelu_tanh_composed);
}

#[test]
fn softmax_matches_composed() {
    check("softmax", fused::softmax_last, ops::softmax_last_composed);
}

#[test]
fn rms_normalize_matches_composed() {
    check(
        "rms_normalize",
        |x| fused::rms_normalize(x, 1e-6),
        |x| ops::rms_normalize_composed(x, 1e-6),
    );
}

#[test]
fn layer_normalize_matches_composed() {
    check(
        "layer_normalize",
        |x| fused::layer_normalize(x, 1e-6),
        |x| ops::layer_normalize_composed(x, 1e-6),
    );
}

#[test]
fn masked_softmax_rows_match() {
    // Attention rows with masked logits (exactly zero probability) and one fully allowed.
    let d = Device::Cpu;
    let mut v = Rng::new(3).normal_vec(4 * 10, 1.0);
    for (i, x) in v.iter_mut().enumerate() {
        if i % 10 >= 6 && i / 10 != 0 {
            *x += ops::MASKED;
        }
    }
    let x = Tensor::from_vec(v, (4, 10), &d).unwrap();
    let (yf, gf) = value_and_grad(fused::softmax_last, &x, 5);
    let (yc, gc) = value_and_grad(ops::softmax_last_composed, &x, 5);
    assert!(max_rel_diff(&yf, &yc) < 1e-6);
    assert!(max_rel_diff(&gf, &gc) < 1e-5);
    let rows = yf.sum_keepdim(D::Minus1).unwrap().flatten_all().unwrap();
    for s in rows.to_vec1::<f32>().unwrap() {
        assert!((s - 1.0).abs() < 1e-6);
    }
    let masked = yf.narrow(1, 6, 4).unwrap().narrow(0, 1, 3).unwrap();
    assert_eq!(
        masked
            .abs()
            .unwrap()
            .sum_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap(),
        0.0
    );
}

#[test]
fn gelu_gradient_matches_finite_differences() {
    // Independent of candle's own gelu backward: central differences in f64 of the formula.
    let xs = [-4.0f32, -1.3, -0.2, 0.0, 0.4, 1.1, 3.5];
    let x = Var::from_vec(xs.to_vec(), xs.len(), &Device::Cpu).unwrap();
    let y = fused::gelu_tanh(x.as_tensor()).unwrap();
    let g = y.sum_all().unwrap().backward().unwrap();
    let g = g.get(x.as_tensor()).unwrap().to_vec1::<f32>().unwrap();
    let gelu = |x: f64| {
        0.5 * x * (1.0 + ((2.0 / std::f64::consts::PI).sqrt() * (x + 0.044715 * x.powi(3))).tanh())
    };
    for (&x, &g) in xs.iter().zip(&g) {
        let h = 1e-4;
        let fd = (gelu(f64::from(x) + h) - gelu(f64::from(x) - h)) / (2.0 * h);
        assert!((f64::from(g) - fd).abs() < 1e-5, "x = {x}: {g} vs {fd}");
    }
}

#[test]
fn only_cpu_f32_takes_the_fused_path() {
    let x = Tensor::zeros((2, 3), candle_core::DType::F32, &Device::Cpu).unwrap();
    assert!(fused::applies(&x));
    assert!(!fused::applies(
        &x.to_dtype(candle_core::DType::F64).unwrap()
    ));
}

#[test]
fn rope_matches_composed() {
    let d = Device::Cpu;
    let (b, h, l, hd) = (2, 3, 5, 8);
    let positions: Vec<Vec<i64>> = vec![(0..l as i64).collect(), (3..3 + l as i64).collect()];
    let (cos, sin) = ops::rope_tables(&positions, hd, 10_000.0, &d).unwrap();
    let x = Tensor::from_vec(
        Rng::new(5).normal_vec(b * h * l * hd, 1.0),
        (b, h, l, hd),
        &d,
    )
    .unwrap();
    let run = |f: &dyn Fn(&Tensor) -> Tensor| {
        let var = Var::from_tensor(&x).unwrap();
        let y = f(var.as_tensor());
        let w =
            Tensor::from_vec(Rng::new(6).normal_vec(y.elem_count(), 1.0), y.shape(), &d).unwrap();
        let g = (&y * &w).unwrap().sum_all().unwrap().backward().unwrap();
        (y, g.get(var.as_tensor()).unwrap().clone())
    };
    let (yf, gf) = run(&|x| fused::apply_rope(x, &cos, &sin).unwrap());
    let (yc, gc) = run(&|x| ops::apply_rope_composed(x, &cos, &sin).unwrap());
    assert!(max_rel_diff(&yf, &yc) < 1e-6);
    assert!(max_rel_diff(&gf, &gc) < 1e-6);
    // The dispatcher takes the fused path for per-sample tables and the composed one for a
    // table broadcast over the batch.
    let (c1, s1) = ops::rope_tables(&positions[..1], hd, 10_000.0, &d).unwrap();
    let broadcast = ops::apply_rope(&x, &c1, &s1).unwrap();
    let reference = ops::apply_rope_composed(&x, &c1, &s1).unwrap();
    assert!(max_rel_diff(&broadcast, &reference) < 1e-6);
}

#[test]
fn the_fast_exponential_is_within_two_ulp_of_exp_everywhere() {
    use quovla_model::fused::exp_f32;
    let mut worst = 0f64;
    let mut x = -87.3f32;
    while x < 88.0 {
        let want = f64::from(x).exp();
        let rel = ((f64::from(exp_f32(x)) - want) / want).abs();
        worst = worst.max(rel);
        x += 0.000_731;
    }
    // f32's unit roundoff is 6e-8: two ulp ≈ 2.4e-7.
    assert!(worst < 2.5e-7, "worst relative error {worst}");
    assert_eq!(exp_f32(0.0), 1.0);
    assert_eq!(exp_f32(-0.0), 1.0);
    assert_eq!(exp_f32(-1e9), 0.0, "a masked logit contributes nothing");
    assert_eq!(exp_f32(f32::NEG_INFINITY), 0.0);
    assert_eq!(exp_f32(1e9), f32::INFINITY);
    assert!(exp_f32(f32::NAN).is_nan());
}

#[test]
fn bias_addition_matches_broadcast_add_with_both_gradients() {
    let run = |x: &Tensor, fused_path: bool, seed: u64| {
        let c = *x.dims().last().unwrap();
        let mut rng = Rng::new(seed);
        let xv = Var::from_tensor(&x.contiguous().unwrap()).unwrap();
        let bv = Var::from_vec(rng.normal_vec(c, 1.0), c, &Device::Cpu).unwrap();
        let y = if fused_path {
            fused::add_bias(xv.as_tensor(), bv.as_tensor()).unwrap()
        } else {
            xv.as_tensor().broadcast_add(bv.as_tensor()).unwrap()
        };
        let w =
            Tensor::from_vec(rng.normal_vec(y.elem_count(), 1.0), y.shape(), &Device::Cpu).unwrap();
        let grads = (&y * &w).unwrap().sum_all().unwrap().backward().unwrap();
        (
            y,
            grads.get(xv.as_tensor()).unwrap().clone(),
            grads.get(bv.as_tensor()).unwrap().clone(),
        )
    };
    let mut shapes = inputs(9);
    // Enough rows for several column-sum blocks on several threads.
    shapes.push(
        Tensor::from_vec(
            Rng::new(4).normal_vec(8 * 224 * 96, 1.0),
            (8, 224, 96),
            &Device::Cpu,
        )
        .unwrap(),
    );
    for (i, x) in shapes.iter().enumerate() {
        let (yf, gxf, gbf) = run(x, true, 20 + i as u64);
        let (yc, gxc, gbc) = run(x, false, 20 + i as u64);
        assert_eq!(max_rel_diff(&yf, &yc), 0.0, "input {i}: x + b is exact");
        assert_eq!(max_rel_diff(&gxf, &gxc), 0.0, "input {i}");
        let db = max_rel_diff(&gbf, &gbc);
        assert!(db < 1e-5, "input {i}: bias gradient differs by {db}");
    }
    // The bias gradient does not depend on the thread count (fixed blocks, ordered sum).
    let x = &shapes[shapes.len() - 1];
    let (_, _, a) = run(x, true, 3);
    let one = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap();
    let (_, _, b) = one.install(|| run(x, true, 3));
    assert_eq!(a.to_vec1::<f32>().unwrap(), b.to_vec1::<f32>().unwrap());
}
