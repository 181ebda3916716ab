//! Perception: BEV encoder → F_bev, semantic head, ego-status encoder,
//! transformer decoder over agent queries + the planning token, detection head.

use super::init::{InitKind, Scope};
use super::layers::{AttnBlock, FfnBlock, Linear, Mlp};
use candle_core::{Result, Tensor, D};
use diffrefiner::config::{
    AGENT_BOX_LEN, AGENT_XY_RANGE, D_MODEL, EGO_FEATURE_SCALE, EGO_STATUS_LEN, ENC_CHANNELS, FBEV_TOKENS,
    FFN_DIM, NUM_AGENT_CLASSES, NUM_AGENT_QUERIES, NUM_HEADS, NUM_SEM_CLASSES, PERCEPTION_LAYERS,
    RASTER_CHANNELS,
};

/// 3×3 convolution, padding 1.
#[derive(Clone)]
pub struct Conv3 {
    pub weight: Tensor,
    pub bias: Tensor,
    pub stride: usize,
}

impl Conv3 {
    fn new(s: &Scope, name: &str, c_in: usize, c_out: usize, stride: usize) -> Result<Self> {
        let s = s.pp(name);
        Ok(Self {
            weight: s.param("weight", &[c_out, c_in, 3, 3], InitKind::Kaiming { fan_in: c_in * 9 })?,
            bias: s.param("bias", &[c_out], InitKind::Const(0.0))?,
            stride,
        })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        x.conv2d(&self.weight, 1, self.stride, 1, 1)?.broadcast_add(&self.bias.reshape((1, (), 1, 1))?)
    }
}

/// 1×1 convolution = a linear map over channels.
fn conv1x1(lin: &Linear, x: &Tensor) -> Result<Tensor> {
    let (b, c, h, w) = x.dims4()?;
    let y = lin.forward(&x.permute((0, 2, 3, 1))?.reshape((b, h * w, c))?)?;
    y.reshape((b, h, w, ()))?.permute((0, 3, 1, 2))?.contiguous()
}

/// Nearest-neighbour upsampling by an integer factor (broadcast + reshape, so
/// autograd is trivially exact).
fn upsample(x: &Tensor, k: usize) -> Result<Tensor> {
    let (b, c, h, w) = x.dims4()?;
    x.reshape((b, c, h, 1, w, 1))?.broadcast_as((b, c, h, k, w, k))?.reshape((b, c, h * k, w * k))
}

/// One post-norm transformer decoder layer: self-attention, cross-attention to
/// the F_bev tokens (keys carry the positional embedding), FFN.
#[derive(Clone)]
pub struct DecoderLayer {
    pub self_attn: AttnBlock,
    pub cross_attn: AttnBlock,
    pub ffn: FfnBlock,
}

/// Outputs of the perception stage.
#[derive(Clone)]
pub struct PerceptionOut {
    /// F_bev [B, D, 16, 16].
    pub f_bev: Tensor,
    /// F_bev as tokens [B, 256, D] (row-major cells).
    pub bev_tokens: Tensor,
    /// Semantic logits [B, 7, 64, 64].
    pub seg_logits: Tensor,
    /// Agent tokens [B, NUM_AGENT_QUERIES, D].
    pub agent_tokens: Tensor,
    /// The planning (ego) token [B, D].
    pub planning_token: Tensor,
    /// Boxes [B, Q, 5]: x, y (tanh·32), heading (tanh·π), length, width.
    pub agent_boxes: Tensor,
    /// Class logits [B, Q, NUM_AGENT_CLASSES] (independent sigmoids; all low = no agent).
    pub agent_logits: Tensor,
}

/// The perception stage. Parameter names under `perception.`.
#[derive(Clone)]
pub struct Perception {
    pub convs: Vec<Conv3>,
    pub seg_fbev: Linear,
    pub seg_s32: Linear,
    pub seg_s64: Linear,
    pub ego_enc: Linear,
    /// Learned positional embedding of the F_bev cells [256, D] (also the FGSIM region embedding).
    pub bev_pos: Tensor,
    /// Agent queries then the planning query [Q + 1, D].
    pub queries: Tensor,
    pub layers: Vec<DecoderLayer>,
    pub det_head: Mlp,
}

impl Perception {
    pub fn new(s: &Scope) -> Result<Self> {
        let s = s.pp("perception");
        let e = s.pp("encoder");
        let mut convs = Vec::new();
        let mut c_in = RASTER_CHANNELS;
        for (i, &c) in ENC_CHANNELS.iter().enumerate() {
            let stride = if i < 3 { 2 } else { 1 };
            convs.push(Conv3::new(&e, &format!("conv{}", i + 1), c_in, c, stride)?);
            c_in = c;
        }
        let sg = s.pp("seg");
        let emb = InitKind::Uniform(0.1);
        let mut layers = Vec::new();
        for i in 0..PERCEPTION_LAYERS {
            let l = s.pp(&format!("decoder.layer{i}"));
            layers.push(DecoderLayer {
                self_attn: AttnBlock::new(&l, "self_attn", D_MODEL, NUM_HEADS)?,
                cross_attn: AttnBlock::new(&l, "cross_attn", D_MODEL, NUM_HEADS)?,
                ffn: FfnBlock::new(&l, "ffn", D_MODEL, FFN_DIM)?,
            });
        }
        Ok(Self {
            convs,
            seg_fbev: Linear::new(&sg, "fbev", ENC_CHANNELS[3], NUM_SEM_CLASSES)?,
            seg_s32: Linear::new(&sg, "skip32", ENC_CHANNELS[1], NUM_SEM_CLASSES)?,
            seg_s64: Linear::new(&sg, "skip64", ENC_CHANNELS[0], NUM_SEM_CLASSES)?,
            ego_enc: Linear::new(&s, "ego_encoder", EGO_STATUS_LEN, D_MODEL)?,
            bev_pos: s.param("bev_pos", &[FBEV_TOKENS, D_MODEL], emb)?,
            queries: s.param("queries", &[NUM_AGENT_QUERIES + 1, D_MODEL], emb)?,
            layers,
            det_head: Mlp::new(&s, "det_head", D_MODEL, D_MODEL, AGENT_BOX_LEN + NUM_AGENT_CLASSES, super::layers::Act::Relu)?,
        })
    }

    /// `raster` [B, 2, 128, 128] (u8 / 255), `ego` [B, 8] (EgoStatus::features).
    pub fn forward(&self, raster: &Tensor, ego: &Tensor) -> Result<PerceptionOut> {
        let b = raster.dim(0)?;
        let s64 = self.convs[0].forward(raster)?.relu()?;
        let s32 = self.convs[1].forward(&s64)?.relu()?;
        let s16 = self.convs[2].forward(&s32)?.relu()?;
        let f_bev = self.convs[3].forward(&s16)?.relu()?;
        // FPN-style head: 1×1 logits at 16, 32 and 64 cells, upsampled and summed.
        let seg_logits = ((upsample(&conv1x1(&self.seg_fbev, &f_bev)?, 4)?
            + upsample(&conv1x1(&self.seg_s32, &s32)?, 2)?)?
            + conv1x1(&self.seg_s64, &s64)?)?;

        let bev_tokens = f_bev.flatten_from(2)?.transpose(1, 2)?.contiguous()?; // [B, 256, D]
        let keys = bev_tokens.broadcast_add(&self.bev_pos)?;
        let scale = Tensor::new(&EGO_FEATURE_SCALE, ego.device())?;
        let ego_tok = self.ego_enc.forward(&ego.broadcast_mul(&scale)?)?.unsqueeze(1)?; // [B, 1, D]
        let q0 = self.queries.unsqueeze(0)?.broadcast_as((b, NUM_AGENT_QUERIES + 1, D_MODEL))?;
        // The ego encoding is added to the planning query only.
        let ego_pad = Tensor::cat(&[Tensor::zeros((b, NUM_AGENT_QUERIES, D_MODEL), ego.dtype(), ego.device())?, ego_tok], 1)?;
        let mut x = (q0 + ego_pad)?;
        for l in &self.layers {
            x = l.self_attn.forward(&x, &x, &x)?;
            x = l.cross_attn.forward(&x, &keys, &bev_tokens)?;
            x = l.ffn.forward(&x)?;
        }
        let agent_tokens = x.narrow(1, 0, NUM_AGENT_QUERIES)?;
        let planning_token = x.narrow(1, NUM_AGENT_QUERIES, 1)?.squeeze(1)?;
        let det = self.det_head.forward(&agent_tokens)?;
        let xy = (det.narrow(D::Minus1, 0, 2)?.tanh()? * AGENT_XY_RANGE as f64)?;
        let heading = (det.narrow(D::Minus1, 2, 1)?.tanh()? * core::f64::consts::PI)?;
        let lw = det.narrow(D::Minus1, 3, 2)?;
        let agent_boxes = Tensor::cat(&[xy, heading, lw], D::Minus1)?;
        let agent_logits = det.narrow(D::Minus1, AGENT_BOX_LEN, NUM_AGENT_CLASSES)?;
        Ok(PerceptionOut { f_bev, bev_tokens, seg_logits, agent_tokens, planning_token, agent_boxes, agent_logits })
    }
}
