//! TFLM / gemmlowp requantisation: a real multiplier `M ∈ (0, 1)` (usually)
//! is stored offline as a Q31 integer multiplier and a power-of-two shift; at
//! run time an int32 accumulator is scaled by it with exactly specified
//! integer rounding.

use super::KernelError;

/// Decomposes a real multiplier into `(multiplier, shift)` with
/// `real ≈ multiplier · 2^(shift − 31)`, `multiplier ∈ [2³⁰, 2³¹)` (TFLM's
/// `QuantizeMultiplier`, computed offline in f64).
///
/// `0.0` gives `(0, 0)`. Multipliers too small to represent (shift < −31)
/// flush to `(0, 0)`; too large ones (shift > 30) saturate to
/// `(i32::MAX, 30)`. Negative or non-finite input is an error.
pub fn quantize_multiplier(real: f64) -> Result<(i32, i32), KernelError> {
    if !real.is_finite() || real < 0.0 {
        return Err(KernelError::BadQuantParam);
    }
    if real == 0.0 {
        return Ok((0, 0));
    }
    // real = q · 2^shift with q ∈ [0.5, 1).
    let (q, mut shift) = libm::frexp(real);
    let mut q_fixed = libm::round(q * 2147483648.0) as i64; // 2^31
    if q_fixed == 1i64 << 31 {
        q_fixed /= 2;
        shift += 1;
    }
    if shift < -31 {
        return Ok((0, 0));
    }
    if shift > 30 {
        return Ok((i32::MAX, 30));
    }
    // q_fixed ∈ [2^30, 2^31) here, so the conversion cannot fail.
    let m = i32::try_from(q_fixed).map_err(|_| KernelError::BadQuantParam)?;
    Ok((m, shift))
}

/// gemmlowp `SaturatingRoundingDoublingHighMul`: `a · b / 2³¹` rounded to
/// nearest. Because gemmlowp nudges and then truncates toward zero, exact
/// ties round toward +∞ (`0.5 → 1`, `−0.5 → 0`); kept bit-exact. Saturates the single overflow case
/// `i32::MIN · i32::MIN` to `i32::MAX`.
#[inline]
pub fn saturating_rounding_doubling_high_mul(a: i32, b: i32) -> i32 {
    if a == i32::MIN && b == i32::MIN {
        return i32::MAX;
    }
    let ab = i64::from(a) * i64::from(b);
    let nudge: i64 = if ab >= 0 { 1 << 30 } else { 1 - (1 << 30) };
    // |ab + nudge| < 2^62 and the quotient fits i32 (only MIN·MIN would not).
    ((ab + nudge) / (1i64 << 31)) as i32
}

/// gemmlowp `RoundingDivideByPOT`: `x / 2^exp` rounded to nearest, ties
/// away from zero. `exp` is clamped to `0..=31`.
#[inline]
pub fn rounding_divide_by_pot(x: i32, exp: i32) -> i32 {
    let exp = exp.clamp(0, 31);
    let mask = ((1i64 << exp) - 1) as i32;
    let remainder = x & mask;
    let threshold = (mask >> 1) + i32::from(x < 0);
    (x >> exp) + i32::from(remainder > threshold)
}

/// TFLM reference `MultiplyByQuantizedMultiplier`: `acc · mult · 2^(shift−31)`
/// with the double rounding of gemmlowp. A positive `shift` is a left shift
/// applied first (saturating to the int32 range; TFLM leaves that overflow
/// undefined); `shift` is clamped to `−31..=31`.
#[inline]
pub fn multiply_by_quantized_multiplier(acc: i32, mult: i32, shift: i32) -> i32 {
    let shift = shift.clamp(-31, 31);
    let left = shift.max(0);
    let right = (-shift).max(0);
    let shifted = (i64::from(acc) << left).clamp(i64::from(i32::MIN), i64::from(i32::MAX)) as i32;
    rounding_divide_by_pot(saturating_rounding_doubling_high_mul(shifted, mult), right)
}

/// Saturating conversion to int8.
#[inline]
pub fn saturate_i8(x: i32) -> i8 {
    x.clamp(i32::from(i8::MIN), i32::from(i8::MAX)) as i8
}

/// The full output stage of an int8 kernel: scale the accumulator, add the
/// output zero point (saturating), clamp to `[act_min, act_max]`.
#[inline]
pub fn requantize(acc: i32, mult: i32, shift: i32, out_zp: i8, act_min: i8, act_max: i8) -> i8 {
    let v = multiply_by_quantized_multiplier(acc, mult, shift).saturating_add(i32::from(out_zp));
    saturate_i8(v).clamp(act_min, act_max)
}

/// Quantises a float: `clamp(round_half_away(v / scale) + zp, −128, 127)`;
/// NaN maps to `zp`, ±∞ saturates. `scale` must be finite and positive
/// (checked by the kernels that call this).
#[inline]
pub fn quantize_f32(v: f32, scale: f32, zp: i8) -> i8 {
    // `as` saturates and maps NaN to 0.
    let r = libm::roundf(v / scale) as i32;
    saturate_i8(r.saturating_add(i32::from(zp)))
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::indexing_slicing)]
mod tests {
    use super::*;
    use crate::kernels::testutil::{ref_mbqm, Rng};

    #[test]
    fn srdhm_edges() {
        assert_eq!(
            saturating_rounding_doubling_high_mul(i32::MIN, i32::MIN),
            i32::MAX
        );
        assert_eq!(
            saturating_rounding_doubling_high_mul(i32::MIN, i32::MAX),
            -i32::MAX
        );
        assert_eq!(saturating_rounding_doubling_high_mul(0, i32::MIN), 0);
        // 1 · 2^30 / 2^31 = 0.5 → rounds away from zero.
        assert_eq!(saturating_rounding_doubling_high_mul(1, 1 << 30), 1);
        // gemmlowp: a negative exact tie rounds toward +inf.
        assert_eq!(saturating_rounding_doubling_high_mul(-1, 1 << 30), 0);
        assert_eq!(saturating_rounding_doubling_high_mul(-3, 1 << 30), -1);
        // Just below half rounds to zero.
        assert_eq!(saturating_rounding_doubling_high_mul(1, (1 << 30) - 1), 0);
        assert_eq!(saturating_rounding_doubling_high_mul(-1, (1 << 30) - 1), 0);
    }

    #[test]
    fn rdbp_ties_away_from_zero() {
        assert_eq!(rounding_divide_by_pot(5, 1), 3);
        assert_eq!(rounding_divide_by_pot(-5, 1), -3);
        assert_eq!(rounding_divide_by_pot(-6, 2), -2); // -1.5 → -2
        assert_eq!(rounding_divide_by_pot(-5, 2), -1); // -1.25 → -1
        assert_eq!(rounding_divide_by_pot(6, 2), 2); // 1.5 → 2
        assert_eq!(rounding_divide_by_pot(7, 0), 7);
        assert_eq!(rounding_divide_by_pot(i32::MIN, 31), -1);
        assert_eq!(rounding_divide_by_pot(i32::MAX, 31), 1);
        assert_eq!(rounding_divide_by_pot(i32::MIN, 40), -1); // clamped to 31
    }

    #[test]
    fn mbqm_matches_i128_reference() {
        let mut rng = Rng::new(0x5eed);
        let specials = [
            0,
            1,
            -1,
            2,
            -2,
            127,
            -128,
            i32::MAX,
            i32::MIN,
            i32::MAX - 1,
            1 << 30,
        ];
        for i in 0..200_000u32 {
            let acc = if i % 7 == 0 {
                specials[(i as usize / 7) % specials.len()]
            } else if i % 3 == 0 {
                rng.range_i32(-70_000, 70_000)
            } else {
                rng.next_u32() as i32
            };
            let mult = if i % 11 == 0 {
                [0, 1 << 30, i32::MAX, (1 << 30) + 1][(i as usize / 11) % 4]
            } else {
                rng.range_i32(1 << 30, i32::MAX)
            };
            let shift = rng.range_i32(-31, 31);
            assert_eq!(
                multiply_by_quantized_multiplier(acc, mult, shift),
                ref_mbqm(acc, mult, shift),
                "acc {acc} mult {mult} shift {shift}"
            );
        }
    }

    #[test]
    fn quantize_multiplier_round_trip_within_one_lsb() {
        let mut rng = Rng::new(42);
        for _ in 0..20_000 {
            // Real multipliers spanning 1e-6 .. 4 (typical s_in·s_w/s_out).
            let e = rng.range_f64(-6.0, 0.6);
            let real = libm::pow(10.0, e);
            let (m, s) = quantize_multiplier(real).unwrap();
            assert!((1 << 30..=i32::MAX).contains(&m), "m {m}");
            let back = f64::from(m) * libm::pow(2.0, f64::from(s - 31));
            assert!((back - real).abs() <= real * 1e-9, "{real} vs {back}");
            let acc = rng.range_i32(-2_000_000, 2_000_000);
            let exact = f64::from(acc) * real;
            if exact.abs() < 2.0e9 && (acc as f64 * libm::pow(2.0, s.max(0) as f64)).abs() < 2.1e9 {
                let got = multiply_by_quantized_multiplier(acc, m, s);
                assert!(
                    (f64::from(got) - exact).abs() <= 1.0,
                    "{acc}·{real}: {got} vs {exact}"
                );
            }
        }
    }

    #[test]
    fn quantize_multiplier_edges() {
        assert_eq!(quantize_multiplier(0.0), Ok((0, 0)));
        assert_eq!(quantize_multiplier(0.5), Ok((1 << 30, 0)));
        assert_eq!(quantize_multiplier(1.0), Ok((1 << 30, 1)));
        assert_eq!(quantize_multiplier(0.25), Ok((1 << 30, -1)));
        // Rounds up to 2^31 → renormalised.
        assert_eq!(quantize_multiplier(1.0 - 1e-12), Ok((1 << 30, 1)));
        assert_eq!(quantize_multiplier(1e-30), Ok((0, 0)));
        assert_eq!(quantize_multiplier(1e30), Ok((i32::MAX, 30)));
        assert_eq!(quantize_multiplier(-1.0), Err(KernelError::BadQuantParam));
        assert_eq!(
            quantize_multiplier(f64::NAN),
            Err(KernelError::BadQuantParam)
        );
        assert_eq!(
            quantize_multiplier(f64::INFINITY),
            Err(KernelError::BadQuantParam)
        );
    }

    #[test]
    fn requantize_saturates_and_clamps() {
        let (m, s) = quantize_multiplier(0.5).unwrap();
        assert_eq!(requantize(1000, m, s, 0, -128, 127), 127);
        assert_eq!(requantize(-1000, m, s, 0, -128, 127), -128);
        assert_eq!(requantize(3, m, s, 10, -128, 127), 12); // 1.5 → 2, +10
                                                            // Shift 0: only the high multiply rounds, and its ties go toward +inf.
        assert_eq!(requantize(-3, m, s, 10, -128, 127), 9); // -1.5 → -1, +10
                                                            // 0.25 = 0.5 · 2^-1: the exact -3 is divided by 2 with ties away from 0.
        let (m4, s4) = quantize_multiplier(0.25).unwrap();
        assert_eq!(requantize(-6, m4, s4, 0, -128, 127), -2); // -1.5 → -2
        assert_eq!(requantize(6, m4, s4, 0, -128, 127), 2); // 1.5 → 2
        assert_eq!(requantize(-100, m, s, 5, 5, 127), 5); // fused relu
        assert_eq!(requantize(i32::MAX, i32::MAX, 31, 127, -128, 127), 127);
    }

    #[test]
    fn quantize_f32_rounding() {
        assert_eq!(quantize_f32(0.25, 0.5, 0), 1); // 0.5 → 1 (away from zero)
        assert_eq!(quantize_f32(-0.25, 0.5, 0), -1);
        assert_eq!(quantize_f32(0.2, 0.5, 3), 3);
        assert_eq!(quantize_f32(1e9, 0.5, 0), 127);
        assert_eq!(quantize_f32(-1e9, 0.5, 0), -128);
        assert_eq!(quantize_f32(f32::NAN, 0.5, -7), -7);
        assert_eq!(quantize_f32(f32::INFINITY, 0.5, 0), 127);
    }
}
