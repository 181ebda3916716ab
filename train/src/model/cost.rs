//! Parameter and MAC counts per stage, computed from the config alone, so
//! the docs can quote exact numbers and the budgets can be asserted.
//!
//! MAC conventions: one multiply-accumulate per weight use in a linear /
//! convolution (biases free), per element of QKᵀ and of attn·V, per channel of
//! a weighted sum (softmax-weighted pooling, gating), and 4 per channel of a
//! bilinear sample (the weighted 4-neighbour sum). Normalisation, softmax,
//! activations, sin/cos encodings, upsampling, additions and the top-R
//! region sort are not MACs (they are counted by the runtime's instruction
//! measurements instead).

use diffrefiner::config::{
    DECODER_TOKENS, DEFORM_POINTS, DET_HEAD_OUT, D_MODEL, EGO_STATUS_LEN, ENC_CHANNELS, FBEV_H,
    FBEV_TOKENS, FBEV_W, FFN_DIM, FGSIM_REGIONS, NUM_AGENT_QUERIES, NUM_ANCHORS, NUM_SEM_CLASSES,
    PERCEPTION_LAYERS, PROPOSAL_HEAD_OUT, RASTER_CHANNELS, RASTER_H, RASTER_W, REFINE_HEAD_OUT,
    REFINE_OFFSET_BASIS, TRAJ_POSENC_DIM, TRAJ_POSES,
};

/// Parameters and MACs of one component.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Cost {
    pub params: usize,
    pub macs: usize,
}

impl core::ops::Add for Cost {
    type Output = Cost;
    fn add(self, o: Cost) -> Cost {
        Cost {
            params: self.params + o.params,
            macs: self.macs + o.macs,
        }
    }
}

/// A linear map applied to `rows` rows.
fn lin(i: usize, o: usize, rows: usize) -> Cost {
    Cost {
        params: i * o + o,
        macs: rows * i * o,
    }
}
fn ln(d: usize) -> Cost {
    Cost {
        params: 2 * d,
        macs: 0,
    }
}
fn macs(m: usize) -> Cost {
    Cost { params: 0, macs: m }
}
fn params(p: usize) -> Cost {
    Cost { params: p, macs: 0 }
}
fn mlp(a: usize, h: usize, c: usize, rows: usize) -> Cost {
    lin(a, h, rows) + lin(h, c, rows)
}
/// Multi-head attention of `nq` queries over `nk` keys (head split is free).
fn mha(nq: usize, nk: usize) -> Cost {
    let d = D_MODEL;
    lin(d, d, nq) + lin(d, d, nk) + lin(d, d, nk) + lin(d, d, nq) + macs(2 * nq * nk * d)
}
fn attn_block(nq: usize, nk: usize) -> Cost {
    mha(nq, nk) + ln(D_MODEL)
}
fn ffn_block(n: usize) -> Cost {
    mlp(D_MODEL, FFN_DIM, D_MODEL, n) + ln(D_MODEL)
}

/// Costs of every stage.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct NetworkCost {
    pub encoder: Cost,
    pub seg_head: Cost,
    pub ego_encoder: Cost,
    pub decoder: Cost,
    pub det_head: Cost,
    pub proposal: Cost,
    /// One refiner pass (= one DDIM step).
    pub refiner_step: Cost,
}

impl NetworkCost {
    /// Parameters of the whole network.
    pub fn params(&self) -> usize {
        self.perception().params + self.proposal.params + self.refiner_step.params
    }

    /// Perception total.
    pub fn perception(&self) -> Cost {
        self.encoder + self.seg_head + self.ego_encoder + self.decoder + self.det_head
    }

    /// MACs of one plan with `steps` DDIM steps.
    pub fn macs(&self, steps: usize) -> usize {
        self.perception().macs + self.proposal.macs + steps * self.refiner_step.macs
    }
}

/// The counts for the configuration in `diffrefiner::config`.
pub fn network_cost() -> NetworkCost {
    let d = D_MODEL;
    let (mut encoder, mut c_in, mut h, mut w) =
        (Cost::default(), RASTER_CHANNELS, RASTER_H, RASTER_W);
    for (i, &c) in ENC_CHANNELS.iter().enumerate() {
        if i < 3 {
            h /= 2;
            w /= 2;
        }
        encoder = encoder
            + Cost {
                params: c * c_in * 9 + c,
                macs: h * w * c * c_in * 9,
            };
        c_in = c;
    }
    debug_assert_eq!((h, w), (FBEV_H, FBEV_W));
    let k = NUM_SEM_CLASSES;
    let seg_head = lin(ENC_CHANNELS[3], k, FBEV_TOKENS)
        + lin(ENC_CHANNELS[1], k, FBEV_TOKENS * 4)
        + lin(ENC_CHANNELS[0], k, FBEV_TOKENS * 16);
    let ego_encoder = lin(EGO_STATUS_LEN, d, 1);
    let n = DECODER_TOKENS;
    let mut decoder = params(FBEV_TOKENS * d + n * d);
    for _ in 0..PERCEPTION_LAYERS {
        decoder = decoder + attn_block(n, n) + attn_block(n, FBEV_TOKENS) + ffn_block(n);
    }
    let det_head = mlp(d, d, DET_HEAD_OUT, NUM_AGENT_QUERIES);

    let kq = NUM_ANCHORS;
    let proposal = mlp(TRAJ_POSENC_DIM, d, d, kq)
        + attn_block(kq, DECODER_TOKENS)
        + ffn_block(kq)
        + mlp(d, d, PROPOSAL_HEAD_OUT, kq)
        + lin(d, 1, kq);

    let np = TRAJ_POSES * DEFORM_POINTS;
    let fgsim = mha(kq, FGSIM_REGIONS)
        + lin(d, np * 2, kq)
        + lin(d, np, kq)
        + macs(kq * np * d * 4 + kq * np * d)
        + lin(d, d, kq)
        + lin(2 * d, d, kq)
        + macs(2 * kq * d)
        + ln(d);
    let refiner_step = mlp(TRAJ_POSENC_DIM, d, d, kq)
        + mlp(d, FFN_DIM, d, 1)
        + lin(d, TRAJ_POSES, kq)
        + macs(kq * TRAJ_POSES * d * 4 + kq * TRAJ_POSES * d)
        + lin(d, d, kq)
        + ln(d)
        + fgsim
        + fgsim
        + attn_block(kq, NUM_AGENT_QUERIES)
        + attn_block(kq, 1)
        + ffn_block(kq)
        + lin(d, 2 * d, 1)
        + macs(kq * d)
        + mlp(d, d, REFINE_HEAD_OUT, kq)
        + macs(kq * 2 * TRAJ_POSES * REFINE_OFFSET_BASIS)
        + mlp(d, d, 1, kq);
    NetworkCost {
        encoder,
        seg_head,
        ego_encoder,
        decoder,
        det_head,
        proposal,
        refiner_step,
    }
}
