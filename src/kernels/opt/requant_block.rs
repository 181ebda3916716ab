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
//! - AVX2: from the raw parameters (nothing decoded per block): the four
//!   accumulators widen to i64 lanes, where `acc + bias` and the left
//!   shift are exact (`|acc + bias| < 2³²`, `left ≤ 31`) and one clamp to
//!   the i32 range does both saturations (`sat32(sat32(x)·2^left) =
//!   sat32(x·2^left)`: both are monotone and saturate the same x); then
//!   one signed `vpmuldq` (it reads the low dword of each lane).
//! - Both: the zero point and the activation clamp run on i16 lanes after
//!   a saturating pack (`clamp(r + zp, lo, hi)` equals
//!   `clamp(sat16(sat16(r) + zp), lo, hi)`: the saturations are monotone
//!   and only move values that lie outside `[lo, hi]` anyway), then a
//!   saturating pack to i8.

use super::gemm_s8::COLS;
#[cfg(doc)]
use super::isa;
use super::isa::Isa;
use crate::kernels::requant::ChannelRequant;

const _: () = assert!(COLS == 4, "the SIMD output stages take 4 lanes");

/// One channel's output stage as given (`requantize(acc.saturating_add(
/// bias), mult, shift, out_zp, act_min, act_max)`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub(crate) struct Stage {
    pub bias: i32,
    pub mult: i32,
    pub shift: i32,
    pub out_zp: i8,
    pub act_min: i8,
    pub act_max: i8,
}

impl Stage {
    /// The decoded form (a few scalar operations: once per channel).
    pub(crate) fn decoded(&self) -> ChannelRequant {
        let s = self;
        ChannelRequant::new(s.bias, s.mult, s.shift, s.out_zp, s.act_min, s.act_max)
    }
}

/// The stage on one block with the SIMD of `isa` (at most
/// [`isa::detected`]); equals `ChannelRequant::apply_n`.
#[inline(always)]
pub(crate) fn requant_block(isa: Isa, st: &Stage, acc: [i32; COLS]) -> [i8; COLS] {
    #[cfg(target_arch = "x86_64")]
    #[allow(unsafe_code)]
    // `mult = i32::MIN` is the one SRDHM overflow the SIMD does not take.
    if st.mult != i32::MIN {
        // Levels above AVX2 have it too.
        if isa >= Isa::Avx2 {
            // SAFETY: `isa` is at most `isa::detected()`, which saw AVX2 in
            // cpuid (and the OS saving YMM state).
            return unsafe { x86::avx2(st, acc) };
        }
        if isa == Isa::Sse2 {
            // SAFETY: SSE2 is part of the x86_64 baseline.
            return unsafe { x86::sse2(&st.decoded(), acc) };
        }
    }
    let _ = isa;
    st.decoded().apply_n(acc)
}

/// [`requant_block`] on the first `acc.len() ≤ COLS` sums of a block
/// (the rest of the result is padding). `isa` is at most
/// [`isa::detected`]: the callers read it once per product, not per block.
#[inline(always)]
#[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))] // the x86 row conv's
pub(crate) fn requant_padded(isa: Isa, st: &Stage, acc: &[i32]) -> [i8; COLS] {
    // A fixed trip count: a copy of `acc.len()` values is a `memcpy` call.
    let a: [i32; COLS] = core::array::from_fn(|p| acc.get(p).copied().unwrap_or(0));
    requant_block(isa, st, a)
}

/// [`requant_padded`] written to `out` (`out.len() == acc.len()`).
#[inline(always)]
#[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))] // the x86 row conv's
pub(crate) fn requant_into(isa: Isa, st: &Stage, acc: &[i32], out: &mut [i8]) {
    store_into(&requant_padded(isa, st, acc), out);
}

/// The first `out.len() ≤ COLS` values of `q` to `out`.
#[inline(always)]
pub(crate) fn store_into(q: &[i8; COLS], out: &mut [i8]) {
    match <&mut [i8; COLS]>::try_from(&mut *out) {
        Ok(o) => *o = *q,
        // A short last block, element by element.
        Err(_) => {
            for (o, &q) in out.iter_mut().zip(q) {
                *o = q;
            }
        }
    }
}

/// The stage on 8 accumulators: AVX2 ([`Lanes8`]) where `isa` has it
/// (and `mult != i32::MIN`), else two [`requant_block`]s. Equals
/// `ChannelRequant::apply_n`.
// Offered to the gemm's output stage (issue 6); the row conv uses
// `Lanes8` directly.
#[cfg_attr(not(test), allow(dead_code))]
#[inline(always)]
pub(crate) fn requant8(isa: Isa, st: &Stage, acc: [i32; 8]) -> [i8; 8] {
    #[cfg(target_arch = "x86_64")]
    #[allow(unsafe_code)]
    if isa >= Isa::Avx2 {
        // SAFETY: `isa` is at most `isa::detected()`, which saw AVX2 in
        // cpuid (and the OS saving YMM state).
        if let Some(q) = unsafe { x86::avx2_8(&st.decoded(), acc) } {
            return q;
        }
    }
    let (a, b) = (
        [acc[0], acc[1], acc[2], acc[3]],
        [acc[4], acc[5], acc[6], acc[7]],
    );
    let (a, b) = (requant_block(isa, st, a), requant_block(isa, st, b));
    [a[0], a[1], a[2], a[3], b[0], b[1], b[2], b[3]]
}

/// The stages of channels `o` and `o + 1` on their sums of one block, as
/// the 8 bytes `[q0[0], q1[0], q0[1], q1[1], ..]` (per column, the pair:
/// a `[rows][n]` linear output's two adjacent bytes): AVX2 in one 8-lane
/// pass where `isa` has it (and neither `mult` is `i32::MIN`), else two
/// [`requant_block`]s. Equals `ChannelRequant::apply_n` per channel.
#[inline(always)]
pub(crate) fn requant_pair(isa: Isa, st: &[Stage; 2], acc: &[[i32; COLS]; 2]) -> [[i8; 2]; COLS] {
    #[cfg(target_arch = "x86_64")]
    #[allow(unsafe_code)]
    if isa >= Isa::Avx2 && st[0].mult != i32::MIN && st[1].mult != i32::MIN {
        // SAFETY: `isa` is at most `isa::detected()`, which saw AVX2 in
        // cpuid (and the OS saving YMM state).
        let b = unsafe { x86::avx2_pair(st, acc) }.to_le_bytes();
        return core::array::from_fn(|p| [b[2 * p] as i8, b[2 * p + 1] as i8]);
    }
    let (a, b) = (
        requant_block(isa, &st[0], acc[0]),
        requant_block(isa, &st[1], acc[1]),
    );
    core::array::from_fn(|p| [a[p], b[p]])
}

/// [`requant_pair`] by channel: `[q0, q1]` (for channel-major outputs).
#[inline(always)]
pub(crate) fn requant_pair_chans(
    isa: Isa,
    st: &[Stage; 2],
    acc: &[[i32; COLS]; 2],
) -> [[i8; COLS]; 2] {
    let q = requant_pair(isa, st, acc);
    [q.map(|v| v[0]), q.map(|v| v[1])]
}

/// Most channel pairs a [`PairTable`] holds (128 channels: the encoder
/// convs, the FFN; 24 KiB of stack).
#[cfg(target_arch = "x86_64")]
const TABLE_PAIRS: usize = 64;

/// A product's pair stages decoded once into AVX2 lanes (x86_64, `isa ≥
/// AVX2`, at most 2 · [`TABLE_PAIRS`] channels; otherwise empty), for
/// products whose many blocks repeat them (a conv: one block per 4
/// pixels; a linear over many rows). [`PairTable::apply`] equals
/// [`requant_pair_chans`], [`PairTable::apply_rows`] [`requant_pair`].
pub(crate) struct PairTable {
    #[cfg(target_arch = "x86_64")]
    lanes: [Option<x86::Lanes8>; TABLE_PAIRS],
}

impl PairTable {
    /// The stages `stage(o)` of channels `o < n_out`.
    #[inline(always)]
    pub(crate) fn new(isa: Isa, n_out: usize, stage: impl Fn(usize) -> Stage) -> Self {
        // (`Isa::Portable` gives an empty table.)
        let _ = (isa, n_out, &stage);
        #[cfg(target_arch = "x86_64")]
        {
            let mut lanes = [None; TABLE_PAIRS];
            if isa >= Isa::Avx2 && n_out <= 2 * TABLE_PAIRS {
                for (k, l) in lanes.iter_mut().enumerate().take(n_out.div_ceil(2)) {
                    let (a, b) = (stage(2 * k).decoded(), stage(2 * k + 1).decoded());
                    // SAFETY: `isa` is at most `isa::detected()`, which saw
                    // AVX2 in cpuid (and the OS saving YMM state).
                    #[allow(unsafe_code)]
                    {
                        *l = unsafe { x86::Lanes8::pair(&a, &b) };
                    }
                }
            }
            Self { lanes }
        }
        #[cfg(not(target_arch = "x86_64"))]
        Self {}
    }

    /// Channels `o` (even), `o + 1` on their block sums: from the table,
    /// else [`requant_pair_chans`] of `stage()`.
    #[inline(always)]
    pub(crate) fn apply(
        &self,
        isa: Isa,
        o: usize,
        stage: impl FnOnce() -> [Stage; 2],
        acc: &[[i32; COLS]; 2],
    ) -> [[i8; COLS]; 2] {
        #[cfg(not(target_arch = "x86_64"))]
        let _ = o;
        #[cfg(target_arch = "x86_64")]
        if let Some(Some(l)) = self.lanes.get(o / 2) {
            // SAFETY: entries exist only when `new` saw `isa ≥ AVX2`.
            #[allow(unsafe_code)]
            return unsafe { l.apply(acc) };
        }
        requant_pair_chans(isa, &stage(), acc)
    }

    /// [`Self::apply`] in [`requant_pair`]'s order (per column, the pair).
    #[inline(always)]
    pub(crate) fn apply_rows(
        &self,
        isa: Isa,
        o: usize,
        stage: impl FnOnce() -> [Stage; 2],
        acc: &[[i32; COLS]; 2],
    ) -> [[i8; 2]; COLS] {
        #[cfg(not(target_arch = "x86_64"))]
        let _ = o;
        #[cfg(target_arch = "x86_64")]
        if let Some(Some(l)) = self.lanes.get(o / 2) {
            // SAFETY: entries exist only when `new` saw `isa ≥ AVX2`.
            #[allow(unsafe_code)]
            return unsafe { l.apply_rows(acc) };
        }
        requant_pair(isa, &stage(), acc)
    }
}

#[cfg(target_arch = "x86_64")]
pub(crate) use x86::Lanes8;

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::{ChannelRequant, Stage, COLS};
    use core::arch::x86_64::{
        __m128i, _mm256_add_epi64, _mm256_blendv_epi8, _mm256_castsi256_si128, _mm256_cmpgt_epi64,
        _mm256_cvtepi32_epi64, _mm256_extracti128_si256, _mm256_mul_epi32,
        _mm256_permutevar8x32_epi32, _mm256_set1_epi64x, _mm256_set_m128i, _mm256_setr_epi32,
        _mm256_sll_epi64, _mm256_sllv_epi32, _mm256_srav_epi32, _mm256_srli_epi64, _mm_add_epi32,
        _mm_add_epi64, _mm_adds_epi16, _mm_and_si128, _mm_andnot_si128, _mm_cmpgt_epi32,
        _mm_cvtsi128_si32, _mm_cvtsi128_si64, _mm_cvtsi32_si128, _mm_max_epi16, _mm_min_epi16,
        _mm_mul_epu32, _mm_or_si128, _mm_packs_epi16, _mm_packs_epi32, _mm_set1_epi16,
        _mm_set1_epi32, _mm_set1_epi64x, _mm_setr_epi32, _mm_sll_epi32, _mm_slli_epi64,
        _mm_sra_epi32, _mm_srai_epi32, _mm_srli_epi64, _mm_sub_epi32, _mm_unpacklo_epi8,
    };
    use core::arch::x86_64::{
        __m256i, _mm256_add_epi32, _mm256_adds_epi16, _mm256_and_si256, _mm256_blend_epi32,
        _mm256_cmpgt_epi32, _mm256_loadu_si256, _mm256_max_epi16, _mm256_max_epi32,
        _mm256_min_epi16, _mm256_min_epi32, _mm256_or_si256, _mm256_packs_epi16,
        _mm256_packs_epi32, _mm256_set1_epi32, _mm256_slli_epi64, _mm256_srai_epi32,
        _mm256_sub_epi32, _mm_storel_epi64,
    };

    #[inline]
    #[target_feature(enable = "sse2")]
    fn load(acc: [i32; COLS]) -> __m128i {
        _mm_setr_epi32(acc[0], acc[1], acc[2], acc[3])
    }

    /// `(h >> right) + round`, the zero point, the clamps and the i8 pack
    /// (shared by both levels; SSE2 only). `mask` is `2^right − 1`.
    #[inline]
    #[target_feature(enable = "sse2")]
    fn finish(h: __m128i, right: i32, mask: i32, zp: i8, lo: i8, hi: i8) -> [i8; COLS] {
        let q = _mm_sra_epi32(h, _mm_cvtsi32_si128(right));
        let rem = _mm_and_si128(h, _mm_set1_epi32(mask));
        let thr = _mm_sub_epi32(_mm_set1_epi32(mask >> 1), _mm_srai_epi32(h, 31));
        // `cmpgt` is −1 where the remainder rounds up.
        let r = _mm_sub_epi32(q, _mm_cmpgt_epi32(rem, thr));
        let v = _mm_adds_epi16(_mm_packs_epi32(r, r), _mm_set1_epi16(zp.into()));
        let v = _mm_min_epi16(
            _mm_max_epi16(v, _mm_set1_epi16(lo.into())),
            _mm_set1_epi16(hi.into()),
        );
        _mm_cvtsi128_si32(_mm_packs_epi16(v, v))
            .to_le_bytes()
            .map(|b| b as i8)
    }

    /// Baseline x86_64. (`#[inline]`: callers compiled for the same
    /// features, e.g. a gemm loop built for AVX2, inline it.)
    #[inline]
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
        // i8 bounds: `c.lo + c.zp` is `act_min`.
        let (zp, lo, hi) = (c.zp, c.lo + c.zp, c.hi + c.zp);
        finish(h, c.right as i32, c.mask, zp as i8, lo as i8, hi as i8)
    }

    /// AVX2, from the raw parameters.
    #[inline]
    #[target_feature(enable = "avx2")]
    pub(super) fn avx2(st: &Stage, acc: [i32; COLS]) -> [i8; COLS] {
        let sh = st.shift.clamp(-31, 31);
        let (left, right) = (sh.max(0), (-sh).max(0));
        let x = _mm256_cvtepi32_epi64(load(acc));
        let x = _mm256_add_epi64(x, _mm256_set1_epi64x(st.bias.into()));
        let x = _mm256_sll_epi64(x, _mm_cvtsi32_si128(left));
        let (max, min) = (
            _mm256_set1_epi64x(i32::MAX.into()),
            _mm256_set1_epi64x(i32::MIN.into()),
        );
        let x = _mm256_blendv_epi8(x, max, _mm256_cmpgt_epi64(x, max));
        let x = _mm256_blendv_epi8(x, min, _mm256_cmpgt_epi64(min, x));
        let p = _mm256_mul_epi32(x, _mm256_set1_epi64x(st.mult.into()));
        let p = _mm256_srli_epi64(_mm256_add_epi64(p, _mm256_set1_epi64x(1 << 30)), 31);
        // The low dword of each 64-bit lane, in order.
        let idx = _mm256_setr_epi32(0, 2, 4, 6, 0, 2, 4, 6);
        let h = _mm256_castsi256_si128(_mm256_permutevar8x32_epi32(p, idx));
        let mask = ((1u32 << right) - 1) as i32;
        finish(h, right, mask, st.out_zp, st.act_min, st.act_max)
    }

    /// [`super::requant_pair`] on AVX2, from the raw parameters: each
    /// channel's 4 sums widened to i64 as in [`avx2`] (one vector per
    /// channel), the products' results joined interleaved (channel 0's in
    /// the low dwords, channel 1's in the high ones, as `Lanes8::scale`
    /// joins even and odd lanes), then one rounding divide, zero point,
    /// clamp and pack on all 8 with per-lane (alternating) constants: the
    /// bytes come out in column order, the pair adjacent.
    #[inline]
    #[target_feature(enable = "avx2")]
    pub(super) fn avx2_pair(st: &[Stage; 2], acc: &[[i32; COLS]; 2]) -> u64 {
        let (max, min) = (
            _mm256_set1_epi64x(i32::MAX.into()),
            _mm256_set1_epi64x(i32::MIN.into()),
        );
        let nudge = _mm256_set1_epi64x(1 << 30);
        // `p + 2³⁰` of one channel (shifts clamped as the reference does).
        let product = |st: &Stage, acc: [i32; COLS]| {
            let left = st.shift.clamp(-31, 31).max(0);
            let x = _mm256_cvtepi32_epi64(load(acc));
            let x = _mm256_add_epi64(x, _mm256_set1_epi64x(st.bias.into()));
            let x = _mm256_sll_epi64(x, _mm_cvtsi32_si128(left));
            let x = _mm256_blendv_epi8(x, max, _mm256_cmpgt_epi64(x, max));
            let x = _mm256_blendv_epi8(x, min, _mm256_cmpgt_epi64(min, x));
            let p = _mm256_mul_epi32(x, _mm256_set1_epi64x(st.mult.into()));
            _mm256_add_epi64(p, nudge)
        };
        let p0 = _mm256_srli_epi64(product(&st[0], acc[0]), 31);
        let p1 = _mm256_slli_epi64(product(&st[1], acc[1]), 1);
        // Dwords [h0[0], h1[0], h0[1], h1[1] | h0[2], h1[2], h0[3], h1[3]].
        let h = _mm256_blend_epi32(p0, p1, 0b1010_1010);
        // Per-lane constants, channel 0's in the even dwords (i16 words).
        let pair32 = |a: i32, b: i32| _mm256_set1_epi64x(two32(a, b));
        let pair16 = |a: i8, b: i8| _mm256_set1_epi32(two16(a, b));
        let (s0, s1) = (&st[0], &st[1]);
        let right = |s: &Stage| (-s.shift.clamp(-31, 31)).max(0);
        let mask = |s: &Stage| ((1u32 << right(s)) - 1) as i32;
        let q = _mm256_srav_epi32(h, pair32(right(s0), right(s1)));
        let rem = _mm256_and_si256(h, pair32(mask(s0), mask(s1)));
        let half = pair32(mask(s0) >> 1, mask(s1) >> 1);
        let thr = _mm256_sub_epi32(half, _mm256_srai_epi32(h, 31));
        // `cmpgt` is −1 where the remainder rounds up.
        let r = _mm256_sub_epi32(q, _mm256_cmpgt_epi32(rem, thr));
        // i16 [r0 r1 r2 r3, twice | r4 .. r7, twice] (in-lane pack).
        let v = _mm256_packs_epi32(r, r);
        let v = _mm256_adds_epi16(v, pair16(s0.out_zp, s1.out_zp));
        let v = _mm256_max_epi16(v, pair16(s0.act_min, s1.act_min));
        let v = _mm256_min_epi16(v, pair16(s0.act_max, s1.act_max));
        let b = _mm256_packs_epi16(v, v);
        let lo = _mm256_castsi256_si128(b);
        let hi = _mm256_extracti128_si256(b, 1);
        let (lo, hi) = (_mm_cvtsi128_si32(lo) as u32, _mm_cvtsi128_si32(hi) as u32);
        u64::from(hi) << 32 | u64::from(lo)
    }

    /// `a` in the low dword, `b` in the high one.
    #[inline(always)]
    fn two32(a: i32, b: i32) -> i64 {
        (u64::from(b as u32) << 32 | u64::from(a as u32)) as i64
    }

    /// `a` (as i16) in the low word, `b` in the high one.
    #[inline(always)]
    fn two16(a: i8, b: i8) -> i32 {
        (u32::from(i16::from(b) as u16) << 16 | u32::from(i16::from(a) as u16)) as i32
    }

    impl Lanes8 {
        /// Both channels' outputs, packed: channel 0's 4 bytes in the low
        /// dword of the first vector, channel 1's in that of the second.
        #[inline]
        #[target_feature(enable = "avx2")]
        fn bytes(&self, acc: &[[i32; COLS]; 2]) -> (__m128i, __m128i) {
            // SAFETY: `acc` is 32 readable bytes (unaligned load).
            #[allow(unsafe_code)]
            let x = unsafe { _mm256_loadu_si256(acc.as_ptr().cast()) };
            let r = self.scale(x);
            // i16 [r0..4, twice | r4..8, twice], then bytes.
            let v = _mm256_adds_epi16(_mm256_packs_epi32(r, r), self.zp);
            let v = _mm256_min_epi16(_mm256_max_epi16(v, self.lo), self.hi);
            let b = _mm256_packs_epi16(v, v);
            (_mm256_castsi256_si128(b), _mm256_extracti128_si256(b, 1))
        }

        /// Both channels' outputs ([`super::requant_pair_chans`]).
        #[inline]
        #[target_feature(enable = "avx2")]
        pub(crate) fn apply(&self, acc: &[[i32; COLS]; 2]) -> [[i8; COLS]; 2] {
            let (lo, hi) = self.bytes(acc);
            let (lo, hi) = (_mm_cvtsi128_si32(lo), _mm_cvtsi128_si32(hi));
            [lo, hi].map(|v| v.to_le_bytes().map(|b| b as i8))
        }

        /// Both channels' outputs interleaved ([`super::requant_pair`]).
        #[inline]
        #[target_feature(enable = "avx2")]
        pub(crate) fn apply_rows(&self, acc: &[[i32; COLS]; 2]) -> [[i8; 2]; COLS] {
            let (lo, hi) = self.bytes(acc);
            let b = _mm_cvtsi128_si64(_mm_unpacklo_epi8(lo, hi)).to_le_bytes();
            core::array::from_fn(|p| [b[2 * p] as i8, b[2 * p + 1] as i8])
        }
    }

    /// One channel's stage broadcast to 8 i32 lanes, for AVX2 loops that
    /// build it once per channel and keep it in registers: the decoded
    /// steps of [`ChannelRequant`] (clamp, bias, shift, one 32-bit
    /// product per lane) instead of [`avx2`]'s widening to i64. SRDHM on
    /// 8 lanes: `vpmuldq` of the even lanes and of the odd ones moved
    /// down; `(p + 2³⁰) >> 31` (logical: the result fits i32) leaves an
    /// even lane's result in its low dword, `(p + 2³⁰) << 1` an odd lane's
    /// in its high dword (the same bits 31..62), so one blend joins them.
    #[derive(Clone, Copy)]
    pub(crate) struct Lanes8 {
        acc_lo: __m256i,
        acc_hi: __m256i,
        bias: __m256i,
        fill: __m256i,
        mult: __m256i,
        mask: __m256i,
        half: __m256i,
        /// Shift counts, per lane.
        left: __m256i,
        right: __m256i,
        /// i16 lanes: the zero point and the i8 bounds.
        zp: __m256i,
        lo: __m256i,
        hi: __m256i,
    }

    impl Lanes8 {
        /// `None` for a `mult == i32::MIN` channel (the SRDHM overflow the
        /// lanes do not take: the caller uses `ChannelRequant::apply_n`).
        #[inline]
        #[target_feature(enable = "avx2")]
        pub(crate) fn new(c: &ChannelRequant) -> Option<Self> {
            Self::pair(c, c)
        }

        /// Channel `a`'s stage in the low 4 lanes, `b`'s in the high ones
        /// (also of the i16 constants: [`Self::pack16`]'s packs keep each
        /// 128-bit half); `None` if either is a `reference` channel.
        #[inline]
        #[target_feature(enable = "avx2")]
        pub(crate) fn pair(a: &ChannelRequant, b: &ChannelRequant) -> Option<Self> {
            if a.reference || b.reference {
                return None;
            }
            let two = |f: &dyn Fn(&ChannelRequant) -> i32| {
                _mm256_set_m128i(_mm_set1_epi32(f(b)), _mm_set1_epi32(f(a)))
            };
            let two16 = |f: &dyn Fn(&ChannelRequant) -> i32| {
                _mm256_set_m128i(_mm_set1_epi16(f(b) as i16), _mm_set1_epi16(f(a) as i16))
            };
            Some(Self {
                acc_lo: two(&|c| c.acc_lo),
                acc_hi: two(&|c| c.acc_hi),
                bias: two(&|c| c.bias),
                fill: two(&|c| c.fill),
                mult: two(&|c| c.mult),
                mask: two(&|c| c.mask),
                half: two(&|c| c.half),
                left: two(&|c| c.left as i32),
                right: two(&|c| c.right as i32),
                // `c.lo + c.zp` is `act_min`, in i8.
                zp: two16(&|c| c.zp),
                lo: two16(&|c| c.lo + c.zp),
                hi: two16(&|c| c.hi + c.zp),
            })
        }

        /// The divided value `r` of 8 accumulators (i32 lanes; the zero
        /// point and clamps are [`Self::pack16`]'s).
        #[inline]
        #[target_feature(enable = "avx2")]
        pub(crate) fn scale(&self, x: __m256i) -> __m256i {
            let over = _mm256_cmpgt_epi32(x, self.acc_hi);
            let x = _mm256_min_epi32(_mm256_max_epi32(x, self.acc_lo), self.acc_hi);
            let x = _mm256_add_epi32(x, self.bias);
            let a = _mm256_sllv_epi32(x, self.left);
            let a = _mm256_or_si256(a, _mm256_and_si256(over, self.fill));
            let nudge = _mm256_set1_epi64x(1 << 30);
            let even = _mm256_mul_epi32(a, self.mult);
            let odd = _mm256_mul_epi32(_mm256_srli_epi64(a, 32), self.mult);
            let even = _mm256_srli_epi64(_mm256_add_epi64(even, nudge), 31);
            let odd = _mm256_slli_epi64(_mm256_add_epi64(odd, nudge), 1);
            let h = _mm256_blend_epi32(even, odd, 0b1010_1010);
            // Rounding divide: `cmpgt` is −1 where the remainder rounds up.
            let q = _mm256_srav_epi32(h, self.right);
            let rem = _mm256_and_si256(h, self.mask);
            let thr = _mm256_sub_epi32(self.half, _mm256_srai_epi32(h, 31));
            _mm256_sub_epi32(q, _mm256_cmpgt_epi32(rem, thr))
        }

        /// Zero point, clamps and i8 pack of two [`Self::scale`] results:
        /// `r0`'s 8 lanes then `r1`'s (on saturated i16 lanes, as in
        /// [`finish`]).
        #[inline]
        #[target_feature(enable = "avx2")]
        pub(crate) fn pack16(&self, r0: __m256i, r1: __m256i) -> __m128i {
            // In-lane packs: i16 [r0 0..4, r1 0..4 | r0 4..8, r1 4..8].
            let v = _mm256_adds_epi16(_mm256_packs_epi32(r0, r1), self.zp);
            let v = _mm256_min_epi16(_mm256_max_epi16(v, self.lo), self.hi);
            // Bytes: dwords [r0 0..4, r1 0..4, .., .. | r0 4..8, r1 4..8, ..].
            let b = _mm256_packs_epi16(v, v);
            let idx = _mm256_setr_epi32(0, 4, 1, 5, 0, 4, 1, 5);
            _mm256_castsi256_si128(_mm256_permutevar8x32_epi32(b, idx))
        }
    }

    /// 16 accumulators by two [`Lanes8::scale`]s and one
    /// [`Lanes8::pack16`] (the tests' check of the pack's lane order).
    #[cfg(test)]
    #[target_feature(enable = "avx2")]
    pub(super) fn avx2_16(c: &ChannelRequant, acc: [i32; 16]) -> Option<[i8; 16]> {
        let l = Lanes8::new(c)?;
        // SAFETY: `acc` is 64 readable bytes, `out` 16 writable ones.
        #[allow(unsafe_code)]
        unsafe {
            let x0 = _mm256_loadu_si256(acc.as_ptr().cast());
            let x1 = _mm256_loadu_si256(acc.as_ptr().add(8).cast());
            let mut out = [0i8; 16];
            let q = l.pack16(l.scale(x0), l.scale(x1));
            core::arch::x86_64::_mm_storeu_si128(out.as_mut_ptr().cast(), q);
            Some(out)
        }
    }

    /// [`super::requant8`] with [`Lanes8`] (`None`: a `reference` channel).
    #[inline]
    #[target_feature(enable = "avx2")]
    pub(super) fn avx2_8(c: &ChannelRequant, acc: [i32; 8]) -> Option<[i8; 8]> {
        let l = Lanes8::new(c)?;
        // SAFETY: `acc` is 32 readable bytes (unaligned load).
        #[allow(unsafe_code)]
        let x = unsafe { _mm256_loadu_si256(acc.as_ptr().cast()) };
        let r = l.scale(x);
        let mut out = [0i8; 8];
        // SAFETY: `out` is 8 writable bytes.
        #[allow(unsafe_code)]
        unsafe {
            _mm_storel_epi64(out.as_mut_ptr().cast(), l.pack16(r, r))
        };
        Some(out)
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::indexing_slicing)]
mod tests {
    use super::*;
    use crate::kernels::testutil::Rng;

    /// Every available level equals the portable `apply_n` on edge and
    /// random parameters (the latter equals the reference: requant.rs).
    /// Values at the steps' boundaries: the i32 extremes, ±2³⁰, small.
    const E: [i32; 15] = [
        i32::MIN,
        i32::MIN + 1,
        -(1 << 30) - 1,
        -(1 << 30),
        -65_537,
        -129,
        -1,
        0,
        1,
        2,
        127,
        65_536,
        1 << 30,
        i32::MAX - 1,
        i32::MAX,
    ];

    /// An edge value, a value in `±small` or any i32, a third each.
    fn pick(rng: &mut Rng, small: i32) -> i32 {
        match rng.next_u32() % 3 {
            0 => E[rng.range_usize(0, E.len() - 1)],
            1 => rng.range_i32(-small, small),
            _ => rng.next_u32() as i32,
        }
    }

    #[test]
    fn every_isa_equals_the_portable_stage() {
        let mut rng = Rng::new(0x51d);
        let n = if cfg!(miri) { 200 } else { 2_000_000 };
        for i in 0..n {
            let pick = |rng: &mut Rng| pick(rng, 100_000);
            let m = if i % 3 == 0 {
                rng.range_i32(1 << 30, i32::MAX)
            } else {
                pick(&mut rng)
            };
            let (x, y) = (rng.i8(), rng.i8());
            let st = Stage {
                bias: pick(&mut rng),
                mult: m,
                shift: rng.range_i32(-34, 34),
                out_zp: rng.i8(),
                act_min: x.min(y),
                act_max: x.max(y),
            };
            let acc = [0; COLS].map(|_| pick(&mut rng));
            let want = st.decoded().apply_n(acc);
            for isa in Isa::available() {
                assert_eq!(requant_block(isa, &st, acc), want, "{isa:?} {st:?} {acc:?}");
            }
        }
    }

    /// The 8-lane stage equals the reference [`requantize`] (after the
    /// saturating bias add) lane by lane at every level: every shift
    /// −31..=31 (and the clamped ±32..34), multipliers at the edges
    /// (`i32::MIN` included, which the SIMD hands to the portable stage),
    /// saturating accumulators and biases, every zero point kind and
    /// activation range; on AVX2 also 16 lanes through one `pack16`
    /// (its lane order).
    #[test]
    fn requant8_equals_requantize_lane_by_lane() {
        use crate::kernels::requant::requantize;
        let mut rng = Rng::new(0x8a4e);
        let n: i32 = if cfg!(miri) { 300 } else { 400_000 };
        for i in 0..n {
            // ±600 000: the row conv's sums (18 taps · 255 · 128 < 2²⁰).
            let pick = |rng: &mut Rng| pick(rng, 600_000);
            let mult = match i % 4 {
                0 => rng.range_i32(1 << 30, i32::MAX),
                1 => E[rng.range_usize(0, E.len() - 1)],
                _ => pick(&mut rng),
            };
            let (x, y) = (rng.i8(), rng.i8());
            let st = Stage {
                bias: pick(&mut rng),
                mult,
                // Every shift, each ~6000 times; a few out of range.
                shift: if i % 50 == 0 {
                    rng.range_i32(-34, 34)
                } else {
                    i % 63 - 31
                },
                out_zp: rng.i8(),
                act_min: x.min(y),
                act_max: x.max(y),
            };
            let acc: [i32; 16] = core::array::from_fn(|_| pick(&mut rng));
            let want: [i8; 16] = acc.map(|a| {
                let (s, m) = (st, st.mult);
                requantize(
                    a.saturating_add(s.bias),
                    m,
                    s.shift,
                    s.out_zp,
                    s.act_min,
                    s.act_max,
                )
            });
            let lo8: [i32; 8] = core::array::from_fn(|j| acc[j]);
            for isa in Isa::available() {
                let got = requant8(isa, &st, lo8);
                assert_eq!(got[..], want[..8], "{isa:?} {st:?} {lo8:?}");
            }
            #[cfg(target_arch = "x86_64")]
            if crate::kernels::opt::isa::detected() >= Isa::Avx2 {
                // SAFETY: the CPU has AVX2 (cpuid, above).
                #[allow(unsafe_code)]
                let got = unsafe { x86::avx2_16(&st.decoded(), acc) };
                match got {
                    Some(q) => assert_eq!(q, want, "{st:?} {acc:?}"),
                    None => assert_eq!(st.mult, i32::MIN),
                }
            }
        }
    }

    /// The pair stage equals the reference [`requantize`] lane by lane at
    /// every level, both output orders: two channels that differ in every
    /// parameter (bias, multiplier, shift, zero point, activation range),
    /// every shift −31..=31 on each side (and the clamped ±32..34),
    /// `mult = i32::MIN` on either or both (the two-block fallback),
    /// saturating accumulators and biases.
    #[test]
    fn requant_pair_equals_requantize_lane_by_lane() {
        use crate::kernels::requant::requantize;
        let mut rng = Rng::new(0x9a17);
        let n: i32 = if cfg!(miri) { 300 } else { 400_000 };
        for i in 0..n {
            let pick = |rng: &mut Rng| pick(rng, 1 << 30);
            let stage = |rng: &mut Rng, k: i32| {
                let (x, y) = (rng.i8(), rng.i8());
                Stage {
                    bias: pick(rng),
                    mult: match (i + k) % 5 {
                        0 => rng.range_i32(1 << 30, i32::MAX),
                        1 => E[rng.range_usize(0, E.len() - 1)],
                        _ if i % 97 == k => i32::MIN,
                        _ => pick(rng),
                    },
                    shift: if i % 50 == 0 {
                        rng.range_i32(-34, 34)
                    } else {
                        // Both sides through every shift, not in step.
                        (i / (1 + 62 * k)) % 63 - 31
                    },
                    out_zp: rng.i8(),
                    act_min: x.min(y),
                    act_max: x.max(y),
                }
            };
            let st = [stage(&mut rng, 0), stage(&mut rng, 1)];
            let acc: [[i32; COLS]; 2] = [0; 2].map(|_| [0; COLS].map(|_| pick(&mut rng)));
            let want: [[i8; COLS]; 2] = core::array::from_fn(|c| {
                let s = st[c];
                acc[c].map(|a| {
                    let a = a.saturating_add(s.bias);
                    requantize(a, s.mult, s.shift, s.out_zp, s.act_min, s.act_max)
                })
            });
            for isa in Isa::available() {
                let got = requant_pair(isa, &st, &acc);
                let rows: [[i8; 2]; COLS] = core::array::from_fn(|p| [want[0][p], want[1][p]]);
                assert_eq!(got, rows, "{isa:?} {st:?} {acc:?}");
                assert_eq!(requant_pair_chans(isa, &st, &acc), want, "{isa:?}");
                // The table (pair 1 of 2: an odd product's dropped twin
                // beside it), and its fallback for an out-of-range pair.
                let table = PairTable::new(isa, 3, |o| st[(o + 1) % 2]);
                let swap = [st[1], st[0]];
                let got = table.apply(isa, 0, || swap, &[acc[1], acc[0]]);
                assert_eq!(got, [want[1], want[0]], "{isa:?} table");
                let rows_swapped: [[i8; 2]; COLS] =
                    core::array::from_fn(|p| [want[1][p], want[0][p]]);
                let got = table.apply_rows(isa, 0, || swap, &[acc[1], acc[0]]);
                assert_eq!(got, rows_swapped, "{isa:?} table rows");
                assert_eq!(table.apply(isa, 200, || st, &acc), want, "{isa:?}");
                assert_eq!(table.apply_rows(isa, 200, || st, &acc), rows, "{isa:?}");
            }
        }
    }
}
