//! [`layer_norm_f32`](crate::kernels::layer_norm_f32) of 4 rows side by
//! side, each row's bits (the reference's `check`, `row_stats` and
//! `scale`): on AVX2 the rows' mean and variance sums run as the 4 lanes
//! of one vector (read through 4×8 transposes), each lane still adding its
//! row in index order from 0.0 (the one-row sums are dependent add chains).

use super::isa::{self, Isa};
use crate::kernels::norm::{check, row_stats, scale};
use crate::kernels::{KernelError, RowsShape};

#[cfg(target_arch = "x86_64")]
mod x86;

/// Rows [`layer_norm_rows4`] normalises side by side (its one caller, the
/// int8 backend, uses it on x86_64 only: the 4-row block is on its stack,
/// which the Cortex-M7 build keeps).
pub(crate) const ROWS4: usize = 4;

/// [`layer_norm_f32`](crate::kernels::layer_norm_f32) of each of 4 rows of
/// `D` in place, at the level in use: each row's bits.
#[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
pub(crate) fn layer_norm_rows4<const D: usize>(
    x: &mut [[f32; D]; ROWS4],
    gamma: &[f32],
    beta: &[f32],
    eps: f32,
) -> Result<(), KernelError> {
    layer_norm_rows4_isa(isa::detected(), x, gamma, beta, eps)
}

/// [`layer_norm_rows4`] with the instruction set `isa` (clamped to
/// [`isa::machine`]; the tests run every level).
#[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
pub(crate) fn layer_norm_rows4_isa<const D: usize>(
    isa: Isa,
    x: &mut [[f32; D]; ROWS4],
    gamma: &[f32],
    beta: &[f32],
    eps: f32,
) -> Result<(), KernelError> {
    let shape = RowsShape { rows: 1, cols: D };
    check(shape, D, gamma.len(), beta.len(), D, eps)?;
    let stats = stats4(isa, x, eps);
    for (r, (mean, inv)) in x.iter_mut().zip(stats) {
        for ((v, &g), &b) in r.iter_mut().zip(gamma).zip(beta) {
            *v = scale(*v, (mean, inv), g, b);
        }
    }
    Ok(())
}

/// Each row's `row_stats` (mean, `1 / sqrt(var + eps)`), on AVX2 the 4
/// rows side by side.
#[inline(always)]
fn stats4<const D: usize>(isa: Isa, x: &[[f32; D]; ROWS4], eps: f32) -> [(f32, f32); ROWS4] {
    #[cfg(target_arch = "x86_64")]
    #[allow(unsafe_code)]
    if isa.min(isa::machine()) >= Isa::Avx2 {
        // SAFETY: the level is at most `isa::machine()`, which saw AVX2
        // in cpuid (and the OS saving YMM state).
        return unsafe { x86::stats4(x, eps) };
    }
    let _ = isa;
    x.each_ref().map(|r| row_stats(r.iter().copied(), D, eps))
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::kernels::layer_norm_f32;
    use crate::kernels::testutil::Rng;

    /// Four rows side by side equal [`layer_norm_f32`] of each row bit
    /// for bit at every level: widths 64 (the model's), 1, 13 (a tail past
    /// whole 8-column blocks) and 100, rows of different spreads, a
    /// constant row, huge values (an overflowing variance) and NaN.
    #[test]
    fn rows4_equal_the_per_row_norm() {
        fn check<const D: usize>(rng: &mut Rng) {
            for isa in Isa::available() {
                for case in 0..6 {
                    let mut x = [[0.0f32; D]; ROWS4];
                    for (r, row) in x.iter_mut().enumerate() {
                        let spread = [1.0, 10.0, 1e3, 1e-3, 3e19, 1.0][(case + 2 * r) % 6];
                        rng.fill_f32(row, -spread, spread * 2.0);
                    }
                    if case == 1 {
                        x[3].fill(-7.5);
                    }
                    if case == 2 {
                        x[1][D / 2] = f32::NAN;
                        x[2][0] = f32::INFINITY;
                    }
                    let (mut g, mut b) = ([0.0f32; D], [0.0f32; D]);
                    rng.fill_f32(&mut g, 0.5, 1.5);
                    rng.fill_f32(&mut b, -0.5, 0.5);
                    let eps = [1e-5, 0.0, 1e-3][case % 3];
                    let mut want = [[0.0f32; D]; ROWS4];
                    for (w, r) in want.iter_mut().zip(&x) {
                        layer_norm_f32(RowsShape { rows: 1, cols: D }, r, &g, &b, eps, w).unwrap();
                    }
                    layer_norm_rows4_isa(isa, &mut x, &g, &b, eps).unwrap();
                    for (r, (got, want)) in x.iter().zip(&want).enumerate() {
                        for (j, (&v, &w)) in got.iter().zip(want).enumerate() {
                            assert!(
                                v.to_bits() == w.to_bits() || (v.is_nan() && w.is_nan()),
                                "{isa:?} D {D} case {case} [{r}][{j}]: {v:e} vs {w:e}"
                            );
                        }
                    }
                }
                let mut x = [[0.0f32; D]; ROWS4];
                assert_eq!(
                    layer_norm_rows4_isa(isa, &mut x, &[1.0; D][1..], &[0.0; D], 1e-5),
                    Err(KernelError::ParamLen)
                );
                assert_eq!(
                    layer_norm_rows4_isa(isa, &mut x, &[1.0; D], &[0.0; D], -1.0),
                    Err(KernelError::BadShape)
                );
            }
        }
        let mut rng = Rng::new(0x1a78);
        check::<64>(&mut rng);
        check::<1>(&mut rng);
        check::<13>(&mut rng);
        check::<100>(&mut rng);
    }
}
