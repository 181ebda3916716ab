//! Bilinear sampling of a CHW feature map at continuous `[row, col]` points,
//! deformable (multi-point, weighted) sampling, and the analytic gradients of
//! bilinear sampling that the trainer reproduces.
//!
//! Grid convention: integer coordinates are cell centres (`[0.0, 0.0]` is the
//! centre of cell (0, 0), as `config::bev_point_to_grid` returns); the four
//! taps are `(⌊r⌋, ⌊c⌋)`, `(⌊r⌋, ⌊c⌋+1)`, `(⌊r⌋+1, ⌊c⌋)`, `(⌊r⌋+1, ⌊c⌋+1)` with
//! weights `(1−fr)(1−fc)`, `(1−fr)fc`, `fr(1−fc)`, `fr·fc` (`fr = r − ⌊r⌋`),
//! summed in that order; a tap outside the map reads 0 (PyTorch
//! `grid_sample(mode="bilinear", padding_mode="zeros", align_corners=False)`
//! with `x_norm = (2·col + 1)/W − 1`, `y_norm = (2·row + 1)/H − 1`). A
//! non-finite coordinate samples 0 everywhere. Outputs are point-major
//! `[points][c]`, ready for a linear layer.

use super::requant::quantize_f32;
use super::{expect_len, mul, KernelError, QParams};

/// Shape of a feature map `[c][h][w]`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MapShape {
    /// Channels (≥ 1).
    pub c: usize,
    /// Rows (≥ 1).
    pub h: usize,
    /// Columns (≥ 1).
    pub w: usize,
}

impl MapShape {
    fn check(&self, fmap: usize) -> Result<usize, KernelError> {
        if self.c == 0 || self.h == 0 || self.w == 0 {
            return Err(KernelError::BadShape);
        }
        let hw = mul(self.h, self.w)?;
        expect_len(fmap, mul(self.c, hw)?, KernelError::InputLen)?;
        Ok(hw)
    }
}

/// One tap of a sampling point: in-plane index (0 when invalid), validity,
/// weight, and the weight's derivatives w.r.t. row and column.
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct Tap {
    pub(crate) idx: usize,
    pub(crate) valid: bool,
    pub(crate) wt: f32,
    d_r: f32,
    d_c: f32,
}

/// The four taps of a point, in the documented order.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Taps(pub(crate) [Tap; 4]);

/// `f32::clamp`'s arithmetic without its `min > max` panic path (which
/// the compiler cannot rule out for a runtime bound).
#[inline]
fn clamp(x: f32, lo: f32, hi: f32) -> f32 {
    let x = if x < lo { lo } else { x };
    if x > hi {
        hi
    } else {
        x
    }
}

impl Taps {
    pub(crate) fn new(p: [f32; 2], h: usize, w: usize) -> Taps {
        let [r, c] = p;
        if !(r.is_finite() && c.is_finite()) {
            return Taps([Tap::default(); 4]);
        }
        // Clamping to [-2, n+1] changes no tap value: beyond it all taps are outside.
        let r = clamp(r, -2.0, h as f32 + 1.0);
        let c = clamp(c, -2.0, w as f32 + 1.0);
        let (r0, c0) = (libm::floorf(r), libm::floorf(c));
        let (fr, fc) = (r - r0, c - c0);
        let (r0, c0) = (r0 as i64, c0 as i64);
        // (offset, weight, d weight / d coordinate) along one axis.
        let axis = |second: bool, f: f32| {
            if second {
                (1, f, 1.0)
            } else {
                (0, 1.0 - f, -1.0)
            }
        };
        Taps(
            [(false, false), (false, true), (true, false), (true, true)].map(|(dy, dx)| {
                let (oy, wy, dwy) = axis(dy, fr);
                let (ox, wx, dwx) = axis(dx, fc);
                let (rr, cc) = (r0 + oy, c0 + ox);
                let valid = rr >= 0 && cc >= 0 && (rr as usize) < h && (cc as usize) < w;
                Tap {
                    idx: if valid {
                        rr as usize * w + cc as usize
                    } else {
                        0
                    },
                    valid,
                    wt: wy * wx,
                    d_r: dwy * wx,
                    d_c: wy * dwx,
                }
            }),
        )
    }

    /// `Σ_valid coef(tap) · val(tap.idx)` in tap order.
    #[inline]
    fn sum(&self, coef: impl Fn(&Tap) -> f32, val: impl Fn(usize) -> f32) -> f32 {
        self.0
            .iter()
            .filter(|t| t.valid)
            .fold(0.0f32, |acc, t| acc + coef(t) * val(t.idx))
    }
}

/// Checks `points`/output lengths for a `[n][c]` output.
fn check_points(
    map: &MapShape,
    fmap: usize,
    points: usize,
    out: usize,
) -> Result<usize, KernelError> {
    let hw = map.check(fmap)?;
    expect_len(out, mul(points, map.c)?, KernelError::OutputLen)?;
    Ok(hw)
}

/// f32 bilinear sampling: `out[p][ch] = bilinear(fmap[ch], points[p])`.
// Indexing cannot panic: ch·hw + idx < c·hw (idx < hw by construction).
pub fn bilinear_f32(
    fmap: &[f32],
    map: MapShape,
    points: &[[f32; 2]],
    out: &mut [f32],
) -> Result<(), KernelError> {
    let hw = check_points(&map, fmap.len(), points.len(), out.len())?;
    for (&p, row) in points.iter().zip(out.chunks_exact_mut(map.c)) {
        let t = Taps::new(p, map.h, map.w);
        for (ch, o) in row.iter_mut().enumerate() {
            *o = t.sum(|t| t.wt, |i| fmap[ch * hw + i]);
        }
    }
    Ok(())
}

/// Bilinear sampling of an int8 feature map (per-tensor `fq`), f32 result:
/// `out = fq.scale · Σ_taps wt · (q − zp) as f32` — outside taps read real 0
/// (i.e. the zero point). The result stays f32 because its consumers (weighted
/// sums, gating) are float; quantise with [`quantize_f32`] if needed.
// Indexing cannot panic, as in `bilinear_f32`.
pub fn bilinear_s8(
    fmap: &[i8],
    fq: QParams,
    map: MapShape,
    points: &[[f32; 2]],
    out: &mut [f32],
) -> Result<(), KernelError> {
    let hw = check_points(&map, fmap.len(), points.len(), out.len())?;
    fq.check()?;
    let zp = i32::from(fq.zero_point);
    for (&p, row) in points.iter().zip(out.chunks_exact_mut(map.c)) {
        let t = Taps::new(p, map.h, map.w);
        for (ch, o) in row.iter_mut().enumerate() {
            *o = fq.scale * t.sum(|t| t.wt, |i| (i32::from(fmap[ch * hw + i]) - zp) as f32);
        }
    }
    Ok(())
}

/// Gradient of [`bilinear_f32`] w.r.t. the feature map: for every point and
/// channel, `grad_fmap[ch][tap] += wt · grad_out[p][ch]` (accumulates; zero
/// `grad_fmap` first). Outside taps receive nothing.
// Indexing cannot panic, as in `bilinear_f32`.
pub fn bilinear_grad_features(
    map: MapShape,
    points: &[[f32; 2]],
    grad_out: &[f32],
    grad_fmap: &mut [f32],
) -> Result<(), KernelError> {
    let hw = map.check(grad_fmap.len()).map_err(|e| match e {
        KernelError::InputLen => KernelError::OutputLen,
        e => e,
    })?;
    expect_len(
        grad_out.len(),
        mul(points.len(), map.c)?,
        KernelError::InputLen,
    )?;
    for (&p, g) in points.iter().zip(grad_out.chunks_exact(map.c)) {
        let t = Taps::new(p, map.h, map.w);
        for (ch, &gv) in g.iter().enumerate() {
            for tap in t.0.iter().filter(|t| t.valid) {
                grad_fmap[ch * hw + tap.idx] += tap.wt * gv;
            }
        }
    }
    Ok(())
}

/// Gradient of [`bilinear_f32`] w.r.t. the sampling points:
/// `grad_points[p] = [Σ_ch g·∂s/∂r, Σ_ch g·∂s/∂c]` (overwrites), with
/// `∂s/∂r = Σ_taps (±1)·w_col·f` and `∂s/∂c = Σ_taps w_row·(±1)·f`. At integer
/// coordinates (the kinks) this is the derivative from the right (the cell
/// of `⌊r⌋`), like PyTorch; a non-finite point gets 0.
// Indexing cannot panic, as in `bilinear_f32`.
pub fn bilinear_grad_locations(
    fmap: &[f32],
    map: MapShape,
    points: &[[f32; 2]],
    grad_out: &[f32],
    grad_points: &mut [[f32; 2]],
) -> Result<(), KernelError> {
    let hw = map.check(fmap.len())?;
    expect_len(
        grad_out.len(),
        mul(points.len(), map.c)?,
        KernelError::ParamLen,
    )?;
    expect_len(grad_points.len(), points.len(), KernelError::OutputLen)?;
    for ((&p, g), gp) in points
        .iter()
        .zip(grad_out.chunks_exact(map.c))
        .zip(grad_points.iter_mut())
    {
        let t = Taps::new(p, map.h, map.w);
        let (mut gr, mut gc) = (0.0f32, 0.0f32);
        for (ch, &gv) in g.iter().enumerate() {
            gr += gv * t.sum(|t| t.d_r, |i| fmap[ch * hw + i]);
            gc += gv * t.sum(|t| t.d_c, |i| fmap[ch * hw + i]);
        }
        *gp = [gr, gc];
    }
    Ok(())
}

/// Shape of a deformable sampling call: `nq` queries, each with `heads`
/// groups of `points` sampling points; head `h` reads channels
/// `h·c/heads .. (h+1)·c/heads` (Deformable-DETR single level).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DeformShape {
    /// Queries (may be 0).
    pub nq: usize,
    /// Heads (≥ 1, divides the map's channels).
    pub heads: usize,
    /// Points per head (≥ 1).
    pub points: usize,
}

impl DeformShape {
    /// Validates all lengths; returns (hw, channels per head, points per query).
    fn check(
        &self,
        map: &MapShape,
        fmap: usize,
        refs: usize,
        offs: usize,
        wts: usize,
        out: usize,
    ) -> Result<(usize, usize, usize), KernelError> {
        let hw = map.check(fmap)?;
        if self.heads == 0 || self.points == 0 || !map.c.is_multiple_of(self.heads) {
            return Err(KernelError::BadShape);
        }
        let per_q = mul(self.heads, self.points)?;
        let n = mul(self.nq, per_q)?;
        expect_len(refs, self.nq, KernelError::ParamLen)?;
        expect_len(offs, n, KernelError::ParamLen)?;
        expect_len(wts, n, KernelError::ParamLen)?;
        expect_len(out, mul(self.nq, map.c)?, KernelError::OutputLen)?;
        Ok((hw, map.c / self.heads, per_q))
    }
}

/// Scratch floats for [`deformable_s8`]: one f32 accumulator row of `c`.
pub const fn deformable_s8_scratch_len(c: usize) -> usize {
    c
}

#[allow(clippy::too_many_arguments)]
/// One query of deformable sampling into `acc` (`c` floats, overwritten):
/// `acc[h·ch + j] = Σ_p wts[h][p] · sample(h·ch + j, taps(ref + offs[h][p]))`.
fn deform_query(
    ds: &DeformShape,
    map: &MapShape,
    ch: usize,
    r: [f32; 2],
    offs: &[[f32; 2]],
    wts: &[f32],
    sample: impl Fn(usize, &Taps) -> f32,
    acc: &mut [f32],
) {
    acc.iter_mut().for_each(|a| *a = 0.0);
    let per_head = acc.chunks_exact_mut(ch).zip(
        offs.chunks_exact(ds.points)
            .zip(wts.chunks_exact(ds.points)),
    );
    for (h, (acc_h, (offs_h, wts_h))) in per_head.enumerate() {
        for (o, &wp) in offs_h.iter().zip(wts_h) {
            let t = Taps::new([r[0] + o[0], r[1] + o[1]], map.h, map.w);
            for (j, a) in acc_h.iter_mut().enumerate() {
                *a += wp * sample(h * ch + j, &t);
            }
        }
    }
}

/// f32 deformable sampling. `refs [nq]` are reference points, `offsets
/// [nq][heads][points]` learned offsets in grid cells (added to the
/// reference), `weights [nq][heads][points]` attention weights used as given
/// (apply [`super::softmax_rows_f32`] over `points` first for
/// Deformable-DETR semantics), `out [nq][c]`.
// Indexing cannot panic, as in `bilinear_f32`.
#[allow(clippy::too_many_arguments)]
pub fn deformable_f32(
    fmap: &[f32],
    map: MapShape,
    ds: DeformShape,
    refs: &[[f32; 2]],
    offsets: &[[f32; 2]],
    weights: &[f32],
    out: &mut [f32],
) -> Result<(), KernelError> {
    let (hw, ch, per_q) = ds.check(
        &map,
        fmap.len(),
        refs.len(),
        offsets.len(),
        weights.len(),
        out.len(),
    )?;
    for (((&r, offs), wts), row) in refs
        .iter()
        .zip(offsets.chunks_exact(per_q))
        .zip(weights.chunks_exact(per_q))
        .zip(out.chunks_exact_mut(map.c))
    {
        deform_query(
            &ds,
            &map,
            ch,
            r,
            offs,
            wts,
            |c, t| t.sum(|t| t.wt, |i| fmap[c * hw + i]),
            row,
        );
    }
    Ok(())
}

/// Deformable sampling of an int8 map: each sample as [`bilinear_s8`] (f32),
/// weighted sums in f32 in `scratch` ([`deformable_s8_scratch_len`]), then
/// each output quantised with `out_q` by [`quantize_f32`].
#[allow(clippy::too_many_arguments)]
pub fn deformable_s8(
    fmap: &[i8],
    fq: QParams,
    map: MapShape,
    ds: DeformShape,
    refs: &[[f32; 2]],
    offsets: &[[f32; 2]],
    weights: &[f32],
    scratch: &mut [f32],
    out_q: QParams,
    out: &mut [i8],
) -> Result<(), KernelError> {
    let a = DeformArgs {
        fmap,
        fq,
        map,
        ds,
        refs,
        offsets,
        weights,
        out_q,
    };
    deformable_s8_each(a, scratch, out, |acc, row| {
        for (o, &a) in row.iter_mut().zip(acc) {
            *o = quantize_f32(a, out_q.scale, out_q.zero_point);
        }
    })
}

/// The inputs of [`deformable_s8`] but the scratch and the output.
#[derive(Clone, Copy)]
pub(crate) struct DeformArgs<'a> {
    pub fmap: &'a [i8],
    pub fq: QParams,
    pub map: MapShape,
    pub ds: DeformShape,
    pub refs: &'a [[f32; 2]],
    pub offsets: &'a [[f32; 2]],
    pub weights: &'a [f32],
    pub out_q: QParams,
}

impl DeformArgs<'_> {
    /// Validates everything but the scratch for an output of `out`
    /// values; returns (hw, channels per head ≥ 1, points per query ≥ 1).
    pub(crate) fn check(&self, out: usize) -> Result<(usize, usize, usize), KernelError> {
        let (hw, ch, per_q) = self.ds.check(
            &self.map,
            self.fmap.len(),
            self.refs.len(),
            self.offsets.len(),
            self.weights.len(),
            out,
        )?;
        self.fq.check()?;
        self.out_q.check()?;
        // Zero channels: nothing to sample (and no zero chunk size below).
        if ch == 0 || per_q == 0 {
            return Err(KernelError::BadShape);
        }
        Ok((hw, ch, per_q))
    }
}

/// [`deformable_s8`] with its output stage `finish(sums, out_row)` given
/// (per query, in query order; the tests see the f32 sums).
// Indexing cannot panic, as in `bilinear_f32`.
pub(crate) fn deformable_s8_each(
    a: DeformArgs<'_>,
    scratch: &mut [f32],
    out: &mut [i8],
    mut finish: impl FnMut(&[f32], &mut [i8]),
) -> Result<(), KernelError> {
    let (hw, ch, per_q) = a.check(out.len())?;
    let (fmap, fq, map) = (a.fmap, a.fq, a.map);
    let acc = scratch
        .get_mut(..deformable_s8_scratch_len(map.c))
        .ok_or(KernelError::ScratchLen)?;
    let zp = i32::from(fq.zero_point);
    for (((&r, offs), wts), row) in a
        .refs
        .iter()
        .zip(a.offsets.chunks_exact(per_q))
        .zip(a.weights.chunks_exact(per_q))
        .zip(out.chunks_exact_mut(map.c))
    {
        // `Taps::sum` without its branch per tap: an invalid tap adds
        // `0.0 · (finite map value at index 0)` = +0.0, which leaves the
        // partial sum as it was (it starts at +0.0, and a sum is −0.0 only
        // if both terms are), so the bits are those of the filtered sum.
        let sample = |c: usize, t: &Taps| {
            let q = |i: usize| fmap.get(c * hw + i).map_or(0, |&v| i32::from(v) - zp);
            let v = t.0.iter().fold(0.0f32, |acc, t| {
                let w = if t.valid { t.wt } else { 0.0 };
                acc + w * q(t.idx) as f32
            });
            fq.scale * v
        };
        deform_query(&a.ds, &map, ch, r, offs, wts, sample, acc);
        finish(acc, row);
    }
    Ok(())
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::kernels::testutil::{dequant, widen, Rng};

    /// The special points [`random_points`] appends after its draws.
    const EXTRA_POINTS: usize = 8;

    /// Independent reference: the tent-kernel form of bilinear interpolation,
    /// `Σ_{y,x} max(0, 1−|r−y|)·max(0, 1−|c−x|)·f[y][x]` over every cell, in f64.
    fn ref_sample(f: &[f64], map: MapShape, ch: usize, p: [f32; 2]) -> f64 {
        let (r, c) = (f64::from(p[0]), f64::from(p[1]));
        if !(r.is_finite() && c.is_finite()) {
            return 0.0;
        }
        let mut acc = 0.0;
        for y in 0..map.h {
            for x in 0..map.w {
                let wy = (1.0 - (r - y as f64).abs()).max(0.0);
                let wx = (1.0 - (c - x as f64).abs()).max(0.0);
                acc += wy * wx * f[(ch * map.h + y) * map.w + x];
            }
        }
        acc
    }

    /// `n` random points, then the special ones, into `p[..n + EXTRA_POINTS]`.
    fn random_points<'a>(
        rng: &mut Rng,
        n: usize,
        map: MapShape,
        p: &'a mut [[f32; 2]],
    ) -> &'a [[f32; 2]] {
        let p = &mut p[..n + EXTRA_POINTS];
        for v in &mut p[..n] {
            *v = [
                rng.f32(-2.5, map.h as f32 + 1.5),
                rng.f32(-2.5, map.w as f32 + 1.5),
            ];
        }
        // Exact cell centres, borders, far outside, non-finite.
        p[n..].copy_from_slice(&[
            [0.0, 0.0],
            [(map.h - 1) as f32, (map.w - 1) as f32],
            [-0.5, 0.25],
            [map.h as f32 - 0.5, 1.0],
            [-1.0, 0.0],
            [1e30, -1e30],
            [f32::NAN, 0.0],
            [0.0, f32::INFINITY],
        ]);
        p
    }

    #[test]
    fn f32_and_s8_match_tent_reference() {
        let mut rng = Rng::new(11);
        for _ in 0..30 {
            let map = MapShape {
                c: rng.range_usize(1, 4),
                h: rng.range_usize(1, 9),
                w: rng.range_usize(1, 9),
            };
            const MAX_F: usize = 4 * 9 * 9;
            const NP: usize = 40 + EXTRA_POINTS;
            let mut f = [0.0f32; MAX_F];
            let f = rng.fill_f32(&mut f[..map.c * map.h * map.w], -1.0, 1.0);
            let mut pts = [[0.0f32; 2]; NP];
            let pts = random_points(&mut rng, 40, map, &mut pts);
            let mut out = [0.0; NP * 4];
            let out = &mut out[..pts.len() * map.c];
            bilinear_f32(f, map, pts, out).unwrap();
            let mut f64m = [0.0; MAX_F];
            let f64m = widen(f, &mut f64m);
            for (pi, &p) in pts.iter().enumerate() {
                for ch in 0..map.c {
                    let e = ref_sample(f64m, map, ch, p);
                    let a = f64::from(out[pi * map.c + ch]);
                    assert!((a - e).abs() < 1e-5, "{map:?} {p:?}: {a} vs {e}");
                }
            }
            let mut q = [0i8; MAX_F];
            let q = rng.fill_i8(&mut q[..f.len()]);
            let fq = QParams {
                scale: rng.f32(0.01, 0.1),
                zero_point: rng.i8(),
            };
            bilinear_s8(q, fq, map, pts, out).unwrap();
            let mut deq = [0.0; MAX_F];
            let deq = dequant(q, fq, &mut deq);
            for (pi, &p) in pts.iter().enumerate() {
                for ch in 0..map.c {
                    let e = ref_sample(deq, map, ch, p);
                    assert!((f64::from(out[pi * map.c + ch]) - e).abs() < 1e-4);
                }
            }
        }
    }

    #[test]
    fn centre_convention_matches_config_grid() {
        // A map whose value is the cell's x coordinate: sampling at the grid
        // position of a BEV point interpolates its x exactly (inside the map).
        use crate::config::{bev_cell_center, bev_point_to_grid};
        let map = MapShape { c: 1, h: 16, w: 16 };
        let mut f = [0.0f32; 256];
        for (i, v) in f.iter_mut().enumerate() {
            *v = bev_cell_center(i / 16, i % 16, 16, 16).0;
        }
        for &(x, y) in &[(10.0f32, 3.0f32), (-2.3, -7.7), (40.1, 20.2)] {
            let (r, c) = bev_point_to_grid(x, y, 16, 16);
            let mut out = [0.0];
            bilinear_f32(&f, map, &[[r, c]], &mut out).unwrap();
            assert!((out[0] - x).abs() < 1e-4, "{x}: {}", out[0]);
        }
    }

    #[test]
    fn gradients_match_finite_differences() {
        let mut rng = Rng::new(12);
        for _ in 0..20 {
            let map = MapShape {
                c: rng.range_usize(1, 3),
                h: rng.range_usize(2, 7),
                w: rng.range_usize(2, 7),
            };
            const MAX_F: usize = 3 * 7 * 7;
            const NP: usize = 10;
            let n_f = map.c * map.h * map.w;
            let mut fa = [0.0f32; MAX_F];
            rng.fill_f32(&mut fa[..n_f], -1.0, 1.0);
            let f = &fa[..n_f];
            // Fractional parts in [0.2, 0.8] so ±eps stays within one cell
            // (bilinear sampling is piecewise linear); some points straddle
            // the border.
            let mut pts = [[0.0f32; 2]; NP];
            for p in &mut pts {
                let r = rng.range_usize(0, map.h + 1) as f32 - 1.0 + rng.f32(0.2, 0.8);
                let c = rng.range_usize(0, map.w + 1) as f32 - 1.0 + rng.f32(0.2, 0.8);
                *p = [r, c];
            }
            let mut g = [0.0f32; NP * 3];
            let g = rng.fill_f32(&mut g[..pts.len() * map.c], -1.0, 1.0);
            // Loss L = Σ g · sample.
            let loss = |f: &[f32], pts: &[[f32; 2]]| -> f64 {
                let mut out = [0.0; NP * 3];
                let out = &mut out[..pts.len() * map.c];
                bilinear_f32(f, map, pts, out).unwrap();
                out.iter()
                    .zip(g)
                    .map(|(&a, &b)| f64::from(a) * f64::from(b))
                    .sum()
            };
            let mut gp = [[0.0f32; 2]; NP];
            bilinear_grad_locations(f, map, &pts, g, &mut gp).unwrap();
            let eps = 0.05f32;
            for i in 0..pts.len() {
                for axis in 0..2 {
                    let (mut a, mut b) = (pts, pts);
                    a[i][axis] += eps;
                    b[i][axis] -= eps;
                    let fd = (loss(f, &a) - loss(f, &b)) / (2.0 * f64::from(eps));
                    assert!(
                        (fd - f64::from(gp[i][axis])).abs() < 1e-3,
                        "{fd} vs {}",
                        gp[i][axis]
                    );
                }
            }
            let mut gf = [0.0f32; MAX_F];
            let gf = &mut gf[..n_f];
            bilinear_grad_features(map, &pts, g, gf).unwrap();
            for j in 0..f.len() {
                let (mut a, mut b) = (fa, fa);
                a[j] += 0.25;
                b[j] -= 0.25;
                let fd = (loss(&a[..n_f], &pts) - loss(&b[..n_f], &pts)) / 0.5;
                assert!((fd - f64::from(gf[j])).abs() < 1e-4, "{fd} vs {}", gf[j]);
            }
        }
    }

    #[test]
    fn deformable_matches_weighted_reference() {
        let mut rng = Rng::new(13);
        for _ in 0..30 {
            let heads = rng.range_usize(1, 3);
            let map = MapShape {
                c: heads * rng.range_usize(1, 3),
                h: rng.range_usize(1, 8),
                w: rng.range_usize(1, 8),
            };
            let ds = DeformShape {
                nq: rng.range_usize(0, 4),
                heads,
                points: rng.range_usize(1, 5),
            };
            // Bounds of the draws above: heads ≤ 3, c ≤ 9, h, w ≤ 8, nq ≤ 4,
            // points ≤ 5.
            const MAX_F: usize = 9 * 8 * 8;
            const MAX_NQ: usize = 4;
            const MAX_N: usize = MAX_NQ * 3 * 5;
            const MAX_OUT: usize = MAX_NQ * 9;
            let n = ds.nq * heads * ds.points;
            let mut f = [0.0f32; MAX_F];
            let f = rng.fill_f32(&mut f[..map.c * map.h * map.w], -1.0, 1.0);
            let mut refs = [[0.0f32; 2]; MAX_NQ + EXTRA_POINTS];
            let refs = &random_points(&mut rng, ds.nq, map, &mut refs)[..ds.nq];
            let mut offs = [[0.0f32; 2]; MAX_N];
            let offs = &mut offs[..n];
            for o in offs.iter_mut() {
                *o = [rng.f32(-2.0, 2.0), rng.f32(-2.0, 2.0)];
            }
            let offs = &*offs;
            let mut wts = [0.0f32; MAX_N];
            let wts = &mut wts[..n];
            rng.fill_f32(wts, -3.0, 3.0);
            crate::kernels::softmax_rows_f32(
                crate::kernels::RowsShape {
                    rows: ds.nq * heads,
                    cols: ds.points,
                },
                wts,
            )
            .unwrap();
            let wts = &*wts;
            let mut out = [0.0; MAX_OUT];
            let out = &mut out[..ds.nq * map.c];
            deformable_f32(f, map, ds, refs, offs, wts, out).unwrap();
            let mut f64m = [0.0; MAX_F];
            let f64m = widen(f, &mut f64m);
            let ch = map.c / heads;
            let expect = |fm: &[f64], qi: usize, c: usize| -> f64 {
                let h = c / ch;
                (0..ds.points)
                    .map(|p| {
                        let k = (qi * heads + h) * ds.points + p;
                        let loc = [refs[qi][0] + offs[k][0], refs[qi][1] + offs[k][1]];
                        f64::from(wts[k]) * ref_sample(fm, map, c, loc)
                    })
                    .sum()
            };
            for qi in 0..ds.nq {
                for c in 0..map.c {
                    let e = expect(f64m, qi, c);
                    assert!((f64::from(out[qi * map.c + c]) - e).abs() < 1e-5);
                }
            }
            let mut q = [0i8; MAX_F];
            let q = rng.fill_i8(&mut q[..f.len()]);
            let fq = QParams {
                scale: rng.f32(0.01, 0.1),
                zero_point: rng.i8(),
            };
            let oq = QParams {
                scale: rng.f32(0.005, 0.02),
                zero_point: rng.i8(),
            };
            let mut scratch = [0.0; 9];
            let scratch = &mut scratch[..deformable_s8_scratch_len(map.c)];
            let mut out8 = [0i8; MAX_OUT];
            let out8 = &mut out8[..ds.nq * map.c];
            deformable_s8(q, fq, map, ds, refs, offs, wts, scratch, oq, out8).unwrap();
            let mut deq = [0.0; MAX_F];
            let deq = dequant(q, fq, &mut deq);
            for qi in 0..ds.nq {
                for c in 0..map.c {
                    let e = expect(deq, qi, c) / f64::from(oq.scale) + f64::from(oq.zero_point);
                    let e = libm::round(e).clamp(-128.0, 127.0);
                    assert!((f64::from(out8[qi * map.c + c]) - e).abs() <= 1.0);
                }
            }
        }
    }

    /// `deformable_s8` sums every tap (an invalid one with weight 0): the
    /// same bits as the filtered f32 sums of `deformable_f32` over the map's
    /// `q − zp` (scale 1, so the two paths do the same f32 operations), for
    /// points inside, on and beyond every border, and non-finite ones.
    #[test]
    fn s8_taps_equal_the_filtered_f32_sums() {
        let mut rng = Rng::new(77);
        let map = MapShape { c: 4, h: 3, w: 5 };
        let ds = DeformShape {
            nq: 6,
            heads: 2,
            points: 3,
        };
        let mut q = [0i8; 60];
        rng.fill_i8(&mut q);
        q[0] = -128; // the index invalid taps read
        let zp = 17i8;
        let mut fz = [0.0f32; 60];
        for (f, &v) in fz.iter_mut().zip(&q) {
            *f = (i32::from(v) - i32::from(zp)) as f32;
        }
        let refs = [
            [1.0, 2.0],
            [-0.5, 4.7],
            [2.9, -0.99],
            [f32::NAN, 1.0],
            [0.0, 0.0],
            [2.0, 4.0],
        ];
        let mut offs = [[0.0f32; 2]; 36];
        for o in offs.iter_mut() {
            *o = [rng.f32(-3.0, 3.0), rng.f32(-3.0, 3.0)];
        }
        offs[5] = [f32::INFINITY, 0.0];
        offs[7] = [-40.0, 2.0];
        let mut wts = [0.0f32; 36];
        rng.fill_f32(&mut wts, -1.0, 1.0);
        let mut want = [0.0f32; 24];
        deformable_f32(&fz, map, ds, &refs, &offs, &wts, &mut want).unwrap();
        let fq = QParams {
            scale: 1.0,
            zero_point: zp,
        };
        let oq = QParams {
            scale: 0.37,
            zero_point: -3,
        };
        let mut got = [0i8; 24];
        let mut acc = [0.0f32; 4];
        deformable_s8(&q, fq, map, ds, &refs, &offs, &wts, &mut acc, oq, &mut got).unwrap();
        for (i, (&g, &w)) in got.iter().zip(&want).enumerate() {
            let w = crate::kernels::quantize_f32(w, oq.scale, oq.zero_point);
            assert_eq!(g, w, "output {i}");
        }
    }

    #[test]
    fn errors() {
        let map = MapShape { c: 2, h: 3, w: 4 };
        let f = [0.0f32; 24];
        let pts = [[0.0f32; 2]; 3];
        let mut out = [0.0f32; 6];
        assert_eq!(bilinear_f32(&f, map, &pts, &mut out), Ok(()));
        assert_eq!(
            bilinear_f32(&f[1..], map, &pts, &mut out),
            Err(KernelError::InputLen)
        );
        assert_eq!(
            bilinear_f32(&f, map, &pts[1..], &mut out),
            Err(KernelError::OutputLen)
        );
        assert_eq!(
            bilinear_f32(&f, MapShape { c: 0, ..map }, &pts, &mut out),
            Err(KernelError::BadShape)
        );
        let mut gp = [[0.0f32; 2]; 2];
        assert_eq!(
            bilinear_grad_locations(&f, map, &pts, &out, &mut gp),
            Err(KernelError::OutputLen)
        );
        assert_eq!(
            bilinear_grad_locations(&f, map, &pts, &out[1..], &mut gp),
            Err(KernelError::ParamLen)
        );
        let mut gf = [0.0f32; 23];
        assert_eq!(
            bilinear_grad_features(map, &pts, &out, &mut gf),
            Err(KernelError::OutputLen)
        );
        let ds = DeformShape {
            nq: 1,
            heads: 2,
            points: 2,
        };
        let (r, o, w) = ([[0.0f32; 2]; 1], [[0.0f32; 2]; 4], [0.25f32; 4]);
        let mut out2 = [0.0f32; 2];
        assert_eq!(deformable_f32(&f, map, ds, &r, &o, &w, &mut out2), Ok(()));
        assert_eq!(
            deformable_f32(&f, map, ds, &r, &o[1..], &w, &mut out2),
            Err(KernelError::ParamLen)
        );
        assert_eq!(
            deformable_f32(&f, map, ds, &r, &o, &w[1..], &mut out2),
            Err(KernelError::ParamLen)
        );
        assert_eq!(
            deformable_f32(
                &f,
                map,
                DeformShape { heads: 3, ..ds },
                &r,
                &o,
                &w,
                &mut out2
            ),
            Err(KernelError::BadShape)
        );
        let q = [0i8; 24];
        let p = QParams {
            scale: 0.1,
            zero_point: 0,
        };
        let mut o8 = [0i8; 2];
        assert_eq!(
            deformable_s8(&q, p, map, ds, &r, &o, &w, &mut [0.0; 1], p, &mut o8),
            Err(KernelError::ScratchLen)
        );
        assert_eq!(
            deformable_s8(&q, p, map, ds, &r, &o, &w, &mut [0.0; 2], p, &mut o8),
            Ok(())
        );
    }
}
