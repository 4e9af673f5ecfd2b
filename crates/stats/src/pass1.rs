//! Pass 1: count, min, max, exact sums and the bucket histogram of every dimension.

use std::fmt;

use crate::exact::ExactSums;
use crate::input::{for_each_bits, Batch};
use crate::key::{key_of, BUCKETS};
use crate::StatsError;

/// What pass 1 keeps per dimension besides the histogram; pass 2 carries it on to the
/// final [`crate::Stats`].
#[derive(Clone, Debug, PartialEq, Eq)]
pub(crate) struct Summary {
    /// Smallest and largest key seen (keys order −0.0 below +0.0, so the extremes do not
    /// depend on which signed zero came first).
    pub(crate) min_key: u32,
    pub(crate) max_key: u32,
    pub(crate) sums: ExactSums,
}

impl Default for Summary {
    fn default() -> Self {
        Summary {
            min_key: u32::MAX,
            max_key: 0,
            sums: ExactSums::default(),
        }
    }
}

impl Summary {
    pub(crate) fn merge(&mut self, other: &Summary) {
        self.min_key = self.min_key.min(other.min_key);
        self.max_key = self.max_key.max(other.max_key);
        self.sums.merge(&other.sums);
    }
}

#[derive(Clone)]
pub(crate) struct DimPass1 {
    pub(crate) summary: Summary,
    /// Counts per bucket (top 16 bits of the key).
    pub(crate) hist: Box<[u64]>,
}

impl DimPass1 {
    fn new() -> Self {
        DimPass1 {
            summary: Summary::default(),
            hist: vec![0u64; BUCKETS].into_boxed_slice(),
        }
    }

    /// The hot loop: one dimension of one block.
    fn update(&mut self, data: &[f32], offset: usize, stride: usize, len: usize) {
        let hist = &mut self.hist[..BUCKETS];
        let sums = &mut self.summary.sums;
        sums.reserve(len);
        let mut lo = self.summary.min_key;
        let mut hi = self.summary.max_key;
        for_each_bits(data, offset, stride, len, |bits| {
            let key = key_of(bits);
            hist[(key >> 16) as usize] += 1;
            lo = lo.min(key);
            hi = hi.max(key);
            sums.add_reserved(bits);
        });
        self.summary.min_key = lo;
        self.summary.max_key = hi;
    }
}

/// The first pass over the data: per dimension, the count, min, max, exact Σx and Σx², and
/// a 65,536-bucket histogram of the values' order-preserving bit patterns.
///
/// Feed every frame once with [`Pass1::update`] (row-major) or [`Pass1::update_columns`],
/// in any batches and any order; shards may run their own `Pass1` and
/// [`merge`](Pass1::merge) them, in any order, with exactly the same result. Then build a
/// [`crate::Pass2`] from it and feed the same frames again.
///
/// Memory: 512 KiB (the histogram) + 12 KiB per dimension, whatever the amount of data.
#[derive(Clone)]
pub struct Pass1 {
    pub(crate) dims: usize,
    pub(crate) count: u64,
    pub(crate) per_dim: Vec<DimPass1>,
}

impl fmt::Debug for Pass1 {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Pass1")
            .field("dims", &self.dims)
            .field("count", &self.count)
            .finish_non_exhaustive()
    }
}

impl Pass1 {
    /// An empty pass over frames of `dims` values.
    pub fn new(dims: usize) -> Result<Self, StatsError> {
        if dims == 0 {
            return Err(StatsError::ZeroDims);
        }
        Ok(Pass1 {
            dims,
            count: 0,
            per_dim: (0..dims).map(|_| DimPass1::new()).collect(),
        })
    }

    /// Values per frame.
    pub fn dims(&self) -> usize {
        self.dims
    }

    /// Frames seen so far.
    pub fn count(&self) -> u64 {
        self.count
    }

    /// Adds `rows.len() / dims` frames stored row-major (frame after frame).
    ///
    /// Refuses, and leaves the state unchanged, on a length that is not a whole number of
    /// frames or on any NaN/±Inf ([`StatsError::NonFinite`] names the first one).
    pub fn update(&mut self, rows: &[f32]) -> Result<(), StatsError> {
        self.update_batch(Batch::Rows {
            data: rows,
            dims: self.dims,
        })
    }

    /// Adds frames given as one slice per dimension (all of the same length).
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
        self.count += rows as u64;
        Ok(())
    }

    /// Adds another pass-1 state over other frames (a shard). Exact: any grouping and
    /// order of merges gives the same state.
    pub fn merge(&mut self, other: &Pass1) -> Result<(), StatsError> {
        if other.dims != self.dims {
            return Err(StatsError::DimMismatch {
                expected: self.dims,
                got: other.dims,
            });
        }
        // Every bucket count is at most the frame count, so if the total does not
        // overflow, no bucket does.
        let count = self
            .count
            .checked_add(other.count)
            .ok_or(StatsError::CountOverflow)?;
        for (mine, theirs) in self.per_dim.iter_mut().zip(&other.per_dim) {
            mine.summary.merge(&theirs.summary);
            for (a, b) in mine.hist.iter_mut().zip(theirs.hist.iter()) {
                *a += b;
            }
        }
        self.count = count;
        Ok(())
    }
}
