//! Differential test: our SigLIP tower and Gemma decoder against candle-transformers'
//! implementations (a dev-dependency only), loaded from the very same random weights.
//!
//! candle-transformers' PaliGemma does not compute what openpi computes (it L2-normalizes the
//! image features and scales them by √d along with the text embeddings), so the comparisons
//! are made where both sides define the same function:
//!
//! * the SigLIP tower's output (after `post_layernorm`, before the projector):
//!   [`QuoVla::vision_tower`] against `siglip::VisionModel` without its pooling head;
//! * the Gemma decoder over given embeddings with a causal mask, all positions, after the
//!   final RMSNorm: [`QuoVla::vlm_decoder`] against `gemma::Model::
//!   forward_embeds_without_projection` (which multiplies its input by √d first, so our side
//!   is given the input × √d, computed by the same candle op) followed by the final norm;
//! * last-token logits from token ids: our `embed_tokens` (× √d) → decoder (causal) → tied
//!   `lm_head` against `gemma::Model::forward`;
//! * our whole bidirectional [`QuoVla::prefix`] (images + padded prompt) against SigLIP →
//!   projector → Gemma under the same bidirectional mask, on the real tokens (padding rows
//!   get different RoPE positions on the two sides and are never attended to). Here the
//!   reference's image tokens are divided by √d before its built-in × √d.
//!
//! Everything is f32 on the CPU; the bound is an absolute 1e-5 on each element (the outputs
//! are O(1): LayerNorm/RMSNorm outputs, logits of a 0.02-std embedding).
#![allow(clippy::unwrap_used)]

use std::collections::HashMap;

use candle_core::{DType, Device, Module, Tensor};
use candle_nn::VarBuilder;
use candle_transformers::models::{gemma, siglip};
use quovla_model::config::{GemmaConfig, Init};
use quovla_model::{ops, ModelConfig, PrefixInput, QuoVla, Rng, Tokens};

const PG: &str = "paligemma_with_expert.paligemma.";
const TOL: f32 = 1e-5;

/// A model whose every parameter is random: the fresh init leaves biases at 0 and norm
/// gains at 0 (Gemma) or 1 (LayerNorm), which would hide a swapped or ignored bias/gain, so
/// those get N(0, 0.2²) added.
fn random_model(config: ModelConfig, seed: u64) -> QuoVla {
    let m = QuoVla::new(config.clone(), seed, &Device::Cpu).unwrap();
    for spec in config.param_specs() {
        if matches!(spec.init, Init::Normal(_)) {
            continue;
        }
        let base = m.params().get(&spec.name).unwrap();
        let n = base.elem_count();
        let mut rng = Rng::derive(seed ^ 0x5eed, &spec.name);
        let noise = Tensor::from_vec(rng.normal_vec(n, 0.2), base.shape(), &Device::Cpu).unwrap();
        let v = (base + noise).unwrap();
        m.params().set(&spec.name, &v, "test").unwrap();
    }
    m
}

/// Our parameters under the names candle-transformers' `VarBuilder`s read: the PaliGemma
/// layout relative to `paligemma_with_expert.paligemma.` (`model.vision_tower.vision_model.*`,
/// `model.multi_modal_projector.*`), plus a Gemma CausalLM layout under `gemma.` whose
/// `model.embed_tokens` is our tied `lm_head`.
fn reference_tensors(m: &QuoVla) -> HashMap<String, Tensor> {
    let mut out = HashMap::new();
    for (name, t) in m.params().tensors() {
        let Some(rest) = name.strip_prefix(PG) else {
            continue;
        };
        if let Some(lm) = rest.strip_prefix("model.language_model.") {
            out.insert(format!("gemma.model.{lm}"), t.clone());
        }
        if rest == "lm_head.weight" {
            out.insert("gemma.model.embed_tokens.weight".into(), t.clone());
        }
        out.insert(rest.to_string(), t);
    }
    out
}

fn siglip_config(c: &ModelConfig) -> siglip::VisionConfig {
    let v = &c.vision;
    siglip::VisionConfig {
        hidden_size: v.width,
        intermediate_size: v.mlp,
        num_hidden_layers: v.layers,
        num_attention_heads: v.heads,
        num_channels: 3,
        image_size: v.image_size,
        patch_size: v.patch_size,
        hidden_act: candle_nn::Activation::GeluPytorchTanh,
        layer_norm_eps: c.ln_eps,
    }
}

fn gemma_config(c: &ModelConfig) -> gemma::Config {
    let g = &c.vlm;
    gemma::Config {
        attention_bias: false,
        head_dim: g.head_dim,
        hidden_act: None,
        hidden_activation: Some(candle_nn::Activation::GeluPytorchTanh),
        hidden_size: g.width,
        intermediate_size: g.mlp,
        num_attention_heads: g.heads,
        num_hidden_layers: g.layers,
        num_key_value_heads: g.kv_heads,
        rms_norm_eps: c.rms_eps,
        rope_theta: c.rope_theta,
        vocab_size: c.vocab,
        max_position_embeddings: 1024,
    }
}

struct Reference {
    vision: siglip::VisionModel,
    projector: candle_nn::Linear,
    gemma: gemma::Model,
    /// `1 + w` of the final norm (candle-transformers keeps its `RmsNorm` private).
    final_norm: Tensor,
    rms_eps: f64,
}

impl Reference {
    fn new(m: &QuoVla) -> Reference {
        let c = m.config();
        let t = reference_tensors(m);
        let final_norm = (t["gemma.model.norm.weight"].clone() + 1.0).unwrap();
        let vb = VarBuilder::from_tensors(t, DType::F32, &Device::Cpu);
        let vision = siglip::VisionModel::new(
            &siglip_config(c),
            false,
            vb.pp("model.vision_tower.vision_model"),
        )
        .unwrap();
        let projector = candle_nn::linear(
            c.vision.width,
            c.vlm.width,
            vb.pp("model.multi_modal_projector.linear"),
        )
        .unwrap();
        let gemma = gemma::Model::new(false, &gemma_config(c), vb.pp("gemma")).unwrap();
        Reference {
            vision,
            projector,
            gemma,
            final_norm,
            rms_eps: c.rms_eps,
        }
    }

    /// Gemma over `x` (which it multiplies by √d), all positions, after the final norm.
    fn decoder(&mut self, x: &Tensor, mask: &Tensor) -> Tensor {
        self.gemma.clear_kv_cache();
        let h = self
            .gemma
            .forward_embeds_without_projection(x, Some(mask), 0)
            .unwrap();
        candle_nn::ops::rms_norm(&h, &self.final_norm, self.rms_eps as f32).unwrap()
    }
}

fn flat(t: &Tensor) -> Vec<f32> {
    t.flatten_all().unwrap().to_vec1::<f32>().unwrap()
}

/// Max |a − b| and max |b|, asserting the former is within [`TOL`].
fn compare(what: &str, ours: &Tensor, reference: &Tensor) -> f32 {
    assert_eq!(ours.dims(), reference.dims(), "{what}: shapes");
    let (a, b) = (flat(ours), flat(reference));
    let diff = a
        .iter()
        .zip(&b)
        .map(|(x, y)| (x - y).abs())
        .fold(0f32, f32::max);
    let scale = b.iter().map(|y| y.abs()).fold(0f32, f32::max);
    println!(
        "{what}: max |ours − candle-transformers| = {diff:.3e} (max |ref| = {scale:.3}, {} values)",
        b.len()
    );
    assert!(
        diff.is_finite() && diff <= TOL,
        "{what}: max difference {diff} > {TOL}"
    );
    assert!(
        scale > 0.1,
        "{what}: degenerate reference (max |ref| {scale})"
    );
    diff
}

fn randn(rng: &mut Rng, shape: &[usize], std: f64) -> Tensor {
    let n = shape.iter().product();
    Tensor::from_vec(rng.normal_vec(n, std), shape, &Device::Cpu).unwrap()
}

fn images(rng: &mut Rng, n: usize, size: usize) -> Tensor {
    let v: Vec<f32> = (0..n * 3 * size * size)
        .map(|_| rng.uniform_range(-1.0, 1.0) as f32)
        .collect();
    Tensor::from_vec(v, (n, 3, size, size), &Device::Cpu).unwrap()
}

/// `allowed[b][q][k] = k ≤ q`.
fn causal(b: usize, l: usize) -> Vec<Vec<Vec<bool>>> {
    vec![(0..l).map(|q| (0..l).map(|k| k <= q).collect()).collect(); b]
}

/// The reference's own masks use −∞ (ours −1e9): build it independently.
fn reference_mask(allowed: &[Vec<Vec<bool>>]) -> Tensor {
    let (b, l) = (allowed.len(), allowed[0].len());
    let lk = allowed[0][0].len();
    let v: Vec<f32> = allowed
        .iter()
        .flatten()
        .flatten()
        .map(|&ok| if ok { 0.0 } else { f32::NEG_INFINITY })
        .collect();
    Tensor::from_vec(v, (b, 1, l, lk), &Device::Cpu).unwrap()
}

/// `tiny`, and a grouped-query variant (2 KV heads shared by 4 query heads, head dim 32,
/// 3 layers, 3 SigLIP layers) so `repeat_kv` and our grouped reshape are both exercised with
/// a group size other than "all heads".
fn configs() -> Vec<ModelConfig> {
    let tiny = ModelConfig::tiny();
    let mut gqa = ModelConfig::tiny();
    gqa.preset = "tiny-gqa".into();
    gqa.vision.layers = 3;
    gqa.vision.heads = 8;
    gqa.vlm = GemmaConfig {
        width: 256,
        layers: 3,
        heads: 4,
        kv_heads: 2,
        head_dim: 32,
        mlp: 512,
    };
    gqa.expert.kv_heads = 2;
    gqa.expert.head_dim = 32;
    gqa.expert.layers = 3;
    vec![tiny, gqa]
}

#[test]
fn siglip_tower_matches_candle_transformers() {
    for (i, c) in configs().into_iter().enumerate() {
        let name = c.preset.clone();
        let s = c.vision.image_size;
        let m = random_model(c, 11 + i as u64);
        let reference = Reference::new(&m);
        let mut rng = Rng::new(21);
        let x = images(&mut rng, 3, s);
        let ours = m.vision_tower(&x).unwrap();
        let theirs = reference.vision.forward(&x).unwrap();
        compare(&format!("{name}: SigLIP tower"), &ours, &theirs);
        // The projector is one linear layer on both sides.
        let ours = m.embed_images(&x).unwrap();
        let theirs = theirs.apply(&reference.projector).unwrap();
        compare(&format!("{name}: SigLIP + projector"), &ours, &theirs);
    }
}

#[test]
fn gemma_decoder_matches_candle_transformers_causally() {
    for (i, c) in configs().into_iter().enumerate() {
        let name = c.preset.clone();
        let d = c.vlm.width;
        let m = random_model(c, 31 + i as u64);
        let mut reference = Reference::new(&m);
        let mut rng = Rng::new(41);
        let (b, l) = (2, 40);
        let x = randn(&mut rng, &[b, l, d], 0.5);
        let allowed = causal(b, l);
        let positions = vec![(0..l as i64).collect::<Vec<_>>(); b];
        // The reference scales its input by √d; give ours the same product, same op.
        let scaled = (&x * (d as f64).sqrt()).unwrap();
        let mask = ops::additive_mask(&allowed, &Device::Cpu).unwrap();
        let ours = m.vlm_decoder(&scaled, &positions, &mask).unwrap();
        let theirs = reference.decoder(&x, &reference_mask(&allowed));
        compare(
            &format!("{name}: Gemma, causal, final norm"),
            &ours,
            &theirs,
        );
    }
}

#[test]
fn gemma_logits_from_token_ids_match_candle_transformers() {
    for (i, c) in configs().into_iter().enumerate() {
        let name = c.preset.clone();
        let vocab = c.vocab as u64;
        let m = random_model(c, 51 + i as u64);
        let mut reference = Reference::new(&m);
        let mut rng = Rng::new(61);
        let (b, l) = (2, 33);
        let ids: Vec<Vec<u32>> = (0..b)
            .map(|_| (0..l).map(|_| rng.below(vocab) as u32).collect())
            .collect();
        let x = m.embed_tokens(&ids).unwrap();
        let positions = vec![(0..l as i64).collect::<Vec<_>>(); b];
        let mask = ops::additive_mask(&causal(b, l), &Device::Cpu).unwrap();
        let h = m.vlm_decoder(&x, &positions, &mask).unwrap();
        let table = m.params().get(&format!("{PG}lm_head.weight")).unwrap();
        let ours = ops::linear(&h.narrow(1, l - 1, 1).unwrap(), table, None).unwrap();
        let idx = Tensor::new(ids, &Device::Cpu).unwrap();
        reference.gemma.clear_kv_cache();
        let theirs = reference.gemma.forward(&idx, 0).unwrap();
        compare(&format!("{name}: Gemma last-token logits"), &ours, &theirs);
    }
}

#[test]
fn bidirectional_prefix_matches_siglip_projector_gemma() {
    for (i, c) in configs().into_iter().enumerate() {
        let name = c.preset.clone();
        let (s, d, n_img) = (c.vision.image_size, c.vlm.width, c.vision.tokens());
        let (vocab, len) = (c.vocab as u64, c.max_token_len);
        let m = random_model(c, 71 + i as u64);
        let mut reference = Reference::new(&m);
        let mut rng = Rng::new(81);
        let b = 2;
        let cams = [images(&mut rng, b, s), images(&mut rng, b, s)];
        // Prompts of 20 and 37 real tokens, padded at the end.
        let tokens: Vec<Tokens> = [20usize, 37]
            .iter()
            .map(|&n| Tokens {
                ids: (0..len)
                    .map(|j| if j < n { rng.below(vocab) as u32 } else { 256 })
                    .collect(),
                mask: (0..len).map(|j| j < n).collect(),
                truncated: false,
                full_len: n,
            })
            .collect();
        let input = PrefixInput {
            images: cams.to_vec(),
            image_masks: vec![vec![true; b]; 2],
            tokens: tokens.clone(),
            state: None,
        };
        let ours = m.prefix(&input).unwrap();

        // Reference: [SigLIP → projector per camera ; token embeddings], bidirectional over
        // the real tokens.
        let mut parts = Vec::new();
        for cam in &cams {
            let img = reference
                .vision
                .forward(cam)
                .unwrap()
                .apply(&reference.projector)
                .unwrap();
            // Image tokens enter Gemma unscaled (openpi); the reference multiplies every
            // input by √d.
            parts.push((img / (d as f64).sqrt()).unwrap());
        }
        let ids: Vec<Vec<u32>> = tokens.iter().map(|t| t.ids.clone()).collect();
        let idx = Tensor::new(ids, &Device::Cpu).unwrap();
        parts.push(reference.gemma.embed_tokens().forward(&idx).unwrap());
        let x = Tensor::cat(&parts, 1).unwrap();
        let valid: Vec<Vec<bool>> = tokens
            .iter()
            .map(|t| {
                let mut v = vec![true; 2 * n_img];
                v.extend_from_slice(&t.mask);
                v
            })
            .collect();
        assert_eq!(valid, ours.valid);
        let allowed: Vec<Vec<Vec<bool>>> = valid.iter().map(|v| vec![v.clone(); v.len()]).collect();
        let theirs = reference.decoder(&x, &reference_mask(&allowed));
        // Real tokens only: with padding at the end they sit at the same positions 0..n on
        // both sides; padded rows attend like any other but are roped differently.
        for (row, t) in tokens.iter().enumerate() {
            let n = 2 * n_img + t.mask.iter().filter(|&&v| v).count();
            let pick = |h: &Tensor| h.narrow(0, row, 1).unwrap().narrow(1, 0, n).unwrap();
            compare(
                &format!("{name}: bidirectional prefix H, sample {row} ({n} real tokens)"),
                &pick(&ours.hidden),
                &pick(&theirs),
            );
        }
    }
}
