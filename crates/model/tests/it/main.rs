//! quovla-model's integration tests, one test binary: `differential` (against
//! candle-transformers), `fused` (the fused kernels against their definitions), `gradients`,
//! `routes` and `weights` (pretrained checkpoints); `common` holds what they share.

mod common;

mod differential;
mod fused;
mod gradients;
mod routes;
mod weights;
