//! Fully connected layer over a set of tokens: `y[r] = W · x[r] + b`, with
//! `W` row-major `[out_dim][in_dim]`, `x` `[rows][in_dim]`, `y`
//! `[rows][out_dim]` (one token per row; `rows = 1` is the plain vector form).

use super::requant::requantize;
use super::source::F32Source;
use super::{expect_len, mul, KernelError, Requant, MAX_DOT_LEN};

/// Shape of a (batched) linear layer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LinearShape {
    /// Tokens (rows of `x` and `y`); may be 0.
    pub rows: usize,
    /// Input features (≥ 1).
    pub in_dim: usize,
    /// Output features (≥ 1).
    pub out_dim: usize,
}

impl LinearShape {
    /// MACs of one call (for budgets; saturates instead of overflowing).
    pub const fn macs(&self) -> usize {
        self.rows
            .saturating_mul(self.in_dim)
            .saturating_mul(self.out_dim)
    }

    /// Validates the shape and the slice lengths (`x`, `w`, bias, `y`).
    pub(crate) fn check(
        &self,
        x: usize,
        w: usize,
        b: Option<usize>,
        y: usize,
    ) -> Result<(), KernelError> {
        if self.in_dim == 0 || self.out_dim == 0 {
            return Err(KernelError::BadShape);
        }
        expect_len(x, mul(self.rows, self.in_dim)?, KernelError::InputLen)?;
        expect_len(w, mul(self.out_dim, self.in_dim)?, KernelError::WeightLen)?;
        if let Some(b) = b {
            expect_len(b, self.out_dim, KernelError::BiasLen)?;
        }
        expect_len(y, mul(self.rows, self.out_dim)?, KernelError::OutputLen)
    }
}

/// `Σ a[i] · b[i]` accumulated in index order from 0.0.
#[inline]
pub(crate) fn dot_f32(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).fold(0.0f32, |acc, (&x, &y)| acc + x * y)
}

/// Exact `Σ (x[i] − x_zp) · w[i]`; callers guarantee `len ≤ MAX_DOT_LEN`, so
/// the int32 sum cannot overflow.
#[inline]
pub(crate) fn dot_s8(x: &[i8], x_zp: i8, w: &[i8]) -> i32 {
    let zp = i32::from(x_zp);
    x.iter().zip(w).fold(0i32, |acc, (&a, &b)| {
        acc + (i32::from(a) - zp) * i32::from(b)
    })
}

/// f32 linear layer. `bias`, when given, has `out_dim` values and is added
/// after the dot product.
pub fn linear_f32(
    shape: LinearShape,
    x: &[f32],
    w: &[f32],
    bias: Option<&[f32]>,
    y: &mut [f32],
) -> Result<(), KernelError> {
    shape.check(x.len(), w.len(), bias.map(<[f32]>::len), y.len())?;
    for (xr, yr) in x
        .chunks_exact(shape.in_dim)
        .zip(y.chunks_exact_mut(shape.out_dim))
    {
        for (o, (wr, yo)) in w.chunks_exact(shape.in_dim).zip(yr.iter_mut()).enumerate() {
            let acc = dot_f32(xr, wr);
            *yo = match bias.and_then(|b| b.get(o)) {
                Some(&b) => acc + b,
                None => acc,
            };
        }
    }
    Ok(())
}

/// int8 linear layer (TFLM scheme, see the module docs of [`super`]):
/// `y[r][o] = requant(Σ_i (x[r][i] − x_zp) · w[o][i] ⊕ bias[o], o)` where ⊕ is
/// saturating int32 addition and `requant` uses `rq.mult[o]`, `rq.shift[o]`,
/// then adds `rq.out_zp` and clamps to `[rq.act_min, rq.act_max]`.
pub fn linear_s8(
    shape: LinearShape,
    x: &[i8],
    x_zp: i8,
    w: &[i8],
    bias: Option<&[i32]>,
    rq: &Requant<'_>,
    y: &mut [i8],
) -> Result<(), KernelError> {
    shape.check(x.len(), w.len(), bias.map(<[i32]>::len), y.len())?;
    if shape.in_dim > MAX_DOT_LEN {
        return Err(KernelError::BadShape);
    }
    rq.check(shape.out_dim)?;
    for (xr, yr) in x
        .chunks_exact(shape.in_dim)
        .zip(y.chunks_exact_mut(shape.out_dim))
    {
        let per_channel = w.chunks_exact(shape.in_dim).zip(rq.mult).zip(rq.shift);
        for (o, (((wr, &m), &s), yo)) in per_channel.zip(yr.iter_mut()).enumerate() {
            let b = bias.and_then(|b| b.get(o)).copied().unwrap_or(0);
            let acc = dot_s8(xr, x_zp, wr).saturating_add(b);
            *yo = requantize(acc, m, s, rq.out_zp, rq.act_min, rq.act_max);
        }
    }
    Ok(())
}

/// [`linear_f32`] over weights and bias read from a [`F32Source`] (an F32
/// or F16 blob tensor in place): each output channel's weight row is decoded
/// once into `row` (≥ `in_dim` floats) and dotted with every input row, in
/// the same order as [`linear_f32`] — bit-identical for f32 weights.
pub fn linear_src<W: F32Source>(
    shape: LinearShape,
    x: &[f32],
    w: W,
    bias: Option<W>,
    row: &mut [f32],
    y: &mut [f32],
) -> Result<(), KernelError> {
    shape.check(x.len(), w.len(), bias.map(|b| b.len()), y.len())?;
    let (n, m) = (shape.in_dim, shape.out_dim);
    let wrow = row.get_mut(..n).ok_or(KernelError::ScratchLen)?;
    let with_bias = |acc: f32, b: Option<f32>| match b {
        Some(b) => acc + b,
        None => acc,
    };
    for o in 0..m {
        w.decode(o * n, wrow)?;
        let b = bias.map(|b| b.at(o));
        // Four input rows at a time: four independent sums, each still in
        // index order from 0.0 (as `dot_f32`), so results are unchanged.
        let mut xb = x.chunks_exact(4 * n);
        let mut yb = y.chunks_exact_mut(4 * m);
        for (xs, ys) in (&mut xb).zip(&mut yb) {
            let (x01, x23) = xs.split_at(2 * n);
            let ((x0, x1), (x2, x3)) = (x01.split_at(n), x23.split_at(n));
            let mut acc = [0.0f32; 4];
            for ((((&wv, &a), &b1), &c), &d) in wrow.iter().zip(x0).zip(x1).zip(x2).zip(x3) {
                acc[0] += a * wv;
                acc[1] += b1 * wv;
                acc[2] += c * wv;
                acc[3] += d * wv;
            }
            for (yr, a) in ys.chunks_exact_mut(m).zip(acc) {
                if let Some(yo) = yr.get_mut(o) {
                    *yo = with_bias(a, b);
                }
            }
        }
        for (xr, yr) in xb
            .remainder()
            .chunks_exact(n)
            .zip(yb.into_remainder().chunks_exact_mut(m))
        {
            if let Some(yo) = yr.get_mut(o) {
                *yo = with_bias(dot_f32(xr, wrow), b);
            }
        }
    }
    Ok(())
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::kernels::opt::linear_s8_fast;
    use crate::kernels::requant::quantize_multiplier;
    use crate::kernels::testutil::{ref_requant, Rng};

    // Fixed test storage: the largest random shapes below (rows ≤ 5,
    // in ≤ 90, out ≤ 40).
    const ROWS: usize = 5;
    const IN: usize = 90;
    const OUT: usize = 40;

    fn ref_linear_f64<'a>(
        s: LinearShape,
        x: &[f32],
        w: &[f32],
        b: &[f32],
        y: &'a mut [f64; ROWS * OUT],
    ) -> &'a [f64] {
        let y = &mut y[..s.rows * s.out_dim];
        for r in 0..s.rows {
            for o in 0..s.out_dim {
                let mut acc = f64::from(b[o]);
                for i in 0..s.in_dim {
                    acc += f64::from(x[r * s.in_dim + i]) * f64::from(w[o * s.in_dim + i]);
                }
                y[r * s.out_dim + o] = acc;
            }
        }
        y
    }

    #[test]
    fn f32_matches_f64_reference() {
        let mut rng = Rng::new(1);
        for _ in 0..50 {
            let s = LinearShape {
                rows: rng.range_usize(0, 5),
                in_dim: rng.range_usize(1, 70),
                out_dim: rng.range_usize(1, 40),
            };
            let (mut xs, mut ws, mut bs) = ([0.0; ROWS * IN], [0.0; OUT * IN], [0.0; OUT]);
            let x = rng.fill_f32(&mut xs[..s.rows * s.in_dim], -2.0, 2.0);
            let w = rng.fill_f32(&mut ws[..s.out_dim * s.in_dim], -1.0, 1.0);
            let b = rng.fill_f32(&mut bs[..s.out_dim], -1.0, 1.0);
            let mut ys = [0.0f32; ROWS * OUT];
            let y = &mut ys[..s.rows * s.out_dim];
            linear_f32(s, x, w, Some(b), y).unwrap();
            let mut rs = [0.0f64; ROWS * OUT];
            let r = ref_linear_f64(s, x, w, b, &mut rs);
            // Error of a sequential f32 sum ≲ n·eps·Σ|terms|.
            let tol = 1e-6 * (s.in_dim as f64 + 1.0) * 2.0 + 1e-6;
            for (a, e) in y.iter().zip(r) {
                assert!((f64::from(*a) - e).abs() <= tol, "{a} vs {e}");
            }
            let mut y2s = [0.0f32; ROWS * OUT];
            let y2 = &mut y2s[..s.rows * s.out_dim];
            linear_f32(s, x, w, None, y2).unwrap();
            let zero = [0.0f32; OUT];
            let r2 = ref_linear_f64(s, x, w, &zero[..s.out_dim], &mut rs);
            for (a, e) in y2.iter().zip(r2) {
                assert!((f64::from(*a) - e).abs() <= tol);
            }
        }
    }

    #[test]
    fn src_equals_slice_kernel_and_f16_rounds_weights() {
        use crate::format::{f16, LeSlice};
        let mut rng = Rng::new(3);
        for _ in 0..20 {
            let s = LinearShape {
                rows: rng.range_usize(0, 5),
                in_dim: rng.range_usize(1, 70),
                out_dim: rng.range_usize(1, 40),
            };
            let (mut xs, mut ws, mut bs) = ([0.0; ROWS * IN], [0.0; OUT * IN], [0.0; OUT]);
            let x = rng.fill_f32(&mut xs[..s.rows * s.in_dim], -2.0, 2.0);
            let w = rng.fill_f32(&mut ws[..s.out_dim * s.in_dim], -1.0, 1.0);
            let b = rng.fill_f32(&mut bs[..s.out_dim], -1.0, 1.0);
            let (mut wants, mut rows, mut ys) =
                ([0.0f32; ROWS * OUT], [0.0f32; IN], [0.0f32; ROWS * OUT]);
            let want = &mut wants[..s.rows * s.out_dim];
            linear_f32(s, x, w, Some(b), want).unwrap();
            let row = &mut rows[..s.in_dim];
            let y = &mut ys[..s.rows * s.out_dim];
            linear_src(s, x, w, Some(b), row, y).unwrap();
            assert_eq!(y, want);
            // Little-endian bytes of `v` (4 or 2 per value) in fixed storage.
            fn le<'a, const N: usize>(
                v: &[f32],
                bytes: fn(f32) -> [u8; N],
                out: &'a mut [u8],
            ) -> &'a [u8] {
                for (o, &x) in out.chunks_exact_mut(N).zip(v) {
                    o.copy_from_slice(&bytes(x));
                }
                &out[..N * v.len()]
            }
            let (mut wb, mut bb) = ([0u8; 4 * OUT * IN], [0u8; 4 * OUT]);
            let (wl, bl) = (
                LeSlice::<f32>::from_le_bytes(le(w, f32::to_le_bytes, &mut wb)).unwrap(),
                LeSlice::<f32>::from_le_bytes(le(b, f32::to_le_bytes, &mut bb)).unwrap(),
            );
            linear_src(s, x, wl, Some(bl), row, y).unwrap();
            assert_eq!(y, want);
            // F16 storage = f32 compute on the f16-rounded values.
            let (mut wr, mut br) = ([0.0f32; OUT * IN], [0.0f32; OUT]);
            let round = |v: &[f32], out: &mut [f32]| {
                for (o, &a) in out.iter_mut().zip(v) {
                    *o = f16::from_f32(a).to_f32();
                }
            };
            round(w, &mut wr);
            round(b, &mut br);
            linear_f32(s, x, &wr[..w.len()], Some(&br[..b.len()]), want).unwrap();
            let half = |v: f32| f16::from_f32(v).to_le_bytes();
            let (wl, bl) = (
                LeSlice::<f16>::from_le_bytes(le(w, half, &mut wb)).unwrap(),
                LeSlice::<f16>::from_le_bytes(le(b, half, &mut bb)).unwrap(),
            );
            linear_src(s, x, wl, Some(bl), row, y).unwrap();
            assert_eq!(y, want);
        }
        let s = LinearShape {
            rows: 1,
            in_dim: 4,
            out_dim: 2,
        };
        let mut y = [0.0f32; 2];
        assert_eq!(
            linear_src(s, &[0.0; 4], &[0.0f32; 8][..], None, &mut [0.0; 3], &mut y),
            Err(KernelError::ScratchLen)
        );
        assert_eq!(
            linear_src(s, &[0.0; 4], &[0.0f32; 7][..], None, &mut [0.0; 4], &mut y),
            Err(KernelError::WeightLen)
        );
    }

    #[test]
    fn s8_matches_integer_reference_exactly() {
        let mut rng = Rng::new(2);
        for case in 0..60 {
            let s = LinearShape {
                rows: rng.range_usize(1, 4),
                in_dim: rng.range_usize(1, 90),
                out_dim: rng.range_usize(1, 24),
            };
            let (mut xs, mut ws) = ([0i8; ROWS * IN], [0i8; OUT * IN]);
            let x = rng.fill_i8(&mut xs[..s.rows * s.in_dim]);
            let w = rng.fill_i8(&mut ws[..s.out_dim * s.in_dim]);
            let mut bs = [0i32; OUT];
            let b = &mut bs[..s.out_dim];
            b.iter_mut()
                .for_each(|v| *v = rng.range_i32(-20_000, 20_000));
            let x_zp = rng.i8();
            let (mut ms, mut shs) = ([0i32; OUT], [0i32; OUT]);
            for (m, sh) in ms.iter_mut().zip(shs.iter_mut()).take(s.out_dim) {
                (*m, *sh) = quantize_multiplier(rng.range_f64(1e-4, 0.05)).unwrap();
            }
            let (mult, shift) = (&ms[..s.out_dim], &shs[..s.out_dim]);
            let (lo, hi) = if case % 3 == 0 {
                (rng.range_i32(-128, 0) as i8, 127)
            } else {
                (-128, 127)
            };
            let rq = Requant {
                mult,
                shift,
                out_zp: rng.i8(),
                act_min: lo,
                act_max: hi,
            };
            let mut ys = [0i8; ROWS * OUT];
            let y = &mut ys[..s.rows * s.out_dim];
            linear_s8(s, x, x_zp, w, Some(b), &rq, y).unwrap();
            // The optimised kernel: the same bits (so the same checks below).
            let (mut yf, mut scratch) = ([0i8; ROWS * OUT], [0i16; 4 * IN]);
            let yf = &mut yf[..y.len()];
            linear_s8_fast(s, x, x_zp, w, Some(b), &rq, &mut scratch, yf).unwrap();
            assert_eq!(yf, &y[..], "case {case}: fast kernel");
            for r in 0..s.rows {
                for o in 0..s.out_dim {
                    let mut acc = i64::from(b[o]);
                    for i in 0..s.in_dim {
                        acc += (i64::from(x[r * s.in_dim + i]) - i64::from(x_zp))
                            * i64::from(w[o * s.in_dim + i]);
                    }
                    let e = ref_requant(acc, mult[o], shift[o], rq.out_zp, lo, hi);
                    assert_eq!(y[r * s.out_dim + o], e, "case {case} r {r} o {o}");
                }
            }
        }
    }

    #[test]
    fn s8_saturates_at_extremes() {
        // Longest allowed dot product, all extremes: exact, then saturates.
        let n = MAX_DOT_LEN;
        let s = LinearShape {
            rows: 1,
            in_dim: n,
            out_dim: 2,
        };
        let x = [-128i8; MAX_DOT_LEN];
        let mut w = [127i8; 2 * MAX_DOT_LEN];
        w[..n].fill(-128);
        let (m, sh) = quantize_multiplier(0.5).unwrap();
        let rq = Requant {
            mult: &[m, m],
            shift: &[sh, sh],
            out_zp: 0,
            act_min: -128,
            act_max: 127,
        };
        let mut y = [0i8; 2];
        linear_s8(s, &x, 127, &w, Some(&[i32::MAX, i32::MIN]), &rq, &mut y).unwrap();
        assert_eq!(y, [127, -128]);
        // Unbiased, the exact sums n·255·128 and −n·255·127 still fit i32.
        let rq1 = Requant {
            mult: &[1 << 30, 1 << 30],
            shift: &[-20, -20],
            ..rq
        };
        let (mut want, mut got) = ([0i8; 2], [0i8; 2]);
        let mut scratch = [0i16; 4 * MAX_DOT_LEN];
        linear_s8(s, &x, 127, &w, None, &rq1, &mut want).unwrap();
        linear_s8_fast(s, &x, 127, &w, None, &rq1, &mut scratch[..], &mut got).unwrap();
        assert_eq!(got, want);
        let exact = |acc: i64| ref_requant(acc, 1 << 30, -20, 0, -128, 127);
        assert_eq!(
            want,
            [exact(n as i64 * 255 * 128), exact(-(n as i64) * 255 * 127)]
        );
    }

    /// [`linear_s8`]'s result, after checking that [`linear_s8_fast`] gives
    /// the same result and output.
    fn s8_both(
        s: LinearShape,
        x: &[i8],
        zp: i8,
        w: &[i8],
        b: Option<&[i32]>,
        rq: &Requant<'_>,
        y: &mut [i8],
    ) -> Result<(), KernelError> {
        let (mut yf, mut scratch) = ([0i8; 64], [0i16; 64]);
        let yf = &mut yf[..y.len()];
        let fast = linear_s8_fast(s, x, zp, w, b, rq, &mut scratch, yf);
        let r = linear_s8(s, x, zp, w, b, rq, y);
        assert_eq!((fast, &*yf), (r, &*y));
        r
    }

    #[test]
    fn errors() {
        let s = LinearShape {
            rows: 2,
            in_dim: 3,
            out_dim: 4,
        };
        let (x, w, b, mut y) = ([0.0f32; 6], [0.0f32; 12], [0.0f32; 4], [0.0f32; 8]);
        assert_eq!(
            linear_f32(s, &x[..5], &w, Some(&b), &mut y),
            Err(KernelError::InputLen)
        );
        assert_eq!(
            linear_f32(s, &x, &w[..11], Some(&b), &mut y),
            Err(KernelError::WeightLen)
        );
        assert_eq!(
            linear_f32(s, &x, &w, Some(&b[..3]), &mut y),
            Err(KernelError::BiasLen)
        );
        assert_eq!(
            linear_f32(s, &x, &w, None, &mut y[..7]),
            Err(KernelError::OutputLen)
        );
        let z = LinearShape {
            rows: 2,
            in_dim: 0,
            out_dim: 4,
        };
        assert_eq!(
            linear_f32(z, &[], &[], None, &mut y),
            Err(KernelError::BadShape)
        );
        let huge = LinearShape {
            rows: usize::MAX,
            in_dim: 2,
            out_dim: 1,
        };
        assert_eq!(
            linear_f32(huge, &x, &w, None, &mut y),
            Err(KernelError::BadShape)
        );

        let (xq, wq, mut yq) = ([0i8; 6], [0i8; 12], [0i8; 8]);
        let (m, sh) = ([1 << 30; 4], [0; 4]);
        let ok = Requant {
            mult: &m,
            shift: &sh,
            out_zp: 0,
            act_min: -128,
            act_max: 127,
        };
        assert_eq!(s8_both(s, &xq, 0, &wq, None, &ok, &mut yq), Ok(()));
        let short = Requant {
            mult: &m[..3],
            ..ok
        };
        assert_eq!(
            s8_both(s, &xq, 0, &wq, None, &short, &mut yq),
            Err(KernelError::ParamLen)
        );
        let bad = Requant {
            act_min: 5,
            act_max: 4,
            ..ok
        };
        assert_eq!(
            s8_both(s, &xq, 0, &wq, None, &bad, &mut yq),
            Err(KernelError::BadQuantParam)
        );
        let bad_shift = [0, 0, 32, 0];
        let bad = Requant {
            shift: &bad_shift,
            ..ok
        };
        assert_eq!(
            s8_both(s, &xq, 0, &wq, None, &bad, &mut yq),
            Err(KernelError::BadQuantParam)
        );
        let long = LinearShape {
            rows: 0,
            in_dim: MAX_DOT_LEN + 1,
            out_dim: 1,
        };
        let wl = [0i8; MAX_DOT_LEN + 1];
        let ok1 = Requant {
            mult: &m[..1],
            shift: &sh[..1],
            ..ok
        };
        assert_eq!(
            s8_both(long, &[], 0, &wl, None, &ok1, &mut []),
            Err(KernelError::BadShape)
        );
    }
}
