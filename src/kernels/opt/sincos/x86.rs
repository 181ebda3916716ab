//! The x86_64 (SSE2 / AVX2) code of [`super`]: compiled only on x86_64,
//! entered only through `super`'s dispatch (the level at most
//! `isa::machine()`).
#![allow(unsafe_code)]
// libm's literals verbatim, so they parse to libm's very f64s.
#![allow(clippy::excessive_precision, clippy::approx_constant)]

use core::arch::x86_64::{
    __m128, __m128i, __m256, __m256d, _mm256_add_epi32, _mm256_add_pd, _mm256_and_pd,
    _mm256_and_si256, _mm256_blendv_pd, _mm256_blendv_ps, _mm256_castps256_ps128,
    _mm256_castps_si256, _mm256_castsi256_ps, _mm256_cmp_pd, _mm256_cmpgt_epi32,
    _mm256_cvtpd_epi32, _mm256_cvtpd_ps, _mm256_cvtps_pd, _mm256_extractf128_ps,
    _mm256_movemask_ps, _mm256_mul_pd, _mm256_or_pd, _mm256_set1_epi32, _mm256_set1_pd,
    _mm256_set1_ps, _mm256_set_m128, _mm256_set_m128i, _mm256_slli_epi32, _mm256_storeu_ps,
    _mm256_sub_pd, _mm256_sub_ps, _mm256_xor_ps, _mm_loadu_ps, _CMP_GT_OQ,
};

// libm's constants (k_sinf.rs, k_cosf.rs, rem_pio2f.rs).
const S1: f64 = -0.166666666416265235595;
const S2: f64 = 0.0083333293858894631756;
const S3: f64 = -0.000198393348360966317347;
const S4: f64 = 0.0000027183114939898219064;
const C0: f64 = -0.499999997251031003120;
const C1: f64 = 0.0416666233237390631894;
const C2: f64 = -0.00138867637746099294692;
const C3: f64 = 0.0000243904487962774090654;
const TOINT: f64 = 1.5 / f64::EPSILON;
const INV_PIO2: f64 = 6.36619772367581382433e-01;
const PIO2_1: f64 = 1.57079631090164184570e+00;
const PIO2_1T: f64 = 1.58932547735281966916e-08;

/// libm's `|x|` bit thresholds: π/4, 3π/4, 5π/4, 7π/4, 9π/4 (above each,
/// the next multiple of π/2 is subtracted; above the last, `rem_pio2f`).
const STEPS: [u32; 5] = [
    0x3f49_0fda,
    0x4016_cbe3,
    0x407b_53d1,
    0x40af_eddf,
    0x40e2_31d5,
];
/// `|x| < 2^−12`: sin x = x, cos x = 1.
const TINY: i32 = 0x3980_0000;
/// `|x|` from here on (finite) goes to `rem_pio2_large`: scalar libm.
const LARGE: i32 = 0x4dc9_0fdb;

/// [`super::sincos_in_place`] compiled for AVX2: whole 8-lane chunks,
/// then the tail through a zero-padded chunk.
#[target_feature(enable = "avx2")]
pub(super) fn sincos_avx2(x: &mut [f32], cos: &mut [f32]) {
    let n = x.len().min(cos.len());
    let (x, cos) = (&mut x[..n], &mut cos[..n]);
    let (xs, xt) = x.as_chunks_mut::<8>();
    let (cs, ct) = cos.as_chunks_mut::<8>();
    for (s, c) in xs.iter_mut().zip(cs.iter_mut()) {
        sincos_chunk(s, c);
    }
    if !xt.is_empty() {
        let mut s = core::array::from_fn(|i| xt.get(i).copied().unwrap_or(0.0));
        let mut c = [0.0; 8];
        sincos_chunk(&mut s, &mut c);
        xt.iter_mut().zip(s).for_each(|(t, v)| *t = v);
        ct.iter_mut().zip(c).for_each(|(t, v)| *t = v);
    }
}

/// `s` = [`sincos_x8`]'s sines of `s`, `c` its cosines; lanes libm
/// reduces with `rem_pio2_large` are recomputed by scalar libm (never
/// in the plan: its angles are below 2^7·π/2·|v|).
#[target_feature(enable = "avx2")]
#[inline]
fn sincos_chunk(s: &mut [f32; 8], c: &mut [f32; 8]) {
    let a = *s;
    // SAFETY: the arrays hold the 8 f32 the unaligned accesses touch.
    // Two 16-byte loads: a caller built for SSE2 stores 16 bytes at a
    // time, and one 32-byte load across two stores stalls (measured:
    // ~30 % of this function).
    let large = unsafe {
        let x = _mm256_set_m128(_mm_loadu_ps(a.as_ptr().add(4)), _mm_loadu_ps(a.as_ptr()));
        let (vs, vc) = sincos_x8(x);
        _mm256_storeu_ps(s.as_mut_ptr(), vs);
        _mm256_storeu_ps(c.as_mut_ptr(), vc);
        let hx = _mm256_and_si256(_mm256_castps_si256(x), _mm256_set1_epi32(0x7fff_ffff));
        let big = _mm256_cmpgt_epi32(hx, _mm256_set1_epi32(LARGE - 1));
        let fin = _mm256_cmpgt_epi32(_mm256_set1_epi32(0x7f80_0000), hx);
        _mm256_movemask_ps(_mm256_castsi256_ps(_mm256_and_si256(big, fin)))
    };
    if large != 0 {
        for (i, ((&v, s), c)) in a.iter().zip(s).zip(c).enumerate() {
            if large & (1 << i) != 0 {
                (*s, *c) = (libm::sinf(v), libm::cosf(v));
            }
        }
    }
}

/// `(libm::sinf, libm::cosf)` of each lane, bit for bit, except lanes
/// with finite `|x| ≥ 2^28·π/2` (libm's `rem_pio2_large`; garbage
/// here, see [`sincos_chunk`]). NaN and ±inf give NaN (`x − x`, as libm).
///
/// Every libm branch is the same pair (quadrant n, reduced y) in f64:
/// for `|x|` ≤ 9π/4, `n = ±k` and `y = x ∓ k·π/2` (libm's s1pio2..
/// s4pio2 are `k·FRAC_PI_2` in f64, and its sign cases are these
/// expressions negated exactly, k_sinf being odd and k_cosf even);
/// beyond, `rem_pio2f`'s `toint` rounding. Then sin is k_sinf(y),
/// k_cosf(y), −k_sinf(y), −k_cosf(y) for n mod 4 = 0..3, cos is sin's
/// of n + 1.
#[target_feature(enable = "avx2")]
#[inline]
pub(crate) fn sincos_x8(x: __m256) -> (__m256, __m256) {
    let i = _mm256_set1_epi32;
    let (ylo, nlo) = reduce(_mm256_cvtps_pd(_mm256_castps256_ps128(x)));
    let (yhi, nhi) = reduce(_mm256_cvtps_pd(_mm256_extractf128_ps::<1>(x)));
    let ks = _mm256_set_m128(k_sinf(yhi), k_sinf(ylo));
    let kc = _mm256_set_m128(k_cosf(yhi), k_cosf(ylo));
    let n = _mm256_set_m128i(nhi, nlo);
    // Odd n swaps the kernels (blendv reads the lane's top bit); bit 1
    // of n (of n + 1 for cos) is the result's sign.
    let odd = _mm256_castsi256_ps(_mm256_slli_epi32::<31>(n));
    let sign = |n| _mm256_castsi256_ps(_mm256_slli_epi32::<30>(_mm256_and_si256(n, i(2))));
    let s = _mm256_xor_ps(_mm256_blendv_ps(ks, kc, odd), sign(n));
    let c = _mm256_xor_ps(
        _mm256_blendv_ps(kc, ks, odd),
        sign(_mm256_add_epi32(n, i(1))),
    );

    let hx = _mm256_and_si256(_mm256_castps_si256(x), i(0x7fff_ffff));
    let tiny = _mm256_castsi256_ps(_mm256_cmpgt_epi32(i(TINY), hx));
    let s = _mm256_blendv_ps(s, x, tiny);
    let c = _mm256_blendv_ps(c, _mm256_set1_ps(1.0), tiny);
    let nonfinite = _mm256_castsi256_ps(_mm256_cmpgt_epi32(hx, i(0x7f7f_ffff)));
    let nan = _mm256_sub_ps(x, x);
    (
        _mm256_blendv_ps(s, nan, nonfinite),
        _mm256_blendv_ps(c, nan, nonfinite),
    )
}

/// libm's reduction of 4 lanes: (y, n) as described at [`sincos_x8`].
#[target_feature(enable = "avx2")]
#[inline]
fn reduce(x: __m256d) -> (__m256d, __m128i) {
    let d = _mm256_set1_pd;
    let abs = _mm256_and_pd(x, d(f64::from_bits(!(1 << 63))));
    // `ix > t` as an f64 compare: f32 bits order like values.
    let above = |t: u32| _mm256_cmp_pd::<_CMP_GT_OQ>(abs, d(f64::from(f32::from_bits(t))));
    let [p1, p3, p5, p7, p9] = STEPS;
    // k = how many of the first four thresholds |x| exceeds, with x's sign.
    let one = |t| _mm256_and_pd(above(t), d(1.0));
    let k = _mm256_add_pd(
        _mm256_add_pd(one(p1), one(p3)),
        _mm256_add_pd(one(p5), one(p7)),
    );
    let k = _mm256_or_pd(k, _mm256_and_pd(x, d(-0.0)));
    let y_small = _mm256_sub_pd(x, _mm256_mul_pd(k, d(core::f64::consts::FRAC_PI_2)));
    // rem_pio2f's medium path, in its operation order.
    let tmp = _mm256_add_pd(_mm256_mul_pd(x, d(INV_PIO2)), d(TOINT));
    let f_n = _mm256_sub_pd(tmp, d(TOINT));
    let y_med = _mm256_sub_pd(
        _mm256_sub_pd(x, _mm256_mul_pd(f_n, d(PIO2_1))),
        _mm256_mul_pd(f_n, d(PIO2_1T)),
    );
    let med = above(p9);
    let y = _mm256_blendv_pd(y_small, y_med, med);
    // Integral and within ±2^28 wherever it is used: converts exactly.
    let n = _mm256_cvtpd_epi32(_mm256_blendv_pd(k, f_n, med));
    (y, n)
}

/// libm's `k_sinf`, 4 lanes.
#[target_feature(enable = "avx2")]
#[inline]
fn k_sinf(x: __m256d) -> __m128 {
    let (d, add, mul) = (_mm256_set1_pd, _mm256_add_pd, _mm256_mul_pd);
    let z = mul(x, x);
    let w = mul(z, z);
    let r = add(d(S3), mul(z, d(S4)));
    let s = mul(z, x);
    let v = add(add(x, mul(s, add(d(S1), mul(z, d(S2))))), mul(mul(s, w), r));
    _mm256_cvtpd_ps(v)
}

/// libm's `k_cosf`, 4 lanes.
#[target_feature(enable = "avx2")]
#[inline]
fn k_cosf(x: __m256d) -> __m128 {
    let (d, add, mul) = (_mm256_set1_pd, _mm256_add_pd, _mm256_mul_pd);
    let z = mul(x, x);
    let w = mul(z, z);
    let r = add(d(C2), mul(z, d(C3)));
    let v = add(
        add(add(d(1.0), mul(z, d(C0))), mul(w, d(C1))),
        mul(mul(w, z), r),
    );
    _mm256_cvtpd_ps(v)
}
