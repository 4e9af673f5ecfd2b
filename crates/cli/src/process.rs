//! Process-wide settings of the `quovla` binary, made once at the start of a command that
//! trains, samples or serves, before any tensor op and before other threads exist. They live
//! here, not in a library, because they change the whole process (malloc's tuning, the
//! environment, rayon's global pool): a program that links quovla's libraries makes its own
//! choices. The model bench includes this file to run as `quovla train` does.
//!
//! - [`keep_freed_memory`]: every training step allocates the same few hundred tensors and
//!   frees them again; glibc's malloc serves blocks above its mmap threshold with fresh
//!   `mmap`s and trims the heap top on free, so each step would fault in and zero pages it
//!   had just given back (bench/README.md, "Measurements behind the model's code choices").
//! - [`share_one_pool`]: candle runs its matrix products on rayon's pool and its elementwise
//!   ops on a pool of its own whose worker spins after every op; on few cores that worker
//!   takes a core from the rayon threads that come next (bench/README.md). candle also counts
//!   the cores again on every matrix product unless `RAYON_NUM_THREADS` is set.

/// Makes candle's elementwise ops run on the calling thread (`CANDLE_NUM_THREADS=1`) and fixes
/// rayon's thread count (`RAYON_NUM_THREADS`) to the count candle would pick (physical
/// cores, at most the CPUs this process may use), so rayon's pool and candle's products
/// agree on it, unless the environment sets either; then builds rayon's pool with that count
/// and an 8 MiB stack per worker. Call it once at the start of the process, before any tensor op, before
/// `quovla_model::threads::on_worker` and before other threads exist. Returns rayon's thread count.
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

/// Tells glibc's malloc to keep freed memory for reuse: the mmap threshold at its maximum
/// (32 MiB), no trimming of the heap top, and 256 MiB of top padding. Call it once, early, in
/// a process that trains or benchmarks; other platforms and allocators are left alone.
/// Returns whether the settings were applied.
// The workspace denies unsafe code; this one FFI call is the only way to tune glibc from
// inside the process (its MALLOC_* variables are read before `main`).
#[allow(unsafe_code)]
pub fn keep_freed_memory() -> bool {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        const MMAP_THRESHOLD_MAX: libc::c_int = 32 << 20;
        const TOP_PAD: libc::c_int = 256 << 20;
        // SAFETY: mallopt only changes malloc's tuning parameters; it is thread-safe in
        // glibc and takes no pointers.
        unsafe {
            libc::mallopt(libc::M_MMAP_THRESHOLD, MMAP_THRESHOLD_MAX) == 1
                && libc::mallopt(libc::M_TRIM_THRESHOLD, libc::c_int::MAX) == 1
                && libc::mallopt(libc::M_TOP_PAD, TOP_PAD) == 1
        }
    }
    #[cfg(not(all(target_os = "linux", target_env = "gnu")))]
    {
        false
    }
}
