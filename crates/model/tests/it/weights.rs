//! Pretrained weights load from tiny checkpoints written in exactly openpi's, LeRobot's and
//! Hugging Face PaliGemma's layouts; bad checkpoints are errors that name the tensor.
#![allow(clippy::unwrap_used)]

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Device, Tensor};
use quovla_model::weights::load_pretrained;
use quovla_model::{ModelConfig, ModelError, QuoVla};
use quovla_testkit::TempDir;

const PG: &str = "paligemma_with_expert.paligemma.";

fn tmp(name: &str) -> TempDir {
    TempDir::new(&format!("weights-{name}"))
}

/// A source model's tensors as openpi names them (no quovla.* parameters), plus the
/// unused expert lm_head openpi's export carries.
fn openpi_tensors(source: &QuoVla, dtype: DType) -> HashMap<String, Tensor> {
    let mut t: HashMap<String, Tensor> = source
        .params()
        .tensors()
        .into_iter()
        .filter(|(k, _)| !k.starts_with("quovla."))
        .map(|(k, v)| (k, v.to_dtype(dtype).unwrap()))
        .collect();
    let w = source.config().expert.width;
    t.insert(
        "paligemma_with_expert.gemma_expert.lm_head.weight".into(),
        Tensor::zeros((source.config().vocab, w), dtype, &Device::Cpu).unwrap(),
    );
    t
}

fn values(t: &Tensor) -> Vec<f32> {
    t.to_dtype(DType::F32)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap()
}

fn assert_same(a: &QuoVla, b: &QuoVla, name: &str) {
    assert_eq!(
        values(a.params().get(name).unwrap()),
        values(b.params().get(name).unwrap()),
        "{name}"
    );
}

fn save(dir: &Path, file: &str, t: &HashMap<String, Tensor>) {
    candle_core::safetensors::save(t, dir.join(file)).unwrap();
}

/// `tiny` with the `final` quotient route, the one with expert prefix projections.
fn final_route() -> ModelConfig {
    let mut c = ModelConfig::tiny();
    c.quotient.route = quovla_model::QuotientRoute::Final;
    c
}

#[test]
fn the_default_route_has_no_prefix_projections_to_copy() {
    let source = QuoVla::new(ModelConfig::tiny(), 1, &Device::Cpu).unwrap();
    let scratch = tmp("openpi-per-layer");
    let dir = scratch.path();
    save(
        dir,
        "model.safetensors",
        &openpi_tensors(&source, DType::F32),
    );
    let target = QuoVla::new(ModelConfig::tiny(), 2, &Device::Cpu).unwrap();
    let report = load_pretrained(&target, dir).unwrap();
    assert_eq!(report.copied_from_vlm, 0);
    assert!(report
        .fresh
        .iter()
        .all(|n| n.starts_with("quovla.quotient.")));
}

#[test]
fn openpi_and_lerobot_checkpoints_load_f32_and_bf16() {
    let source = QuoVla::new(ModelConfig::tiny(), 1, &Device::Cpu).unwrap();
    for (layout, dtype) in [("openpi", DType::F32), ("lerobot", DType::BF16)] {
        let scratch = tmp(layout);
        let dir = scratch.path();
        let mut t = openpi_tensors(&source, dtype);
        if layout == "lerobot" {
            t = t
                .into_iter()
                .map(|(k, v)| (format!("model.{k}"), v))
                .collect();
        }
        save(dir, "model.safetensors", &t);
        let target = QuoVla::new(final_route(), 2, &Device::Cpu).unwrap();
        let report = load_pretrained(&target, dir).unwrap();
        assert_eq!(
            report.ignored,
            vec![if layout == "lerobot" {
                "model.paligemma_with_expert.gemma_expert.lm_head.weight"
            } else {
                "paligemma_with_expert.gemma_expert.lm_head.weight"
            }]
        );
        assert!(report.fresh.iter().all(|n| n.starts_with("quovla.")));
        assert_eq!(report.copied_from_vlm, 2 * 2);
        for name in source
            .params()
            .names()
            .filter(|n| !n.starts_with("quovla."))
        {
            if dtype == DType::F32 {
                assert_same(&source, &target, name);
            } else {
                let want: Vec<f32> = values(
                    &source
                        .params()
                        .get(name)
                        .unwrap()
                        .to_dtype(DType::BF16)
                        .unwrap(),
                );
                assert_eq!(values(target.params().get(name).unwrap()), want, "{name}");
            }
        }
        // The quotient block stays fresh (the target's own seed), the expert's prefix
        // projections start as the VLM's k/v projections of the same layer.
        let fresh = QuoVla::new(final_route(), 2, &Device::Cpu).unwrap();
        assert_same(&fresh, &target, "quovla.quotient.layers.0.mlp.fc1.weight");
        assert_eq!(
            values(
                target
                    .params()
                    .get("quovla.expert_prefix.layers.1.k_proj.weight")
                    .unwrap()
            ),
            values(
                target
                    .params()
                    .get(&format!(
                        "{PG}model.language_model.layers.1.self_attn.k_proj.weight"
                    ))
                    .unwrap()
            )
        );
    }
}

#[test]
fn sharded_hugging_face_paligemma_loads_the_vlm() {
    let source = QuoVla::new(ModelConfig::tiny(), 1, &Device::Cpu).unwrap();
    let scratch = tmp("paligemma");
    let dir = scratch.path();
    let mut shards: [HashMap<String, Tensor>; 2] = Default::default();
    let mut index = serde_json::Map::new();
    for (name, t) in source.params().tensors() {
        let Some(rest) = name.strip_prefix(PG) else {
            continue;
        };
        let hf = if rest == "lm_head.weight" {
            // HF pads the vocabulary with unused rows.
            let pad = Tensor::ones((5, t.dim(1).unwrap()), DType::F32, &Device::Cpu).unwrap();
            shards[1].insert(
                "language_model.model.embed_tokens.weight".into(),
                Tensor::cat(&[&t, &pad], 0)
                    .unwrap()
                    .to_dtype(DType::BF16)
                    .unwrap(),
            );
            index.insert(
                "language_model.model.embed_tokens.weight".into(),
                "model-00002-of-00002.safetensors".into(),
            );
            continue;
        } else if let Some(r) = rest.strip_prefix("model.language_model.") {
            format!("language_model.model.{r}")
        } else {
            rest.strip_prefix("model.").unwrap().to_string()
        };
        let shard = usize::from(hf.starts_with("language_model."));
        index.insert(
            hf.clone(),
            format!("model-0000{}-of-00002.safetensors", shard + 1).into(),
        );
        shards[shard].insert(hf, t.to_dtype(DType::BF16).unwrap());
    }
    save(dir, "model-00001-of-00002.safetensors", &shards[0]);
    save(dir, "model-00002-of-00002.safetensors", &shards[1]);
    std::fs::write(
        dir.join("model.safetensors.index.json"),
        serde_json::json!({"metadata": {}, "weight_map": index}).to_string(),
    )
    .unwrap();
    let target = QuoVla::new(ModelConfig::tiny(), 2, &Device::Cpu).unwrap();
    let report = load_pretrained(&target, dir).unwrap();
    let bf = |n: &str| {
        values(
            &source
                .params()
                .get(n)
                .unwrap()
                .to_dtype(DType::BF16)
                .unwrap(),
        )
    };
    for name in [
        format!("{PG}lm_head.weight"),
        format!("{PG}model.vision_tower.vision_model.encoder.layers.1.mlp.fc2.weight"),
        format!("{PG}model.language_model.layers.0.self_attn.q_proj.weight"),
        format!("{PG}model.language_model.norm.weight"),
        format!("{PG}model.multi_modal_projector.linear.bias"),
    ] {
        assert_eq!(
            values(target.params().get(&name).unwrap()),
            bf(&name),
            "{name}"
        );
    }
    // The action expert is not in PaliGemma: fresh.
    assert!(report
        .fresh
        .iter()
        .any(|n| n.contains("gemma_expert.model.layers.0.mlp.up_proj")));
    assert!(report.fresh.iter().any(|n| n == "action_in_proj.weight"));
}

#[test]
fn bad_checkpoints_name_the_tensor() {
    let source = QuoVla::new(ModelConfig::tiny(), 1, &Device::Cpu).unwrap();
    let target = QuoVla::new(ModelConfig::tiny(), 2, &Device::Cpu).unwrap();
    let scratch = tmp("bad");
    let dir = scratch.path();
    let good = openpi_tensors(&source, DType::F32);

    let mut unknown = good.clone();
    unknown.insert(
        "paligemma_with_expert.paligemma.model.extra.weight".into(),
        Tensor::zeros(3, DType::F32, &Device::Cpu).unwrap(),
    );
    save(dir, "model.safetensors", &unknown);
    match load_pretrained(&target, dir) {
        Err(ModelError::UnknownTensor { name, .. }) => {
            assert_eq!(name, "paligemma_with_expert.paligemma.model.extra.weight")
        }
        other => panic!("{other:?}"),
    }

    let mut missing = good.clone();
    missing.remove("action_out_proj.bias");
    save(dir, "model.safetensors", &missing);
    match load_pretrained(&target, dir) {
        Err(ModelError::MissingTensor { name, .. }) => assert_eq!(name, "action_out_proj.bias"),
        other => panic!("{other:?}"),
    }

    let mut misshapen = good.clone();
    misshapen.insert(
        "time_mlp_in.bias".into(),
        Tensor::zeros(3, DType::F32, &Device::Cpu).unwrap(),
    );
    save(dir, "model.safetensors", &misshapen);
    match load_pretrained(&target, dir) {
        Err(ModelError::Shape { name, found, .. }) => {
            assert_eq!(name, "time_mlp_in.bias");
            assert_eq!(found, vec![3]);
        }
        other => panic!("{other:?}"),
    }

    std::fs::write(
        dir.join("model.safetensors"),
        b"\x10\x00\x00\x00\x00\x00\x00\x00{\"a\":",
    )
    .unwrap();
    assert!(matches!(
        load_pretrained(&target, dir),
        Err(ModelError::Weights { .. })
    ));
    std::fs::remove_file(dir.join("model.safetensors")).unwrap();
    assert!(matches!(
        load_pretrained(&target, dir),
        Err(ModelError::Weights { .. })
    ));
    std::fs::write(
        dir.join("model.safetensors.index.json"),
        r#"{"weight_map": {"a": "../../etc/passwd"}}"#,
    )
    .unwrap();
    assert!(matches!(
        load_pretrained(&target, dir),
        Err(ModelError::Weights { .. })
    ));
}
