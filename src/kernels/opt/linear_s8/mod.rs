//! Optimised [`linear_s8`](crate::kernels::linear_s8): same arguments and
//! output bits, plus an int16 scratch of [`linear_s8_fast_scratch_len`]
//! values. Input rows become int16 columns `x − x_zp` ([`COLS`] at a time)
//! and the blob's `[out][in]` weight rows multiply them in place
//! ([`gemm_s8_blocks`], exact int32 sums); [`linear_s8_acc_blocks`] hands the raw sums to
//! a caller's output stage (the int8 backend's requantise / Mish / float
//! outputs).

use super::gemm_s8::BCAST_COLS;
use super::gemm_s8::{fill_columns, gemm_s8_blocks, put_column, Fill, Tap, COLS};
use super::isa;
use super::requant::{requant16, requant_padded, Stage};
use crate::kernels::linear::LinearShape;
use crate::kernels::{KernelError, Requant, MAX_DOT_LEN};
use core::num::NonZeroUsize;

/// Scratch int16 values [`linear_s8_fast`] needs: [`COLS`] input rows.
pub const fn linear_s8_fast_scratch_len(in_dim: usize) -> usize {
    COLS.saturating_mul(in_dim)
}

/// For blocks of at most [`COLS`] input rows and every output channel
/// `o`: `emit(o, r0, sums)`, `sums[i] = Σ_k (x[r0 + i][k] − x_zp) · w[o][k]`
/// (exact, no bias), channel `o`'s sums of rows `r0 .. r0 + sums.len()` (so an
/// output stage decodes each channel's parameters once per block).
pub fn linear_s8_acc_blocks(
    x: &[i8],
    x_zp: i8,
    w: &[i8],
    in_dim: usize,
    out_dim: usize,
    scratch: &mut [i16],
    emit: impl FnMut(usize, usize, &[i32]),
) -> Result<(), KernelError> {
    linear_s8_acc_by::<false>(x, x_zp, w, in_dim, out_dim, scratch, emit)
}

/// [`linear_s8_acc_blocks`], whose blocks are up to
/// [`BCAST_COLS`](super::gemm_s8::BCAST_COLS) rows if
/// `WIDE` (the broadcast engine's whole blocks; `r0` a multiple of
/// [`COLS`]).
#[inline(always)]
pub(crate) fn linear_s8_acc_by<const WIDE: bool>(
    x: &[i8],
    x_zp: i8,
    w: &[i8],
    in_dim: usize,
    out_dim: usize,
    scratch: &mut [i16],
    emit: impl FnMut(usize, usize, &[i32]),
) -> Result<(), KernelError> {
    let fill = row_columns(x, x_zp, in_dim)?;
    let isa = isa::detected();
    gemm_s8_blocks::<WIDE, _>(
        isa,
        w,
        out_dim,
        in_dim,
        x.len() / in_dim,
        scratch,
        fill,
        emit,
    )
}

/// The outputs of channel `o` for rows `r0, r0 + 1, ..` of a `[rows][n]`
/// output (strided by `n`), for a block of [`linear_s8_acc_blocks`].
pub fn block_outputs<T>(
    y: &mut [T],
    n: NonZeroUsize,
    o: usize,
    r0: usize,
) -> impl Iterator<Item = &mut T> {
    let at = r0.saturating_mul(n.get()).saturating_add(o);
    y.get_mut(at..)
        .unwrap_or(&mut [])
        .iter_mut()
        .step_by(n.get())
}

/// Writes `q` (the first `valid` of it) to [`block_outputs`]`(y, n, o,
/// r0)`: a full block with one bounds check and `B` plain stores (the
/// strided iterator cost more than the requantisation it follows).
#[inline(always)]
pub(crate) fn store_block<T: Copy, const B: usize>(
    y: &mut [T],
    n: NonZeroUsize,
    o: usize,
    r0: usize,
    q: &[T; B],
    valid: usize,
) {
    let k = n.get();
    // Wrapping, not saturating (a select per index): real blocks have
    // `r0 · k + o < y.len()`, and `at <= end` rejects a wrapped span.
    let at = r0.wrapping_mul(k).wrapping_add(o);
    let end = at.wrapping_add(B.wrapping_sub(1).wrapping_mul(k));
    if valid == B && at <= end && end < y.len() {
        for (p, &q) in q.iter().enumerate() {
            if let Some(v) = y.get_mut(at.wrapping_add(p.wrapping_mul(k))) {
                *v = q;
            }
        }
    } else {
        for (yo, &q) in block_outputs(y, n, o, r0).zip(q).take(valid) {
            *yo = q;
        }
    }
}

/// Per-channel output-stage parameters as the weight blob stores them:
/// little-endian i32 words, one per output channel (read with 0 past the
/// end: the caller checked their lengths).
#[derive(Debug, Clone, Copy)]
pub(crate) struct StageWords<'a> {
    /// int32 biases.
    pub bias: &'a [[u8; 4]],
    /// Q31 multipliers.
    pub mult: &'a [[u8; 4]],
    /// Power-of-two exponents.
    pub shift: &'a [[u8; 4]],
}

/// The requantising output stage of an int8 linear layer (bias,
/// requantisation, `+ out_zp`, clamp to `[act_min, 127]`), as the emitter
/// `(o, r0, sums, n)` of a wide [`linear_s8_acc_by`] over `y`
/// (`[rows][n]`): channel `o`'s parameters decoded once per block, the
/// block requantised at the level in use (read once here, per product) by
/// [`requant_padded`] / [`requant16`] and stored by [`store_block`].
/// Always inlined, as the closure it returns: it belongs in the gemm's
/// per-level loop.
#[inline(always)]
pub(crate) fn requant_rows<'a>(
    y: &'a mut [i8],
    p: StageWords<'a>,
    out_zp: i8,
    act_min: i8,
) -> impl FnMut(usize, usize, &[i32], NonZeroUsize) + 'a {
    let isa = isa::detected();
    let StageWords { bias, mult, shift } = p;
    // `move`: the small captures live in registers.
    #[inline(always)]
    move |o, r0, acc, n| {
        let get = |w: &[[u8; 4]]| w.get(o).map_or(0, |b| i32::from_le_bytes(*b));
        let st = Stage {
            bias: get(bias),
            mult: get(mult),
            shift: get(shift),
            out_zp,
            act_min,
            act_max: i8::MAX,
        };
        if acc.len() <= COLS {
            // The 2 × 4 engines' blocks (every level but AVX-VNNI).
            let q = requant_padded(isa, &st, acc);
            store_block(y, n, o, r0, &q, acc.len());
        } else if let Ok(a) = <[i32; BCAST_COLS]>::try_from(acc) {
            store_block(y, n, o, r0, &requant16(isa, &st, a), BCAST_COLS);
        } else {
            // 8-row blocks: by COLS.
            for (k, a) in acc.chunks(COLS).enumerate() {
                let q = requant_padded(isa, &st, a);
                store_block(y, n, o, r0 + k * COLS, &q, a.len());
            }
        }
    }
}

/// Checks `x` against `in_dim`; the gemm's fill: row `r` of `x` is column
/// `r`.
fn row_columns(x: &[i8], x_zp: i8, in_dim: usize) -> Result<Rows<'_>, KernelError> {
    match NonZeroUsize::new(in_dim) {
        Some(n) if in_dim <= MAX_DOT_LEN && x.len().is_multiple_of(in_dim) => {
            Ok(Rows { x, zp: x_zp, n })
        }
        _ => Err(KernelError::InputLen),
    }
}

/// The linear's columns: the input rows (`n` values each).
struct Rows<'a> {
    x: &'a [i8],
    zp: i8,
    n: NonZeroUsize,
}

impl Rows<'_> {
    /// Row `r`.
    #[inline(always)]
    fn row(&self, r: usize) -> &[i8] {
        let n = self.n.get();
        self.x.get(r * n..(r + 1) * n).unwrap_or(&[])
    }
}

impl Fill for Rows<'_> {
    /// Row `r` as the column `x[r] − x_zp`.
    #[inline(always)]
    fn fill(&mut self, j0: usize, valid: usize, len: usize, cols: &mut [i16]) {
        fill_columns(j0, valid, len, cols, |r, col| {
            for (c, &v) in col.iter_mut().zip(self.row(r)) {
                *c = i16::tap(v, self.zp);
            }
        });
    }

    fn raw_zp(&self) -> Option<i8> {
        Some(self.zp)
    }

    /// The rows in place (no copy: the kernel flips them as it loads
    /// them); a short block repeats its first row.
    #[inline(always)]
    fn raw<'b>(
        &'b mut self,
        j0: usize,
        valid: usize,
        _: usize,
        _: &'b mut [i8],
    ) -> [&'b [i8]; COLS] {
        let mut c: [&[i8]; COLS] = [&[]; COLS];
        for (p, c) in c.iter_mut().enumerate() {
            *c = self.row(if p < valid { j0 + p } else { j0 });
        }
        c
    }

    const INTERLEAVE: bool = true;

    /// The rows straight into the block.
    #[inline(always)]
    fn interleave(
        &mut self,
        j0: usize,
        valid: usize,
        _: usize,
        cols: usize,
        blk: &mut [u8],
        _: &mut [i8],
    ) {
        for p in 0..valid {
            put_column(blk, cols, p, self.row(j0 + p));
        }
    }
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
    // A stride the compiler knows is non-zero: `step_by` links no panic.
    let Some(m) = NonZeroUsize::new(shape.out_dim) else {
        return Err(KernelError::BadShape);
    };
    let isa = isa::detected();
    // `inline(always)`: the output stage belongs in the gemm's (per-ISA) loop.
    linear_s8_acc_blocks(
        x,
        x_zp,
        w,
        shape.in_dim,
        m.get(),
        scratch,
        #[inline(always)]
        |o, r0, acc| {
            let st = Stage {
                bias: bias.and_then(|b| b.get(o)).copied().unwrap_or(0),
                mult: rq.mult.get(o).copied().unwrap_or(0),
                shift: rq.shift.get(o).copied().unwrap_or(0),
                out_zp: rq.out_zp,
                act_min: rq.act_min,
                act_max: rq.act_max,
            };
            store_block(y, m, o, r0, &requant_padded(isa, &st, acc), acc.len());
        },
    )
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::kernels::linear_s8;
    use crate::kernels::requant::quantize_multiplier;
    use crate::kernels::testutil::Rng;

    /// The fast linear equals the reference on the dot lengths of the
    /// AVX-VNNI byte engine (its input rows read in place, a short last
    /// block of rows repeating its first) and around them: in_dim 31..=33,
    /// 63..=65, 95, row counts 1..=9, zero points −128, 127 and random,
    /// extreme inputs and weights.
    #[test]
    fn matches_the_reference_on_the_byte_engine_lengths() {
        const ROWS: usize = 9;
        const IN: usize = 95;
        const OUT: usize = 6;
        let mut rng = Rng::new(0x11ea);
        let mut scratch = [0i16; COLS * IN];
        for (case, in_dim) in [31, 32, 33, 63, 64, 65, 95]
            .into_iter()
            .cycle()
            .take(42)
            .enumerate()
        {
            let rows = 1 + case % ROWS;
            let out_dim = 1 + case % OUT;
            let s = LinearShape {
                rows,
                in_dim,
                out_dim,
            };
            let (mut x, mut w) = ([0i8; ROWS * IN], [0i8; OUT * IN]);
            let (x, w) = (&mut x[..rows * in_dim], &mut w[..out_dim * in_dim]);
            let x_zp = [-128, 127, rng.i8()][case % 3];
            if case % 5 == 2 {
                x.fill(if x_zp < 0 { 127 } else { -128 });
                w.fill(-128);
            } else {
                rng.fill_i8(x);
                rng.fill_i8(w);
            }
            let (mut mult, mut shift) = ([0i32; OUT], [0i32; OUT]);
            for (m, sh) in mult.iter_mut().zip(shift.iter_mut()) {
                (*m, *sh) = quantize_multiplier(rng.range_f64(1e-5, 0.02)).unwrap();
            }
            let rq = Requant {
                mult: &mult[..out_dim],
                shift: &shift[..out_dim],
                out_zp: rng.i8(),
                act_min: -128,
                act_max: 127,
            };
            let b = [-900, 0, 17, 4000, -3, 55];
            let b = Some(&b[..out_dim]);
            let (mut want, mut got) = ([0i8; ROWS * OUT], [0i8; ROWS * OUT]);
            let (want, got) = (&mut want[..rows * out_dim], &mut got[..rows * out_dim]);
            linear_s8(s, x, x_zp, w, b, &rq, want).unwrap();
            linear_s8_fast(s, x, x_zp, w, b, &rq, &mut scratch, got).unwrap();
            assert_eq!(got, want, "case {case} {s:?}");
        }
    }

    /// `store_block` writes exactly `y[(r0 + p) · n + o]` for `p < valid`
    /// and the indices in range (a full block whose span passes the end of
    /// `y` takes the element-wise path), over strides 1..=5, row counts
    /// 1..=9 (every block position and short last block).
    #[test]
    fn store_block_writes_the_block_outputs_and_nothing_else() {
        const Y: usize = 5 * 9;
        let q = [11i16, 22, 33, 44];
        for n in 1..=5usize {
            for rows in 1..=9usize {
                for len in [rows * n, rows * n - 1] {
                    for o in 0..n {
                        for r0 in (0..rows).step_by(COLS) {
                            for valid in [COLS, (rows - r0).min(COLS)] {
                                let (mut got, mut want) = ([0i16; Y], [0i16; Y]);
                                let nz = NonZeroUsize::new(n).unwrap();
                                store_block(&mut got[..len], nz, o, r0, &q, valid);
                                for (p, &v) in q.iter().enumerate().take(valid) {
                                    let i = (r0 + p) * n + o;
                                    if i < len {
                                        want[i] = v;
                                    }
                                }
                                assert_eq!(
                                    got, want,
                                    "n {n} len {len} o {o} r0 {r0} valid {valid}"
                                );
                            }
                        }
                    }
                }
            }
        }
    }
}
