//! Perception: BEV encoder → F_bev, semantic head, ego-status encoder,
//! transformer decoder over agent queries + the planning token, detection head.

use super::init::{InitKind, Scope};
use super::layers::{AttnBlock, FfnBlock, Linear, Mlp};
use candle_core::{Result, Tensor, D};
use diffrefiner::config::{
    AGENT_BOX_LEN, AGENT_XY_RANGE, DECODER_TOKENS, DET_HEAD_OUT, D_MODEL, EGO_FEATURE_SCALE,
    EGO_STATUS_LEN, ENC_CHANNELS, FBEV_TOKENS, FFN_DIM, NUM_AGENT_CLASSES, NUM_AGENT_QUERIES,
    NUM_HEADS, NUM_SEM_CLASSES, PERCEPTION_LAYERS, RASTER_CHANNELS,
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
            weight: s.param(
                "weight",
                &[c_out, c_in, 3, 3],
                InitKind::Kaiming { fan_in: c_in * 9 },
            )?,
            bias: s.param("bias", &[c_out], InitKind::Const(0.0))?,
            stride,
        })
    }

    /// Channels-last convolution `x` [B, H, W, C_in] → [B, Ho, Wo, C_out],
    /// as im2col (an `index_select` gather of the 3×3 patches, zero padding via
    /// an appended zero row) and one matmul. Same result as `conv2d` with
    /// padding 1, but its backward is a scatter-add and a matmul, several
    /// times faster on the CPU than candle's transposed-convolution backward.
    fn forward_nhwc(&self, x: &Tensor) -> Result<Tensor> {
        let (b, h, w, c) = x.dims4()?;
        let c_out = self.weight.dim(0)?;
        let (ho, wo) = ((h - 1) / self.stride + 1, (w - 1) / self.stride + 1);
        let zero_row = (b * h * w) as u32;
        let mut idx = Vec::with_capacity(b * ho * wo * 9);
        for bi in 0..b {
            for r in 0..ho {
                for q in 0..wo {
                    for ky in 0..3 {
                        for kx in 0..3 {
                            let (ir, ic) = (
                                (r * self.stride + ky) as isize - 1,
                                (q * self.stride + kx) as isize - 1,
                            );
                            let inside =
                                ir >= 0 && ic >= 0 && (ir as usize) < h && (ic as usize) < w;
                            idx.push(if inside {
                                (bi * h * w + ir as usize * w + ic as usize) as u32
                            } else {
                                zero_row
                            });
                        }
                    }
                }
            }
        }
        let flat = Tensor::cat(
            &[
                x.reshape((b * h * w, c))?,
                Tensor::zeros((1, c), x.dtype(), x.device())?,
            ],
            0,
        )?;
        let idx = Tensor::from_vec(idx, b * ho * wo * 9, x.device())?;
        let patches = flat.index_select(&idx, 0)?.reshape((b * ho * wo, 9 * c))?; // (ky, kx, c) order
        let wmat = self.weight.permute((0, 2, 3, 1))?.reshape((c_out, 9 * c))?;
        patches
            .matmul(&wmat.t()?)?
            .broadcast_add(&self.bias)?
            .reshape((b, ho, wo, c_out))
    }

    /// Reference NCHW convolution (candle's `conv2d`), for the equivalence test.
    #[cfg(test)]
    pub fn forward_reference(&self, x: &Tensor) -> Result<Tensor> {
        x.conv2d(&self.weight, 1, self.stride, 1, 1)?
            .broadcast_add(&self.bias.reshape((1, (), 1, 1))?)
    }

    /// NCHW wrapper of `Conv3::forward_nhwc`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.forward_nhwc(&x.permute((0, 2, 3, 1))?.contiguous()?)?
            .permute((0, 3, 1, 2))?
            .contiguous()
    }
}

/// Channels-last [B, H, W, C] → NCHW.
fn to_nchw(x: &Tensor) -> Result<Tensor> {
    x.permute((0, 3, 1, 2))?.contiguous()
}

/// Nearest-neighbour upsampling of a channels-last map [B, H, W, C] by an
/// integer factor, as a row gather (its backward is a contiguous scatter-add,
/// much cheaper in candle than reducing a broadcast).
fn upsample_nhwc(x: &Tensor, k: usize) -> Result<Tensor> {
    let (b, h, w, c) = x.dims4()?;
    let (ho, wo) = (h * k, w * k);
    let idx: Vec<u32> = (0..b * ho * wo)
        .map(|i| {
            let (bi, r, q) = (i / (ho * wo), i / wo % ho, i % wo);
            (bi * h * w + (r / k) * w + q / k) as u32
        })
        .collect();
    let idx = Tensor::from_vec(idx, b * ho * wo, x.device())?;
    x.reshape((b * h * w, c))?
        .index_select(&idx, 0)?
        .reshape((b, ho, wo, c))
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
            queries: s.param("queries", &[DECODER_TOKENS, D_MODEL], emb)?,
            layers,
            det_head: Mlp::new(
                &s,
                "det_head",
                D_MODEL,
                D_MODEL,
                DET_HEAD_OUT,
                super::layers::Act::Relu,
            )?,
        })
    }

    /// `raster` [B, 2, 128, 128] (u8 / 255), `ego` [B, 8] (EgoStatus::features).
    pub fn forward(&self, raster: &Tensor, ego: &Tensor) -> Result<PerceptionOut> {
        let b = raster.dim(0)?;
        // The encoder runs channels-last (im2col convolutions).
        let x = raster.permute((0, 2, 3, 1))?.contiguous()?;
        let s64 = self.convs[0].forward_nhwc(&x)?.relu()?;
        let s32 = self.convs[1].forward_nhwc(&s64)?.relu()?;
        let s16 = self.convs[2].forward_nhwc(&s32)?.relu()?;
        let f_last = self.convs[3].forward_nhwc(&s16)?.relu()?;
        let bev_tokens = f_last.reshape((b, FBEV_TOKENS, D_MODEL))?; // row-major cells
        let f_bev = to_nchw(&f_last)?;
        // FPN-style head: 1×1 logits at 16, 32 and 64 cells, upsampled and summed.
        // 1×1 convolutions of channels-last maps are linear maps over channels.
        let seg = ((upsample_nhwc(&self.seg_fbev.forward(&f_last)?, 4)?
            + upsample_nhwc(&self.seg_s32.forward(&s32)?, 2)?)?
            + self.seg_s64.forward(&s64)?)?;
        let seg_logits = to_nchw(&seg)?;

        let keys = bev_tokens.broadcast_add(&self.bev_pos)?;
        let scale = Tensor::new(&EGO_FEATURE_SCALE, ego.device())?;
        let ego_tok = self
            .ego_enc
            .forward(&ego.broadcast_mul(&scale)?)?
            .unsqueeze(1)?; // [B, 1, D]
        let q0 = self
            .queries
            .unsqueeze(0)?
            .broadcast_as((b, DECODER_TOKENS, D_MODEL))?;
        // The ego encoding is added to the planning query only.
        let ego_pad = Tensor::cat(
            &[
                Tensor::zeros((b, NUM_AGENT_QUERIES, D_MODEL), ego.dtype(), ego.device())?,
                ego_tok,
            ],
            1,
        )?;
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
        // Length, width and speed as regressed.
        let lws = det.narrow(D::Minus1, 3, AGENT_BOX_LEN - 3)?;
        let agent_boxes = Tensor::cat(&[xy, heading, lws], D::Minus1)?;
        let agent_logits = det.narrow(D::Minus1, AGENT_BOX_LEN, NUM_AGENT_CLASSES)?;
        Ok(PerceptionOut {
            f_bev,
            bev_tokens,
            seg_logits,
            agent_tokens,
            planning_token,
            agent_boxes,
            agent_logits,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::super::init::ParamInit;
    use super::*;
    use candle_core::{Device, Var};

    #[test]
    fn upsample_repeats_cells() {
        let x = Tensor::arange(0f32, 8.0, &Device::Cpu)
            .unwrap()
            .reshape((1, 2, 2, 2))
            .unwrap();
        let u = upsample_nhwc(&x, 2)
            .unwrap()
            .squeeze(0)
            .unwrap()
            .to_vec3::<f32>()
            .unwrap();
        // Output cell (r, q) holds input cell (r / 2, q / 2), both channels.
        for (r, row) in u.iter().enumerate() {
            for (q, cell) in row.iter().enumerate() {
                let src = ((r / 2) * 2 + q / 2) as f32 * 2.0;
                assert_eq!(cell, &vec![src, src + 1.0]);
            }
        }
        assert_eq!(u.len(), 4);
    }

    /// The im2col convolution equals candle's conv2d, forward and backward.
    #[test]
    fn im2col_conv_matches_conv2d() {
        let init = ParamInit::new(5);
        let s = Scope::root(&init);
        for (i, (c_in, c_out, stride, hw)) in
            [(2usize, 4usize, 2usize, 9usize), (3, 5, 1, 6), (4, 3, 2, 8)]
                .into_iter()
                .enumerate()
        {
            let conv = Conv3::new(&s, &format!("c{i}"), c_in, c_out, stride).unwrap();
            let n = 2 * c_in * hw * hw;
            let v: Vec<f32> = (0..n)
                .map(|k| (k * 7919 % 97) as f32 / 48.0 - 1.0)
                .collect();
            let x =
                Var::from_tensor(&Tensor::from_vec(v, (2, c_in, hw, hw), &Device::Cpu).unwrap())
                    .unwrap();
            let a = conv.forward(x.as_tensor()).unwrap();
            let r = conv.forward_reference(x.as_tensor()).unwrap();
            assert_eq!(a.dims(), r.dims());
            let diff = (&a - &r)
                .unwrap()
                .abs()
                .unwrap()
                .flatten_all()
                .unwrap()
                .max(0)
                .unwrap()
                .to_scalar::<f32>()
                .unwrap();
            assert!(diff < 1e-5, "forward diff {diff}");
            let wts = Tensor::from_vec(
                (0..a.elem_count())
                    .map(|k| (k % 13) as f32 / 13.0)
                    .collect::<Vec<_>>(),
                a.dims(),
                &Device::Cpu,
            )
            .unwrap();
            let ga = (&a * &wts).unwrap().sum_all().unwrap().backward().unwrap();
            let gr = (&r * &wts).unwrap().sum_all().unwrap().backward().unwrap();
            for t in [x.as_tensor(), &conv.weight, &conv.bias] {
                let d = (ga.get(t).unwrap() - gr.get(t).unwrap())
                    .unwrap()
                    .abs()
                    .unwrap()
                    .flatten_all()
                    .unwrap()
                    .max(0)
                    .unwrap()
                    .to_scalar::<f32>()
                    .unwrap();
                assert!(d < 1e-4, "grad diff {d}");
            }
        }
    }
}
