//! The float backend: f32 activations and compute, weights of element type
//! `E` (`f32` or `f16`) read in place from the blob through
//! [`F32Source`](crate::kernels::F32Source). `FloatBackend<f32>` and
//! `FloatBackend<f16>` are the two float paths; both report every activation
//! to an [`Observer`].

use super::{Activation, Backend, NoObserver, Observer, Point};
use crate::error::Error;
use crate::format::{Blob, FormatError, LeSlice, TensorView};
use crate::kernels::{
    attention_f32, conv2d_src_rows, deformable_f32, layer_norm_f32, linear_src, mish_f32,
    pointwise_row_src, relu_f32, AttnShape, Conv2dShape, DeformShape, F32Source, FloatElem,
    KernelError, LinearShape, MapShape, RowsShape,
};
use core::marker::PhantomData;

/// Weight element types of the float backend (`f32`, `f16`).
pub trait WeightElem: FloatElem {}
impl WeightElem for f32 {}
impl WeightElem for crate::format::f16 {}

use crate::config::LN_EPS;

/// The float backend; `O` receives every activation (see [`Observer`]).
#[derive(Debug, Default, Clone, Copy)]
pub struct FloatBackend<E, O = NoObserver> {
    /// The observer.
    pub observer: O,
    _elem: PhantomData<E>,
}

impl<E, O> FloatBackend<E, O> {
    /// A backend reporting to `observer`.
    pub fn new(observer: O) -> Self {
        Self {
            observer,
            _elem: PhantomData,
        }
    }
}

/// A linear layer or convolution of the float backend.
#[derive(Debug, Clone, Copy)]
pub struct FloatLinear<'w, E> {
    w: LeSlice<'w, E>,
    b: LeSlice<'w, E>,
    /// Output channels.
    out: usize,
    /// Weights per output channel (`in`, or `in·k·k`).
    per_out: usize,
    /// Parameter prefix (reported to [`Observer::layer`]).
    name: &'w str,
}

/// A LayerNorm of the float backend.
#[derive(Debug, Clone, Copy)]
pub struct FloatNorm<'w, E> {
    g: LeSlice<'w, E>,
    b: LeSlice<'w, E>,
    d: usize,
}

/// A parameter table of the float backend.
#[derive(Debug, Clone, Copy)]
pub struct FloatTable<'w, E> {
    t: LeSlice<'w, E>,
    rows: usize,
    cols: usize,
}

/// `tensor` checked for dtype `E` and `shape`, as typed elements.
pub(crate) fn typed<'w, E: WeightElem>(
    t: TensorView<'w>,
    shape: &[usize],
) -> Result<LeSlice<'w, E>, FormatError> {
    t.expect_dtype(E::DTYPE)?;
    t.shape_check(shape)?;
    t.typed::<E>()
}

/// Applies `act` in place.
fn activate(act: Activation, y: &mut [f32]) {
    match act {
        Activation::None => {}
        Activation::Relu => relu_f32(y),
        Activation::Mish => mish_f32(y),
    }
}

impl<E: WeightElem, O: Observer> FloatBackend<E, O> {
    /// Hands the computed output `p` to the observer (which may rewrite it).
    #[inline(always)]
    fn emit(&mut self, p: Point, y: &mut [f32]) {
        self.observer.rewrite(p, y);
        self.observer.observe(p, y);
    }

    /// The shared linear body (the four `linear*` ops differ only in how
    /// int8 would (de)quantise their input and output).
    #[allow(clippy::too_many_arguments)]
    fn linear_any(
        &mut self,
        l: &FloatLinear<'_, E>,
        x: &[f32],
        xp: Point,
        y: &mut [f32],
        yp: Point,
        act: Activation,
        scratch: &mut [f32],
    ) -> Result<(), Error> {
        if l.per_out == 0 || !x.len().is_multiple_of(l.per_out) {
            return Err(KernelError::InputLen.into());
        }
        let shape = LinearShape {
            rows: x.len() / l.per_out,
            in_dim: l.per_out,
            out_dim: l.out,
        };
        self.observer.layer(l.name, xp, yp);
        linear_src(shape, x, l.w, Some(l.b), scratch, y)?;
        activate(act, y);
        self.emit(yp, y);
        Ok(())
    }
}

fn same_len(a: usize, b: usize) -> Result<(), Error> {
    if a == b {
        Ok(())
    } else {
        Err(KernelError::OutputLen.into())
    }
}

impl<'w, E: WeightElem, O: Observer> Backend<'w> for FloatBackend<E, O> {
    type Act = f32;
    type Linear = FloatLinear<'w, E>;
    type Norm = FloatNorm<'w, E>;
    type Table = FloatTable<'w, E>;
    type Point = Point;

    fn load_linear(
        blob: &Blob<'w>,
        name: &str,
        weight: &[usize],
    ) -> Result<Self::Linear, FormatError> {
        let out = weight.first().copied().unwrap_or(0);
        let per_out = weight.iter().skip(1).product();
        let wt = blob.tensor_with_suffix(name, ".weight")?;
        Ok(FloatLinear {
            name: wt.name().strip_suffix(".weight").unwrap_or(""),
            w: typed(wt, weight)?,
            b: typed(blob.tensor_with_suffix(name, ".bias")?, &[out])?,
            out,
            per_out,
        })
    }

    fn load_norm(blob: &Blob<'w>, name: &str, d: usize) -> Result<Self::Norm, FormatError> {
        Ok(FloatNorm {
            g: typed(blob.tensor_with_suffix(name, ".weight")?, &[d])?,
            b: typed(blob.tensor_with_suffix(name, ".bias")?, &[d])?,
            d,
        })
    }

    fn load_table(
        blob: &Blob<'w>,
        name: &str,
        rows: usize,
        cols: usize,
    ) -> Result<Self::Table, FormatError> {
        Ok(FloatTable {
            t: typed(blob.tensor(name)?, &[rows, cols])?,
            rows,
            cols,
        })
    }

    fn load_point(_: &Blob<'w>, p: Point) -> Result<Point, FormatError> {
        Ok(p)
    }

    fn raster(&mut self, raster: &[u8], y: &mut [f32], yp: Point) -> Result<(), Error> {
        same_len(raster.len(), y.len())?;
        for (o, &b) in y.iter_mut().zip(raster) {
            *o = f32::from(b) / 255.0; // the trainer's `raster_tensor`
        }
        self.emit(yp, y);
        Ok(())
    }

    fn conv(
        &mut self,
        l: &Self::Linear,
        s: Conv2dShape,
        rows: [usize; 2],
        x: &[f32],
        xp: Point,
        y: &mut [f32],
        yp: Point,
        act: Activation,
        scratch: &mut [f32],
    ) -> Result<(), Error> {
        let (oh, ow) = s.out_hw().ok_or(KernelError::BadShape)?;
        if rows[0] == 0 {
            self.observer.layer(l.name, xp, yp);
        }
        conv2d_src_rows(s, rows, x, l.w, Some(l.b), scratch, y)?;
        // The activation on the band's rows of every channel.
        let band = rows[0] * ow..rows[1] * ow;
        let plane = core::num::NonZeroUsize::new(oh * ow).ok_or(KernelError::BadShape)?;
        for yc in y.chunks_exact_mut(plane.get()) {
            activate(act, yc.get_mut(band.clone()).unwrap_or(&mut []));
        }
        // The whole map once its last band is done (observers see the
        // map, and may rewrite it, as before the convolution was banded).
        if rows[1] == oh {
            self.emit(yp, y);
        }
        Ok(())
    }

    fn pointwise_row_to_f32(
        &mut self,
        l: &Self::Linear,
        map: MapShape,
        x: &[f32],
        xp: Point,
        row: usize,
        y: &mut [f32],
        yp: Point,
        scratch: &mut [f32],
    ) -> Result<(), Error> {
        if l.per_out != map.c || y.len() != l.out * map.w {
            return Err(KernelError::BadShape.into());
        }
        self.observer.layer(l.name, xp, yp);
        pointwise_row_src(map, x, row, l.w, Some(l.b), scratch, y)?;
        self.emit(yp, y);
        Ok(())
    }

    fn linear(
        &mut self,
        l: &Self::Linear,
        x: &[f32],
        xp: Point,
        y: &mut [f32],
        yp: Point,
        act: Activation,
        scratch: &mut [f32],
    ) -> Result<(), Error> {
        self.linear_any(l, x, xp, y, yp, act, scratch)
    }

    fn linear_from_f32(
        &mut self,
        l: &Self::Linear,
        x: &[f32],
        xp: Point,
        y: &mut [f32],
        yp: Point,
        act: Activation,
        scratch: &mut [f32],
    ) -> Result<(), Error> {
        self.observer.observe(xp, x);
        self.linear_any(l, x, xp, y, yp, act, scratch)
    }

    fn linear_to_f32(
        &mut self,
        l: &Self::Linear,
        x: &[f32],
        xp: Point,
        y: &mut [f32],
        yp: Point,
        scratch: &mut [f32],
    ) -> Result<(), Error> {
        self.linear_any(l, x, xp, y, yp, Activation::None, scratch)
    }

    fn linear_f32(
        &mut self,
        l: &Self::Linear,
        x: &[f32],
        xp: Point,
        y: &mut [f32],
        yp: Point,
        scratch: &mut [f32],
    ) -> Result<(), Error> {
        self.observer.observe(xp, x);
        self.linear_any(l, x, xp, y, yp, Activation::None, scratch)
    }

    fn add_norm(
        &mut self,
        n: &Self::Norm,
        x: &mut [f32],
        _: Point,
        r: &[f32],
        _: Point,
        yp: Point,
        scratch: &mut [f32],
    ) -> Result<(), Error> {
        same_len(x.len(), r.len())?;
        let d = n.d;
        if d == 0 || !x.len().is_multiple_of(d) {
            return Err(KernelError::BadShape.into());
        }
        // Scratch: the summed row, then gain and bias.
        let (sum, rest) = scratch
            .split_at_mut_checked(d)
            .ok_or(KernelError::ScratchLen)?;
        let (g, rest) = rest
            .split_at_mut_checked(d)
            .ok_or(KernelError::ScratchLen)?;
        let b = rest.get_mut(..d).ok_or(KernelError::ScratchLen)?;
        n.g.decode(0, g)?;
        n.b.decode(0, b)?;
        let row = RowsShape { rows: 1, cols: d };
        for (xr, rr) in x.chunks_exact_mut(d).zip(r.chunks_exact(d)) {
            for ((s, &a), &c) in sum.iter_mut().zip(xr.iter()).zip(rr) {
                *s = a + c;
            }
            layer_norm_f32(row, sum, g, b, LN_EPS, xr)?;
        }
        self.emit(yp, x);
        Ok(())
    }

    fn linear_add_norm(
        &mut self,
        l: &Self::Linear,
        h: &[f32],
        hp: Point,
        n: &Self::Norm,
        x: &mut [f32],
        xp: Point,
        op: Point,
        yp: Point,
        scratch: &mut [f32],
    ) -> Result<(), Error> {
        let (d, per) = (n.d, l.per_out);
        if d == 0 || l.out != d || !x.len().is_multiple_of(d) {
            return Err(KernelError::BadShape.into());
        }
        let rows = x.len() / d;
        same_len(h.len(), rows * per)?;
        // Row by row: the branch output needs only one row of scratch.
        let (y, rest) = scratch
            .split_at_mut_checked(d)
            .ok_or(KernelError::ScratchLen)?;
        for i in 0..rows {
            let (Some(hr), Some(xr)) =
                (h.get(i * per..(i + 1) * per), x.get_mut(i * d..(i + 1) * d))
            else {
                return Err(KernelError::BadShape.into());
            };
            self.linear_any(l, hr, hp, y, op, Activation::None, rest)?;
            self.add_norm(n, xr, xp, y, op, yp, rest)?;
        }
        Ok(())
    }

    fn attention(
        &mut self,
        s: AttnShape,
        q: &[f32],
        _: Point,
        k: &[f32],
        _: Point,
        v: &[f32],
        _: Point,
        out: &mut [f32],
        op: Point,
        scratch: &mut [f32],
    ) -> Result<(), Error> {
        attention_f32(s, q, k, v, scratch, out)?;
        self.emit(op, out);
        Ok(())
    }

    fn add(
        &mut self,
        x: &mut [f32],
        _: Point,
        r: &[f32],
        _: Point,
        yp: Point,
    ) -> Result<(), Error> {
        if r.is_empty() || !x.len().is_multiple_of(r.len()) {
            return Err(KernelError::InputLen.into());
        }
        for xr in x.chunks_exact_mut(r.len()) {
            for (a, &b) in xr.iter_mut().zip(r) {
                *a += b;
            }
        }
        self.emit(yp, x);
        Ok(())
    }

    fn load_rows(
        &mut self,
        t: &Self::Table,
        rows: Option<&[u16]>,
        y: &mut [f32],
        yp: Point,
    ) -> Result<(), Error> {
        table_rows(t, rows, y, |dst, src| dst.copy_from_slice(src), &mut [])?;
        self.emit(yp, y);
        Ok(())
    }

    fn add_rows(
        &mut self,
        t: &Self::Table,
        rows: Option<&[u16]>,
        x: &mut [f32],
        _: Point,
        yp: Point,
    ) -> Result<(), Error> {
        // `x + table`, the trainer's order (`tokens + pos`).
        let add = |dst: &mut [f32], src: &[f32]| {
            for (a, &b) in dst.iter_mut().zip(src) {
                *a += b;
            }
        };
        let mut buf = [0.0f32; crate::config::D_MODEL];
        table_rows(t, rows, x, add, &mut buf)?;
        self.emit(yp, x);
        Ok(())
    }

    fn copy(&mut self, x: &[f32], _: Point, y: &mut [f32], yp: Point) -> Result<(), Error> {
        same_len(x.len(), y.len())?;
        y.copy_from_slice(x);
        self.emit(yp, y);
        Ok(())
    }

    fn read_f32(&mut self, x: &[f32], _: Point, y: &mut [f32]) -> Result<(), Error> {
        same_len(x.len(), y.len())?;
        y.copy_from_slice(x);
        Ok(())
    }

    fn observe_f32(&mut self, p: Point, v: &[f32]) {
        self.observer.observe(p, v);
    }

    fn sample(
        &mut self,
        fmap: &[f32],
        _: Point,
        map: MapShape,
        ds: DeformShape,
        refs: &[[f32; 2]],
        offsets: &[[f32; 2]],
        weights: &[f32],
        out: &mut [f32],
        op: Point,
    ) -> Result<(), Error> {
        deformable_f32(fmap, map, ds, refs, offsets, weights, out)?;
        self.emit(op, out);
        Ok(())
    }

    fn mask_cells(
        &mut self,
        x: &[f32],
        _: Point,
        m: &[f32],
        y: &mut [f32],
        yp: Point,
    ) -> Result<(), Error> {
        same_len(x.len(), y.len())?;
        if m.is_empty() || !x.len().is_multiple_of(m.len()) {
            return Err(KernelError::InputLen.into());
        }
        for (yr, xr) in y.chunks_exact_mut(m.len()).zip(x.chunks_exact(m.len())) {
            for ((o, &v), &w) in yr.iter_mut().zip(xr).zip(m) {
                *o = v * w;
            }
        }
        self.emit(yp, y);
        Ok(())
    }

    fn gate_mix(
        &mut self,
        a: &[f32],
        _: Point,
        b: &[f32],
        _: Point,
        g: &[f32],
        y: &mut [f32],
        yp: Point,
    ) -> Result<(), Error> {
        same_len(a.len(), y.len())?;
        same_len(b.len(), y.len())?;
        same_len(g.len(), y.len())?;
        for (((o, &a), &b), &g) in y.iter_mut().zip(a).zip(b).zip(g) {
            // The trainer: q_c·g + q_d·(g·(−1) + 1), and −g + 1 is exactly 1 − g.
            *o = a * g + b * (1.0 - g);
        }
        self.emit(yp, y);
        Ok(())
    }

    fn modulate(
        &mut self,
        x: &mut [f32],
        _: Point,
        scale: &[f32],
        shift: &[f32],
        yp: Point,
    ) -> Result<(), Error> {
        same_len(scale.len(), shift.len())?;
        if scale.is_empty() || !x.len().is_multiple_of(scale.len()) {
            return Err(KernelError::InputLen.into());
        }
        for xr in x.chunks_exact_mut(scale.len()) {
            for ((v, &s), &t) in xr.iter_mut().zip(scale).zip(shift) {
                *v = *v * (s + 1.0) + t;
            }
        }
        self.emit(yp, x);
        Ok(())
    }
}

/// Applies `f(destination row, table row)` for each destination row of `y`:
/// table rows `rows` (or all in order). `buf` (≥ cols, or empty to decode
/// straight into `y`) receives the decoded row when `f` combines.
fn table_rows<E: WeightElem>(
    t: &FloatTable<'_, E>,
    rows: Option<&[u16]>,
    y: &mut [f32],
    f: impl Fn(&mut [f32], &[f32]),
    buf: &mut [f32],
) -> Result<(), Error> {
    let n = rows.map_or(t.rows, <[u16]>::len);
    if t.cols == 0 || y.len() != n * t.cols {
        return Err(KernelError::OutputLen.into());
    }
    for (k, yr) in y.chunks_exact_mut(t.cols).enumerate() {
        let r = match rows {
            Some(idx) => usize::from(idx.get(k).copied().unwrap_or(u16::MAX)),
            None => k,
        };
        if r >= t.rows {
            return Err(KernelError::InputLen.into());
        }
        if buf.is_empty() {
            t.t.decode(r * t.cols, yr)?;
        } else {
            let b = buf.get_mut(..t.cols).ok_or(KernelError::ScratchLen)?;
            t.t.decode(r * t.cols, b)?;
            f(yr, b);
        }
    }
    Ok(())
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    /// Records which points were reported and how many values each time
    /// (the first 16 reports; fixed storage, the core has no alloc).
    #[derive(Default)]
    struct Log {
        seen: [Option<(Point, usize, f32)>; 16],
        n: usize,
    }
    impl Observer for Log {
        fn observe(&mut self, p: Point, v: &[f32]) {
            if let Some(slot) = self.seen.get_mut(self.n) {
                *slot = Some((p, v.len(), v.iter().sum()));
            }
            self.n += 1;
        }
    }

    /// Little-endian bytes of up to 16 f32 values, in fixed storage.
    struct Le([u8; 64], usize);
    impl core::ops::Deref for Le {
        type Target = [u8];
        fn deref(&self) -> &[u8] {
            &self.0[..self.1]
        }
    }
    fn le(v: &[f32]) -> Le {
        let mut out = Le([0u8; 64], 4 * v.len());
        for (o, x) in out.0.chunks_exact_mut(4).zip(v) {
            o.copy_from_slice(&x.to_le_bytes());
        }
        out
    }

    #[test]
    fn ops_compute_and_report_their_points() {
        // A 2 → 3 linear layer with known weights: y = relu(W x + b).
        let (wb, bb) = (le(&[1.0, 2.0, -1.0, 0.5, 0.0, 1.0]), le(&[0.5, -10.0, 0.0]));
        let l = FloatLinear {
            w: LeSlice::<f32>::from_le_bytes(&wb).unwrap(),
            b: LeSlice::<f32>::from_le_bytes(&bb).unwrap(),
            out: 3,
            per_out: 2,
            name: "test",
        };
        let mut be = FloatBackend::<f32, Log>::new(Log::default());
        let mut scratch = [0.0f32; 8];
        let mut y = [0.0f32; 6];
        be.linear(
            &l,
            &[1.0, 1.0, 2.0, -2.0],
            Point::EgoToken,
            &mut y,
            Point::DetHidden,
            Activation::Relu,
            &mut scratch,
        )
        .unwrap();
        // Row 1: (1+2+0.5, −1+0.5−10, 0+1) → relu; row 2: (2−4+0.5, −2−1−10, −2).
        assert_eq!(y, [3.5, 0.0, 1.0, 0.0, 0.0, 0.0]);
        let mut f = [0.0f32; 3];
        be.linear_from_f32(
            &l,
            &[0.0, 2.0],
            Point::EgoFeatures,
            &mut f,
            Point::EgoToken,
            Activation::None,
            &mut scratch,
        )
        .unwrap();
        assert_eq!(f, [4.5, -9.0, 2.0]);
        assert_eq!(
            be.linear(
                &l,
                &[1.0; 3],
                Point::EgoToken,
                &mut y,
                Point::DetHidden,
                Activation::None,
                &mut scratch
            ),
            Err(Error::Kernel(KernelError::InputLen))
        );
        let log = &be.observer;
        assert_eq!(log.n, 3);
        let seen: [Option<(Point, usize)>; 3] =
            core::array::from_fn(|i| log.seen[i].map(|e| (e.0, e.1)));
        assert_eq!(
            seen,
            [
                Some((Point::DetHidden, 6)),
                Some((Point::EgoFeatures, 2)),
                Some((Point::EgoToken, 3))
            ]
        );

        // Gate, modulation, broadcast add against hand-computed values.
        let mut y = [0.0f32; 2];
        be.gate_mix(
            &[2.0, 4.0],
            Point::FdGOut,
            &[6.0, 8.0],
            Point::FdDeform,
            &[0.25, 1.0],
            &mut y,
            Point::FdFused,
        )
        .unwrap();
        assert_eq!(y, [5.0, 4.0]);
        let mut x = [1.0f32, 2.0, 3.0, 4.0];
        be.modulate(
            &mut x,
            Point::RefFfnNorm,
            &[1.0, -1.0],
            &[0.5, 0.25],
            Point::Modulated,
        )
        .unwrap();
        assert_eq!(x, [2.5, 0.25, 6.5, 0.25]);
        be.add(
            &mut x,
            Point::Modulated,
            &[1.0, 2.0],
            Point::TimeOut,
            Point::RefQuery,
        )
        .unwrap();
        assert_eq!(x, [3.5, 2.25, 7.5, 2.25]);
        assert!(be
            .add(
                &mut x,
                Point::Modulated,
                &[1.0; 3],
                Point::TimeOut,
                Point::RefQuery
            )
            .is_err());
    }

    #[test]
    fn add_norm_is_layer_norm_of_the_sum_and_tables_gather_rows() {
        let (gb, bb) = (le(&[1.0, 2.0]), le(&[0.0, 1.0]));
        let n = FloatNorm {
            g: LeSlice::<f32>::from_le_bytes(&gb).unwrap(),
            b: LeSlice::<f32>::from_le_bytes(&bb).unwrap(),
            d: 2,
        };
        let mut be = FloatBackend::<f32>::default();
        let mut scratch = [0.0f32; 8];
        // x + r = (1, 3): mean 2, var 1 → (−1, 1)/√(1 + 1e-5), then ·g + b.
        let mut x = [0.0f32, 2.0];
        be.add_norm(
            &n,
            &mut x,
            Point::L0SaQ,
            &[1.0, 1.0],
            Point::L0SaOut,
            Point::L0SaNorm,
            &mut scratch,
        )
        .unwrap();
        let inv = 1.0 / (1.0f64 + 1e-5).sqrt();
        assert!((f64::from(x[0]) + inv).abs() < 1e-6);
        assert!((f64::from(x[1]) - (2.0 * inv + 1.0)).abs() < 1e-6);
        assert!(be
            .add_norm(
                &n,
                &mut [0.0; 2],
                Point::L0SaQ,
                &[0.0; 2],
                Point::L0SaOut,
                Point::L0SaNorm,
                &mut scratch
            )
            .is_ok());

        let tb = le(&[0.0, 1.0, 10.0, 11.0, 20.0, 21.0]);
        let t = FloatTable {
            t: LeSlice::<f32>::from_le_bytes(&tb).unwrap(),
            rows: 3,
            cols: 2,
        };
        let mut y = [0.0f32; 4];
        be.load_rows(&t, Some(&[2, 0]), &mut y, Point::FdRegionKeys)
            .unwrap();
        assert_eq!(y, [20.0, 21.0, 0.0, 1.0]);
        be.add_rows(&t, Some(&[1, 1]), &mut y, Point::FdRegionKeys, Point::FdGK)
            .unwrap();
        assert_eq!(y, [30.0, 32.0, 10.0, 12.0]);
        let mut all = [0.0f32; 6];
        be.load_rows(&t, None, &mut all, Point::Queries).unwrap();
        assert_eq!(all, [0.0, 1.0, 10.0, 11.0, 20.0, 21.0]);
        assert!(be
            .load_rows(&t, Some(&[3, 0]), &mut y, Point::FdRegionKeys)
            .is_err());
        assert!(be.load_rows(&t, None, &mut y, Point::FdRegionKeys).is_err());
    }

    #[test]
    fn linear_add_norm_is_the_linear_then_add_norm() {
        // 2 → 2 layer, d = 2, 3 rows: the fused op equals the two ops
        // run one after the other, bit for bit, and reports the branch
        // output to the observer like the linear op does.
        let (wb, bb) = (le(&[1.0, -2.0, 0.5, 3.0]), le(&[0.25, -1.0]));
        let l = FloatLinear {
            w: LeSlice::<f32>::from_le_bytes(&wb).unwrap(),
            b: LeSlice::<f32>::from_le_bytes(&bb).unwrap(),
            out: 2,
            per_out: 2,
            name: "test",
        };
        let (gb, nb) = (le(&[1.5, -0.5]), le(&[0.1, 0.2]));
        let n = FloatNorm {
            g: LeSlice::<f32>::from_le_bytes(&gb).unwrap(),
            b: LeSlice::<f32>::from_le_bytes(&nb).unwrap(),
            d: 2,
        };
        let h = [0.3f32, -1.2, 2.0, 0.7, -0.4, 0.9];
        let x0 = [1.0f32, -0.5, 0.25, 4.0, -3.0, 2.5];
        let mut scratch = [0.0f32; 16];
        let (hp, xp, op, yp) = (
            Point::L0FfnHidden,
            Point::L0CaNorm,
            Point::L0FfnOut,
            Point::L0FfnNorm,
        );
        let mut be = FloatBackend::<f32, Log>::new(Log::default());
        let mut fused = x0;
        be.linear_add_norm(&l, &h, hp, &n, &mut fused, xp, op, yp, &mut scratch)
            .unwrap();
        let mut y = [0.0f32; 6];
        let mut plain = x0;
        let mut be2 = FloatBackend::<f32>::default();
        be2.linear(&l, &h, hp, &mut y, op, Activation::None, &mut scratch)
            .unwrap();
        be2.add_norm(&n, &mut plain, xp, &y, op, yp, &mut scratch)
            .unwrap();
        assert_eq!(fused, plain);
        assert_ne!(fused, x0);
        assert!(be.observer.seen.iter().flatten().any(|&(p, _, _)| p == op));
        // A residual of another row count is an error.
        assert!(be
            .linear_add_norm(&l, &h, hp, &n, &mut [0.0; 4], xp, op, yp, &mut scratch)
            .is_err());
    }
}
