//! The x86_64 (SSE2 / AVX2) code of [`super`]: compiled only on x86_64,
//! entered only through `super`'s dispatch (the level at most
//! `isa::machine()`).
#![allow(unsafe_code)]

use crate::kernels::activation::softmax_row_by;
use core::arch::x86_64::{
    __m128, __m256, _mm256_add_epi32, _mm256_add_ps, _mm256_and_ps, _mm256_and_si256,
    _mm256_andnot_si256, _mm256_blendv_ps, _mm256_castps256_ps128, _mm256_castps_si256,
    _mm256_castsi256_ps, _mm256_cmpgt_epi32, _mm256_cvtepi32_ps, _mm256_cvttps_epi32,
    _mm256_div_ps, _mm256_extractf128_ps, _mm256_loadu_ps, _mm256_mul_ps, _mm256_or_ps,
    _mm256_or_si256, _mm256_set1_epi32, _mm256_set1_ps, _mm256_setzero_ps, _mm256_setzero_si256,
    _mm256_shuffle_ps, _mm256_slli_epi32, _mm256_srai_epi32, _mm256_storeu_ps, _mm256_sub_epi32,
    _mm256_sub_ps, _mm256_unpackhi_ps, _mm256_unpacklo_ps, _mm_add_ps, _mm_setzero_ps,
    _mm_storeu_ps,
};

// libm's constants (expf.rs), as bits.
const LN2_HI: f32 = f32::from_bits(0x3f31_7200);
const LN2_LO: f32 = f32::from_bits(0x35bf_be8e);
const INV_LN2: f32 = f32::from_bits(0x3fb8_aa3b);
const P1: f32 = f32::from_bits(0x3e2a_aa8f);
const P2: f32 = f32::from_bits(0xbb35_5215);

/// [`super::expf_in_place`] compiled for AVX2: whole 8-lane chunks,
/// then the tail through a zero-padded chunk (`expf(0)` is harmless).
#[target_feature(enable = "avx2")]
pub(super) fn expf_avx2(x: &mut [f32]) {
    let (chunks, tail) = x.as_chunks_mut::<8>();
    for c in chunks {
        *c = expf_arr::<false>(*c);
    }
    if !tail.is_empty() {
        let pad = core::array::from_fn(|i| tail.get(i).copied().unwrap_or(0.0));
        let r = expf_arr::<false>(pad);
        tail.iter_mut().zip(r).for_each(|(t, v)| *t = v);
    }
}

/// [`softmax_row_by`] compiled for AVX2, 8 `expf`s per [`expf_x8_by`].
#[target_feature(enable = "avx2")]
pub(crate) fn softmax_row_avx2(row: &mut [f32]) {
    // `x − max` is ≤ 0 or NaN (and the tail's pad +0).
    softmax_row_by(row, |a| expf_arr::<true>(a));
}

/// [`crate::kernels::activation::softmax_rows4`] compiled for AVX2: the
/// four rows' sums run as the lanes of one xmm (each lane still adds its
/// row's `e_j` in key order from 0.0, so each row gets
/// [`softmax_row_by`]'s bits), which cuts the one-row add chain's
/// latency (4 cycles per key) to a quarter per row.
#[target_feature(enable = "avx2")]
pub(crate) fn softmax_rows4_avx2<const N: usize>(x: &mut [[f32; N]; 4], n: usize) {
    let n = n.min(N);
    let m = x.each_ref().map(|r| {
        let r = r.get(..n).unwrap_or(&[]);
        r.iter().fold(f32::NEG_INFINITY, |m, &v| m.max(v))
    });
    let (full, tail) = (n / 8, n % 8);
    let mut s = _mm_setzero_ps();
    let mv = m.map(|m| _mm256_set1_ps(m));
    for c in 0..full {
        let mut e = [_mm256_setzero_ps(); 4];
        for ((r, &m), e) in x.iter_mut().zip(&mv).zip(&mut e) {
            if let Some(r) = r.as_chunks_mut::<8>().0.get_mut(c) {
                // SAFETY: `r` is 32 readable and writable bytes;
                // unaligned accesses need no alignment.
                let v = unsafe { _mm256_loadu_ps(r.as_ptr()) };
                // `x − max` is ≤ 0 or NaN.
                *e = expf_x8_by::<true>(_mm256_sub_ps(v, m));
                // SAFETY: as above.
                unsafe { _mm256_storeu_ps(r.as_mut_ptr(), *e) };
            }
        }
        s = add_keys(s, e, 8);
    }
    if tail != 0 {
        s = add_keys(s, exp_tail(x, &m, full, tail), tail);
    }
    let mut sum = [0.0f32; 4];
    // SAFETY: `sum` is 16 writable bytes; `storeu` needs no alignment.
    unsafe { _mm_storeu_ps(sum.as_mut_ptr(), s) };
    for (r, s) in x.iter_mut().zip(sum) {
        r.iter_mut().take(n).for_each(|v| *v /= s);
    }
}

/// `e = expf(x − m)` of the first `keys` < 8 entries of chunk `c` of
/// every row, written back; the lanes past them are `expf(0)` (not
/// written, not summed). Built lane by lane (see `softmax_row_by`'s
/// tail).
#[target_feature(enable = "avx2")]
fn exp_tail<const N: usize>(
    x: &mut [[f32; N]; 4],
    m: &[f32; 4],
    c: usize,
    keys: usize,
) -> [__m256; 4] {
    let mut e = [_mm256_setzero_ps(); 4];
    for ((r, &m), e) in x.iter_mut().zip(m).zip(&mut e) {
        let r = r.get_mut(c * 8..).unwrap_or(&mut []);
        let pad = core::array::from_fn(|i| r.get(i).filter(|_| i < keys).map_or(0.0, |&v| v - m));
        let v = expf_arr::<true>(pad);
        r.iter_mut().zip(v).take(keys).for_each(|(t, v)| *t = v);
        // SAFETY: `v` is 32 readable bytes.
        *e = unsafe { _mm256_loadu_ps(v.as_ptr()) };
    }
    e
}

/// `s += e[·][k]` for keys `k = 0 .. keys` in order, lane `r` of `s`
/// taking row `r`: one `vaddps` per key.
#[target_feature(enable = "avx2")]
#[inline]
fn add_keys(mut s: __m128, e: [__m256; 4], keys: usize) -> __m128 {
    for k in transpose4x8(e).into_iter().take(keys) {
        s = _mm_add_ps(s, k);
    }
    s
}

/// A 4×8 transpose: lane `r` of `out[k]` is lane `k` of `rows[r]`.
#[target_feature(enable = "avx2")]
#[inline]
pub(crate) fn transpose4x8(rows: [__m256; 4]) -> [__m128; 8] {
    let [a, b, c, d] = rows;
    let (ab0, ab1) = (_mm256_unpacklo_ps(a, b), _mm256_unpackhi_ps(a, b));
    let (cd0, cd1) = (_mm256_unpacklo_ps(c, d), _mm256_unpackhi_ps(c, d));
    // t_k: lane k of each row in the low half, lane k + 4 in the high.
    let t0 = _mm256_shuffle_ps::<0x44>(ab0, cd0);
    let t1 = _mm256_shuffle_ps::<0xee>(ab0, cd0);
    let t2 = _mm256_shuffle_ps::<0x44>(ab1, cd1);
    let t3 = _mm256_shuffle_ps::<0xee>(ab1, cd1);
    [
        _mm256_castps256_ps128(t0),
        _mm256_castps256_ps128(t1),
        _mm256_castps256_ps128(t2),
        _mm256_castps256_ps128(t3),
        _mm256_extractf128_ps::<1>(t0),
        _mm256_extractf128_ps::<1>(t1),
        _mm256_extractf128_ps::<1>(t2),
        _mm256_extractf128_ps::<1>(t3),
    ]
}

/// `expf_x8_by::<true>` on 8 lanes (for the tests).
#[cfg(test)]
#[target_feature(enable = "avx2")]
pub(super) fn expf_nonpos_avx2(x: [f32; 8]) -> [f32; 8] {
    expf_arr::<true>(x)
}

/// [`expf_x8_by`] on an array.
#[target_feature(enable = "avx2")]
#[inline]
fn expf_arr<const NONPOS: bool>(a: [f32; 8]) -> [f32; 8] {
    let mut r = [0.0f32; 8];
    // SAFETY: both arrays hold the 8 f32 an unaligned ymm access
    // touches.
    unsafe {
        _mm256_storeu_ps(
            r.as_mut_ptr(),
            expf_x8_by::<NONPOS>(_mm256_loadu_ps(a.as_ptr())),
        )
    };
    r
}

/// `libm::expf` of each lane, bit for bit (NaN lanes return the input
/// NaN, as libm does). Every lane computes libm's main path; the
/// special-case lanes take their own value at the end.
///
/// With `NONPOS` for lanes that are ≤ 0, +0 or NaN
/// only (softmax's `x − max`; any other lane is wrong): the branches
/// such lanes cannot take are left out (the overflow, `k > 127`, and
/// the sign selects: x < 0 wherever its sign matters).
#[target_feature(enable = "avx2")]
#[inline]
fn expf_x8_by<const NONPOS: bool>(x: __m256) -> __m256 {
    let (i, f) = (_mm256_set1_epi32, _mm256_set1_ps);
    let mask = _mm256_castsi256_ps;
    let bits = _mm256_castps_si256(x);
    // |x|'s bits (0 ..= 0x7fffffff: signed compares are unsigned ones).
    let hx = _mm256_and_si256(bits, i(0x7fff_ffff));
    // All ones where x < 0 (NONPOS: wherever it matters; +0 lanes
    // take the `tiny` result, NaN lanes their own).
    let neg = if NONPOS {
        i(-1)
    } else {
        _mm256_srai_epi32::<31>(bits)
    };
    let above = |c: i32| _mm256_cmpgt_epi32(hx, i(c));
    let nan = above(0x7f80_0000);
    // x ≥ 88.722839 (x's bits as i32: negative x are below 0): x · 2^127.
    let over = _mm256_cmpgt_epi32(bits, i(0x42b1_7217));
    // x ≤ −103.972084: 0.
    let under = _mm256_and_si256(above(0x42cf_f1b4), neg);
    // |x| ≤ 2^−14: 1 + x.
    let tiny = _mm256_cmpgt_epi32(i(0x3900_0001), hx);

    // k: `(INV_LN2·x ± 0.5) as i32` (truncating) beyond 1.5 ln2, ±1
    // beyond 0.5 ln2, else 0 (then hi = x and lo = 0 exactly: libm's
    // k = 0 branch).
    let half = if NONPOS {
        f(-0.5)
    } else {
        _mm256_or_ps(f(0.5), _mm256_and_ps(x, f(-0.0)))
    };
    let kr = _mm256_cvttps_epi32(_mm256_add_ps(_mm256_mul_ps(f(INV_LN2), x), half));
    let k1 = _mm256_and_si256(above(0x3eb1_7218), _mm256_or_si256(neg, i(1)));
    let big = above(0x3f85_1592);
    let k = _mm256_or_si256(_mm256_and_si256(big, kr), _mm256_andnot_si256(big, k1));
    let kf = _mm256_cvtepi32_ps(k);
    let hi = _mm256_sub_ps(x, _mm256_mul_ps(kf, f(LN2_HI)));
    let lo = _mm256_mul_ps(kf, f(LN2_LO));
    let xr = _mm256_sub_ps(hi, lo);

    // The primary range, in libm's operation order.
    let xx = _mm256_mul_ps(xr, xr);
    let c = _mm256_sub_ps(
        xr,
        _mm256_mul_ps(xx, _mm256_add_ps(f(P1), _mm256_mul_ps(xx, f(P2)))),
    );
    let q = _mm256_div_ps(_mm256_mul_ps(xr, c), _mm256_sub_ps(f(2.0), c));
    let y = _mm256_add_ps(f(1.0), _mm256_add_ps(_mm256_sub_ps(q, lo), hi));

    // scalbnf(y, k), k in −150 ..= 128 here: k > 127 pre-scales by
    // 2^127, k < −126 by 2^−102, so the second factor 2^n is normal.
    let k_hi = if NONPOS {
        _mm256_setzero_si256()
    } else {
        _mm256_cmpgt_epi32(k, i(127))
    };
    let k_lo = _mm256_cmpgt_epi32(i(-126), k);
    let p127 = f(f32::from_bits(0x7f00_0000));
    let pre = _mm256_blendv_ps(f(1.0), p127, mask(k_hi));
    let pre = _mm256_blendv_ps(pre, f(f32::from_bits(0x0c80_0000)), mask(k_lo));
    let n = _mm256_sub_epi32(k, _mm256_and_si256(k_hi, i(127)));
    let n = _mm256_add_epi32(n, _mm256_and_si256(k_lo, i(102)));
    let scale = mask(_mm256_slli_epi32::<23>(_mm256_add_epi32(n, i(127))));
    let r = _mm256_mul_ps(_mm256_mul_ps(y, pre), scale);

    let r = _mm256_blendv_ps(r, _mm256_add_ps(f(1.0), x), mask(tiny));
    let r = _mm256_blendv_ps(r, _mm256_setzero_ps(), mask(under));
    let r = if NONPOS {
        r
    } else {
        _mm256_blendv_ps(r, _mm256_mul_ps(x, p127), mask(over))
    };
    _mm256_blendv_ps(r, x, mask(nan))
}
