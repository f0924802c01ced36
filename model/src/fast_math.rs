//! Elementary functions for the serving hot loops (the Frenet refinement,
//! [`crate::basis::FrenetRows::refine`]; attention's softmax; the per-target distances of
//! NMS and the selector's spacing): branch-free and free of libm calls, so that a loop
//! over an array of them vectorises, and within a few float ulps of the standard
//! library's.

/// ln 2 in two parts: n * LN2_HI is exact for |n| < 2^12.
const LN2_HI: f32 = 0.693_359_4;
/// ln 2 - [`LN2_HI`].
const LN2_LO: f32 = -2.121_944_4e-4;

/// ln(x) for positive normal x, within 2 float ulps of `f32::ln`, without branches or
/// libm calls: x = m 2^k with m in [sqrt(1/2), sqrt(2)) read off the bits, and ln(m) =
/// 2 atanh(s), s = (m - 1) / (m + 1), |s| <= 0.172, by its series to s^9 (error below
/// 2 s^11 / 11 < 1e-9).
#[inline(always)]
pub(crate) fn ln_fast(x: f32) -> f32 {
    // The bits of sqrt(1/2): x's bits less these, shifted, give k.
    const SQRT_HALF_BITS: u32 = 0x3f35_04f3;
    let bits = x.to_bits();
    let k = (bits.wrapping_sub(SQRT_HALF_BITS) as i32) >> 23;
    let m = f32::from_bits(bits.wrapping_sub((k as u32) << 23));
    let s = (m - 1.0) / (m + 1.0);
    let z = s * s;
    let series =
        2.0 * s * (1.0 + z * (1.0 / 3.0 + z * (1.0 / 5.0 + z * (1.0 / 7.0 + z * (1.0 / 9.0)))));
    let k = k as f32;
    k * LN2_HI + (series + k * LN2_LO)
}

/// ln(1 + x) for x >= 0, within a few float ulps of `f32::ln_1p` and several times
/// faster (libm's `log1pf` was a quarter of the Frenet refinement's time): with
/// u = fl(1 + x), x ln(u) / (u - 1) (Goldberg's correction, exact where 1 + x rounds),
/// ln(u) by [`ln_fast`], so that a loop over an array of it vectorises.
#[inline(always)]
pub(crate) fn ln_1p_fast(x: f32) -> f32 {
    let u = 1.0 + x;
    // Both sides computed, one kept: a select, not a branch, so that loops vectorise.
    let corrected = ln_fast(u) * x / (u - 1.0);
    if u == 1.0 { x } else { corrected }
}

/// e^x within 2 float ulps of `f32::exp` for x in [-87, 88] (x is clamped to
/// [-87, 88.72]: e^-87 below, +inf from 88.72 on), without branches or libm calls, so
/// that a loop over an array of it vectorises: x = n ln 2 + r with |r| <= ln 2 / 2, e^r
/// by its Taylor polynomial of degree 7 (error below r^8 / 8! < 5e-9), times 2^n built
/// in the exponent bits.
#[inline(always)]
pub(crate) fn exp_fast(x: f32) -> f32 {
    const LOG2_E: f32 = std::f32::consts::LOG2_E;
    // 1.5 * 2^23: adding and subtracting it rounds to the nearest integer.
    const ROUND: f32 = 12_582_912.0;
    let x = x.clamp(-87.0, 88.72);
    let rounded = x * LOG2_E + ROUND;
    let n = rounded - ROUND;
    let r = (x - n * LN2_HI) - n * LN2_LO;
    let p = 1.0
        + r * (1.0
            + r * (0.5
                + r * (1.0 / 6.0
                    + r * (1.0 / 24.0
                        + r * (1.0 / 120.0 + r * (1.0 / 720.0 + r * (1.0 / 5040.0)))))));
    // 2^n from n's bits in `rounded` (1.5 * 2^23 + n, |n| < 2^22, so n sits in its low
    // mantissa bits): integer ops alone, where `n as i32`, a saturating float-to-int
    // conversion, kept every loop over this function from vectorising.
    let exponent = rounded
        .to_bits()
        .wrapping_sub(ROUND.to_bits())
        .wrapping_add(127);
    let scale = f32::from_bits(exponent << 23);
    p * scale
}

/// The length of (dx, dy), as `dx.hypot(dy)` within an ulp, without libm's call: for
/// differences of agent-frame or world-frame points (a map is within 1e7 m), whose
/// squares cannot overflow.
#[inline(always)]
pub(crate) fn length(dx: f32, dy: f32) -> f32 {
    (dx * dx + dy * dy).sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_fast_ln_is_ln() {
        for i in 0..=40000 {
            let x = 10f32.powf(i as f32 / 1000.0 - 20.0);
            let (fast, exact) = (ln_fast(x), x.ln());
            assert!(
                (fast - exact).abs() <= 2.0 * f32::EPSILON * exact.abs().max(f32::MIN_POSITIVE),
                "{x}: {fast} against {exact}"
            );
        }
        // Around 1, where ln is near 0 and only a relative error is small.
        for i in 1..=2000 {
            for x in [1.0 + i as f32 * 1e-6, 1.0 - i as f32 * 1e-7] {
                let (fast, exact) = (ln_fast(x), x.ln());
                assert!(
                    (fast - exact).abs() <= 2.0 * f32::EPSILON * exact.abs(),
                    "{x}: {fast} against {exact}"
                );
            }
        }
        assert_eq!(ln_fast(1.0), 0.0);
        assert_eq!(ln_fast(f32::MAX), f32::MAX.ln());
    }

    #[test]
    fn the_fast_exp_is_exp() {
        for i in 0..=17500 {
            let x = -87.0 + i as f32 * 0.01;
            let (fast, exact) = (exp_fast(x), x.exp());
            assert!(
                (fast - exact).abs() <= 2.0 * f32::EPSILON * exact,
                "{x}: {fast} against {exact}"
            );
        }
        assert_eq!(exp_fast(0.0), 1.0);
        assert!(exp_fast(-1e9) < 1e-37 && exp_fast(1e9) > 1e38);
    }

    #[test]
    fn the_length_is_hypot() {
        for (dx, dy) in [
            (0.0f32, 0.0f32),
            (3.0, -4.0),
            (1e-3, 2e-4),
            (-2.5e7, 1.0e7),
            (0.1, 123.456),
        ] {
            let (a, b) = (length(dx, dy), dx.hypot(dy));
            assert!(
                (a - b).abs() <= b * 2.0 * f32::EPSILON,
                "{dx} {dy}: {a} vs {b}"
            );
        }
    }

    #[test]
    fn the_fast_ln_1p_is_ln_1p() {
        for i in 0..=4000 {
            let x = 10f32.powf(i as f32 / 200.0 - 10.0);
            let (fast, exact) = (ln_1p_fast(x), x.ln_1p());
            assert!(
                (fast - exact).abs() <= 8.0 * f32::EPSILON * exact,
                "{x}: {fast} against {exact}"
            );
        }
        assert_eq!(ln_1p_fast(0.0), 0.0);
    }
}
