//! The diffusion refiner's decoder layer: trajectory + time encoding, BEV
//! modulation, FGSIM ×2 (drivable area, then traffic participants), cross-
//! attention to agents and ego, FFN, time modulation, trajectory and
//! confidence heads.

use super::init::{InitKind, Scope};
use super::layers::{
    denormalise_xy, mish, timestep_embedding, traj_posenc, Act, AttnBlock, FfnBlock, LayerNorm,
    Linear, Mha, Mlp,
};
use super::proposal::{Candidates, OFFSET_HEAD_INIT};
use super::sample::BevSampler;
use candle_core::{Result, Tensor, D};
use diffrefiner::config::{
    DEFORM_POINTS, D_MODEL, FBEV_H, FBEV_TOKENS, FBEV_W, FFN_DIM, FGSIM_REGIONS, NUM_HEADS,
    REFINE_BASIS, REFINE_HEAD_OUT, REFINE_OFFSET_BASIS, SEG_H, SEG_W, TRAJ_POSENC_DIM, TRAJ_POSES,
};

/// The refiner's trajectory head output `reg` [B, K, REFINE_HEAD_OUT] on the
/// input points `base_xy` [B, K, 8, 2] (metres): xy + REFINE_BASIS·c per
/// coordinate (a smooth correction, `config::REFINE_OFFSET_BASIS`), heading =
/// tanh·π per pose.
pub fn apply_refine_head(reg: &Tensor, base_xy: &Tensor) -> Result<Tensor> {
    let (b, k, _) = reg.dims3()?;
    let basis: Vec<f32> = REFINE_BASIS.iter().flatten().copied().collect();
    let basis = Tensor::from_vec(basis, (TRAJ_POSES, REFINE_OFFSET_BASIS), reg.device())?;
    // [B·K·2, NB] × [NB, 8] → offsets per coordinate and pose.
    let coef = reg
        .narrow(D::Minus1, 0, 2 * REFINE_OFFSET_BASIS)?
        .reshape((b * k * 2, REFINE_OFFSET_BASIS))?;
    let off = coef
        .matmul(&basis.t()?)?
        .reshape((b, k, 2, TRAJ_POSES))?
        .transpose(2, 3)?; // [B, K, 8, 2]
                           // Lateral correction scaled by the input's reach, squared (detached).
    let last = base_xy.narrow(2, TRAJ_POSES - 1, 1)?.detach(); // [B, K, 1, 2]
    let reach = last.sqr()?.sum_keepdim(D::Minus1)?.sqrt()?; // [B, K, 1, 1]
    let s = (reach / diffrefiner::config::REFINE_LATERAL_FULL_M as f64)?
        .clamp(0.0f32, 1.0f32)?
        .sqr()?;
    let ones = Tensor::ones_like(&s)?;
    let scale = Tensor::cat(&[ones, s], D::Minus1)?; // [B, K, 1, 2]
    let off = off.broadcast_mul(&scale)?;
    let xy = (base_xy + off)?;
    let heading = (reg
        .narrow(D::Minus1, 2 * REFINE_OFFSET_BASIS, TRAJ_POSES)?
        .tanh()?
        * core::f64::consts::PI)?
        .unsqueeze(3)?;
    Tensor::cat(&[xy, heading], D::Minus1)
}

/// The FGSIM mask M at F_bev resolution [B, 16, 16]: the summed softmax
/// probability of `classes` at the seg resolution, averaged over each F_bev
/// cell's 4×4 block. Detached: it selects regions and masks features, it is
/// not trained through (the semantic head has its own loss).
pub fn region_mask(seg_logits: &Tensor, classes: &[usize]) -> Result<Tensor> {
    let (b, _, h, w) = seg_logits.dims4()?;
    if (h, w) != (SEG_H, SEG_W) {
        candle_core::bail!("seg logits {h}x{w}");
    }
    let p = candle_nn::ops::softmax(&seg_logits.detach(), 1)?;
    let mut m: Option<Tensor> = None;
    for &c in classes {
        let pc = p.narrow(1, c, 1)?;
        m = Some(match m {
            None => pc,
            Some(acc) => (acc + pc)?,
        });
    }
    let m = m.ok_or_else(|| candle_core::Error::Msg("empty class list".into()))?;
    let (kh, kw) = (SEG_H / FBEV_H, SEG_W / FBEV_W);
    m.reshape((b, FBEV_H, kh, FBEV_W, kw))?.mean(4)?.mean(2) // [B, 16, 16]
}

/// Indices (row-major F_bev cells) of the `FGSIM_REGIONS` cells with the
/// highest mask probability (`mask` from [`region_mask`]), per batch
/// element. Order: descending probability, ties by lower index
/// (deterministic; the runtime must use the same rule). Not differentiable
/// (a selection).
pub fn select_regions(mask: &Tensor) -> Result<Vec<Vec<usize>>> {
    let b = mask.dim(0)?;
    let v = mask.reshape((b, FBEV_TOKENS))?.to_vec2::<f32>()?;
    Ok(v.into_iter()
        .map(|row| {
            let mut idx: Vec<usize> = (0..FBEV_TOKENS).collect();
            idx.sort_by(|&i, &j| row[j].total_cmp(&row[i]).then(i.cmp(&j)));
            idx.truncate(FGSIM_REGIONS);
            idx
        })
        .collect())
}

/// The masked region features F_R = M ⊙ F_bev that FGSIM's local
/// deformable attention samples: `f_bev` [B, D, 16, 16], `mask` [B, 16, 16].
pub fn masked_features(f_bev: &Tensor, mask: &Tensor) -> Result<BevSampler> {
    BevSampler::new(&f_bev.broadcast_mul(&mask.unsqueeze(1)?)?)
}

/// Gathers rows `idx` (per batch) of `tokens` [B, N, D] → [B, R, D].
pub fn gather_tokens(tokens: &Tensor, idx: &[Vec<usize>]) -> Result<Tensor> {
    let (b, n, d) = tokens.dims3()?;
    let r = idx.first().map_or(0, |v| v.len());
    let flat: Vec<u32> = idx
        .iter()
        .enumerate()
        .flat_map(|(bi, v)| v.iter().map(move |&i| (bi * n + i) as u32))
        .collect();
    let t = Tensor::from_vec(flat, b * r, tokens.device())?;
    tokens
        .reshape((b * n, d))?
        .index_select(&t, 0)?
        .reshape((b, r, d))
}

/// Fine-grained semantic interaction module (one mask).
#[derive(Clone)]
pub struct Fgsim {
    pub global_attn: Mha,
    pub offsets: Linear,
    pub weights: Linear,
    pub deform_out: Linear,
    pub gate: Linear,
    pub norm: LayerNorm,
}

impl Fgsim {
    fn new(s: &Scope, name: &str) -> Result<Self> {
        let s = s.pp(name);
        let np = TRAJ_POSES * DEFORM_POINTS;
        Ok(Self {
            global_attn: Mha::new(&s, "global_attn", D_MODEL, NUM_HEADS)?,
            // Offsets in metres; a small initial spread around each waypoint.
            offsets: Linear::with_init(
                &s,
                "deform.offsets",
                D_MODEL,
                np * 2,
                InitKind::Uniform(0.05),
            )?,
            weights: Linear::new(&s, "deform.weights", D_MODEL, np)?,
            deform_out: Linear::new(&s, "deform.out", D_MODEL, D_MODEL)?,
            gate: Linear::new(&s, "gate", 2 * D_MODEL, D_MODEL)?,
            norm: LayerNorm::new(&s, "norm", D_MODEL)?,
        })
    }

    /// `q` [B, K, D]; `pts` [B, K, 8, 2] metres; `f_r` the masked region
    /// features ([`masked_features`]); `regions`/`region_pos` [B, R, D].
    ///
    /// As the paper orders it: the global cross-attention over the selected
    /// regions gives Q_c; the local deformable attention then runs with Q_c
    /// as its query (offsets and weights) over F_R around each waypoint.
    fn forward(
        &self,
        q: &Tensor,
        pts: &Tensor,
        f_r: &BevSampler,
        regions: &Tensor,
        region_pos: &Tensor,
    ) -> Result<Tensor> {
        let (b, k, d) = q.dims3()?;
        // Global: cross-attention over the selected regions.
        let q_c = self
            .global_attn
            .forward(q, &(regions + region_pos)?, regions)?;
        // Local: deformable attention of Q_c over F_R around each waypoint.
        let off = self
            .offsets
            .forward(&q_c)?
            .reshape((b, k, TRAJ_POSES, DEFORM_POINTS, 2))?;
        let loc = pts.unsqueeze(3)?.broadcast_add(&off)?;
        let samp = f_r
            .sample_points(&loc)?
            .reshape((b, k, TRAJ_POSES * DEFORM_POINTS, d))?;
        let aw = candle_nn::ops::softmax(&self.weights.forward(&q_c)?, D::Minus1)?;
        let q_d = self
            .deform_out
            .forward(&samp.broadcast_mul(&aw.unsqueeze(3)?)?.sum(2)?)?;
        // Gate: g = σ(W [Q_c; Q_d]).
        let g =
            candle_nn::ops::sigmoid(&self.gate.forward(&Tensor::cat(&[&q_c, &q_d], D::Minus1)?)?)?;
        let fused = ((&q_c * &g)? + (&q_d * g.affine(-1.0, 1.0)?)?)?;
        self.norm.forward(&(q + fused)?)
    }
}

/// Per-forward context the refiner reads (fixed across DDIM steps).
pub struct RefineContext<'a> {
    pub bev: &'a BevSampler,
    pub agent_tokens: &'a Tensor,
    pub planning_token: &'a Tensor,
    /// [B, K] proposal score logits (detached): the refined confidence is a
    /// correction on them.
    pub proposal_scores: Tensor,
    /// F_R of the two masks (drivable area, traffic participants).
    pub drivable_features: BevSampler,
    pub agent_features: BevSampler,
    pub drivable_regions: Tensor,
    pub drivable_pos: Tensor,
    pub agent_regions: Tensor,
    pub agent_pos: Tensor,
}

/// The refiner decoder layer. Parameter names under `refiner.`.
#[derive(Clone)]
pub struct Refiner {
    pub traj_enc: Mlp,
    pub time_mlp: Mlp,
    pub bev_weights: Linear,
    pub bev_out: Linear,
    pub bev_norm: LayerNorm,
    pub fgsim_drivable: Fgsim,
    pub fgsim_agents: Fgsim,
    pub agent_attn: AttnBlock,
    pub ego_attn: AttnBlock,
    pub ffn: FfnBlock,
    pub time_mod: Linear,
    pub reg_head: Mlp,
    pub score_head: Mlp,
}

impl Refiner {
    pub fn new(s: &Scope) -> Result<Self> {
        let s = s.pp("refiner");
        Ok(Self {
            traj_enc: Mlp::new(
                &s,
                "traj_encoder",
                TRAJ_POSENC_DIM,
                D_MODEL,
                D_MODEL,
                Act::Relu,
            )?,
            time_mlp: Mlp::new(&s, "time_mlp", D_MODEL, FFN_DIM, D_MODEL, Act::Mish)?,
            bev_weights: Linear::new(&s, "bev_mod.weights", D_MODEL, TRAJ_POSES)?,
            bev_out: Linear::new(&s, "bev_mod.out", D_MODEL, D_MODEL)?,
            bev_norm: LayerNorm::new(&s, "bev_mod.norm", D_MODEL)?,
            fgsim_drivable: Fgsim::new(&s, "fgsim_drivable")?,
            fgsim_agents: Fgsim::new(&s, "fgsim_agents")?,
            agent_attn: AttnBlock::new(&s, "agent_attn", D_MODEL, NUM_HEADS)?,
            ego_attn: AttnBlock::new(&s, "ego_attn", D_MODEL, NUM_HEADS)?,
            ffn: FfnBlock::new(&s, "ffn", D_MODEL, FFN_DIM)?,
            time_mod: Linear::new(&s, "time_mod", D_MODEL, 2 * D_MODEL)?,
            reg_head: Mlp::small_out(
                &s,
                "reg_head",
                D_MODEL,
                D_MODEL,
                REFINE_HEAD_OUT,
                OFFSET_HEAD_INIT,
            )?,
            score_head: Mlp::new(&s, "score_head", D_MODEL, D_MODEL, 1, Act::Relu)?,
        })
    }

    /// One pass: `x_norm` [B, K, 8, 2] normalised (noisy) points, `ts` one
    /// timestep per batch element → candidates (smooth offsets on the
    /// denormalised input points, [`apply_refine_head`]) and confidence logits
    /// (proposal logit + the score head's correction, so the refiner starts
    /// from the proposal decoder's ranking).
    pub fn forward(
        &self,
        x_norm: &Tensor,
        ts: &[usize],
        ctx: &RefineContext,
    ) -> Result<Candidates> {
        let pts = denormalise_xy(x_norm)?; // metres
        let temb = self
            .time_mlp
            .forward(&timestep_embedding(ts, D_MODEL, x_norm.device())?)?; // [B, D]
        let q = self
            .traj_enc
            .forward(&traj_posenc(x_norm)?)?
            .broadcast_add(&temb.unsqueeze(1)?)?;
        // BEV modulation: F_bev at the 8 waypoints, softmax-weighted over points.
        let f = ctx.bev.sample_points(&pts)?; // [B, K, 8, D]
        let w = candle_nn::ops::softmax(&self.bev_weights.forward(&q)?, D::Minus1)?;
        let m = self
            .bev_out
            .forward(&f.broadcast_mul(&w.unsqueeze(3)?)?.sum(2)?)?;
        let q = self.bev_norm.forward(&(q + m)?)?;
        let q = self.fgsim_drivable.forward(
            &q,
            &pts,
            &ctx.drivable_features,
            &ctx.drivable_regions,
            &ctx.drivable_pos,
        )?;
        let q = self.fgsim_agents.forward(
            &q,
            &pts,
            &ctx.agent_features,
            &ctx.agent_regions,
            &ctx.agent_pos,
        )?;
        let q = self
            .agent_attn
            .forward(&q, ctx.agent_tokens, ctx.agent_tokens)?;
        let ego = ctx.planning_token.unsqueeze(1)?;
        let q = self.ego_attn.forward(&q, &ego, &ego)?;
        let q = self.ffn.forward(&q)?;
        // Time modulation: Mish → Linear → (scale, shift); f·(1 + scale) + shift.
        let ss = self.time_mod.forward(&mish(&temb)?)?.unsqueeze(1)?;
        let scale = ss.narrow(D::Minus1, 0, D_MODEL)?;
        let shift = ss.narrow(D::Minus1, D_MODEL, D_MODEL)?;
        let q = q.broadcast_mul(&(scale + 1.0)?)?.broadcast_add(&shift)?;
        let traj = apply_refine_head(&self.reg_head.forward(&q)?, &pts)?;
        let scores = (self.score_head.forward(&q)?.squeeze(D::Minus1)? + &ctx.proposal_scores)?;
        Ok(Candidates { traj, scores })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;
    use diffrefiner::config::NUM_SEM_CLASSES;

    #[test]
    fn regions_follow_the_mask_and_break_ties_by_index() {
        // Background everywhere except: road in F_bev cell (3, 5), centerline in
        // cell (10, 2) (half of its 4×4 block), vehicle in cell (0, 15).
        let mut v = vec![0f32; NUM_SEM_CLASSES * SEG_H * SEG_W];
        let set =
            |v: &mut Vec<f32>, c: usize, r: usize, q: usize| v[(c * SEG_H + r) * SEG_W + q] = 20.0;
        for r in 0..SEG_H {
            for q in 0..SEG_W {
                set(&mut v, 0, r, q);
            }
        }
        for r in 12..16 {
            for q in 20..24 {
                v[r * SEG_W + q] = 0.0;
                set(&mut v, 1, r, q);
            }
        }
        for r in 40..42 {
            for q in 8..12 {
                v[r * SEG_W + q] = 0.0;
                set(&mut v, 3, r, q);
            }
        }
        for r in 0..4 {
            for q in 60..64 {
                v[r * SEG_W + q] = 0.0;
                set(&mut v, 5, r, q);
            }
        }
        let logits = Tensor::from_vec(v, (1, NUM_SEM_CLASSES, SEG_H, SEG_W), &Device::Cpu).unwrap();
        let d = select_regions(&region_mask(&logits, &[1, 3]).unwrap()).unwrap();
        assert_eq!(d[0].len(), FGSIM_REGIONS);
        assert_eq!(&d[0][..2], &[3 * 16 + 5, 10 * 16 + 2]);
        // The rest are equal-probability cells: ascending index, skipping the two.
        let rest: Vec<usize> = (0..FBEV_TOKENS)
            .filter(|&i| i != 53 && i != 162)
            .take(FGSIM_REGIONS - 2)
            .collect();
        assert_eq!(&d[0][2..], rest.as_slice());
        let am = region_mask(&logits, &[5, 6]).unwrap();
        let a = select_regions(&am).unwrap();
        assert_eq!(a[0][0], 15);
        // Gathering picks those token rows.
        let tokens = Tensor::arange(0f32, (FBEV_TOKENS * 2) as f32, &Device::Cpu)
            .unwrap()
            .reshape((1, FBEV_TOKENS, 2))
            .unwrap();
        let g = gather_tokens(&tokens, &a)
            .unwrap()
            .to_vec3::<f32>()
            .unwrap();
        assert_eq!(g[0][0], vec![30.0, 31.0]);
        // F_R = M ⊙ F_bev: a constant map sampled at a cell centre gives that
        // cell's mask probability times the constant (vehicle cell ≈ 1,
        // background ≈ 0).
        let f = Tensor::full(3f32, (1, 2, FBEV_H, FBEV_W), &Device::Cpu).unwrap();
        let fr = masked_features(&f, &am).unwrap();
        let m = am.to_vec3::<f32>().unwrap();
        for (r, c) in [(0usize, 15usize), (8, 8)] {
            let v = fr
                .sample_grid(
                    &Tensor::new(&[[r as f32]], &Device::Cpu).unwrap(),
                    &Tensor::new(&[[c as f32]], &Device::Cpu).unwrap(),
                )
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap();
            assert!((v[0] - 3.0 * m[0][r][c]).abs() < 1e-6, "{r},{c}: {v:?}");
        }
        assert!(m[0][0][15] > 0.99 && m[0][8][8] < 0.01);
    }
}
