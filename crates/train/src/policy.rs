//! A trained policy: a checkpoint loaded for inference, and `sample` — raw observation in,
//! un-normalized action chunk out. `quovla sample` calls it, and so will a policy server.

use std::path::Path;

use candle_core::{Device, Tensor};
use quovla_dataset::{ChunkDataset, Split};
use quovla_model::{PrefixInput, QuoVla, Rng, Tokenizer, Tokens};
use quovla_stats::Normalizer;

use crate::checkpoint::Checkpoint;
use crate::config::TrainConfig;
use crate::error::{CandleExt, Error, Result};
use crate::loader::{preprocess_image, preprocess_rgb, DataShape};
use crate::trainer::{model_config, tokenizer};

/// A camera frame as it reaches the policy.
#[derive(Debug, Clone)]
pub enum CameraImage {
    /// Encoded PNG/JPEG bytes (a dataset cell).
    Encoded(Vec<u8>),
    /// Decoded 8-bit RGB pixels of any size (a robot's or a simulator's array).
    Rgb(quovla_image::RgbImage),
}

/// One observation as a robot gives it.
#[derive(Debug, Clone)]
pub struct Observation {
    /// Per camera of the policy (in [`Policy::cameras`] order), or `None` when that camera
    /// has no image (masked out, as in training).
    pub images: Vec<Option<CameraImage>>,
    /// The raw (un-normalized) state, `state_dim` values.
    pub state: Vec<f32>,
    /// The task prompt.
    pub prompt: String,
}

/// One observation after the work that needs no model: images resized with padding and
/// scaled to `[-1, 1]`, the prompt tokenized, the state normalized and padded. Made by
/// [`Policy::prepare`] on any thread (a server's connection threads), sampled in batches by
/// [`Policy::sample_batch`].
#[derive(Debug, Clone)]
pub struct Prepared {
    /// Per camera, CHW values of the model's square side, or `None` when absent.
    images: Vec<Option<Vec<f32>>>,
    tokens: Tokens,
    /// Normalized, zero-padded to `max_dim`.
    state: Vec<f32>,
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
        ck.restore_model(&model, device)?;
        // LoRA adapters merged into their weights once, not added at every forward pass.
        let model = model.merged_lora()?;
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

    /// Euler steps of one sampled chunk.
    pub fn sample_steps(&self) -> usize {
        self.config.sample_steps
    }

    /// The un-normalized action chunk `[horizon][action_dim]` for one observation; `seed`
    /// picks the initial noise.
    pub fn sample(&self, obs: &Observation, seed: u64) -> Result<Vec<Vec<f32>>> {
        self.sample_one(&self.prepare(obs)?, seed)
    }

    /// As [`Policy::sample`] with the state already normalized and padded (a chunk-dataset
    /// row).
    pub fn sample_normalized(
        &self,
        images: &[Option<CameraImage>],
        state: &[f32],
        prompt: &str,
        seed: u64,
    ) -> Result<Vec<Vec<f32>>> {
        self.sample_one(&self.prepare_normalized(images, state, prompt)?, seed)
    }

    /// [`Policy::sample_batch`] of one.
    fn sample_one(&self, prepared: &Prepared, seed: u64) -> Result<Vec<Vec<f32>>> {
        let mut chunks = self.sample_batch(&[(prepared, seed)])?;
        Ok(chunks.remove(0))
    }

    /// The model-free part of [`Policy::sample`]: checks the state's length, normalizes it
    /// with the checkpoint's norm stats, then [`Policy::prepare_normalized`].
    pub fn prepare(&self, obs: &Observation) -> Result<Prepared> {
        if obs.state.len() != self.shape.state_dim {
            return Err(Error::Options(format!(
                "the state has {} values, the policy takes {}",
                obs.state.len(),
                self.shape.state_dim
            )));
        }
        let mut padded = vec![0f32; self.shape.max_dim];
        self.state_norm
            .normalize_into(&obs.state, &mut padded[..self.shape.state_dim])?;
        self.prepare_normalized(&obs.images, &padded, &obs.prompt)
    }

    /// Resizes and scales the images, tokenizes the prompt (with the state for π0.5's
    /// format) and pads the normalized state, as the training loader does without
    /// augmentation.
    pub fn prepare_normalized(
        &self,
        images: &[Option<CameraImage>],
        state: &[f32],
        prompt: &str,
    ) -> Result<Prepared> {
        let side = self.config.image_size();
        if images.len() != self.shape.cameras.len() {
            return Err(Error::Options(format!(
                "{} images for {} cameras ({})",
                images.len(),
                self.shape.cameras.len(),
                self.shape.cameras.join(", ")
            )));
        }
        let pixels = self
            .shape
            .cameras
            .iter()
            .zip(images)
            .map(|(camera, img)| {
                let px = match img {
                    None => return Ok(None),
                    Some(CameraImage::Encoded(bytes)) => preprocess_image(bytes, side),
                    Some(CameraImage::Rgb(rgb)) => preprocess_rgb(rgb, side),
                };
                px.map(Some)
                    .map_err(|e| Error::Options(format!("camera {camera}: {e}")))
            })
            .collect::<Result<Vec<_>>>()?;
        let real_state = &state[..self.shape.state_dim.min(state.len())];
        let format = match self.config.prompt_format {
            crate::config::PromptFormat::Pi05 => quovla_model::PromptFormat::Pi05,
            crate::config::PromptFormat::Plain => quovla_model::PromptFormat::Plain,
        };
        let tokens = self.tokenizer.encode(
            prompt,
            Some(real_state),
            format,
            self.model.config().max_token_len,
        )?;
        let mut padded = vec![0f32; self.shape.max_dim];
        for (p, &v) in padded.iter_mut().zip(state) {
            *p = v;
        }
        Ok(Prepared {
            images: pixels,
            tokens,
            state: padded,
        })
    }

    /// One un-normalized action chunk per prepared observation, sampled together as one
    /// batch; each observation's noise comes from its own seed, as [`Policy::sample`] draws
    /// it.
    pub fn sample_batch(&self, batch: &[(&Prepared, u64)]) -> Result<Vec<Vec<Vec<f32>>>> {
        if batch.is_empty() {
            return Ok(Vec::new());
        }
        let device = self.model.device();
        let prefix = self.batch_input(batch.iter().map(|(p, _)| *p))?;
        let (b, t, d) = (batch.len(), self.shape.horizon, self.shape.max_dim);
        let mut noise = Vec::with_capacity(b * t * d);
        for (_, seed) in batch {
            noise.extend(Rng::derive(*seed, "sample").normal_vec(t * d, 1.0));
        }
        let noise = Tensor::from_vec(noise, (b, t, d), device).ctx(|| "noise".into())?;
        let actions = self
            .model
            .sample_actions(&prefix, &noise, self.config.sample_steps)?;
        let rows = actions.to_vec3::<f32>().ctx(|| "reading actions".into())?;
        rows.iter()
            .map(|chunk| {
                chunk
                    .iter()
                    .map(|r| Ok(self.action_norm.denormalize(r)?))
                    .collect()
            })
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
        images: &[Option<CameraImage>],
        state: &[f32],
        prompt: &str,
    ) -> Result<PrefixInput> {
        let prepared = self.prepare_normalized(images, state, prompt)?;
        self.batch_input(std::iter::once(&prepared))
    }

    /// Stacks prepared observations into the model's batch input; an absent image is `-1`
    /// everywhere (black) and masked out.
    fn batch_input<'a>(&self, batch: impl Iterator<Item = &'a Prepared>) -> Result<PrefixInput> {
        let device = self.model.device();
        let side = self.config.image_size() as usize;
        let cameras = self.shape.cameras.len();
        let mut pixels = vec![Vec::new(); cameras];
        let mut masks = vec![Vec::new(); cameras];
        let (mut tokens, mut states) = (Vec::new(), Vec::new());
        for prepared in batch {
            for (c, img) in prepared.images.iter().enumerate() {
                match img {
                    Some(px) => pixels[c].extend_from_slice(px),
                    None => pixels[c].extend(std::iter::repeat_n(-1.0f32, 3 * side * side)),
                }
                masks[c].push(img.is_some());
            }
            tokens.push(prepared.tokens.clone());
            states.extend_from_slice(&prepared.state);
        }
        let b = tokens.len();
        let images = pixels
            .into_iter()
            .map(|px| {
                Tensor::from_vec(px, (b, 3, side, side), device).ctx(|| "image tensor".into())
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(PrefixInput {
            images,
            image_masks: masks,
            tokens,
            state: Some(
                Tensor::from_vec(states, (b, self.shape.max_dim), device)
                    .ctx(|| "state tensor".into())?,
            ),
        })
    }
}

/// The data shape a checkpoint was trained on: its `policy.json`, or (a checkpoint written
/// before that file existed) its dataset's, when that is still there. Either must agree with
/// the norm stats' dims.
fn checkpoint_shape(
    ck: &Checkpoint,
    config: &TrainConfig,
    state_dim: usize,
    action_dim: usize,
) -> Result<DataShape> {
    let (shape, source) = match &ck.shape {
        Some(shape) => (shape.clone(), crate::checkpoint::POLICY_FILE.to_string()),
        None => match ChunkDataset::open(&config.dataset) {
            Ok(ds) => {
                let opts = crate::loader::LoaderOptions::from_config(config, ds.info())?;
                let v = crate::loader::ValidationLoader::new(&ds, &opts, Some(0), &Device::Cpu)?;
                (v.shape().clone(), config.dataset.display().to_string())
            }
            Err(_) => {
                return Err(Error::format(
                    &ck.dir,
                    format!(
                        "no {} and the training dataset {} is gone; its shape (cameras, horizon; state {state_dim} / action {action_dim} dims) is needed",
                        crate::checkpoint::POLICY_FILE,
                        config.dataset.display()
                    ),
                ))
            }
        },
    };
    if (shape.state_dim, shape.action_dim) != (state_dim, action_dim)
        || shape.state_dim > shape.max_dim
        || shape.action_dim > shape.max_dim
    {
        return Err(Error::format(
            &ck.dir,
            format!(
                "{source}: state {} / action {} dims (of {}), norm_stats.json has {state_dim} / {action_dim}",
                shape.state_dim,
                shape.action_dim,
                shape.max_dim
            ),
        ));
    }
    Ok(shape)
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
    pub images: Vec<Option<CameraImage>>,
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
                            .map(|b| CameraImage::Encoded(b.to_vec()))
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
