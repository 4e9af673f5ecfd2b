//! What a loader is asked for: [`LoaderOptions`] (from the train config, cameras resolved
//! against the chunk dataset) and [`LoaderState`], the position a checkpoint saves.

use quovla_dataset::ChunkInfo;
use serde::{Deserialize, Serialize};

use crate::config::{short_camera_name, AugmentConfig, TrainConfig};
use crate::error::{Error, Result};

/// Where a training loader stands: the next batch is batch `cursor` of epoch `epoch`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct LoaderState {
    /// Epochs completed.
    pub epoch: u64,
    /// Batches already taken in this epoch.
    pub cursor: u64,
}

/// How a loader reads (see [`LoaderOptions::from_config`]).
#[derive(Debug, Clone, PartialEq)]
pub struct LoaderOptions {
    /// Samples per batch.
    pub batch_size: usize,
    /// Seed of the order and the augmentation.
    pub seed: u64,
    /// Camera columns (`observation.images.<name>`), in image-slot order.
    pub cameras: Vec<String>,
    /// Square side images are resized (with padding) to.
    pub image_size: u32,
    /// Training augmentation; `None`: none. Validation never augments.
    pub augment: Option<AugmentConfig>,
    /// Rows shuffled together (see the module doc).
    pub shuffle_buffer: usize,
    /// Batches prepared ahead.
    pub prefetch: usize,
}

impl LoaderOptions {
    /// The options of a train config for a chunk dataset (cameras resolved against it).
    pub fn from_config(config: &TrainConfig, info: &ChunkInfo) -> Result<LoaderOptions> {
        Ok(LoaderOptions {
            batch_size: config.batch_size,
            seed: config.seed,
            cameras: resolve_cameras(config.cameras.as_deref(), info)?,
            image_size: config.image_size(),
            augment: config.augment.enabled.then(|| config.augment.clone()),
            shuffle_buffer: config.loader.shuffle_buffer,
            prefetch: config.loader.prefetch,
        })
    }
}

/// The camera columns for the config's `cameras` (short names or column names; `None`: all
/// of the dataset's, in its order). An unknown camera is an error naming `cameras[i]`.
pub fn resolve_cameras(requested: Option<&[String]>, info: &ChunkInfo) -> Result<Vec<String>> {
    let Some(requested) = requested else {
        return Ok(info.cameras.clone());
    };
    requested
        .iter()
        .enumerate()
        .map(|(i, r)| {
            info.cameras
                .iter()
                .find(|c| c.as_str() == r || short_camera_name(c) == short_camera_name(r))
                .cloned()
                .ok_or_else(|| {
                    let have: Vec<&str> =
                        info.cameras.iter().map(|c| short_camera_name(c)).collect();
                    Error::Options(format!(
                        "cameras[{i}]: {r:?} is not a camera of the chunk dataset (it has: {})",
                        if have.is_empty() {
                            "none".to_string()
                        } else {
                            have.join(", ")
                        }
                    ))
                })
        })
        .collect()
}
