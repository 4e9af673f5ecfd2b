//! One pool of worker threads for a process that trains or samples on the CPU.
//!
//! candle runs its matrix products on rayon's pool and its elementwise ops on a second pool
//! of its own (the "barrier pool"), whose worker spins for a while after every op before
//! it sleeps; quovla's fused kernels ([`crate::fused`], [`crate::fused_gemm`]) run on rayon.
//! On 2 cores the spinning worker takes a core from the rayon threads that come next, and
//! a product split in halves waits for its slower half: on the `tiny` preset a step was
//! 15 % faster with candle's pool reduced to the calling thread (390–415 → 340 ms, three
//! alternating rounds). candle also counts the cores again on every matrix product
//! (reading `/proc/cpuinfo`) unless `RAYON_NUM_THREADS` is set.

/// Makes candle's elementwise ops run on the calling thread (`CANDLE_NUM_THREADS=1`) and fixes
/// rayon's thread count (`RAYON_NUM_THREADS`) to the count candle would pick (physical
/// cores, at most the CPUs this process may use), so rayon's pool and candle's products
/// agree on it, unless the environment sets either; then builds rayon's pool with that count
/// and an 8 MiB stack per worker. Call it once at the start of the process, before any tensor op, before
/// [`on_worker`] and before other threads exist. Returns rayon's thread count.
pub fn share_one_pool() -> usize {
    // candle counts the physical cores in /proc/cpuinfo, which ignores CPU affinity and a
    // container's quota; the standard library's count respects both.
    let available = std::thread::available_parallelism().map_or(1, |n| n.get());
    let threads = candle_core::utils::get_num_threads().min(available).max(1);
    // Only the main thread runs at this point (the caller's contract), so changing the
    // environment cannot race with a reader.
    if std::env::var_os("CANDLE_NUM_THREADS").is_none() {
        std::env::set_var("CANDLE_NUM_THREADS", "1");
    }
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        std::env::set_var("RAYON_NUM_THREADS", threads.to_string());
    }
    // The whole training run goes onto one of these threads (`on_worker`), and candle's
    // backward walks the graph recursively: give them the main thread's stack, not rayon's
    // default 2 MiB. Fails only if the pool already exists, which then keeps its settings.
    // The count candle's products will ask rayon for: the one set above, or the environment's.
    let threads = candle_core::utils::get_num_threads();
    let _ = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .stack_size(WORKER_STACK)
        .build_global();
    rayon::current_num_threads()
}

/// Stack size of rayon's workers: a Linux main thread's default.
const WORKER_STACK: usize = 8 << 20;

/// Runs `f` on one of rayon's worker threads, the calling thread waiting for its result.
///
/// Every matrix product and fused kernel splits its work with rayon. Called from a thread
/// outside the pool, each of those calls (hundreds a step) hands its work to the pool, wakes
/// the workers and puts the caller to sleep until they finish: three threads taking turns on
/// two cores. On a worker, the caller does its share itself and the other worker steals the
/// rest. `tiny` step, four alternating rounds of 12: 323–380 → 308–352 ms.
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
