//! Training losses (DiffusionDrive / DiffRefiner recipe).
//!
//! * Planning, per stage (proposals, refined): winner-takes-all — the
//!   positive candidate is, for the proposal stage, the *anchor* closest to
//!   the ground truth and, for the refinement stage, the (detached) *proposal*
//!   closest to it (the refiner refines proposals, so the candidate whose
//!   input is nearest owns the GT); distance = mean Euclidean (x, y) over the 8
//!   poses, ties → lower index. Stage loss = `reg`·L1(winner, GT over x, y,
//!   heading; mean) + `cls`·focal(scores, one-hot winner; α 0.25, γ 2, summed
//!   over candidates, mean over batch). Total planning = `proposal`·stage +
//!   `refine`·stage, the refinement stage averaged over the refiner passes
//!   of the forward (one, or the unrolled DDIM chain of training stage 3).
//! * Perception: `seg`·CE over the 7-class 64×64 map (mean over cells);
//!   agents matched to queries greedily (no Hungarian): repeatedly take the
//!   globally cheapest unmatched (query, GT) pair by L1 distance of the
//!   predicted and GT centres (ties → lower query, then lower GT index);
//!   `agent_cls`·BCE of the per-class sigmoids (matched query: its class = 1,
//!   every other target 0; mean over queries × classes) and `agent_box`·L1
//!   over (x, y, heading, length, width) of the matched queries (mean).

use super::Outputs;
use crate::labels::AgentBox;
use candle_core::{Result, Tensor, D};
use diffrefiner::config::{
    AGENT_BOX_LEN, NUM_AGENT_CLASSES, NUM_SEM_CLASSES, SEG_H, SEG_W, TRAJ_POSES,
};

/// Loss weights (defaults: the paper's).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LossWeights {
    pub reg: f64,
    /// Weight, inside the proposal regression term, of the L1 of the
    /// winner's second differences (its acceleration profile, the ego origin
    /// prepended) against the expert's: the position L1 alone lets a plan
    /// reach the expert's points with a different speed profile, which the
    /// tracker turns into jerk that the next frame's plan does not repeat
    /// (EC). Not on the refiner's passes: in stage 2 they start from noised
    /// proposals whose second differences its smooth correction cannot
    /// cancel (the term was 10× the position L1 there).
    pub kinematic: f64,
    pub cls: f64,
    pub proposal: f64,
    pub refine: f64,
    pub seg: f64,
    pub agent_cls: f64,
    pub agent_box: f64,
}

impl Default for LossWeights {
    fn default() -> Self {
        Self {
            reg: 8.0,
            kinematic: KINEMATIC_WEIGHT,
            cls: 10.0,
            proposal: 12.0,
            refine: 12.0,
            seg: 14.0,
            agent_cls: 10.0,
            agent_box: 1.0,
        }
    }
}

/// [`LossWeights::kinematic`]'s default.
pub const KINEMATIC_WEIGHT: f64 = 2.0;

/// Ground truth of a batch.
pub struct Targets<'a> {
    /// [B, 8, 3] expert trajectory (x, y, heading).
    pub traj: &'a Tensor,
    /// Per sample, the SEG_H × SEG_W semantic map (`labels::semantic_map`).
    pub seg: &'a [Vec<u8>],
    /// Per sample, the agent boxes (`labels::agent_boxes`).
    pub boxes: &'a [Vec<AgentBox>],
}

/// The weighted total and each unweighted term (scalars).
pub struct Losses {
    pub total: Tensor,
    pub proposal_reg: Tensor,
    pub proposal_cls: Tensor,
    pub refine_reg: Tensor,
    pub refine_cls: Tensor,
    pub seg: Tensor,
    pub agent_cls: Tensor,
    pub agent_box: Tensor,
}

/// Index of the candidate (`cands` [B, K, 8, ≥2]) closest to `gt` [B, 8, ≥2] per batch element.
pub fn winners(cands: &Tensor, gt: &Tensor) -> Result<Vec<usize>> {
    let c = cands
        .narrow(D::Minus1, 0, 2)?
        .detach()
        .to_dtype(candle_core::DType::F32)?;
    let g = gt.narrow(D::Minus1, 0, 2)?.detach().unsqueeze(1)?;
    let d = c
        .broadcast_sub(&g)?
        .sqr()?
        .sum(D::Minus1)?
        .sqrt()?
        .mean(D::Minus1)?; // [B, K]
    Ok(d.to_vec2::<f32>()?
        .iter()
        .map(|r| {
            r.iter()
                .enumerate()
                .fold(0, |best, (i, v)| if *v < r[best] { i } else { best })
        })
        .collect())
}

fn one_hot(idx: &[usize], n: usize, dev: &candle_core::Device) -> Result<Tensor> {
    let mut v = vec![0f32; idx.len() * n];
    for (b, &i) in idx.iter().enumerate() {
        v[b * n + i] = 1.0;
    }
    Tensor::from_vec(v, (idx.len(), n), dev)
}

/// Numerically stable BCE with logits, elementwise: max(x, 0) − x·t + ln(1 + e^{−|x|}).
fn bce_logits(x: &Tensor, t: &Tensor) -> Result<Tensor> {
    (x.relu()? - (x * t)?)? + (x.abs()?.neg()?.exp()? + 1.0)?.log()?
}

/// Sigmoid focal loss (α 0.25, γ 2), elementwise.
fn focal(x: &Tensor, t: &Tensor) -> Result<Tensor> {
    let p = candle_nn::ops::sigmoid(x)?;
    let p_t = ((&p * t)? + (p.affine(-1.0, 1.0)? * t.affine(-1.0, 1.0)?)?)?;
    let alpha = t.affine(0.25 - 0.75, 0.75)?; // α·t + (1 − α)(1 − t)
    bce_logits(x, t)? * p_t.affine(-1.0, 1.0)?.sqr()? * alpha
}

/// Second differences of the xy of `traj` [B, 8, ≥2] with the ego origin
/// prepended: [B, 7, 2] (pose i+1 − 2·pose i + pose i−1, pose 0 the origin;
/// the first difference at the origin is the first pose, already in the L1).
pub fn second_differences(traj: &Tensor) -> Result<Tensor> {
    let (b, n, _) = traj.dims3()?;
    let xy = traj.narrow(D::Minus1, 0, 2)?;
    let xy = Tensor::cat(
        &[&Tensor::zeros((b, 1, 2), xy.dtype(), xy.device())?, &xy],
        1,
    )?;
    let a = xy.narrow(1, 2, n - 1)?;
    let m = xy.narrow(1, 1, n - 1)?;
    let c = xy.narrow(1, 0, n - 1)?;
    (a - (m * 2.0)?)? + c
}

/// One planning stage: (L1 of the winner + `kinematic` × L1 of its second
/// differences, focal of the scores).
fn stage(
    traj: &Tensor,
    scores: &Tensor,
    win: &[usize],
    gt: &Tensor,
    kinematic: f64,
) -> Result<(Tensor, Tensor)> {
    let (b, k) = scores.dims2()?;
    let oh = one_hot(win, k, scores.device())?;
    let sel = traj.broadcast_mul(&oh.reshape((b, k, 1, 1))?)?.sum(1)?; // [B, 8, 3]
    let kin = (second_differences(&sel)? - second_differences(gt)?)?
        .abs()?
        .mean_all()?;
    let reg = ((sel - gt)?.abs()?.mean_all()? + (kin * kinematic)?)?;
    let cls = (focal(scores, &oh)?.sum_all()? / b as f64)?;
    Ok((reg, cls))
}

/// Greedy query ↔ GT matching (see the module doc). Returns, per sample, the
/// GT index matched to each query.
pub fn match_agents(
    pred_boxes: &Tensor,
    boxes: &[Vec<AgentBox>],
) -> Result<Vec<Vec<Option<usize>>>> {
    let p = pred_boxes.detach().to_vec3::<f32>()?;
    Ok(p.iter()
        .zip(boxes)
        .map(|(q, gts)| {
            let mut pairs: Vec<(f32, usize, usize)> = Vec::with_capacity(q.len() * gts.len());
            for (qi, pq) in q.iter().enumerate() {
                for (gi, g) in gts.iter().enumerate() {
                    pairs.push(((pq[0] - g.x).abs() + (pq[1] - g.y).abs(), qi, gi));
                }
            }
            pairs.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)).then(a.2.cmp(&b.2)));
            let mut by_query = vec![None; q.len()];
            let mut gt_used = vec![false; gts.len()];
            for (_, qi, gi) in pairs {
                if by_query[qi].is_none() && !gt_used[gi] {
                    by_query[qi] = Some(gi);
                    gt_used[gi] = true;
                }
            }
            by_query
        })
        .collect())
}

/// All losses of one batch. `anchors` [20, 8, 2].
pub fn losses(out: &Outputs, anchors: &Tensor, t: &Targets, w: &LossWeights) -> Result<Losses> {
    let dev = out.seg_logits.device();
    let (b, nq, _) = out.agent_boxes.dims3()?;
    if t.seg.len() != b || t.boxes.len() != b || t.traj.dims() != [b, TRAJ_POSES, 3] {
        candle_core::bail!("targets do not match batch {b}");
    }
    // Planning.
    let anchors_b = anchors
        .unsqueeze(0)?
        .broadcast_as((b, anchors.dim(0)?, TRAJ_POSES, 2))?;
    let (p_reg, p_cls) = stage(
        &out.proposals,
        &out.proposal_scores,
        &winners(&anchors_b, t.traj)?,
        t.traj,
        w.kinematic,
    )?;
    // Refinement: the mean over the refiner passes the forward ran (one in
    // stage 2, the unrolled DDIM chain in stage 3), all with the winner
    // picked from the proposals the chain started from.
    let r_win = winners(&out.proposals, t.traj)?;
    if out.passes.is_empty() {
        candle_core::bail!("no refiner pass to score");
    }
    let (mut r_reg, mut r_cls) = (
        Tensor::zeros((), candle_core::DType::F32, dev)?,
        Tensor::zeros((), candle_core::DType::F32, dev)?,
    );
    for (traj, scores) in &out.passes {
        let (reg, cls) = stage(traj, scores, &r_win, t.traj, 0.0)?;
        r_reg = (r_reg + reg)?;
        r_cls = (r_cls + cls)?;
    }
    let n = out.passes.len() as f64;
    let (r_reg, r_cls) = ((r_reg / n)?, (r_cls / n)?);

    // Segmentation CE.
    // Channels-last so the softmax reduces over the contiguous last dimension.
    let mut seg_oh = vec![0f32; b * NUM_SEM_CLASSES * SEG_H * SEG_W];
    for (bi, m) in t.seg.iter().enumerate() {
        if m.len() != SEG_H * SEG_W {
            candle_core::bail!("semantic map {bi} has {} cells", m.len());
        }
        for (cell, &c) in m.iter().enumerate() {
            let c = c as usize;
            if c >= NUM_SEM_CLASSES {
                candle_core::bail!("semantic class {c} out of range");
            }
            seg_oh[(bi * SEG_H * SEG_W + cell) * NUM_SEM_CLASSES + c] = 1.0;
        }
    }
    let seg_oh = Tensor::from_vec(seg_oh, (b, SEG_H, SEG_W, NUM_SEM_CLASSES), dev)?;
    let logp = candle_nn::ops::log_softmax(
        &out.seg_logits.permute((0, 2, 3, 1))?.contiguous()?,
        D::Minus1,
    )?;
    let seg = ((logp * seg_oh)?.sum_all()?.neg()? / (b * SEG_H * SEG_W) as f64)?;

    // Agents.
    let matches = match_agents(&out.agent_boxes, t.boxes)?;
    let mut cls_t = vec![0f32; b * nq * NUM_AGENT_CLASSES];
    let mut box_t = vec![0f32; b * nq * AGENT_BOX_LEN];
    let mut box_m = vec![0f32; b * nq];
    let mut matched = 0usize;
    for (bi, m) in matches.iter().enumerate() {
        for (qi, g) in m.iter().enumerate() {
            if let Some(gi) = g {
                let gb = &t.boxes[bi][*gi];
                let q = bi * nq + qi;
                cls_t[q * NUM_AGENT_CLASSES + gb.class as usize] = 1.0;
                box_t[q * AGENT_BOX_LEN..(q + 1) * AGENT_BOX_LEN]
                    .copy_from_slice(&[gb.x, gb.y, gb.heading, gb.length, gb.width, gb.speed]);
                box_m[q] = 1.0;
                matched += 1;
            }
        }
    }
    let cls_t = Tensor::from_vec(cls_t, (b, nq, NUM_AGENT_CLASSES), dev)?;
    let agent_cls = bce_logits(&out.agent_logits, &cls_t)?.mean_all()?;
    let box_t = Tensor::from_vec(box_t, (b, nq, AGENT_BOX_LEN), dev)?;
    let box_m = Tensor::from_vec(box_m, (b, nq, 1), dev)?;
    let agent_box = ((out.agent_boxes.clone() - box_t)?
        .abs()?
        .broadcast_mul(&box_m)?
        .sum_all()?
        / (matched.max(1) * AGENT_BOX_LEN) as f64)?;

    let total = ((((&p_reg * w.reg)? + (&p_cls * w.cls)?)? * w.proposal)?
        + (((&r_reg * w.reg)? + (&r_cls * w.cls)?)? * w.refine)?)?;
    let total = ((total + (&seg * w.seg)?)?
        + ((&agent_cls * w.agent_cls)? + (&agent_box * w.agent_box)?)?)?;
    Ok(Losses {
        total,
        proposal_reg: p_reg,
        proposal_cls: p_cls,
        refine_reg: r_reg,
        refine_cls: r_cls,
        seg,
        agent_cls,
        agent_box,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn second_differences_are_the_acceleration_profile() {
        // x = t² (constant acceleration from rest at the origin, t in poses):
        // every second difference is 2; y = 3·t: all 0.
        let v: Vec<f32> = (1..=8)
            .flat_map(|i| [(i * i) as f32, 3.0 * i as f32, 0.0])
            .collect();
        let t = Tensor::from_vec(v, (1, 8, 3), &candle_core::Device::Cpu).unwrap();
        let d = second_differences(&t).unwrap().to_vec3::<f32>().unwrap();
        assert_eq!(d[0].len(), 7);
        for p in &d[0] {
            assert_eq!(p, &vec![2.0, 0.0]);
        }
    }
}
