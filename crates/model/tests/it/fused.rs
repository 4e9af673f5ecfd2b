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

/// Values and gradients (for every input) of `sum(f(inputs) · r)` for a fixed random `r`.
fn values_and_grads(
    inputs: &[Tensor],
    f: &dyn Fn(&[Tensor]) -> Tensor,
    seed: u64,
) -> (Tensor, Vec<Tensor>) {
    let vars: Vec<Var> = inputs
        .iter()
        .map(|t| Var::from_tensor(t).unwrap())
        .collect();
    let ts: Vec<Tensor> = vars.iter().map(|v| v.as_tensor().clone()).collect();
    let y = f(&ts);
    let r = Tensor::from_vec(
        Rng::new(seed).normal_vec(y.elem_count(), 1.0),
        y.shape(),
        &Device::Cpu,
    )
    .unwrap();
    let grads = (&y * &r).unwrap().sum_all().unwrap().backward().unwrap();
    let g = vars
        .iter()
        .map(|v| grads.get(v.as_tensor()).unwrap().clone())
        .collect();
    (y, g)
}

/// The fused and composed forms of one op agree on the value and every gradient.
fn check_all(
    name: &str,
    inputs: &[Tensor],
    fused_op: &dyn Fn(&[Tensor]) -> Tensor,
    composed: &dyn Fn(&[Tensor]) -> Tensor,
) {
    let (yf, gf) = values_and_grads(inputs, fused_op, 5);
    let (yc, gc) = values_and_grads(inputs, composed, 5);
    assert_eq!(yf.dims(), yc.dims(), "{name}");
    let dy = max_rel_diff(&yf, &yc);
    assert!(dy < 1e-5, "{name}: forward differs by {dy}");
    for (i, (a, b)) in gf.iter().zip(&gc).enumerate() {
        let dg = max_rel_diff(a, b);
        assert!(dg < 1e-4, "{name}: gradient of input {i} differs by {dg}");
    }
}

fn random(rng: &mut Rng, dims: &[usize]) -> Tensor {
    let n = dims.iter().product();
    Tensor::from_vec(rng.normal_vec(n, 1.0), dims, &Device::Cpu).unwrap()
}

#[test]
fn linear_matches_composed_with_and_without_bias() {
    let mut rng = Rng::new(31);
    for x_dims in [vec![3, 7], vec![2, 5, 7], vec![4, 3, 2, 7], vec![300, 7]] {
        for bias in [false, true] {
            let x = random(&mut rng, &x_dims);
            let w = random(&mut rng, &[13, 7]);
            let b = random(&mut rng, &[13]);
            let inputs = if bias { vec![x, w, b] } else { vec![x, w] };
            let name = format!("linear {x_dims:?} bias {bias}");
            check_all(
                &name,
                &inputs,
                &|t| fused::linear(&t[0], &t[1], t.get(2)).unwrap(),
                &|t| ops::linear_composed(&t[0], &t[1], t.get(2)).unwrap(),
            );
        }
    }
    // A transposed (non-contiguous) input takes the same path through a copy.
    let x = random(&mut rng, &[7, 6]).t().unwrap();
    let w = random(&mut rng, &[5, 7]);
    let a = fused::linear(&x, &w, None).unwrap();
    let b = ops::linear_composed(&x, &w, None).unwrap();
    assert!(max_rel_diff(&a, &b) < 1e-5);
}

#[test]
fn attention_matches_composed_grouped_masked_and_unmasked() {
    let mut rng = Rng::new(32);
    // (batch, query heads, kv heads, query length, key length, head dim)
    for (b, hq, hkv, lq, lk, hd) in [
        (2, 4, 1, 5, 7, 8),
        (3, 2, 2, 6, 6, 4),
        (1, 6, 3, 1, 9, 16),
        (2, 8, 8, 33, 40, 32),
    ] {
        let q = random(&mut rng, &[b, hq, lq, hd]);
        let k = random(&mut rng, &[b, hkv, lk, hd]);
        let v = random(&mut rng, &[b, hkv, lk, hd]);
        // Every key masked for some query rows (padding) and a few elsewhere.
        let allowed: Vec<Vec<Vec<bool>>> = (0..b)
            .map(|bi| {
                (0..lq)
                    .map(|i| {
                        (0..lk)
                            .map(|j| (i + 1 != lq || bi == 0) && (i * 3 + j) % 5 != 1)
                            .collect()
                    })
                    .collect()
            })
            .collect();
        let mask = ops::additive_mask(&allowed, &Device::Cpu).unwrap();
        // A key mask shared by every query, as the model's prefix and expert masks are.
        let key_mask = ops::additive_mask(
            &allowed
                .iter()
                .map(|a| vec![a[lq / 2].clone()])
                .collect::<Vec<_>>(),
            &Device::Cpu,
        )
        .unwrap();
        for (masked, m) in [
            ("none", None),
            ("per query", Some(&mask)),
            ("per key", Some(&key_mask)),
        ] {
            let name = format!("attention b{b} hq{hq} hkv{hkv} lq{lq} lk{lk} hd{hd} mask {masked}");
            check_all(
                &name,
                &[q.clone(), k.clone(), v.clone()],
                &|t| fused::attention(&t[0], &t[1], &t[2], m).unwrap(),
                &|t| ops::attention_composed(&t[0], &t[1], &t[2], m).unwrap(),
            );
        }
    }
}

#[test]
fn head_split_matches_reshape_transpose_copy() {
    let mut rng = Rng::new(33);
    for (dims, heads) in [
        ([2, 5, 12], 3),
        ([1, 1, 4], 4),
        ([8, 224, 256], 4),
        ([3, 7, 6], 1),
    ] {
        let x = random(&mut rng, &dims);
        let name = format!("split heads {dims:?} into {heads}");
        let (yf, gf) = values_and_grads(
            std::slice::from_ref(&x),
            &|t| fused::split_heads(&t[0], heads).unwrap(),
            8,
        );
        let (yc, gc) = values_and_grads(
            &[x],
            &|t| ops::split_heads_composed(&t[0], heads).unwrap(),
            8,
        );
        assert_eq!(yf.dims(), yc.dims(), "{name}");
        // Pure data movement: exactly the same numbers.
        assert_eq!(max_rel_diff(&yf, &yc), 0.0, "{name}");
        assert_eq!(max_rel_diff(&gf[0], &gc[0]), 0.0, "{name}");
    }
}

#[test]
fn gated_gelu_matches_composed() {
    let mut rng = Rng::new(34);
    for x_dims in [vec![3, 7], vec![2, 5, 7], vec![300, 7]] {
        let x = random(&mut rng, &x_dims);
        let wg = random(&mut rng, &[11, 7]);
        let wu = random(&mut rng, &[11, 7]);
        check_all(
            &format!("gated gelu {x_dims:?}"),
            &[x, wg, wu],
            &|t| fused::gated_gelu(&t[0], &t[1], &t[2]).unwrap(),
            &|t| ops::gated_gelu_composed(&t[0], &t[1], &t[2]).unwrap(),
        );
    }
}

#[test]
fn normalization_with_a_gain_matches_the_two_step_form() {
    let mut rng = Rng::new(35);
    for x_dims in [vec![3, 7], vec![2, 5, 64], vec![300, 96]] {
        let c = *x_dims.last().unwrap();
        let x = random(&mut rng, &x_dims);
        let g = random(&mut rng, &[c]);
        for centre in [false, true] {
            let fused_path = |t: &[Tensor]| {
                fused::normalize_scaled(&t[0], &t[1], t.get(2), 1e-6, centre).unwrap()
            };
            let two_step = |t: &[Tensor]| {
                let n = if centre {
                    ops::layer_normalize_composed(&t[0], 1e-6)
                } else {
                    ops::rms_normalize_composed(&t[0], 1e-6)
                };
                let y = n.unwrap().broadcast_mul(&t[1]).unwrap();
                match t.get(2) {
                    Some(b) => y.broadcast_add(b).unwrap(),
                    None => y,
                }
            };
            check_all(
                &format!("normalize {x_dims:?} centre {centre} with a gain"),
                &[x.clone(), g.clone()],
                &fused_path,
                &two_step,
            );
            let b = random(&mut rng, &[c]);
            check_all(
                &format!("normalize {x_dims:?} centre {centre} with a gain and a bias"),
                &[x.clone(), g.clone(), b],
                &fused_path,
                &two_step,
            );
        }
    }
}
