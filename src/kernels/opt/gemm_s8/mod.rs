//! The shared engine of the optimised int8 kernels: int8 weight rows (read
//! in place, `[out][len]`) times columns built from the input (the caller's
//! [`Fill`]), exact int32 sums, register-blocked `R` output channels ×
//! [`COLS`] columns (CMSIS-NN's `mat_mult` blocking; each loaded column
//! serves `R` channels, each weight vector four columns).
//!
//! Two column forms: int16 `x − x_zp` (zero where a tap is padding) for the
//! portable, SSE2 and AVX2 levels, and on the AVX-VNNI level the raw int8
//! inputs (a padding tap holds `x_zp`), which its `vpdpbusd` kernel reads
//! as `u = x + 128` against the raw int8 weights, then subtracts `(128 +
//! x_zp) · Σ_i w_i` per channel: `Σ w · (u − 128 − x_zp) = Σ w · (x −
//! x_zp)`, the padding taps giving 0.
//!
//! The AVX-VNNI level has a second byte engine for products with many
//! columns (≥ 8; pixels, tokens), the oneDNN layout: columns along the
//! vector lanes, weights broadcast. A block of 16 (or 8, where the scratch
//! has room for 8 only) columns is interleaved `[len / 4][16][4]`
//! ([`Fill::interleave`], flipped to `u8` once at fill time), and each
//! 4-tap group is one column load, one `vpbroadcastd` of each channel's 4
//! weights and one `vpdpbusd` per (channel, vector): each accumulator
//! holds one channel's sums of 8 consecutive columns, no horizontal
//! reduction (`x86::dot_bcast`).
//!
//! Exactness: every product `|w · c| ≤ 128 · 255` (also `|w · u|`, and the
//! correction is ≤ 255 · 128 per element) and a sum of at most
//! [`MAX_DOT_LEN`](super::super::MAX_DOT_LEN) of them fits in i32, so the
//! sum is the same integer whatever the order (wrapping adds included):
//! the blocked SIMD sums equal the reference kernels' sequential ones bit
//! for bit.
//!
//! The instruction set is chosen once per product ([`isa::detected`]): the
//! whole blocked loop is instantiated inside a `#[target_feature]` function
//! of that level ([`x86`]), so the micro-kernel inlines into it and the
//! caller's fill and `emit` closure (im2col, requantisation) are compiled
//! for that level too. Elsewhere the portable loop (which LLVM vectorises).
//! Every available level is compared with the textbook dot by the tests.

use super::isa::{self, Isa};
use crate::kernels::KernelError;
use core::num::NonZeroUsize;

#[cfg(target_arch = "x86_64")]
mod x86;

#[cfg(diffrefiner_arm_dsp)]
mod arm_dsp;

#[cfg(diffrefiner_neon)]
mod neon;

/// Columns per block.
pub const COLS: usize = 4;

/// A column value as the fills write it: `i16` is `x − x_zp` (padding 0),
/// `i8` the raw input `x` (padding `x_zp`: the byte engine's form).
pub(crate) trait Tap: Copy {
    /// An in-range tap of input `x`.
    fn tap(x: i8, zp: i8) -> Self;
    /// A padding tap.
    fn pad(zp: i8) -> Self;
    /// The value the byte kernels multiply (`x − x_zp`, resp. `x + 128`).
    fn value(self) -> i32;
}

impl Tap for i16 {
    #[inline(always)]
    fn tap(x: i8, zp: i8) -> i16 {
        i16::from(x) - i16::from(zp)
    }
    #[inline(always)]
    fn pad(_: i8) -> i16 {
        0
    }
    #[inline(always)]
    fn value(self) -> i32 {
        i32::from(self)
    }
}

impl Tap for i8 {
    #[inline(always)]
    fn tap(x: i8, _: i8) -> i8 {
        x
    }
    #[inline(always)]
    fn pad(zp: i8) -> i8 {
        zp
    }
    #[inline(always)]
    fn value(self) -> i32 {
        i32::from(self) + 128
    }
}

/// `acc[o][p] = Σ_i w[o][i] · c[p][i].value()` (o < 2, p < [`COLS`]),
/// portable (one zipped pass: on the Cortex-M7 this form costs ~20 % fewer
/// instructions per plan than indexing the rows). All slices have the same
/// length (callers guarantee it).
#[inline(always)]
pub(crate) fn dot_portable<T: Tap>(w: [&[i8]; 2], c: [&[T]; COLS]) -> [[i32; COLS]; 2] {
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
        let c = [c0, c1, c2, c3].map(T::value);
        for p in 0..COLS {
            a[0][p] = a[0][p].wrapping_add(w0 * c[p]);
            a[1][p] = a[1][p].wrapping_add(w1 * c[p]);
        }
    }
    a
}

/// How a product's columns are made from its input (the raw form is read
/// by the x86_64 AVX-VNNI level only).
#[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
pub(crate) trait Fill {
    /// Columns `j0 .. j0 + valid` into `cols` ([`COLS`] × `len`, column `p`
    /// at `p · len`) as `x − x_zp` (padding 0), the other columns 0.
    fn fill(&mut self, j0: usize, valid: usize, len: usize, cols: &mut [i16]);

    /// The input zero point if [`Self::raw`] gives the columns (then the
    /// AVX-VNNI level uses its byte engine).
    fn raw_zp(&self) -> Option<i8> {
        None
    }

    /// The [`COLS`] columns of block `j0` as raw inputs (a padding tap:
    /// `x_zp`), each `len` long (columns `≥ valid`: any `len` values, never
    /// emitted): written to `buf` (≥ [`COLS`] × `len`) or borrowed from the
    /// input. Only called when [`Self::raw_zp`] is `Some`.
    fn raw<'a>(
        &'a mut self,
        j0: usize,
        valid: usize,
        len: usize,
        buf: &'a mut [i8],
    ) -> [&'a [i8]; COLS] {
        let _ = (j0, valid, len, buf);
        [&[]; COLS]
    }

    /// Whether [`Self::interleave`] gives the columns (then the AVX-VNNI
    /// level's broadcast engine may take the product).
    const INTERLEAVE: bool = false;

    /// The `cols` (8 or [`BCAST_COLS`]) columns of block `j0` in the
    /// broadcast engine's layout, into `blk` (`len.div_ceil(4) · 4 · cols`
    /// bytes): byte `i` of column `p` at `(i / 4) · 4 · cols + 4 · p + i %
    /// 4`, as `u8` `x + 128` (`x ^ 0x80`; a padding tap `x_zp ^ 0x80`), the
    /// bytes past `len` of a column 0; columns `≥ valid`: any bytes, never
    /// emitted. `tmp` is at least `len` bytes (one column's room). Only
    /// called when [`Self::INTERLEAVE`] and [`Self::raw_zp`] is `Some`.
    #[allow(clippy::too_many_arguments)] // the block, its layout and the room
    fn interleave(
        &mut self,
        j0: usize,
        valid: usize,
        len: usize,
        cols: usize,
        blk: &mut [u8],
        tmp: &mut [i8],
    ) {
        let _ = (j0, valid, len, cols, blk, tmp);
    }
}

/// Most columns per block of the broadcast engine (two ymm of i32 sums;
/// one where the scratch has room for 8 only).
#[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
pub(crate) const BCAST_COLS: usize = 16;

/// Writes raw column `col` (`len` values) as column `p` of an
/// [`Fill::interleave`] block `blk` of `cols` columns: four bytes per
/// group, flipped to `u8`, the last group's bytes past `len` 0 (a 0 byte
/// adds nothing whatever weight it meets).
#[inline(always)]
#[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
pub(crate) fn put_column(blk: &mut [u8], cols: usize, p: usize, col: &[i8]) {
    let Some(step) = NonZeroUsize::new(4 * cols) else {
        return;
    };
    let at = 4 * p;
    for (grp, src) in blk.chunks_exact_mut(step.get()).zip(col.chunks(4)) {
        let Some(dst) = grp.get_mut(at..at + 4) else {
            return;
        };
        match <[i8; 4]>::try_from(src) {
            Ok(v) => dst.copy_from_slice(&v.map(|b| b as u8 ^ 0x80)),
            Err(_) => {
                for (i, d) in dst.iter_mut().enumerate() {
                    *d = src.get(i).map_or(0, |&b| b as u8 ^ 0x80);
                }
            }
        }
    }
}

/// `cols` (`COLS` × `len`) as its [`COLS`] columns.
#[inline(always)]
fn split<T>(cols: &[T], len: NonZeroUsize) -> [&[T]; COLS] {
    // Plain loops, not `array::map`: it is not always inlined here. Split
    // off one by one: zipped, `chunks_exact` divides by its chunk size,
    // and inlined into large callers LLVM keeps that division's zero check
    // (a panic site, scripts/panic-sites.sh) though `len` is non-zero.
    let mut c: [&[T]; COLS] = [&[]; COLS];
    let mut rest = cols;
    for c in c.iter_mut() {
        let Some((col, tail)) = rest.split_at_checked(len.get()) else {
            break;
        };
        *c = col;
        rest = tail;
    }
    c
}

/// A [`Fill::raw`] that copies: `f` writes the block's columns to the
/// first [`COLS`] × `len` values of `buf`, which are then the columns.
#[inline(always)]
#[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
pub(crate) fn raw_into(buf: &mut [i8], len: usize, f: impl FnOnce(&mut [i8])) -> [&[i8]; COLS] {
    let (Some(lenn), Some(buf)) = (NonZeroUsize::new(len), buf.get_mut(..COLS * len)) else {
        return [&[]; COLS];
    };
    f(buf);
    split(buf, lenn)
}

/// A [`Fill`] by columns: `col(j, column)` for `j0 .. j0 + valid`, the
/// block's other columns zeroed (the first [`COLS`] × `len` values of
/// `cols`, all the fills are given).
///
/// The columns are split off one by one with `split_at_mut_checked`, a
/// loop of constant length: `chunks_exact_mut` asserts a non-zero chunk
/// size, and inlined into the Cortex-M7's DSP block loop LLVM kept that
/// assertion (a `panic_fmt` on the plan path, scripts/panic-sites.sh)
/// despite the `len == 0` return before it.
#[inline(always)]
pub(crate) fn fill_columns<T: Tap>(
    j0: usize,
    valid: usize,
    len: usize,
    cols: &mut [T],
    mut col: impl FnMut(usize, &mut [T]),
) {
    if len == 0 {
        return;
    }
    let mut rest = cols;
    for p in 0..COLS {
        let Some((c, tail)) = rest.split_at_mut_checked(len) else {
            return;
        };
        rest = tail;
        if p < valid {
            col(j0 + p, c);
        } else {
            c.iter_mut().for_each(|v| *v = T::pad(0));
        }
    }
}

/// Where a block's columns come from: a [`Fill`] into int16 scratch, or its
/// raw form.
trait Source {
    type C;
    fn cols(&mut self, j0: usize, valid: usize) -> [&[Self::C]; COLS];
}

/// The int16 columns of a [`Fill`], in `cols` (`COLS` × `len`).
struct Wide<'s, F> {
    fill: F,
    len: NonZeroUsize,
    cols: &'s mut [i16],
}

impl<F: Fill> Source for Wide<'_, F> {
    type C = i16;
    #[inline(always)]
    fn cols(&mut self, j0: usize, valid: usize) -> [&[i16]; COLS] {
        self.fill.fill(j0, valid, self.len.get(), self.cols);
        split(self.cols, self.len)
    }
}

/// The raw columns of a [`Fill`] ([`Fill::raw`]), `buf` its scratch.
#[cfg(any(target_arch = "x86_64", diffrefiner_neon))]
struct Raw<'s, F> {
    fill: F,
    len: NonZeroUsize,
    buf: &'s mut [i8],
}

#[cfg(any(target_arch = "x86_64", diffrefiner_neon))]
impl<F: Fill> Source for Raw<'_, F> {
    type C = i8;
    #[inline(always)]
    fn cols(&mut self, j0: usize, valid: usize) -> [&[i8]; COLS] {
        self.fill.raw(j0, valid, self.len.get(), self.buf)
    }
}

/// The blocked loop, generic over the column source and the micro-kernel
/// `dot(o, rows, cols)` (`R` channels from `o` × [`COLS`] columns); `w`
/// holds whole rows (checked by the callers). Inlined into each ISA's entry
/// point so everything in it is compiled for that ISA.
#[inline(always)]
fn blocks<const R: usize, S: Source>(
    w: &[i8],
    n_out: usize,
    len: NonZeroUsize,
    n_cols: usize,
    mut src: S,
    mut emit: impl FnMut(usize, usize, &[i32]),
    dot: impl Fn(usize, [&[i8]; R], [&[S::C]; COLS]) -> [[i32; COLS]; R],
) {
    let full = n_cols - n_cols % COLS;
    // Every full block with a constant `COLS`, so the callers' closures
    // are compiled for exactly `COLS` sums there (no per-block length
    // logic); then the short last block.
    for j0 in (0..full).step_by(COLS) {
        block(w, n_out, len, &mut src, &mut emit, &dot, j0, COLS);
    }
    if full < n_cols {
        block(
            w,
            n_out,
            len,
            &mut src,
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
fn block<const R: usize, S: Source>(
    w: &[i8],
    n_out: usize,
    len: NonZeroUsize,
    src: &mut S,
    emit: &mut impl FnMut(usize, usize, &[i32]),
    dot: &impl Fn(usize, [&[i8]; R], [&[S::C]; COLS]) -> [[i32; COLS]; R],
    j0: usize,
    valid: usize,
) {
    let c = src.cols(j0, valid);
    // The rows split off one by one (as in `split`: no `chunks_exact`
    // assertion left on the plan path).
    let mut wr = w;
    let mut last: &[i8] = &[];
    for o in (0..n_out).step_by(R) {
        // A short last group repeats its last row; the twins are dropped.
        let mut rows: [&[i8]; R] = [&[]; R];
        for r in rows.iter_mut() {
            if let Some((row, tail)) = wr.split_at_checked(len.get()) {
                last = row;
                wr = tail;
            }
            *r = last;
        }
        let acc = dot(o, rows, c);
        for (dy, a) in acc.iter().enumerate().take((n_out - o).min(R)) {
            emit(o + dy, j0, a.get(..valid).unwrap_or(&[]));
        }
    }
}

/// The blocked product with the instruction set `isa` (clamped to
/// [`isa::machine`]; the tests run every level): for every block of
/// [`COLS`] columns, `fill` makes the block's columns (`len` values each;
/// columns `j ≥ n_cols` of the last block are never emitted), then every
/// output channel `o < n_out` gets `emit(o, j0, sums)` with `sums[p] = Σ_i
/// w_row(o)[i] · (x − x_zp)` over column `j0 + p`'s taps (padding: 0), for
/// the block's valid columns (so an output stage reads each channel's
/// parameters once per block). `w` holds `n_out` rows of `len` weights,
/// `scratch` at least [`COLS`] × `len` values (the broadcast engine takes
/// products whose block fits in it: `16 · ⌈len / 4⌉ · 4` bytes for 16
/// columns, half for 8). Work depends only on the sizes.
#[allow(clippy::too_many_arguments)] // the product's shape, scratch, fill and output stage
#[inline(always)]
pub(crate) fn gemm_s8(
    isa: Isa,
    w: &[i8],
    n_out: usize,
    len: usize,
    n_cols: usize,
    scratch: &mut [i16],
    fill: impl Fill,
    emit: impl FnMut(usize, usize, &[i32]),
) -> Result<(), KernelError> {
    gemm_s8_blocks::<false, _>(isa, w, n_out, len, n_cols, scratch, fill, emit)
}

/// [`gemm_s8`], whose `emit` may get up to [`BCAST_COLS`] sums at a time
/// if `WIDE` (the broadcast engine's whole blocks; `j0` still a multiple
/// of [`COLS`]).
#[allow(clippy::too_many_arguments)] // gemm_s8's arguments
#[inline(always)]
pub(crate) fn gemm_s8_blocks<const WIDE: bool, F: Fill>(
    isa: Isa,
    w: &[i8],
    n_out: usize,
    len: usize,
    n_cols: usize,
    scratch: &mut [i16],
    fill: F,
    emit: impl FnMut(usize, usize, &[i32]),
) -> Result<(), KernelError> {
    let Some(lenn) = NonZeroUsize::new(len) else {
        return Err(KernelError::WeightLen);
    };
    if n_out == 0 || Some(w.len()) != n_out.checked_mul(len) {
        return Err(KernelError::WeightLen);
    }
    if scratch.len() < COLS * len {
        return Err(KernelError::ScratchLen);
    }
    let isa = isa.min(isa::machine());
    // The byte engines take the whole scratch (the broadcast engine's
    // padded block may need more than `COLS · len`), the others `COLS ·
    // len` (their fills write all of it).
    #[cfg(target_arch = "x86_64")]
    let bytes = 2 * scratch.len();
    #[cfg(target_arch = "x86_64")]
    if isa == Isa::AvxVnni {
        if let Some(zp) = fill
            .raw_zp()
            .filter(|_| x86::raw_fits(len, n_out, n_cols, bytes, F::INTERLEAVE))
        {
            // SAFETY: `isa` is at most `isa::machine()`, which saw
            // AVX2 + AVX-VNNI in cpuid (and the OS saving YMM state).
            #[allow(unsafe_code)]
            return unsafe {
                x86::gemm_vnni_raw::<WIDE, _>(w, n_out, lenn, n_cols, zp, scratch, fill, emit)
            };
        }
    }
    // Arm DSP: `smlad` on word-aligned columns of an even length (else the
    // portable loop).
    #[cfg(diffrefiner_arm_dsp)]
    if isa == Isa::Dsp {
        if let Some(cols) = arm_dsp::word_aligned(scratch, len) {
            arm_dsp::gemm(w, n_out, lenn, n_cols, cols, fill, emit);
            return Ok(());
        }
    }
    let cols = scratch
        .get_mut(..COLS * len)
        .ok_or(KernelError::ScratchLen)?;
    // aarch64 with the dot product extension: `sdot` on the raw int8
    // columns, where the fill has them (else the NEON level).
    #[cfg(diffrefiner_neon)]
    if isa == Isa::Sdot {
        if let Some(zp) = fill.raw_zp().filter(|_| neon::sdot_fits(len, n_out)) {
            // SAFETY: `isa` is at most `isa::machine()`, which read the
            // dot product extension in ID_AA64ISAR0_EL1; NEON is the build's.
            #[allow(unsafe_code)]
            unsafe {
                neon::gemm_sdot(w, n_out, lenn, n_cols, zp, fill, emit)
            };
            return Ok(());
        }
    }
    #[cfg(diffrefiner_neon)]
    if isa >= Isa::Neon {
        // SAFETY: the build has `neon` (the cfg above).
        #[allow(unsafe_code)]
        unsafe {
            neon::gemm(w, n_out, lenn, n_cols, cols, fill, emit)
        };
        return Ok(());
    }
    #[cfg(target_arch = "x86_64")]
    #[allow(unsafe_code)]
    match isa {
        // SAFETY (all three): `isa` is at most `isa::machine()`, which saw
        // the level's features in cpuid (and the OS saving YMM state);
        // SSE2 is part of the x86_64 baseline.
        Isa::AvxVnni => {
            return unsafe { x86::gemm_vnni(w, n_out, lenn, n_cols, cols, fill, emit) };
        }
        Isa::Avx2 => return unsafe { x86::gemm_avx2(w, n_out, lenn, n_cols, cols, fill, emit) },
        Isa::Sse2 => return unsafe { x86::gemm_sse2(w, n_out, lenn, n_cols, cols, fill, emit) },
        Isa::Portable | Isa::Dsp | Isa::Neon | Isa::Sdot => {}
    }
    let _ = isa;
    let src = Wide {
        fill,
        len: lenn,
        cols,
    };
    blocks::<2, _>(w, n_out, lenn, n_cols, src, emit, |_, w, c| {
        dot_portable(w, c)
    });
    Ok(())
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::panic)]
mod tests {
    use super::*;
    use crate::kernels::testutil::Rng;

    /// A test product's input: column `j` is `x[j · len ..][..len]`, its
    /// taps with `pad` set padding; the raw form (the byte engine) only if
    /// `raw`.
    struct Given<'a> {
        x: &'a [i8],
        pad: &'a [bool],
        zp: i8,
        raw: bool,
    }

    impl Given<'_> {
        fn column<T: Tap>(&self, j: usize, col: &mut [T]) {
            let at = j * col.len();
            for (i, c) in col.iter_mut().enumerate() {
                *c = if self.pad[at + i] {
                    T::pad(self.zp)
                } else {
                    T::tap(self.x[at + i], self.zp)
                };
            }
        }
    }

    impl Fill for Given<'_> {
        fn fill(&mut self, j0: usize, valid: usize, len: usize, cols: &mut [i16]) {
            fill_columns(j0, valid, len, cols, |j, c| self.column(j, c));
        }
        fn raw_zp(&self) -> Option<i8> {
            self.raw.then_some(self.zp)
        }
        fn raw<'a>(
            &'a mut self,
            j0: usize,
            valid: usize,
            len: usize,
            buf: &'a mut [i8],
        ) -> [&'a [i8]; COLS] {
            raw_into(buf, len, |b| {
                fill_columns(j0, valid, len, b, |j, c| self.column(j, c));
            })
        }
        const INTERLEAVE: bool = true;
        fn interleave(
            &mut self,
            j0: usize,
            valid: usize,
            len: usize,
            cols: usize,
            blk: &mut [u8],
            tmp: &mut [i8],
        ) {
            for p in 0..valid {
                self.column(j0 + p, &mut tmp[..len]);
                put_column(blk, cols, p, &tmp[..len]);
            }
        }
    }

    /// Every level's product (both column forms; on AVX-VNNI the raw form
    /// of many columns is the broadcast engine, whose whole blocks
    /// `gemm_s8_blocks::<true, _>` emits: checked to happen) equals a textbook i64
    /// `Σ w · (x − zp)` over the non-padding taps for every (channel,
    /// column), emitted exactly once, over all tail lengths of the 8-, 16-
    /// and 32-lane kernels and of the broadcast engine's 4-tap groups (len
    /// 1..=70), channel counts that leave every remainder of the channel
    /// blockings (1 ..= 13), column counts across 0..=2 whole blocks of 8
    /// plus every tail, zero points across −128..=127, random padding, and
    /// extreme values (weights −128 with inputs −128 at zero point 127,
    /// weights 127 with inputs 127 at −128: the largest sums).
    #[test]
    fn every_level_equals_the_textbook_product() {
        const O: usize = 13;
        const J: usize = 19;
        let mut rng = Rng::new(61);
        let mut w = [0i8; O * 70];
        let mut x = [0i8; J * 70];
        let mut pad = [false; J * 70];
        // Room for the broadcast engine's block at every len ≤ 72.
        let mut scratch = [0i16; COLS * 72];
        for len in 1..=70usize {
            for case in 0..4 {
                let n_out = 1 + (len * 5 + case) % O;
                let n_cols = 1 + (len * 3 + case) % J;
                let extreme = case >= 2 && len % 3 == 0;
                let zp = match case {
                    _ if extreme => [127, -128][case - 2],
                    0 => [-128, 127, 0][len % 3],
                    _ => rng.i8(),
                };
                for v in w[..n_out * len].iter_mut() {
                    *v = if extreme {
                        [-128, 127][case - 2]
                    } else {
                        rng.i8()
                    };
                }
                for (v, p) in x[..n_cols * len].iter_mut().zip(&mut pad) {
                    *v = if extreme {
                        [-128, 127][case - 2]
                    } else {
                        rng.i8()
                    };
                    *p = !extreme && case == 1 && rng.range_i32(0, 4) == 0;
                }
                for isa in Isa::available() {
                    for (raw, wide) in [(false, false), (true, false), (true, true)] {
                        let mut seen = [[None; J]; O];
                        let mut widest = 0;
                        let w = &w[..n_out * len];
                        let fill = Given {
                            x: &x,
                            pad: &pad,
                            zp,
                            raw,
                        };
                        let emit = |o: usize, j0: usize, acc: &[i32]| {
                            let most = if wide { BCAST_COLS } else { COLS };
                            assert!(acc.len() <= most && j0.is_multiple_of(COLS));
                            widest = widest.max(acc.len());
                            for (p, &a) in acc.iter().enumerate() {
                                assert!(seen[o][j0 + p].is_none(), "{isa:?} twice");
                                seen[o][j0 + p] = Some(a);
                            }
                        };
                        let run = match wide {
                            true => gemm_s8_blocks::<true, _>,
                            false => gemm_s8_blocks::<false, _>,
                        };
                        run(isa, w, n_out, len, n_cols, &mut scratch, fill, emit).unwrap();
                        #[cfg(target_arch = "x86_64")]
                        if isa == Isa::AvxVnni && wide && len >= 4 {
                            // 16-column blocks where 16 columns and their
                            // block fit, else 8.
                            let fit = (4 * len.div_ceil(4) * 16 <= 2 * scratch.len()) as usize;
                            let want =
                                [0, 8, 8 << fit][(n_cols >= 8) as usize + (n_cols >= 16) as usize];
                            assert!(
                                widest >= want.min(n_cols),
                                "len {len}: not the broadcast engine"
                            );
                            assert!(want == 0 || widest == want, "len {len} widest {widest}");
                        }
                        for o in 0..O {
                            for j in 0..J {
                                let want = (o < n_out && j < n_cols).then(|| {
                                    (0..len)
                                        .filter(|&i| !pad[j * len + i])
                                        .map(|i| {
                                            let x = i64::from(x[j * len + i]) - i64::from(zp);
                                            i64::from(w[o * len + i]) * x
                                        })
                                        .sum::<i64>()
                                });
                                let got = seen[o][j].map(i64::from);
                                assert_eq!(
                                    got, want,
                                    "{isa:?} raw {raw} wide {wide} len {len} n_out {n_out} o {o} j {j}"
                                );
                            }
                        }
                    }
                }
            }
        }
    }

    /// The longest dot a kernel accepts, all products at their extreme
    /// (−128 · −255, or −128 · 255): the exact sums ±1 069 514 880 on every
    /// level, both column forms (no pair-sum, accumulator or correction
    /// overflow: the raw form's two cases are its largest sum with no
    /// correction and its largest correction with a zero sum).
    #[test]
    fn the_longest_extreme_dot_is_exact_on_every_level() {
        const LEN: usize = crate::kernels::MAX_DOT_LEN;
        let w = [-128i8; LEN];
        let pad = [false; LEN];
        let mut scratch = [0i16; COLS * LEN];
        let want = 128 * 255 * LEN as i64;
        for isa in Isa::available() {
            for raw in [false, true] {
                for (x, zp, want) in [(-128, 127, want), (127, -128, -want)] {
                    let x = [x; LEN];
                    let mut got = None;
                    let fill = Given {
                        x: &x,
                        pad: &pad,
                        zp,
                        raw,
                    };
                    gemm_s8(isa, &w, 1, LEN, 1, &mut scratch, fill, |_, _, acc| {
                        got = Some(i64::from(acc[0]));
                    })
                    .unwrap();
                    assert_eq!(got, Some(want), "{isa:?} raw {raw} zp {zp}");
                }
            }
        }
    }

    /// Bad sizes are errors on every level, before any call of `fill`.
    #[test]
    fn bad_sizes_are_errors() {
        struct Never;
        impl Fill for Never {
            fn fill(&mut self, _: usize, _: usize, _: usize, _: &mut [i16]) {
                panic!()
            }
        }
        let w = [1i8; 55];
        let mut scratch = [0i16; COLS * 11];
        for isa in Isa::available() {
            let run = |w: &[i8], n_out, len, s: &mut [i16]| {
                gemm_s8(isa, w, n_out, len, 3, s, Never, |_, _, _| panic!())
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
