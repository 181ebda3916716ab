//! 2-D convolution of one CHW image (`[c][h][w]`), square `k × k` kernel,
//! stride, symmetric zero padding, and channel groups (`groups = 1`: plain
//! conv; `groups = in_c = out_c`: depthwise). Weights are
//! `[out_c][in_c / groups][k][k]`, bias `[out_c]`, output `[out_c][oh][ow]`
//! with `oh = (in_h + 2·pad − k) / stride + 1` (PyTorch `Conv2d`).
//!
//! Padding: the f32 kernel pads with 0.0; the int8 kernel pads with the input
//! zero point (real 0), whose term `(zp − zp) · w` is 0 — so padded taps are
//! skipped in both, and which taps are skipped depends only on the shape.
//! Accumulation order: input channel, then kernel row, then kernel column.

use super::requant::requantize;
use super::source::F32Source;
use super::{expect_len, mul, KernelError, Requant, MAX_DOT_LEN};

/// Shape of a conv2d call.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Conv2dShape {
    /// Input channels.
    pub in_c: usize,
    /// Input rows.
    pub in_h: usize,
    /// Input columns.
    pub in_w: usize,
    /// Output channels.
    pub out_c: usize,
    /// Kernel size (k × k).
    pub k: usize,
    /// Stride (both axes, ≥ 1).
    pub stride: usize,
    /// Zero padding on every border.
    pub pad: usize,
    /// Channel groups (divides `in_c` and `out_c`).
    pub groups: usize,
}

/// Validated sizes derived from a [`Conv2dShape`].
#[derive(Debug, Clone, Copy)]
pub(crate) struct Dims {
    pub(crate) oh: usize,
    pub(crate) ow: usize,
    pub(crate) cin_g: usize,
    pub(crate) cout_g: usize,
    in_len: usize,
    w_len: usize,
    out_len: usize,
}

impl Conv2dShape {
    /// A dense conv (`groups = 1`).
    pub const fn dense(
        in_c: usize,
        in_h: usize,
        in_w: usize,
        out_c: usize,
        k: usize,
        stride: usize,
        pad: usize,
    ) -> Self {
        Conv2dShape {
            in_c,
            in_h,
            in_w,
            out_c,
            k,
            stride,
            pad,
            groups: 1,
        }
    }

    /// A depthwise conv with channel multiplier 1.
    pub const fn depthwise(
        c: usize,
        h: usize,
        w: usize,
        k: usize,
        stride: usize,
        pad: usize,
    ) -> Self {
        Conv2dShape {
            in_c: c,
            in_h: h,
            in_w: w,
            out_c: c,
            k,
            stride,
            pad,
            groups: c,
        }
    }

    /// Output `(rows, cols)`, or `None` for an invalid shape.
    pub const fn out_hw(&self) -> Option<(usize, usize)> {
        if self.k == 0
            || self.stride == 0
            || self.in_h == 0
            || self.in_w == 0
            || self.pad > usize::MAX / 4
        {
            return None;
        }
        // in + 2·pad also bounds `n + pad` in `tap_range`.
        let (ph, pw) = match (
            self.in_h.checked_add(2 * self.pad),
            self.in_w.checked_add(2 * self.pad),
        ) {
            (Some(a), Some(b)) => (a, b),
            _ => return None,
        };
        if ph < self.k || pw < self.k {
            return None;
        }
        Some((
            (ph - self.k) / self.stride + 1,
            (pw - self.k) / self.stride + 1,
        ))
    }

    /// Multiply-accumulates of one call (taps in the padding included;
    /// saturates instead of overflowing, 0 for an invalid shape).
    pub const fn macs(&self) -> usize {
        match self.out_hw() {
            Some((oh, ow)) if self.groups > 0 => oh
                .saturating_mul(ow)
                .saturating_mul(self.out_c)
                .saturating_mul(self.in_c / self.groups)
                .saturating_mul(self.k)
                .saturating_mul(self.k),
            _ => 0,
        }
    }

    fn dims(&self) -> Result<Dims, KernelError> {
        let (oh, ow) = self.out_hw().ok_or(KernelError::BadShape)?;
        let g = self.groups;
        if g == 0
            || self.in_c == 0
            || self.out_c == 0
            || !self.in_c.is_multiple_of(g)
            || !self.out_c.is_multiple_of(g)
        {
            return Err(KernelError::BadShape);
        }
        let cin_g = self.in_c / g;
        let kk = mul(self.k, self.k)?;
        Ok(Dims {
            oh,
            ow,
            cin_g,
            cout_g: self.out_c / g,
            in_len: mul(mul(self.in_c, self.in_h)?, self.in_w)?,
            w_len: mul(mul(self.out_c, cin_g)?, kk)?,
            out_len: mul(mul(self.out_c, oh)?, ow)?,
        })
    }

    pub(crate) fn check(
        &self,
        x: usize,
        w: usize,
        b: Option<usize>,
        y: usize,
    ) -> Result<Dims, KernelError> {
        let d = self.dims()?;
        expect_len(x, d.in_len, KernelError::InputLen)?;
        expect_len(w, d.w_len, KernelError::WeightLen)?;
        if let Some(b) = b {
            expect_len(b, self.out_c, KernelError::BiasLen)?;
        }
        expect_len(y, d.out_len, KernelError::OutputLen)?;
        Ok(d)
    }
}

/// Range of kernel offsets `t` with `0 ≤ o·stride + t − pad < n`.
#[inline]
pub(crate) fn tap_range(o: usize, stride: usize, pad: usize, k: usize, n: usize) -> (usize, usize) {
    let base = o * stride; // ≤ in + 2·pad − k, no overflow (checked by out_hw)
    let lo = pad.saturating_sub(base).min(k);
    let hi = (n + pad).saturating_sub(base).min(k);
    (lo, hi.max(lo))
}

/// The shared loop nest: for every output element calls `mac(acc, x_index,
/// w_index)` over its in-range taps, then `store(oc, out_index, acc)`.
///
/// Index proof: `oc < out_c`, `ic = g·cin_g + icl < in_c`, `iy < in_h`,
/// `ix < in_w` by `tap_range`, so `x_index < in_c·in_h·in_w = x.len()`;
/// `w_index < out_c·cin_g·k·k = w.len()`; `out_index < out_c·oh·ow`.
#[inline]
fn conv_loop<A: Copy>(
    s: &Conv2dShape,
    d: &Dims,
    init: A,
    mut mac: impl FnMut(A, usize, usize) -> A,
    mut store: impl FnMut(usize, usize, A),
) {
    let k = s.k;
    for oc in 0..s.out_c {
        let ic0 = (oc / d.cout_g) * d.cin_g;
        for oy in 0..d.oh {
            let (ky0, ky1) = tap_range(oy, s.stride, s.pad, k, s.in_h);
            for ox in 0..d.ow {
                let (kx0, kx1) = tap_range(ox, s.stride, s.pad, k, s.in_w);
                let mut acc = init;
                for icl in 0..d.cin_g {
                    let x_plane = (ic0 + icl) * s.in_h;
                    let w_plane = (oc * d.cin_g + icl) * k;
                    for ky in ky0..ky1 {
                        let iy = oy * s.stride + ky - s.pad;
                        let x_row = (x_plane + iy) * s.in_w;
                        let w_row = (w_plane + ky) * k;
                        for kx in kx0..kx1 {
                            let ix = ox * s.stride + kx - s.pad;
                            acc = mac(acc, x_row + ix, w_row + kx);
                        }
                    }
                }
                store(oc, (oc * d.oh + oy) * d.ow + ox, acc);
            }
        }
    }
}

/// f32 conv2d; `bias`, when given, is added after the taps.
// Indexing cannot panic: indices proven in range, see `conv_loop`.
pub fn conv2d_f32(
    s: Conv2dShape,
    x: &[f32],
    w: &[f32],
    bias: Option<&[f32]>,
    y: &mut [f32],
) -> Result<(), KernelError> {
    let d = s.check(x.len(), w.len(), bias.map(<[f32]>::len), y.len())?;
    conv_loop(
        &s,
        &d,
        0.0f32,
        |acc, xi, wi| acc + x[xi] * w[wi],
        |oc, oi, acc| {
            y[oi] = match bias.and_then(|b| b.get(oc)) {
                Some(&b) => acc + b,
                None => acc,
            }
        },
    );
    Ok(())
}

/// int8 conv2d (TFLM scheme): `acc = Σ (x − x_zp) · w` over in-range taps
/// (exact int32), `⊕ bias[oc]` (saturating), then per-channel requantisation
/// with `rq` exactly as [`super::linear_s8`].
// Indexing cannot panic: indices proven in range, see `conv_loop`.
pub fn conv2d_s8(
    s: Conv2dShape,
    x: &[i8],
    x_zp: i8,
    w: &[i8],
    bias: Option<&[i32]>,
    rq: &Requant<'_>,
    y: &mut [i8],
) -> Result<(), KernelError> {
    let d = s.check(x.len(), w.len(), bias.map(<[i32]>::len), y.len())?;
    if mul(d.cin_g, mul(s.k, s.k)?)? > MAX_DOT_LEN {
        return Err(KernelError::BadShape);
    }
    rq.check(s.out_c)?;
    let zp = i32::from(x_zp);
    conv_loop(
        &s,
        &d,
        0i32,
        |acc, xi, wi| acc + (i32::from(x[xi]) - zp) * i32::from(w[wi]),
        |oc, oi, acc| {
            let acc = acc.saturating_add(bias.map_or(0, |b| b[oc]));
            y[oi] = requantize(
                acc,
                rq.mult[oc],
                rq.shift[oc],
                rq.out_zp,
                rq.act_min,
                rq.act_max,
            );
        },
    );
    Ok(())
}

/// Scratch floats [`conv2d_src`] needs: one kernel row of every output
/// channel of a group, and one input row split by stride phase.
pub const fn conv2d_src_scratch_len(s: &Conv2dShape) -> usize {
    let cout_g = match s.out_c.checked_div(s.groups) {
        Some(c) => c,
        None => 0,
    };
    let stride = if s.stride == 0 { 1 } else { s.stride };
    cout_g.saturating_mul(s.k) + s.in_w.div_ceil(stride).saturating_mul(stride)
}

/// [`conv2d_f32`] over weights and bias read from a [`F32Source`] (an F32
/// or F16 blob tensor in place), with `scratch` of
/// [`conv2d_src_scratch_len`] floats. The loop nest is input-row-stationary:
/// for each input channel and kernel row it decodes that kernel row of every
/// output channel, splits each input row by stride phase (so strided taps
/// read contiguously), and adds one tap to a whole output row at a time,
/// which vectorises. Every output element still receives its taps in
/// [`conv2d_f32`]'s order (input channel, kernel row, kernel column, from
/// 0.0, then the bias): the result is bit-identical for f32 weights.
pub fn conv2d_src<W: F32Source>(
    s: Conv2dShape,
    x: &[f32],
    w: W,
    bias: Option<W>,
    scratch: &mut [f32],
    y: &mut [f32],
) -> Result<(), KernelError> {
    let oh = s.out_hw().map_or(0, |(h, _)| h);
    conv2d_src_rows(s, [0, oh], x, w, bias, scratch, y)
}

/// [`conv2d_src`] for the output rows `rows[0] .. rows[1]` of every
/// channel only (the rest of `y` is left as it is); each of those outputs
/// gets the same taps in the same order, so the bits equal the whole
/// convolution's (the time-sliced plan runs the encoder band by band).
/// `BadShape` unless `rows[0] ≤ rows[1] ≤` the output height.
pub fn conv2d_src_rows<W: F32Source>(
    s: Conv2dShape,
    rows: [usize; 2],
    x: &[f32],
    w: W,
    bias: Option<W>,
    scratch: &mut [f32],
    y: &mut [f32],
) -> Result<(), KernelError> {
    let d = s.check(x.len(), w.len(), bias.map(|b| b.len()), y.len())?;
    let [r0, r1] = rows;
    if r0 > r1 || r1 > d.oh {
        return Err(KernelError::BadShape);
    }
    let (k, stride) = (s.k, s.stride);
    let phase_len = s.in_w.div_ceil(stride);
    let (wbuf, rest) = scratch
        .split_at_mut_checked(mul(d.cout_g, k)?)
        .ok_or(KernelError::ScratchLen)?;
    let xrow = rest
        .get_mut(..mul(phase_len, stride)?)
        .ok_or(KernelError::ScratchLen)?;
    let in_plane = mul(s.in_h, s.in_w)?;
    let band = (r0 * d.ow)..(r1 * d.ow);
    // A non-zero length the compiler sees: no zero-size panic path.
    let out_plane = core::num::NonZeroUsize::new(d.oh * d.ow).ok_or(KernelError::BadShape)?;
    for yp in y.chunks_exact_mut(out_plane.get()) {
        yp.get_mut(band.clone())
            .unwrap_or(&mut [])
            .iter_mut()
            .for_each(|v| *v = 0.0);
    }
    for ic in 0..s.in_c {
        let (g, icl) = (ic / d.cin_g, ic % d.cin_g);
        let xp = x.get(ic * in_plane..(ic + 1) * in_plane).unwrap_or(&[]);
        for ky in 0..k {
            // Kernel row `ky` of input channel `icl` for each output channel of group g.
            for (j, wk) in wbuf.chunks_exact_mut(k).enumerate() {
                let oc = g * d.cout_g + j;
                w.decode(((oc * d.cin_g + icl) * k + ky) * k, wk)?;
            }
            let (oy0, oy1) = tap_outputs(ky, stride, s.pad, s.in_h, d.oh);
            for oy in oy0.max(r0)..oy1.min(r1) {
                let iy = oy * stride + ky - s.pad; // in range by `tap_outputs`
                let src = xp.get(iy * s.in_w..(iy + 1) * s.in_w).unwrap_or(&[]);
                for (i, &v) in src.iter().enumerate() {
                    if let Some(o) = xrow.get_mut((i % stride) * phase_len + i / stride) {
                        *o = v;
                    }
                }
                // Kernel columns outermost (each output element still gets
                // them in order): the column's range is computed once.
                for kx in 0..k {
                    let (ox0, ox1) = tap_outputs(kx, stride, s.pad, s.in_w, d.ow);
                    // Input column ox·stride + kx − pad = (ox + base)·stride + phase.
                    let q = kx as isize - s.pad as isize;
                    let (phase, base) =
                        (q.rem_euclid(stride as isize), q.div_euclid(stride as isize));
                    let start = (phase as usize * phase_len) as isize + ox0 as isize + base;
                    let xs = xrow.get(start.max(0) as usize..).unwrap_or(&[]);
                    for (j, wk) in wbuf.chunks_exact(k).enumerate() {
                        let wv = wk.get(kx).copied().unwrap_or(0.0);
                        let at = ((g * d.cout_g + j) * d.oh + oy) * d.ow;
                        let ys = y.get_mut(at + ox0..at + ox1).unwrap_or(&mut []);
                        for (yv, &xv) in ys.iter_mut().zip(xs) {
                            *yv += xv * wv;
                        }
                    }
                }
            }
        }
    }
    if let Some(b) = bias {
        for (oc, yp) in y.chunks_exact_mut(out_plane.get()).enumerate() {
            let b = b.at(oc);
            yp.get_mut(band.clone())
                .unwrap_or(&mut [])
                .iter_mut()
                .for_each(|v| *v += b);
        }
    }
    Ok(())
}

/// Range of outputs `o` (of `n_out`) whose input index `o·stride + t − pad`
/// lies in `0..n_in`: the transpose of [`tap_range`].
#[inline]
pub(crate) fn tap_outputs(
    t: usize,
    stride: usize,
    pad: usize,
    n_in: usize,
    n_out: usize,
) -> (usize, usize) {
    let lo = pad.saturating_sub(t).div_ceil(stride);
    let hi = (n_in + pad).saturating_sub(t).div_ceil(stride).min(n_out);
    (lo.min(hi), hi)
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::kernels::opt::isa::Isa;
    use crate::kernels::opt::{conv2d_s8_fast, conv2d_s8_fast_isa, conv2d_s8_fast_scratch_len};
    use crate::kernels::requant::quantize_multiplier;
    use crate::kernels::testutil::{le_f16, le_f32, ref_requant, Rng};

    // Bounds of `random_shape` (k ≤ 5, pad ≤ k, in_h, in_w ≤ 12, in_c ≤ 6,
    // out_c ≤ 9, dense weights ≤ 5·4·5·5), for the tests' fixed storage.
    const MAX_IN_C: usize = 6;
    const MAX_C: usize = 9;
    const MAX_X: usize = MAX_IN_C * 12 * 12;
    const MAX_W: usize = 5 * 4 * 5 * 5;
    const MAX_PADDED: usize = MAX_IN_C * 22 * 22;
    const MAX_Y: usize = MAX_C * 22 * 22;

    /// Independent reference: explicitly zero-padded copy of the input into
    /// `p`, then the textbook 7-loop convolution in f64 / i64.
    fn padded<T: Copy>(s: &Conv2dShape, x: &[T], fill: T, p: &mut [T]) -> (usize, usize) {
        let (ph, pw) = (s.in_h + 2 * s.pad, s.in_w + 2 * s.pad);
        let p = &mut p[..s.in_c * ph * pw];
        p.fill(fill);
        for c in 0..s.in_c {
            for r in 0..s.in_h {
                for q in 0..s.in_w {
                    p[(c * ph + r + s.pad) * pw + q + s.pad] = x[(c * s.in_h + r) * s.in_w + q];
                }
            }
        }
        (ph, pw)
    }

    /// The reference convolution (bias-free) into `y[..out_c·oh·ow]`.
    fn ref_conv<'a, T: Copy, W: Copy>(
        s: &Conv2dShape,
        x: &[T],
        fill: T,
        w: &[W],
        f: impl Fn(T, W) -> f64,
        y: &'a mut [f64],
    ) -> &'a [f64] {
        let mut p = [fill; MAX_PADDED];
        let (ph, pw) = padded(s, x, fill, &mut p);
        let oh = (ph - s.k) / s.stride + 1;
        let ow = (pw - s.k) / s.stride + 1;
        let cin_g = s.in_c / s.groups;
        let cout_g = s.out_c / s.groups;
        let y = &mut y[..s.out_c * oh * ow];
        for oc in 0..s.out_c {
            for oy in 0..oh {
                for ox in 0..ow {
                    let mut acc = 0.0;
                    for icl in 0..cin_g {
                        let ic = (oc / cout_g) * cin_g + icl;
                        for ky in 0..s.k {
                            for kx in 0..s.k {
                                let xv =
                                    p[(ic * ph + oy * s.stride + ky) * pw + ox * s.stride + kx];
                                acc += f(xv, w[((oc * cin_g + icl) * s.k + ky) * s.k + kx]);
                            }
                        }
                    }
                    y[(oc * oh + oy) * ow + ox] = acc;
                }
            }
        }
        y
    }

    fn random_shape(rng: &mut Rng, case: usize) -> Conv2dShape {
        let groups_kind = case % 3;
        let k = rng.range_usize(1, 5);
        let pad = rng.range_usize(0, k);
        let in_h = rng.range_usize(k.saturating_sub(2 * pad).max(1), 12);
        let in_w = rng.range_usize(k.saturating_sub(2 * pad).max(1), 12);
        let stride = rng.range_usize(1, 3);
        match groups_kind {
            0 => Conv2dShape::dense(
                rng.range_usize(1, 4),
                in_h,
                in_w,
                rng.range_usize(1, 5),
                k,
                stride,
                pad,
            ),
            1 => Conv2dShape::depthwise(rng.range_usize(1, 6), in_h, in_w, k, stride, pad),
            _ => {
                let g = rng.range_usize(1, 3);
                Conv2dShape {
                    in_c: 2 * g,
                    in_h,
                    in_w,
                    out_c: 3 * g,
                    k,
                    stride,
                    pad,
                    groups: g,
                }
            }
        }
    }

    /// Fixed storage for one case's f32 input, weights and bias.
    struct F32Case {
        x: [f32; MAX_X],
        w: [f32; MAX_W],
        b: [f32; MAX_C],
    }

    impl F32Case {
        fn new() -> Self {
            F32Case {
                x: [0.0; MAX_X],
                w: [0.0; MAX_W],
                b: [0.0; MAX_C],
            }
        }

        /// Draws `x`, `w`, `b` of shape `s`, in that order.
        fn draw(&mut self, rng: &mut Rng, s: &Conv2dShape) -> (&[f32], &[f32], &[f32]) {
            let wlen = s.out_c * (s.in_c / s.groups) * s.k * s.k;
            (
                rng.fill_f32(&mut self.x[..s.in_c * s.in_h * s.in_w], -1.0, 1.0),
                rng.fill_f32(&mut self.w[..wlen], -1.0, 1.0),
                rng.fill_f32(&mut self.b[..s.out_c], -1.0, 1.0),
            )
        }
    }

    /// Bound of [`conv2d_src_scratch_len`] over `random_shape`: 5·5 + 12.
    const MAX_ROW: usize = 5 * 5 + 12;

    #[test]
    fn f32_matches_reference() {
        let mut rng = Rng::new(7);
        for case in 0..120 {
            let s = random_shape(&mut rng, case);
            let (oh, ow) = s.out_hw().unwrap();
            let mut data = F32Case::new();
            let (x, w, b) = data.draw(&mut rng, &s);
            let mut y = [0.0f32; MAX_Y];
            let y = &mut y[..s.out_c * oh * ow];
            conv2d_f32(s, x, w, Some(b), y).unwrap();
            let mut r = [0.0; MAX_Y];
            let r = ref_conv(&s, x, 0.0f32, w, |a, b| f64::from(a) * f64::from(b), &mut r);
            for (i, (a, e)) in y.iter().zip(r).enumerate() {
                let e = e + f64::from(b[i / (oh * ow)]);
                assert!(
                    (f64::from(*a) - e).abs() < 1e-5,
                    "case {case} {s:?} i {i}: {a} vs {e}"
                );
            }
        }
    }

    #[test]
    fn src_equals_slice_kernel_and_f16_rounds_weights() {
        use crate::format::{f16, LeSlice};
        let mut rng = Rng::new(17);
        for case in 0..60 {
            let s = random_shape(&mut rng, case);
            let (oh, ow) = s.out_hw().unwrap();
            let mut data = F32Case::new();
            let (x, w, b) = data.draw(&mut rng, &s);
            let mut want = [0.0f32; MAX_Y];
            let want = &mut want[..s.out_c * oh * ow];
            conv2d_f32(s, x, w, Some(b), want).unwrap();
            let mut row = [0.0f32; MAX_ROW];
            let row = &mut row[..conv2d_src_scratch_len(&s)];
            let mut y = [0.0f32; MAX_Y];
            let y = &mut y[..want.len()];
            conv2d_src(s, x, w, Some(b), row, y).unwrap();
            assert_eq!(y, want, "case {case}");
            let (mut wb, mut bb) = ([0u8; 4 * MAX_W], [0u8; 4 * MAX_C]);
            let (wl, bl) = (
                LeSlice::<f32>::from_le_bytes(le_f32(w, &mut wb)).unwrap(),
                LeSlice::<f32>::from_le_bytes(le_f32(b, &mut bb)).unwrap(),
            );
            conv2d_src(s, x, wl, Some(bl), row, y).unwrap();
            assert_eq!(y, want, "case {case}");
            let (mut wr, mut br) = ([0.0f32; MAX_W], [0.0f32; MAX_C]);
            let round = |v: &[f32], out: &mut [f32]| {
                out.iter_mut()
                    .zip(v)
                    .for_each(|(o, &a)| *o = f16::from_f32(a).to_f32());
            };
            round(w, &mut wr);
            round(b, &mut br);
            conv2d_f32(s, x, &wr[..w.len()], Some(&br[..b.len()]), want).unwrap();
            let (mut wh, mut bh) = ([0u8; 2 * MAX_W], [0u8; 2 * MAX_C]);
            let (wl, bl) = (
                LeSlice::<f16>::from_le_bytes(le_f16(w, &mut wh)).unwrap(),
                LeSlice::<f16>::from_le_bytes(le_f16(b, &mut bh)).unwrap(),
            );
            conv2d_src(s, x, wl, Some(bl), row, y).unwrap();
            assert_eq!(y, want, "case {case}");
            if !row.is_empty() {
                let short = row.len() - 1;
                assert_eq!(
                    conv2d_src(s, x, w, None, &mut row[..short], y),
                    Err(KernelError::ScratchLen)
                );
            }
        }
    }

    #[test]
    fn s8_matches_integer_reference_exactly() {
        let mut rng = Rng::new(8);
        for case in 0..120 {
            let s = random_shape(&mut rng, case);
            let (oh, ow) = s.out_hw().unwrap();
            let (mut x, mut w) = ([0i8; MAX_X], [0i8; MAX_W]);
            let x = rng.fill_i8(&mut x[..s.in_c * s.in_h * s.in_w]);
            let w = rng.fill_i8(&mut w[..s.out_c * (s.in_c / s.groups) * s.k * s.k]);
            let mut b = [0i32; MAX_C];
            let b = &mut b[..s.out_c];
            b.iter_mut().for_each(|v| *v = rng.range_i32(-5000, 5000));
            let x_zp = rng.i8();
            let (mut mult, mut shift) = ([0i32; MAX_C], [0i32; MAX_C]);
            let (mult, shift) = (&mut mult[..s.out_c], &mut shift[..s.out_c]);
            for (m, sh) in mult.iter_mut().zip(shift.iter_mut()) {
                (*m, *sh) = quantize_multiplier(rng.range_f64(1e-3, 0.1)).unwrap();
            }
            let rq = Requant {
                mult,
                shift,
                out_zp: rng.i8(),
                act_min: -100,
                act_max: 120,
            };
            let mut y = [0i8; MAX_Y];
            let y = &mut y[..s.out_c * oh * ow];
            conv2d_s8(s, x, x_zp, w, Some(b), &rq, y).unwrap();
            // The optimised kernel at every level: the same bits (so the
            // same checks below).
            for isa in Isa::available() {
                let (mut yf, mut scratch) = ([0i8; MAX_Y], [0i16; 4 * 4 * 25]);
                let yf = &mut yf[..y.len()];
                conv2d_s8_fast_isa(isa, s, x, x_zp, w, Some(b), &rq, &mut scratch, yf, None)
                    .unwrap();
                assert_eq!(yf, &y[..], "case {case} {s:?}: fast kernel, {isa:?}");
            }
            // Padding with x_zp, as TFLM does; products exact in f64.
            let zp = f64::from(x_zp);
            let mut r = [0.0; MAX_Y];
            let r = ref_conv(
                &s,
                x,
                x_zp,
                w,
                |a, b| (f64::from(a) - zp) * f64::from(b),
                &mut r,
            );
            for (i, (&a, &e)) in y.iter().zip(r).enumerate() {
                let oc = i / (oh * ow);
                let e = ref_requant(
                    e as i64 + i64::from(b[oc]),
                    mult[oc],
                    shift[oc],
                    rq.out_zp,
                    -100,
                    120,
                );
                assert_eq!(a, e, "case {case} {s:?} i {i}");
            }
        }
    }

    /// The optimised kernel's 3×3 paths on larger maps than
    /// `random_shape`'s: the column engine (whole rows for pixels with
    /// every tap in range, the general fill at the borders) and, on x86_64,
    /// the row path of convs with at most 27 taps and 64 output columns
    /// (the encoder's first layer), either side of both limits; the
    /// encoder's strides, odd sizes, both paddings, groups, and the extreme
    /// values, at every level, against the reference kernel (itself
    /// checked against the textbook above).
    #[test]
    fn fast_3x3_matches_the_reference_at_every_level() {
        const X: usize = 2 * 21 * 23;
        const Y: usize = 6 * 21 * 23;
        let mut rng = Rng::new(33);
        let shapes = [
            Conv2dShape::dense(2, 21, 23, 5, 3, 2, 1),
            Conv2dShape::dense(3, 17, 9, 6, 3, 1, 1),
            Conv2dShape::dense(3, 8, 13, 4, 3, 1, 0),
            Conv2dShape::dense(4, 9, 10, 3, 3, 2, 1),
            Conv2dShape::dense(1, 20, 20, 3, 3, 2, 0),
            Conv2dShape::dense(2, 3, 3, 2, 3, 1, 1),
            Conv2dShape::dense(2, 2, 128, 3, 3, 2, 1),
            Conv2dShape::dense(2, 2, 130, 3, 3, 2, 1),
            Conv2dShape::dense(1, 2, 65, 2, 3, 1, 1),
            Conv2dShape::dense(2, 7, 11, 3, 3, 3, 1),
            Conv2dShape {
                groups: 3,
                ..Conv2dShape::dense(3, 11, 12, 6, 3, 2, 1)
            },
        ];
        for (case, s) in shapes.into_iter().enumerate() {
            let (oh, ow) = s.out_hw().unwrap();
            let (mut x, mut w) = ([0i8; X], [0i8; 6 * 4 * 9]);
            let x = &mut x[..s.in_c * s.in_h * s.in_w];
            let w = &mut w[..s.out_c * (s.in_c / s.groups) * 9];
            let extreme = case == 1;
            if extreme {
                x.fill(127);
                w.fill(-128);
            } else {
                rng.fill_i8(x);
                rng.fill_i8(w);
            }
            let x_zp = if extreme { -128 } else { rng.i8() };
            let b = [-700, 0, 12, 3000, -1, 99];
            let (mut mult, mut shift) = ([0i32; 6], [0i32; 6]);
            for (m, sh) in mult.iter_mut().zip(shift.iter_mut()) {
                (*m, *sh) = quantize_multiplier(rng.range_f64(1e-4, 0.05)).unwrap();
            }
            let rq = Requant {
                mult: &mult[..s.out_c],
                shift: &shift[..s.out_c],
                out_zp: rng.i8(),
                act_min: -128,
                act_max: 127,
            };
            let b = Some(&b[..s.out_c]);
            let mut y = [0i8; Y];
            let y = &mut y[..s.out_c * oh * ow];
            conv2d_s8(s, x, x_zp, w, b, &rq, y).unwrap();
            for isa in Isa::available() {
                let (mut yf, mut scratch) = ([0i8; Y], [0i16; 4 * 4 * 9]);
                let yf = &mut yf[..y.len()];
                conv2d_s8_fast_isa(isa, s, x, x_zp, w, b, &rq, &mut scratch, yf, None).unwrap();
                assert_eq!(yf, &y[..], "case {case} {s:?} {isa:?}");
            }
        }
    }

    #[test]
    fn border_and_stride_cases() {
        // 3×3 all-ones kernel, pad 1, stride 2 on a 5×5 ones image: corners
        // see 4 taps, edges 6, the centre 9.
        let s = Conv2dShape::dense(1, 5, 5, 1, 3, 2, 1);
        assert_eq!(s.out_hw(), Some((3, 3)));
        let mut y = [0.0f32; 9];
        conv2d_f32(s, &[1.0; 25], &[1.0; 9], None, &mut y).unwrap();
        assert_eq!(y, [4.0, 6.0, 4.0, 6.0, 9.0, 6.0, 4.0, 6.0, 4.0]);
        // Kernel larger than the unpadded input.
        let s = Conv2dShape::dense(1, 2, 2, 1, 4, 1, 1);
        assert_eq!(s.out_hw(), Some((1, 1)));
        let mut y = [0.0f32];
        conv2d_f32(s, &[1.0, 2.0, 3.0, 4.0], &[1.0; 16], None, &mut y).unwrap();
        assert_eq!(y, [10.0]);
    }

    #[test]
    fn errors() {
        let s = Conv2dShape::dense(2, 4, 4, 3, 3, 1, 1);
        let (x, w, b, mut y) = ([0.0f32; 32], [0.0f32; 54], [0.0f32; 3], [0.0f32; 48]);
        assert_eq!(conv2d_f32(s, &x, &w, Some(&b), &mut y), Ok(()));
        assert_eq!(
            conv2d_f32(s, &x[1..], &w, None, &mut y),
            Err(KernelError::InputLen)
        );
        assert_eq!(
            conv2d_f32(s, &x, &w[1..], None, &mut y),
            Err(KernelError::WeightLen)
        );
        assert_eq!(
            conv2d_f32(s, &x, &w, Some(&b[1..]), &mut y),
            Err(KernelError::BiasLen)
        );
        assert_eq!(
            conv2d_f32(s, &x, &w, None, &mut y[1..]),
            Err(KernelError::OutputLen)
        );
        for bad in [
            Conv2dShape { stride: 0, ..s },
            Conv2dShape { k: 0, ..s },
            Conv2dShape { k: 7, ..s },
            Conv2dShape { groups: 2, ..s },
            Conv2dShape { groups: 0, ..s },
            Conv2dShape {
                pad: usize::MAX / 2,
                ..s
            },
        ] {
            assert_eq!(
                conv2d_f32(bad, &x, &w, None, &mut y),
                Err(KernelError::BadShape),
                "{bad:?}"
            );
        }
        let (xq, wq, mut yq) = ([0i8; 32], [0i8; 54], [0i8; 48]);
        let (m, sh) = ([1 << 30; 3], [0; 3]);
        let rq = Requant {
            mult: &m,
            shift: &sh,
            out_zp: 0,
            act_min: -128,
            act_max: 127,
        };
        assert_eq!(conv2d_s8(s, &xq, 0, &wq, None, &rq, &mut yq), Ok(()));
        let rq2 = Requant {
            mult: &m[..2],
            ..rq
        };
        assert_eq!(
            conv2d_s8(s, &xq, 0, &wq, None, &rq2, &mut yq),
            Err(KernelError::ParamLen)
        );
        // The optimised kernel refuses the same arguments, and a short scratch.
        let mut scratch = [0i16; 4 * 2 * 9];
        assert_eq!(conv2d_s8_fast_scratch_len(&s), scratch.len());
        let fast = |s, x: &[i8], w: &[i8], rq: &Requant<'_>, sc: &mut [i16], y: &mut [i8]| {
            conv2d_s8_fast(s, x, 0, w, None, rq, sc, y)
        };
        assert_eq!(fast(s, &xq, &wq, &rq, &mut scratch, &mut yq), Ok(()));
        assert_eq!(
            fast(s, &xq, &wq, &rq2, &mut scratch, &mut yq),
            Err(KernelError::ParamLen)
        );
        assert_eq!(
            fast(s, &xq, &wq, &rq, &mut scratch[1..], &mut yq),
            Err(KernelError::ScratchLen)
        );
        assert_eq!(
            fast(s, &xq[1..], &wq, &rq, &mut scratch, &mut yq),
            Err(KernelError::InputLen)
        );
        assert_eq!(
            fast(s, &xq, &wq[1..], &rq, &mut scratch, &mut yq),
            Err(KernelError::WeightLen)
        );
        assert_eq!(
            fast(s, &xq, &wq, &rq, &mut scratch, &mut yq[1..]),
            Err(KernelError::OutputLen)
        );
        assert_eq!(
            fast(
                Conv2dShape { k: 7, ..s },
                &xq,
                &wq,
                &rq,
                &mut scratch,
                &mut yq
            ),
            Err(KernelError::BadShape)
        );
    }
}
