//! The diffusion refiner (trainer `model/refiner.rs` and the DDIM loop of
//! `DiffRefiner::forward`): from the unnoised proposals, 1..=5 deterministic
//! DDIM steps, each one pass of the refiner decoder layer — trajectory +
//! time encoding, BEV modulation (`modulation`), FGSIM ×2 (`fgsim`),
//! cross-attention to the agent tokens and the planning token, FFN, time
//! modulation, trajectory and confidence heads (`heads`).

pub(crate) mod ddim;
pub(crate) mod fgsim;
pub(crate) mod heads;
pub(crate) mod modulation;

use crate::arena::max;
use crate::arena::{carve, carve_points};
use crate::backend::points::{attn_points, AttnPoints, FfnPoints};
use crate::backend::{Activation, Backend, Point};
use crate::blocks::{
    denormalise, ffn_tmp, load_linear, normalise, timestep_embedding, traj_posenc, AttnBlock, Cx,
    Ffn, Mlp,
};
use crate::config::{
    D_MODEL, FFN_DIM, FGSIM_REGIONS, NUM_AGENT_QUERIES, NUM_ANCHORS, REFINE_HEAD_OUT,
    TRAJ_POSENC_DIM, TRAJ_POSES,
};
use crate::error::Error;
use crate::format::{Blob, FormatError};
use crate::kernels::KernelError;
use crate::perception::{Perceived, FBEV_POINT, TOKENS_POINT};
use crate::plan::Plan;
use crate::proposal::Proposed;
use crate::types::Pose;
use ddim::DdimStep;
use fgsim::{Fgsim, AGENTS, DRIVABLE};
use heads::apply_refine_head;
use modulation::{time_modulation, BevMod};

const QD: usize = NUM_ANCHORS * D_MODEL;
const AGENT_ATTN: AttnPoints = attn_points!(
    AgentAttnQ,
    AgentAttnK,
    AgentAttnV,
    AgentAttnAttn,
    AgentAttnOut,
    AgentAttnNorm
);
const EGO_ATTN: AttnPoints = attn_points!(
    EgoAttnQ,
    EgoAttnK,
    EgoAttnV,
    EgoAttnAttn,
    EgoAttnOut,
    EgoAttnNorm
);
const FFN: FfnPoints = FfnPoints {
    hidden: Point::RefFfnHidden,
    out: Point::RefFfnOut,
    norm: Point::RefFfnNorm,
};

/// Step-invariant keys and values (regions ×2, agents, ego), projected once
/// per refinement.
const CACHE: usize =
    2 * 2 * FGSIM_REGIONS * D_MODEL + 2 * NUM_AGENT_QUERIES * D_MODEL + 2 * D_MODEL;
/// Activation-arena elements: cache, queries, time embedding, the largest
/// phase of a step.
pub(crate) const ACT_NEED: usize = CACHE
    + QD
    + D_MODEL
    + max(
        max(fgsim::ACT_NEED, modulation::ACT_NEED),
        max(2 * QD, max(ffn_tmp(NUM_ANCHORS), NUM_ANCHORS * FFN_DIM)),
    );
/// Float-arena elements: the DDIM state and waypoints, the largest phase.
pub(crate) const F_NEED: usize = 2 * 2 * NUM_ANCHORS * TRAJ_POSES
    + max(
        max(NUM_ANCHORS * TRAJ_POSENC_DIM, fgsim::F_NEED),
        max(
            modulation::F_NEED,
            NUM_ANCHORS * (REFINE_HEAD_OUT + 1) + 3 * D_MODEL,
        ),
    );

/// Refiner parameters (names under `refiner.`).
pub(crate) struct Refiner<'w, B: Backend<'w>> {
    traj_enc: Mlp<'w, B>,
    time_mlp: Mlp<'w, B>,
    bev_mod: BevMod<'w, B>,
    fgsim: [Fgsim<'w, B>; 2],
    agent_attn: AttnBlock<'w, B>,
    ego_attn: AttnBlock<'w, B>,
    ffn: Ffn<'w, B>,
    time_mod: B::Linear,
    reg_head: Mlp<'w, B>,
    score_head: Mlp<'w, B>,
}

/// The step-invariant projected keys and values.
struct Cache<'a, A> {
    region_k: [&'a [A]; 2],
    region_v: [&'a [A]; 2],
    agent_k: &'a [A],
    agent_v: &'a [A],
    ego_k: &'a [A],
    ego_v: &'a [A],
}

/// The same, being written.
struct CacheMut<'a, A> {
    region_k: [&'a mut [A]; 2],
    region_v: [&'a mut [A]; 2],
    agent_k: &'a mut [A],
    agent_v: &'a mut [A],
    ego_k: &'a mut [A],
    ego_v: &'a mut [A],
}

impl<'a, A> From<&'a CacheMut<'_, A>> for Cache<'a, A> {
    fn from(c: &'a CacheMut<'_, A>) -> Self {
        let [rk0, rk1] = &c.region_k;
        let [rv0, rv1] = &c.region_v;
        Self {
            region_k: [rk0, rk1],
            region_v: [rv0, rv1],
            agent_k: c.agent_k,
            agent_v: c.agent_v,
            ego_k: c.ego_k,
            ego_v: c.ego_v,
        }
    }
}

impl<'w, B: Backend<'w>> Refiner<'w, B> {
    // Own frame: inlined, every part's temporaries share the loader's
    // (ffi/tests/api.rs runs dr_init on a 64 KiB thread).
    #[inline(never)]
    pub fn load(blob: &Blob<'w>) -> Result<Self, FormatError> {
        let mlp = |p, i, h, o| Mlp::load(blob, p, i, h, o);
        Ok(Self {
            traj_enc: mlp("refiner.traj_encoder", TRAJ_POSENC_DIM, D_MODEL, D_MODEL)?,
            time_mlp: mlp("refiner.time_mlp", D_MODEL, FFN_DIM, D_MODEL)?,
            bev_mod: BevMod::load(blob)?,
            fgsim: [
                Fgsim::load(blob, "refiner.fgsim_drivable")?,
                Fgsim::load(blob, "refiner.fgsim_agents")?,
            ],
            agent_attn: AttnBlock::load(blob, "refiner.agent_attn")?,
            ego_attn: AttnBlock::load(blob, "refiner.ego_attn")?,
            ffn: Ffn::load(blob, "refiner.ffn")?,
            time_mod: load_linear::<B>(blob, "refiner.time_mod", "", D_MODEL, 2 * D_MODEL)?,
            reg_head: mlp("refiner.reg_head", D_MODEL, D_MODEL, REFINE_HEAD_OUT)?,
            score_head: mlp("refiner.score_head", D_MODEL, D_MODEL, 1)?,
        })
    }

    /// Unit `u` (`0 .. units(steps)`) of `steps` DDIM steps from the
    /// proposals: [`CACHE_UNITS`] units projecting the step-invariant keys
    /// and values (the last one also starts the DDIM state from the
    /// proposals), then [`STEP_UNITS`] per DDIM step. Each DDIM step's last
    /// unit writes its candidates and scores into `plan` (which the next
    /// step reads); the plan's last unit returns `true` (`selected` is left
    /// to the caller), every other `false`. The units' buffers are carved
    /// at the same offsets of `act` and `f` every time (what one leaves
    /// there, the next reads).
    #[allow(clippy::too_many_arguments)]
    #[inline(never)]
    pub fn unit(
        &self,
        cx: &mut Cx<'_, 'w, B>,
        u: usize,
        steps: usize,
        perc: &Perceived<B::Act>,
        prop: &Proposed,
        plan: &mut Plan,
        act: &mut [B::Act],
        f: &mut [f32],
    ) -> Result<bool, Error> {
        // Checked before any work.
        DdimStep::new(steps, 0)?;
        let (cache, act) = cache_buffers(act)?;
        let (x, rest) = carve_points(f, NUM_ANCHORS * TRAJ_POSES)?;
        let (pts, f) = carve_points(rest, NUM_ANCHORS * TRAJ_POSES)?;
        if u < CACHE_UNITS {
            self.project_cache(cx, u, perc, cache)?;
            if u == CACHE_UNITS - 1 {
                // Start from the proposals, unnoised, normalised and clamped.
                for (xv, p) in x.iter_mut().zip(prop.traj.iter().flatten()) {
                    *xv = normalise([p[0], p[1]]).map(|v| v.clamp(-1.0, 1.0));
                }
            }
            return Ok(false);
        }
        let k = (u - CACHE_UNITS) / STEP_UNITS;
        let part = (u - CACHE_UNITS) % STEP_UNITS;
        if k >= steps {
            return Err(KernelError::BadShape.into());
        }
        let s = DdimStep::new(steps, k)?;
        let cache = Cache::from(&cache);
        let (q, rest) = carve(act, QD)?;
        let (temb, tmp) = carve(rest, D_MODEL)?;
        match part {
            0 => {
                for (p, xv) in pts.iter_mut().zip(x.iter()) {
                    *p = denormalise(*xv);
                }
                self.query(cx, s.t, x, q, temb, tmp, f)?;
            }
            1 => {
                self.bev_mod
                    .forward(cx, q, Point::RefQuery, pts, &perc.f_bev, tmp, f)?;
            }
            p if p < 2 + 2 * fgsim::PARTS => {
                let (m, fp) = ((p - 2) / fgsim::PARTS, (p - 2) % fgsim::PARTS);
                let (module, pts_m, xp) = match m {
                    0 => (&self.fgsim[0], &DRIVABLE, Point::BevModNorm),
                    _ => (&self.fgsim[1], &AGENTS, DRIVABLE.global.norm),
                };
                let (Some(&k), Some(&v), Some(mask)) = (
                    cache.region_k.get(m),
                    cache.region_v.get(m),
                    perc.region_mask.get(m),
                ) else {
                    return Err(KernelError::BadShape.into());
                };
                module.part(cx, pts_m, fp, q, xp, pts, k, v, &perc.f_bev, mask, tmp, f)?;
            }
            p if p == 2 + 2 * fgsim::PARTS => {
                let xp = AGENTS.global.norm;
                self.agent_attn.forward_kv(
                    cx,
                    &AGENT_ATTN,
                    q,
                    xp,
                    cache.agent_k,
                    cache.agent_v,
                    tmp,
                )?;
                self.ego_attn.forward_kv(
                    cx,
                    &EGO_ATTN,
                    q,
                    AGENT_ATTN.norm,
                    cache.ego_k,
                    cache.ego_v,
                    tmp,
                )?;
            }
            p if p == 3 + 2 * fgsim::PARTS => {
                self.ffn.forward(cx, &FFN, q, EGO_ATTN.norm, tmp)?;
                time_modulation(cx, &self.time_mod, temb, q, FFN.norm, f)?;
            }
            p if p == STEP_UNITS - 1 => {
                plan.steps = steps;
                self.heads(cx, q, pts, prop, plan, tmp, f)?;
                let cand = plan.candidates.iter().flat_map(|c| c.poses.iter());
                for (xv, c) in x.iter_mut().zip(cand) {
                    let x0 = normalise([c.x, c.y]).map(|v| v.clamp(-1.0, 1.0));
                    *xv = [s.apply(xv[0], x0[0]), s.apply(xv[1], x0[1])];
                }
                return Ok(k + 1 == steps);
            }
            _ => return Err(KernelError::BadShape.into()),
        }
        Ok(false)
    }

    /// Cache unit `u`: the regions' keys and values (0), the agents' and
    /// the ego's (1).
    #[inline(never)]
    fn project_cache(
        &self,
        cx: &mut Cx<'_, 'w, B>,
        u: usize,
        perc: &Perceived<B::Act>,
        c: CacheMut<'_, B::Act>,
    ) -> Result<(), Error> {
        let CacheMut {
            region_k: [rk0, rk1],
            region_v: [rv0, rv1],
            agent_k: ak,
            agent_v: av,
            ego_k: ek,
            ego_v: ev,
        } = c;
        if u == 0 {
            let regions = self
                .fgsim
                .iter()
                .zip([&DRIVABLE, &AGENTS])
                .zip(perc.region_keys.iter().zip(&perc.regions))
                .zip([(rk0, rv0), (rk1, rv1)]);
            for (((m, p), (keys, values)), (k, v)) in regions {
                m.global_attn.project_kv(
                    cx,
                    &p.global,
                    keys,
                    p.region_keys,
                    values,
                    FBEV_POINT,
                    k,
                    v,
                )?;
            }
            return Ok(());
        }
        let t = &perc.agent_tokens;
        self.agent_attn.attn.project_kv(
            cx,
            &AGENT_ATTN,
            t,
            TOKENS_POINT,
            t,
            TOKENS_POINT,
            ak,
            av,
        )?;
        let e = &perc.planning_token;
        self.ego_attn
            .attn
            .project_kv(cx, &EGO_ATTN, e, TOKENS_POINT, e, TOKENS_POINT, ek, ev)
    }

    /// The queries at timestep `t` from the normalised points `x`:
    /// trajectory encoding + time embedding (into `temb`, kept for the
    /// time modulation).
    #[allow(clippy::too_many_arguments)]
    #[inline(never)]
    fn query(
        &self,
        cx: &mut Cx<'_, 'w, B>,
        t: usize,
        x: &[[f32; 2]],
        q: &mut [B::Act],
        temb: &mut [B::Act],
        tmp: &mut [B::Act],
        f: &mut [f32],
    ) -> Result<(), Error> {
        // Time embedding: sinusoidal → MLP (Mish).
        {
            let (emb, _) = carve(f, D_MODEL)?;
            timestep_embedding(t, emb);
            let (hidden, _) = carve(tmp, FFN_DIM)?;
            let m = &self.time_mlp;
            cx.linear_from_f32(
                &m.fc1,
                emb,
                Point::TimeEmb,
                hidden,
                Point::TimeHidden,
                Activation::Mish,
            )?;
            cx.linear(
                &m.fc2,
                hidden,
                Point::TimeHidden,
                temb,
                Point::TimeOut,
                Activation::None,
            )?;
        }
        // Trajectory encoding + time embedding.
        let (enc, _) = carve(f, NUM_ANCHORS * TRAJ_POSENC_DIM)?;
        traj_posenc(x, enc)?;
        let (hidden, _) = carve(tmp, QD)?;
        let m = &self.traj_enc;
        cx.linear_from_f32(
            &m.fc1,
            enc,
            Point::TrajPosenc,
            hidden,
            Point::TrajHidden,
            Activation::Relu,
        )?;
        cx.linear(
            &m.fc2,
            hidden,
            Point::TrajHidden,
            q,
            Point::TrajEnc,
            Activation::None,
        )?;
        cx.add(q, Point::TrajEnc, temb, Point::TimeOut, Point::RefQuery)
    }

    /// The trajectory and confidence heads on `q`: candidates and scores
    /// into `plan` (`pts`: the step's input points, metres).
    #[allow(clippy::too_many_arguments)]
    #[inline(never)]
    fn heads(
        &self,
        cx: &mut Cx<'_, 'w, B>,
        q: &[B::Act],
        pts: &[[f32; 2]],
        prop: &Proposed,
        plan: &mut Plan,
        tmp: &mut [B::Act],
        f: &mut [f32],
    ) -> Result<(), Error> {
        let (hidden, _) = carve(tmp, QD)?;
        let (reg, rest) = carve(f, NUM_ANCHORS * REFINE_HEAD_OUT)?;
        let (score, _) = carve(rest, NUM_ANCHORS)?;
        let h = &self.reg_head;
        cx.linear(
            &h.fc1,
            q,
            Point::Modulated,
            hidden,
            Point::RefRegHidden,
            Activation::Relu,
        )?;
        cx.linear_to_f32(&h.fc2, hidden, Point::RefRegHidden, reg, Point::RefRegOut)?;
        let h = &self.score_head;
        cx.linear(
            &h.fc1,
            q,
            Point::Modulated,
            hidden,
            Point::ScoreHidden,
            Activation::Relu,
        )?;
        cx.linear_to_f32(&h.fc2, hidden, Point::ScoreHidden, score, Point::ScoreOut)?;
        let mut poses = [[0.0f32; 3]; TRAJ_POSES];
        let per_cand = plan
            .candidates
            .iter_mut()
            .zip(plan.scores.iter_mut())
            .zip(reg.as_chunks::<REFINE_HEAD_OUT>().0)
            .zip(pts.as_chunks::<TRAJ_POSES>().0)
            .zip(score.iter().zip(&prop.scores));
        for ((((cand, sc), r), base), (&s, &ps)) in per_cand {
            apply_refine_head(r, base, &mut poses);
            for (p, &[x, y, heading]) in cand.poses.iter_mut().zip(&poses) {
                *p = Pose { x, y, heading };
            }
            // The refined confidence is a correction on the proposal logit.
            *sc = s + ps;
        }
        Ok(())
    }
}

/// The step-invariant keys and values at the front of the activation
/// arena (the same offsets in every unit), and the rest of it.
fn cache_buffers<A>(act: &mut [A]) -> Result<(CacheMut<'_, A>, &mut [A]), Error> {
    let r = FGSIM_REGIONS * D_MODEL;
    let a = NUM_AGENT_QUERIES * D_MODEL;
    let (rk0, rest) = carve(act, r)?;
    let (rv0, rest) = carve(rest, r)?;
    let (rk1, rest) = carve(rest, r)?;
    let (rv1, rest) = carve(rest, r)?;
    let (ak, rest) = carve(rest, a)?;
    let (av, rest) = carve(rest, a)?;
    let (ek, rest) = carve(rest, D_MODEL)?;
    let (ev, rest) = carve(rest, D_MODEL)?;
    let cache = CacheMut {
        region_k: [rk0, rk1],
        region_v: [rv0, rv1],
        agent_k: ak,
        agent_v: av,
        ego_k: ek,
        ego_v: ev,
    };
    Ok((cache, rest))
}

/// Units projecting the step-invariant keys and values.
pub(crate) const CACHE_UNITS: usize = 2;
/// Units of one DDIM step: queries, BEV modulation, the two FGSIM modules'
/// parts, agent + ego attention, FFN + time modulation, heads.
pub(crate) const STEP_UNITS: usize = 2 + 2 * fgsim::PARTS + 3;

/// Units of work of the refiner with `steps` DDIM steps.
pub(crate) const fn units(steps: usize) -> usize {
    CACHE_UNITS + steps * STEP_UNITS
}
