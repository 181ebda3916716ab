//! The engine's aarch64 NEON level (Advanced SIMD, part of every aarch64
//! target we build but the `-softfloat` ones: `cfg(diffrefiner_neon)`,
//! set by `build.rs`; a build-time level like the Arm DSP one): [`R`] weight rows ×
//! [`COLS`] int16 columns per call, 8 taps at a time.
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
    int32x4_t, vaddvq_s32, vdupq_n_s32, vget_low_s16, vld1_s8, vld1q_s16, vmlal_high_s16,
    vmlal_s16, vmovl_s8,
};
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
    let mut out = [[0i32; COLS]; R];
    for ((o, a), w) in out.iter_mut().zip(acc).zip(w) {
        let tail_w = w.get(main..).unwrap_or(&[]);
        for ((o, a), c) in o.iter_mut().zip(a).zip(c) {
            // SAFETY: NEON.
            let mut s = unsafe { vaddvq_s32(a) };
            for (&w, &c) in tail_w.iter().zip(c.get(main..).unwrap_or(&[])) {
                s = s.wrapping_add(i32::from(w) * i32::from(c));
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
