//! Optimised [`linear_s8`](crate::kernels::linear_s8): same arguments and
//! output bits, plus an int16 scratch of [`linear_s8_fast_scratch_len`]
//! values. Input rows become int16 columns `x − x_zp` ([`COLS`] at a time)
//! and the blob's `[out][in]` weight rows multiply them in place
//! ([`gemm_s8`], exact int32 sums); [`linear_s8_acc`] hands the raw sums to
//! a caller's output stage (the int8 backend's requantise / Mish / float
//! outputs).

use super::gemm_s8::{gemm_s8, COLS};
use crate::kernels::linear::LinearShape;
use crate::kernels::requant::requantize;
use crate::kernels::{KernelError, Requant, MAX_DOT_LEN};

/// Scratch int16 values [`linear_s8_fast`] needs: [`COLS`] input rows.
pub const fn linear_s8_fast_scratch_len(in_dim: usize) -> usize {
    COLS.saturating_mul(in_dim)
}

/// For every input row `r` and output channel `o`, `emit(r, o, Σ_i (x[r][i]
/// − x_zp) · w[o][i])` (exact, no bias). `x` holds whole rows of `in_dim`;
/// `w` is `[out_dim][in_dim]`.
pub fn linear_s8_acc(
    x: &[i8],
    x_zp: i8,
    w: &[i8],
    in_dim: usize,
    out_dim: usize,
    scratch: &mut [i16],
    emit: impl FnMut(usize, usize, i32),
) -> Result<(), KernelError> {
    if in_dim == 0 || in_dim > MAX_DOT_LEN || !x.len().is_multiple_of(in_dim) {
        return Err(KernelError::InputLen);
    }
    let zp = i16::from(x_zp);
    let fill = |r: usize, col: &mut [i16]| {
        let xr = x.get(r * in_dim..(r + 1) * in_dim).unwrap_or(&[]);
        for (c, &v) in col.iter_mut().zip(xr) {
            *c = i16::from(v) - zp;
        }
    };
    let mut emit = emit;
    gemm_s8(
        w,
        out_dim,
        in_dim,
        x.len() / in_dim,
        scratch,
        fill,
        |o, r, a| emit(r, o, a),
    )
}

/// int8 linear layer, bit-identical to [`crate::kernels::linear_s8`] (same
/// errors for the same arguments, plus `ScratchLen`).
#[allow(clippy::too_many_arguments)] // linear_s8's arguments + scratch
pub fn linear_s8_fast(
    shape: LinearShape,
    x: &[i8],
    x_zp: i8,
    w: &[i8],
    bias: Option<&[i32]>,
    rq: &Requant<'_>,
    scratch: &mut [i16],
    y: &mut [i8],
) -> Result<(), KernelError> {
    shape.check(x.len(), w.len(), bias.map(<[i32]>::len), y.len())?;
    if shape.in_dim > MAX_DOT_LEN {
        return Err(KernelError::BadShape);
    }
    rq.check(shape.out_dim)?;
    if shape.rows == 0 {
        return Ok(());
    }
    let m = shape.out_dim;
    linear_s8_acc(x, x_zp, w, shape.in_dim, m, scratch, |r, o, acc| {
        let b = bias.and_then(|b| b.get(o)).copied().unwrap_or(0);
        let (mu, sh) = (
            rq.mult.get(o).copied().unwrap_or(0),
            rq.shift.get(o).copied().unwrap_or(0),
        );
        if let Some(out) = y.get_mut(r * m + o) {
            *out = requantize(
                acc.saturating_add(b),
                mu,
                sh,
                rq.out_zp,
                rq.act_min,
                rq.act_max,
            );
        }
    })
}
