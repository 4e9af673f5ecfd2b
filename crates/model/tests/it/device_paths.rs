//! Every op a training step runs has a path on a device without quovla's fused CPU kernels.
//!
//! The fused kernels (`quovla_model::fused`) are candle custom ops with only a CPU half: on
//! CUDA (or in bf16, or f64) candle answers "no cuda implementation" for them, so each must
//! be reached only through a dispatcher that asks `fused::applies` and otherwise computes
//! the composed form from candle's own ops, which every device has. The build and test
//! machines have no GPU, so this is checked on the CPU, three ways, each of which fails when
//! someone adds a CPU-only op without a fallback:
//!
//! - [`every_fused_op_is_listed_with_its_fallback`]: the ops `fused` exports are exactly
//!   [`FUSED_OPS`] — a new kernel must be entered here, with the dispatcher that falls back —
//!   and each is called only in the `return` of an `if` whose condition asks `fused::applies`,
//!   from a dispatcher named in the list, anywhere in the workspace's library and binary code.
//!   Custom ops exist only in `fused`, and each kernel reads its inputs through the one
//!   accessor that [`fused::composed_only`] guards.
//! - [`a_training_step_runs_without_the_fused_kernels`]: the `tiny` model's loss, every
//!   parameter's gradient and a sampled action chunk inside `fused::composed_only` (every
//!   dispatcher composed, any fused kernel that runs anyway an error), against the fused run.
//! - [`composed_only_stops_a_kernel_called_directly`]: that guard really stops a kernel.
#![allow(clippy::unwrap_used)]

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use quovla_model::config::ModelConfig;
use quovla_model::{fused, ObjectiveConfig, Rng};

use crate::common::{batch, perturbed, rel_diff};

/// Each op `quovla_model::fused` exports, and the functions allowed to call it: dispatchers
/// that take it only when `fused::applies` holds and otherwise compute the same value from
/// candle's ops (the `*_composed` forms and the broadcasts in `ops.rs`, the plain STE in
/// `quotient.rs`). `exp_f32` is a per-value function the kernels share, not a tensor op.
const FUSED_OPS: &[(&str, &[&str])] = &[
    ("add_bias", &["add_bias"]),
    ("apply_rope", &["apply_rope"]),
    ("attention", &["attention"]),
    ("exp_f32", &[]),
    ("gated_gelu", &["gated_gelu"]),
    ("gelu_tanh", &["gelu_tanh"]),
    ("layer_normalize", &["layer_normalize"]),
    ("linear", &["linear"]),
    ("normalize_scaled", &["gemma_rms_norm", "layer_norm"]),
    ("rms_normalize", &["rms_normalize"]),
    ("scale_columns", &["scale_columns"]),
    ("softmax_last", &["softmax_last"]),
    ("split_heads", &["split_heads"]),
    ("straight_through", &["gated_ste"]),
];

fn crates_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// The `.rs` files under `dir`, recursively, sorted.
fn rust_files(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for entry in std::fs::read_dir(&d).unwrap() {
            let p = entry.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else if p.extension().is_some_and(|e| e == "rs") {
                out.push(p);
            }
        }
    }
    out.sort();
    out
}

/// The code of a line, without a trailing `//` comment and with comment lines empty (the
/// docs name `fused::…` and `CustomOp` freely).
fn code(line: &str) -> &str {
    let t = line.trim_start();
    if t.starts_with("//") {
        return "";
    }
    match line.find("// ") {
        Some(i) => &line[..i],
        None => line,
    }
}

/// The identifier that starts `s`.
fn ident(s: &str) -> &str {
    let end = s
        .find(|c: char| !(c.is_alphanumeric() || c == '_'))
        .unwrap_or(s.len());
    &s[..end]
}

/// The names `pub use` brings into `fused/mod.rs`.
fn exported_ops() -> BTreeSet<String> {
    let src = std::fs::read_to_string(crates_dir().join("model/src/fused/mod.rs")).unwrap();
    let mut names = BTreeSet::new();
    for line in src.lines().map(code) {
        let Some(rest) = line.trim().strip_prefix("pub use ") else {
            continue;
        };
        let rest = rest.trim_end_matches(';');
        let list = match rest.split_once("::{") {
            Some((_, list)) => list.trim_end_matches('}').to_string(),
            None => rest.rsplit("::").next().unwrap().to_string(),
        };
        names.extend(list.split(',').map(|n| n.trim().to_string()));
    }
    names
}

#[test]
fn every_fused_op_is_listed_with_its_fallback() {
    let listed: BTreeSet<String> = FUSED_OPS.iter().map(|(n, _)| n.to_string()).collect();
    let exported = exported_ops();
    assert_eq!(
        exported, listed,
        "fused/mod.rs exports a different set of ops than FUSED_OPS lists: a new fused kernel \
         needs a dispatcher with a composed fallback, entered in FUSED_OPS"
    );

    let fused_dir = crates_dir().join("model/src/fused");
    let mut problems = Vec::new();
    let mut dispatched = BTreeSet::new();
    let mut files = 0;
    for krate in std::fs::read_dir(crates_dir()).unwrap() {
        let src = krate.unwrap().path().join("src");
        if !src.is_dir() {
            continue;
        }
        for file in rust_files(&src) {
            if file.starts_with(&fused_dir) {
                continue;
            }
            files += 1;
            let text = std::fs::read_to_string(&file).unwrap();
            let lines: Vec<&str> = text.lines().map(code).collect();
            let at = |i: usize| format!("{}:{}", file.display(), i + 1);
            for (i, line) in lines.iter().enumerate() {
                for token in ["CustomOp", "apply_op", "InplaceOp"] {
                    if line.contains(token) {
                        problems.push(format!(
                            "{}: `{token}` outside crates/model/src/fused (a custom op has no \
                             CUDA half unless it is written; go through fused and a dispatcher)",
                            at(i)
                        ));
                    }
                }
                for (pos, _) in line.match_indices("fused::") {
                    let name = ident(&line[pos + "fused::".len()..]);
                    if name == "applies" || name == "composed_only" || name.is_empty() {
                        continue;
                    }
                    let Some(&(_, allowed)) = FUSED_OPS.iter().find(|(n, _)| *n == name) else {
                        problems.push(format!("{}: fused::{name} is not in FUSED_OPS", at(i)));
                        continue;
                    };
                    // The guard: the nearest `if` above, its condition (down to this line)
                    // asking fused::applies, and this line returning the fused op.
                    let guard = (0..=i)
                        .rev()
                        .find(|&j| lines[j].trim_start().starts_with("if "));
                    let guarded = line.trim_start().starts_with("return ")
                        && line.contains(&format!("fused::{name}("))
                        && guard.is_some_and(|j| {
                            i - j <= 8 && lines[j..i].iter().any(|l| l.contains("fused::applies("))
                        });
                    // The function it is in.
                    let function = (0..=i).rev().find_map(|j| {
                        let t = lines[j].trim_start();
                        let t = t.strip_prefix("pub ").unwrap_or(t);
                        t.strip_prefix("fn ").map(ident)
                    });
                    if !guarded {
                        problems.push(format!(
                            "{}: fused::{name} is called without `if fused::applies(..) {{ return \
                             fused::{name}(..) }}` (the composed fallback must follow)",
                            at(i)
                        ));
                    } else if !function.is_some_and(|f| allowed.contains(&f)) {
                        problems.push(format!(
                            "{}: fused::{name} dispatched from {function:?}, not from one of \
                             {allowed:?} (FUSED_OPS)",
                            at(i)
                        ));
                    } else {
                        dispatched.insert(name.to_string());
                    }
                }
            }
        }
    }
    assert!(
        files > 50,
        "scanned only {files} files under {:?}",
        crates_dir()
    );
    for (name, allowed) in FUSED_OPS {
        if !allowed.is_empty() && !dispatched.contains(*name) {
            problems.push(format!(
                "fused::{name}: no dispatcher calls it (FUSED_OPS is stale)"
            ));
        }
    }

    // Inside the fused module: every kernel's forward reads through `rows::slice` (directly
    // or through helpers built on it: the row drivers, `per_column_fwd`, `Linear::forward`),
    // the accessor that refuses to run inside `fused::composed_only`, so the runtime test
    // below cannot miss a kernel.
    let mut functions = Vec::new();
    for file in rust_files(&fused_dir) {
        let text = std::fs::read_to_string(&file).unwrap();
        functions.extend(function_bodies(&file, &text));
    }
    let mut readers: BTreeSet<String> = ["slice".to_string()].into();
    loop {
        let before = readers.len();
        for f in &functions {
            if f.name != "cpu_fwd" && readers.iter().any(|r| calls(&f.body, r)) {
                readers.insert(f.name.clone());
            }
        }
        if readers.len() == before {
            break;
        }
    }
    let mut kernels = 0;
    for f in functions.iter().filter(|f| f.name == "cpu_fwd") {
        kernels += 1;
        if !readers.iter().any(|r| calls(&f.body, r)) {
            problems.push(format!(
                "{}: a cpu_fwd that does not read its input through rows::slice",
                f.at
            ));
        }
    }
    assert!(
        kernels >= 20,
        "found only {kernels} kernels in {fused_dir:?}"
    );
    assert!(problems.is_empty(), "{}", problems.join("\n"));
}

/// A function found in a source file: its name, where it starts, its body after the
/// signature's first line.
struct Function {
    name: String,
    at: String,
    body: String,
}

/// The functions of a rustfmt-formatted file: each `fn` line up to the `}` at its indent.
fn function_bodies(file: &Path, text: &str) -> Vec<Function> {
    let lines: Vec<&str> = text.lines().map(code).collect();
    let mut out = Vec::new();
    for (i, line) in lines.iter().enumerate() {
        let t = line.trim_start();
        let t = ["pub(super) ", "pub(crate) ", "pub "]
            .iter()
            .find_map(|p| t.strip_prefix(p))
            .unwrap_or(t);
        let Some(rest) = t.strip_prefix("fn ") else {
            continue;
        };
        let indent = line.len() - line.trim_start().len();
        let close = format!("{}}}", " ".repeat(indent));
        let end = (i + 1..lines.len())
            .find(|&j| lines[j].starts_with(&close))
            .unwrap_or(lines.len());
        out.push(Function {
            name: ident(rest).to_string(),
            at: format!("{}:{}", file.display(), i + 1),
            body: lines[i + 1..end].join("\n"),
        });
    }
    out
}

/// Whether `body` calls `name(…)` (as a path's last segment, a method or a plain call).
fn calls(body: &str, name: &str) -> bool {
    body.match_indices(&format!("{name}(")).any(|(at, _)| {
        body[..at]
            .chars()
            .next_back()
            .is_none_or(|c| !(c.is_alphanumeric() || c == '_'))
    })
}

#[test]
fn a_training_step_runs_without_the_fused_kernels() {
    let model = perturbed(ModelConfig::tiny());
    let objective = ObjectiveConfig::default();
    let (input, flow) = batch(&model, 21);
    let step = || {
        let out = model.loss(&input, &flow, &objective).unwrap();
        let grads = out.loss.backward().unwrap();
        let grads: Vec<(String, Option<Tensor>)> = model
            .params()
            .vars()
            .into_iter()
            .map(|(name, var)| (name, grads.get(var.as_tensor()).cloned()))
            .collect();
        let noise = Tensor::from_vec(
            Rng::new(5).normal_vec(2 * model.config().horizon * model.config().action_dim, 1.0),
            (2, model.config().horizon, model.config().action_dim),
            &Device::Cpu,
        )
        .unwrap();
        let actions = model.sample_actions(&input.prefix, &noise, 3).unwrap();
        (out.metrics.objective.loss, grads, actions)
    };
    let (loss_f, grads_f, actions_f) = step();
    let (loss_c, grads_c, actions_c) = fused::composed_only(step);

    assert!(loss_f.is_finite() && loss_c.is_finite());
    assert!(
        (loss_f - loss_c).abs() <= 1e-4 * loss_f.abs().max(1.0),
        "loss {loss_f} fused, {loss_c} composed"
    );
    let mut compared = 0;
    for ((name, gf), (_, gc)) in grads_f.iter().zip(&grads_c) {
        match (gf, gc) {
            (Some(gf), Some(gc)) => {
                assert_eq!(gf.dtype(), DType::F32);
                // The floor: a gradient that is tiny by cancellation (the gate's α, a
                // sum over the whole batch; the attention key biases, zero but for
                // rounding) is compared absolutely; every other one relatively (observed:
                // ≤ 4·10⁻⁵ relative, α 2·10⁻⁴ of the floor).
                let r = rel_diff(gf, gc, 1e-4);
                assert!(
                    r < 1e-3,
                    "{name}: gradients differ by {r} (relative to the largest)"
                );
                compared += 1;
            }
            (None, None) => {}
            _ => panic!("{name}: a gradient on one path only"),
        }
    }
    assert!(compared > 50, "only {compared} gradients compared");
    let r = rel_diff(&actions_f, &actions_c, 1e-6);
    assert!(r < 1e-3, "sampled actions differ by {r}");
}

#[test]
fn composed_only_stops_a_kernel_called_directly() {
    let x = Tensor::new(&[[0.5f32, -1.0, 2.0]], &Device::Cpu).unwrap();
    assert!(fused::applies(&x));
    let (applies, direct, dispatched) = fused::composed_only(|| {
        (
            fused::applies(&x),
            fused::gelu_tanh(&x),
            quovla_model::ops::gelu_tanh(&x),
        )
    });
    assert!(!applies);
    let err = direct
        .expect_err("a fused kernel ran inside composed_only")
        .to_string();
    assert!(err.contains("composed_only"), "{err}");
    assert!(dispatched.is_ok());
    // Left again on return (and on a panic, through the guard's Drop).
    assert!(fused::applies(&x));
    assert!(fused::gelu_tanh(&x).is_ok());
    let caught = std::panic::catch_unwind(|| {
        fused::composed_only(|| panic!("a panic inside composed_only (expected by this test)"))
    });
    assert!(caught.is_err());
    assert!(fused::applies(&x));
}
