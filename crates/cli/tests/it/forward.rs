//! `quovla forward`: one pass over given tensors, and clear errors (never a panic, never a
//! half-written output) on inputs that do not fit.

#![allow(clippy::unwrap_used)] // tests: a failed unwrap is a failed test

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Device, Tensor};
use quovla_testkit::TempDir;

use crate::common::quovla;

/// Inputs for `tiny` (64-px images, horizon 50, 32 action dims), batch 2, one camera.
fn inputs() -> HashMap<String, Tensor> {
    let d = Device::Cpu;
    let t = |n: &str, v: Tensor| (n.to_string(), v);
    let mut rng = quovla_model::Rng::new(3);
    [
        t(
            "images",
            Tensor::from_vec(rng.normal_vec(2 * 3 * 64 * 64, 0.5), (1, 2, 3, 64, 64), &d)
                .unwrap()
                .clamp(-1.0, 1.0)
                .unwrap(),
        ),
        t("image_masks", Tensor::ones((1, 2), DType::U8, &d).unwrap()),
        t(
            "token_ids",
            Tensor::from_vec(
                (0..16).map(|i| i64::from(i % 250)).collect::<Vec<_>>(),
                (2, 8),
                &d,
            )
            .unwrap(),
        ),
        t("token_mask", Tensor::ones((2, 8), DType::U8, &d).unwrap()),
        t(
            "x_t",
            Tensor::from_vec(rng.normal_vec(2 * 50 * 32, 1.0), (2, 50, 32), &d).unwrap(),
        ),
        t("tau", Tensor::new(&[0.3f32, 0.9], &d).unwrap()),
        t(
            "noise",
            Tensor::from_vec(rng.normal_vec(2 * 50 * 32, 1.0), (2, 50, 32), &d).unwrap(),
        ),
    ]
    .into_iter()
    .collect()
}

fn run(dir: &Path, tensors: &HashMap<String, Tensor>) -> std::process::Output {
    let input = dir.join("in.safetensors");
    candle_core::safetensors::save(tensors, &input).unwrap();
    quovla(&[
        "forward",
        "--model",
        "tiny",
        "--inputs",
        &input.display().to_string(),
        "--output",
        &dir.join("out.safetensors").display().to_string(),
        "--steps",
        "3",
    ])
}

#[test]
fn a_fresh_tiny_model_runs_on_given_tensors() {
    let scratch = TempDir::new("forward-ok");
    let d = scratch.path();
    let o = run(d, &inputs());
    assert_eq!(
        o.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let out = candle_core::safetensors::load(d.join("out.safetensors"), &Device::Cpu).unwrap();
    assert_eq!(out["actions"].dims(), [2, 50, 32]);
    assert_eq!(out["v_raw"].dims(), [2, 50, 32]);
    // 64 image tokens + 8 prompt tokens.
    assert_eq!(out["prefix.valid"].dims(), [2, 72]);
    assert_eq!(out["prefix.embeddings"].dims(), [2, 72, 256]);
    let pos = out["prefix.positions"].to_vec2::<i64>().unwrap();
    assert_eq!(pos[0], (0..72).collect::<Vec<i64>>());
    // A second run gives the same bits (a fresh model from the same seed).
    let first = out["actions"]
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    let o = run(d, &inputs());
    assert_eq!(o.status.code(), Some(0));
    let again = candle_core::safetensors::load(d.join("out.safetensors"), &Device::Cpu).unwrap();
    assert_eq!(
        again["actions"]
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap(),
        first
    );
}

#[test]
fn inputs_that_do_not_fit_are_clear_errors_and_write_nothing() {
    type Mutation = Box<dyn Fn(&mut HashMap<String, Tensor>)>;
    let cases: Vec<(&str, Mutation)> = vec![
        (
            "x_t",
            Box::new(|t| {
                t.remove("x_t");
            }),
        ),
        (
            "images",
            Box::new(|t| {
                t.insert(
                    "images".into(),
                    Tensor::zeros((2, 3, 64, 64), DType::F32, &Device::Cpu).unwrap(),
                );
            }),
        ),
        (
            "vocabulary",
            Box::new(|t| {
                t.insert(
                    "token_ids".into(),
                    Tensor::full(300i64, (2, 8), &Device::Cpu).unwrap(),
                );
            }),
        ),
        (
            "token id -1",
            Box::new(|t| {
                t.insert(
                    "token_ids".into(),
                    Tensor::full(-1i64, (2, 8), &Device::Cpu).unwrap(),
                );
            }),
        ),
        (
            "image_masks",
            Box::new(|t| {
                t.insert(
                    "image_masks".into(),
                    Tensor::ones((1, 3), DType::U8, &Device::Cpu).unwrap(),
                );
            }),
        ),
        (
            "noise",
            Box::new(|t| {
                t.insert(
                    "noise".into(),
                    Tensor::zeros((2, 49, 32), DType::F32, &Device::Cpu).unwrap(),
                );
            }),
        ),
        (
            "3×32×64",
            Box::new(|t| {
                t.insert(
                    "images".into(),
                    Tensor::zeros((1, 2, 3, 32, 64), DType::F32, &Device::Cpu).unwrap(),
                );
            }),
        ),
    ];
    for (expect, mutate) in cases {
        let scratch = TempDir::new("forward-bad");
        let d = scratch.path();
        let mut t = inputs();
        mutate(&mut t);
        let o = run(d, &t);
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(1), "{expect}: {err}");
        assert!(err.contains(expect), "{expect}: {err}");
        assert!(!err.contains("panicked"), "{err}");
        assert!(!d.join("out.safetensors").exists(), "{expect}: no output");
        let leftovers: Vec<_> = std::fs::read_dir(d)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .filter(|n| n != "in.safetensors")
            .collect();
        assert!(leftovers.is_empty(), "{leftovers:?}");
    }
    // Not a safetensors file at all; a model config that is neither a preset nor JSON.
    let scratch = TempDir::new("forward-junk");
    let d = scratch.path();
    std::fs::write(
        d.join("in.safetensors"),
        b"\x10\x00\x00\x00\x00\x00\x00\x00{junk",
    )
    .unwrap();
    let o = quovla(&[
        "forward",
        "--model",
        "tiny",
        "--inputs",
        &d.join("in.safetensors").display().to_string(),
        "--output",
        &d.join("out.safetensors").display().to_string(),
    ]);
    assert_eq!(o.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&o.stderr).contains("in.safetensors"));
    let o = quovla(&[
        "forward",
        "--model",
        "/nonexistent/model.json",
        "--inputs",
        "x",
        "--output",
        "y",
    ]);
    assert_eq!(o.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&o.stderr).contains("neither a preset"));
}
