//! What a loader yields: [`Batch`] (tensors, prompts, ids) of the shapes [`DataShape`]
//! describes, and [`HostBatch`], the same in plain vectors before it becomes tensors on the
//! device.

use candle_core::{Device, Tensor};
use serde::{Deserialize, Serialize};

use crate::error::{CandleExt, Result};

/// Shapes of the batches a loader yields.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DataShape {
    /// Actions per sample (H).
    pub horizon: usize,
    /// Padded width of state and actions (D).
    pub max_dim: usize,
    /// Real (unpadded) state dimensions: the first `state_dim` of `max_dim`.
    pub state_dim: usize,
    /// Real action dimensions.
    pub action_dim: usize,
    /// Camera columns, in image-slot order.
    pub cameras: Vec<String>,
    /// Square image side.
    pub image_size: u32,
}

/// One batch, as the model takes it.
#[derive(Debug, Clone)]
pub struct Batch {
    /// Per camera (slot order): `[B, 3, H, W]` float32 in `[-1, 1]`.
    pub images: Vec<Tensor>,
    /// Per camera, per sample: whether the image is present.
    pub image_masks: Vec<Vec<bool>>,
    /// `[B, max_dim]` float32, normalized, zero-padded.
    pub state: Tensor,
    /// `[B, horizon, max_dim]` float32, normalized, zero-padded.
    pub actions: Tensor,
    /// `[B, horizon]` float32, 1.0 where the step is past the episode end.
    pub action_is_pad: Tensor,
    /// Task prompts.
    pub prompts: Vec<String>,
    /// `episode_index` per sample.
    pub episode_index: Vec<i64>,
    /// `frame_index` per sample.
    pub frame_index: Vec<i64>,
}

impl Batch {
    /// Samples in the batch.
    pub fn len(&self) -> usize {
        self.prompts.len()
    }

    /// True for an empty batch (never yielded).
    pub fn is_empty(&self) -> bool {
        self.prompts.is_empty()
    }
}

/// A batch before it becomes tensors.
#[derive(Debug)]
pub(super) struct HostBatch {
    /// Per camera: `B × 3 × side × side` values.
    pub(super) images: Vec<Vec<f32>>,
    /// Per camera, per sample: whether the image is present.
    pub(super) masks: Vec<Vec<bool>>,
    /// `B × max_dim`.
    pub(super) state: Vec<f32>,
    /// `B × horizon × max_dim`.
    pub(super) actions: Vec<f32>,
    /// `B × horizon`, 1.0 past the episode end.
    pub(super) pad: Vec<f32>,
    /// Task prompts.
    pub(super) prompts: Vec<String>,
    /// `episode_index` per sample.
    pub(super) episode: Vec<i64>,
    /// `frame_index` per sample.
    pub(super) frame: Vec<i64>,
}

impl HostBatch {
    /// The tensors on `device`.
    pub(super) fn into_batch(self, shape: &DataShape, device: &Device) -> Result<Batch> {
        let n = self.prompts.len();
        let side = shape.image_size as usize;
        let (h, d) = (shape.horizon, shape.max_dim);
        let images = self
            .images
            .into_iter()
            .zip(&shape.cameras)
            .map(|(px, c)| {
                Tensor::from_vec(px, (n, 3, side, side), device).ctx(|| format!("images of {c}"))
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Batch {
            images,
            image_masks: self.masks,
            state: Tensor::from_vec(self.state, (n, d), device).ctx(|| "state".into())?,
            actions: Tensor::from_vec(self.actions, (n, h, d), device).ctx(|| "actions".into())?,
            action_is_pad: Tensor::from_vec(self.pad, (n, h), device)
                .ctx(|| "action_is_pad".into())?,
            prompts: self.prompts,
            episode_index: self.episode,
            frame_index: self.frame,
        })
    }
}
