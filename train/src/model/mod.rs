//! The float DiffRefiner network in candle (CPU): perception → anchor
//! proposal decoder → diffusion refiner with FGSIM. Shapes and widths come
//! from `diffrefiner::config` ("network widths"); parameters are created
//! deterministically from a seed ([`init`]) under stable names that are also
//! the safetensors checkpoint names.
//!
//! ```text
//! raster [B,2,128,128], ego [B,8]
//!   └─ perception: F_bev [B,64,16,16], seg [B,7,64,64], agent tokens [B,16,64], planning token [B,64]
//!        └─ proposal(anchors [20,8,2]): proposals [B,20,8,3] + scores
//!             └─ refiner × DDIM steps (train: one pass on q(x_t | proposals)): refined [B,20,8,3] + scores
//! ```

pub mod cost;
pub mod ddim;
pub mod init;
pub mod layers;
pub mod loss;
pub mod perception;
pub mod proposal;
pub mod refiner;
pub mod sample;

use candle_core::{Device, Result, Tensor, D};
use candle_nn::VarMap;
use diffrefiner::config::{
    ddim_timestep, EGO_STATUS_LEN, FGSIM_AGENT_CLASSES, FGSIM_DRIVABLE_CLASSES, NUM_ANCHORS,
    RASTER_CHANNELS, RASTER_H, RASTER_W, TRAJ_POSES,
};
use init::{ParamInit, Scope};
use layers::normalise_xy;
use perception::Perception;
use proposal::ProposalDecoder;
use refiner::{
    gather_tokens, masked_features, region_mask, select_regions, RefineContext, Refiner,
};
use sample::BevSampler;

/// How the refiner runs.
#[derive(Clone, Debug)]
pub enum RefineMode {
    /// Training: one refiner pass on q(x_t | proposals), t per batch element
    /// (each in 0..DDIM_TRUNC_STEPS), `noise` [B, 20, 8, 2] standard normal
    /// drawn by the caller's seeded RNG.
    Train {
        timesteps: Vec<usize>,
        noise: Tensor,
    },
    /// Inference: deterministic DDIM with 1..=DDIM_MAX_STEPS steps starting
    /// from the unnoised proposals (`config::ddim_timestep`).
    Sample { steps: usize },
    /// Training stage 3 (multi-step consistency): the inference chain of
    /// `steps` DDIM passes, started per batch element either from the
    /// unnoised proposals (as inference does) or, where `noised[b]`, from
    /// q(x_{t_0} | proposals) with `noise` [B, 20, 8, 2]. Perception and
    /// proposals are detached (only the refiner learns) and so is each
    /// pass's input (truncated backprop): every pass learns to map what the
    /// previous pass really hands it to the ground truth.
    Unrolled {
        steps: usize,
        noise: Tensor,
        noised: Vec<bool>,
    },
}

/// Everything the network outputs.
#[derive(Clone)]
pub struct Outputs {
    /// [B, 7, 64, 64] semantic logits.
    pub seg_logits: Tensor,
    /// [B, 16, 5] agent boxes (x, y, heading, length, width).
    pub agent_boxes: Tensor,
    /// [B, 16, 2] agent class logits.
    pub agent_logits: Tensor,
    /// [B, 64].
    pub planning_token: Tensor,
    /// [B, 64, 16, 16].
    pub f_bev: Tensor,
    /// [B, 20, 8, 3] anchor + δ.
    pub proposals: Tensor,
    /// [B, 20] proposal score logits.
    pub proposal_scores: Tensor,
    /// [B, 20, 8, 3] refined candidates (the last DDIM step's x0 prediction).
    pub refined: Tensor,
    /// [B, 20] refined confidence logits.
    pub refined_scores: Tensor,
    /// (candidates, confidence logits) of every refiner pass in order; the
    /// last is (`refined`, `refined_scores`).
    pub passes: Vec<(Tensor, Tensor)>,
}

impl Outputs {
    /// Index of the plan (argmax of the refined scores) per batch element.
    pub fn plan_index(&self) -> Result<Vec<usize>> {
        let s = self.refined_scores.to_vec2::<f32>()?;
        Ok(s.iter()
            .map(|r| {
                r.iter()
                    .enumerate()
                    .fold(0, |best, (i, v)| if *v > r[best] { i } else { best })
            })
            .collect())
    }
}

/// The whole network.
#[derive(Clone)]
pub struct DiffRefiner {
    pub perception: Perception,
    pub proposal: ProposalDecoder,
    pub refiner: Refiner,
    varmap: VarMap,
}

impl DiffRefiner {
    /// A network with every parameter drawn from `seed` (see [`init`]).
    pub fn new(seed: u64) -> Result<Self> {
        let init = ParamInit::new(seed);
        let s = Scope::root(&init);
        let perception = Perception::new(&s)?;
        let proposal = ProposalDecoder::new(&s)?;
        let refiner = Refiner::new(&s)?;
        Ok(Self {
            perception,
            proposal,
            refiner,
            varmap: init.varmap().clone(),
        })
    }

    /// The parameters (for the optimiser, `save`/`load` as safetensors).
    pub fn varmap(&self) -> &VarMap {
        &self.varmap
    }

    /// Loads a safetensors checkpoint (tensor names = parameter names) into
    /// this network's variables, in place.
    pub fn load(&mut self, path: &std::path::Path) -> Result<()> {
        self.varmap.load(path)
    }

    /// Parameter names in sorted order.
    pub fn param_names(&self) -> Result<Vec<String>> {
        let data = self
            .varmap
            .data()
            .lock()
            .map_err(|_| candle_core::Error::Msg("varmap lock".into()))?;
        let mut n: Vec<String> = data.keys().cloned().collect();
        n.sort();
        Ok(n)
    }

    /// Total number of scalar parameters.
    pub fn num_params(&self) -> usize {
        self.varmap.all_vars().iter().map(|v| v.elem_count()).sum()
    }

    /// Runs the network. `raster` [B, 2, 128, 128] f32 (u8 / 255), `ego`
    /// [B, 8] (`EgoStatus::features`), `anchors` [20, 8, 2] metres.
    pub fn forward(
        &self,
        raster: &Tensor,
        ego: &Tensor,
        anchors: &Tensor,
        mode: &RefineMode,
    ) -> Result<Outputs> {
        let b = raster.dim(0)?;
        if raster.dims() != [b, RASTER_CHANNELS, RASTER_H, RASTER_W]
            || ego.dims() != [b, EGO_STATUS_LEN]
        {
            candle_core::bail!("bad input shapes {:?} {:?}", raster.dims(), ego.dims());
        }
        if anchors.dims() != [NUM_ANCHORS, TRAJ_POSES, 2] {
            candle_core::bail!("bad anchors shape {:?}", anchors.dims());
        }
        let p = self.perception.forward(raster, ego)?;
        let props = self
            .proposal
            .forward(anchors, &p.planning_token, &p.agent_tokens)?;
        // Stage 3 trains the refiner alone: cut the graph at its inputs.
        let cut = |t: &Tensor| {
            if matches!(mode, RefineMode::Unrolled { .. }) {
                t.detach()
            } else {
                t.clone()
            }
        };
        let (f_bev, bev_tokens) = (cut(&p.f_bev), cut(&p.bev_tokens));
        let (agent_tokens, planning_token) = (cut(&p.agent_tokens), cut(&p.planning_token));

        let bev = BevSampler::new(&f_bev)?;
        let drive_mask = region_mask(&p.seg_logits, &FGSIM_DRIVABLE_CLASSES)?;
        let agent_mask = region_mask(&p.seg_logits, &FGSIM_AGENT_CLASSES)?;
        let drive_idx = select_regions(&drive_mask)?;
        let agent_idx = select_regions(&agent_mask)?;
        let pos = self.perception.bev_pos.unsqueeze(0)?.broadcast_as((
            b,
            self.perception.bev_pos.dim(0)?,
            self.perception.bev_pos.dim(1)?,
        ))?;
        let ctx = RefineContext {
            bev: &bev,
            agent_tokens: &agent_tokens,
            planning_token: &planning_token,
            proposal_scores: props.scores.detach(),
            drivable_features: masked_features(&f_bev, &drive_mask)?,
            agent_features: masked_features(&f_bev, &agent_mask)?,
            drivable_regions: gather_tokens(&bev_tokens, &drive_idx)?,
            drivable_pos: gather_tokens(&pos, &drive_idx)?,
            agent_regions: gather_tokens(&bev_tokens, &agent_idx)?,
            agent_pos: gather_tokens(&pos, &agent_idx)?,
        };
        // The refiner starts from the proposals as data: its loss does not
        // flow back into the proposal offsets through x_t.
        let x0 = normalise_xy(&props.traj.narrow(D::Minus1, 0, 2)?.detach())?.clamp(-1f32, 1f32)?;
        let mut passes = Vec::new();
        match mode {
            RefineMode::Train { timesteps, noise } => {
                let xt = ddim::q_sample(&x0, noise, timesteps)?;
                let c = self.refiner.forward(&xt, timesteps, &ctx)?;
                passes.push((c.traj, c.scores));
            }
            RefineMode::Sample { steps } => {
                self.ddim_chain(x0, *steps, &ctx, &mut passes)?;
            }
            RefineMode::Unrolled {
                steps,
                noise,
                noised,
            } => {
                if noised.len() != b {
                    candle_core::bail!("{} noise flags for batch {b}", noised.len());
                }
                let t0 = ddim::schedule(*steps)?[0];
                let xt = ddim::q_sample(&x0, noise, &vec![t0; b])?;
                let m: Vec<f32> = noised.iter().map(|&n| f32::from(u8::from(n))).collect();
                let m = Tensor::from_vec(m, (b, 1, 1, 1), x0.device())?;
                let start = (&x0 + (xt - &x0)?.broadcast_mul(&m)?)?;
                self.ddim_chain(start, *steps, &ctx, &mut passes)?;
            }
        }
        let (refined, refined_scores) = passes
            .last()
            .cloned()
            .ok_or_else(|| candle_core::Error::Msg("no refiner pass".into()))?;
        Ok(Outputs {
            seg_logits: p.seg_logits,
            agent_boxes: p.agent_boxes,
            agent_logits: p.agent_logits,
            planning_token: p.planning_token,
            f_bev: p.f_bev,
            proposals: props.traj,
            proposal_scores: props.scores,
            refined,
            refined_scores,
            passes,
        })
    }

    /// The `steps`-pass DDIM chain from `x` (normalised), each pass's input
    /// detached; appends every pass's (candidates, scores) to `passes`.
    fn ddim_chain(
        &self,
        mut x: Tensor,
        steps: usize,
        ctx: &RefineContext,
        passes: &mut Vec<(Tensor, Tensor)>,
    ) -> Result<()> {
        let b = x.dim(0)?;
        for (k, &t) in ddim::schedule(steps)?.iter().enumerate() {
            let c = self.refiner.forward(&x.detach(), &vec![t; b], ctx)?;
            let x0_hat = normalise_xy(&c.traj.narrow(D::Minus1, 0, 2)?)?.clamp(-1f32, 1f32)?;
            x = ddim::ddim_step(&x, &x0_hat, t, ddim_timestep(steps, k + 1))?;
            passes.push((c.traj, c.scores));
        }
        Ok(())
    }
}

/// Raster bytes (`RASTER_LEN` per sample, channel-major) → [B, 2, 128, 128] f32 in [0, 1].
pub fn raster_tensor(bytes: &[u8], device: &Device) -> Result<Tensor> {
    let per = RASTER_CHANNELS * RASTER_H * RASTER_W;
    if bytes.is_empty() || !bytes.len().is_multiple_of(per) {
        candle_core::bail!("raster length {} not a multiple of {per}", bytes.len());
    }
    let v: Vec<f32> = bytes.iter().map(|&b| b as f32 / 255.0).collect();
    Tensor::from_vec(
        v,
        (bytes.len() / per, RASTER_CHANNELS, RASTER_H, RASTER_W),
        device,
    )
}

#[cfg(test)]
mod tests;
