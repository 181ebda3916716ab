//! The engine's Arm DSP level (ARMv7E-M: Cortex-M4 / M7; ARMv8-M with the
//! DSP extension): one weight row × [`COLS`] int16 columns per call, the
//! inner loop in `asm!` (the compiler's own form of the portable loop
//! spills most of its sums on the Cortex-M7: ~4.7 instructions per MAC).
//!
//! Per 4 taps of the row: one `ldr` of the 4 int8 weights, two `sxtb16`
//! (`(w0, w2)` and `(w1, w3)` as int16 pairs), then per column one `ldrd`
//! of its 4 int16 taps and two `smlad` (`acc += lo·lo + hi·hi`): 15
//! instructions per 16 MACs, four groups per loop turn (62 per 64 MACs). For
//! the pairs to meet, each column's taps are stored `[c0, c2, c1, c3]` per group of 4 (the fill's natural order,
//! then taps 1 and 2 of every group swapped: [`block`], once per block,
//! shared by all output channels); the last `len % 4` taps stay in order
//! and are summed in Rust.
//!
//! Exactness: the same integer sums as the portable loop (`smlad` adds
//! both 16 × 16 products to the accumulator modulo 2³², the Q flag it may
//! set is never read; no sum of [`MAX_DOT_LEN`](crate::kernels::MAX_DOT_LEN)
//! products overflows anyway), so the same bits.

use super::{Fill, COLS};
use core::arch::naked_asm;
use core::num::NonZeroUsize;

/// The first `COLS · len` values of `scratch` starting at a word boundary
/// (`ldrd` faults on a misaligned address; so does an odd `len`, which
/// puts columns 1 and 3 off a word boundary), if the scratch has room.
#[inline(always)]
pub(super) fn word_aligned(scratch: &mut [i16], len: usize) -> Option<&mut [i16]> {
    if !len.is_multiple_of(2) {
        return None;
    }
    // `i16` is 2-aligned: 0 or 1 value to the next word.
    let skip = (scratch.as_ptr() as usize / 2) % 2;
    scratch.get_mut(skip..skip + COLS * len)
}

/// [`super::gemm_s8_blocks`] on this level: `cols` from [`word_aligned`]
/// (exactly `COLS · len` values), `w` whole rows of `len` (checked by the
/// caller). The blocks as in [`super::blocks`]: every full block with a
/// constant [`COLS`] (the callers' closures compiled for exactly `COLS`
/// sums), then the short last one.
#[inline(always)]
pub(super) fn gemm<F: Fill>(
    w: &[i8],
    n_out: usize,
    len: NonZeroUsize,
    n_cols: usize,
    cols: &mut [i16],
    mut fill: F,
    mut emit: impl FnMut(usize, usize, &[i32]),
) {
    let full = n_cols - n_cols % COLS;
    for j0 in (0..full).step_by(COLS) {
        block(w, n_out, len, cols, &mut fill, &mut emit, j0, COLS);
    }
    if full < n_cols {
        block(
            w,
            n_out,
            len,
            cols,
            &mut fill,
            &mut emit,
            full,
            n_cols - full,
        );
    }
}

/// One block of [`gemm`]: the columns `j0 .. j0 + valid` made by `fill`,
/// each group of 4 taps reordered `[c0, c2, c1, c3]` (once per block,
/// shared by every channel), then every weight row's sums.
#[inline(always)]
#[allow(clippy::too_many_arguments)] // gemm's state + the block
fn block<F: Fill>(
    w: &[i8],
    n_out: usize,
    len: NonZeroUsize,
    cols: &mut [i16],
    fill: &mut F,
    emit: &mut impl FnMut(usize, usize, &[i32]),
    j0: usize,
    valid: usize,
) {
    let len = len.get();
    fill.fill(j0, valid, len, cols);
    // Columns and rows are split off with `split_at_*checked` in loops of
    // constant or given length, not `chunks_exact*(len)`: inlined into the
    // callers' large functions LLVM keeps that iterator's non-zero
    // assertion and its `%` (panic sites on the plan path, see
    // scripts/panic-sites.sh) even with `len` known non-zero here.
    let mut rest = &mut *cols;
    for _ in 0..COLS {
        let Some((col, tail)) = rest.split_at_mut_checked(len) else {
            return;
        };
        rest = tail;
        let (quads, _) = col.as_chunks_mut::<4>();
        for q in quads {
            q.swap(1, 2);
        }
    }
    let (quads, n) = (len / 4, len / 4 * 4);
    let cols = &*cols;
    if cols.len() != COLS * len {
        return;
    }
    let ptrs: [*const i16; COLS] = core::array::from_fn(|p| cols.as_ptr().wrapping_add(p * len));
    let mut rows = w;
    for o in 0..n_out {
        let Some((row, next)) = rows.split_at_checked(len) else {
            return;
        };
        rows = next;
        let mut a = [0i32; COLS];
        if quads > 0 {
            // SAFETY: `row` has `len ≥ 4 · quads` weights; column `p` is
            // `cols[p · len ..][..len]` (`cols` holds exactly `COLS · len`,
            // checked above), word-aligned as `word_aligned` made `cols`
            // (and `len` even); `a` is a local.
            #[allow(unsafe_code)]
            unsafe {
                dot_quads(row.as_ptr(), quads, &ptrs, &mut a);
            }
        }
        if n < len {
            // The last `len % 4` taps, in order.
            let tail = row.get(n..).unwrap_or(&[]);
            for (p, a) in a.iter_mut().enumerate() {
                let c = cols.get(p * len + n..(p + 1) * len).unwrap_or(&[]);
                for (&w, &c) in tail.iter().zip(c) {
                    *a = a.wrapping_add(i32::from(w) * i32::from(c));
                }
            }
        }
        emit(o, j0, a.get(..valid).unwrap_or(&[]));
    }
}

/// One group of 4 taps in [`dot_quads`]: the row's 4 weights as two pairs
/// (`sxtb16`), then per column its 4 taps (`ldrd`) and two `smlad`.
macro_rules! group {
    () => {
        concat!(
            "ldr r2, [r0], #4\n",
            "sxtb16 r3, r2, ror #8\n",
            "sxtb16 r2, r2\n",
            "ldrd r12, lr, [r4], #8\n",
            "smlad r8, r2, r12, r8\n",
            "smlad r8, r3, lr, r8\n",
            "ldrd r12, lr, [r5], #8\n",
            "smlad r9, r2, r12, r9\n",
            "smlad r9, r3, lr, r9\n",
            "ldrd r12, lr, [r6], #8\n",
            "smlad r10, r2, r12, r10\n",
            "smlad r10, r3, lr, r10\n",
            "ldrd r12, lr, [r7], #8\n",
            "smlad r11, r2, r12, r11\n",
            "smlad r11, r3, lr, r11\n",
        )
    };
}

/// `acc[p] = Σ_{i < 4·quads} w[i] · cols[p][i]` ([`block`]'s order), as one
/// function of its own, all in registers: a block's row costs a call and
/// ~20 instructions besides the loop (inlined, the loop's 14 registers
/// made LLVM spill and reload most of the caller's state around it).
/// Four groups of 4 taps per turn (the test after them; two per turn cost
/// 0.66 M more instructions per plan), a count that is not a multiple of 4
/// entering at the group that leaves whole turns after it.
///
/// # Safety
///
/// `quads ≥ 1`; `w` is valid for `4 · quads` reads, each `cols[p]` for
/// `4 · quads` int16 reads and word-aligned (`ldrd`); `acc` is valid for
/// writes.
#[allow(unsafe_code)] // a naked function is unsafe to declare and call
#[unsafe(naked)]
unsafe extern "C" fn dot_quads(
    w: *const i8,
    quads: usize,
    cols: *const [*const i16; COLS],
    acc: *mut [i32; COLS],
) {
    // r0 = w, r1 = quads → end of w, r2 / r3 = the weights as pairs,
    // r4..r7 = the columns, r8..r11 = the sums, r12 / lr = a column's two
    // words (r12 first the count mod 4); `acc` waits on the stack.
    naked_asm!(
        ".arch armv7e-m",
        "push {{r4, r5, r6, r7, r8, r9, r10, r11, lr}}",
        "push {{r3}}",
        "ldm r2, {{r4, r5, r6, r7}}",
        "movs r8, #0",
        "movs r9, #0",
        "movs r10, #0",
        "movs r11, #0",
        "and r12, r1, #3",
        "add.w r1, r0, r1, lsl #2",
        // quads mod 4 = 2, 3, 1: enter at the third, second, fourth group.
        "cmp r12, #2",
        "beq 6f",
        "bhi 5f",
        "cmp r12, #1",
        "beq 7f",
        "4:",
        group!(),
        "5:",
        group!(),
        "6:",
        group!(),
        "7:",
        group!(),
        "cmp r0, r1",
        "bne 4b",
        "pop {{r3}}",
        "stm r3, {{r8, r9, r10, r11}}",
        "pop {{r4, r5, r6, r7, r8, r9, r10, r11, pc}}",
    );
}
