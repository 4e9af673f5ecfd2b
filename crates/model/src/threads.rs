//! Running a whole training or sampling run on one of rayon's workers ([`on_worker`]).
//!
//! candle runs its matrix products on rayon's pool and quovla's fused kernels
//! ([`crate::fused`]) split their work with rayon too. The process-wide part (one pool, its
//! size, candle's own pool reduced to the calling thread) is the binary's
//! (`crates/cli/src/process.rs`), not a library's.

/// Runs `f` on one of rayon's worker threads, the calling thread waiting for its result.
///
/// Every matrix product and fused kernel splits its work with rayon. Called from a thread
/// outside the pool, each of those calls (hundreds a step) hands its work to the pool, wakes
/// the workers and puts the caller to sleep until they finish: three threads taking turns on
/// two cores. On a worker, the caller does its share itself and the other worker steals the
/// rest. (bench/README.md).
///
/// With a single worker `f` runs on the calling thread instead: `f` may wait on a thread
/// that itself uses the pool (the trainer's loader decodes images with rayon), and that
/// thread's work needs a worker other than the one waiting.
pub fn on_worker<R: Send>(f: impl FnOnce() -> R + Send) -> R {
    if rayon::current_num_threads() < 2 {
        return f();
    }
    // From outside the pool `rayon::scope` runs its body on a worker and blocks until it
    // returns; the body may borrow from the caller.
    rayon::scope(|_| f())
}
