//! Loading pretrained weights from a local folder (nothing is downloaded): openpi's and
//! LeRobot's π0.5 PyTorch `model.safetensors`, and Hugging Face PaliGemma
//! (`google/paligemma-3b-pt-224`, sharded with `model.safetensors.index.json`).
//!
//! f32, bf16 and f16 tensors are converted to f32. Every tensor in the files must map to a
//! parameter of the model with the right shape; whatever the layout does not hold is
//! initialized fresh (the quotient block always, the action expert for PaliGemma), and the
//! `final` quotient route's expert prefix projections start from the same layer's VLM
//! key/value projections.

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::path::{Path, PathBuf};

use candle_core::Tensor;

use crate::error::{ModelError, Result};
use crate::model::QuoVla;

/// Which checkpoint layout a folder holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Layout {
    /// openpi's π0.5 PyTorch export (`paligemma_with_expert.*`, `action_in_proj`, …).
    Openpi,
    /// LeRobot's copy of it: every key prefixed with `model.`.
    Lerobot,
    /// Hugging Face PaliGemma: `vision_tower.*`, `multi_modal_projector.*`, `language_model.*`
    /// (or the newer `model.vision_tower.*`, `model.language_model.*`, `lm_head.*`).
    PaliGemma,
}

/// What [`load_pretrained`] did.
#[derive(Debug, Clone, Default)]
pub struct LoadReport {
    /// Parameters set from the files.
    pub loaded: usize,
    /// Parameters left at their fresh value.
    pub fresh: Vec<String>,
    /// Tensors in the files that the model deliberately ignores (`gemma_expert.lm_head`).
    pub ignored: Vec<String>,
    /// Expert prefix projections copied from the VLM.
    pub copied_from_vlm: usize,
}

/// The safetensors files of a folder: `model.safetensors`, or the shards an index names.
pub fn weight_files(folder: &Path) -> Result<Vec<PathBuf>> {
    let single = folder.join("model.safetensors");
    if single.is_file() {
        return Ok(vec![single]);
    }
    let index = folder.join("model.safetensors.index.json");
    let text = std::fs::read_to_string(&index).map_err(|e| ModelError::Weights {
        path: folder.display().to_string(),
        why: format!("neither model.safetensors nor a readable model.safetensors.index.json: {e}"),
    })?;
    let json: serde_json::Value = serde_json::from_str(&text).map_err(|e| ModelError::Weights {
        path: index.display().to_string(),
        why: e.to_string(),
    })?;
    let map = json
        .get("weight_map")
        .and_then(|m| m.as_object())
        .ok_or_else(|| ModelError::Weights {
            path: index.display().to_string(),
            why: "no `weight_map` object".into(),
        })?;
    let mut files = BTreeSet::new();
    for (name, file) in map {
        let file = file.as_str().ok_or_else(|| ModelError::Weights {
            path: index.display().to_string(),
            why: format!("weight_map[{name}] is not a file name"),
        })?;
        // A shard name is a plain file name inside the folder, never a path out of it.
        if file.contains('/') || file.contains('\\') || file == ".." {
            return Err(ModelError::Weights {
                path: index.display().to_string(),
                why: format!("shard `{file}` is not a file name in the folder"),
            });
        }
        files.insert(folder.join(file));
    }
    Ok(files.into_iter().collect())
}

/// Guesses the layout from the tensor names.
pub fn detect_layout(names: &[String]) -> Option<Layout> {
    if names
        .iter()
        .any(|n| n.starts_with("model.paligemma_with_expert."))
    {
        Some(Layout::Lerobot)
    } else if names
        .iter()
        .any(|n| n.starts_with("paligemma_with_expert."))
    {
        Some(Layout::Openpi)
    } else if names.iter().any(|n| {
        n.starts_with("vision_tower.")
            || n.starts_with("language_model.")
            || n.starts_with("model.vision_tower.")
    }) {
        Some(Layout::PaliGemma)
    } else {
        None
    }
}

/// Our name for a tensor of a file in `layout`; `Ok(None)` for tensors deliberately unused.
pub fn map_name(layout: Layout, name: &str) -> Option<Option<String>> {
    const PG: &str = "paligemma_with_expert.paligemma";
    let ours = match layout {
        Layout::Openpi => name.to_string(),
        Layout::Lerobot => name.strip_prefix("model.")?.to_string(),
        Layout::PaliGemma => {
            if let Some(rest) = name
                .strip_prefix("vision_tower.")
                .or_else(|| name.strip_prefix("model.vision_tower."))
            {
                format!("{PG}.model.vision_tower.{rest}")
            } else if let Some(rest) = name
                .strip_prefix("multi_modal_projector.")
                .or_else(|| name.strip_prefix("model.multi_modal_projector."))
            {
                format!("{PG}.model.multi_modal_projector.{rest}")
            } else if name == "language_model.model.embed_tokens.weight"
                || name == "model.language_model.embed_tokens.weight"
                || name == "language_model.lm_head.weight"
                || name == "lm_head.weight"
            {
                format!("{PG}.lm_head.weight")
            } else if let Some(rest) = name
                .strip_prefix("language_model.model.")
                .or_else(|| name.strip_prefix("model.language_model."))
            {
                format!("{PG}.model.language_model.{rest}")
            } else {
                return None;
            }
        }
    };
    if ours.starts_with("paligemma_with_expert.gemma_expert.lm_head.") {
        return Some(None);
    }
    Some(Some(ours))
}

/// Loads pretrained weights from `folder` into `model`.
pub fn load_pretrained(model: &QuoVla, folder: &Path) -> Result<LoadReport> {
    let files = weight_files(folder)?;
    let params = model.params();
    let mut report = LoadReport::default();
    let mut set: BTreeMap<String, String> = BTreeMap::new();
    let mut layout = None;
    for file in &files {
        let source = file.display().to_string();
        let tensors: HashMap<String, Tensor> = crate::params::read_safetensors(file)?;
        let mut names: Vec<String> = tensors.keys().cloned().collect();
        names.sort();
        let this = match layout {
            Some(l) => l,
            None => {
                let l = detect_layout(&names).ok_or_else(|| ModelError::Weights {
                    path: source.clone(),
                    why: "not an openpi, LeRobot or PaliGemma checkpoint (no known tensor names)"
                        .into(),
                })?;
                layout = Some(l);
                l
            }
        };
        for name in names {
            let ours = match map_name(this, &name) {
                Some(Some(ours)) => ours,
                Some(None) => {
                    report.ignored.push(name);
                    continue;
                }
                None => return Err(ModelError::UnknownTensor { file: source, name }),
            };
            if !params.contains(&ours) || ours.starts_with("quovla.") {
                return Err(ModelError::UnknownTensor { file: source, name });
            }
            let mut t = tensors[&name].clone();
            // Hugging Face pads PaliGemma's 257 152-token vocabulary to 257 216 rows; the
            // extra rows are never used.
            let vocab = model.config().vocab;
            if this == Layout::PaliGemma
                && ours.ends_with("lm_head.weight")
                && t.dims().len() == 2
                && t.dim(0)? > vocab
            {
                t = t.narrow(0, 0, vocab)?;
            }
            let t = &t;
            if let Some(prev) = set.get(&ours) {
                // HF PaliGemma may store the tied embedding twice; both copies must agree.
                let a = params.get(&ours)?;
                let same = a.dims() == t.dims()
                    && crate::ops::scalar(
                        &(a - t.to_dtype(candle_core::DType::F32)?)?
                            .abs()?
                            .max_all()?,
                    )? == 0.0;
                if !same {
                    return Err(ModelError::Weights {
                        path: source,
                        why: format!(
                            "`{name}` and `{prev}` both give `{ours}` with different values"
                        ),
                    });
                }
                continue;
            }
            params.set(&ours, t, &source)?;
            set.insert(ours, name);
        }
    }
    let layout = layout.ok_or_else(|| ModelError::Weights {
        path: folder.display().to_string(),
        why: "no tensors".into(),
    })?;
    // openpi/LeRobot checkpoints must hold every parameter openpi has; PaliGemma the VLM.
    for name in params.names() {
        if set.contains_key(name) {
            continue;
        }
        let required = match layout {
            Layout::Openpi | Layout::Lerobot => !name.starts_with("quovla."),
            Layout::PaliGemma => name.starts_with("paligemma_with_expert.paligemma."),
        };
        if required {
            return Err(ModelError::MissingTensor {
                file: folder.display().to_string(),
                name: name.to_string(),
            });
        }
        report.fresh.push(name.to_string());
    }
    report.loaded = set.len();
    // The `final` quotient route's expert projections of H̃ start as the same layer's VLM k/v
    // projections (DESIGN §15); the default per-layer route has none.
    let vlm_layers = model.config().vlm.layers;
    for i in 0..model.config().expert.layers.min(vlm_layers) {
        for proj in ["k_proj", "v_proj"] {
            let src = format!("paligemma_with_expert.paligemma.model.language_model.layers.{i}.self_attn.{proj}.weight");
            let dst = format!("quovla.expert_prefix.layers.{i}.{proj}.weight");
            if set.contains_key(&src) && params.contains(&dst) {
                let value = params.get(&src)?.detach();
                params.set(&dst, &value, &src)?;
                report.copied_from_vlm += 1;
            }
        }
    }
    Ok(report)
}
