//! The shared engine of the optimised int8 kernels: int8 weight rows (read
//! in place, `[out][len]`) times int16 columns (the caller's `x − x_zp`,
//! zero where a tap is padding), exact int32 sums, register-blocked 2 output
//! channels × [`COLS`] columns (CMSIS-NN's `mat_mult` blocking; each loaded
//! column serves two channels, each widened weight vector four columns).
//!
//! Exactness: every product `|w · c| ≤ 128 · 255` and a sum of at most
//! [`MAX_DOT_LEN`](super::super::MAX_DOT_LEN) of them fits in i32, so the
//! sum is the same integer whatever the order: the blocked SIMD sums equal
//! the reference kernels' sequential ones bit for bit.
//!
//! On x86_64 the micro-kernel is SSE2 `pmaddwd` (part of the x86_64
//! baseline, so always present), or AVX2 `vpmaddwd` when the build enables
//! AVX2 (`-C target-cpu=x86-64-v3`); elsewhere a portable loop that LLVM
//! vectorises. The selected one and the portable one are compared by the
//! tests (run them with the same RUSTFLAGS to cover the AVX2 path).

use super::isa::{self, Isa};
use crate::kernels::KernelError;

/// Columns per block.
pub const COLS: usize = 4;

/// `acc[o][p] = Σ_i w[o][i] · c[p][i]` (o < 2, p < [`COLS`]), portable.
/// All slices have the same length (callers guarantee it).
#[inline(always)]
pub(crate) fn dot_2x4_portable(w: [&[i8]; 2], c: [&[i16]; COLS]) -> [[i32; COLS]; 2] {
    let mut a = [[0i32; COLS]; 2];
    let it = w[0]
        .iter()
        .zip(w[1])
        .zip(c[0])
        .zip(c[1])
        .zip(c[2])
        .zip(c[3]);
    for (((((&w0, &w1), &c0), &c1), &c2), &c3) in it {
        let (w0, w1) = (i32::from(w0), i32::from(w1));
        let c = [c0, c1, c2, c3].map(i32::from);
        for p in 0..COLS {
            a[0][p] = a[0][p].wrapping_add(w0 * c[p]);
            a[1][p] = a[1][p].wrapping_add(w1 * c[p]);
        }
    }
    a
}

/// The body of a SIMD [`dot_2x4`]: `$lanes`-lane chunks, `$load_w` /
/// `$load_c` widen a chunk of weights / columns to i16 lanes, `$madd` and
/// `$add` accumulate pair products in i32 lanes, `$hsum` reduces a lane
/// vector, `$tail` takes the elements past the last whole chunk.
#[cfg(target_arch = "x86_64")]
macro_rules! simd_dot_2x4 {
    ($w:expr, $c:expr, $lanes:literal, $zero:expr, $load_w:ident, $load_c:ident,
     $madd:ident, $add:ident, $hsum:ident, $tail:path) => {{
        let (w, c) = ($w, $c);
        let (w0, w0t) = w[0].as_chunks::<$lanes>();
        let (w1, w1t) = w[1].as_chunks::<$lanes>();
        let cc = c.map(|c| c.as_chunks::<$lanes>());
        let mut acc = [[$zero; COLS]; 2];
        let [(c0, _), (c1, _), (c2, _), (c3, _)] = cc;
        let it = w0.iter().zip(w1).zip(c0).zip(c1).zip(c2).zip(c3);
        for (((((a, b), c0), c1), c2), c3) in it {
            let (a, b) = ($load_w(a), $load_w(b));
            for (p, v) in [c0, c1, c2, c3].into_iter().enumerate() {
                let v = $load_c(v);
                acc[0][p] = $add(acc[0][p], $madd(a, v));
                acc[1][p] = $add(acc[1][p], $madd(b, v));
            }
        }
        let tail = $tail([w0t, w1t], cc.map(|(_, t)| t));
        let mut out = [[0i32; COLS]; 2];
        for o in 0..2 {
            for p in 0..COLS {
                out[o][p] = $hsum(acc[o][p]).wrapping_add(tail[o][p]);
            }
        }
        out
    }};
}

#[cfg(target_arch = "x86_64")]
mod sse2 {
    use super::COLS;
    use core::arch::x86_64::{
        __m128i, _mm_add_epi32, _mm_cvtsi128_si32, _mm_madd_epi16, _mm_set_epi16, _mm_set_epi64x,
        _mm_setzero_si128, _mm_shuffle_epi32, _mm_srai_epi16, _mm_unpacklo_epi8,
    };

    #[inline]
    #[target_feature(enable = "sse2")]
    fn load_i16(s: &[i16; 8]) -> __m128i {
        _mm_set_epi16(s[7], s[6], s[5], s[4], s[3], s[2], s[1], s[0])
    }

    /// 8 weights sign-extended to i16 lanes (byte duplicated, then shifted).
    #[inline]
    #[target_feature(enable = "sse2")]
    fn load_i8(s: &[i8; 8]) -> __m128i {
        let v = _mm_set_epi64x(0, i64::from_le_bytes(s.map(|b| b as u8)));
        _mm_srai_epi16(_mm_unpacklo_epi8(v, v), 8)
    }

    #[inline]
    #[target_feature(enable = "sse2")]
    fn hsum(v: __m128i) -> i32 {
        let s = _mm_add_epi32(v, _mm_shuffle_epi32(v, 0b01_00_11_10));
        let s = _mm_add_epi32(s, _mm_shuffle_epi32(s, 0b10_11_00_01));
        _mm_cvtsi128_si32(s)
    }

    /// [`super::dot_2x4_portable`] with `pmaddwd` over 8 lanes at a time.
    #[target_feature(enable = "sse2")]
    pub(crate) fn dot_2x4(w: [&[i8]; 2], c: [&[i16]; COLS]) -> [[i32; COLS]; 2] {
        simd_dot_2x4!(
            w,
            c,
            8,
            _mm_setzero_si128(),
            load_i8,
            load_i16,
            _mm_madd_epi16,
            _mm_add_epi32,
            hsum,
            super::dot_2x4_portable
        )
    }
}

/// AVX2: 16 lanes (chosen at run time by [`super::isa`]).
#[cfg(target_arch = "x86_64")]
mod avx2 {
    use super::COLS;
    use core::arch::x86_64::{
        __m256i, _mm256_add_epi32, _mm256_castsi256_si128, _mm256_cvtepi8_epi16,
        _mm256_extracti128_si256, _mm256_madd_epi16, _mm256_set_epi16, _mm256_setzero_si256,
        _mm_add_epi32, _mm_cvtsi128_si32, _mm_set_epi64x, _mm_shuffle_epi32,
    };

    #[inline]
    #[target_feature(enable = "avx2")]
    fn load_i16(s: &[i16; 16]) -> __m256i {
        _mm256_set_epi16(
            s[15], s[14], s[13], s[12], s[11], s[10], s[9], s[8], s[7], s[6], s[5], s[4], s[3],
            s[2], s[1], s[0],
        )
    }

    #[inline]
    #[target_feature(enable = "avx2")]
    fn load_i8(s: &[i8; 16]) -> __m256i {
        let b = s.map(|b| b as u8);
        let (lo, hi) = b.split_at(8);
        let word = |h: &[u8]| {
            let mut a = [0u8; 8];
            a.copy_from_slice(h);
            i64::from_le_bytes(a)
        };
        _mm256_cvtepi8_epi16(_mm_set_epi64x(word(hi), word(lo)))
    }

    #[inline]
    #[target_feature(enable = "avx2")]
    fn hsum(v: __m256i) -> i32 {
        let s = _mm_add_epi32(_mm256_castsi256_si128(v), _mm256_extracti128_si256(v, 1));
        let s = _mm_add_epi32(s, _mm_shuffle_epi32(s, 0b01_00_11_10));
        let s = _mm_add_epi32(s, _mm_shuffle_epi32(s, 0b10_11_00_01));
        _mm_cvtsi128_si32(s)
    }

    /// [`super::dot_2x4_portable`] with `vpmaddwd` over 16 lanes at a time.
    #[target_feature(enable = "avx2")]
    pub(super) fn dot_2x4(w: [&[i8]; 2], c: [&[i16]; COLS]) -> [[i32; COLS]; 2] {
        simd_dot_2x4!(
            w,
            c,
            16,
            _mm256_setzero_si256(),
            load_i8,
            load_i16,
            _mm256_madd_epi16,
            _mm256_add_epi32,
            hsum,
            super::sse2::dot_2x4
        )
    }
}

/// `acc[o][p] = Σ_i w[o][i] · c[p][i]` with the micro-kernel of `isa`
/// (callers pass [`isa::detected`] or a lower level). All slices have the
/// same length (callers guarantee it).
#[inline(always)]
pub(crate) fn dot_2x4(isa: Isa, w: [&[i8]; 2], c: [&[i16]; COLS]) -> [[i32; COLS]; 2] {
    #[cfg(target_arch = "x86_64")]
    #[allow(unsafe_code)]
    match isa {
        // SAFETY: `Isa::Avx2` is only ever at or below `isa::detected()`,
        // which saw AVX2 in cpuid (and the OS saving YMM state).
        Isa::Avx2 => return unsafe { avx2::dot_2x4(w, c) },
        // SAFETY: SSE2 is part of the x86_64 baseline.
        Isa::Sse2 => return unsafe { sse2::dot_2x4(w, c) },
        Isa::Portable => {}
    }
    let _ = isa;
    dot_2x4_portable(w, c)
}

/// The blocked product: for every block of [`COLS`] columns, `fill(j,
/// col)` writes column `j` (`len` values; columns `j ≥ n_cols` of the last
/// block are zeroed and never emitted), then every output channel `o <
/// n_out` gets `emit(o, j, Σ_i w_row(o)[i] · col_j[i])`. `w` holds `n_out`
/// rows of `len` weights. Work depends only on the sizes.
pub(crate) fn gemm_s8(
    w: &[i8],
    n_out: usize,
    len: usize,
    n_cols: usize,
    scratch: &mut [i16],
    fill: impl FnMut(usize, &mut [i16]),
    mut emit: impl FnMut(usize, usize, i32),
) -> Result<(), KernelError> {
    gemm_s8_blocks(w, n_out, len, n_cols, scratch, fill, |o, j0, acc| {
        for (p, &v) in acc.iter().enumerate() {
            emit(o, j0 + p, v);
        }
    })
}

/// [`gemm_s8`] emitting a channel's sums block by block: `emit(o, j0,
/// sums)` with the sums of columns `j0 .. j0 + sums.len()` (so an output
/// stage reads each channel's parameters once per block).
pub(crate) fn gemm_s8_blocks(
    w: &[i8],
    n_out: usize,
    len: usize,
    n_cols: usize,
    scratch: &mut [i16],
    mut fill: impl FnMut(usize, &mut [i16]),
    mut emit: impl FnMut(usize, usize, &[i32]),
) -> Result<(), KernelError> {
    if len == 0 || n_out == 0 || w.len() != n_out * len {
        return Err(KernelError::WeightLen);
    }
    let cols = scratch
        .get_mut(..COLS * len)
        .ok_or(KernelError::ScratchLen)?;
    let isa = isa::detected();
    for j0 in (0..n_cols).step_by(COLS) {
        for (p, col) in cols.chunks_exact_mut(len).enumerate() {
            if j0 + p < n_cols {
                fill(j0 + p, col);
            } else {
                col.iter_mut().for_each(|v| *v = 0);
            }
        }
        let mut cs = cols.chunks_exact(len);
        let c = [(); COLS].map(|_| cs.next().unwrap_or(&[]));
        let valid = (n_cols - j0).min(COLS);
        let mut wr = w.chunks_exact(len);
        for o in (0..n_out).step_by(2) {
            let w0 = wr.next().unwrap_or(&[]);
            // An odd last channel is paired with itself; its twin is dropped.
            let w1 = if o + 1 < n_out {
                wr.next().unwrap_or(&[])
            } else {
                w0
            };
            let acc = dot_2x4(isa, [w0, w1], c);
            for (dy, a) in acc.iter().enumerate().take((n_out - o).min(2)) {
                emit(o + dy, j0, a.get(..valid).unwrap_or(&[]));
            }
        }
    }
    Ok(())
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::indexing_slicing)]
mod tests {
    use super::*;
    use crate::kernels::testutil::Rng;

    /// The two micro-kernels and a textbook i64 dot agree on random data of
    /// every length 0..=40 (all tail lengths), extreme values included.
    #[test]
    fn micro_kernels_equal_the_textbook_dot() {
        let mut rng = Rng::new(61);
        for len in 0..=40usize {
            let mut w = [[0i8; 40]; 2];
            let mut c = [[0i16; 40]; COLS];
            for (i, r) in w.iter_mut().enumerate() {
                for v in r.iter_mut() {
                    *v = if len % 7 == 3 {
                        [-128, 127][i]
                    } else {
                        rng.i8()
                    };
                }
            }
            for r in c.iter_mut() {
                for v in r.iter_mut() {
                    *v = if len % 7 == 3 {
                        -255
                    } else {
                        rng.range_i32(-255, 255) as i16
                    };
                }
            }
            let ws = [&w[0][..len], &w[1][..len]];
            let cs = [&c[0][..len], &c[1][..len], &c[2][..len], &c[3][..len]];
            for isa in Isa::available() {
                let got = dot_2x4(isa, ws, cs);
                for o in 0..2 {
                    for p in 0..COLS {
                        let want: i64 = (0..len)
                            .map(|i| i64::from(w[o][i]) * i64::from(c[p][i]))
                            .sum();
                        assert_eq!(i64::from(got[o][p]), want, "{isa:?} len {len} o {o} p {p}");
                    }
                }
            }
        }
    }

    /// Odd channel and column counts: every (o, j) emitted once with its sum.
    #[test]
    fn gemm_emits_every_output_once() {
        let mut rng = Rng::new(62);
        let (n_out, len, n_cols) = (5usize, 11usize, 7usize);
        let mut w = [0i8; 55];
        w.iter_mut().for_each(|v| *v = rng.i8());
        let mut x = [[0i16; 11]; 7];
        for r in x.iter_mut() {
            r.iter_mut()
                .for_each(|v| *v = rng.range_i32(-255, 255) as i16);
        }
        let mut seen = [[None; 7]; 5];
        let mut scratch = [0i16; COLS * 11];
        gemm_s8(
            &w,
            n_out,
            len,
            n_cols,
            &mut scratch,
            |j, c| c.copy_from_slice(&x[j]),
            |o, j, a| {
                assert!(seen[o][j].is_none());
                seen[o][j] = Some(a);
            },
        )
        .unwrap();
        for o in 0..n_out {
            for j in 0..n_cols {
                let want: i32 = (0..len)
                    .map(|i| i32::from(w[o * len + i]) * i32::from(x[j][i]))
                    .sum();
                assert_eq!(seen[o][j], Some(want));
            }
        }
        assert_eq!(
            gemm_s8(
                &w,
                n_out,
                len,
                n_cols,
                &mut scratch[1..],
                |_, _| (),
                |_, _, _| ()
            ),
            Err(KernelError::ScratchLen)
        );
    }
}
