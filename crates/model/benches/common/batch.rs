//! The training batch of the `tiny` benchmark, shared by `benches/model.rs` and
//! `examples/dump_batch.rs` so that `bench/torch_tiny.py --check` recomputes exactly the batch
//! the benchmark times: two cameras of clamped noise, byte prompts, noise actions, all drawn
//! from `Rng::new(1)`.

use candle_core::{Device, Tensor};
use quovla_model::{FlowNoise, PrefixInput, PromptFormat, QuoVla, Rng, Tokenizer, TrainInput};

/// `b` samples for `model`'s preset.
pub fn batch(
    model: &QuoVla,
    b: usize,
) -> Result<(TrainInput, FlowNoise), Box<dyn std::error::Error>> {
    let c = model.config();
    let d = Device::Cpu;
    let s = c.vision.image_size;
    let mut rng = Rng::new(1);
    let mut images = Vec::new();
    for _ in 0..2 {
        images.push(
            Tensor::from_vec(rng.normal_vec(b * 3 * s * s, 0.5), (b, 3, s, s), &d)?
                .clamp(-1.0, 1.0)?,
        );
    }
    let tokens = (0..b)
        .map(|i| {
            Tokenizer::Bytes.encode(
                &format!("move to the red block {i}"),
                None,
                PromptFormat::Plain,
                c.max_token_len,
            )
        })
        .collect::<Result<Vec<_>, _>>()?;
    let actions = Tensor::from_vec(
        rng.normal_vec(b * c.horizon * c.action_dim, 0.5),
        (b, c.horizon, c.action_dim),
        &d,
    )?;
    let flow = FlowNoise::draw(&mut rng, b, c.horizon, c.action_dim, &d)?;
    Ok((
        TrainInput {
            prefix: PrefixInput {
                images,
                image_masks: vec![vec![true; b]; 2],
                tokens,
                state: None,
            },
            actions,
            real_action_dims: 7,
            vlm_frozen: false,
        },
        flow,
    ))
}
