//! The refiner's two modulations (trainer `Refiner::forward`): BEV
//! modulation — F_bev sampled bilinearly at the 8 waypoints, softmax-weighted
//! over the points, projected, q = LN(q + m) — and time modulation —
//! Mish(temb) → linear → (scale, shift), q = q·(1 + scale) + shift.

use crate::arena::{carve, carve_points};
use crate::backend::{Backend, Point};
use crate::blocks::{load_linear, load_norm, Cx};
use crate::config::{bev_point_to_grid, D_MODEL, FBEV_H, FBEV_W, NUM_ANCHORS, TRAJ_POSES};
use crate::error::Error;
use crate::format::{Blob, FormatError};
use crate::kernels::{mish_f32, softmax_rows_f32_fast, DeformShape, KernelError, RowsShape};
use crate::perception::{FBEV, FBEV_POINT};

/// Activation-arena elements of the BEV modulation (samples, projection).
pub(crate) const ACT_NEED: usize = NUM_ANCHORS * D_MODEL;
/// Float-arena elements (weights, sampling locations; or the time modulation).
pub(crate) const F_NEED: usize = NUM_ANCHORS * TRAJ_POSES * 3;

/// BEV-modulation parameters (`refiner.bev_mod.*`).
pub(crate) struct BevMod<'w, B: Backend<'w>> {
    weights: B::Linear,
    out: B::Linear,
    norm: B::Norm,
}

impl<'w, B: Backend<'w>> BevMod<'w, B> {
    pub fn load(blob: &Blob<'w>) -> Result<Self, FormatError> {
        let p = "refiner.bev_mod";
        Ok(Self {
            weights: load_linear::<B>(blob, p, ".weights", D_MODEL, TRAJ_POSES)?,
            out: load_linear::<B>(blob, p, ".out", D_MODEL, D_MODEL)?,
            norm: load_norm::<B>(blob, p, ".norm")?,
        })
    }

    /// `q ← LN(q + W_o Σ_i softmax(W q)_i · F_bev(pts_i))`; `q` `[20][D]` at
    /// `xp`, `pts` `[20·8]` metres.
    #[allow(clippy::too_many_arguments)]
    pub fn forward(
        &self,
        cx: &mut Cx<'_, 'w, B>,
        q: &mut [B::Act],
        xp: Point,
        pts: &[[f32; 2]],
        f_bev: &[B::Act],
        act: &mut [B::Act],
        f: &mut [f32],
    ) -> Result<(), Error> {
        let (samp, _) = carve(act, NUM_ANCHORS * D_MODEL)?;
        let (w, rest) = carve(f, NUM_ANCHORS * TRAJ_POSES)?;
        let (locs, _) = carve_points(rest, NUM_ANCHORS * TRAJ_POSES)?;
        cx.linear_to_f32(&self.weights, q, xp, w, Point::BevModWeights)?;
        softmax_rows_f32_fast(
            RowsShape {
                rows: NUM_ANCHORS,
                cols: TRAJ_POSES,
            },
            w,
        )?;
        cx.observe(Point::BevModWeights, w);
        for (loc, p) in locs.iter_mut().zip(pts) {
            let (r, c) = bev_point_to_grid(p[0], p[1], FBEV_H, FBEV_W);
            *loc = [r, c];
        }
        let refs = [[0.0f32; 2]; NUM_ANCHORS];
        let ds = DeformShape {
            nq: NUM_ANCHORS,
            heads: 1,
            points: TRAJ_POSES,
        };
        let (fp, sp) = (cx.p(FBEV_POINT), cx.p(Point::BevModSample));
        cx.b.sample(f_bev, fp, FBEV, ds, &refs, locs, w, samp, sp)?;
        let (sp, op, np) = (Point::BevModSample, Point::BevModOut, Point::BevModNorm);
        cx.linear_add_norm(&self.out, samp, sp, &self.norm, q, xp, op, np)
    }
}

/// Time modulation `q ← q·(1 + scale) + shift` from the time embedding
/// `temb` (`[D]`); `f` ≥ 3·D floats.
pub(crate) fn time_modulation<'w, B: Backend<'w>>(
    cx: &mut Cx<'_, 'w, B>,
    time_mod: &B::Linear,
    temb: &[B::Act],
    q: &mut [B::Act],
    xp: Point,
    f: &mut [f32],
) -> Result<(), Error> {
    let (t, rest) = carve(f, D_MODEL)?;
    let (ss, _) = carve(rest, 2 * D_MODEL)?;
    cx.read_f32(temb, Point::TimeOut, t)?;
    mish_f32(t);
    let (tp, sp) = (cx.p(Point::TimeModIn), cx.p(Point::TimeMod));
    cx.b.linear_f32(time_mod, t, tp, ss, sp, cx.scratch)?;
    let (scale, shift) = ss.split_at(D_MODEL);
    if shift.len() != D_MODEL {
        return Err(KernelError::OutputLen.into());
    }
    let (xh, yp) = (cx.p(xp), cx.p(Point::Modulated));
    cx.b.modulate(q, xh, scale, shift, yp)
}
