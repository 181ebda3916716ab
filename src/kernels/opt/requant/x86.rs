//! The x86_64 (SSE2 / AVX2) code of [`super`]: compiled only on x86_64,
//! entered only through `super`'s dispatch (the level at most
//! `isa::machine()`).
use super::{ChannelRequant, Stage, COLS};
use core::arch::x86_64::{
    __m128i, _mm256_add_epi64, _mm256_blendv_epi8, _mm256_castsi256_si128, _mm256_cmpgt_epi64,
    _mm256_cvtepi32_epi64, _mm256_mul_epi32, _mm256_permutevar8x32_epi32, _mm256_set1_epi64x,
    _mm256_setr_epi32, _mm256_sll_epi64, _mm256_srli_epi64, _mm_add_epi32, _mm_add_epi64,
    _mm_adds_epi16, _mm_and_si128, _mm_andnot_si128, _mm_cmpgt_epi32, _mm_cvtsi128_si32,
    _mm_cvtsi32_si128, _mm_max_epi16, _mm_min_epi16, _mm_mul_epu32, _mm_or_si128, _mm_packs_epi16,
    _mm_packs_epi32, _mm_set1_epi16, _mm_set1_epi32, _mm_set1_epi64x, _mm_setr_epi32,
    _mm_sll_epi32, _mm_slli_epi64, _mm_sra_epi32, _mm_srai_epi32, _mm_srli_epi64, _mm_sub_epi32,
};
use core::arch::x86_64::{
    __m256i, _mm256_add_epi32, _mm256_adds_epi16, _mm256_and_si256, _mm256_blend_epi32,
    _mm256_cmpgt_epi32, _mm256_loadu_si256, _mm256_max_epi16, _mm256_max_epi32, _mm256_min_epi16,
    _mm256_min_epi32, _mm256_or_si256, _mm256_packs_epi16, _mm256_packs_epi32, _mm256_set1_epi16,
    _mm256_set1_epi32, _mm256_sll_epi32, _mm256_slli_epi64, _mm256_sra_epi32, _mm256_srai_epi32,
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
    /// Shift counts (low quadword).
    left: __m128i,
    right: __m128i,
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
        if c.reference {
            return None;
        }
        let set = _mm256_set1_epi32;
        let set16 = |v: i32| _mm256_set1_epi16(v as i16);
        Some(Self {
            acc_lo: set(c.acc_lo),
            acc_hi: set(c.acc_hi),
            bias: set(c.bias),
            fill: set(c.fill),
            mult: set(c.mult),
            mask: set(c.mask),
            half: set(c.half),
            left: _mm_cvtsi32_si128(c.left as i32),
            right: _mm_cvtsi32_si128(c.right as i32),
            // `c.lo + c.zp` is `act_min`, in i8.
            zp: set16(c.zp),
            lo: set16(c.lo + c.zp),
            hi: set16(c.hi + c.zp),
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
        let a = _mm256_sll_epi32(x, self.left);
        let a = _mm256_or_si256(a, _mm256_and_si256(over, self.fill));
        let nudge = _mm256_set1_epi64x(1 << 30);
        let even = _mm256_mul_epi32(a, self.mult);
        let odd = _mm256_mul_epi32(_mm256_srli_epi64(a, 32), self.mult);
        let even = _mm256_srli_epi64(_mm256_add_epi64(even, nudge), 31);
        let odd = _mm256_slli_epi64(_mm256_add_epi64(odd, nudge), 1);
        let h = _mm256_blend_epi32(even, odd, 0b1010_1010);
        // Rounding divide: `cmpgt` is −1 where the remainder rounds up.
        let q = _mm256_sra_epi32(h, self.right);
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
/// [`Lanes8::pack16`] (`None`: a `reference` channel).
#[inline]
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
