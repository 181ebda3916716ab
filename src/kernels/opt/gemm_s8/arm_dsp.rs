//! The engine's Arm DSP level (ARMv7E-M: Cortex-M4 / M7; ARMv8-M with the
//! DSP extension): one weight row × [`COLS`] int16 columns per call, the
//! inner loop in `asm!` (the compiler's own form of the portable loop
//! spills most of its sums on the Cortex-M7: ~4.7 instructions per MAC).
//!
//! Per 4 taps of the row: one `ldr` of the 4 int8 weights, two `sxtb16`
//! (`(w0, w2)` and `(w1, w3)` as int16 pairs), then per column one `ldrd`
//! of its 4 int16 taps and two `smlad` (`acc += lo·lo + hi·hi`): 17
//! instructions per 16 MACs. For the pairs to meet, each column's taps are
//! stored `[c0, c2, c1, c3]` per group of 4 (the fill's natural order,
//! then taps 1 and 2 of every group swapped: [`Quads`], once per block,
//! shared by all output channels); the last `len % 4` taps stay in order
//! and are summed in Rust.
//!
//! Exactness: the same integer sums as the portable loop (`smlad` adds
//! both 16 × 16 products to the accumulator modulo 2³², the Q flag it may
//! set is never read; no sum of [`MAX_DOT_LEN`](crate::kernels::MAX_DOT_LEN)
//! products overflows anyway), so the same bits.

use super::{blocks, split, Fill, Source, COLS};
use core::arch::asm;
use core::num::NonZeroUsize;

/// The first `COLS · len` values of `scratch` starting at a word boundary
/// (`ldrd` faults on a misaligned address; so does an odd `len`, which
/// puts columns 1 and 3 off a word boundary), if the scratch has room.
#[inline(always)]
pub(super) fn word_aligned(scratch: &mut [i16], len: usize) -> Option<&mut [i16]> {
    if len % 2 != 0 {
        return None;
    }
    // `i16` is 2-aligned: 0 or 1 value to the next word.
    let skip = (scratch.as_ptr() as usize / 2) % 2;
    scratch.get_mut(skip..skip + COLS * len)
}

/// The int16 columns of a [`Fill`] in `cols` (word-aligned, `COLS · len`),
/// each group of 4 taps reordered `[c0, c2, c1, c3]`.
struct Quads<'s, F> {
    fill: F,
    len: NonZeroUsize,
    cols: &'s mut [i16],
}

impl<F: Fill> Source for Quads<'_, F> {
    type C = i16;
    #[inline(always)]
    fn cols(&mut self, j0: usize, valid: usize) -> [&[i16]; COLS] {
        self.fill.fill(j0, valid, self.len.get(), self.cols);
        for col in self.cols.chunks_exact_mut(self.len.get()) {
            let (quads, _) = col.as_chunks_mut::<4>();
            for q in quads {
                q.swap(1, 2);
            }
        }
        split(self.cols, self.len)
    }
}

/// [`super::gemm_s8_blocks`] on this level: `cols` from [`word_aligned`],
/// `w` whole rows of `len` (checked by the caller).
#[inline(always)]
pub(super) fn gemm<F: Fill>(
    w: &[i8],
    n_out: usize,
    len: NonZeroUsize,
    n_cols: usize,
    cols: &mut [i16],
    fill: F,
    emit: impl FnMut(usize, usize, &[i32]),
) {
    let src = Quads { fill, len, cols };
    blocks::<1, _>(w, n_out, len, n_cols, src, emit, |_, [row], c| [dot(row, c)]);
}

/// `Σ_i w[i] · c_p[i]` for the [`COLS`] columns `c` ([`Quads`] order),
/// each at least `w.len()` long and word-aligned.
#[inline(always)]
fn dot(w: &[i8], c: [&[i16]; COLS]) -> [i32; COLS] {
    let quads = w.len() / 4;
    let n = 4 * quads;
    let mut a = [0i32; COLS];
    if quads > 0 && c.iter().all(|c| c.len() >= n) {
        let [mut a0, mut a1, mut a2, mut a3] = a;
        // SAFETY: the loop reads `w[..n]` (`ldr`, 4 bytes a time) and
        // `c[p][..n]` (`ldrd`, 8 bytes a time: word-aligned, as
        // `word_aligned` makes the columns), all in bounds (checked above),
        // `quads ≥ 1` times (the loop runs before its test). It writes no
        // memory but its own stack: r7 (the frame pointer, which cannot be
        // an operand; the loop needs 14 registers) is pushed and restored.
        #[allow(unsafe_code)]
        unsafe {
            asm!(
                "push {{r7}}",
                "2:",
                "ldr {w}, [{wp}], #4",
                "sxtb16 r7, {w}, ror #8",
                "sxtb16 {w}, {w}",
                "ldrd {x}, {y}, [{c0}], #8",
                "smlad {a0}, {w}, {x}, {a0}",
                "smlad {a0}, r7, {y}, {a0}",
                "ldrd {x}, {y}, [{c1}], #8",
                "smlad {a1}, {w}, {x}, {a1}",
                "smlad {a1}, r7, {y}, {a1}",
                "ldrd {x}, {y}, [{c2}], #8",
                "smlad {a2}, {w}, {x}, {a2}",
                "smlad {a2}, r7, {y}, {a2}",
                "ldrd {x}, {y}, [{c3}], #8",
                "smlad {a3}, {w}, {x}, {a3}",
                "smlad {a3}, r7, {y}, {a3}",
                "cmp {wp}, {end}",
                "bne 2b",
                "pop {{r7}}",
                wp = inout(reg) w.as_ptr() => _,
                end = in(reg) w.as_ptr().wrapping_add(n),
                c0 = inout(reg) c[0].as_ptr() => _,
                c1 = inout(reg) c[1].as_ptr() => _,
                c2 = inout(reg) c[2].as_ptr() => _,
                c3 = inout(reg) c[3].as_ptr() => _,
                w = out(reg) _,
                x = out(reg) _,
                y = out(reg) _,
                a0 = inout(reg) a0,
                a1 = inout(reg) a1,
                a2 = inout(reg) a2,
                a3 = inout(reg) a3,
            );
        }
        a = [a0, a1, a2, a3];
    } else if quads > 0 {
        return a;
    }
    // The last `len % 4` taps, in order.
    let tail = w.get(n..).unwrap_or(&[]);
    for (a, c) in a.iter_mut().zip(c) {
        let c = c.get(n..).unwrap_or(&[]);
        for (&w, &c) in tail.iter().zip(c) {
            *a = a.wrapping_add(i32::from(w) * i32::from(c));
        }
    }
    a
}
