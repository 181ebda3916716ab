//! The x86_64 (SSE2 / AVX2) code of [`super`]: compiled only on x86_64,
//! entered only through `super`'s dispatch (the level at most
//! `isa::machine()`).
#![allow(unsafe_code)]

use super::Args;
use crate::kernels::sample::Taps;
use crate::kernels::MapShape;
use core::arch::x86_64::{
    _mm256_add_ps, _mm256_cvtepi32_ps, _mm256_cvtepi8_epi32, _mm256_mul_ps, _mm256_set1_epi32,
    _mm256_set1_ps, _mm256_setzero_ps, _mm256_storeu_ps, _mm256_sub_epi32, _mm_loadl_epi64,
};

/// Most channels (the accumulators of a query live in registers).
const C_MAX: usize = crate::config::D_MODEL;
/// Largest map of the HWC copy: F_bev (16 KiB of stack, x86_64 only).
const MAP_MAX: usize = crate::config::D_MODEL * crate::config::FBEV_TOKENS;
/// Channels per vector.
const LANES: usize = 8;

/// Shapes this path takes (validated ones; heads of whole vectors).
pub(super) fn fits(map: &MapShape, hw: usize, ch: usize) -> bool {
    map.c <= C_MAX
        && ch.is_multiple_of(LANES)
        && map.c.checked_mul(hw).is_some_and(|n| n <= MAP_MAX)
}

/// Every query (validated arguments that [`fits`]).
#[target_feature(enable = "avx2")]
pub(super) fn deform_avx2(
    a: &Args<'_>,
    hw: usize,
    ch: usize,
    per_q: usize,
    out: &mut [i8],
    mut finish: impl FnMut(&[f32], &mut [i8]),
) {
    let c = a.map.c;
    let mut hwc = [0i8; MAP_MAX];
    for (ci, plane) in a.fmap.chunks_exact(hw).enumerate() {
        for (i, &v) in plane.iter().enumerate() {
            if let Some(d) = hwc.get_mut(i * c + ci) {
                *d = v;
            }
        }
    }
    let zp = _mm256_set1_epi32(i32::from(a.fq.zero_point));
    let scale = _mm256_set1_ps(a.fq.scale);
    let points = a.ds.points;
    let per_q = a
        .offsets
        .chunks_exact(per_q)
        .zip(a.weights.chunks_exact(per_q));
    for ((&r, (offs, wts)), row) in a.refs.iter().zip(per_q).zip(out.chunks_exact_mut(c)) {
        let mut acc = [_mm256_setzero_ps(); C_MAX / LANES];
        let heads = acc
            .chunks_exact_mut(ch / LANES)
            .zip(offs.chunks_exact(points).zip(wts.chunks_exact(points)));
        for (h, (acc_h, (offs_h, wts_h))) in heads.enumerate() {
            for (o, &wp) in offs_h.iter().zip(wts_h) {
                let t = Taps::new([r[0] + o[0], r[1] + o[1]], a.map.h, a.map.w);
                // An invalid tap reads index 0 with weight 0, as the
                // reference's branch-free sum does.
                let w =
                    t.0.map(|t| _mm256_set1_ps(if t.valid { t.wt } else { 0.0 }));
                let rows = t.0.map(|t| {
                    let at = t.idx * c + h * ch;
                    let s = hwc.get(at..at + ch).unwrap_or(&[]);
                    s.as_chunks::<LANES>().0
                });
                let wp = _mm256_set1_ps(wp);
                for (b, acc) in acc_h.iter_mut().enumerate() {
                    let mut v = _mm256_setzero_ps();
                    for (&w, rw) in w.iter().zip(&rows) {
                        if let Some(q) = rw.get(b) {
                            // SAFETY: `q` is 8 readable bytes, what
                            // `loadl_epi64` reads.
                            let q = unsafe { _mm_loadl_epi64(q.as_ptr().cast()) };
                            let q =
                                _mm256_cvtepi32_ps(_mm256_sub_epi32(_mm256_cvtepi8_epi32(q), zp));
                            v = _mm256_add_ps(v, _mm256_mul_ps(w, q));
                        }
                    }
                    *acc = _mm256_add_ps(*acc, _mm256_mul_ps(wp, _mm256_mul_ps(scale, v)));
                }
            }
        }
        let mut f = [0.0f32; C_MAX];
        for (a, f) in acc.iter().zip(f.as_chunks_mut::<LANES>().0) {
            // SAFETY: `f` is 32 writable bytes; `storeu` needs no alignment.
            unsafe { _mm256_storeu_ps(f.as_mut_ptr(), *a) };
        }
        finish(f.get(..c).unwrap_or(&[]), row);
    }
}
