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

/// [`quantize_f32`], bit for bit, without `libm::roundf` (a generic
/// bit-manipulating `trunc`): `x = v / scale` is clamped to ±512 (any value
/// beyond saturates the i8 result the same way, zero point included, and
/// rounding commutes with a clamp to integers), where the truncation `t` and
/// the fraction `x − t` are exact, so ties round away from zero by one
/// comparison each. NaN maps to 0, as `as` does in the reference.
#[inline(always)]
pub fn quantize_f32_fast(v: f32, scale: f32, zp: i8) -> i8 {
    let x = v / scale;
    let x = if x.is_nan() {
        0.0
    } else {
        x.clamp(-512.0, 512.0)
    };
    // SAFETY: `x` is finite and within ±512, so its truncation fits an
    // i32 (`as` would add saturation code that keeps loops over this from
    // vectorising: cvttss2si per lane).
    #[allow(unsafe_code)]
    let t = unsafe { x.to_int_unchecked::<i32>() };
    let f = x - t as f32;
    let r = t + i32::from(f >= 0.5) - i32::from(f <= -0.5);
    saturate_i8(r + i32::from(zp))
}

/// One output channel's [`requantize`] with its bias, decoded once so that
/// each accumulator takes a short branch-free integer sequence (the same
/// for every column of the channel, so [`ChannelRequant::apply_n`]
/// vectorises over them). `apply(acc)` equals
/// `requantize(acc.saturating_add(bias), mult, shift, out_zp, act_min,
/// act_max)` bit for bit, for every `acc`, `bias`, `mult`, `shift` and
/// `act_min ≤ act_max` (tests: edge values and ~10⁷ random ones).
///
/// Why each step is exact:
/// - *Bias and saturating left shift.* `sat32(sat32(acc + b) · 2^left)`
///   is `clamp(acc + b, MIN >> left, MAX >> left) · 2^left`, except that
///   a value above `MAX >> left` must become `MAX`, whose low `left` bits
///   are set: those bits (`fill`) are or-ed in exactly then. The clamp is
///   taken on `acc` against bounds moved by `−b` (computed in i64, limited
///   to the i32 range, where the limit is a no-op for an i32 `acc`), so
///   the sum cannot overflow.
/// - *SRDHM.* gemmlowp's `(p + nudge) / 2³¹`, truncating, with `p = a·m`
///   and `nudge = 2³⁰` if `p ≥ 0` else `1 − 2³⁰`, equals
///   `floor((p + 2³⁰) / 2³¹)`: for `p ≥ 0` the numerator is ≥ 0 and
///   truncation is floor; for `p < 0`, `p + 1 − 2³⁰ < 0`, truncation is
///   `ceil(n / d) = floor((n + d − 1) / d)` with `n + d − 1 = p + 2³⁰`.
///   So it is one add and an arithmetic shift of the i64 product, whose
///   result fits i32 unless `a = m = i32::MIN` (`p = 2⁶²`, result 2³¹,
///   saturated to `MAX` by gemmlowp). That single case is kept apart: a
///   channel with `mult = i32::MIN` takes the reference function.
/// - *Rounding divide* (ties away from zero) is gemmlowp's own mask
///   sequence with the mask, half mask and exponent precomputed;
///   `half − (h >> 31)` is its threshold `half + (h < 0)`.
/// - *Zero point and clamps.* `clamp(clamp(sat32(r + zp), −128, 127),
///   act_min, act_max)` is `clamp(r + zp, act_min, act_max)` (nested
///   clamps to nested ranges), i.e. `clamp(r, act_min − zp, act_max − zp)
///   + zp`, which cannot overflow.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ChannelRequant {
    /// `acc` is clamped to `[acc_lo, acc_hi]`, then `bias` added.
    pub(crate) acc_lo: i32,
    pub(crate) acc_hi: i32,
    pub(crate) bias: i32,
    /// Left shift and the bits a saturated positive value gets back.
    pub(crate) left: u32,
    pub(crate) fill: i32,
    pub(crate) mult: i32,
    /// Right shift of the rounding divide, its mask and half mask.
    pub(crate) right: u32,
    pub(crate) mask: i32,
    pub(crate) half: i32,
    /// Clamp bounds of the divided value (`act_min − zp`, `act_max − zp`).
    pub(crate) lo: i32,
    pub(crate) hi: i32,
    pub(crate) zp: i32,
    /// `mult == i32::MIN`: the reference computes this channel.
    pub(crate) reference: bool,
    /// The raw shift (for `reference`).
    shift: i32,
}

impl ChannelRequant {
    /// Decodes one channel's output stage (cheap: a few scalar operations).
    pub fn new(bias: i32, mult: i32, shift: i32, out_zp: i8, act_min: i8, act_max: i8) -> Self {
        let sh = shift.clamp(-31, 31);
        let (left, right) = (sh.max(0) as u32, (-sh).max(0) as u32);
        let (sat_lo, sat_hi) = (i32::MIN >> left, i32::MAX >> left);
        let b = i64::from(bias);
        let i32_range = |v: i64| v.clamp(i64::from(i32::MIN), i64::from(i32::MAX)) as i32;
        let mask = ((1i64 << right) - 1) as i32;
        let zp = i32::from(out_zp);
        Self {
            acc_lo: i32_range(i64::from(sat_lo) - b),
            acc_hi: i32_range(i64::from(sat_hi) - b),
            bias,
            left,
            fill: ((1i64 << left) - 1) as i32,
            mult,
            right,
            mask,
            half: mask >> 1,
            lo: i32::from(act_min) - zp,
            hi: i32::from(act_max) - zp,
            zp,
            reference: mult == i32::MIN,
            shift,
        }
    }

    /// The branch-free sequence (not for `reference` channels).
    #[inline(always)]
    fn fast(&self, acc: i32) -> i8 {
        let over = -i32::from(acc > self.acc_hi);
        let a =
            ((acc.max(self.acc_lo).min(self.acc_hi) + self.bias) << self.left) | (self.fill & over);
        // The low 32 bits are all that is kept, so LLVM may use a logical
        // 64-bit shift (the value fits i32: see the type's comment).
        let h = ((i64::from(a) * i64::from(self.mult) + (1 << 30)) >> 31) as i32;
        let r = (h >> self.right) + i32::from((h & self.mask) > self.half - (h >> 31));
        (r.max(self.lo).min(self.hi) + self.zp) as i8
    }

    /// The reference steps (the final clamp as in `fast`: no panic for
    /// `act_min > act_max`).
    #[inline]
    fn slow(&self, acc: i32) -> i8 {
        let r =
            multiply_by_quantized_multiplier(acc.saturating_add(self.bias), self.mult, self.shift);
        (r.max(self.lo).min(self.hi) + self.zp) as i8
    }

    /// `requantize(acc.saturating_add(bias), ..)` of the channel.
    #[inline(always)]
    pub fn apply(&self, acc: i32) -> i8 {
        if self.reference {
            self.slow(acc)
        } else {
            self.fast(acc)
        }
    }

    /// [`ChannelRequant::apply`] on `N` accumulators of the channel (one
    /// block of columns; written for LLVM to vectorise).
    #[inline(always)]
    pub fn apply_n<const N: usize>(&self, acc: [i32; N]) -> [i8; N] {
        if self.reference {
            acc.map(|a| self.slow(a))
        } else {
            acc.map(|a| self.fast(a))
        }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::kernels::testutil::{ref_mbqm, Rng};

    /// Random draws of the fast-path tests (fewer when interpreted by Miri).
    const DRAWS: u32 = if cfg!(miri) { 400 } else { 10_000_000 };

    /// Values at the boundaries of every step: 0, ±1, powers of two ± 1
    /// around the shifts' and SRDHM's thresholds, the i32 extremes.
    const EDGES: [i32; 21] = [
        i32::MIN,
        i32::MIN + 1,
        -(1 << 30) - 1,
        -(1 << 30),
        -(1 << 30) + 1,
        -65_537,
        -256,
        -129,
        -2,
        -1,
        0,
        1,
        2,
        127,
        255,
        65_536,
        (1 << 30) - 1,
        1 << 30,
        (1 << 30) + 1,
        i32::MAX - 1,
        i32::MAX,
    ];

    /// `floor((a·b + 2³⁰) / 2³¹)` in i128: the closed form of SRDHM.
    fn srdhm_floor(a: i32, b: i32) -> i64 {
        ((i128::from(a) * i128::from(b) + (1 << 30)).div_euclid(1 << 31)) as i64
    }

    /// gemmlowp's sign-dependent nudge then truncation is the floor of the
    /// product plus 2³⁰ over 2³¹, for every pair but `i32::MIN · i32::MIN`.
    #[test]
    fn srdhm_is_the_floor_of_the_nudged_product() {
        let check = |a: i32, b: i32| {
            let want = if a == i32::MIN && b == i32::MIN {
                i64::from(i32::MAX)
            } else {
                srdhm_floor(a, b)
            };
            assert_eq!(
                i64::from(saturating_rounding_doubling_high_mul(a, b)),
                want,
                "{a} · {b}"
            );
        };
        for &a in &EDGES {
            for &b in &EDGES {
                check(a, b);
            }
        }
        assert_eq!(srdhm_floor(i32::MIN, i32::MIN), 1 << 31); // the one overflow
        let mut rng = Rng::new(0x5d4d);
        for i in 0..DRAWS {
            let a = rng.next_u32() as i32;
            // Half the pairs near exact ties: b a power of two.
            let b = if i % 2 == 0 {
                rng.next_u32() as i32
            } else {
                1 << (i % 31)
            };
            check(a, b);
        }
    }

    /// The reference output stage [`ChannelRequant`] replaces.
    fn reference_stage(acc: i32, b: i32, m: i32, s: i32, zp: i8, lo: i8, hi: i8) -> i8 {
        requantize(acc.saturating_add(b), m, s, zp, lo, hi)
    }

    /// [`ChannelRequant`] equals [`requantize`] after the saturating bias
    /// add on every combination of edge values (all shifts, also out of
    /// range) and on ~10⁷ random parameter sets; `apply_n` equals `apply`.
    #[test]
    fn channel_requant_equals_the_reference() {
        let acts: [(i8, i8, i8); 4] = [
            (0, -128, 127),
            (-7, -7, 127),
            (127, -128, 127),
            (-128, -3, 5),
        ];
        // Under Miri every eighth edge value and shift (the grid is ~2.5 M calls).
        let step = if cfg!(miri) { 8 } else { 1 };
        for &m in EDGES.iter().step_by(step) {
            for shift in (-33..=33).step_by(step) {
                for &b in EDGES.iter().step_by(step) {
                    for &(zp, lo, hi) in &acts {
                        let c = ChannelRequant::new(b, m, shift, zp, lo, hi);
                        for &acc in &EDGES {
                            assert_eq!(
                                c.apply(acc),
                                reference_stage(acc, b, m, shift, zp, lo, hi),
                                "acc {acc} b {b} m {m} shift {shift} zp {zp} [{lo}, {hi}]"
                            );
                        }
                    }
                }
            }
        }
        let mut rng = Rng::new(0xc4a2);
        let pick = |rng: &mut Rng, small: i32| match rng.next_u32() % 4 {
            0 => EDGES[rng.range_usize(0, EDGES.len() - 1)],
            1 => rng.range_i32(-small, small),
            _ => rng.next_u32() as i32,
        };
        for _ in 0..DRAWS / 4 {
            let m = match rng.next_u32() % 3 {
                0 => rng.range_i32(1 << 30, i32::MAX),
                _ => pick(&mut rng, 1 << 20),
            };
            let shift = rng.range_i32(-35, 35);
            let b = pick(&mut rng, 100_000);
            let zp = rng.i8();
            let (x, y) = (rng.i8(), rng.i8());
            let (lo, hi) = (x.min(y), x.max(y));
            let c = ChannelRequant::new(b, m, shift, zp, lo, hi);
            let acc = [0; 4].map(|_| pick(&mut rng, 70_000));
            let got = c.apply_n(acc);
            for (&g, &a) in got.iter().zip(&acc) {
                assert_eq!(g, c.apply(a));
                assert_eq!(
                    g,
                    reference_stage(a, b, m, shift, zp, lo, hi),
                    "acc {a} b {b} m {m} shift {shift} zp {zp} [{lo}, {hi}]"
                );
            }
        }
    }

    /// [`quantize_f32_fast`] equals [`quantize_f32`] on every tie k + ½
    /// in the i8 range and beyond, its float neighbours, the specials and
    /// ~10⁷ random bit patterns (every class: subnormals, NaNs, ±∞).
    #[test]
    fn quantize_f32_fast_equals_the_reference() {
        let check = |v: f32, scale: f32, zp: i8| {
            assert_eq!(
                quantize_f32_fast(v, scale, zp),
                quantize_f32(v, scale, zp),
                "{v:e} / {scale:e} + {zp}"
            );
        };
        let zps = [0i8, -128, 127, 5, -77];
        let step = if cfg!(miri) { 150 } else { 1 };
        for k in (-1100..=1100).step_by(step) {
            let tie = k as f32 + 0.5;
            for v in [
                tie,
                f32::from_bits(tie.to_bits() + 1),
                f32::from_bits(tie.to_bits() - 1),
            ] {
                for &zp in &zps {
                    check(v, 1.0, zp);
                    check(v, 0.5, zp);
                }
            }
        }
        let specials = [
            0.0,
            -0.0,
            f32::NAN,
            -f32::NAN,
            f32::INFINITY,
            f32::NEG_INFINITY,
            f32::MAX,
            f32::MIN,
            f32::MIN_POSITIVE,
            1e-45,
            0.49999997,
            -0.49999997,
            511.5,
            512.5,
            -512.5,
            8_388_609.0,
            2.147_483_6e9,
            -2.147_483_6e9,
        ];
        for &v in &specials {
            for &zp in &zps {
                for scale in [1.0, 1e-3, 3.0e38, 1e-38] {
                    check(v, scale, zp);
                }
            }
        }
        let mut rng = Rng::new(0xf1);
        for i in 0..DRAWS {
            let v = if i % 2 == 0 {
                f32::from_bits(rng.next_u32())
            } else {
                rng.f32(-300.0, 300.0)
            };
            let scale = if i % 3 == 0 { 1.0 } else { rng.f32(1e-4, 4.0) };
            check(v, scale, rng.i8());
        }
    }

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
        // Under Miri (a UB check, ~10⁴× slower) still every special pair.
        let n: u32 = if cfg!(miri) { 2_000 } else { 200_000 };
        for i in 0..n {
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
        let n = if cfg!(miri) { 500 } else { 20_000 };
        for _ in 0..n {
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
