//! Differentiable bilinear sampling of a BEV feature map at ego-frame points.
//!
//! Grid convention (`config::bev_point_to_grid`): integer (row, col) are cell
//! centres; row 0 is the forward edge, column 0 the left edge. The four
//! neighbours of a location are gathered with `index_select`, weighted by the
//! bilinear weights computed *as tensor ops* from the location (so gradients
//! reach both the features and the locations); neighbours outside the grid
//! contribute zero (zero padding, like `grid_sample(padding_mode="zeros",
//! align_corners=False)` after the coordinate change).

use candle_core::{Result, Tensor, D};
use diffrefiner::config::{BEV_X_MAX, BEV_X_MIN, BEV_Y_MAX, BEV_Y_MIN};

/// Continuous (row, col) of ego-frame points in an `h` × `w` BEV grid:
/// `config::bev_point_to_grid` as (differentiable) tensor ops; `xy` [..., 2].
pub fn points_to_grid(xy: &Tensor, h: usize, w: usize) -> Result<(Tensor, Tensor)> {
    let dx = ((BEV_X_MAX - BEV_X_MIN) / h as f32) as f64;
    let dy = ((BEV_Y_MAX - BEV_Y_MIN) / w as f32) as f64;
    let x = xy.narrow(D::Minus1, 0, 1)?.squeeze(D::Minus1)?;
    let y = xy.narrow(D::Minus1, 1, 1)?.squeeze(D::Minus1)?;
    let row = x.affine(-1.0 / dx, BEV_X_MAX as f64 / dx - 0.5)?;
    let col = y.affine(-1.0 / dy, BEV_Y_MAX as f64 / dy - 0.5)?;
    Ok((row, col))
}

/// A feature map prepared for repeated sampling: [B·H·W, C], row-major cells.
#[derive(Clone)]
pub struct BevSampler {
    flat: Tensor,
    b: usize,
    c: usize,
    h: usize,
    w: usize,
}

impl BevSampler {
    /// Prepares `feat` [B, C, H, W].
    pub fn new(feat: &Tensor) -> Result<Self> {
        let (b, c, h, w) = feat.dims4()?;
        let flat = feat.permute((0, 2, 3, 1))?.reshape((b * h * w, c))?;
        Ok(Self { flat, b, c, h, w })
    }

    /// Grid size (H, W).
    pub fn grid(&self) -> (usize, usize) {
        (self.h, self.w)
    }

    /// Samples at ego-frame points `xy` [B, ..., 2] → [B, ..., C].
    pub fn sample_points(&self, xy: &Tensor) -> Result<Tensor> {
        let (rows, cols) = points_to_grid(xy, self.h, self.w)?;
        self.sample_grid(&rows, &cols)
    }

    /// Samples at continuous grid coordinates `rows`, `cols` [B, ...] → [B, ..., C].
    pub fn sample_grid(&self, rows: &Tensor, cols: &Tensor) -> Result<Tensor> {
        let lead = rows.dims().to_vec();
        if lead.first() != Some(&self.b) {
            candle_core::bail!("sample batch {:?} vs feature batch {}", lead, self.b);
        }
        let n = rows.elem_count() / self.b;
        let rows = rows.reshape((self.b, n))?;
        let cols = cols.reshape((self.b, n))?;
        // Integer parts and neighbour indices are constants of the graph; the
        // fractional parts (and so the weights) stay differentiable.
        let rv = rows.detach().flatten_all()?.to_vec1::<f32>()?;
        let cv = cols.detach().flatten_all()?.to_vec1::<f32>()?;
        let mut r0 = Vec::with_capacity(rv.len());
        let mut c0 = Vec::with_capacity(rv.len());
        // Per neighbour k (order (r0,c0), (r0,c0+1), (r0+1,c0), (r0+1,c0+1)):
        // flat cell indices and in-grid masks.
        let mut idx: [Vec<u32>; 4] = std::array::from_fn(|_| Vec::with_capacity(rv.len()));
        let mut valid: [Vec<f32>; 4] = std::array::from_fn(|_| Vec::with_capacity(rv.len()));
        for (i, (&r, &c)) in rv.iter().zip(cv.iter()).enumerate() {
            let (fr, fc) = if r.is_finite() && c.is_finite() {
                (r.floor(), c.floor())
            } else {
                (-2.0, -2.0)
            };
            r0.push(fr);
            c0.push(fc);
            let base = (i / n) * self.h * self.w;
            for (k, (dr, dc)) in [(0.0, 0.0), (0.0, 1.0), (1.0, 0.0), (1.0, 1.0)]
                .into_iter()
                .enumerate()
            {
                let (rr, cc) = (fr + dr, fc + dc);
                let inside = rr >= 0.0 && cc >= 0.0 && rr < self.h as f32 && cc < self.w as f32;
                idx[k].push(if inside {
                    (base + rr as usize * self.w + cc as usize) as u32
                } else {
                    0
                });
                valid[k].push(if inside { 1f32 } else { 0.0 });
            }
        }
        let dev = rows.device();
        let m = self.b * n;
        let r0 = Tensor::from_vec(r0, m, dev)?;
        let c0 = Tensor::from_vec(c0, m, dev)?;
        let fr = (rows.reshape(m)? - r0)?;
        let fc = (cols.reshape(m)? - c0)?;
        let (gr, gc) = (fr.affine(-1.0, 1.0)?, fc.affine(-1.0, 1.0)?);
        let wts = [(&gr * &gc)?, (&gr * &fc)?, (&fr * &gc)?, (&fr * &fc)?];
        // Four contiguous gathers weighted by [m, 1] columns: every op stays on
        // candle's fast contiguous / last-dim-broadcast paths.
        let mut out: Option<Tensor> = None;
        for k in 0..4 {
            let w = (&wts[k] * Tensor::from_vec(std::mem::take(&mut valid[k]), m, dev)?)?
                .reshape((m, 1))?;
            let ik = Tensor::from_vec(std::mem::take(&mut idx[k]), m, dev)?;
            let term = self.flat.index_select(&ik, 0)?.broadcast_mul(&w)?;
            out = Some(match out {
                None => term,
                Some(acc) => (acc + term)?,
            });
        }
        let out = out.ok_or_else(|| candle_core::Error::Msg("no neighbours".into()))?;
        let mut shape = lead;
        shape.push(self.c);
        out.reshape(shape)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fmath::DetMath;
    use candle_core::{Device, Var};
    use diffrefiner::config::{bev_cell_center, bev_point_to_grid};

    fn feat(b: usize, c: usize, h: usize, w: usize) -> Vec<f32> {
        // Smooth-ish but non-linear values so bilinear errors would show.
        (0..b * c * h * w)
            .map(|i| ((i * 37 % 101) as f32 / 50.0 - 1.0) + (i as f32 * 0.01).dsin())
            .collect()
    }

    #[test]
    fn grid_conversion_matches_config() {
        let pts = [(0.0f32, 0.0f32), (55.0, -31.0), (-7.5, 31.9), (12.3, 4.56)];
        let v: Vec<f32> = pts.iter().flat_map(|p| [p.0, p.1]).collect();
        let xy = Tensor::from_vec(v, (4, 2), &Device::Cpu).unwrap();
        let (r, c) = points_to_grid(&xy, 16, 16).unwrap();
        let (r, c) = (r.to_vec1::<f32>().unwrap(), c.to_vec1::<f32>().unwrap());
        for (i, p) in pts.iter().enumerate() {
            let (er, ec) = bev_point_to_grid(p.0, p.1, 16, 16);
            assert!(
                (r[i] - er).abs() < 1e-5 && (c[i] - ec).abs() < 1e-5,
                "{p:?}"
            );
        }
    }

    #[test]
    fn samples_cell_centres_midpoints_and_zero_outside() {
        let (h, w) = (4, 5);
        let f = feat(1, 2, h, w);
        let t = Tensor::from_vec(f.clone(), (1, 2, h, w), &Device::Cpu).unwrap();
        let s = BevSampler::new(&t).unwrap();
        let at = |ch: usize, r: usize, c: usize| f[ch * h * w + r * w + c];
        // Cell centre of (2, 3) through the metric conversion.
        let (x, y) = bev_cell_center(2, 3, h, w);
        let out = s
            .sample_points(&Tensor::new(&[[[x, y]]], &Device::Cpu).unwrap())
            .unwrap();
        let out = out.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert!((out[0] - at(0, 2, 3)).abs() < 1e-5 && (out[1] - at(1, 2, 3)).abs() < 1e-5);
        // Midpoint of four cells, a quarter point, and locations half / fully outside.
        let rows = Tensor::new(&[[1.5f32, 0.25, -0.5, 3.5, -3.0]], &Device::Cpu).unwrap();
        let cols = Tensor::new(&[[2.5f32, 1.0, 0.0, 4.5, 1.0]], &Device::Cpu).unwrap();
        let out = s
            .sample_grid(&rows, &cols)
            .unwrap()
            .to_vec3::<f32>()
            .unwrap();
        let mid = (at(0, 1, 2) + at(0, 1, 3) + at(0, 2, 2) + at(0, 2, 3)) / 4.0;
        assert!((out[0][0][0] - mid).abs() < 1e-5);
        let q = 0.75 * at(0, 0, 1) + 0.25 * at(0, 1, 1);
        assert!((out[0][1][0] - q).abs() < 1e-5);
        assert!(
            (out[0][2][0] - 0.5 * at(0, 0, 0)).abs() < 1e-5,
            "zero padding above row 0"
        );
        assert!(
            (out[0][3][1] - 0.25 * at(1, 3, 4)).abs() < 1e-5,
            "zero padding past the corner"
        );
        assert_eq!(out[0][4][0], 0.0);
    }

    /// Analytic gradients (candle backprop) against central finite differences,
    /// w.r.t. both the feature map and the sampling locations.
    #[test]
    fn gradients_match_finite_differences() {
        let (b, c, h, w) = (2, 3, 5, 6);
        let dev = Device::Cpu;
        let fvals = feat(b, c, h, w);
        let locs: Vec<f32> = vec![
            0.3, 1.7, 2.2, 4.6, 3.9, 0.1, -0.4, 2.5, 1.25, 3.75, 4.2, 5.3,
        ];
        let (lr, lc): (Vec<f32>, Vec<f32>) = (locs[..6].to_vec(), locs[6..].to_vec());
        let probe = |f: &[f32], r: &[f32], cc: &[f32]| -> (Tensor, Var, Var, Var) {
            let fv = Var::from_tensor(&Tensor::from_vec(f.to_vec(), (b, c, h, w), &dev).unwrap())
                .unwrap();
            let rv =
                Var::from_tensor(&Tensor::from_vec(r.to_vec(), (b, 3), &dev).unwrap()).unwrap();
            let cv =
                Var::from_tensor(&Tensor::from_vec(cc.to_vec(), (b, 3), &dev).unwrap()).unwrap();
            let s = BevSampler::new(fv.as_tensor()).unwrap();
            let out = s.sample_grid(rv.as_tensor(), cv.as_tensor()).unwrap();
            // A non-symmetric scalar objective so every output element matters.
            let wts = Tensor::from_vec(
                (0..b * 3 * c)
                    .map(|i| 0.3 + 0.1 * i as f32)
                    .collect::<Vec<_>>(),
                (b, 3, c),
                &dev,
            )
            .unwrap();
            let loss = (out.sqr().unwrap() * wts).unwrap().sum_all().unwrap();
            (loss, fv, rv, cv)
        };
        let eval = |f: &[f32], r: &[f32], cc: &[f32]| -> f64 {
            probe(f, r, cc).0.to_scalar::<f32>().unwrap() as f64
        };
        let (loss, fv, rv, cv) = probe(&fvals, &lr, &lc);
        let grads = loss.backward().unwrap();
        let gf = grads
            .get(fv.as_tensor())
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let gr = grads
            .get(rv.as_tensor())
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let gc = grads
            .get(cv.as_tensor())
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let eps = 5e-2f32;
        let check = |analytic: f32, plus: f64, minus: f64, what: &str| {
            let fd = (plus - minus) / (2.0 * eps as f64);
            assert!(
                (analytic as f64 - fd).abs() < 2e-2 * (1.0 + fd.abs()),
                "{what}: analytic {analytic} vs fd {fd}"
            );
        };
        let mut nonzero = 0;
        for i in 0..fvals.len() {
            let (mut p, mut m) = (fvals.clone(), fvals.clone());
            p[i] += eps;
            m[i] -= eps;
            check(
                gf[i],
                eval(&p, &lr, &lc),
                eval(&m, &lr, &lc),
                &format!("feature {i}"),
            );
            nonzero += usize::from(gf[i].abs() > 1e-4);
        }
        assert!(nonzero > 20, "features reached by the samples get gradient");
        for i in 0..lr.len() {
            let (mut p, mut m) = (lr.clone(), lr.clone());
            p[i] += eps;
            m[i] -= eps;
            check(
                gr[i],
                eval(&fvals, &p, &lc),
                eval(&fvals, &m, &lc),
                &format!("row {i}"),
            );
            let (mut p, mut m) = (lc.clone(), lc.clone());
            p[i] += eps;
            m[i] -= eps;
            check(
                gc[i],
                eval(&fvals, &lr, &p),
                eval(&fvals, &lr, &m),
                &format!("col {i}"),
            );
        }
        assert!(
            gr.iter()
                .chain(gc.iter())
                .filter(|g| g.abs() > 1e-3)
                .count()
                >= 8,
            "locations get gradient"
        );
    }
}
