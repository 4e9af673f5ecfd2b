//! Pass 2: collect the few values that decide the wanted order statistics.

use std::fmt;

use crate::input::{for_each_bits, Batch};
use crate::key::{key_of, value_of, BUCKETS};
use crate::pass1::{Pass1, Summary};
use crate::stats::{numpy_lerp, Stats, QUANTILES};
use crate::StatsError;

/// A target bucket keeps its values' low 16 bits in a list up to this many (512 KiB);
/// beyond it, a count per low-16-bit pattern (65,536 × 8 B = 512 KiB) instead. Either way a
/// target never holds more than 512 KiB, however concentrated the data, and both forms
/// give the exact order statistic: the bucket's 16 high bits plus the 16 low bits are the
/// whole value.
pub(crate) const VALUES_MAX: usize = 1 << 18;

/// Which two order statistics one quantile interpolates, as numpy's "linear" method
/// computes them (`numpy/lib/_function_base_impl.py`, `_quantile`, `_get_indexes`,
/// `_get_gamma`), so the same f64 operations give the same bits.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct QuantilePlan {
    pub(crate) prev: u64,
    pub(crate) next: u64,
    pub(crate) gamma: f64,
}

impl QuantilePlan {
    pub(crate) fn new(n: u64, q: f64) -> Self {
        debug_assert!(n > 0);
        let last = (n - 1) as f64;
        // numpy: virtual index h = (n − 1) · q, in f64.
        let h = last * q;
        if h >= last {
            // numpy clamps both neighbours to index −1 (the last element) and then takes
            // gamma = h − (−1); the two values are equal, so only the rounding of
            // `b − 0·(1 − gamma)` matters, and it must be numpy's.
            QuantilePlan {
                prev: n - 1,
                next: n - 1,
                gamma: h + 1.0,
            }
        } else {
            let floor = h.floor();
            QuantilePlan {
                prev: floor as u64,
                next: floor as u64 + 1,
                gamma: h - floor,
            }
        }
    }
}

#[derive(Clone, Debug, PartialEq, Eq)]
pub(crate) enum Collect {
    /// Low 16 bits of each value seen in the bucket.
    Values(Vec<u16>),
    /// Count per low-16-bit pattern.
    Counts(Box<[u64]>),
}

impl Collect {
    fn for_expected(expected: u64) -> Self {
        if expected as usize > VALUES_MAX {
            Collect::Counts(vec![0; BUCKETS].into_boxed_slice())
        } else {
            Collect::Values(Vec::new())
        }
    }

    #[inline]
    fn push(&mut self, low: u16) {
        match self {
            Collect::Values(v) => {
                if v.len() == VALUES_MAX {
                    // More than pass 1 counted (pass 2 saw other data): switch to counts
                    // to stay bounded; `finish` reports the mismatch.
                    self.switch_to_counts();
                    self.push(low);
                } else {
                    v.push(low);
                }
            }
            Collect::Counts(c) => {
                let n = &mut c[usize::from(low)];
                *n = n.saturating_add(1);
            }
        }
    }

    fn switch_to_counts(&mut self) {
        if let Collect::Values(v) = self {
            let mut c = vec![0u64; BUCKETS].into_boxed_slice();
            for &low in v.iter() {
                c[usize::from(low)] += 1;
            }
            *self = Collect::Counts(c);
        }
    }

    fn len(&self) -> u64 {
        match self {
            Collect::Values(v) => v.len() as u64,
            Collect::Counts(c) => c.iter().fold(0u64, |a, &b| a.saturating_add(b)),
        }
    }

    fn merge(&mut self, other: &Collect) {
        match (&mut *self, other) {
            (Collect::Values(a), Collect::Values(b)) if a.len() + b.len() <= VALUES_MAX => {
                a.extend_from_slice(b);
            }
            _ => {
                self.switch_to_counts();
                if let Collect::Counts(c) = self {
                    match other {
                        Collect::Values(b) => {
                            for &low in b {
                                let n = &mut c[usize::from(low)];
                                *n = n.saturating_add(1);
                            }
                        }
                        Collect::Counts(b) => {
                            for (x, y) in c.iter_mut().zip(b.iter()) {
                                *x = x.saturating_add(*y);
                            }
                        }
                    }
                }
            }
        }
    }

    /// The low 16 bits of the values at the given ranks within the bucket (each below the
    /// bucket's count).
    fn select(&mut self, ranks: &[u64]) -> Vec<u16> {
        match self {
            Collect::Values(v) => {
                v.sort_unstable();
                ranks.iter().map(|&r| v[r as usize]).collect()
            }
            Collect::Counts(c) => ranks
                .iter()
                .map(|&r| {
                    let mut seen = 0u64;
                    for (low, &n) in c.iter().enumerate() {
                        seen += n;
                        if seen > r {
                            return low as u16;
                        }
                    }
                    u16::MAX
                })
                .collect(),
        }
    }
}

#[derive(Clone, Debug, PartialEq, Eq)]
pub(crate) struct Target {
    pub(crate) bucket: u16,
    /// Values pass 1 counted in the bucket, and how many lie in lower buckets.
    pub(crate) expected: u64,
    pub(crate) below: u64,
    pub(crate) collect: Collect,
}

#[derive(Clone)]
pub(crate) struct DimPass2 {
    pub(crate) summary: Summary,
    /// `slot[bucket]` = 1 + index into `targets`, or 0 for buckets nobody needs.
    pub(crate) slot: Box<[u8]>,
    pub(crate) targets: Vec<Target>,
}

impl DimPass2 {
    fn update(&mut self, data: &[f32], offset: usize, stride: usize, len: usize) {
        let slot = &self.slot[..BUCKETS];
        let targets = &mut self.targets;
        for_each_bits(data, offset, stride, len, |bits| {
            let key = key_of(bits);
            let s = slot[(key >> 16) as usize];
            if s != 0 {
                targets[usize::from(s) - 1].collect.push(key as u16);
            }
        });
    }

    /// The key of the value of the given rank (0-based, in the whole data).
    fn key_at(rank: u64, selected: &[(u64, u32)]) -> Option<u32> {
        selected.iter().find(|(r, _)| *r == rank).map(|&(_, k)| k)
    }
}

/// The second pass: constructed from the finished [`Pass1`], fed the same frames again
/// (any batches, any order, any sharding — shards [`merge`](Pass2::merge) exactly), it
/// keeps only the values in the at most ten buckets that hold the order statistics the
/// quantiles need, and [`finish`](Pass2::finish)es into [`Stats`].
///
/// Memory: 64 KiB per dimension for the bucket lookup, plus per target bucket its values'
/// low 16 bits (2 B each) up to 2^18 of them, or a 512 KiB count table beyond: at most
/// 10 × 512 KiB per dimension for pathologically concentrated data, typically a few KiB.
#[derive(Clone)]
pub struct Pass2 {
    pub(crate) dims: usize,
    pub(crate) expected_count: u64,
    pub(crate) seen: u64,
    pub(crate) plans: Vec<QuantilePlan>,
    pub(crate) per_dim: Vec<DimPass2>,
}

impl fmt::Debug for Pass2 {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Pass2")
            .field("dims", &self.dims)
            .field("expected_count", &self.expected_count)
            .field("seen", &self.seen)
            .finish_non_exhaustive()
    }
}

impl Pass2 {
    /// Plans pass 2 from the complete pass-1 state (every shard merged in).
    pub fn new(pass1: &Pass1) -> Result<Self, StatsError> {
        let n = pass1.count;
        if n == 0 {
            return Err(StatsError::Empty);
        }
        let plans: Vec<QuantilePlan> = QUANTILES.iter().map(|&q| QuantilePlan::new(n, q)).collect();
        let mut ranks: Vec<u64> = plans.iter().flat_map(|p| [p.prev, p.next]).collect();
        ranks.sort_unstable();
        ranks.dedup();
        let per_dim = pass1
            .per_dim
            .iter()
            .map(|d| {
                let mut slot = vec![0u8; BUCKETS].into_boxed_slice();
                let mut targets: Vec<Target> = Vec::new();
                let mut below = 0u64;
                let mut next_rank = ranks.iter().peekable();
                for (bucket, &c) in d.hist.iter().enumerate() {
                    let mut wanted = false;
                    while let Some(&&r) = next_rank.peek() {
                        if r < below + c {
                            wanted = true;
                            next_rank.next();
                        } else {
                            break;
                        }
                    }
                    if wanted {
                        targets.push(Target {
                            bucket: bucket as u16,
                            expected: c,
                            below,
                            collect: Collect::for_expected(c),
                        });
                        // At most 10 distinct ranks, so at most 10 targets: fits a u8.
                        slot[bucket] = targets.len() as u8;
                    }
                    below += c;
                }
                DimPass2 {
                    summary: d.summary.clone(),
                    slot,
                    targets,
                }
            })
            .collect();
        Ok(Pass2 {
            dims: pass1.dims,
            expected_count: n,
            seen: 0,
            plans,
            per_dim,
        })
    }

    /// Values per frame.
    pub fn dims(&self) -> usize {
        self.dims
    }

    /// Frames seen by this pass so far.
    pub fn count(&self) -> u64 {
        self.seen
    }

    /// Adds frames stored row-major, as [`Pass1::update`].
    pub fn update(&mut self, rows: &[f32]) -> Result<(), StatsError> {
        self.update_batch(Batch::Rows {
            data: rows,
            dims: self.dims,
        })
    }

    /// Adds frames given as one slice per dimension, as [`Pass1::update_columns`].
    pub fn update_columns(&mut self, columns: &[&[f32]]) -> Result<(), StatsError> {
        self.update_batch(Batch::Columns(columns))
    }

    fn update_batch(&mut self, batch: Batch<'_>) -> Result<(), StatsError> {
        let (batch, rows) = batch.validated(self.dims)?;
        batch.feed(
            rows,
            &mut self.per_dim,
            |state, data, offset, stride, len| state.update(data, offset, stride, len),
        );
        self.seen += rows as u64;
        Ok(())
    }

    /// Adds another pass-2 state over other frames; both must come from the same pass 1.
    pub fn merge(&mut self, other: &Pass2) -> Result<(), StatsError> {
        let compatible = self.dims == other.dims
            && self.expected_count == other.expected_count
            && self.per_dim.iter().zip(&other.per_dim).all(|(a, b)| {
                a.summary == b.summary
                    && a.targets.len() == b.targets.len()
                    && a.targets
                        .iter()
                        .zip(&b.targets)
                        .all(|(x, y)| x.bucket == y.bucket && x.expected == y.expected)
            });
        if !compatible {
            return Err(StatsError::IncompatiblePass2);
        }
        for (mine, theirs) in self.per_dim.iter_mut().zip(&other.per_dim) {
            for (a, b) in mine.targets.iter_mut().zip(&theirs.targets) {
                a.collect.merge(&b.collect);
            }
        }
        self.seen = self
            .seen
            .checked_add(other.seen)
            .ok_or(StatsError::CountOverflow)?;
        Ok(())
    }

    /// The final statistics. Fails if pass 2 did not see exactly the frames of pass 1
    /// (a different number of frames, or different values in a target bucket).
    pub fn finish(mut self) -> Result<Stats, StatsError> {
        if self.seen != self.expected_count {
            return Err(StatsError::Pass2CountMismatch {
                pass1: self.expected_count,
                pass2: self.seen,
            });
        }
        let n = self.expected_count;
        let mut ranks: Vec<u64> = self.plans.iter().flat_map(|p| [p.prev, p.next]).collect();
        ranks.sort_unstable();
        ranks.dedup();
        let mut stats = Stats::with_capacity(n, self.dims);
        for (dim, d) in self.per_dim.iter_mut().enumerate() {
            // (rank, key) of every wanted order statistic of this dimension.
            let mut selected: Vec<(u64, u32)> = Vec::with_capacity(ranks.len());
            for t in &mut d.targets {
                let got = t.collect.len();
                if got != t.expected {
                    return Err(StatsError::Pass2Mismatch {
                        dim,
                        bucket: t.bucket,
                        pass1: t.expected,
                        pass2: got,
                    });
                }
                let local: Vec<u64> = ranks
                    .iter()
                    .filter(|&&r| r >= t.below && r < t.below + t.expected)
                    .copied()
                    .collect();
                let lows = t
                    .collect
                    .select(&local.iter().map(|r| r - t.below).collect::<Vec<_>>());
                for (r, low) in local.into_iter().zip(lows) {
                    selected.push((r, (u32::from(t.bucket) << 16) | u32::from(low)));
                }
            }
            let value = |rank: u64| {
                DimPass2::key_at(rank, &selected)
                    .map(|k| f64::from(value_of(k)))
                    .ok_or(StatsError::IncompatiblePass2)
            };
            let mut q = Vec::with_capacity(self.plans.len());
            for p in &self.plans {
                q.push(numpy_lerp(value(p.prev)?, value(p.next)?, p.gamma));
            }
            let s = &d.summary;
            let all_negative_zero = s.max_key == key_of((-0.0f32).to_bits());
            stats.push_dim(
                f64::from(value_of(s.min_key)),
                f64::from(value_of(s.max_key)),
                s.sums.mean(n, all_negative_zero),
                s.sums.std(n),
                &q,
            );
        }
        Ok(stats)
    }
}
