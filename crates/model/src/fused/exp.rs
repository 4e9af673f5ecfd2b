//! `e^x` in f32 without a libm call, the exponential inside GELU, softmax and attention.

/// `e^x` in f32 without a libm call, so the loops calling it (softmax, GELU, attention)
/// vectorize where libm's scalar `expf` kept them from it (bench/README.md): `x = n·ln 2 + r`
/// with `|r| ≤ ln 2 / 2`, Cephes' degree-6 polynomial for `e^r` (relative error ≈ 2·10⁻⁷,
/// like libm's `expf` to within a couple of ulp), and `2^n` built from its exponent bits.
/// Branch-free: 0 below −87.3 (where `2^n` would be subnormal), +∞ above 88.0, NaN stays NaN.
#[inline]
pub fn exp_f32(x: f32) -> f32 {
    const LO: f32 = -87.336_55;
    const HI: f32 = 88.0;
    // 1.5·2^23: adding it rounds to an integer held in the low mantissa bits.
    const ROUND: f32 = 12_582_912.0;
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    let xc = x.clamp(LO, HI);
    let shifted = xc * std::f32::consts::LOG2_E + ROUND;
    let n = shifted - ROUND;
    let n_bits = (shifted.to_bits() as i32).wrapping_sub(ROUND.to_bits() as i32);
    let r = xc - n * LN2_HI - n * LN2_LO;
    let mut p = 1.987_569_2e-4_f32;
    p = p * r + 1.398_2e-3;
    p = p * r + 8.333_452e-3;
    p = p * r + 4.166_579_6e-2;
    p = p * r + 1.666_666_5e-1;
    p = p * r + 0.5;
    let er = p * r * r + r + 1.0;
    let two_n = f32::from_bits((n_bits.wrapping_add(127) as u32) << 23);
    let y = er * two_n;
    if x < LO {
        0.0
    } else if x > HI {
        f32::INFINITY
    } else {
        y
    }
}
