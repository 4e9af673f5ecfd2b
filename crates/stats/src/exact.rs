//! Exact sums of f32 values and of their squares, and correctly rounded mean and std.
//!
//! Every finite f32 is `m · 2^(e−150)` with an integer mantissa `m < 2^24` and a biased
//! exponent `e` (subnormals use `e = 1`). So a sum of f32 values is exactly
//! `Σ_e (Σ m) · 2^(e−150)`: one integer per exponent, and integers add associatively.
//! Squares likewise are `m² · 2^(2e−300)` with `m² < 2^48`. Keeping one integer counter per
//! exponent therefore gives sums that do not depend on the order or the partition of the
//! data at all, which is what lets shards merge to byte-identical statistics. The final
//! values are rounded once, from the exact rational result, with a tiny big-integer
//! implementation below (only a few hundred bits are ever needed, once per dimension).

use std::cmp::Ordering;

/// Values added to the 64-bit per-exponent counters before they are folded into the 128-bit
/// ones. `m² < 2^48`, so 2^16 squares fit a `u64`; `|m| < 2^24`, so the sums are far inside
/// an `i64`.
const FLUSH_EVERY: u32 = 1 << 16;

/// Number of distinct f32 biased exponents of finite values (0..=254) plus the one of
/// Inf/NaN (255), which is refused before it reaches an accumulator.
const EXPONENTS: usize = 256;

/// Exact running Σx and Σx² of f32 values, as per-exponent integer counters.
#[derive(Clone, Debug, PartialEq, Eq)]
pub(crate) struct ExactSums {
    /// Fast counters for the values since the last flush.
    lo_sum: Box<[i64; EXPONENTS]>,
    lo_sq: Box<[u64; EXPONENTS]>,
    pending: u32,
    /// Folded counters: `sum[e]` holds Σ ±m and `sq[e]` Σ m² of values with exponent e.
    /// An i128/u128 holds at least 2^79 additions, more than a u64 count of values.
    sum: Box<[i128; EXPONENTS]>,
    sq: Box<[u128; EXPONENTS]>,
}

impl Default for ExactSums {
    fn default() -> Self {
        ExactSums {
            lo_sum: Box::new([0; EXPONENTS]),
            lo_sq: Box::new([0; EXPONENTS]),
            pending: 0,
            sum: Box::new([0; EXPONENTS]),
            sq: Box::new([0; EXPONENTS]),
        }
    }
}

impl ExactSums {
    /// Makes room for `n` more values in the fast counters (folding them if needed).
    /// `n` must be at most [`FLUSH_EVERY`].
    #[inline]
    pub(crate) fn reserve(&mut self, n: usize) {
        debug_assert!(n <= FLUSH_EVERY as usize);
        if self.pending as usize + n > FLUSH_EVERY as usize {
            self.flush();
        }
        // Cannot truncate: n <= FLUSH_EVERY and pending + n <= FLUSH_EVERY after the flush.
        self.pending += n as u32;
    }

    /// Adds one finite f32, given by its bits. The caller has called [`Self::reserve`].
    #[inline(always)]
    pub(crate) fn add_reserved(&mut self, bits: u32) {
        let e = ((bits >> 23) & 0xff) as usize;
        let m = (bits & 0x007f_ffff) | (u32::from(e != 0) << 23);
        let m = i64::from(m);
        let signed = if bits >> 31 != 0 { -m } else { m };
        self.lo_sum[e] += signed;
        // m² < 2^48: exact in a u64.
        self.lo_sq[e] += (m * m) as u64;
    }

    /// Folds the fast counters into the 128-bit ones.
    pub(crate) fn flush(&mut self) {
        if self.pending == 0 {
            return;
        }
        for e in 0..EXPONENTS {
            self.sum[e] += i128::from(self.lo_sum[e]);
            self.sq[e] += u128::from(self.lo_sq[e]);
        }
        *self.lo_sum = [0; EXPONENTS];
        *self.lo_sq = [0; EXPONENTS];
        self.pending = 0;
    }

    /// Adds another accumulator's values (exact, so merge order does not matter).
    pub(crate) fn merge(&mut self, other: &ExactSums) {
        self.flush();
        let mut other = other.clone();
        other.flush();
        for e in 0..EXPONENTS {
            self.sum[e] += other.sum[e];
            self.sq[e] += other.sq[e];
        }
    }

    /// The folded per-exponent counters (after a flush), for encoding.
    pub(crate) fn folded(&mut self) -> (&[i128; EXPONENTS], &[u128; EXPONENTS]) {
        self.flush();
        (&self.sum, &self.sq)
    }

    /// Rebuilds an accumulator from folded counters (decoding).
    pub(crate) fn from_folded(sum: [i128; EXPONENTS], sq: [u128; EXPONENTS]) -> Self {
        ExactSums {
            sum: Box::new(sum),
            sq: Box::new(sq),
            ..ExactSums::default()
        }
    }

    /// Σx as a signed big integer in units of 2^-149: `(negative, magnitude)`.
    fn exact_sum(&self) -> (bool, Big) {
        let mut pos = Big::zero();
        let mut neg = Big::zero();
        for e in 0..EXPONENTS {
            let v = self.sum[e] + i128::from(self.lo_sum[e]);
            if v == 0 {
                continue;
            }
            // m · 2^(e'−150) = m · 2^(e'−1) · 2^-149 with e' = max(e, 1).
            let shift = e.max(1) - 1;
            if v > 0 {
                pos.add_shifted(v.unsigned_abs(), shift);
            } else {
                neg.add_shifted(v.unsigned_abs(), shift);
            }
        }
        pos.trim();
        neg.trim();
        match pos.cmp_big(&neg) {
            Ordering::Less => {
                neg.sub_assign(&pos);
                (true, neg)
            }
            _ => {
                pos.sub_assign(&neg);
                (false, pos)
            }
        }
    }

    /// Σx² as a big integer in units of 2^-298.
    fn exact_sum_sq(&self) -> Big {
        let mut acc = Big::zero();
        for e in 0..EXPONENTS {
            let v = self.sq[e] + u128::from(self.lo_sq[e]);
            if v != 0 {
                acc.add_shifted(v, 2 * (e.max(1) - 1));
            }
        }
        acc.trim();
        acc
    }

    /// The mean `Σx / n`, correctly rounded to f64 (round half to even).
    ///
    /// `all_negative_zero` says every value was −0.0: then, as in IEEE summation, the mean
    /// is −0.0; any other exactly-zero sum gives +0.0.
    pub(crate) fn mean(&self, n: u64, all_negative_zero: bool) -> f64 {
        debug_assert!(n > 0);
        let (negative, s) = self.exact_sum();
        if s.is_zero() {
            return if all_negative_zero { -0.0 } else { 0.0 };
        }
        let n_bits = 64 - u64::leading_zeros(n) as usize;
        // At least 64 significant quotient bits, so rounding to 53 sees a full round bit.
        let shift = (66 + n_bits).saturating_sub(s.bit_len());
        let (q, r) = s.shl(shift).divrem_u64(n);
        let v = round_to_f64(&q, r != 0, -149 - shift as i64);
        if negative {
            -v
        } else {
            v
        }
    }

    /// The population standard deviation `sqrt(Σ(x − mean)² / n)`, correctly rounded to f64.
    ///
    /// Computed exactly as `sqrt(n·Σx² − (Σx)²) / n`: the radicand is an exact integer (in
    /// units of 2^-298), never negative, so there is no cancellation to guard against.
    pub(crate) fn std(&self, n: u64) -> f64 {
        debug_assert!(n > 0);
        let (_, s) = self.exact_sum();
        let q = self.exact_sum_sq();
        let mut radicand = q.mul_u64(n);
        let s2 = s.mul(&s);
        // Cauchy–Schwarz: n·Σx² ≥ (Σx)² exactly; the guard only protects against a bug.
        if radicand.cmp_big(&s2) != Ordering::Greater {
            return 0.0;
        }
        radicand.sub_assign(&s2);
        let n_bits = 64 - u64::leading_zeros(n) as usize;
        // Scale the radicand by an even power of two so that √(scaled) / n has about 66
        // bits: enough for rounding, and no more (the square root is the costly step).
        // Scaling down, floor(√⌊R / 4^j⌋) = ⌊√R / 2^j⌋, and dropped bits mean √R / 2^j is
        // not an integer, so they only set the sticky bit.
        let want = 66 + n_bits;
        let half_bits = radicand.bit_len() / 2;
        let (m, dropped, exp) = if want >= half_bits {
            let k = want - half_bits;
            (radicand.shl(2 * k), false, -149 - k as i64)
        } else {
            let j = half_bits - want;
            let dropped = radicand.any_bit_below(2 * j);
            (radicand.shr(2 * j), dropped, -149 + j as i64)
        };
        let root = m.isqrt();
        let exact_root = !dropped && root.mul(&root) == m;
        // floor(floor(√m) / n) = floor(√m / n), and √m / n is exact only if both steps are.
        let (t, rem) = root.divrem_u64(n);
        round_to_f64(&t, !exact_root || rem != 0, exp)
    }
}

/// Rounds `t · 2^e2` (plus a positive amount below one unit of `t` when `sticky`) to the
/// nearest f64, ties to even. With `sticky`, `t` must have at least 54 bits.
fn round_to_f64(t: &Big, sticky: bool, e2: i64) -> f64 {
    let len = t.bit_len();
    if len == 0 {
        return 0.0;
    }
    debug_assert!(!sticky || len >= 54);
    let (mut mant, mut exp) = if len <= 53 {
        (t.low_u64(), e2)
    } else {
        let shift = len - 53;
        let top = t.shr(shift).low_u64();
        let round_bit = t.bit(shift - 1);
        let below = sticky || t.any_bit_below(shift - 1);
        let up = round_bit && (below || top & 1 == 1);
        (top + u64::from(up), e2 + shift as i64)
    };
    if mant == 1 << 53 {
        mant >>= 1;
        exp += 1;
    }
    // `mant` < 2^53 converts exactly; scaling by powers of two is exact while the result is
    // a normal f64, which holds for every mean and std of f32 data.
    ldexp(mant as f64, exp)
}

fn pow2(k: i64) -> f64 {
    debug_assert!((-1022..=1023).contains(&k));
    f64::from_bits(((k + 1023) as u64) << 52)
}

fn ldexp(mut x: f64, mut k: i64) -> f64 {
    while k > 1023 {
        x *= pow2(1023);
        k -= 1023;
    }
    while k < -1022 {
        x *= pow2(-1022);
        k += 1022;
    }
    x * pow2(k)
}

/// An unsigned big integer, little-endian 64-bit limbs, no trailing zero limbs.
#[derive(Clone, Debug, PartialEq, Eq)]
pub(crate) struct Big(Vec<u64>);

impl Big {
    pub(crate) fn zero() -> Self {
        Big(Vec::new())
    }

    pub(crate) fn from_u128(v: u128) -> Self {
        let mut b = Big(vec![v as u64, (v >> 64) as u64]);
        b.trim();
        b
    }

    fn trim(&mut self) {
        while self.0.last() == Some(&0) {
            self.0.pop();
        }
    }

    pub(crate) fn is_zero(&self) -> bool {
        self.0.is_empty()
    }

    pub(crate) fn bit_len(&self) -> usize {
        match self.0.last() {
            None => 0,
            Some(&top) => self.0.len() * 64 - top.leading_zeros() as usize,
        }
    }

    fn bit(&self, i: usize) -> bool {
        self.0.get(i / 64).is_some_and(|l| (l >> (i % 64)) & 1 == 1)
    }

    /// Whether any bit strictly below position `i` is set.
    fn any_bit_below(&self, i: usize) -> bool {
        let full = i / 64;
        if self.0.iter().take(full).any(|&l| l != 0) {
            return true;
        }
        let part = i % 64;
        part > 0
            && self
                .0
                .get(full)
                .is_some_and(|&l| l & ((1u64 << part) - 1) != 0)
    }

    fn low_u64(&self) -> u64 {
        self.0.first().copied().unwrap_or(0)
    }

    pub(crate) fn shl(&self, bits: usize) -> Big {
        if self.is_zero() {
            return Big::zero();
        }
        let limbs = bits / 64;
        let rem = bits % 64;
        let mut out = vec![0u64; limbs];
        if rem == 0 {
            out.extend_from_slice(&self.0);
        } else {
            let mut carry = 0u64;
            for &l in &self.0 {
                out.push((l << rem) | carry);
                carry = l >> (64 - rem);
            }
            out.push(carry);
        }
        let mut b = Big(out);
        b.trim();
        b
    }

    fn shr(&self, bits: usize) -> Big {
        let limbs = bits / 64;
        if limbs >= self.0.len() {
            return Big::zero();
        }
        let rem = bits % 64;
        let src = &self.0[limbs..];
        let mut out = Vec::with_capacity(src.len());
        for i in 0..src.len() {
            let lo = src[i] >> rem;
            let hi = if rem == 0 {
                0
            } else {
                src.get(i + 1).map_or(0, |&h| h << (64 - rem))
            };
            out.push(lo | hi);
        }
        let mut b = Big(out);
        b.trim();
        b
    }

    /// `self += v · 2^shift`, without building the shifted term. Leaves the number
    /// possibly untrimmed (call [`Big::trim`] before comparing).
    fn add_shifted(&mut self, v: u128, shift: usize) {
        let at = shift / 64;
        let bits = shift % 64;
        // v · 2^bits spans three limbs.
        let parts = [
            (v << bits) as u64,
            ((v << bits) >> 64) as u64,
            if bits == 0 {
                0
            } else {
                (v >> (128 - bits)) as u64
            },
        ];
        if self.0.len() < at + 4 {
            self.0.resize(at + 4, 0);
        }
        let mut carry = false;
        let mut i = at;
        for p in parts {
            let (s1, c1) = self.0[i].overflowing_add(p);
            let (s2, c2) = s1.overflowing_add(u64::from(carry));
            self.0[i] = s2;
            carry = c1 || c2;
            i += 1;
        }
        while carry {
            if i == self.0.len() {
                self.0.push(0);
            }
            let (s1, c1) = self.0[i].overflowing_add(1);
            self.0[i] = s1;
            carry = c1;
            i += 1;
        }
    }

    /// `self -= other`; requires `self >= other`.
    pub(crate) fn sub_assign(&mut self, other: &Big) {
        debug_assert!(self.cmp_big(other) != Ordering::Less);
        let mut borrow = false;
        for i in 0..self.0.len() {
            let o = other.0.get(i).copied().unwrap_or(0);
            if !borrow && i >= other.0.len() {
                break;
            }
            let (d1, b1) = self.0[i].overflowing_sub(o);
            let (d2, b2) = d1.overflowing_sub(u64::from(borrow));
            self.0[i] = d2;
            borrow = b1 || b2;
        }
        self.trim();
    }

    pub(crate) fn cmp_big(&self, other: &Big) -> Ordering {
        self.0
            .len()
            .cmp(&other.0.len())
            .then_with(|| self.0.iter().rev().cmp(other.0.iter().rev()))
    }

    pub(crate) fn mul(&self, other: &Big) -> Big {
        if self.is_zero() || other.is_zero() {
            return Big::zero();
        }
        let mut out = vec![0u64; self.0.len() + other.0.len()];
        for (i, &a) in self.0.iter().enumerate() {
            let mut carry = 0u128;
            for (j, &b) in other.0.iter().enumerate() {
                let cur = u128::from(out[i + j]) + u128::from(a) * u128::from(b) + carry;
                out[i + j] = cur as u64;
                carry = cur >> 64;
            }
            out[i + other.0.len()] = carry as u64;
        }
        let mut b = Big(out);
        b.trim();
        b
    }

    pub(crate) fn mul_u64(&self, m: u64) -> Big {
        self.mul(&Big::from_u128(u128::from(m)))
    }

    /// `(self / d, self % d)` for `d > 0`.
    pub(crate) fn divrem_u64(&self, d: u64) -> (Big, u64) {
        debug_assert!(d > 0);
        let mut out = vec![0u64; self.0.len()];
        let mut rem = 0u128;
        for i in (0..self.0.len()).rev() {
            let cur = (rem << 64) | u128::from(self.0[i]);
            out[i] = (cur / u128::from(d)) as u64;
            rem = cur % u128::from(d);
        }
        let mut b = Big(out);
        b.trim();
        (b, rem as u64)
    }

    /// `floor(sqrt(self))`, digit by digit (two bits at a time), in place on fixed-width
    /// limb buffers: the operands have a couple of hundred bits and this runs once per
    /// dimension, but without allocations per step it costs microseconds, not tens.
    pub(crate) fn isqrt(&self) -> Big {
        if self.is_zero() {
            return Big::zero();
        }
        let width = self.0.len();
        let mut rem = self.0.clone();
        let mut res = vec![0u64; width];
        let mut trial = vec![0u64; width];
        // The highest power of four not above self; `res` stays below 2^(pos + 2) · …, and
        // its set bits are all above `pos`, so `res + 2^pos` is `res | 2^pos`.
        let mut pos = (self.bit_len() - 1) & !1;
        loop {
            trial.copy_from_slice(&res);
            trial[pos / 64] |= 1 << (pos % 64);
            let fits = limbs_cmp(&rem, &trial) != Ordering::Less;
            if fits {
                limbs_sub(&mut rem, &trial);
            }
            limbs_shr1(&mut res);
            if fits {
                res[pos / 64] |= 1 << (pos % 64);
            }
            if pos < 2 {
                break;
            }
            pos -= 2;
        }
        let mut b = Big(res);
        b.trim();
        b
    }
}

/// Compares equally long little-endian limb slices.
fn limbs_cmp(a: &[u64], b: &[u64]) -> Ordering {
    a.iter().rev().cmp(b.iter().rev())
}

/// `a -= b` for equally long slices, `a >= b`.
fn limbs_sub(a: &mut [u64], b: &[u64]) {
    let mut borrow = false;
    for (x, &y) in a.iter_mut().zip(b) {
        let (d1, b1) = x.overflowing_sub(y);
        let (d2, b2) = d1.overflowing_sub(u64::from(borrow));
        *x = d2;
        borrow = b1 || b2;
    }
}

/// `a >>= 1`.
fn limbs_shr1(a: &mut [u64]) {
    let mut carry = 0u64;
    for x in a.iter_mut().rev() {
        let next = *x << 63;
        *x = (*x >> 1) | carry;
        carry = next;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sums_of(values: &[f32]) -> ExactSums {
        let mut s = ExactSums::default();
        for chunk in values.chunks(1000) {
            s.reserve(chunk.len());
            for v in chunk {
                s.add_reserved(v.to_bits());
            }
        }
        s
    }

    #[test]
    fn isqrt_matches_u128() {
        let mut x = 0x0123_4567_89ab_cdefu128;
        let mut values = vec![
            0u128,
            1,
            2,
            3,
            4,
            8,
            15,
            16,
            17,
            1 << 100,
            (1 << 127) - 1,
            u128::MAX,
        ];
        for _ in 0..2000 {
            x = x
                .wrapping_mul(0x2545_f491_4f6c_dd1d_9e37_79b9_7f4a_7c15)
                .wrapping_add(1);
            values.push(x >> (x % 128));
            let r = (x >> 64) as u64 >> (x % 64);
            values.push(u128::from(r) * u128::from(r));
            values.push((u128::from(r) * u128::from(r)).saturating_sub(1));
        }
        for v in values {
            let r = Big::from_u128(v).isqrt();
            // Reference via f64 estimate corrected by integer steps.
            let mut e = (v as f64).sqrt() as u128;
            while e.checked_mul(e).is_none_or(|sq| sq > v) {
                e -= 1;
            }
            while (e + 1).checked_mul(e + 1).is_some_and(|sq| sq <= v) {
                e += 1;
            }
            assert_eq!(r, Big::from_u128(e), "isqrt({v})");
        }
    }

    #[test]
    fn mean_is_correctly_rounded_division() {
        // Small integers: the exact sum is an f64, and f64 division is correctly rounded.
        let values: Vec<f32> = (0..1000).map(|i| (i * 7 % 13) as f32 - 5.0).collect();
        let s: f64 = values.iter().map(|&v| f64::from(v)).sum();
        let got = sums_of(&values).mean(values.len() as u64, false);
        assert_eq!(got.to_bits(), (s / values.len() as f64).to_bits());
        let thirds = [1.0f32, 1.0, 0.0];
        assert_eq!(sums_of(&thirds).mean(3, false), 2.0 / 3.0);
    }

    #[test]
    fn std_of_known_sets() {
        // {1, 3}: mean 2, population std 1.
        assert_eq!(sums_of(&[1.0, 3.0]).std(2), 1.0);
        // {0, 0, 3, 3} → std 1.5.
        assert_eq!(sums_of(&[0.0, 0.0, 3.0, 3.0]).std(4), 1.5);
        // {1, 2}: std 0.5.
        assert_eq!(sums_of(&[1.0, 2.0]).std(2), 0.5);
        // {0, 1, 2}: var 2/3, std = sqrt(2/3); sqrt of the correctly rounded 2/3 happens
        // to round the same way here.
        assert_eq!(sums_of(&[0.0, 1.0, 2.0]).std(3), (2.0f64 / 3.0).sqrt());
        assert_eq!(sums_of(&[5.0; 7]).std(7), 0.0);
    }

    #[test]
    fn cancellation_is_exact() {
        // Huge and tiny values cancel exactly: the sum is 2^-149 (the smallest subnormal).
        let tiny = f32::from_bits(1);
        let values = [f32::MAX, tiny, -f32::MAX];
        let m = sums_of(&values).mean(3, false);
        assert_eq!(m, f64::from(tiny) / 3.0);
        assert_eq!(
            sums_of(&[-0.0, -0.0]).mean(2, true).to_bits(),
            (-0.0f64).to_bits()
        );
        assert_eq!(
            sums_of(&[-0.0, 0.0]).mean(2, false).to_bits(),
            0.0f64.to_bits()
        );
    }

    #[test]
    fn flush_boundary_and_merge() {
        let values: Vec<f32> = (0..200_000)
            .map(|i| ((i % 1001) as f32).mul_add(0.37, -100.0))
            .collect();
        let whole = sums_of(&values);
        let mut a = sums_of(&values[..70_001]);
        let b = sums_of(&values[70_001..]);
        a.merge(&b);
        let n = values.len() as u64;
        assert_eq!(a.mean(n, false).to_bits(), whole.mean(n, false).to_bits());
        assert_eq!(a.std(n).to_bits(), whole.std(n).to_bits());
    }
}
