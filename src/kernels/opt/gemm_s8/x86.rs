//! x86_64 micro-kernels and the per-level entry points of the blocked
//! product ([`super::blocks`] instantiated inside each level's
//! `#[target_feature]` function, so it, the micro-kernel and the callers'
//! closures are all compiled for that level and inline into one loop).
//!
//! A micro-kernel sums whole 16- (8-) lane chunks, then, for a length that
//! is not a multiple of the lanes, the last 16 (8) elements once more with
//! the weight lanes already summed masked to zero (the same set of products,
//! so the same exact sum); lengths below one chunk take the portable loop.
//! The micro-kernels are `#[inline(always)] unsafe fn`s (a
//! `#[target_feature]` function cannot be forced inline, and a call per
//! block costs more than the block's work at these lengths): their callers,
//! the entry points, enable the features they use.

#![allow(unsafe_code)]

use super::{blocks, dot_portable, COLS};
use crate::kernels::KernelError;
use core::arch::x86_64::{
    __m128i, __m256i, _mm256_add_epi32, _mm256_and_si256, _mm256_castsi256_si128,
    _mm256_cvtepi8_epi16, _mm256_dpwssd_avx_epi32, _mm256_extracti128_si256, _mm256_hadd_epi32,
    _mm256_loadu_si256, _mm256_madd_epi16, _mm256_setzero_si256, _mm_add_epi32, _mm_and_si128,
    _mm_loadl_epi64, _mm_loadu_si128, _mm_madd_epi16, _mm_setzero_si128, _mm_srai_epi16,
    _mm_storeu_si128, _mm_unpackhi_epi32, _mm_unpackhi_epi64, _mm_unpacklo_epi32,
    _mm_unpacklo_epi64, _mm_unpacklo_epi8,
};
use core::num::NonZeroUsize;

/// Channels per micro-kernel call (each loaded column serves both). 2 on
/// every level, measured: AVX2 4 × 4 blocks need 16 accumulators + 4
/// weight vectors > 16 ymm registers, and the spills made a 256×64×128
/// product 15–25 % slower.
const R: usize = 2;

/// 16 zero lanes then 16 all-ones lanes: the `L` values from `MASK[16 − L
/// + k]` keep the last `k` lanes of an `L`-lane chunk.
static MASK: [i16; 32] = {
    let mut m = [0i16; 32];
    let mut i = 16;
    while i < 32 {
        m[i] = -1;
        i += 1;
    }
    m
};

/// The slices' common length if they all have it, else `None`.
#[inline(always)]
fn common_len(w: [&[i8]; R], c: [&[i16]; COLS]) -> Option<usize> {
    let len = c[0].len();
    let same = w.iter().all(|w| w.len() == len) && c.iter().all(|c| c.len() == len);
    same.then_some(len)
}

// ---- SSE2 (the x86_64 baseline) ----

/// `acc + pmaddwd(w, c)`, 8 lanes.
///
/// # Safety
/// The CPU has SSE2 (every x86_64 does).
#[inline(always)]
unsafe fn mac_sse2(acc: __m128i, w: __m128i, c: __m128i) -> __m128i {
    // SAFETY: the caller's contract.
    unsafe { _mm_add_epi32(acc, _mm_madd_epi16(w, c)) }
}

/// [`dot_portable`] with `pmaddwd` over 8 lanes at a time.
///
/// # Safety
/// The CPU has SSE2 (every x86_64 does).
#[inline(always)]
unsafe fn dot_sse2(w: [&[i8]; R], c: [&[i16]; COLS]) -> [[i32; COLS]; R] {
    let Some(len) = common_len(w, c).filter(|&l| l >= 8) else {
        return dot_portable(w, c);
    };
    // SAFETY: SSE2 by the caller's contract; every load reads 8 elements
    // at `i ≤ len − 8` of slices `len` long (checked above), or of `MASK`
    // at `8 + k ≤ 15`; `store` writes a `[i32; 4]`.
    unsafe {
        // 8 weights sign-extended to i16 lanes (byte duplicated, shifted).
        let ldw = |p: *const i8| {
            let v = _mm_loadl_epi64(p.cast());
            _mm_srai_epi16(_mm_unpacklo_epi8(v, v), 8)
        };
        let ldc = |p: *const i16| _mm_loadu_si128(p.cast());
        let mut pw = [core::ptr::null::<i8>(); R];
        for (p, w) in pw.iter_mut().zip(w) {
            *p = w.as_ptr();
        }
        let pc = [c[0].as_ptr(), c[1].as_ptr(), c[2].as_ptr(), c[3].as_ptr()];
        let z = _mm_setzero_si128();
        let mut acc = [[z; COLS]; R];
        let step = |acc: &mut [[__m128i; COLS]; R], x: [__m128i; R], i: usize| {
            for p in 0..COLS {
                let v = ldc(pc[p].add(i));
                for o in 0..R {
                    acc[o][p] = mac_sse2(acc[o][p], x[o], v);
                }
            }
        };
        let mut i = 0;
        while i + 8 <= len {
            let mut x = [z; R];
            for o in 0..R {
                x[o] = ldw(pw[o].add(i));
            }
            step(&mut acc, x, i);
            i += 8;
        }
        if i < len {
            let keep = ldc(MASK.as_ptr().add(8 + len - i));
            let t = len - 8;
            let mut x = [z; R];
            for o in 0..R {
                x[o] = _mm_and_si128(ldw(pw[o].add(t)), keep);
            }
            step(&mut acc, x, t);
        }
        let mut out = [[0i32; COLS]; R];
        for o in 0..R {
            // A 4 × 4 transpose by unpacks, then adds: the 4 column sums.
            let [a0, a1, a2, a3] = acc[o];
            let u0 = _mm_add_epi32(_mm_unpacklo_epi32(a0, a1), _mm_unpackhi_epi32(a0, a1));
            let u1 = _mm_add_epi32(_mm_unpacklo_epi32(a2, a3), _mm_unpackhi_epi32(a2, a3));
            let s = _mm_add_epi32(_mm_unpacklo_epi64(u0, u1), _mm_unpackhi_epi64(u0, u1));
            _mm_storeu_si128(out[o].as_mut_ptr().cast(), s);
        }
        out
    }
}

/// The blocked product with the SSE2 micro-kernel.
#[target_feature(enable = "sse2")]
pub(super) fn gemm_sse2(
    w: &[i8],
    n_out: usize,
    len: NonZeroUsize,
    n_cols: usize,
    cols: &mut [i16],
    fill: impl FnMut(usize, &mut [i16]),
    emit: impl FnMut(usize, usize, &[i32]),
) -> Result<(), KernelError> {
    // SAFETY: this function is compiled with SSE2 and only runs with it.
    let dot = |w: [&[i8]; R], c: [&[i16]; COLS]| unsafe { dot_sse2(w, c) };
    blocks::<R>(w, n_out, len, n_cols, cols, fill, emit, dot);
    Ok(())
}

// ---- AVX2 and AVX-VNNI: 16 lanes ----

/// [`dot_portable`] over 16 lanes at a time, `mac(acc, w, c)` adding the
/// pair products of `w` and `c` to `acc`.
///
/// # Safety
/// The CPU has AVX2 and whatever `mac` uses.
#[inline(always)]
unsafe fn dot_avx(
    w: [&[i8]; R],
    c: [&[i16]; COLS],
    mac: impl Fn(__m256i, __m256i, __m256i) -> __m256i,
) -> [[i32; COLS]; R] {
    let Some(len) = common_len(w, c).filter(|&l| l >= 16) else {
        return dot_portable(w, c);
    };
    // SAFETY: AVX2 by the caller's contract; every load reads 16 elements
    // at `i ≤ len − 16` of slices `len` long (checked above), or of `MASK`
    // at `k ≤ 15`; the store writes a `[i32; 4]`.
    unsafe {
        let ldw = |p: *const i8| _mm256_cvtepi8_epi16(_mm_loadu_si128(p.cast()));
        let ldc = |p: *const i16| _mm256_loadu_si256(p.cast());
        let mut pw = [core::ptr::null::<i8>(); R];
        for (p, w) in pw.iter_mut().zip(w) {
            *p = w.as_ptr();
        }
        let pc = [c[0].as_ptr(), c[1].as_ptr(), c[2].as_ptr(), c[3].as_ptr()];
        let z = _mm256_setzero_si256();
        let mut acc = [[z; COLS]; R];
        let step = |acc: &mut [[__m256i; COLS]; R], x: [__m256i; R], i: usize| {
            for p in 0..COLS {
                let v = ldc(pc[p].add(i));
                for o in 0..R {
                    acc[o][p] = mac(acc[o][p], x[o], v);
                }
            }
        };
        let mut i = 0;
        while i + 16 <= len {
            let mut x = [z; R];
            for o in 0..R {
                x[o] = ldw(pw[o].add(i));
            }
            step(&mut acc, x, i);
            i += 16;
        }
        if i < len {
            let keep = ldc(MASK.as_ptr().add(len - i));
            let t = len - 16;
            let mut x = [z; R];
            for o in 0..R {
                x[o] = _mm256_and_si256(ldw(pw[o].add(t)), keep);
            }
            step(&mut acc, x, t);
        }
        let mut out = [[0i32; COLS]; R];
        for o in 0..R {
            // hadd tree: each lane half's 4 column sums, then the halves.
            let [a0, a1, a2, a3] = acc[o];
            let h = _mm256_hadd_epi32(_mm256_hadd_epi32(a0, a1), _mm256_hadd_epi32(a2, a3));
            let s = _mm_add_epi32(_mm256_castsi256_si128(h), _mm256_extracti128_si256(h, 1));
            _mm_storeu_si128(out[o].as_mut_ptr().cast(), s);
        }
        out
    }
}

/// The blocked product with the AVX2 micro-kernel (`vpmaddwd`, `vpaddd`).
#[target_feature(enable = "avx2")]
pub(super) fn gemm_avx2(
    w: &[i8],
    n_out: usize,
    len: NonZeroUsize,
    n_cols: usize,
    cols: &mut [i16],
    fill: impl FnMut(usize, &mut [i16]),
    emit: impl FnMut(usize, usize, &[i32]),
) -> Result<(), KernelError> {
    let mac = |a, x, v| _mm256_add_epi32(a, _mm256_madd_epi16(x, v));
    // SAFETY: this function is compiled with AVX2 and only runs with it.
    let dot = |w: [&[i8]; R], c: [&[i16]; COLS]| unsafe { dot_avx(w, c, mac) };
    blocks::<R>(w, n_out, len, n_cols, cols, fill, emit, dot);
    Ok(())
}

/// The blocked product with the AVX-VNNI micro-kernel (`vpdpwssd`: the
/// same pair products and adds, fused; it wraps like `vpaddd`, which the
/// exact sums never reach).
#[target_feature(enable = "avx2,avxvnni")]
pub(super) fn gemm_vnni(
    w: &[i8],
    n_out: usize,
    len: NonZeroUsize,
    n_cols: usize,
    cols: &mut [i16],
    fill: impl FnMut(usize, &mut [i16]),
    emit: impl FnMut(usize, usize, &[i32]),
) -> Result<(), KernelError> {
    let mac = |a, x, v| _mm256_dpwssd_avx_epi32(a, x, v);
    // SAFETY: this function is compiled with AVX2 + AVX-VNNI and only runs
    // with them.
    let dot = |w: [&[i8]; R], c: [&[i16]; COLS]| unsafe { dot_avx(w, c, mac) };
    blocks::<R>(w, n_out, len, n_cols, cols, fill, emit, dot);
    Ok(())
}
