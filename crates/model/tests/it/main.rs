//! quovla-model's integration tests, one test binary: `device_paths` (every op has a path
//! without the fused CPU kernels, as on CUDA), `differential` (against
//! candle-transformers), `fused` (the fused kernels against their definitions), `gradients`, `recompute` (activation checkpointing),
//! `routes` and `weights` (pretrained checkpoints); `common` holds what they share.

mod common;

mod device_paths;
mod differential;
mod fused;
mod gradients;
mod recompute;
mod routes;
mod weights;
