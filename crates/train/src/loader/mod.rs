//! Batches from a chunk dataset (docs/chunk-dataset.md) for training and validation.
//!
//! **Order.** An index of every row — (data file, row group, row) — is built once from the
//! Parquet footers. Each training epoch's order is a pure function of (seed, epoch) and that
//! index, a *block shuffle*: the row groups (one per episode) are put in a random order, taken
//! in that order into windows of at least `shuffle_buffer` rows, and the rows of each window
//! are shuffled. So every row appears once per epoch, a batch mixes rows of several episodes,
//! and only the row groups of one or two windows are in memory at a time (their encoded
//! images included; decoded images exist only for the batch being built). A row group is
//! dropped as soon as the batch holding its last row of the epoch is built. The last partial
//! batch of an epoch is dropped; epochs follow one another forever.
//!
//! **Resuming.** [`LoaderState`] (`epoch`, `cursor` = batches already taken in that epoch) is
//! all the position there is: the order is recomputed from it, and augmentation draws from an
//! [`Rng`](quovla_model::Rng) derived from (seed, epoch, position in the epoch, camera), not
//! from a running stream, so a resumed loader yields exactly the batches an uninterrupted one
//! would, and images decoded in parallel get the same draws whatever the thread schedule.
//!
//! **Images** (openpi's `preprocess_observation`, following its PyTorch port
//! `preprocessing_pytorch.py`, with per-image draws as its JAX version's `vmap`): decode
//! PNG/JPEG, `resize_with_pad` to the model's square side, to `[0, 1]`; when training,
//! cameras other than wrist cameras get a random crop of `⌊crop_scale·side⌋` per side resized
//! back bilinearly and a rotation by an angle from `±rotate_deg` about the centre (bilinear,
//! black outside); every camera gets brightness `x·f`, contrast `(x − mean)·f + mean` (mean over
//! the image) and saturation `gray + (x − gray)·f` (gray: the mean of the channels), each `f`
//! uniform in `1 ± amount`, then clamping to `[0, 1]`. Finally `x·2 − 1`, channels first. A
//! row without an image for a camera (a null cell) gets a black image (−1) and mask `false`.
//!
//! A background thread prepares up to `prefetch` batches ahead of [`TrainLoader::next_batch`].
//!
//! Where things are: `options` (what a loader is asked for, the camera names resolved),
//! `batch` (the shapes and the batch the model takes), `source` (the row index from the
//! footers and the row-group reads), `order` (each epoch's order), `cache` (the row groups
//! held, dropped after their last use), `assemble` (a batch from loaded rows, images decoded
//! in parallel), `images` (decoding and scaling one camera frame), `augment` (openpi's
//! augmentation), `training` ([`TrainLoader`]) and `validation` ([`ValidationLoader`]).

mod assemble;
mod augment;
mod batch;
mod cache;
mod images;
mod options;
mod order;
mod source;
mod training;
mod validation;

pub use batch::{Batch, DataShape};
pub use images::{preprocess_image, preprocess_rgb};
pub use options::{resolve_cameras, LoaderOptions, LoaderState};
pub use training::TrainLoader;
pub use validation::ValidationLoader;

#[cfg(test)]
mod tests;
