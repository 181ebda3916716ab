//! Float weights read in place: a [`F32Source`] is anything that can decode
//! a range of f32 values — a plain `&[f32]`, or the little-endian F32 / F16
//! bytes of a weight blob ([`LeSlice`]), which need no alignment and are
//! never copied as a whole. Kernels over a source ([`super::linear_src`],
//! [`super::conv2d_src`], [`pointwise_row_src`]) decode one output channel's
//! weights at a time into a small caller scratch row and then compute exactly
//! as their `&[f32]` counterparts (same accumulation order), so an F32 blob
//! gives bit-identical results to `linear_f32` / `conv2d_f32`, and an F16
//! blob the results of f32 compute on the f16-rounded weights.

use super::{expect_len, mul, KernelError, MapShape};
use crate::format::{f16, Blob, DType, FormatError, LeScalar, LeSlice};

/// Read access to f32 values (see the module docs).
pub trait F32Source: Copy {
    /// Number of values.
    fn len(&self) -> usize;

    /// True when there are no values.
    fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Decodes values `start .. start + out.len()` into `out`;
    /// [`KernelError::WeightLen`] when that range is out of bounds.
    fn decode(&self, start: usize, out: &mut [f32]) -> Result<(), KernelError>;

    /// Value `i` (0.0 past the end; callers check lengths first).
    fn at(&self, i: usize) -> f32 {
        let mut v = [0.0];
        match self.decode(i, &mut v) {
            Ok(()) => v[0],
            Err(_) => 0.0,
        }
    }
}

impl F32Source for &[f32] {
    fn len(&self) -> usize {
        <[f32]>::len(self)
    }

    fn decode(&self, start: usize, out: &mut [f32]) -> Result<(), KernelError> {
        let end = start.checked_add(out.len()).ok_or(KernelError::WeightLen)?;
        let src = self.get(start..end).ok_or(KernelError::WeightLen)?;
        out.copy_from_slice(src);
        Ok(())
    }
}

/// A float element type stored in blobs (`f32`, `f16`): what the float
/// backend's weights may be.
pub trait FloatElem: LeScalar {
    /// The value as f32 (exact for both types).
    fn to_f32(self) -> f32;
}

impl FloatElem for f32 {
    #[inline]
    fn to_f32(self) -> f32 {
        self
    }
}

impl FloatElem for f16 {
    #[inline]
    fn to_f32(self) -> f32 {
        f16::to_f32(self)
    }
}

impl<T: FloatElem> F32Source for LeSlice<'_, T> {
    fn len(&self) -> usize {
        LeSlice::len(self)
    }

    fn decode(&self, start: usize, out: &mut [f32]) -> Result<(), KernelError> {
        let src = self.range(start, out.len()).ok_or(KernelError::WeightLen)?;
        for (o, v) in out.iter_mut().zip(src.iter()) {
            *o = v.to_f32();
        }
        Ok(())
    }
}

/// One row of a 1×1 convolution over a CHW map, f32 out:
/// `y[oc][col] = Σ_ic w[oc][ic] · x[ic][row][col] + bias[oc]` for every
/// column of map row `row`; `y` is `[out_c][map.w]`, `w` `[out_c][map.c]`.
/// Same accumulation order as [`super::linear_f32`] on the channels-last
/// cell (the candle model applies its 1×1 heads as linear maps over
/// channels). Lets a caller consume a large logit map row by row instead of
/// storing it. `row_buf` holds ≥ `map.c` floats.
pub fn pointwise_row_src<W: F32Source>(
    map: MapShape,
    x: &[f32],
    row: usize,
    w: W,
    bias: Option<W>,
    row_buf: &mut [f32],
    y: &mut [f32],
) -> Result<(), KernelError> {
    if map.c == 0 || map.h == 0 || map.w == 0 || row >= map.h || y.is_empty() {
        return Err(KernelError::BadShape);
    }
    let hw = mul(map.h, map.w)?;
    expect_len(x.len(), mul(map.c, hw)?, KernelError::InputLen)?;
    if !y.len().is_multiple_of(map.w) {
        return Err(KernelError::OutputLen);
    }
    let out_c = y.len() / map.w;
    expect_len(w.len(), mul(out_c, map.c)?, KernelError::WeightLen)?;
    if let Some(b) = bias {
        expect_len(b.len(), out_c, KernelError::BiasLen)?;
    }
    let wrow = row_buf.get_mut(..map.c).ok_or(KernelError::ScratchLen)?;
    // The cells of this map row start at x[ic·hw + row·w].
    let cells = x.get(row * map.w..).unwrap_or(&[]);
    for (oc, yr) in y.chunks_exact_mut(map.w).enumerate() {
        w.decode(oc * map.c, wrow)?;
        let b = bias.map(|b| b.at(oc));
        for (col, yo) in yr.iter_mut().enumerate() {
            let xs = cells.iter().skip(col).step_by(hw);
            let acc = wrow
                .iter()
                .zip(xs)
                .fold(0.0f32, |acc, (&wv, &xv)| acc + xv * wv);
            *yo = match b {
                Some(b) => acc + b,
                None => acc,
            };
        }
    }
    Ok(())
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::kernels::testutil::{le_f16, le_f32, Rng};
    use crate::kernels::{conv2d_f32, Conv2dShape};

    #[test]
    fn sources_decode_ranges() {
        let v = [1.5f32, -2.0, 3.25, 4.0];
        let (mut bytes, mut halves) = ([0u8; 16], [0u8; 8]);
        let bytes = le_f32(&v, &mut bytes);
        let le: LeSlice<'_, f32> = LeSlice::from_le_bytes(bytes).unwrap();
        let h: LeSlice<'_, f16> = LeSlice::from_le_bytes(le_f16(&v, &mut halves)).unwrap();
        assert!(LeSlice::<f32>::from_le_bytes(&bytes[..3]).is_none());
        let sl: &[f32] = &v;
        let mut out = [0.0f32; 2];
        type Decode<'a> = &'a dyn Fn(usize, &mut [f32]) -> Result<(), KernelError>;
        let sources: [Decode<'_>; 3] =
            [&|s, o| sl.decode(s, o), &|s, o| le.decode(s, o), &|s, o| {
                h.decode(s, o)
            }];
        for src in sources {
            src(1, &mut out).unwrap();
            // All four values are exact in f16 too.
            assert_eq!(out, [-2.0, 3.25]);
            assert_eq!(src(3, &mut out), Err(KernelError::WeightLen));
            assert_eq!(src(usize::MAX, &mut out), Err(KernelError::WeightLen));
        }
        assert_eq!((le.at(2), h.at(3), sl.at(9)), (3.25, 4.0, 0.0));
        assert_eq!((F32Source::len(&le), F32Source::len(&h)), (4, 4));
    }

    #[test]
    fn pointwise_row_equals_one_by_one_conv() {
        let mut rng = Rng::new(31);
        const C: usize = 5;
        const H: usize = 6;
        const W: usize = 7;
        const OUT_C: usize = 3;
        let map = MapShape { c: C, h: H, w: W };
        let out_c = OUT_C;
        let (mut x, mut w, mut b) = ([0.0; C * H * W], [0.0; OUT_C * C], [0.0; OUT_C]);
        rng.fill_f32(&mut x, -2.0, 2.0);
        rng.fill_f32(&mut w, -1.0, 1.0);
        rng.fill_f32(&mut b, -1.0, 1.0);
        let mut full = [0.0f32; OUT_C * H * W];
        let s = Conv2dShape::dense(map.c, map.h, map.w, out_c, 1, 1, 0);
        conv2d_f32(s, &x, &w, Some(&b), &mut full).unwrap();
        let mut buf = [0.0f32; 8];
        for row in 0..map.h {
            let mut y = [0.0f32; OUT_C * W];
            pointwise_row_src(map, &x, row, &w[..], Some(&b[..]), &mut buf, &mut y).unwrap();
            for oc in 0..out_c {
                for col in 0..map.w {
                    // Same order of operations: bit-identical.
                    assert_eq!(y[oc * map.w + col], full[(oc * map.h + row) * map.w + col]);
                }
            }
        }
        let mut y = [0.0f32; OUT_C * W];
        assert_eq!(
            pointwise_row_src(map, &x, map.h, &w[..], None, &mut buf, &mut y),
            Err(KernelError::BadShape)
        );
        assert_eq!(
            pointwise_row_src(map, &x, 0, &w[..], None, &mut buf[..4], &mut y),
            Err(KernelError::ScratchLen)
        );
        assert_eq!(
            pointwise_row_src(map, &x, 0, &w[..5], None, &mut buf, &mut y),
            Err(KernelError::WeightLen)
        );
    }
}

/// A float tensor of either storage type, read in place.
#[derive(Debug, Clone, Copy)]
pub enum Floats<'w> {
    /// F32 storage.
    F32(LeSlice<'w, f32>),
    /// F16 storage.
    F16(LeSlice<'w, f16>),
}

impl<'w> Floats<'w> {
    /// The F32 or F16 tensor `name` of shape `shape`.
    pub fn load(blob: &Blob<'w>, name: &str, shape: &[usize]) -> Result<Self, FormatError> {
        let t = blob.tensor(name)?;
        t.shape_check(shape)?;
        match t.dtype() {
            DType::F16 => Ok(Floats::F16(t.f16()?)),
            _ => Ok(Floats::F32(t.f32()?)),
        }
    }
}

impl F32Source for Floats<'_> {
    fn len(&self) -> usize {
        match self {
            Floats::F32(s) => s.len(),
            Floats::F16(s) => s.len(),
        }
    }

    fn decode(&self, start: usize, out: &mut [f32]) -> Result<(), KernelError> {
        match self {
            Floats::F32(s) => s.decode(start, out),
            Floats::F16(s) => s.decode(start, out),
        }
    }
}
