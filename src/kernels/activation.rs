//! Element-wise activations and the row softmax. They work in place (an
//! activation never changes a length, and in-place saves a RAM buffer); for
//! an out-of-place call copy first.

use super::{KernelError, RowsShape};

/// √(2/π), the GELU tanh-approximation constant.
const GELU_C: f32 = 0.797_884_6;
/// Cubic coefficient of the GELU tanh approximation.
const GELU_A: f32 = 0.044_715;

/// ReLU: `max(x, 0)` (NaN stays NaN, −0.0 becomes 0.0).
pub fn relu_f32(x: &mut [f32]) {
    for v in x {
        *v = if *v > 0.0 || v.is_nan() { *v } else { 0.0 };
    }
}

/// int8 ReLU: real 0 is code `zp`, so ReLU is `max(q, zp)` (an integer
/// clamp; no requantisation, scale and zero point are unchanged).
pub fn relu_s8(x: &mut [i8], zp: i8) {
    for v in x {
        *v = (*v).max(zp);
    }
}

/// GELU, tanh approximation (candle `Tensor::gelu`, PyTorch
/// `gelu(approximate="tanh")`): `0.5·x·(1 + tanh(√(2/π)·(x + 0.044715·x³)))`,
/// evaluated in exactly this order with `libm::tanhf`.
pub fn gelu_f32(x: &mut [f32]) {
    for v in x {
        let t = *v;
        *v = 0.5 * t * (1.0 + libm::tanhf(GELU_C * (t + GELU_A * t * t * t)));
    }
}

/// Logistic sigmoid `1 / (1 + exp(−x))` via `libm::expf` (→ 0 for very
/// negative x, 1 for very positive x, never NaN for non-NaN input): the
/// values of [`sigmoid`] (`sigmoid_f32_fast` in `opt` gives the same bits
/// with 8-wide `expf`s).
pub fn sigmoid_f32(x: &mut [f32]) {
    for v in x {
        *v = sigmoid(*v);
    }
}

/// Scalar sigmoid (see [`sigmoid_f32`]).
#[inline]
pub fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + libm::expf(-x))
}

/// Hyperbolic tangent via `libm::tanhf`.
pub fn tanh_f32(x: &mut [f32]) {
    for v in x {
        *v = libm::tanhf(*v);
    }
}

/// Numerically stable softplus `ln(1 + eˣ) = max(x, 0) + log1p(exp(−|x|))`.
#[inline]
pub fn softplus(x: f32) -> f32 {
    x.max(0.0) + libm::log1pf(libm::expf(-libm::fabsf(x)))
}

/// Mish `x · tanh(softplus(x))` (DiffusionDrive's time modulation).
pub fn mish_f32(x: &mut [f32]) {
    for v in x {
        *v = *v * libm::tanhf(softplus(*v));
    }
}

/// Softmax of every row of a `[rows][cols]` buffer, in place:
/// `m = max(row)`, `e_i = expf(x_i − m)`, `s = Σ e_i` (index order),
/// `y_i = e_i / s`. Max subtraction makes it exact for all-negative or huge
/// rows (the largest term is exactly 1, so `s ≥ 1`).
pub fn softmax_rows_f32(shape: RowsShape, x: &mut [f32]) -> Result<(), KernelError> {
    if x.len() != shape.len()? {
        return Err(KernelError::InputLen);
    }
    if shape.cols == 0 {
        return Ok(());
    }
    for row in x.chunks_exact_mut(shape.cols) {
        softmax_row(row);
    }
    Ok(())
}

/// Softmax of one row in place (the kernel of [`softmax_rows_f32`]; shared
/// by attention): [`softmax_row_by`] with `libm::expf` (`opt`'s
/// `softmax_row` gives the same bits with 8-wide `expf`s).
pub(crate) fn softmax_row(row: &mut [f32]) {
    softmax_row_by(row, |a| a.map(libm::expf));
}

/// The softmax with `exp8` (`libm::expf` of 8 lanes, bit for bit) 8 at a
/// time: `e_i = expf(x_i − m)`, the sum in index order, then `e_i / s`
/// (the reference passes `libm::expf` per lane, `opt` its 8-lane `expf`).
/// Inlined into each caller so the lane loops use its registers.
#[inline(always)]
pub(crate) fn softmax_row_by(row: &mut [f32], exp8: impl Fn([f32; 8]) -> [f32; 8]) {
    let m = row.iter().fold(f32::NEG_INFINITY, |m, &v| m.max(v));
    let (chunks, tail) = row.as_chunks_mut::<8>();
    let mut sum = 0.0f32;
    for c in chunks {
        *c = exp8(c.map(|v| v - m));
        sum = c.iter().fold(sum, |s, &v| s + v);
    }
    if !tail.is_empty() {
        // Lanes past the row are 0 (their expf is not summed). Built lane
        // by lane: a masked store and a vector reload stalled (the reload
        // cannot be forwarded from the store buffer).
        let pad = core::array::from_fn(|i| tail.get(i).map_or(0.0, |&v| v - m));
        for (t, v) in tail.iter_mut().zip(exp8(pad)) {
            *t = v;
            sum += v;
        }
    }
    row.iter_mut().for_each(|v| *v /= sum);
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
pub(crate) mod tests {
    use super::*;
    use crate::kernels::testutil::Rng;

    // f64 references written from the textbook definitions.
    fn gelu64(x: f64) -> f64 {
        0.5 * x
            * (1.0 + libm::tanh((2.0 / core::f64::consts::PI).sqrt() * (x + 0.044715 * x * x * x)))
    }
    fn mish64(x: f64) -> f64 {
        x * libm::tanh(libm::log(1.0 + libm::exp(x)))
    }

    #[test]
    fn elementwise_match_f64() {
        let mut rng = Rng::new(3);
        const EXTREMES: [f32; 8] = [0.0, -0.0, 1e-6, -1e-6, 30.0, -30.0, 90.0, -90.0];
        let mut xs = [0.0f32; 2000 + EXTREMES.len()];
        rng.fill_f32(&mut xs[..2000], -12.0, 12.0);
        xs[2000..].copy_from_slice(&EXTREMES);
        let check = |f: fn(&mut [f32]), r: fn(f64) -> f64, tol: f64| {
            let mut y = xs;
            f(&mut y);
            for (&x, &v) in xs.iter().zip(&y) {
                let e = r(f64::from(x));
                assert!(
                    (f64::from(v) - e).abs() <= tol * (1.0 + e.abs()),
                    "x {x}: {v} vs {e}"
                );
            }
        };
        check(relu_f32, |x| x.max(0.0), 0.0);
        check(gelu_f32, gelu64, 2e-6);
        check(sigmoid_f32, |x| 1.0 / (1.0 + libm::exp(-x)), 2e-6);
        check(tanh_f32, libm::tanh, 2e-6);
        check(mish_f32, mish64, 2e-6);
        for &x in &xs {
            let e = libm::log(1.0 + libm::exp(f64::from(x)));
            assert!((f64::from(softplus(x)) - e).abs() <= 2e-6 * (1.0 + e));
        }
    }

    #[test]
    fn relu_s8_clamps_at_zero_point() {
        let mut x = [0i8; 256];
        x.iter_mut().zip(-128..=127).for_each(|(v, i)| *v = i);
        relu_s8(&mut x, -5);
        for (i, &v) in x.iter().enumerate() {
            let orig = i as i32 - 128;
            assert_eq!(i32::from(v), orig.max(-5));
        }
    }

    #[test]
    fn softmax_matches_f64_and_handles_extremes() {
        let mut rng = Rng::new(4);
        for _ in 0..40 {
            let s = RowsShape {
                rows: rng.range_usize(1, 6),
                cols: rng.range_usize(1, 50),
            };
            let n = s.rows * s.cols;
            let mut xa = [0.0f32; 6 * 50];
            rng.fill_f32(&mut xa[..n], -30.0, 30.0);
            if rng.range_usize(0, 1) == 0 {
                // All-negative, large-magnitude rows.
                xa[..n].iter_mut().for_each(|v| *v = -1000.0 - v.abs());
            }
            let orig = xa;
            let (x, orig) = (&mut xa[..n], &orig[..n]);
            softmax_rows_f32(s, x).unwrap();
            for (row, o) in x.chunks(s.cols).zip(orig.chunks(s.cols)) {
                let m = o
                    .iter()
                    .fold(f64::NEG_INFINITY, |m, &v| m.max(f64::from(v)));
                let den: f64 = o.iter().map(|&v| libm::exp(f64::from(v) - m)).sum();
                for (&y, &v) in row.iter().zip(o) {
                    let e = libm::exp(f64::from(v) - m) / den;
                    assert!((f64::from(y) - e).abs() <= 1e-6, "{y} vs {e}");
                }
                let total: f32 = row.iter().sum();
                assert!((total - 1.0).abs() < 1e-5);
            }
        }
        let mut x = [f32::MAX, f32::MAX, -f32::MAX];
        softmax_rows_f32(RowsShape { rows: 1, cols: 3 }, &mut x).unwrap();
        assert_eq!(x, [0.5, 0.5, 0.0]);
    }

    /// The slice sigmoid (8-wide `expf` where available) equals the scalar
    /// one bit for bit, every tail length, extremes and NaN included.
    #[test]
    fn sigmoid_slice_equals_scalar() {
        let mut rng = Rng::new(0x5196);
        let mut x = [0.0f32; 203];
        rng.fill_f32(&mut x, -120.0, 120.0);
        x[..8].copy_from_slice(&[
            0.0,
            -0.0,
            f32::INFINITY,
            -f32::INFINITY,
            f32::NAN,
            1e-8,
            88.8,
            -104.0,
        ]);
        for len in [0, 1, 7, 8, 9, 64, 203] {
            let mut y = x;
            sigmoid_f32(&mut y[..len]);
            for (&v, &o) in y[..len].iter().zip(&x) {
                let w = sigmoid(o);
                assert!(
                    v.to_bits() == w.to_bits() || (v.is_nan() && w.is_nan()),
                    "{o}: {v} vs {w}"
                );
            }
        }
    }

    /// The scalar definition: `expf(x_i − m)` by `libm`, summed in order.
    pub(crate) fn softmax_row_libm(row: &mut [f32]) {
        let m = row.iter().fold(f32::NEG_INFINITY, |m, &v| m.max(v));
        let mut sum = 0.0f32;
        for v in row.iter_mut() {
            *v = libm::expf(*v - m);
            sum += *v;
        }
        for v in row.iter_mut() {
            *v /= sum;
        }
    }

    /// A softmax test row: uniform in ±`[1, 30, 200, 1e30][case]`; cases
    /// 2 and 3 get a few of ±inf, ±f32::MAX, ±0, 1e30 and (when `nan`,
    /// as it poisons the row) NaN; case 4 is all equal, case 5 all −inf.
    pub(crate) fn test_row(rng: &mut Rng, x: &mut [f32], case: usize, nan: bool) {
        const SPECIAL: [f32; 8] = [
            f32::NEG_INFINITY,
            f32::INFINITY,
            f32::MAX,
            -f32::MAX,
            f32::NAN,
            0.0,
            -0.0,
            1e-30,
        ];
        let spread = [1.0, 30.0, 200.0, 1e30, 1.0, 1.0][case];
        rng.fill_f32(x, -spread, spread);
        if case == 2 || case == 3 {
            for _ in 0..rng.range_usize(0, 3) {
                let s = SPECIAL[rng.range_usize(0, SPECIAL.len() - 1)];
                if !s.is_nan() || nan {
                    x[rng.range_usize(0, x.len() - 1)] = s;
                }
            }
        }
        if case == 4 {
            let v = x[0];
            x.fill(v);
        }
        if case == 5 {
            x.fill(f32::NEG_INFINITY);
        }
    }

    #[test]
    fn softmax_errors() {
        let mut x = [0.0f32; 6];
        assert_eq!(
            softmax_rows_f32(RowsShape { rows: 2, cols: 4 }, &mut x),
            Err(KernelError::InputLen)
        );
        assert_eq!(
            softmax_rows_f32(RowsShape { rows: 2, cols: 0 }, &mut x),
            Err(KernelError::BadShape)
        );
        assert_eq!(
            softmax_rows_f32(RowsShape { rows: 0, cols: 0 }, &mut []),
            Ok(())
        );
    }
}
