//! Fine-grained semantic interaction (trainer `Fgsim`), in the paper's
//! order: global cross-attention over the regions the semantic mask
//! selected gives Q_c; local deformable attention with Q_c as its query
//! over the masked region features F_R = M ⊙ F_bev around each waypoint
//! gives Q_d; the gate g = σ(W [Q_c; Q_d]), Q = LN(q + Q_c·g + Q_d·(1 − g)).

use crate::arena::{carve, carve_points};
use crate::backend::points::{attn_points, AttnPoints};
use crate::backend::{Activation, Backend, Point};
use crate::blocks::{load_linear, load_norm, Cx, Mha};
use crate::config::{
    bev_point_to_grid, DEFORM_POINTS, D_MODEL, FBEV_H, FBEV_TOKENS, FBEV_W, NUM_ANCHORS, TRAJ_POSES,
};
use crate::error::Error;
use crate::format::join;
use crate::format::{Blob, FormatError};
use crate::kernels::{
    sigmoid_f32_fast, softmax_rows_f32_fast, DeformShape, KernelError, RowsShape,
};
use crate::perception::FBEV;

/// Deformable sampling points per candidate.
const NP: usize = TRAJ_POSES * DEFORM_POINTS;
/// Queries (candidates) × model width.
const QD: usize = NUM_ANCHORS * D_MODEL;
/// Candidates per unit of the deformable sampling (the time-sliced plan).
pub(crate) const SAMPLE_BAND: usize = 10;
/// Sampling bands.
const SAMPLE_BANDS: usize = NUM_ANCHORS.div_ceil(SAMPLE_BAND);
/// Parts of one module's forward ([`Fgsim::part`]).
pub(crate) const PARTS: usize = 1 + SAMPLE_BANDS + 1;

/// Points of one FGSIM module.
pub(crate) struct FgsimPoints {
    pub global: AttnPoints,
    pub offsets: Point,
    pub weights: Point,
    pub sample: Point,
    pub deform: Point,
    pub concat: Point,
    pub gate: Point,
    pub fused: Point,
    pub region_keys: Point,
    pub masked: Point,
}

/// Drivable-area FGSIM points.
pub(crate) const DRIVABLE: FgsimPoints = FgsimPoints {
    // `norm` of the block is the module output.
    global: attn_points!(FdGQ, FdGK, FdGV, FdGAttn, FdGOut, FdNorm),
    offsets: Point::FdOffsets,
    weights: Point::FdWeights,
    sample: Point::FdSample,
    deform: Point::FdDeform,
    concat: Point::FdConcat,
    gate: Point::FdGate,
    fused: Point::FdFused,
    region_keys: Point::FdRegionKeys,
    masked: Point::FdMasked,
};

/// Traffic-participant FGSIM points.
pub(crate) const AGENTS: FgsimPoints = FgsimPoints {
    global: attn_points!(FaGQ, FaGK, FaGV, FaGAttn, FaGOut, FaNorm),
    offsets: Point::FaOffsets,
    weights: Point::FaWeights,
    sample: Point::FaSample,
    deform: Point::FaDeform,
    concat: Point::FaConcat,
    gate: Point::FaGate,
    fused: Point::FaFused,
    region_keys: Point::FaRegionKeys,
    masked: Point::FaMasked,
};

/// Activation-arena elements of one forward: Q_c, samples, Q_d, the
/// concatenation, the fused value, and the larger of the global
/// attention's temporaries and F_R.
pub(crate) const ACT_NEED: usize = 6 * QD + crate::arena::max(2 * QD, D_MODEL * FBEV_TOKENS);
/// Float-arena elements: offsets, weights, sampling locations, gate.
pub(crate) const F_NEED: usize = NUM_ANCHORS * (2 * NP + NP + 2 * NP + D_MODEL);

/// One FGSIM module's parameters.
pub(crate) struct Fgsim<'w, B: Backend<'w>> {
    pub global_attn: Mha<'w, B>,
    offsets: B::Linear,
    weights: B::Linear,
    deform_out: B::Linear,
    gate: B::Linear,
    norm: B::Norm,
}

impl<'w, B: Backend<'w>> Fgsim<'w, B> {
    pub fn load(blob: &Blob<'w>, prefix: &str) -> Result<Self, FormatError> {
        Ok(Self {
            global_attn: Mha::load(blob, join(&[prefix, ".global_attn"]).as_str())?,
            offsets: load_linear::<B>(blob, prefix, ".deform.offsets", D_MODEL, 2 * NP)?,
            weights: load_linear::<B>(blob, prefix, ".deform.weights", D_MODEL, NP)?,
            deform_out: load_linear::<B>(blob, prefix, ".deform.out", D_MODEL, D_MODEL)?,
            gate: load_linear::<B>(blob, prefix, ".gate", 2 * D_MODEL, D_MODEL)?,
            norm: load_norm::<B>(blob, prefix, ".norm")?,
        })
    }

    /// Part `part` (`0 .. PARTS`) of `q ← FGSIM(q)` for queries `q`
    /// (`[20][D]` at `xp`) with waypoints `pts` (`[20·8]`, metres); `k`,
    /// `v` are the regions' projected keys and values, `mask` the module's
    /// pooled mask M per F_bev cell. Part 0: the global attention, F_R, the
    /// sampling offsets and weights; then the deformable sampling by bands
    /// of [`SAMPLE_BAND`] candidates; last the output projection, the gate
    /// and the norm. The parts carve their buffers at the same offsets of
    /// `act` and `f` (what one leaves there, the next reads).
    #[allow(clippy::too_many_arguments)]
    #[inline(never)]
    pub fn part(
        &self,
        cx: &mut Cx<'_, 'w, B>,
        p: &FgsimPoints,
        part: usize,
        q: &mut [B::Act],
        xp: Point,
        pts: &[[f32; 2]],
        k: &[B::Act],
        v: &[B::Act],
        f_bev: &[B::Act],
        mask: &[f32],
        act: &mut [B::Act],
        f: &mut [f32],
    ) -> Result<(), Error> {
        let (qc, rest) = carve(act, QD)?;
        let (samp, rest) = carve(rest, QD)?;
        let (qd, rest) = carve(rest, QD)?;
        let (cat, rest) = carve(rest, 2 * QD)?;
        let (fused, tmp) = carve(rest, QD)?;
        let qcp = p.global.out;
        let (off, rest) = carve(f, NUM_ANCHORS * 2 * NP)?;
        let (aw, rest) = carve(rest, NUM_ANCHORS * NP)?;
        let (locs, rest) = carve_points(rest, NUM_ANCHORS * NP)?;
        let (g, _) = carve(rest, QD)?;
        if part == 0 {
            // Global: cross-attention over the selected regions.
            self.global_attn
                .attend(cx, &p.global, q, xp, k, v, qc, tmp)?;

            // Local: deformable attention of Q_c over F_R = M ⊙ F_bev around
            // each waypoint (offsets in metres). F_R takes the attention's
            // temporaries, dead now.
            let (f_r, _) = carve(tmp, D_MODEL * FBEV_TOKENS)?;
            let fp = cx.p(crate::perception::FBEV_POINT);
            cx.b.mask_cells(f_bev, fp, mask, f_r, cx.p(p.masked))?;
            cx.linear_to_f32(&self.offsets, qc, qcp, off, p.offsets)?;
            for ((loc, o), &wp) in locs
                .iter_mut()
                .zip(off.as_chunks::<2>().0)
                .zip(pts.iter().flat_map(|w| [w; DEFORM_POINTS]))
            {
                let (r, c) = bev_point_to_grid(wp[0] + o[0], wp[1] + o[1], FBEV_H, FBEV_W);
                *loc = [r, c];
            }
            cx.linear_to_f32(&self.weights, qc, qcp, aw, p.weights)?;
            softmax_rows_f32_fast(
                RowsShape {
                    rows: NUM_ANCHORS,
                    cols: NP,
                },
                aw,
            )?;
            cx.observe(p.weights, aw);
            return Ok(());
        }
        if let Some(band) = part.checked_sub(1).filter(|&b| b < SAMPLE_BANDS) {
            // Candidates `c0 .. c1`: each one's samples are its own.
            let (f_r, _) = carve(tmp, D_MODEL * FBEV_TOKENS)?;
            let c0 = band * SAMPLE_BAND;
            let c1 = (c0 + SAMPLE_BAND).min(NUM_ANCHORS);
            let refs = [[0.0f32; 2]; NUM_ANCHORS];
            let ds = DeformShape {
                nq: c1 - c0,
                heads: 1,
                points: NP,
            };
            let (Some(refs), Some(locs), Some(aw), Some(samp)) = (
                refs.get(c0..c1),
                locs.get(c0 * NP..c1 * NP),
                aw.get(c0 * NP..c1 * NP),
                samp.get_mut(c0 * D_MODEL..c1 * D_MODEL),
            ) else {
                return Err(KernelError::InputLen.into());
            };
            let (mp, sp) = (cx.p(p.masked), cx.p(p.sample));
            return cx.b.sample(f_r, mp, FBEV, ds, refs, locs, aw, samp, sp);
        }
        if part != PARTS - 1 {
            return Err(KernelError::BadShape.into());
        }
        cx.linear(
            &self.deform_out,
            samp,
            p.sample,
            qd,
            p.deform,
            Activation::None,
        )?;

        // Gate g = σ(W [Q_c; Q_d]).
        // Fixed-size chunks: no runtime chunk length, so no divide-by-zero
        // panic path is linked in (docs/EMBEDDED.md#panic-sites).
        for ((c, a), b) in cat
            .as_chunks_mut::<{ 2 * D_MODEL }>()
            .0
            .iter_mut()
            .zip(qc.as_chunks::<D_MODEL>().0)
            .zip(qd.as_chunks::<D_MODEL>().0)
        {
            let Some((ca, cb)) = c.split_at_mut_checked(D_MODEL) else {
                continue; // unreachable: the chunk holds 2 · D_MODEL
            };
            cx.copy(a, p.global.out, ca, p.concat)?;
            cx.copy(b, p.deform, cb, p.concat)?;
        }
        cx.linear_to_f32(&self.gate, cat, p.concat, g, p.gate)?;
        sigmoid_f32_fast(g);
        cx.observe(p.gate, g);
        let (ap, bp, fp) = (cx.p(p.global.out), cx.p(p.deform), cx.p(p.fused));
        cx.b.gate_mix(qc, ap, qd, bp, g, fused, fp)?;
        cx.add_norm(&self.norm, q, xp, fused, p.fused, p.global.norm)
    }
}
