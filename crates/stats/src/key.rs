//! The order-preserving map from f32 to u32 that the histograms are built on.
//!
//! Flipping every bit of a negative float and only the sign bit of a non-negative one turns
//! the IEEE-754 bit pattern into an unsigned integer whose order is the order of the values
//! (with −0.0 just below +0.0). So "the k-th smallest value" becomes "the k-th smallest
//! key", and the top 16 bits of the key form 65,536 buckets that are contiguous value
//! ranges: counting per bucket is exact and merges by addition.

/// Buckets of the first-level histogram (top 16 bits of the key).
pub(crate) const BUCKETS: usize = 1 << 16;

/// The order-preserving key of a finite f32, from its bits.
#[inline(always)]
pub(crate) fn key_of(bits: u32) -> u32 {
    if bits >> 31 != 0 {
        !bits
    } else {
        bits | 0x8000_0000
    }
}

/// The f32 whose key is `key`.
#[inline]
pub(crate) fn value_of(key: u32) -> f32 {
    let bits = if key >> 31 != 0 {
        key & 0x7fff_ffff
    } else {
        !key
    };
    f32::from_bits(bits)
}

/// Whether f32 bits are those of NaN or ±Inf (all exponent bits set).
#[inline(always)]
pub(crate) fn non_finite(bits: u32) -> bool {
    bits & 0x7f80_0000 == 0x7f80_0000
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_preserve_order() {
        let values = [
            f32::MIN,
            -1.5,
            -f32::MIN_POSITIVE,
            -f32::from_bits(1),
            -0.0,
            0.0,
            f32::from_bits(1),
            f32::MIN_POSITIVE,
            1.0,
            f32::MAX,
        ];
        for w in values.windows(2) {
            assert!(key_of(w[0].to_bits()) < key_of(w[1].to_bits()), "{w:?}");
        }
        for v in values {
            assert_eq!(value_of(key_of(v.to_bits())).to_bits(), v.to_bits());
        }
        assert!(non_finite(f32::NAN.to_bits()));
        assert!(non_finite(f32::INFINITY.to_bits()));
        assert!(non_finite(f32::NEG_INFINITY.to_bits()));
        assert!(!non_finite(f32::MAX.to_bits()));
    }
}
