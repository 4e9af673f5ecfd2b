//! CPU kernels with a hand-written backward for the ops whose composed form dominates a
//! training step, each one graph node: elementwise and per-row kernels (GELU-tanh, softmax
//! over the last axis, RMS and LayerNorm normalization with or without their gain and bias,
//! the rotary embedding, a bias or gain per column, the head split, the gated straight-through
//! estimator) and the ops built on matrix products (the linear layer, Gemma's gated GELU and
//! grouped-query attention).
//!
//! Composed from candle's elementwise ops, each of the row kernels builds five to twelve graph
//! nodes, and candle's generic backward then allocates and sweeps memory once per node (GELU's
//! backward alone evaluates `powf` and `tanh` again). Here each is one pass forward and one
//! pass backward over contiguous f32 rows.
//!
//! Composed from candle ops, a linear layer over `[B, L, in]` is five nodes (reshape,
//! transpose of W, matmul, bias, reshape back) and attention a dozen (head reshapes, QKᵀ,
//! scale, mask, softmax, ·V, transposes). candle's backward allocates a zeroed gradient
//! for every node and adds each contribution into it, single-threaded, so the cost grows
//! with the node count (bench/README.md). Here each op is one node; its intermediates (the
//! attention probabilities) live inside the op, and the products run on the `gemm` crate
//! candle itself uses, in parallel over independent (batch, head) problems on rayon's pool,
//! the same pool candle's matrix products use.
//!
//! The composed forms in [`crate::ops`] stay the definition: they serve every other device
//! and dtype, and the tests hold the two paths to the same values and gradients.

mod attention;
mod exp;
mod gated_gelu;
mod gelu;
mod heads;
mod linear;
mod matmul;
mod norm;
mod per_column;
mod rope;
mod rows;
mod softmax;
mod straight_through;

use std::cell::Cell;

use candle_core::{DType, Tensor};

pub use attention::attention;
pub use exp::exp_f32;
pub use gated_gelu::gated_gelu;
pub use gelu::gelu_tanh;
pub use heads::split_heads;
pub use linear::linear;
pub use norm::{layer_normalize, normalize_scaled, rms_normalize};
pub use per_column::{add_bias, scale_columns};
pub use rope::apply_rope;
pub use softmax::softmax_last;
pub use straight_through::straight_through;

/// Whether `x` takes the fused path: f32 on the CPU, outside [`composed_only`].
pub fn applies(x: &Tensor) -> bool {
    x.device().is_cpu() && x.dtype() == DType::F32 && !COMPOSED_ONLY.with(Cell::get)
}

thread_local! {
    /// Set inside [`composed_only`] on this thread.
    static COMPOSED_ONLY: Cell<bool> = const { Cell::new(false) };
}

/// Runs `f` as if on a device without fused kernels (CUDA, where candle's custom ops have
/// only their CPU half): every dispatcher in [`crate::ops`] takes its composed form, and a
/// fused kernel that runs anyway, because some call site reached it without asking
/// [`applies`], fails with an error naming it instead of computing.
///
/// This is how a machine without a GPU proves the CUDA build trains at all (the model's
/// `device_paths` test runs a whole training step in here); it also leaves the fused kernels
/// out when one is suspected. Per thread: the dispatch happens on the thread that builds the
/// graph, so work that `f` hands to other threads is not covered.
pub fn composed_only<R>(f: impl FnOnce() -> R) -> R {
    /// Restores the previous state, also when `f` panics.
    struct Restore(bool);
    impl Drop for Restore {
        fn drop(&mut self) {
            COMPOSED_ONLY.with(|c| c.set(self.0));
        }
    }
    let _restore = Restore(COMPOSED_ONLY.with(|c| c.replace(true)));
    f()
}

/// Inside [`composed_only`]: the error of a fused kernel that ran anyway. Every kernel reads
/// its f32 inputs through `rows::slice`, which asks this first.
fn refuse_inside_composed_only(op: &str) -> candle_core::Result<()> {
    if COMPOSED_ONLY.with(Cell::get) {
        candle_core::bail!(
            "{op}: a fused CPU kernel ran inside fused::composed_only — its call site does not \
             check fused::applies, so this op has no composed form for CUDA"
        );
    }
    Ok(())
}

/// The error of an op whose saved activations sit behind a poisoned lock.
fn poisoned(op: &str) -> candle_core::Error {
    candle_core::Error::Msg(format!(
        "{op}: a thread panicked while holding its saved activations"
    ))
}
