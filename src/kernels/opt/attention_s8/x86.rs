//! AVX2 form of [`super::heads`] for the model's head width (16) and up to
//! [`NK_MAX`] keys. Per head, the head's K block is transposed once into
//! int16 pairs `kt[p][j] = (k[j][2p], k[j][2p+1])`, so 8 keys' scores form
//! at once by vertical `vpmaddwd` (the same exact int32 dots, no horizontal
//! sums). Queries go in groups of [`G`]: each value row `v_j − zv` is
//! converted to f32 once per group and feeds the group's 2·G independent
//! accumulator chains (one chain per feature and query, still in key order
//! from 0.0: the reference's sums, bit for bit). No FMA: every f32 op is the
//! portable one.

#![allow(unsafe_code)]

use super::{by_width, Args, DH_MODEL};
use crate::kernels::opt::activation::{softmax_row, softmax_rows4};
use crate::kernels::opt::isa::Isa;
use crate::kernels::KernelError;
use core::arch::x86_64::{
    __m256, __m256i, _mm256_add_epi32, _mm256_add_ps, _mm256_cvtepi32_ps, _mm256_cvtepi8_epi32,
    _mm256_loadu_si256, _mm256_madd_epi16, _mm256_mul_ps, _mm256_set1_epi32, _mm256_set1_ps,
    _mm256_setzero_ps, _mm256_setzero_si256, _mm256_storeu_ps, _mm256_sub_epi32, _mm_loadl_epi64,
};

/// Most keys of the transposed block: the widest key set of the model (the
/// F_bev tokens of the perception cross-attention). More take the portable
/// loop. Stack: `kt` 8 KiB + `sc` 4 KiB (x86_64 only; the Cortex-M7 build
/// has none of it).
pub(super) const NK_MAX: usize = crate::config::FBEV_TOKENS;
/// int16 pairs per head row.
const PAIRS: usize = DH_MODEL / 2;
/// Queries sharing one pass over V: 2·G accumulators + 2 value vectors
/// stay within the 16 ymm registers; their softmaxes run side by side
/// (`softmax_rows4`'s four lanes).
const G: usize = 4;

/// Every query row and head (validated arguments, `dh = 16`, `1 ≤ nk ≤
/// NK_MAX`).
#[target_feature(enable = "avx2")]
pub(super) fn heads16_avx2(
    x: Args<'_>,
    out: &mut [i8],
    mut finish: impl FnMut(usize, usize, &[f32], &mut [i8]),
) {
    let d = x.s.d;
    let alpha = (x.q_q.scale * x.k_q.scale) * (1.0 / libm::sqrtf(DH_MODEL as f32));
    // Padding keys (≥ nk) stay 0 in every head: their scores are never read.
    let mut kt = [[0i32; NK_MAX]; PAIRS];
    // Score rows of a group (zeroed once: each row is written before read).
    let mut sc = [[0.0f32; NK_MAX]; G];
    for h in 0..x.s.heads {
        for (j, kr) in x.k.chunks_exact(d).take(NK_MAX).enumerate() {
            let Some(kh) = head::<DH_MODEL>(kr, h) else {
                return;
            };
            for (t, k) in kt.iter_mut().zip(kh.as_chunks::<2>().0) {
                if let Some(t) = t.get_mut(j) {
                    *t = pair(i16::from(k[0]), i16::from(k[1]));
                }
            }
        }
        let hd = Head {
            x: &x,
            h,
            kt: &kt,
            alpha,
        };
        let rows = x.q.chunks_exact(d).zip(out.chunks_exact_mut(d)).enumerate();
        let mut rows = rows.map(|(i, (q, o))| {
            let o = o
                .get_mut(h * DH_MODEL..)
                .and_then(|o| o.get_mut(..DH_MODEL));
            Some((head::<DH_MODEL>(q, h)?, o?, i))
        });
        // Whole groups, then the rest one query at a time.
        for _ in 0..x.s.nq / G {
            let g: [Query<'_>; G] = core::array::from_fn(|_| rows.next().flatten());
            group(&hd, &mut sc, g, &mut finish);
        }
        for r in rows {
            group(&hd, &mut sc, [r], &mut finish);
        }
    }
}

/// Head `h`'s features of a row.
#[inline(always)]
fn head<const DH: usize>(row: &[i8], h: usize) -> Option<&[i8; DH]> {
    row.get(h * DH..)?.first_chunk::<DH>()
}

/// `8` int32 from an array.
#[inline(always)]
fn load8(a: &[i32; 8]) -> __m256i {
    // SAFETY: `a` is 32 readable bytes; `loadu` needs no alignment.
    unsafe { _mm256_loadu_si256(a.as_ptr().cast()) }
}

/// One head of a call: the arguments, the head, its transposed K block
/// and the score scale.
struct Head<'a, 'b> {
    x: &'a Args<'b>,
    h: usize,
    kt: &'a [[i32; NK_MAX]; PAIRS],
    alpha: f32,
}

/// A query of a group: its head features, its output head and its index.
type Query<'a> = Option<(&'a [i8; DH_MODEL], &'a mut [i8], usize)>;

/// `L` queries of a head: scores, softmax, weighted values, handed to
/// `finish`.
#[target_feature(enable = "avx2")]
fn group<const L: usize>(
    hd: &Head<'_, '_>,
    sc: &mut [[f32; NK_MAX]; G],
    qo: [Query<'_>; L],
    finish: &mut impl FnMut(usize, usize, &[f32], &mut [i8]),
) {
    let Head { x, h, kt, alpha } = *hd;
    let nk = x.s.nk;
    let (zq, zk) = (i16::from(x.q_q.zero_point), i32::from(x.k_q.zero_point));
    let chunks = nk.div_ceil(8);
    for (s, qo) in sc.iter_mut().zip(&qo) {
        let Some((q, _, _)) = qo else { continue };
        // Σ (q − zq)(k − zk) = Σ (q − zq)·k − zk·Σ (q − zq), exact in i32.
        let qz = q.map(|v| i16::from(v) - zq);
        let qsum = qz.iter().fold(0i32, |s, &z| s + i32::from(z));
        let qb: [__m256i; PAIRS] = core::array::from_fn(|p| {
            let z = qz.get(2 * p..).and_then(|z| z.first_chunk::<2>());
            _mm256_set1_epi32(z.map_or(0, |z| pair(z[0], z[1])))
        });
        let zkq = _mm256_set1_epi32(zk * qsum);
        let a = _mm256_set1_ps(alpha);
        for c in 0..chunks {
            let mut acc = _mm256_setzero_si256();
            for (b, t) in qb.iter().zip(kt) {
                if let Some(t) = t.as_chunks::<8>().0.get(c) {
                    acc = _mm256_add_epi32(acc, _mm256_madd_epi16(*b, load8(t)));
                }
            }
            let f = _mm256_mul_ps(_mm256_cvtepi32_ps(_mm256_sub_epi32(acc, zkq)), a);
            if let Some(s) = s.as_chunks_mut::<8>().0.get_mut(c) {
                // SAFETY: `s` is 32 writable bytes; `storeu` needs no alignment.
                unsafe { _mm256_storeu_ps(s.as_mut_ptr(), f) };
            }
        }
    }
    if L == G {
        // A whole group: its rows' softmaxes side by side (a garbage row of
        // a missing query is harmless: its output is never formed).
        softmax_rows4(Isa::Avx2, sc, nk);
    } else {
        for s in sc.iter_mut().take(L) {
            softmax_row(s.get_mut(..nk).unwrap_or(&mut []));
        }
    }
    let zv = _mm256_set1_epi32(i32::from(x.v_q.zero_point));
    let mut acc: [[__m256; 2]; L] = [[_mm256_setzero_ps(); 2]; L];
    for (j, vr) in x.v.chunks_exact(x.s.d).take(nk).enumerate() {
        let Some(vh) = head::<DH_MODEL>(vr, h) else {
            return;
        };
        let half = |k: &[i8; 8]| {
            // SAFETY: `k` is 8 readable bytes, what `loadl_epi64` reads.
            let b = unsafe { _mm_loadl_epi64(k.as_ptr().cast()) };
            _mm256_cvtepi32_ps(_mm256_sub_epi32(_mm256_cvtepi8_epi32(b), zv))
        };
        let (lo, hi) = vh.split_at(8);
        let (Some(lo), Some(hi)) = (lo.first_chunk::<8>(), hi.first_chunk::<8>()) else {
            return;
        };
        let v = [half(lo), half(hi)];
        for (a, s) in acc.iter_mut().zip(sc.iter()) {
            let p = _mm256_set1_ps(s.get(j).copied().unwrap_or(0.0));
            for (a, &v) in a.iter_mut().zip(&v) {
                *a = _mm256_add_ps(*a, _mm256_mul_ps(p, v));
            }
        }
    }
    for (a, qo) in acc.iter().zip(qo) {
        let Some((_, o, i)) = qo else { continue };
        let mut f = [0.0f32; DH_MODEL];
        for (a, f) in a.iter().zip(f.as_chunks_mut::<8>().0) {
            // SAFETY: `f` is 32 writable bytes; `storeu` needs no alignment.
            unsafe { _mm256_storeu_ps(f.as_mut_ptr(), *a) };
        }
        finish(i, h, &f, o);
    }
}

/// Two int16 values as the pair of one int32 lane (first one low, as
/// `vpmaddwd` pairs them).
#[inline(always)]
fn pair(a: i16, b: i16) -> i32 {
    i32::from(a as u16) | (i32::from(b as u16) << 16)
}

/// [`super::heads`] at any head width, compiled for AVX2 (the loops of
/// [`by_width`] inline into it).
#[target_feature(enable = "avx2")]
pub(super) fn heads_avx2(
    a: Args<'_>,
    dh: usize,
    scores: &mut [f32],
    out: &mut [i8],
    finish: impl FnMut(usize, usize, &[f32], &mut [i8]),
) -> Result<(), KernelError> {
    by_width(a, dh, scores, out, finish)
}
