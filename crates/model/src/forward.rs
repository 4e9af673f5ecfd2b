//! One pass of a model over tensors a user supplies — the prefix, the velocity at a given
//! `(x_τ, τ)` on both routes, and sampled actions from a given noise — so a model (or a
//! converted checkpoint) can be held against another implementation of π0.5 on the very
//! same numbers. `quovla forward` is this over safetensors files; the peer test holds it
//! against LeRobot's PI05 (tests/pi05/).

use std::collections::{BTreeMap, HashMap};

use candle_core::{DType, Tensor};

use crate::error::{ModelError, Result};
use crate::model::{PrefixInput, QuoVla};
use crate::tokenizer::Tokens;

/// Names of the input tensors [`run`] reads (shapes with `C` cameras, `B` samples, `L`
/// prompt tokens, `T` horizon, `D` action dim, `S` image side).
pub const INPUTS: &[(&str, &str)] = &[
    ("images", "f32 [C, B, 3, S, S] in [-1, 1]"),
    ("image_masks", "u8/i64 [C, B], 1 = the image is real"),
    ("token_ids", "i64 [B, L]"),
    ("token_mask", "u8/i64 [B, L], 1 = a real token"),
    (
        "x_t",
        "f32 [B, T, D], the noisy actions the velocity is asked at",
    ),
    ("tau", "f32 [B]"),
    ("noise", "f32 [B, T, D], the sampler's starting point"),
];

fn get<'a>(tensors: &'a HashMap<String, Tensor>, name: &str) -> Result<&'a Tensor> {
    tensors
        .get(name)
        .ok_or_else(|| ModelError::Input(format!("tensor `{name}` is missing")))
}

fn rows_i64(t: &Tensor, name: &str) -> Result<Vec<Vec<i64>>> {
    if t.rank() != 2 {
        return Err(ModelError::Input(format!(
            "`{name}` is {:?}, expected 2 dims",
            t.dims()
        )));
    }
    Ok(t.to_dtype(DType::I64)?.to_vec2::<i64>()?)
}

/// Runs the model on `tensors` (see [`INPUTS`]) and returns, by name: `prefix.embeddings`
/// `[B, M, d]` (what enters the VLM's first layer), `prefix.valid` (u8 `[B, M]`),
/// `prefix.positions` (i64 `[B, M]`), `prefix.hidden` (`H`), `v_raw` (π0.5's velocity: the
/// expert on the VLM's per-layer keys/values), `v_quantized` (through the quotient route;
/// equal to `v_raw` without the block), and `actions` (`steps` Euler steps from `noise`).
pub fn run(
    model: &QuoVla,
    tensors: &HashMap<String, Tensor>,
    steps: usize,
) -> Result<BTreeMap<String, Tensor>> {
    let device = model.device();
    let images = get(tensors, "images")?.to_dtype(DType::F32)?;
    let (c, b) = match images.dims() {
        [c, b, 3, _, _] => (*c, *b),
        d => {
            return Err(ModelError::Input(format!(
                "`images` is {d:?}, expected [C, B, 3, S, S]"
            )))
        }
    };
    let masks = rows_i64(get(tensors, "image_masks")?, "image_masks")?;
    if masks.len() != c || masks.iter().any(|m| m.len() != b) {
        return Err(ModelError::Input(format!(
            "`image_masks` must be [{c}, {b}] like the images"
        )));
    }
    let ids = rows_i64(get(tensors, "token_ids")?, "token_ids")?;
    let token_mask = rows_i64(get(tensors, "token_mask")?, "token_mask")?;
    if ids.len() != b || token_mask.len() != b {
        return Err(ModelError::Input(format!(
            "`token_ids` and `token_mask` must have {b} rows like the images"
        )));
    }
    let mut tokens = Vec::with_capacity(b);
    for (row, mask) in ids.iter().zip(&token_mask) {
        if row.len() != mask.len() {
            return Err(ModelError::Input(
                "`token_ids` and `token_mask` differ in shape".into(),
            ));
        }
        let ids = row
            .iter()
            .map(|&i| u32::try_from(i).map_err(|_| ModelError::Input(format!("token id {i}"))))
            .collect::<Result<Vec<u32>>>()?;
        let full_len = mask.iter().filter(|&&m| m != 0).count();
        tokens.push(Tokens {
            ids,
            mask: mask.iter().map(|&m| m != 0).collect(),
            truncated: false,
            full_len,
        });
    }
    let input = PrefixInput {
        images: (0..c)
            .map(|i| images.get(i)?.to_device(device))
            .collect::<candle_core::Result<Vec<_>>>()?,
        image_masks: masks
            .iter()
            .map(|m| m.iter().map(|&x| x != 0).collect())
            .collect(),
        tokens,
        state: None,
    };
    let x_t = get(tensors, "x_t")?
        .to_dtype(DType::F32)?
        .to_device(device)?;
    let noise = get(tensors, "noise")?
        .to_dtype(DType::F32)?
        .to_device(device)?;
    let tau: Vec<f32> = get(tensors, "tau")?.to_dtype(DType::F32)?.to_vec1()?;
    let want = [b, model.config().horizon, model.config().action_dim];
    if x_t.dims() != want || noise.dims() != want || tau.len() != b {
        return Err(ModelError::Input(format!(
            "`x_t` {:?}, `noise` {:?} must be {want:?} and `tau` [{b}], it is [{}]",
            x_t.dims(),
            noise.dims(),
            tau.len()
        )));
    }

    let prefix = model.prefix(&input)?;
    let raw = model.raw_context(&prefix)?;
    let (quantized, _) = model.quantized_context(&prefix)?;
    let m = prefix.valid.first().map_or(0, Vec::len);
    let valid: Vec<u8> = prefix
        .valid
        .iter()
        .flatten()
        .map(|&v| u8::from(v))
        .collect();
    let positions: Vec<i64> = prefix.positions.iter().flatten().copied().collect();
    let mut out = BTreeMap::new();
    if let Some(x0) = prefix.layer_inputs.first() {
        out.insert("prefix.embeddings".to_string(), x0.detach());
    }
    out.insert(
        "prefix.valid".to_string(),
        Tensor::from_vec(valid, (b, m), device)?,
    );
    out.insert(
        "prefix.positions".to_string(),
        Tensor::from_vec(positions, (b, m), device)?,
    );
    out.insert("prefix.hidden".to_string(), prefix.hidden.detach());
    out.insert(
        "v_raw".to_string(),
        model.velocity(&raw, &x_t, &tau)?.detach(),
    );
    out.insert(
        "v_quantized".to_string(),
        model.velocity(&quantized, &x_t, &tau)?.detach(),
    );
    out.insert(
        "actions".to_string(),
        model.sample_actions(&input, &noise, steps)?,
    );
    Ok(out)
}
