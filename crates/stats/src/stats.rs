//! The final per-dimension statistics.

use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

use crate::exact::ExactSums;
use crate::input::{Batch, BLOCK_ROWS};
use crate::json::{LeRobotFeatureStats, OpenpiNormStats};
use crate::key::{key_of, value_of};
use crate::normalize::{is_degenerate, Normalizer};
use crate::pass2::QuantilePlan;
use crate::{Pass1, Pass2, StatsError};

/// Up to this many frames, [`Stats::exact_from_slice`] sorts each column instead of
/// running the two passes: same results (the order statistics are the same values), but
/// without allocating and scanning 65,536-bucket histograms for a small episode.
const SMALL_ROWS: usize = 1 << 14;

/// Exact stats of a few frames by sorting each column's order-preserving keys.
fn small_exact(values: &[f32], dims: usize) -> Result<Stats, StatsError> {
    let (_, rows) = Batch::Rows { data: values, dims }.validated(dims)?;
    if rows == 0 {
        return Err(StatsError::Empty);
    }
    let n = rows as u64;
    let plans: Vec<QuantilePlan> = QUANTILES.iter().map(|&q| QuantilePlan::new(n, q)).collect();
    let mut stats = Stats::with_capacity(n, dims);
    let mut keys = Vec::with_capacity(rows);
    for d in 0..dims {
        let mut sums = ExactSums::default();
        keys.clear();
        for chunk in values[d..].chunks(dims * BLOCK_ROWS) {
            let len = chunk.len().div_ceil(dims);
            sums.reserve(len);
            for v in chunk.iter().step_by(dims) {
                sums.add_reserved(v.to_bits());
                keys.push(key_of(v.to_bits()));
            }
        }
        keys.sort_unstable();
        let value = |rank: u64| f64::from(value_of(keys[rank as usize]));
        let q: Vec<f64> = plans
            .iter()
            .map(|p| numpy_lerp(value(p.prev), value(p.next), p.gamma))
            .collect();
        let (min_key, max_key) = (keys[0], keys[rows - 1]);
        let all_negative_zero = max_key == key_of((-0.0f32).to_bits());
        stats.push_dim(
            f64::from(value_of(min_key)),
            f64::from(value_of(max_key)),
            sums.mean(n, all_negative_zero),
            sums.std(n),
            &q,
        );
    }
    Ok(stats)
}

/// [`Stats::exact_from_slice`] hands out work in chunks of this many frames (2 MiB at 8
/// dims, 8 MiB at 32): small enough that a core slowed by other work just takes fewer
/// chunks, large enough that claiming one costs nothing.
const CHUNK_ROWS: usize = 1 << 16;

/// Runs `step` over the chunks of `values` (whole frames) on up to `threads` scoped
/// threads, each with its own state from `init`; threads claim chunks in increasing order.
/// Because the states merge exactly, which thread took which chunk does not matter.
/// On errors, the one with the smallest row wins: chunks are claimed in order and a
/// claimed chunk is always finished, so no earlier chunk can be left unchecked.
fn par_chunks<S: Send>(
    values: &[f32],
    dims: usize,
    threads: usize,
    init: impl Fn() -> S + Sync,
    step: impl Fn(&mut S, &[f32]) -> Result<(), StatsError> + Sync,
) -> Result<Vec<S>, StatsError> {
    let chunk = CHUNK_ROWS * dims;
    let chunks = values.len().div_ceil(chunk);
    let next = AtomicUsize::new(0);
    let failed = AtomicBool::new(false);
    let work = || -> Result<S, StatsError> {
        let mut state = init();
        while !failed.load(Ordering::Relaxed) {
            let i = next.fetch_add(1, Ordering::Relaxed);
            if i >= chunks {
                break;
            }
            let part = &values[i * chunk..values.len().min((i + 1) * chunk)];
            if let Err(e) = step(&mut state, part) {
                failed.store(true, Ordering::Relaxed);
                // Name the row within the whole slice, not within the chunk.
                return Err(match e {
                    StatsError::NonFinite { dim, row, value } => StatsError::NonFinite {
                        dim,
                        row: row + (i * CHUNK_ROWS) as u64,
                        value,
                    },
                    other => other,
                });
            }
        }
        Ok(state)
    };
    let results: Vec<Result<S, StatsError>> = std::thread::scope(|s| {
        let handles: Vec<_> = (0..threads).map(|_| s.spawn(work)).collect();
        handles
            .into_iter()
            .map(|h| h.join().unwrap_or_else(|p| std::panic::resume_unwind(p)))
            .collect()
    });
    let mut states = Vec::with_capacity(threads);
    let mut first_err: Option<StatsError> = None;
    for r in results {
        match r {
            Ok(state) => states.push(state),
            Err(e) => {
                let row = |e: &StatsError| match e {
                    StatsError::NonFinite { row, .. } => *row,
                    _ => 0,
                };
                if first_err.as_ref().is_none_or(|f| row(&e) < row(f)) {
                    first_err = Some(e);
                }
            }
        }
    }
    match first_err {
        Some(e) => Err(e),
        None => Ok(states),
    }
}

/// The quantiles computed, in the order of [`Stats`]' `q01 … q99` fields (the LeRobot
/// v3.0 `DEFAULT_QUANTILES`).
pub const QUANTILES: [f64; 5] = [0.01, 0.10, 0.50, 0.90, 0.99];

/// numpy's `_lerp(a, b, t)`: `a + (b − a)·t`, except `b − (b − a)·(1 − t)` when `t ≥ 0.5`
/// (numpy's choice, for monotonicity near `b`). Same f64 operations, same bits.
pub(crate) fn numpy_lerp(a: f64, b: f64, t: f64) -> f64 {
    let diff = b - a;
    if t >= 0.5 {
        b - diff * (1.0 - t)
    } else {
        a + diff * t
    }
}

/// Per-dimension statistics of a set of frames (each vector a slice of `dims` f32).
///
/// Every field depends only on the multiset of frames — not on batches, shards, or their
/// order — so equal data gives bit-identical `Stats`. `min`/`max` are the data's values
/// (`−0.0` counts as below `+0.0`); `mean` and `std` (population, `ddof = 0`) are the exact
/// values correctly rounded to f64; `q01 … q99` are what
/// `numpy.quantile(x.astype(np.float64), q)` returns with the default `method="linear"`.
#[derive(Clone, Debug, PartialEq)]
pub struct Stats {
    /// Number of frames.
    pub count: u64,
    /// Smallest value per dimension.
    pub min: Vec<f64>,
    /// Largest value per dimension.
    pub max: Vec<f64>,
    /// Mean per dimension.
    pub mean: Vec<f64>,
    /// Population standard deviation per dimension.
    pub std: Vec<f64>,
    /// 1 % quantile per dimension.
    pub q01: Vec<f64>,
    /// 10 % quantile per dimension.
    pub q10: Vec<f64>,
    /// Median per dimension.
    pub q50: Vec<f64>,
    /// 90 % quantile per dimension.
    pub q90: Vec<f64>,
    /// 99 % quantile per dimension.
    pub q99: Vec<f64>,
}

impl Stats {
    pub(crate) fn with_capacity(count: u64, dims: usize) -> Self {
        let v = || Vec::with_capacity(dims);
        Stats {
            count,
            min: v(),
            max: v(),
            mean: v(),
            std: v(),
            q01: v(),
            q10: v(),
            q50: v(),
            q90: v(),
            q99: v(),
        }
    }

    pub(crate) fn push_dim(&mut self, min: f64, max: f64, mean: f64, std: f64, q: &[f64]) {
        self.min.push(min);
        self.max.push(max);
        self.mean.push(mean);
        self.std.push(std);
        self.q01.push(q[0]);
        self.q10.push(q[1]);
        self.q50.push(q[2]);
        self.q90.push(q[3]);
        self.q99.push(q[4]);
    }

    /// Both passes over in-memory frames: `values` is `rows × dims`, row-major.
    ///
    /// Large inputs are processed on all available cores, in chunks of 65,536 frames that
    /// idle cores claim, with one state per thread merged at the end; since merging is
    /// exact, the result is the same bits as one sequential pass.
    pub fn exact_from_slice(values: &[f32], dims: usize) -> Result<Stats, StatsError> {
        if dims == 0 {
            return Err(StatsError::ZeroDims);
        }
        let rows = values.len() / dims;
        if rows <= SMALL_ROWS {
            return small_exact(values, dims);
        }
        let threads = std::thread::available_parallelism()
            .map_or(1, |n| n.get())
            .min(rows.div_ceil(CHUNK_ROWS));
        if threads <= 1 || !values.len().is_multiple_of(dims) {
            let mut p1 = Pass1::new(dims)?;
            p1.update(values)?;
            let mut p2 = Pass2::new(&p1)?;
            p2.update(values)?;
            return p2.finish();
        }
        let p1s = par_chunks(
            values,
            dims,
            threads,
            || Pass1::new(dims),
            |p, part| match p {
                Ok(p) => p.update(part),
                Err(e) => Err(e.clone()),
            },
        )?;
        let mut total = Pass1::new(dims)?;
        for p in p1s {
            total.merge(&p?)?;
        }
        let plan = Pass2::new(&total)?;
        drop(total);
        let p2s = par_chunks(
            values,
            dims,
            threads,
            || plan.clone(),
            |p, part| p.update(part),
        )?;
        let mut all = plan;
        for p in &p2s {
            all.merge(p)?;
        }
        all.finish()
    }

    /// Values per frame.
    pub fn dims(&self) -> usize {
        self.mean.len()
    }

    /// The quantile rows in the order of [`QUANTILES`].
    pub fn quantiles(&self) -> [&[f64]; 5] {
        [&self.q01, &self.q10, &self.q50, &self.q90, &self.q99]
    }

    /// The dimensions whose `q99 − q01` is below 1e-6 (constant, or nearly): quantile
    /// normalization maps them to 0. Decided exactly as [`Normalizer`] decides it (in f64).
    pub fn degenerate_dims(&self) -> Vec<usize> {
        (0..self.dims())
            .filter(|&d| is_degenerate(self.q01[d], self.q99[d]))
            .collect()
    }

    /// The quantile normalizer for these stats.
    pub fn normalizer(&self, clip: bool) -> Normalizer {
        Normalizer {
            q01: self.q01.clone(),
            q99: self.q99.clone(),
            clip,
        }
    }

    /// The entry of one feature in LeRobot's `meta/stats.json`.
    pub fn to_lerobot(&self) -> LeRobotFeatureStats {
        LeRobotFeatureStats {
            min: self.min.clone(),
            max: self.max.clone(),
            mean: self.mean.clone(),
            std: self.std.clone(),
            count: vec![self.count],
            q01: Some(self.q01.clone()),
            q10: Some(self.q10.clone()),
            q50: Some(self.q50.clone()),
            q90: Some(self.q90.clone()),
            q99: Some(self.q99.clone()),
        }
    }

    /// The entry of one feature in openpi's `norm_stats.json`.
    pub fn to_openpi(&self) -> OpenpiNormStats {
        OpenpiNormStats {
            mean: self.mean.clone(),
            std: self.std.clone(),
            q01: Some(self.q01.clone()),
            q99: Some(self.q99.clone()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn plan_matches_numpy_indexing() {
        // n = 1: numpy clamps to index −1 with gamma = 0 − (−1) = 1.
        assert_eq!(
            QuantilePlan::new(1, 0.5),
            QuantilePlan {
                prev: 0,
                next: 0,
                gamma: 1.0
            }
        );
        // n = 101, q = 0.01: h = 1.0 exactly.
        let p = QuantilePlan::new(101, 0.01);
        assert_eq!((p.prev, p.next, p.gamma), (1, 2, 0.0));
        // n = 2, q = 0.99: h = 0.99.
        let p = QuantilePlan::new(2, 0.99);
        assert_eq!((p.prev, p.next, p.gamma), (0, 1, 0.99));
    }

    #[test]
    fn small_sets() {
        let s = Stats::exact_from_slice(&[3.0, 1.0, 2.0, 4.0], 1).expect("stats");
        assert_eq!(s.count, 4);
        assert_eq!((s.min[0], s.max[0]), (1.0, 4.0));
        assert_eq!(s.mean[0], 2.5);
        assert_eq!(s.q50[0], 2.5);
        // h = 3 · 0.1 = 0.30000000000000004 → 1 + 1·0.3…
        assert_eq!(s.q10[0], 1.0 + 1.0 * (3.0 * 0.1));
        let one = Stats::exact_from_slice(&[7.5, -2.0], 2).expect("stats");
        assert_eq!(one.q01, vec![7.5, -2.0]);
        assert_eq!(one.q99, vec![7.5, -2.0]);
        assert_eq!(one.std, vec![0.0, 0.0]);
        assert_eq!(one.degenerate_dims(), vec![0, 1]);
    }

    #[test]
    fn empty_and_bad_input_are_refused() {
        assert!(matches!(
            Stats::exact_from_slice(&[], 3),
            Err(StatsError::Empty)
        ));
        assert!(matches!(
            Stats::exact_from_slice(&[1.0], 0),
            Err(StatsError::ZeroDims)
        ));
        assert!(matches!(
            Stats::exact_from_slice(&[1.0, 2.0, 3.0], 2),
            Err(StatsError::RaggedBatch { len: 3, dims: 2 })
        ));
        let err = Stats::exact_from_slice(&[1.0, 2.0, 3.0, f32::NAN], 2).expect_err("NaN");
        assert!(
            matches!(err, StatsError::NonFinite { dim: 1, row: 1, .. }),
            "{err}"
        );
        assert!(err.to_string().contains("dimension 1"), "{err}");
    }
}
