//! QuoVLA in candle: the π0.5-style model (SigLIP vision tower, Gemma prefix over image and
//! prompt tokens, Gemma action expert with adaRMS time conditioning), the quantized quotient
//! block with its gated straight-through estimator, and the dual-branch objective of the paper
//! (DESIGN §6–7).
//!
//! Every layer is built from candle ops that have a backward pass: candle-nn's fused kernels
//! (`softmax_last_dim`, `rms_norm`, `layer_norm`, `rope`, `sdpa`) silently cut the graph, so
//! this crate does not use them.

pub mod rng;

pub use rng::Rng;
pub mod config;
pub mod error;
pub mod forward;
pub mod fused;
pub mod model;
pub mod objective;
pub mod ops;
pub mod params;
pub mod quotient;
pub mod recompute;
pub mod threads;
pub mod tokenizer;
pub mod weights;

pub use config::{ModelConfig, ObjectiveConfig, QuotientConfig, QuotientRoute, RawRoute, Ste};
pub use error::{ModelError, Result};
pub use model::{
    euler_integrate, Execution, ExpertContext, FlowNoise, Prefix, PrefixInput, QuoVla, StepMetrics,
    StepOutput, TrainInput,
};
pub use params::Params;
pub use recompute::Tape;

/// The matrix-product ops' earlier home, kept as an alias of [`fused`] while other code still
/// names it (`threads.rs`'s docs).
#[doc(hidden)]
pub use tokenizer::{PromptFormat, Tokenizer, Tokens};
