//! The shared engine of the optimised int8 kernels: int8 weight rows (read
//! in place, `[out][len]`) times int16 columns (the caller's `x − x_zp`,
//! zero where a tap is padding), exact int32 sums, register-blocked `R`
//! output channels × [`COLS`] columns (CMSIS-NN's `mat_mult` blocking; each
//! loaded column serves `R` channels, each widened weight vector four
//! columns).
//!
//! Exactness: every product `|w · c| ≤ 128 · 255` and a sum of at most
//! [`MAX_DOT_LEN`](super::super::MAX_DOT_LEN) of them fits in i32, so the
//! sum is the same integer whatever the order: the blocked SIMD sums equal
//! the reference kernels' sequential ones bit for bit.
//!
//! The instruction set is chosen once per product ([`isa::detected`]): the
//! whole blocked loop is instantiated inside a `#[target_feature]` function
//! of that level ([`x86`]), so the micro-kernel inlines into it and the
//! caller's `fill` / `emit` closures (im2col, requantisation) are compiled
//! for that level too. Elsewhere the portable loop (which LLVM vectorises).
//! Every available level is compared with the textbook dot by the tests.

use super::isa::{self, Isa};
use crate::kernels::KernelError;
use core::num::NonZeroUsize;

#[cfg(target_arch = "x86_64")]
mod x86;

/// Columns per block.
pub const COLS: usize = 4;

/// `acc[o][p] = Σ_i w[o][i] · c[p][i]` (o < 2, p < [`COLS`]), portable
/// (one zipped pass: on the Cortex-M7 this form costs ~20 % fewer
/// instructions per plan than indexing the rows). All slices have the same
/// length (callers guarantee it).
#[inline(always)]
pub(crate) fn dot_portable(w: [&[i8]; 2], c: [&[i16]; COLS]) -> [[i32; COLS]; 2] {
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

/// The blocked loop, generic over the micro-kernel `dot` (`R` channels ×
/// [`COLS`] columns); `cols` is the [`COLS`] · `len` column scratch and
/// `w` holds whole rows (checked by the callers). Inlined into each ISA's
/// entry point so everything in it is compiled for that ISA.
#[inline(always)]
#[allow(clippy::too_many_arguments)] // the product's shape + its closures
fn blocks<const R: usize>(
    w: &[i8],
    n_out: usize,
    len: NonZeroUsize,
    n_cols: usize,
    cols: &mut [i16],
    mut fill: impl Fill,
    mut emit: impl FnMut(usize, usize, &[i32]),
    dot: impl Fn([&[i8]; R], [&[i16]; COLS]) -> [[i32; COLS]; R],
) {
    let len = len.get();
    let full = n_cols - n_cols % COLS;
    // Every full block with a constant `COLS`, so the callers' closures
    // are compiled for exactly `COLS` sums there (no per-block length
    // logic); then the short last block.
    for j0 in (0..full).step_by(COLS) {
        block(w, n_out, len, cols, &mut fill, &mut emit, &dot, j0, COLS);
    }
    if full < n_cols {
        block(
            w,
            n_out,
            len,
            cols,
            &mut fill,
            &mut emit,
            &dot,
            full,
            n_cols - full,
        );
    }
}

/// One block of [`blocks`]: columns `j0 ..`, `valid ≤ COLS` of them real.
#[inline(always)]
#[allow(clippy::too_many_arguments)] // blocks' state + the block
fn block<const R: usize>(
    w: &[i8],
    n_out: usize,
    len: usize,
    cols: &mut [i16],
    fill: &mut impl Fill,
    emit: &mut impl FnMut(usize, usize, &[i32]),
    dot: &impl Fn([&[i8]; R], [&[i16]; COLS]) -> [[i32; COLS]; R],
    j0: usize,
    valid: usize,
) {
    fill.fill(j0, valid, len, cols);
    // Plain loops, not `array::map`: it is not always inlined here.
    let mut c: [&[i16]; COLS] = [&[]; COLS];
    for (c, col) in c.iter_mut().zip(cols.chunks_exact(len)) {
        *c = col;
    }
    let mut wr = w.chunks_exact(len);
    let mut last: &[i8] = &[];
    for o in (0..n_out).step_by(R) {
        // A short last group repeats its last row; the twins are dropped.
        let mut rows: [&[i8]; R] = [&[]; R];
        for r in rows.iter_mut() {
            if let Some(row) = wr.next() {
                last = row;
            }
            *r = last;
        }
        let acc = dot(rows, c);
        for (dy, a) in acc.iter().enumerate().take((n_out - o).min(R)) {
            emit(o + dy, j0, a.get(..valid).unwrap_or(&[]));
        }
    }
}

/// The blocked product: for every block of [`COLS`] columns, `fill(j,
/// col)` writes column `j` (`len` values; columns `j ≥ n_cols` of the last
/// block are zeroed and never emitted), then every output channel `o <
/// n_out` gets `emit(o, j0, sums)` with `sums[p] = Σ_i w_row(o)[i] ·
/// col_{j0+p}[i]` for the block's valid columns (so an output stage reads
/// each channel's parameters once per block). `w` holds `n_out` rows of
/// `len` weights. Work depends only on the sizes.
pub(crate) fn gemm_s8_blocks(
    w: &[i8],
    n_out: usize,
    len: usize,
    n_cols: usize,
    scratch: &mut [i16],
    fill: impl FnMut(usize, &mut [i16]),
    emit: impl FnMut(usize, usize, &[i32]),
) -> Result<(), KernelError> {
    gemm_s8_isa(isa::detected(), w, n_out, len, n_cols, scratch, fill, emit)
}

/// [`gemm_s8_blocks`] with the instruction set `isa` (clamped to
/// [`isa::detected`]; the tests run every level).
#[allow(clippy::too_many_arguments)] // gemm_s8_blocks' arguments + the level
pub(crate) fn gemm_s8_isa(
    isa: Isa,
    w: &[i8],
    n_out: usize,
    len: usize,
    n_cols: usize,
    scratch: &mut [i16],
    fill: impl FnMut(usize, &mut [i16]),
    emit: impl FnMut(usize, usize, &[i32]),
) -> Result<(), KernelError> {
    gemm_s8_fill(isa, w, n_out, len, n_cols, scratch, Columns(fill), emit)
}

/// [`gemm_s8_isa`] with a whole block's columns at once: `fill(j0, valid,
/// cols)` writes columns `j0 .. j0 + valid` to the [`COLS`] × `len` values
/// of `cols` (column `p` at `p · len`) and zeroes the other columns (for a
/// gather that reads several columns from one contiguous run of the input).
#[allow(clippy::too_many_arguments)] // gemm_s8_isa's arguments
pub(crate) fn gemm_s8_block_fill(
    isa: Isa,
    w: &[i8],
    n_out: usize,
    len: usize,
    n_cols: usize,
    scratch: &mut [i16],
    fill: impl FnMut(usize, usize, &mut [i16]),
    emit: impl FnMut(usize, usize, &[i32]),
) -> Result<(), KernelError> {
    gemm_s8_fill(isa, w, n_out, len, n_cols, scratch, Block(fill), emit)
}

/// How a block's columns are written (the block-filling engine's `fill`).
pub(crate) trait Fill {
    /// Columns `j0 .. j0 + valid` into `cols` (`COLS` × `len`), the rest 0.
    fn fill(&mut self, j0: usize, valid: usize, len: usize, cols: &mut [i16]);
}

/// A column-at-a-time `fill(j, col)` (zeroes the padding columns itself).
struct Columns<F>(F);

impl<F: FnMut(usize, &mut [i16])> Fill for Columns<F> {
    #[inline(always)]
    fn fill(&mut self, j0: usize, valid: usize, len: usize, cols: &mut [i16]) {
        let Some(len) = NonZeroUsize::new(len) else {
            return;
        };
        for (p, col) in cols.chunks_exact_mut(len.get()).enumerate() {
            if p < valid {
                (self.0)(j0 + p, col);
            } else {
                col.iter_mut().for_each(|v| *v = 0);
            }
        }
    }
}

/// A whole-block `fill(j0, valid, cols)`.
struct Block<F>(F);

impl<F: FnMut(usize, usize, &mut [i16])> Fill for Block<F> {
    #[inline(always)]
    fn fill(&mut self, j0: usize, valid: usize, _: usize, cols: &mut [i16]) {
        (self.0)(j0, valid, cols);
    }
}

/// The engine behind [`gemm_s8_isa`] and [`gemm_s8_block_fill`].
#[allow(clippy::too_many_arguments)] // gemm_s8_isa's arguments
fn gemm_s8_fill(
    isa: Isa,
    w: &[i8],
    n_out: usize,
    len: usize,
    n_cols: usize,
    scratch: &mut [i16],
    fill: impl Fill,
    emit: impl FnMut(usize, usize, &[i32]),
) -> Result<(), KernelError> {
    let Some(lenn) = NonZeroUsize::new(len) else {
        return Err(KernelError::WeightLen);
    };
    if n_out == 0 || Some(w.len()) != n_out.checked_mul(len) {
        return Err(KernelError::WeightLen);
    }
    let cols = scratch
        .get_mut(..COLS * len)
        .ok_or(KernelError::ScratchLen)?;
    let isa = isa.min(isa::detected());
    #[cfg(target_arch = "x86_64")]
    #[allow(unsafe_code)]
    match isa {
        // SAFETY (all three): `isa` is at most `isa::detected()`, which saw
        // the level's features in cpuid (and the OS saving YMM state);
        // SSE2 is part of the x86_64 baseline.
        Isa::AvxVnni => return unsafe { x86::gemm_vnni(w, n_out, lenn, n_cols, cols, fill, emit) },
        Isa::Avx2 => return unsafe { x86::gemm_avx2(w, n_out, lenn, n_cols, cols, fill, emit) },
        Isa::Sse2 => return unsafe { x86::gemm_sse2(w, n_out, lenn, n_cols, cols, fill, emit) },
        Isa::Portable => {}
    }
    let _ = isa;
    blocks::<2>(w, n_out, lenn, n_cols, cols, fill, emit, dot_portable);
    Ok(())
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::indexing_slicing, clippy::panic)]
mod tests {
    use super::*;
    use crate::kernels::testutil::Rng;

    const MAXW: usize = 9 * 70;
    const MAXX: usize = 9 * 70;

    /// Every level's product equals a textbook i64 dot for every
    /// (channel, column), emitted exactly once, over all tail lengths of
    /// the 8- and 16-lane kernels (len 1..=70), channel counts that leave
    /// every remainder of the channel blocking, partial column blocks and
    /// extreme values (−128 · −255 everywhere, i.e. the largest sums).
    #[test]
    fn every_level_equals_the_textbook_product() {
        let mut rng = Rng::new(61);
        let mut w = [0i8; MAXW];
        let mut x = [0i16; MAXX];
        let mut scratch = [0i16; COLS * 70];
        for len in 1..=70usize {
            for case in 0..3 {
                let n_out = 1 + (len + case) % 9;
                let n_cols = 1 + (len * 3 + case) % 9;
                let extreme = case == 2 && len % 3 == 0;
                for v in w[..n_out * len].iter_mut() {
                    *v = if extreme { -128 } else { rng.i8() };
                }
                for v in x[..n_cols * len].iter_mut() {
                    *v = if extreme {
                        -255
                    } else {
                        rng.range_i32(-255, 255) as i16
                    };
                }
                for isa in Isa::available() {
                    let mut seen = [[None; 9]; 9];
                    let w = &w[..n_out * len];
                    gemm_s8_isa(
                        isa,
                        w,
                        n_out,
                        len,
                        n_cols,
                        &mut scratch,
                        |j, c| c.copy_from_slice(&x[j * len..(j + 1) * len]),
                        |o, j0, acc| {
                            assert!(acc.len() <= COLS && j0 % COLS == 0);
                            for (p, &a) in acc.iter().enumerate() {
                                assert!(seen[o][j0 + p].is_none(), "{isa:?} twice");
                                seen[o][j0 + p] = Some(a);
                            }
                        },
                    )
                    .unwrap();
                    for o in 0..9 {
                        for j in 0..9 {
                            let want = (o < n_out && j < n_cols).then(|| {
                                (0..len)
                                    .map(|i| i64::from(w[o * len + i]) * i64::from(x[j * len + i]))
                                    .sum::<i64>()
                            });
                            let got = seen[o][j].map(i64::from);
                            assert_eq!(got, want, "{isa:?} len {len} n_out {n_out} o {o} j {j}");
                        }
                    }
                }
            }
        }
    }

    /// The longest dot a kernel accepts, all products at their extreme
    /// (−128 · −255, or −128 · 255 for the second column): the exact sums
    /// ±1 069 514 880 on every level (no pair-sum or accumulator overflow).
    #[test]
    fn the_longest_extreme_dot_is_exact_on_every_level() {
        const LEN: usize = crate::kernels::MAX_DOT_LEN;
        let w = [-128i8; LEN];
        let mut scratch = [0i16; COLS * LEN];
        let want = 128 * 255 * LEN as i64;
        for isa in Isa::available() {
            let mut got = [0i64; 2];
            let fill = |j: usize, c: &mut [i16]| c.fill([-255, 255][j]);
            gemm_s8_isa(isa, &w, 1, LEN, 2, &mut scratch, fill, |_, j0, acc| {
                for (p, &a) in acc.iter().enumerate() {
                    got[j0 + p] = i64::from(a);
                }
            })
            .unwrap();
            assert_eq!(got, [want, -want], "{isa:?}");
        }
    }

    /// Bad sizes are errors on every level, before any call of `fill`.
    #[test]
    fn bad_sizes_are_errors() {
        let w = [1i8; 55];
        let mut scratch = [0i16; COLS * 11];
        for isa in Isa::available() {
            let run = |w: &[i8], n_out, len, s: &mut [i16]| {
                gemm_s8_isa(
                    isa,
                    w,
                    n_out,
                    len,
                    3,
                    s,
                    |_, _| panic!(),
                    |_, _, _| panic!(),
                )
            };
            assert_eq!(
                run(&w, 5, 11, &mut scratch[1..]),
                Err(KernelError::ScratchLen)
            );
            assert_eq!(run(&w, 5, 10, &mut scratch), Err(KernelError::WeightLen));
            assert_eq!(run(&w, 0, 11, &mut scratch), Err(KernelError::WeightLen));
            assert_eq!(
                run(&w[..0], 0, 0, &mut scratch),
                Err(KernelError::WeightLen)
            );
        }
    }
}
