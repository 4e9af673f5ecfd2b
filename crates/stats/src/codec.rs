//! A compact binary form of [`Pass1`] and [`Pass2`] states, so shards converted in other
//! processes (Slurm arrays, Kubernetes jobs: DESIGN §7) can send their state to the one
//! that merges.
//!
//! Layout (little-endian): magic `QVSTATS1`, kind (`1` pass 1, `2` pass 2), `dims: u32`,
//! then per kind the counts and, per dimension, the summary (min/max keys, the non-zero
//! exact-sum counters) and only the non-zero histogram buckets or the collected target
//! values. The encoding of a state is a function of the state alone, so equal states
//! encode to equal bytes. Decoding checks every length, order and bound and never panics.

use crate::exact::ExactSums;
use crate::key::{non_finite, value_of, BUCKETS};
use crate::pass1::{DimPass1, Pass1, Summary};
use crate::pass2::{Collect, DimPass2, Pass2, QuantilePlan, Target, VALUES_MAX};
use crate::stats::QUANTILES;
use crate::StatsError;

const MAGIC: &[u8; 8] = b"QVSTATS1";
const KIND_PASS1: u8 = 1;
const KIND_PASS2: u8 = 2;
/// More than any real frame width; bounds what a corrupt header can make us allocate.
const MAX_DIMS: usize = 1 << 16;

struct Writer(Vec<u8>);

impl Writer {
    fn u8(&mut self, v: u8) {
        self.0.push(v);
    }
    fn u16(&mut self, v: u16) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    fn u32(&mut self, v: u32) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    fn u64(&mut self, v: u64) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    fn u128(&mut self, v: u128) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    fn len32(&mut self, n: usize) {
        // Lengths here are at most 65,536 (buckets) or 2^18 (values).
        self.u32(n as u32);
    }
}

struct Reader<'a> {
    data: &'a [u8],
    at: usize,
}

impl<'a> Reader<'a> {
    fn fail<T>(&self, reason: &'static str) -> Result<T, StatsError> {
        Err(StatsError::Decode {
            offset: self.at,
            reason,
        })
    }
    fn take(&mut self, n: usize) -> Result<&'a [u8], StatsError> {
        if self.data.len() - self.at < n {
            return self.fail("truncated");
        }
        let s = &self.data[self.at..self.at + n];
        self.at += n;
        Ok(s)
    }
    fn array<const N: usize>(&mut self) -> Result<[u8; N], StatsError> {
        let mut out = [0u8; N];
        out.copy_from_slice(self.take(N)?);
        Ok(out)
    }
    fn u8(&mut self) -> Result<u8, StatsError> {
        Ok(self.array::<1>()?[0])
    }
    fn u16(&mut self) -> Result<u16, StatsError> {
        Ok(u16::from_le_bytes(self.array()?))
    }
    fn u32(&mut self) -> Result<u32, StatsError> {
        Ok(u32::from_le_bytes(self.array()?))
    }
    fn u64(&mut self) -> Result<u64, StatsError> {
        Ok(u64::from_le_bytes(self.array()?))
    }
    fn u128(&mut self) -> Result<u128, StatsError> {
        Ok(u128::from_le_bytes(self.array()?))
    }
    /// A count of entries that each take at least `entry_size` more bytes.
    fn count(&mut self, max: usize, entry_size: usize) -> Result<usize, StatsError> {
        let n = self.u32()? as usize;
        if n > max {
            return self.fail("count too large");
        }
        if (self.data.len() - self.at) / entry_size < n {
            return self.fail("truncated");
        }
        Ok(n)
    }
}

fn header(w: &mut Writer, kind: u8, dims: usize) {
    w.0.extend_from_slice(MAGIC);
    w.u8(kind);
    w.len32(dims);
}

fn read_header(r: &mut Reader<'_>, kind: u8) -> Result<usize, StatsError> {
    if r.take(MAGIC.len())? != MAGIC {
        return r.fail("not an encoded quovla-stats state");
    }
    if r.u8()? != kind {
        return r.fail("wrong state kind (pass 1 vs pass 2)");
    }
    let dims = r.u32()? as usize;
    if dims == 0 || dims > MAX_DIMS {
        return r.fail("dimension count out of range");
    }
    Ok(dims)
}

fn write_summary(w: &mut Writer, s: &Summary) {
    w.u32(s.min_key);
    w.u32(s.max_key);
    let mut sums = s.sums.clone();
    let (sum, sq) = sums.folded();
    let nz: Vec<usize> = (0..256).filter(|&e| sum[e] != 0 || sq[e] != 0).collect();
    w.u16(nz.len() as u16);
    for e in nz {
        w.u8(e as u8);
        w.u128(sum[e] as u128);
        w.u128(sq[e]);
    }
}

fn read_summary(r: &mut Reader<'_>, count: u64) -> Result<Summary, StatsError> {
    let min_key = r.u32()?;
    let max_key = r.u32()?;
    if count > 0 {
        if min_key > max_key
            || non_finite(value_of(min_key).to_bits())
            || non_finite(value_of(max_key).to_bits())
        {
            return r.fail("min/max out of order or not finite");
        }
    } else if (min_key, max_key) != (u32::MAX, 0) {
        return r.fail("min/max given for no frames");
    }
    let n = usize::from(r.u16()?);
    if n > 255 {
        return r.fail("too many exponents");
    }
    let mut sum = [0i128; 256];
    let mut sq = [0u128; 256];
    let mut last: Option<usize> = None;
    for _ in 0..n {
        let e = usize::from(r.u8()?);
        if e == 255 || last.is_some_and(|l| e <= l) {
            return r.fail("exponent out of order or not finite");
        }
        last = Some(e);
        let s = r.u128()? as i128;
        let q = r.u128()?;
        // What `count` f32 values can add up to: |Σm| < count·2^24, Σm² < count·2^48.
        // Keeps later merges and the final arithmetic far from overflow.
        if s.unsigned_abs() > u128::from(count) << 24 || q > u128::from(count) << 48 {
            return r.fail("exact sum larger than the frame count allows");
        }
        sum[e] = s;
        sq[e] = q;
    }
    Ok(Summary {
        min_key,
        max_key,
        sums: ExactSums::from_folded(sum, sq),
    })
}

impl Pass1 {
    /// The state as bytes, for merging in another process ([`Pass1::decode`]).
    pub fn encode(&self) -> Vec<u8> {
        let mut w = Writer(Vec::new());
        header(&mut w, KIND_PASS1, self.dims);
        w.u64(self.count);
        for d in &self.per_dim {
            write_summary(&mut w, &d.summary);
            let nz: Vec<usize> = (0..BUCKETS).filter(|&b| d.hist[b] != 0).collect();
            w.len32(nz.len());
            for b in nz {
                w.u16(b as u16);
                w.u64(d.hist[b]);
            }
        }
        w.0
    }

    /// A state written by [`Pass1::encode`].
    pub fn decode(bytes: &[u8]) -> Result<Pass1, StatsError> {
        let mut r = Reader { data: bytes, at: 0 };
        let dims = read_header(&mut r, KIND_PASS1)?;
        let count = r.u64()?;
        let mut per_dim = Vec::with_capacity(dims.min(bytes.len() / 8));
        for _ in 0..dims {
            let summary = read_summary(&mut r, count)?;
            let n = r.count(BUCKETS, 10)?;
            let mut hist = vec![0u64; BUCKETS].into_boxed_slice();
            let mut total = 0u64;
            let mut last: Option<u16> = None;
            for _ in 0..n {
                let b = r.u16()?;
                let c = r.u64()?;
                if last.is_some_and(|l| b <= l) || c == 0 {
                    return r.fail("histogram buckets out of order or empty");
                }
                last = Some(b);
                total = match total.checked_add(c) {
                    Some(t) => t,
                    None => return r.fail("histogram count overflows"),
                };
                hist[usize::from(b)] = c;
            }
            if total != count {
                return r.fail("histogram does not add up to the frame count");
            }
            per_dim.push(DimPass1 { summary, hist });
        }
        if r.at != bytes.len() {
            return r.fail("trailing bytes");
        }
        Ok(Pass1 {
            dims,
            count,
            per_dim,
        })
    }
}

impl Pass2 {
    /// The state as bytes, for merging in another process ([`Pass2::decode`]).
    pub fn encode(&self) -> Vec<u8> {
        let mut w = Writer(Vec::new());
        header(&mut w, KIND_PASS2, self.dims);
        w.u64(self.expected_count);
        w.u64(self.seen);
        for d in &self.per_dim {
            write_summary(&mut w, &d.summary);
            w.u8(d.targets.len() as u8);
            for t in &d.targets {
                w.u16(t.bucket);
                w.u64(t.expected);
                w.u64(t.below);
                match &t.collect {
                    Collect::Values(v) => {
                        // Sorted, so equal states encode equally whatever the feed order.
                        let mut v = v.clone();
                        v.sort_unstable();
                        w.u8(0);
                        w.len32(v.len());
                        for low in v {
                            w.u16(low);
                        }
                    }
                    Collect::Counts(c) => {
                        w.u8(1);
                        let nz: Vec<usize> = (0..BUCKETS).filter(|&b| c[b] != 0).collect();
                        w.len32(nz.len());
                        for b in nz {
                            w.u16(b as u16);
                            w.u64(c[b]);
                        }
                    }
                }
            }
        }
        w.0
    }

    /// A state written by [`Pass2::encode`].
    pub fn decode(bytes: &[u8]) -> Result<Pass2, StatsError> {
        let mut r = Reader { data: bytes, at: 0 };
        let dims = read_header(&mut r, KIND_PASS2)?;
        let expected_count = r.u64()?;
        let seen = r.u64()?;
        if expected_count == 0 {
            return r.fail("pass 2 of no frames");
        }
        let plans: Vec<QuantilePlan> = QUANTILES
            .iter()
            .map(|&q| QuantilePlan::new(expected_count, q))
            .collect();
        let mut per_dim = Vec::with_capacity(dims.min(bytes.len() / 8));
        for _ in 0..dims {
            let summary = read_summary(&mut r, expected_count)?;
            let n = usize::from(r.u8()?);
            if n > 2 * QUANTILES.len() {
                return r.fail("too many target buckets");
            }
            let mut slot = vec![0u8; BUCKETS].into_boxed_slice();
            let mut targets = Vec::with_capacity(n);
            let mut last: Option<(u16, u64)> = None;
            for i in 0..n {
                let bucket = r.u16()?;
                let expected = r.u64()?;
                let below = r.u64()?;
                let ok = expected > 0
                    && below
                        .checked_add(expected)
                        .is_some_and(|end| end <= expected_count)
                    && last.is_none_or(|(b, end)| bucket > b && below >= end);
                if !ok {
                    return r.fail("target buckets out of order or out of range");
                }
                last = Some((bucket, below + expected));
                let collect = match r.u8()? {
                    0 => {
                        let len = r.count(VALUES_MAX, 2)?;
                        if len as u64 > expected {
                            return r.fail("more values collected than pass 1 counted");
                        }
                        let mut v = Vec::with_capacity(len);
                        for _ in 0..len {
                            v.push(r.u16()?);
                        }
                        Collect::Values(v)
                    }
                    1 => {
                        let len = r.count(BUCKETS, 10)?;
                        let mut c = vec![0u64; BUCKETS].into_boxed_slice();
                        let mut prev: Option<u16> = None;
                        let mut total = 0u64;
                        for _ in 0..len {
                            let low = r.u16()?;
                            let k = r.u64()?;
                            if prev.is_some_and(|p| low <= p) || k == 0 {
                                return r.fail("value counts out of order or empty");
                            }
                            prev = Some(low);
                            total = total.saturating_add(k);
                            if total > expected {
                                return r.fail("more values collected than pass 1 counted");
                            }
                            c[usize::from(low)] = k;
                        }
                        Collect::Counts(c)
                    }
                    _ => return r.fail("unknown collection kind"),
                };
                slot[usize::from(bucket)] = (i + 1) as u8;
                targets.push(Target {
                    bucket,
                    expected,
                    below,
                    collect,
                });
            }
            // Every order statistic the quantiles need must lie in a target bucket.
            let covered = plans.iter().flat_map(|p| [p.prev, p.next]).all(|rank| {
                targets
                    .iter()
                    .any(|t| rank >= t.below && rank < t.below + t.expected)
            });
            if !covered {
                return r.fail("target buckets miss a wanted rank");
            }
            per_dim.push(DimPass2 {
                summary,
                slot,
                targets,
            });
        }
        if r.at != bytes.len() {
            return r.fail("trailing bytes");
        }
        Ok(Pass2 {
            dims,
            expected_count,
            seen,
            plans,
            per_dim,
        })
    }
}
