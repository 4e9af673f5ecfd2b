//! Training infrastructure for QuoVLA (DESIGN §7), everything around the model and its
//! objective that a training run needs:
//!
//! - [`config`]: the train config (`TrainConfig`, TOML; `schemas/train.schema.json`);
//! - [`schedule`]: openpi's linear-warmup + cosine-decay learning rate;
//! - [`adamw`]: AdamW over named candle `Var`s whose state can be saved and resumed bit for
//!   bit (candle-nn keeps its moments private), with global-norm clipping and a weight-decay
//!   mask by parameter name;
//! - [`loader`]: batches from a chunk dataset (docs/chunk-dataset.md): deterministic shuffle
//!   by (seed, epoch), memory-bounded row-group reads, parallel image decode, openpi's
//!   `resize_with_pad` and augmentation, a prefetch thread, resumable position;
//! - [`checkpoint`]: atomic checkpoint folders with `latest` resolution and pruning;
//! - [`trainer`]: the training loop ([`trainer::train`]: steps, validation, checkpoints,
//!   resume), reporting progress as events the caller prints;
//! - [`plan`]: the memory plan (parameters, gradients, optimizer state per part, the
//!   activations measured by probes, the loader) and the counting allocator it reads;
//! - [`policy`]: a trained checkpoint loaded for inference (`quovla sample`, `quovla serve`).
//!
//! All randomness draws from [`quovla_model::Rng`], so a resumed run repeats an
//! uninterrupted one. The model and the objective live in `quovla-model`; printing and the
//! process-wide settings in the binary.

pub mod adamw;
pub mod checkpoint;
pub mod config;
mod error;
pub mod loader;
pub mod plan;
pub mod policy;
pub mod schedule;
pub mod trainer;

pub use adamw::{AdamW, AdamWOptions, StepStats};
pub use checkpoint::{Checkpoint, CheckpointState};
pub use config::{ConfigError, TrainConfig};
pub use error::{Error, Result};
pub use loader::{Batch, DataShape, LoaderOptions, LoaderState, TrainLoader, ValidationLoader};
pub use schedule::Schedule;
