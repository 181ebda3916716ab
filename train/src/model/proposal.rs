//! Proposal decoder: anchors → queries → cross-attention to the planning token
//! and the agent tokens → FFN → offsets δ (proposal = anchor + δ) and scores.

use super::init::Scope;
use super::layers::{normalise_xy, traj_posenc, Act, AttnBlock, FfnBlock, Linear, Mlp};
use candle_core::{Result, Tensor, D};
use diffrefiner::config::{
    D_MODEL, FFN_DIM, NUM_ANCHORS, NUM_HEADS, PROPOSAL_HEAD_OUT, TRAJ_POSENC_DIM, TRAJ_POSES,
};

/// Bound of the initial offset-head weights: proposals start ≈ the anchors.
pub const OFFSET_HEAD_INIT: f32 = 0.01;

/// The proposal decoder. Parameter names under `proposal.`.
#[derive(Clone)]
pub struct ProposalDecoder {
    pub anchor_enc: Mlp,
    pub cross_attn: AttnBlock,
    pub ffn: FfnBlock,
    pub reg_head: Mlp,
    pub score_head: Linear,
}

/// Trajectories [B, K, 8, 3] and score logits [B, K] of one stage.
#[derive(Clone)]
pub struct Candidates {
    pub traj: Tensor,
    pub scores: Tensor,
}

/// Shared head: offsets on `base_xy` [B, K, 8, 2] (metres), heading = tanh·π.
pub fn apply_reg_head(reg: &Tensor, base_xy: &Tensor) -> Result<Tensor> {
    let (b, k, _) = reg.dims3()?;
    let reg = reg.reshape((b, k, TRAJ_POSES, 3))?;
    let xy = base_xy.broadcast_add(&reg.narrow(D::Minus1, 0, 2)?)?;
    let heading = (reg.narrow(D::Minus1, 2, 1)?.tanh()? * core::f64::consts::PI)?;
    Tensor::cat(&[xy, heading], D::Minus1)
}

impl ProposalDecoder {
    pub fn new(s: &Scope) -> Result<Self> {
        let s = s.pp("proposal");
        Ok(Self {
            anchor_enc: Mlp::new(
                &s,
                "anchor_encoder",
                TRAJ_POSENC_DIM,
                D_MODEL,
                D_MODEL,
                Act::Relu,
            )?,
            cross_attn: AttnBlock::new(&s, "cross_attn", D_MODEL, NUM_HEADS)?,
            ffn: FfnBlock::new(&s, "ffn", D_MODEL, FFN_DIM)?,
            reg_head: Mlp::small_out(
                &s,
                "reg_head",
                D_MODEL,
                D_MODEL,
                PROPOSAL_HEAD_OUT,
                OFFSET_HEAD_INIT,
            )?,
            score_head: Linear::new(&s, "score_head", D_MODEL, 1)?,
        })
    }

    /// `anchors` [K, 8, 2] metres; `planning_token` [B, D]; `agent_tokens` [B, Q, D].
    pub fn forward(
        &self,
        anchors: &Tensor,
        planning_token: &Tensor,
        agent_tokens: &Tensor,
    ) -> Result<Candidates> {
        let b = planning_token.dim(0)?;
        let k = anchors.dim(0)?;
        if k != NUM_ANCHORS {
            candle_core::bail!("expected {NUM_ANCHORS} anchors, got {k}");
        }
        let enc = self
            .anchor_enc
            .forward(&traj_posenc(&normalise_xy(anchors)?)?)?; // [K, D]
        let plan = planning_token.unsqueeze(1)?; // [B, 1, D]
                                                 // The planning token is also added to every query, so each proposal is
                                                 // conditioned on the command / ego state even before attention.
        let q = enc.unsqueeze(0)?.broadcast_add(&plan)?;
        let keys = Tensor::cat(&[&plan, agent_tokens], 1)?;
        let q = self.cross_attn.forward(&q, &keys, &keys)?;
        let q = self.ffn.forward(&q)?;
        let base = anchors.unsqueeze(0)?.broadcast_as((b, k, TRAJ_POSES, 2))?;
        let traj = apply_reg_head(&self.reg_head.forward(&q)?, &base)?;
        let scores = self.score_head.forward(&q)?.squeeze(D::Minus1)?;
        Ok(Candidates { traj, scores })
    }
}
