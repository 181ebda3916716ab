//! [`ChannelRequant`] on one block of [`COLS`] accumulators with SIMD
//! (x86_64): LLVM keeps the portable sequence scalar (the signed 32 × 32 →
//! 64-bit products have no SSE2 instruction), so it is written out here.
//! Same steps as [`ChannelRequant::apply_n`], so the same bytes:
//!
//! - SSE2 (baseline): `pmuludq` gives the unsigned products; the signed
//!   one differs by `2³²·C`, `C = [a < 0]·m + [m < 0]·a` (mod 2⁶⁴), which
//!   changes `(p + 2³⁰) >> 31` by exactly `2C`: subtracted in 32-bit
//!   lanes. The low 32 bits of the logical 64-bit shift are those of the
//!   arithmetic one (the result fits i32). i32 min / max are compare and
//!   select.
//! - AVX2: the four accumulators widen to i64 lanes, one signed
//!   `vpmuldq`, min / max in one instruction each.
//! - Both: the zero point and the activation clamp run on i16 lanes after
//!   a saturating pack (`clamp(r + zp, lo, hi)` equals
//!   `clamp(sat16(sat16(r) + zp), lo, hi)`: the saturations are monotone
//!   and only move values that lie outside `[lo, hi]` anyway), then a
//!   saturating pack to i8.

use super::gemm_s8::COLS;
use super::isa::{self, Isa};
use crate::kernels::requant::ChannelRequant;

const _: () = assert!(COLS == 4, "the SIMD output stages take 4 lanes");

/// `c.apply_n(acc)` with the SIMD of `isa` (at most [`isa::detected`]).
#[inline(always)]
pub(crate) fn requant_block(isa: Isa, c: &ChannelRequant, acc: [i32; COLS]) -> [i8; COLS] {
    #[cfg(target_arch = "x86_64")]
    #[allow(unsafe_code)]
    if !c.reference {
        match isa {
            // SAFETY: `Isa::Avx2` is only ever at or below `isa::detected()`,
            // which saw AVX2 in cpuid (and the OS saving YMM state).
            Isa::Avx2 => return unsafe { x86::avx2(c, acc) },
            // SAFETY: SSE2 is part of the x86_64 baseline.
            Isa::Sse2 => return unsafe { x86::sse2(c, acc) },
            Isa::Portable => {}
        }
    }
    let _ = isa;
    c.apply_n(acc)
}

/// [`requant_block`] on the first `acc.len() ≤ COLS` sums of a block
/// (the rest of the result is padding), at [`isa::detected`]'s level.
#[inline(always)]
pub(crate) fn requant_padded(c: &ChannelRequant, acc: &[i32]) -> [i8; COLS] {
    // Whole blocks without the element-wise copy (a `memcpy` call).
    let a = <[i32; COLS]>::try_from(acc).unwrap_or_else(|_| {
        let mut a = [0i32; COLS];
        for (d, &s) in a.iter_mut().zip(acc) {
            *d = s;
        }
        a
    });
    requant_block(isa::detected(), c, a)
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::{ChannelRequant, COLS};
    use core::arch::x86_64::{
        __m128i, _mm256_add_epi64, _mm256_castsi256_si128, _mm256_cvtepi32_epi64, _mm256_mul_epi32,
        _mm256_permutevar8x32_epi32, _mm256_set1_epi32, _mm256_set1_epi64x, _mm256_setr_epi32,
        _mm256_srli_epi64, _mm_add_epi32, _mm_add_epi64, _mm_adds_epi16, _mm_and_si128,
        _mm_andnot_si128, _mm_cmpgt_epi32, _mm_cvtsi128_si32, _mm_cvtsi32_si128, _mm_max_epi16,
        _mm_max_epi32, _mm_min_epi16, _mm_min_epi32, _mm_mul_epu32, _mm_or_si128, _mm_packs_epi16,
        _mm_packs_epi32, _mm_set1_epi16, _mm_set1_epi32, _mm_set1_epi64x, _mm_setr_epi32,
        _mm_sll_epi32, _mm_slli_epi64, _mm_sra_epi32, _mm_srai_epi32, _mm_srli_epi64,
        _mm_sub_epi32,
    };

    #[inline]
    #[target_feature(enable = "sse2")]
    fn load(acc: [i32; COLS]) -> __m128i {
        _mm_setr_epi32(acc[0], acc[1], acc[2], acc[3])
    }

    /// `(h >> right) + round`, the zero point, the clamps and the i8 pack
    /// (shared by both levels; SSE2 only).
    #[inline]
    #[target_feature(enable = "sse2")]
    fn finish(c: &ChannelRequant, h: __m128i) -> [i8; COLS] {
        let q = _mm_sra_epi32(h, _mm_cvtsi32_si128(c.right as i32));
        let rem = _mm_and_si128(h, _mm_set1_epi32(c.mask));
        let thr = _mm_sub_epi32(_mm_set1_epi32(c.half), _mm_srai_epi32(h, 31));
        // `cmpgt` is −1 where the remainder rounds up.
        let r = _mm_sub_epi32(q, _mm_cmpgt_epi32(rem, thr));
        // i8 bounds and zero point fit i16; `c.lo + c.zp` is `act_min`.
        let (zp, lo, hi) = (c.zp as i16, (c.lo + c.zp) as i16, (c.hi + c.zp) as i16);
        let v = _mm_adds_epi16(_mm_packs_epi32(r, r), _mm_set1_epi16(zp));
        let v = _mm_min_epi16(_mm_max_epi16(v, _mm_set1_epi16(lo)), _mm_set1_epi16(hi));
        _mm_cvtsi128_si32(_mm_packs_epi16(v, v))
            .to_le_bytes()
            .map(|b| b as i8)
    }

    /// Baseline x86_64.
    #[target_feature(enable = "sse2")]
    pub(super) fn sse2(c: &ChannelRequant, acc: [i32; COLS]) -> [i8; COLS] {
        let x = load(acc);
        let set = _mm_set1_epi32;
        // min(x, acc_hi), max(.., acc_lo) by compare and select; `over`
        // also marks the saturated positive values.
        let hi = set(c.acc_hi);
        let over = _mm_cmpgt_epi32(x, hi);
        let x = _mm_or_si128(_mm_and_si128(over, hi), _mm_andnot_si128(over, x));
        let lo = set(c.acc_lo);
        let under = _mm_cmpgt_epi32(lo, x);
        let x = _mm_or_si128(_mm_and_si128(under, lo), _mm_andnot_si128(under, x));
        let x = _mm_add_epi32(x, set(c.bias));
        let a = _mm_sll_epi32(x, _mm_cvtsi32_si128(c.left as i32));
        let a = _mm_or_si128(a, _mm_and_si128(over, set(c.fill)));
        // Unsigned products of lanes 0, 2 and 1, 3, + 2³⁰, >> 31.
        let m = set(c.mult);
        let nudge = _mm_set1_epi64x(1 << 30);
        let even = _mm_srli_epi64(_mm_add_epi64(_mm_mul_epu32(a, m), nudge), 31);
        let odd = _mm_mul_epu32(_mm_srli_epi64(a, 32), m);
        let odd = _mm_srli_epi64(_mm_add_epi64(odd, nudge), 31);
        let low = _mm_set1_epi64x(0xffff_ffff);
        let hu = _mm_or_si128(_mm_and_si128(even, low), _mm_slli_epi64(odd, 32));
        // The signed correction 2C.
        let msign = set(c.mult >> 31);
        let corr = _mm_add_epi32(
            _mm_and_si128(_mm_srai_epi32(a, 31), m),
            _mm_and_si128(msign, a),
        );
        let h = _mm_sub_epi32(hu, _mm_add_epi32(corr, corr));
        finish(c, h)
    }

    /// AVX2 (with its SSE4.1 min / max on 128-bit lanes).
    #[target_feature(enable = "avx2")]
    pub(super) fn avx2(c: &ChannelRequant, acc: [i32; COLS]) -> [i8; COLS] {
        let x = load(acc);
        let over = _mm_cmpgt_epi32(x, _mm_set1_epi32(c.acc_hi));
        let x = _mm_max_epi32(
            _mm_min_epi32(x, _mm_set1_epi32(c.acc_hi)),
            _mm_set1_epi32(c.acc_lo),
        );
        let x = _mm_add_epi32(x, _mm_set1_epi32(c.bias));
        let a = _mm_sll_epi32(x, _mm_cvtsi32_si128(c.left as i32));
        let a = _mm_or_si128(a, _mm_and_si128(over, _mm_set1_epi32(c.fill)));
        let p = _mm256_mul_epi32(_mm256_cvtepi32_epi64(a), _mm256_set1_epi32(c.mult));
        let p = _mm256_srli_epi64(_mm256_add_epi64(p, _mm256_set1_epi64x(1 << 30)), 31);
        // The low dword of each 64-bit lane, in order.
        let idx = _mm256_setr_epi32(0, 2, 4, 6, 0, 2, 4, 6);
        let h = _mm256_castsi256_si128(_mm256_permutevar8x32_epi32(p, idx));
        finish(c, h)
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::indexing_slicing)]
mod tests {
    use super::*;
    use crate::kernels::testutil::Rng;

    /// Every available level equals the portable `apply_n` on edge and
    /// random parameters (the latter equals the reference: requant.rs).
    #[test]
    fn every_isa_equals_the_portable_stage() {
        const E: [i32; 13] = [
            i32::MIN,
            i32::MIN + 1,
            -(1 << 30),
            -65_537,
            -129,
            -1,
            0,
            1,
            127,
            65_536,
            1 << 30,
            i32::MAX - 1,
            i32::MAX,
        ];
        let mut rng = Rng::new(0x51d);
        let n = if cfg!(miri) { 200 } else { 2_000_000 };
        for i in 0..n {
            let pick = |rng: &mut Rng| match rng.next_u32() % 3 {
                0 => E[rng.range_usize(0, E.len() - 1)],
                1 => rng.range_i32(-100_000, 100_000),
                _ => rng.next_u32() as i32,
            };
            let m = if i % 3 == 0 {
                rng.range_i32(1 << 30, i32::MAX)
            } else {
                pick(&mut rng)
            };
            let (x, y) = (rng.i8(), rng.i8());
            let c = ChannelRequant::new(
                pick(&mut rng),
                m,
                rng.range_i32(-34, 34),
                rng.i8(),
                x.min(y),
                x.max(y),
            );
            let acc = [0; COLS].map(|_| pick(&mut rng));
            let want = c.apply_n(acc);
            for isa in Isa::available() {
                assert_eq!(requant_block(isa, &c, acc), want, "{isa:?} {c:?} {acc:?}");
            }
        }
    }
}
