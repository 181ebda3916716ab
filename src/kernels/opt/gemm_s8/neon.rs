//! The engine's aarch64 levels. NEON (Advanced SIMD, part of every
//! aarch64 target we build but the `-softfloat` ones: `cfg(diffrefiner_neon)`,
//! set by `build.rs`; a build-time level like the Arm DSP one): [`R`]
//! weight rows × [`COLS`] int16 columns per call, 8 taps at a time
//! ([`gemm`]). `sdot` (the dot product extension, chosen at run time):
//! the same blocking on the fills' raw int8 columns, 16 taps per step
//! ([`gemm_sdot`]).
//!
//! Per 8 taps: each row's 8 int8 weights are loaded and widened to int16
//! (`ld1` + `sxtl`), each column's 8 int16 taps loaded (`ld1`), then per
//! (row, column) one `smlal` and one `smlal2` add the 8 products to four
//! int32 lanes: 32 multiply-adds for 128 MACs. The lanes are added up once
//! per call (`addv`); the last `len % 8` taps are summed in Rust.
//!
//! Exactness: the same integer sums as the portable loop (every product
//! and every partial sum fits in i32: the bound of
//! [`MAX_DOT_LEN`](crate::kernels::MAX_DOT_LEN) products), so the same
//! bits.

#![allow(unsafe_code)] // the vector loads; intrinsics in `#[inline(always)]` micro-kernels

use super::{blocks, Fill, Wide, COLS};
use core::arch::aarch64::{
    int32x4_t, int8x16_t, vaddvq_s32, vdupq_n_s32, vget_low_s16, vld1_s8, vld1q_s16, vld1q_s8,
    vmlal_high_s16, vmlal_s16, vmovl_s8,
};
use core::arch::asm;
use core::num::NonZeroUsize;

/// Weight rows per micro-kernel call: 4 rows × 4 columns of int32x4
/// sums, 4 widened rows and 4 columns are 24 of the 32 vector registers.
const R: usize = 4;

/// Taps per step.
const LANES: usize = 8;

/// [`super::gemm_s8_blocks`] on this level: `cols` exactly `COLS · len`
/// values, `w` whole rows of `len` (checked by the caller). Compiled with
/// `neon` (which the build has anyway, so it may inline into its caller).
/// The micro-kernels are `#[inline(always)] unsafe fn`s, as on x86_64: as
/// `#[target_feature]` fns (safe to call here) they were not inlined into
/// the block loop, +4.3 % instructions per plan
/// (scripts/aarch64-instructions.sh).
#[target_feature(enable = "neon")]
pub(super) fn gemm<F: Fill>(
    w: &[i8],
    n_out: usize,
    len: NonZeroUsize,
    n_cols: usize,
    cols: &mut [i16],
    fill: F,
    emit: impl FnMut(usize, usize, &[i32]),
) {
    let src = Wide { fill, len, cols };
    // SAFETY: this function is compiled with `neon`.
    blocks::<R, _>(w, n_out, len, n_cols, src, emit, |_, w, c| unsafe {
        dot(w, c)
    });
}

/// `acc[r][p] = Σ_i w[r][i] · c[p][i]` (r < [`R`], p < [`COLS`]); all
/// slices have the same length (the blocked loop's rows and columns).
///
/// # Safety
/// The CPU has NEON (the caller is compiled with it).
#[inline(always)]
unsafe fn dot(w: [&[i8]; R], c: [&[i16]; COLS]) -> [[i32; COLS]; R] {
    let len = c[0].len();
    if w.iter().any(|w| w.len() != len) || c.iter().any(|c| c.len() != len) {
        return [[0; COLS]; R];
    }
    let main = len - len % LANES;
    // SAFETY (every intrinsic below): NEON, the caller's contract.
    let mut acc = [[unsafe { vdupq_n_s32(0) }; COLS]; R];
    let mut i = 0;
    while i < main {
        // SAFETY: NEON; `i + LANES ≤ main ≤ len`, the length of every row and
        // column: each load reads `LANES` elements inside its slice
        // (`vld1*` need no alignment beyond the element's).
        let (wv, cv) = unsafe {
            (
                w.map(|w| vmovl_s8(vld1_s8(w.as_ptr().add(i)))),
                c.map(|c| vld1q_s16(c.as_ptr().add(i))),
            )
        };
        for (a, wv) in acc.iter_mut().zip(wv) {
            for (a, cv) in a.iter_mut().zip(cv) {
                // SAFETY: NEON.
                *a = unsafe { mac(*a, wv, cv) };
            }
        }
        i += LANES;
    }
    // SAFETY: NEON, the caller's contract.
    unsafe { finish(acc, w, c, main) }
}

/// The sums of a micro-kernel: each accumulator's lanes added (`addv`),
/// plus the taps from `main` on (the rows' and columns' common length
/// past the last whole vector step), in Rust.
///
/// # Safety
/// The CPU has NEON.
#[inline(always)]
unsafe fn finish<T: Copy + Into<i32>>(
    acc: [[int32x4_t; COLS]; R],
    w: [&[i8]; R],
    c: [&[T]; COLS],
    main: usize,
) -> [[i32; COLS]; R] {
    let mut out = [[0i32; COLS]; R];
    for ((o, a), w) in out.iter_mut().zip(acc).zip(w) {
        let tail_w = w.get(main..).unwrap_or(&[]);
        for ((o, a), c) in o.iter_mut().zip(a).zip(c) {
            // SAFETY: NEON, the contract.
            let mut s = unsafe { vaddvq_s32(a) };
            for (&w, &c) in tail_w.iter().zip(c.get(main..).unwrap_or(&[])) {
                s = s.wrapping_add(i32::from(w) * c.into());
            }
            *o = s;
        }
    }
    out
}

/// `a + Σ w · c` over 8 int16 pairs, into 4 int32 lanes.
///
/// # Safety
/// The CPU has NEON.
#[inline(always)]
unsafe fn mac(
    a: int32x4_t,
    w: core::arch::aarch64::int16x8_t,
    c: core::arch::aarch64::int16x8_t,
) -> int32x4_t {
    // SAFETY: NEON, the contract.
    unsafe { vmlal_high_s16(vmlal_s16(a, vget_low_s16(w), vget_low_s16(c)), w, c) }
}

/// Longest row of the `sdot` engine (its column buffer is on the stack:
/// [`COLS`] × this many bytes; the network's longest is 576).
const SDOT_MAX_LEN: usize = 1024;

/// Most output channels of the `sdot` engine (its per-channel corrections
/// are on the stack; the network's widest layer has 256).
const SDOT_MAX_OUT: usize = 512;

/// Whether a product of this shape takes the `sdot` engine.
#[inline(always)]
pub(super) fn sdot_fits(len: usize, n_out: usize) -> bool {
    len <= SDOT_MAX_LEN && n_out <= SDOT_MAX_OUT
}

/// The `sdot` level of [`super::gemm_s8_blocks`] (checked by the caller:
/// `w` whole rows, [`sdot_fits`]): the fill's raw int8 columns (a padding
/// tap holds `zp`) against the raw weights, 16 taps per `sdot` (four
/// products summed into each of 4 lanes), then `Σ w · (x − zp) = Σ w · x −
/// zp · Σ w`, the row sums taken once per product. Exact: every partial
/// sum is bounded by the longest dot's (`|w · x| ≤ 128²`, the correction
/// `≤ 128 · 128` per tap), which fits in i32.
///
/// # Safety
/// The CPU has the dot product extension (`isa::machine()` saw it).
#[target_feature(enable = "neon")]
pub(super) unsafe fn gemm_sdot<F: Fill>(
    w: &[i8],
    n_out: usize,
    len: NonZeroUsize,
    n_cols: usize,
    zp: i8,
    fill: F,
    emit: impl FnMut(usize, usize, &[i32]),
) {
    let mut corr = [0i32; SDOT_MAX_OUT];
    let mut rows = w;
    for c in corr.iter_mut().take(n_out) {
        let Some((row, rest)) = rows.split_at_checked(len.get()) else {
            break;
        };
        rows = rest;
        let sum = row.iter().fold(0i32, |a, &v| a.wrapping_add(i32::from(v)));
        *c = i32::from(zp).wrapping_mul(sum);
    }
    let mut buf = [0i8; COLS * SDOT_MAX_LEN];
    let src = super::Raw {
        fill,
        len,
        buf: &mut buf,
    };
    blocks::<R, _>(w, n_out, len, n_cols, src, emit, |o, w, c| {
        // SAFETY: the dot product extension, this function's contract.
        let mut a = unsafe { dot_sdot(w, c) };
        for (r, a) in a.iter_mut().enumerate() {
            // A short last group repeats its last row (never emitted).
            let k = corr.get(o + r).copied().unwrap_or(0);
            for a in a.iter_mut() {
                *a = a.wrapping_sub(k);
            }
        }
        a
    });
}

/// Taps per `sdot` step.
const SDOT_LANES: usize = 16;

/// `acc[r][p] = Σ_i w[r][i] · c[p][i]` on raw int8 columns, 16 taps per
/// step; the last `len % 16` in Rust.
///
/// # Safety
/// The CPU has NEON and the dot product extension.
#[inline(always)]
unsafe fn dot_sdot(w: [&[i8]; R], c: [&[i8]; COLS]) -> [[i32; COLS]; R] {
    let len = c[0].len();
    if w.iter().any(|w| w.len() != len) || c.iter().any(|c| c.len() != len) {
        return [[0; COLS]; R];
    }
    let main = len - len % SDOT_LANES;
    // SAFETY (every intrinsic and `sdot` below): the caller's contract.
    let mut acc = [[unsafe { vdupq_n_s32(0) }; COLS]; R];
    let mut i = 0;
    while i < main {
        // SAFETY: the contract; `i + 16 ≤ main ≤ len`, the length of every
        // row and column: each load reads 16 bytes inside its slice.
        let (wv, cv) = unsafe {
            (
                w.map(|w| vld1q_s8(w.as_ptr().add(i))),
                c.map(|c| vld1q_s8(c.as_ptr().add(i))),
            )
        };
        for (a, wv) in acc.iter_mut().zip(wv) {
            for (a, cv) in a.iter_mut().zip(cv) {
                // SAFETY: the contract.
                *a = unsafe { sdot(*a, wv, cv) };
            }
        }
        i += SDOT_LANES;
    }
    // SAFETY: NEON, the caller's contract.
    unsafe { finish(acc, w, c, main) }
}

/// `a + Σ` of each lane's 4 int8 products (`sdot v.4s, v.16b, v.16b`).
/// Inline asm: the intrinsic (`vdotq_s32`) is unstable in Rust 1.95
/// (`stdarch_neon_dotprod`); `.arch_extension` lets the assembler take the
/// instruction in a function compiled without the `dotprod` feature.
///
/// # Safety
/// The CPU has the dot product extension.
#[inline(always)]
unsafe fn sdot(a: int32x4_t, w: int8x16_t, c: int8x16_t) -> int32x4_t {
    let mut a = a;
    // SAFETY: the contract; registers only.
    unsafe {
        asm!(
            ".arch_extension dotprod",
            "sdot {a:v}.4s, {w:v}.16b, {c:v}.16b",
            a = inout(vreg) a,
            w = in(vreg) w,
            c = in(vreg) c,
            options(pure, nomem, nostack, preserves_flags)
        );
    }
    a
}
