//! The x86_64 code of [`super`]: the AVX2 statistics of 4 rows side by
//! side. Compiled only on x86_64, entered only through `super`'s dispatch.
#![allow(unsafe_code)]

use super::ROWS4;
use crate::kernels::opt::activation::x86::transpose4x8;
use core::arch::x86_64::{
    __m128, __m256, _mm256_loadu_ps, _mm256_setzero_ps, _mm_add_ps, _mm_div_ps, _mm_mul_ps,
    _mm_set1_ps, _mm_setr_ps, _mm_setzero_ps, _mm_sqrt_ps, _mm_storeu_ps, _mm_sub_ps,
};

/// `row_stats` of 4 rows, lane `r` of every vector taking row `r`: the
/// same f32 ops per row (`sqrtps` and `divps` round as `sqrtf` and
/// `/`; no FMA is enabled).
#[target_feature(enable = "avx2")]
pub(super) fn stats4<const D: usize>(x: &[[f32; D]; ROWS4], eps: f32) -> [(f32, f32); ROWS4] {
    let nf = _mm_set1_ps(D as f32);
    let mean = _mm_div_ps(sum_cols(x, |v| v), nf);
    let var = _mm_div_ps(
        sum_cols(x, |v| {
            let d = _mm_sub_ps(v, mean);
            _mm_mul_ps(d, d)
        }),
        nf,
    );
    let inv = _mm_div_ps(
        _mm_set1_ps(1.0),
        _mm_sqrt_ps(_mm_add_ps(var, _mm_set1_ps(eps))),
    );
    let (mut m, mut i) = ([0.0f32; ROWS4], [0.0f32; ROWS4]);
    // SAFETY: both arrays hold the 4 f32 an unaligned store writes.
    unsafe {
        _mm_storeu_ps(m.as_mut_ptr(), mean);
        _mm_storeu_ps(i.as_mut_ptr(), inv);
    }
    let mut out = [(0.0, 0.0); ROWS4];
    for ((o, m), i) in out.iter_mut().zip(m).zip(i) {
        *o = (m, i);
    }
    out
}

/// `Σ_j term(column j)` from 0.0 in column order, a column being the
/// 4 rows' values at `j` (lane `r`: row `r`).
#[target_feature(enable = "avx2")]
#[inline]
fn sum_cols<const D: usize>(x: &[[f32; D]; ROWS4], term: impl Fn(__m128) -> __m128) -> __m128 {
    let mut s = _mm_setzero_ps();
    for c in 0..D / 8 {
        let rows: [__m256; ROWS4] = core::array::from_fn(|r| {
            let chunk = x.get(r).and_then(|r| r.as_chunks::<8>().0.get(c));
            // SAFETY: `chunk` is 32 readable bytes; `loadu` needs no
            // alignment.
            chunk.map_or(_mm256_setzero_ps(), |c| unsafe {
                _mm256_loadu_ps(c.as_ptr())
            })
        });
        for col in transpose4x8(rows) {
            s = _mm_add_ps(s, term(col));
        }
    }
    for j in D / 8 * 8..D {
        let v = |r: usize| x.get(r).and_then(|r| r.get(j)).copied().unwrap_or(0.0);
        s = _mm_add_ps(s, term(_mm_setr_ps(v(0), v(1), v(2), v(3))));
    }
    s
}
