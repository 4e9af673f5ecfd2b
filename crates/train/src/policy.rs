//! A trained policy: a checkpoint loaded for inference, and `sample` — raw observation in,
//! un-normalized action chunk out. `quovla sample` calls it, and so will a policy server.

use std::path::Path;

use candle_core::{Device, Tensor};
use quovla_dataset::{ChunkDataset, Split};
use quovla_model::{PrefixInput, QuoVla, Rng, Tokenizer};
use quovla_stats::Normalizer;

use crate::checkpoint::Checkpoint;
use crate::config::TrainConfig;
use crate::error::{CandleExt, Error, Result};
use crate::loader::{preprocess_image, DataShape};
use crate::trainer::{model_config, tokenizer};

/// One observation as a robot gives it.
#[derive(Debug, Clone)]
pub struct Observation {
    /// Per camera of the policy (in [`Policy::cameras`] order): encoded PNG/JPEG bytes, or
    /// `None` when that camera has no image.
    pub images: Vec<Option<Vec<u8>>>,
    /// The raw (un-normalized) state, `state_dim` values.
    pub state: Vec<f32>,
    /// The task prompt.
    pub prompt: String,
}

/// A checkpoint ready to sample from.
pub struct Policy {
    model: QuoVla,
    tokenizer: Tokenizer,
    config: TrainConfig,
    shape: DataShape,
    state_norm: Normalizer,
    action_norm: Normalizer,
    step: u64,
}

impl Policy {
    /// Loads a checkpoint folder (`…/checkpoints/step-NNNNNN`) or a run folder (its latest
    /// checkpoint).
    pub fn load(path: &Path, device: &Device) -> Result<Policy> {
        let ck = match Checkpoint::open(path) {
            Ok(ck) => ck,
            Err(first) => match Checkpoint::latest(path) {
                Ok(Some(ck)) => ck,
                _ => return Err(first),
            },
        };
        let file: quovla_stats::OpenpiNormStatsFile = serde_json::from_slice(&ck.norm_stats)
            .map_err(|e| Error::format(&ck.dir, format!("norm_stats.json: {e}")))?;
        let (state_norm, action_norm) = quovla_dataset::chunk::normalizers(&file)?;
        let config = ck.config.clone();
        let shape = checkpoint_shape(&ck, &config, state_norm.dims(), action_norm.dims())?;
        let model = QuoVla::new(model_config(&config, &shape)?, config.seed, device)?;
        let tensors = ck.load_model(device)?;
        for name in model
            .params()
            .names()
            .map(str::to_string)
            .collect::<Vec<_>>()
        {
            let t = tensors
                .get(&name)
                .ok_or_else(|| Error::param(&name, "missing from the checkpoint"))?;
            model
                .params()
                .set(&name, t, &ck.dir.display().to_string())?;
        }
        Ok(Policy {
            model,
            tokenizer: tokenizer(&config)?,
            config,
            shape,
            state_norm,
            action_norm,
            step: ck.step(),
        })
    }

    /// The cameras the policy expects, in order.
    pub fn cameras(&self) -> &[String] {
        &self.shape.cameras
    }

    /// Steps the checkpoint was trained for.
    pub fn step(&self) -> u64 {
        self.step
    }

    /// The data shape (horizon, dims).
    pub fn shape(&self) -> &DataShape {
        &self.shape
    }

    /// The un-normalized action chunk `[horizon][action_dim]` for one observation; `seed`
    /// picks the initial noise.
    pub fn sample(&self, obs: &Observation, seed: u64) -> Result<Vec<Vec<f32>>> {
        let mut padded = vec![0f32; self.shape.max_dim];
        if obs.state.len() != self.shape.state_dim {
            return Err(Error::Options(format!(
                "the state has {} values, the policy takes {}",
                obs.state.len(),
                self.shape.state_dim
            )));
        }
        self.state_norm
            .normalize_into(&obs.state, &mut padded[..self.shape.state_dim])?;
        self.sample_normalized(&obs.images, &padded, &obs.prompt, seed)
    }

    /// As [`Policy::sample`] with the state already normalized and padded (a chunk-dataset
    /// row).
    pub fn sample_normalized(
        &self,
        images: &[Option<Vec<u8>>],
        state: &[f32],
        prompt: &str,
        seed: u64,
    ) -> Result<Vec<Vec<f32>>> {
        let device = self.model.device();
        let prefix = self.prefix_input(images, state, prompt)?;
        let (t, d) = (self.shape.horizon, self.shape.max_dim);
        let noise = Tensor::from_vec(
            Rng::derive(seed, "sample").normal_vec(t * d, 1.0),
            (1, t, d),
            device,
        )
        .ctx(|| "noise".into())?;
        let actions = self
            .model
            .sample_actions(&prefix, &noise, self.config.sample_steps)?;
        let rows = actions
            .squeeze(0)
            .and_then(|a| a.to_vec2::<f32>())
            .ctx(|| "reading actions".into())?;
        rows.iter()
            .map(|r| Ok(self.action_norm.denormalize(r)?))
            .collect()
    }

    /// The model.
    pub fn model(&self) -> &QuoVla {
        &self.model
    }

    /// The model input for one observation (images as stored, the state normalized and
    /// padded): decoded and resized images, the tokenized prompt, the state tensor.
    pub fn prefix_input(
        &self,
        images: &[Option<Vec<u8>>],
        state: &[f32],
        prompt: &str,
    ) -> Result<PrefixInput> {
        let device = self.model.device();
        let side = self.config.image_size();
        if images.len() != self.shape.cameras.len() {
            return Err(Error::Options(format!(
                "{} images for {} cameras ({})",
                images.len(),
                self.shape.cameras.len(),
                self.shape.cameras.join(", ")
            )));
        }
        let mut tensors = Vec::new();
        let mut masks = Vec::new();
        for (camera, img) in self.shape.cameras.iter().zip(images) {
            let (px, present) = match img {
                Some(bytes) => (
                    preprocess_image(bytes, side)
                        .map_err(|e| Error::Options(format!("camera {camera}: {e}")))?,
                    true,
                ),
                None => (vec![-1.0; 3 * (side as usize).pow(2)], false),
            };
            tensors.push(
                Tensor::from_vec(px, (1, 3, side as usize, side as usize), device)
                    .ctx(|| "image tensor".into())?,
            );
            masks.push(vec![present]);
        }
        let real_state = &state[..self.shape.state_dim.min(state.len())];
        let format = match self.config.prompt_format {
            crate::config::PromptFormat::Pi05 => quovla_model::PromptFormat::Pi05,
            crate::config::PromptFormat::Plain => quovla_model::PromptFormat::Plain,
        };
        let tokens = vec![self.tokenizer.encode(
            prompt,
            Some(real_state),
            format,
            self.model.config().max_token_len,
        )?];
        let mut padded = vec![0f32; self.shape.max_dim];
        for (p, &v) in padded.iter_mut().zip(state) {
            *p = v;
        }
        let prefix = PrefixInput {
            images: tensors,
            image_masks: masks,
            tokens,
            state: Some(
                Tensor::from_vec(padded, (1, self.shape.max_dim), device)
                    .ctx(|| "state tensor".into())?,
            ),
        };
        Ok(prefix)
    }
}

/// The data shape a checkpoint was trained on: from its dataset when that is still there,
/// else from the norm stats and the preset (horizon 50, 32 dims).
fn checkpoint_shape(
    ck: &Checkpoint,
    config: &TrainConfig,
    state_dim: usize,
    action_dim: usize,
) -> Result<DataShape> {
    if let Ok(ds) = ChunkDataset::open(&config.dataset) {
        let opts = crate::loader::LoaderOptions::from_config(config, ds.info())?;
        let v = crate::loader::ValidationLoader::new(&ds, &opts, Some(0), &Device::Cpu)?;
        return Ok(v.shape().clone());
    }
    Err(Error::format(
        &ck.dir,
        format!(
            "the training dataset {} is gone; its shape (cameras, horizon; state {state_dim} / action {action_dim} dims) is needed",
            config.dataset.display()
        ),
    ))
}

/// One row of a chunk dataset, for `quovla sample`.
#[derive(Debug, Clone)]
pub struct DatasetFrame {
    /// Episode.
    pub episode: i64,
    /// Frame.
    pub frame: i64,
    /// The prompt.
    pub prompt: String,
    /// Normalized, padded state.
    pub state: Vec<f32>,
    /// Per policy camera, the encoded image.
    pub images: Vec<Option<Vec<u8>>>,
    /// Un-normalized ground-truth actions `[horizon][action_dim]` with the pad mask.
    pub actions: Vec<Vec<f32>>,
    /// `action_is_pad`.
    pub action_is_pad: Vec<bool>,
}

/// Finds `(episode, frame)` in a chunk dataset (validation split first, then training), or
/// the first validation row when not given.
pub fn dataset_frame(
    policy: &Policy,
    dataset: &Path,
    episode: Option<i64>,
    frame: Option<i64>,
) -> Result<DatasetFrame> {
    let ds = ChunkDataset::open(dataset)?;
    let info = ds.info();
    let shape = &policy.shape;
    if info.horizon != shape.horizon || info.max_dim != shape.max_dim {
        return Err(Error::Options(format!(
            "{}: horizon {} / max_dim {}, the policy was trained with {} / {}",
            dataset.display(),
            info.horizon,
            info.max_dim,
            shape.horizon,
            shape.max_dim
        )));
    }
    let columns: Vec<usize> = shape
        .cameras
        .iter()
        .map(|c| {
            info.cameras
                .iter()
                .position(|x| x == c)
                .ok_or_else(|| Error::Options(format!("{}: no camera {c}", dataset.display())))
        })
        .collect::<Result<_>>()?;
    for split in [Split::Validation, Split::Train] {
        for rows in ds.read_rows(split, true) {
            let rows = rows?;
            for r in 0..rows.len() {
                let hit = match (episode, frame) {
                    (Some(e), Some(f)) => rows.episode_index[r] == e && rows.frame_index[r] == f,
                    (Some(e), None) => rows.episode_index[r] == e,
                    (None, Some(f)) => rows.frame_index[r] == f,
                    (None, None) => true,
                };
                if !hit {
                    continue;
                }
                let (h, d) = (shape.horizon, shape.max_dim);
                let state = rows.state[r * d..(r + 1) * d].to_vec();
                let actions = (0..h)
                    .map(|k| {
                        let at = (r * h + k) * d;
                        Ok(policy.action_norm.denormalize(&rows.actions[at..at + d])?)
                    })
                    .collect::<Result<Vec<_>>>()?;
                let images = columns
                    .iter()
                    .map(|&c| {
                        rows.images
                            .get(c)
                            .and_then(|col| col.get(r))
                            .filter(|b| !b.is_empty())
                            .map(|b| b.to_vec())
                    })
                    .collect();
                return Ok(DatasetFrame {
                    episode: rows.episode_index[r],
                    frame: rows.frame_index[r],
                    prompt: rows.prompt[r].clone(),
                    state,
                    images,
                    actions,
                    action_is_pad: rows.action_is_pad[r * h..(r + 1) * h].to_vec(),
                });
            }
        }
    }
    Err(Error::Options(format!(
        "{}: no row for episode {episode:?}, frame {frame:?}",
        dataset.display()
    )))
}
