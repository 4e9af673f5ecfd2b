//! Exact per-dimension statistics of robot state and action vectors, and the quantile
//! normalization VLA training uses (DESIGN §5).
//!
//! quovla writes LeRobot `meta/stats.json` and openpi `norm_stats.json` for every dataset
//! it converts, possibly as shards converted apart and merged. This crate computes what
//! those files hold — per dimension `count, min, max, mean, std, q01, q10, q50, q90, q99`
//! — exactly, in two streaming passes with bounded memory, such that any split of the data
//! into batches and shards, merged in any order, gives bit-identical results.
//!
//! ```
//! # fn main() -> Result<(), quovla_stats::StatsError> {
//! use quovla_stats::{Pass1, Pass2};
//! let episodes: Vec<Vec<f32>> = vec![vec![0.0, 1.0, 0.5, 2.0], vec![1.0, 3.0]]; // 2 dims
//! let mut p1 = Pass1::new(2)?;
//! for ep in &episodes {
//!     p1.update(ep)?; // row-major frames
//! }
//! let mut p2 = Pass2::new(&p1)?;
//! for ep in &episodes {
//!     p2.update(ep)?; // the same frames again, any order
//! }
//! let stats = p2.finish()?;
//! assert_eq!(stats.q50, vec![0.5, 2.0]);
//! let mut out = [0.0f32; 32]; // normalized and zero-padded to max_dim
//! stats.normalizer(false).normalize_into(&[0.5, 2.0], &mut out)?;
//! # Ok(())
//! # }
//! ```
//!
//! # How
//!
//! Pass 1 ([`Pass1`]) keeps per dimension the min, the max, Σx and Σx² as exact integers
//! (one counter per f32 exponent: every f32 is an integer times a power of two), and a
//! histogram of 65,536 buckets over the top 16 bits of the value's order-preserving bit
//! pattern. All of it merges by addition. [`Pass2`] locates, from the histogram, the buckets
//! that hold the order statistics numpy's linear interpolation needs (ranks `⌊h⌋` and
//! `⌊h⌋ + 1` with `h = (n − 1)·q`), then collects only the values in those buckets and
//! selects the exact order statistics.
//!
//! # Guarantees
//!
//! - **Quantiles** are bit-identical to `numpy.quantile(x.astype(np.float64), q)` (default
//!   `method="linear"`, numpy 2.x): the order statistics are exact, and the interpolation
//!   repeats numpy's f64 operations (`_lerp`, including its `t ≥ 0.5` branch and its index
//!   clamping at the top). One exception: where the data holds both −0.0 and +0.0, numpy's
//!   partition may order them either way, so a quantile that comes out as a zero may differ
//!   from numpy in the sign of that zero (they still compare equal). The virtual index
//!   `(n − 1)·q` is computed in f64 as numpy does, so beyond 2^53 frames both round it
//!   alike.
//! - **Mean and std** (population, numpy's `ddof=0`) are the exact values of the data
//!   correctly rounded to f64 (round half to even): `std = sqrt(n·Σx² − (Σx)²) / n` with the
//!   radicand an exact integer and one rounding of the square root. They agree with
//!   numpy's `mean`/`std` in float64 up to numpy's own rounding error (its pairwise sums
//!   are not correctly rounded; in the tests the two are at most 1 ulp apart, and the
//!   test allows 1e-12 of the data's scale). The mean of all −0.0 is −0.0, as in IEEE.
//! - **min / max** are the data's values, with −0.0 below +0.0.
//! - **Merge invariance:** every result is a function of the multiset of frames only.
//!   Batches, shards, update order and merge order do not change a single bit.
//! - **NaN / ±Inf** are refused by both passes ([`StatsError::NonFinite`] names the
//!   dimension and the row within the batch); a refused batch leaves the state unchanged.
//! - **Memory** does not grow with the data: pass 1 uses 524 KiB per dimension; pass 2 at
//!   most 64 KiB + 10 × 512 KiB per dimension — the 512 KiB per target bucket is reached
//!   only when more than 2^18 values fall into one bucket (data concentrated within 2^16
//!   ulps), where it switches from a value list to a per-value count table, still exact.
//! - Pass 2 checks it saw the same data as pass 1 (frame count, and the count of every
//!   bucket it looks at) and fails otherwise.
//! - **Files:** [`Stats::to_lerobot`] / [`Stats::to_openpi`] give serde types whose f64s
//!   serde_json writes in shortest round-trip form; this crate turns on serde_json's
//!   `float_roundtrip` so reading a file back yields the same bits.
//!
//! Speed: `cargo bench -p quovla-stats` measures both passes against `np.quantile` + mean +
//! std in one run (bench/README.md, "Stats").
//!
//! # Shards and cores
//!
//! Shards in one process merge with [`Pass1::merge`] / [`Pass2::merge`]; shards in other
//! processes send [`Pass1::encode`] / [`Pass2::encode`] bytes (a compact, canonical binary
//! form, decoded with full validation). The flow: every shard runs pass 1; the merger
//! merges them; every shard builds its [`Pass2`] from the merged pass 1 and runs it; the
//! merger merges those and calls [`Pass2::finish`]. Within a process, a caller gets
//! parallelism the same way (one state per thread, merged); [`Stats::exact_from_slice`]
//! does that itself with scoped threads over all cores.
//!
//! # Normalization
//!
//! [`Normalizer`] applies `x̂ = (x − q01) / (q99 − q01 + 1e-6) · 2 − 1` in f32 (openpi's
//! arithmetic on float32 arrays), optionally clipped to `[-1, 1]`, zero-pads to `max_dim`
//! (default [`DEFAULT_MAX_DIM`] = 32), and inverts with
//! `x = (x̂ + 1) / 2 · (q99 − q01 + 1e-6) + q01`. A dimension with `q99 − q01 < 1e-6`
//! ([`Stats::degenerate_dims`]) normalizes to 0 and denormalizes to `q01`.

mod codec;
mod error;
mod exact;
mod input;
mod json;
mod key;
mod normalize;
mod pass1;
mod pass2;
mod stats;

pub use error::StatsError;
pub use json::{LeRobotFeatureStats, LeRobotStatsFile, OpenpiNormStats, OpenpiNormStatsFile};
pub use normalize::{
    denormalize_one, is_degenerate, normalize_one, Normalizer, DEFAULT_MAX_DIM, EPSILON,
};
pub use pass1::Pass1;
pub use pass2::Pass2;
pub use stats::{Stats, QUANTILES};
