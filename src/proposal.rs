//! Proposal decoder (trainer `model/proposal.rs`): sinusoidal encoding of
//! the normalised anchors → MLP → queries (+ planning token);
//! cross-attention to [planning token; agent tokens]; FFN; offsets δ
//! (proposal = anchor + δ, heading = tanh·π) and score logits.

use crate::arena::{carve, carve_points, max};
use crate::backend::points::{attn_points, AttnPoints, FfnPoints};
use crate::backend::{Activation, Backend, Point};
use crate::blocks::{
    attn_tmp, ffn_tmp, load_linear, normalise, times_pi, traj_posenc, AttnBlock, Cx, Ffn, Mlp,
};
use crate::config::{
    DECODER_TOKENS, D_MODEL, NUM_ANCHORS, PROPOSAL_HEAD_OUT, TRAJ_POSENC_DIM, TRAJ_POSES,
};
use crate::error::Error;
use crate::format::{Blob, FormatError};
use crate::kernels::{F32Source, Floats, KernelError};
use crate::perception::{Perceived, TOKENS_POINT};

const CA: AttnPoints = attn_points!(PropCaQ, PropCaK, PropCaV, PropCaAttn, PropCaOut, PropCaNorm);
const FFN: FfnPoints = FfnPoints {
    hidden: Point::PropFfnHidden,
    out: Point::PropFfnOut,
    norm: Point::PropFfnNorm,
};

/// Activation-arena elements: hidden, queries, keys, block temporaries.
pub(crate) const ACT_NEED: usize = 2 * NUM_ANCHORS * D_MODEL
    + DECODER_TOKENS * D_MODEL
    + max(attn_tmp(NUM_ANCHORS, DECODER_TOKENS), ffn_tmp(NUM_ANCHORS));
/// Float-arena elements: anchor points and their encoding, or the heads.
pub(crate) const F_NEED: usize = max(
    NUM_ANCHORS * TRAJ_POSES * 2 + NUM_ANCHORS * TRAJ_POSENC_DIM,
    NUM_ANCHORS * (PROPOSAL_HEAD_OUT + 1),
);

/// Proposal-decoder outputs.
pub(crate) struct Proposed {
    /// `[20][8]` poses (x, y, heading).
    pub traj: [[[f32; 3]; TRAJ_POSES]; NUM_ANCHORS],
    /// Score logits.
    pub scores: [f32; NUM_ANCHORS],
}

/// Proposal-decoder parameters (names under `proposal.`).
pub(crate) struct Proposal<'w, B: Backend<'w>> {
    anchor_enc: Mlp<'w, B>,
    cross_attn: AttnBlock<'w, B>,
    ffn: Ffn<'w, B>,
    reg_head: Mlp<'w, B>,
    score_head: B::Linear,
}

impl<'w, B: Backend<'w>> Proposal<'w, B> {
    // Own frame: inlined, every part's temporaries share the loader's
    // (ffi/tests/api.rs runs dr_init on a 64 KiB thread).
    #[inline(never)]
    pub fn load(blob: &Blob<'w>) -> Result<Self, FormatError> {
        Ok(Self {
            anchor_enc: Mlp::load(
                blob,
                "proposal.anchor_encoder",
                TRAJ_POSENC_DIM,
                D_MODEL,
                D_MODEL,
            )?,
            cross_attn: AttnBlock::load(blob, "proposal.cross_attn")?,
            ffn: Ffn::load(blob, "proposal.ffn")?,
            reg_head: Mlp::load(
                blob,
                "proposal.reg_head",
                D_MODEL,
                D_MODEL,
                PROPOSAL_HEAD_OUT,
            )?,
            score_head: load_linear::<B>(blob, "proposal.score_head", "", D_MODEL, 1)?,
        })
    }

    /// Unit `u` (`0 .. UNITS`) of the proposals from the `anchors` ([20,
    /// 8, 2] metres) and the perception tokens into `out`: the anchor
    /// encoding and keys; the cross-attention block; the FFN block; the
    /// heads. The units' buffers are carved at the same offsets of `act`
    /// and `f` every time (what one leaves there, the next reads).
    #[allow(clippy::too_many_arguments)]
    #[inline(never)]
    pub fn unit(
        &self,
        cx: &mut Cx<'_, 'w, B>,
        u: usize,
        anchors: &Floats<'w>,
        p: &Perceived<B::Act>,
        out: &mut Proposed,
        act: &mut [B::Act],
        f: &mut [f32],
    ) -> Result<(), Error> {
        let (hidden, rest) = carve(act, NUM_ANCHORS * D_MODEL)?;
        let (q, rest) = carve(rest, NUM_ANCHORS * D_MODEL)?;
        let (keys, tmp) = carve(rest, DECODER_TOKENS * D_MODEL)?;
        match u {
            0 => {
                // Anchor points → normalised → sinusoidal encoding → MLP.
                let (xy, rest) = carve_points(f, NUM_ANCHORS * TRAJ_POSES)?;
                let (enc, _) = carve(rest, NUM_ANCHORS * TRAJ_POSENC_DIM)?;
                for (i, p) in xy.iter_mut().enumerate() {
                    anchors.decode(i * 2, p)?;
                    *p = normalise(*p);
                }
                traj_posenc(xy, enc)?;
                let m = &self.anchor_enc;
                cx.linear_from_f32(
                    &m.fc1,
                    enc,
                    Point::AnchorPosenc,
                    hidden,
                    Point::AnchorHidden,
                    Activation::Relu,
                )?;
                cx.linear(
                    &m.fc2,
                    hidden,
                    Point::AnchorHidden,
                    q,
                    Point::AnchorEnc,
                    Activation::None,
                )?;
                // The planning token is added to every query (conditioning on the
                // command / ego state before attention) and is the first key.
                cx.add(
                    q,
                    Point::AnchorEnc,
                    &p.planning_token,
                    TOKENS_POINT,
                    Point::PropQuery,
                )?;
                let (k_plan, k_agents) = keys.split_at_mut(D_MODEL);
                cx.copy(&p.planning_token, TOKENS_POINT, k_plan, Point::PropKeys)?;
                cx.copy(&p.agent_tokens, TOKENS_POINT, k_agents, Point::PropKeys)
            }
            1 => self.cross_attn.forward(
                cx,
                &CA,
                q,
                Point::PropQuery,
                keys,
                Point::PropKeys,
                keys,
                Point::PropKeys,
                tmp,
            ),
            2 => self.ffn.forward(cx, &FFN, q, CA.norm, tmp),
            3 => self.heads(cx, anchors, out, hidden, q, f),
            _ => Err(KernelError::BadShape.into()),
        }
    }

    /// The heads (anchors are re-read: the float arena is reused).
    #[inline(never)]
    fn heads(
        &self,
        cx: &mut Cx<'_, 'w, B>,
        anchors: &Floats<'w>,
        out: &mut Proposed,
        hidden: &mut [B::Act],
        q: &[B::Act],
        f: &mut [f32],
    ) -> Result<(), Error> {
        let (reg, rest) = carve(f, NUM_ANCHORS * PROPOSAL_HEAD_OUT)?;
        let (scores, _) = carve(rest, NUM_ANCHORS)?;
        let h = &self.reg_head;
        cx.linear(
            &h.fc1,
            q,
            FFN.norm,
            hidden,
            Point::PropRegHidden,
            Activation::Relu,
        )?;
        cx.linear_to_f32(&h.fc2, hidden, Point::PropRegHidden, reg, Point::PropRegOut)?;
        cx.linear_to_f32(&self.score_head, q, FFN.norm, scores, Point::PropScore)?;
        let mut a = [0.0f32; 2];
        for (k, (traj, r)) in out
            .traj
            .iter_mut()
            .zip(reg.chunks_exact(PROPOSAL_HEAD_OUT))
            .enumerate()
        {
            for (i, (pose, d)) in traj.iter_mut().zip(r.chunks_exact(3)).enumerate() {
                anchors.decode((k * TRAJ_POSES + i) * 2, &mut a)?;
                let (dx, dy, dh) = match d {
                    [dx, dy, dh] => (*dx, *dy, *dh),
                    _ => (0.0, 0.0, 0.0),
                };
                *pose = [a[0] + dx, a[1] + dy, times_pi(libm::tanhf(dh))];
            }
        }
        out.scores.copy_from_slice(scores);
        Ok(())
    }
}

/// Units of work of the proposal stage (a constant).
pub(crate) const UNITS: usize = 4;
