//! Layer normalisation over the last dimension of `[rows][cols]`:
//! `y = (x − mean) · (1 / sqrt(var + eps)) · gamma + beta` with the biased
//! variance (PyTorch / candle `LayerNorm`). Two passes per row in f32
//! (mean, then `Σ (x − mean)²`), sums in index order, `libm::sqrtf`.

use super::requant::quantize_f32;
use super::{expect_len, KernelError, QParams, RowsShape};

/// Checks shape, gamma/beta lengths and eps; returns the element count.
pub(crate) fn check(
    shape: RowsShape,
    x: usize,
    gamma: usize,
    beta: usize,
    y: usize,
    eps: f32,
) -> Result<(), KernelError> {
    let n = shape.len()?;
    if shape.cols == 0 || !eps.is_finite() || eps < 0.0 {
        return Err(KernelError::BadShape);
    }
    expect_len(x, n, KernelError::InputLen)?;
    expect_len(gamma, shape.cols, KernelError::ParamLen)?;
    expect_len(beta, shape.cols, KernelError::ParamLen)?;
    expect_len(y, n, KernelError::OutputLen)
}

/// Mean and `1 / sqrt(var + eps)` of one row given as a re-iterable source.
#[inline]
pub(crate) fn row_stats<I: Iterator<Item = f32> + Clone>(row: I, n: usize, eps: f32) -> (f32, f32) {
    let nf = n as f32;
    let mean = row.clone().fold(0.0f32, |s, v| s + v) / nf;
    let var = row.fold(0.0f32, |s, v| {
        let d = v - mean;
        s + d * d
    }) / nf;
    (mean, 1.0 / libm::sqrtf(var + eps))
}

/// `(v − mean) · inv · g + b`, in this order.
#[inline(always)]
pub(crate) fn scale(v: f32, (mean, inv): (f32, f32), g: f32, b: f32) -> f32 {
    (v - mean) * inv * g + b
}

/// f32 layer norm; `gamma`, `beta` have `cols` values.
pub fn layer_norm_f32(
    shape: RowsShape,
    x: &[f32],
    gamma: &[f32],
    beta: &[f32],
    eps: f32,
    y: &mut [f32],
) -> Result<(), KernelError> {
    check(shape, x.len(), gamma.len(), beta.len(), y.len(), eps)?;
    for (xr, yr) in x
        .chunks_exact(shape.cols)
        .zip(y.chunks_exact_mut(shape.cols))
    {
        let (mean, inv) = row_stats(xr.iter().copied(), shape.cols, eps);
        for (((yo, &v), &g), &b) in yr.iter_mut().zip(xr).zip(gamma).zip(beta) {
            *yo = scale(v, (mean, inv), g, b);
        }
    }
    Ok(())
}

/// int8-in / int8-out layer norm: each element is dequantised
/// (`xq.scale · (q − xq.zero_point)`), the row is normalised exactly as in
/// [`layer_norm_f32`] with f32 `gamma`/`beta`, and each result quantised with
/// `yq` by [`quantize_f32`] (round half away from zero, saturate). No scratch:
/// the dequantisation is recomputed per pass.
#[allow(clippy::too_many_arguments)]
pub fn layer_norm_s8(
    shape: RowsShape,
    x: &[i8],
    xq: QParams,
    gamma: &[f32],
    beta: &[f32],
    eps: f32,
    yq: QParams,
    y: &mut [i8],
) -> Result<(), KernelError> {
    check(shape, x.len(), gamma.len(), beta.len(), y.len(), eps)?;
    xq.check()?;
    yq.check()?;
    for (xr, yr) in x
        .chunks_exact(shape.cols)
        .zip(y.chunks_exact_mut(shape.cols))
    {
        let deq = xr.iter().map(|&q| xq.dequantize(q));
        let (mean, inv) = row_stats(deq.clone(), shape.cols, eps);
        for (((yo, v), &g), &b) in yr.iter_mut().zip(deq).zip(gamma).zip(beta) {
            *yo = quantize_f32(scale(v, (mean, inv), g, b), yq.scale, yq.zero_point);
        }
    }
    Ok(())
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::kernels::testutil::{dequant, widen, Rng};

    /// Widest row the tests draw.
    const MAX_COLS: usize = 100;

    /// f64 layer norm of one row `x` into `out[..x.len()]`.
    fn ref_ln64<'a>(x: &[f64], g: &[f32], b: &[f32], eps: f64, out: &'a mut [f64]) -> &'a [f64] {
        let n = x.len() as f64;
        let mean = x.iter().sum::<f64>() / n;
        let var = x.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / n;
        let out = &mut out[..x.len()];
        for (o, (v, (&g, &b))) in out.iter_mut().zip(x.iter().zip(g.iter().zip(b))) {
            *o = (v - mean) / libm::sqrt(var + eps) * f64::from(g) + f64::from(b);
        }
        out
    }

    #[test]
    fn f32_matches_f64() {
        let mut rng = Rng::new(5);
        for _ in 0..40 {
            let s = RowsShape {
                rows: rng.range_usize(1, 5),
                cols: rng.range_usize(1, 100),
            };
            let (mut x, mut g, mut b) = ([0.0f32; 5 * MAX_COLS], [0.0; MAX_COLS], [0.0; MAX_COLS]);
            let x = rng.fill_f32(&mut x[..s.rows * s.cols], -3.0, 5.0);
            let g = rng.fill_f32(&mut g[..s.cols], 0.5, 1.5);
            let b = rng.fill_f32(&mut b[..s.cols], -0.5, 0.5);
            let mut y = [0.0; 5 * MAX_COLS];
            let y = &mut y[..x.len()];
            layer_norm_f32(s, x, g, b, 1e-5, y).unwrap();
            let (mut x64, mut r) = ([0.0; MAX_COLS], [0.0; MAX_COLS]);
            for (xr, yr) in x.chunks(s.cols).zip(y.chunks(s.cols)) {
                let x64 = widen(xr, &mut x64);
                for (a, e) in yr.iter().zip(ref_ln64(x64, g, b, 1e-5, &mut r)) {
                    assert!(
                        (f64::from(*a) - e).abs() <= 2e-4 * (1.0 + e.abs()),
                        "{a} vs {e}"
                    );
                }
            }
        }
        // A constant row normalises to beta (var 0, eps keeps it finite).
        let mut y = [0.0; 3];
        layer_norm_f32(
            RowsShape { rows: 1, cols: 3 },
            &[7.0; 3],
            &[2.0; 3],
            &[0.25; 3],
            1e-5,
            &mut y,
        )
        .unwrap();
        assert_eq!(y, [0.25; 3]);
    }

    #[test]
    fn s8_within_one_lsb_of_f64() {
        let mut rng = Rng::new(6);
        for _ in 0..40 {
            let s = RowsShape {
                rows: rng.range_usize(1, 4),
                cols: rng.range_usize(2, 96),
            };
            let mut x = [0i8; 4 * MAX_COLS];
            let x = rng.fill_i8(&mut x[..s.rows * s.cols]);
            let xq = QParams {
                scale: rng.f32(0.01, 0.2),
                zero_point: rng.i8(),
            };
            let yq = QParams {
                scale: rng.f32(0.01, 0.05),
                zero_point: rng.i8(),
            };
            let (mut g, mut b) = ([0.0f32; MAX_COLS], [0.0f32; MAX_COLS]);
            let g = rng.fill_f32(&mut g[..s.cols], 0.5, 1.5);
            let b = rng.fill_f32(&mut b[..s.cols], -0.5, 0.5);
            let mut y = [0i8; 4 * MAX_COLS];
            let y = &mut y[..x.len()];
            layer_norm_s8(s, x, xq, g, b, 1e-5, yq, y).unwrap();
            let (mut x64, mut r) = ([0.0; MAX_COLS], [0.0; MAX_COLS]);
            for (xr, yr) in x.chunks(s.cols).zip(y.chunks(s.cols)) {
                let x64 = dequant(xr, xq, &mut x64);
                for (&a, e) in yr.iter().zip(ref_ln64(x64, g, b, 1e-5, &mut r)) {
                    let eq = libm::round(e / f64::from(yq.scale)) + f64::from(yq.zero_point);
                    let eq = eq.clamp(-128.0, 127.0);
                    assert!((f64::from(a) - eq).abs() <= 1.0, "{a} vs {eq}");
                }
            }
        }
    }

    #[test]
    fn errors() {
        let s = RowsShape { rows: 2, cols: 3 };
        let (x, g, mut y) = ([0.0f32; 6], [1.0f32; 3], [0.0f32; 6]);
        assert_eq!(
            layer_norm_f32(s, &x[..5], &g, &g, 1e-5, &mut y),
            Err(KernelError::InputLen)
        );
        assert_eq!(
            layer_norm_f32(s, &x, &g[..2], &g, 1e-5, &mut y),
            Err(KernelError::ParamLen)
        );
        assert_eq!(
            layer_norm_f32(s, &x, &g, &g[..2], 1e-5, &mut y),
            Err(KernelError::ParamLen)
        );
        assert_eq!(
            layer_norm_f32(s, &x, &g, &g, 1e-5, &mut y[..5]),
            Err(KernelError::OutputLen)
        );
        assert_eq!(
            layer_norm_f32(s, &x, &g, &g, f32::NAN, &mut y),
            Err(KernelError::BadShape)
        );
        let (xq, mut yq8) = ([0i8; 6], [0i8; 6]);
        let q = QParams {
            scale: 0.1,
            zero_point: 0,
        };
        let bad = QParams {
            scale: 0.0,
            zero_point: 0,
        };
        assert_eq!(
            layer_norm_s8(s, &xq, bad, &g, &g, 1e-5, q, &mut yq8),
            Err(KernelError::BadQuantParam)
        );
        assert_eq!(
            layer_norm_s8(s, &xq, q, &g, &g, 1e-5, bad, &mut yq8),
            Err(KernelError::BadQuantParam)
        );
        assert_eq!(layer_norm_s8(s, &xq, q, &g, &g, 1e-5, q, &mut yq8), Ok(()));
    }
}
