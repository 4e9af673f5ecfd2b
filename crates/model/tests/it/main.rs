//! quovla-model's integration tests, one test binary: `device_paths` (every op has a path
//! without the fused CPU kernels, as on CUDA), `differential` (against
//! candle-transformers), `execution` (activation checkpointing, bf16 matrix products),
//! `fused` (the fused kernels against their definitions), `gradients`, `routes` and
//! `weights` (pretrained checkpoints); `common` holds what they share.

mod common;

mod device_paths;
mod differential;
mod execution;
mod fused;
mod gradients;
mod routes;
mod weights;
