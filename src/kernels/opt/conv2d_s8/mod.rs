//! Optimised [`conv2d_s8`](crate::kernels::conv2d_s8): same arguments and
//! the same output bits, plus an int16 scratch of
//! [`conv2d_s8_fast_scratch_len`] values.
//!
//! im2col into int16 (CMSIS-NN `arm_convolve_s8` style): for a block of
//! [`COLS`] output pixels, each pixel's receptive field is written as one
//! column in the weights' own `[in_c / groups][k][k]` order, holding
//! `x − x_zp` for an in-range tap and 0 for a padded one (whose reference
//! term is skipped, i.e. 0). The weight rows of the blob are then exactly
//! the rows of a matrix product with those columns ([`gemm_s8_blocks`](super::gemm_s8)): no weight
//! re-layout. The sums are exact integers (see `gemm_s8_blocks`), then the same
//! saturating bias add and requantisation as the reference, each channel's
//! read once per block ([`requant_into`], exact).

use super::gemm_s8::{fill_columns, gemm_s8_blocks, put_column, raw_into, Fill, Tap, COLS};
use super::isa::{self, Isa};
use super::requant::{requant16, requant8, requant_into, Stage};
use crate::kernels::conv2d::{tap_range, Conv2dShape};
use crate::kernels::{mul, KernelError, Requant, MAX_DOT_LEN};
use core::num::NonZeroUsize;

#[cfg(target_arch = "x86_64")]
mod x86;

/// Scratch int16 values [`conv2d_s8_fast`] needs: [`COLS`] receptive
/// fields of `in_c / groups · k · k` (0 for an invalid shape).
pub const fn conv2d_s8_fast_scratch_len(s: &Conv2dShape) -> usize {
    match s.in_c.checked_div(s.groups) {
        Some(c) => COLS
            .saturating_mul(c)
            .saturating_mul(s.k)
            .saturating_mul(s.k),
        None => 0,
    }
}

/// int8 conv2d, bit-identical to [`crate::kernels::conv2d_s8`] (same
/// errors for the same arguments, plus `ScratchLen`).
#[allow(clippy::too_many_arguments)] // conv2d_s8's arguments + scratch
pub fn conv2d_s8_fast(
    s: Conv2dShape,
    x: &[i8],
    x_zp: i8,
    w: &[i8],
    bias: Option<&[i32]>,
    rq: &Requant<'_>,
    scratch: &mut [i16],
    y: &mut [i8],
) -> Result<(), KernelError> {
    conv2d_s8_fast_isa(isa::detected(), s, x, x_zp, w, bias, rq, scratch, y, None)
}

/// [`conv2d_s8_fast`] for the output rows `rows[0] .. rows[1]` only (every
/// channel's): the other outputs of `y` are left as they are. The same
/// bytes as the whole convolution's for those rows (each output is the
/// same exact integer sum), so a convolution run band by band (the
/// time-sliced plan, [`crate::plan_step`]) equals one run whole.
/// `BadShape` unless `rows[0] ≤ rows[1] ≤` the output height.
#[allow(clippy::too_many_arguments)] // conv2d_s8_fast's arguments + the band
pub fn conv2d_s8_fast_rows(
    s: Conv2dShape,
    rows: [usize; 2],
    x: &[i8],
    x_zp: i8,
    w: &[i8],
    bias: Option<&[i32]>,
    rq: &Requant<'_>,
    scratch: &mut [i16],
    y: &mut [i8],
) -> Result<(), KernelError> {
    conv2d_s8_fast_isa(
        isa::detected(),
        s,
        x,
        x_zp,
        w,
        bias,
        rq,
        scratch,
        y,
        Some(rows),
    )
}

/// [`conv2d_s8_fast`] with the instruction set `isa` (clamped to
/// [`isa::machine`]; the tests run every level).
#[allow(clippy::too_many_arguments)] // conv2d_s8_fast's arguments + the level
#[inline(always)]
pub(crate) fn conv2d_s8_fast_isa(
    isa: Isa,
    s: Conv2dShape,
    x: &[i8],
    x_zp: i8,
    w: &[i8],
    bias: Option<&[i32]>,
    rq: &Requant<'_>,
    scratch: &mut [i16],
    y: &mut [i8],
    rows: Option<[usize; 2]>,
) -> Result<(), KernelError> {
    let d = s.check(x.len(), w.len(), bias.map(<[i32]>::len), y.len())?;
    let [oy0, oy1] = rows.unwrap_or([0, d.oh]);
    if oy0 > oy1 || oy1 > d.oh {
        return Err(KernelError::BadShape);
    }
    let isa = isa.min(isa::machine());
    let (k, stride, pad) = (s.k, s.stride, s.pad);
    let len = mul(d.cin_g, mul(k, k)?)?;
    if len > MAX_DOT_LEN {
        return Err(KernelError::BadShape);
    }
    rq.check(s.out_c)?;
    if scratch.len() < conv2d_s8_fast_scratch_len(&s) {
        return Err(KernelError::ScratchLen);
    }
    let npix = d.oh * d.ow;
    // The band's pixels: `p_off ..` of each channel's plane.
    let (p_off, band) = (oy0 * d.ow, (oy1 - oy0) * d.ow);
    if band == 0 {
        return Ok(());
    }
    let plane = s.in_h * s.in_w;
    // x86_64: the row path for a dense conv with few taps.
    #[cfg(target_arch = "x86_64")]
    if x86::rows(
        isa,
        s,
        (d.oh, d.ow, len),
        [oy0, oy1],
        x,
        x_zp,
        w,
        bias,
        rq,
        y,
    ) {
        return Ok(());
    }
    for g in 0..s.groups {
        let xg = x
            .get(g * d.cin_g * plane..(g + 1) * d.cin_g * plane)
            .ok_or(KernelError::InputLen)?;
        let wg = w
            .get(g * d.cout_g * len..(g + 1) * d.cout_g * len)
            .ok_or(KernelError::WeightLen)?;
        let oc0 = g * d.cout_g;
        // Non-zero chunk lengths the compiler can see, so `chunks_exact_mut`
        // links no zero-size panic (docs/EMBEDDED.md#panic-sites).
        let (Some(kn), Some(kkn)) = (NonZeroUsize::new(k), NonZeroUsize::new(mul(k, k)?)) else {
            return Err(KernelError::BadShape);
        };
        let geo = Geometry {
            k,
            kn,
            kkn,
            stride,
            pad,
            in_h: s.in_h,
            in_w: s.in_w,
            plane,
        };
        let own = NonZeroUsize::new(d.ow).ok_or(KernelError::BadShape)?;
        let fill = Im2col {
            geo,
            xg,
            zp: x_zp,
            own,
            p_off,
            at: (usize::MAX, 0, 0),
        };
        // `inline(always)`: the output stage belongs in the gemm's (per-ISA) loop.
        gemm_s8_blocks::<true, _>(
            isa,
            wg,
            d.cout_g,
            len,
            band,
            scratch,
            fill,
            #[inline(always)]
            |o, p0, acc| {
                let oc = oc0 + o;
                // The channel's output stage, read once per block.
                let st = stage(bias, rq, oc);
                let at = oc * npix + p_off + p0;
                let out = y.get_mut(at..at + acc.len()).unwrap_or(&mut []);
                // A block of the 2 × COLS engines as before; a whole
                // broadcast block: 8-lane stages (a channel's outputs are
                // contiguous across pixels); else by COLS.
                if acc.len() <= COLS {
                    requant_into(isa, &st, acc, out);
                } else if let (Ok(a), Ok(out)) = (
                    <[i32; 16]>::try_from(acc),
                    <&mut [i8; 16]>::try_from(&mut *out),
                ) {
                    *out = requant16(isa, &st, a);
                } else if let (Ok(a), Ok(out)) = (
                    <[i32; 8]>::try_from(acc),
                    <&mut [i8; 8]>::try_from(&mut *out),
                ) {
                    *out = requant8(isa, &st, a);
                } else {
                    for (a, out) in acc.chunks(COLS).zip(out.chunks_mut(COLS)) {
                        requant_into(isa, &st, a, out);
                    }
                }
            },
        )?;
    }
    Ok(())
}

/// The input side of an im2col: kernel, stride, padding, input size.
#[derive(Clone, Copy)]
struct Geometry {
    k: usize,
    /// `k` and `k · k`, non-zero.
    kn: NonZeroUsize,
    kkn: NonZeroUsize,
    stride: usize,
    pad: usize,
    in_h: usize,
    in_w: usize,
    /// `in_h · in_w`.
    plane: usize,
}

impl Geometry {
    /// Writes output pixel `(oy, ox)`'s receptive field into `col` (`[in_c
    /// / groups][k][k]`, in-range taps [`Tap::tap`], padding [`Tap::pad`])
    /// from the group's input `xg`. `K` is `k` made a constant (`0`: not
    /// one): a pixel whose taps are all in range (most of them) then copies
    /// whole `K`-wide rows with no padding or bounds per tap.
    #[inline(always)]
    fn fill<const K: usize, T: Tap>(&self, xg: &[i8], zp: i8, oy: usize, ox: usize, col: &mut [T]) {
        let (k, stride, pad) = (self.k, self.stride, self.pad);
        // In-range taps (a function of the position only): row oy·stride +
        // ky − pad for ky in ky0..ky1, column ox·stride + kx − pad for kx in
        // kx0..kx1; the rest is padding, 0.
        let (ky0, ky1) = tap_range(oy, stride, pad, k, self.in_h);
        let (kx0, kx1) = tap_range(ox, stride, pad, k, self.in_w);
        let (iy0, ix0) = (oy * stride + ky0 - pad, ox * stride + kx0 - pad);
        let base = iy0 * self.in_w + ix0;
        if K == 3 && ky0 == 0 && kx0 == 0 && ky1 == K && kx1 == K {
            self.interior3(xg, zp, base, col);
            return;
        }
        if K != 0 && ky0 == 0 && kx0 == 0 && ky1 == K && kx1 == K {
            for (icl, cplane) in col.chunks_exact_mut(K * K).enumerate() {
                let at = icl * self.plane + base;
                for (ky, crow) in cplane.chunks_exact_mut(K).enumerate() {
                    let a = at + ky * self.in_w;
                    let src = xg.get(a..a + K).unwrap_or(&[]);
                    for (c, &v) in crow.iter_mut().zip(src) {
                        *c = T::tap(v, zp);
                    }
                }
            }
            return;
        }
        col.iter_mut().for_each(|v| *v = T::pad(zp));
        let nx = kx1 - kx0;
        for (icl, cplane) in col.chunks_exact_mut(self.kkn.get()).enumerate() {
            let xp = xg
                .get(icl * self.plane..(icl + 1) * self.plane)
                .unwrap_or(&[]);
            let rows = cplane
                .chunks_exact_mut(self.kn.get())
                .skip(ky0)
                .take(ky1 - ky0);
            for (r, crow) in rows.enumerate() {
                let at = base + r * self.in_w;
                let src = xp.get(at..at + nx).unwrap_or(&[]);
                let dst = crow.get_mut(kx0..kx1).unwrap_or(&mut []);
                for (c, &v) in dst.iter_mut().zip(src) {
                    *c = T::tap(v, zp);
                }
            }
        }
    }
}

impl Geometry {
    /// [`Self::fill`] for a 3 × 3 kernel and a pixel whose taps are all in
    /// range, its first tap at `base` of each channel plane: per channel the
    /// three 3-tap rows as fixed-size arrays (one length check each, the 9
    /// taps stored at constant offsets). The general form's zipped row
    /// copies cost ≈ 8 instructions per tap on the Cortex-M7 (their bounds
    /// checks spilled the row pointers), about half of this one's.
    #[inline(always)]
    fn interior3<T: Tap>(&self, xg: &[i8], zp: i8, base: usize, col: &mut [T]) {
        let w = self.in_w;
        let (chans, _) = col.as_chunks_mut::<9>();
        let mut at = base;
        for c in chans {
            let win = xg.get(at..).unwrap_or(&[]);
            let row = |o: usize| win.get(o..).and_then(<[i8]>::first_chunk::<3>);
            let (Some(r0), Some(r1), Some(r2)) = (row(0), row(w), row(2 * w)) else {
                return;
            };
            *c = [
                r0[0], r0[1], r0[2], r1[0], r1[1], r1[2], r2[0], r2[1], r2[2],
            ]
            .map(|v| T::tap(v, zp));
            at += self.plane;
        }
    }
}

/// The column engine's im2col over one group's input `xg`: column `p` is
/// output pixel `p`'s receptive field ([`Geometry::fill`]).
struct Im2col<'a> {
    geo: Geometry,
    xg: &'a [i8],
    zp: i8,
    /// The output width, non-zero.
    own: NonZeroUsize,
    /// The first pixel of the band: column `p` is pixel `p_off + p`.
    p_off: usize,
    /// The next pixel and its (oy, ox).
    at: (usize, usize, usize),
}

impl Im2col<'_> {
    /// Pixel `p`'s column: the engine asks for pixels in order, so (oy, ox)
    /// follows `p` by increments (no per-pixel divide); any other `p` is
    /// recomputed (by a width the compiler knows is non-zero: no panic
    /// path).
    #[inline(always)]
    fn column<T: Tap>(&mut self, p: usize, col: &mut [T]) {
        let p = p + self.p_off;
        let ow = self.own.get();
        let (oy, ox) = if p == self.at.0 {
            (self.at.1, self.at.2)
        } else {
            (p / self.own, p % self.own)
        };
        self.at = if ox + 1 < ow {
            (p + 1, oy, ox + 1)
        } else {
            (p + 1, oy + 1, 0)
        };
        if self.geo.k == 3 {
            self.geo.fill::<3, T>(self.xg, self.zp, oy, ox, col);
        } else {
            self.geo.fill::<0, T>(self.xg, self.zp, oy, ox, col);
        }
    }
}

impl Fill for Im2col<'_> {
    #[inline(always)]
    fn fill(&mut self, j0: usize, valid: usize, len: usize, cols: &mut [i16]) {
        fill_columns(j0, valid, len, cols, |p, col| self.column(p, col));
    }

    fn raw_zp(&self) -> Option<i8> {
        Some(self.zp)
    }

    #[inline(always)]
    fn raw<'b>(
        &'b mut self,
        j0: usize,
        valid: usize,
        len: usize,
        buf: &'b mut [i8],
    ) -> [&'b [i8]; COLS] {
        raw_into(buf, len, |b| {
            fill_columns(j0, valid, len, b, |p, col| self.column(p, col));
        })
    }

    const INTERLEAVE: bool = true;

    /// Each pixel's field into `tmp`, then into the block.
    #[inline(always)]
    fn interleave(
        &mut self,
        j0: usize,
        valid: usize,
        len: usize,
        cols: usize,
        blk: &mut [u8],
        tmp: &mut [i8],
    ) {
        let Some(col) = tmp.get_mut(..len) else {
            return;
        };
        for p in 0..valid {
            self.column(j0 + p, col);
            put_column(blk, cols, p, col);
        }
    }
}

/// Channel `oc`'s output stage.
#[inline(always)]
fn stage(bias: Option<&[i32]>, rq: &Requant<'_>, oc: usize) -> Stage {
    Stage {
        bias: bias.and_then(|b| b.get(oc)).copied().unwrap_or(0),
        mult: rq.mult.get(oc).copied().unwrap_or(0),
        shift: rq.shift.get(oc).copied().unwrap_or(0),
        out_zp: rq.out_zp,
        act_min: rq.act_min,
        act_max: rq.act_max,
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::kernels::conv2d_s8;
    use crate::kernels::requant::quantize_multiplier;
    use crate::kernels::testutil::Rng;

    /// The column engine (more taps than the row path takes) equals the
    /// reference conv at every level, so on AVX-VNNI its byte form too:
    /// dot lengths 36..=72 (3×3, 4..=8 channels: one or two 32-byte chunks
    /// and a tail) and 2×2 (k with no constant fill), strides 1–2, padding 0
    /// and 1 (every border pixel), pixel counts that leave a short last
    /// block, zero points −128, 127 and random, extreme inputs and weights.
    #[test]
    fn column_engine_matches_the_reference_at_every_level() {
        const X: usize = 8 * 9 * 11;
        const Y: usize = 5 * 10 * 12;
        const W: usize = 5 * 8 * 9;
        let mut rng = Rng::new(0xc01);
        for case in 0..48usize {
            let in_c = 4 + case % 5;
            let k = if case % 7 == 6 { 2 } else { 3 };
            let (stride, pad) = (1 + case % 2, (case / 2) % 2);
            let (h, w) = (5 + case % 5, 6 + case % 6);
            let s = Conv2dShape::dense(in_c, h, w, 1 + case % 5, k, stride, pad);
            let (oh, ow) = s.out_hw().unwrap();
            let (mut x, mut wt) = ([0i8; X], [0i8; W]);
            let x = &mut x[..in_c * h * w];
            let wt = &mut wt[..s.out_c * in_c * k * k];
            let extreme = case % 6 == 1;
            let x_zp = match case % 3 {
                0 => -128,
                1 => 127,
                _ => rng.i8(),
            };
            if extreme {
                x.fill(if x_zp < 0 { 127 } else { -128 });
                wt.fill(-128);
            } else {
                rng.fill_i8(x);
                rng.fill_i8(wt);
            }
            let (mut mult, mut shift) = ([0i32; 5], [0i32; 5]);
            for (m, sh) in mult.iter_mut().zip(shift.iter_mut()) {
                (*m, *sh) = quantize_multiplier(rng.range_f64(1e-5, 0.02)).unwrap();
            }
            let rq = Requant {
                mult: &mult[..s.out_c],
                shift: &shift[..s.out_c],
                out_zp: rng.i8(),
                act_min: -128,
                act_max: 127,
            };
            let b = [-900, 0, 17, 4000, -3];
            let b = Some(&b[..s.out_c]);
            let mut y = [0i8; Y];
            let y = &mut y[..s.out_c * oh * ow];
            conv2d_s8(s, x, x_zp, wt, b, &rq, y).unwrap();
            for isa in Isa::available() {
                let (mut yf, mut scratch) = ([0i8; Y], [0i16; 4 * 8 * 9]);
                let yf = &mut yf[..y.len()];
                conv2d_s8_fast_isa(isa, s, x, x_zp, wt, b, &rq, &mut scratch, yf, None).unwrap();
                assert_eq!(yf, &y[..], "case {case} {s:?} {isa:?}");
            }
        }
    }
}
