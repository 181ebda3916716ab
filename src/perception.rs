//! Perception (trainer `model/perception.rs`): BEV encoder → F_bev; the
//! semantic head (consumed row by row: argmax map and the two FGSIM mask
//! poolings, never stored whole); the top-32 region selection; ego encoder;
//! transformer decoder over the agent queries + planning token; detection
//! head. Outputs stay in the workspace for the proposal and refiner stages.

use crate::arena::carve;
use crate::arena::max;
use crate::backend::points::{attn_points, AttnPoints, FfnPoints};
use crate::backend::{Activation, Backend, Point};
use crate::blocks::{attn_tmp, ffn_tmp, load_linear, AttnBlock, Cx, Ffn, Mlp};
use crate::config::{
    AGENT_BOX_LEN, AGENT_XY_RANGE, DECODER_TOKENS, DET_HEAD_OUT, D_MODEL, EGO_FEATURE_SCALE,
    EGO_STATUS_LEN, ENC_CHANNELS, FBEV_H, FBEV_TOKENS, FBEV_W, FGSIM_AGENT_CLASSES,
    FGSIM_DRIVABLE_CLASSES, FGSIM_REGIONS, NUM_AGENT_CLASSES, NUM_AGENT_QUERIES, NUM_SEM_CLASSES,
    PERCEPTION_LAYERS, RASTER_CHANNELS, RASTER_H, RASTER_LEN, RASTER_W, SEG_H, SEG_W,
};
use crate::error::Error;
use crate::format::join;
use crate::format::{Blob, FormatError};
use crate::kernels::{softmax_cols, Conv2dShape, KernelError, MapShape};

/// The encoder's feature maps (CHW): channels and side of each conv output.
const S64: MapShape = MapShape {
    c: ENC_CHANNELS[0],
    h: RASTER_H / 2,
    w: RASTER_W / 2,
};
const S32: MapShape = MapShape {
    c: ENC_CHANNELS[1],
    h: RASTER_H / 4,
    w: RASTER_W / 4,
};
const S16: MapShape = MapShape {
    c: ENC_CHANNELS[2],
    h: FBEV_H,
    w: FBEV_W,
};
/// F_bev.
pub(crate) const FBEV: MapShape = MapShape {
    c: D_MODEL,
    h: FBEV_H,
    w: FBEV_W,
};
const fn len(m: MapShape) -> usize {
    m.c * m.h * m.w
}

// The seg head sums 1×1 logits at the 16, 32 and 64 grids (nearest
// upsampling by 4 and 2): the 64-cell map must be the first encoder map.
const _: () = assert!(S64.h == SEG_H && S64.w == SEG_W && 2 * S32.h == SEG_H);
const _: () = assert!(FBEV_H * 4 == SEG_H && FBEV_W * 4 == SEG_W);

/// Activation-arena elements of the encoder: s64, then raster / s32, then s16.
const ENC_ACT: usize = len(S64) + RASTER_LEN + len(S16);
// s32 reuses the raster's buffer.
const _: () = assert!(RASTER_LEN == len(S32));
/// Activation-arena elements of the decoder.
const DEC_ACT: usize = 2 * FBEV_TOKENS * D_MODEL
    + D_MODEL
    + DECODER_TOKENS * D_MODEL
    + max3(
        attn_tmp(DECODER_TOKENS, DECODER_TOKENS),
        attn_tmp(DECODER_TOKENS, FBEV_TOKENS),
        ffn_tmp(DECODER_TOKENS) + NUM_AGENT_QUERIES * D_MODEL,
    );
/// Activation-arena elements perception needs.
pub(crate) const ACT_NEED: usize = max(ENC_ACT, DEC_ACT);
/// Float-arena elements: logits at 16 and 32 cells, one 64-cell row of
/// logits, two pooled masks; or the detection head output.
pub(crate) const F_NEED: usize = max(
    NUM_SEM_CLASSES * (FBEV_TOKENS + S32.h * S32.w + SEG_W) + 2 * FBEV_TOKENS,
    NUM_AGENT_QUERIES * DET_HEAD_OUT + EGO_STATUS_LEN,
);

const fn max3(a: usize, b: usize, c: usize) -> usize {
    max(a, max(b, c))
}

/// Perception outputs that later stages (and callers) read.
pub(crate) struct Perceived<A> {
    /// F_bev `[D][16][16]`.
    pub(crate) f_bev: [A; D_MODEL * FBEV_TOKENS],
    /// Agent tokens `[16][D]`.
    pub(crate) agent_tokens: [A; NUM_AGENT_QUERIES * D_MODEL],
    /// The planning token `[D]`.
    pub(crate) planning_token: [A; D_MODEL],
    /// FGSIM regions (drivable, agents): selected F_bev tokens `[32][D]`.
    pub(crate) regions: [[A; FGSIM_REGIONS * D_MODEL]; 2],
    /// The same plus their positional embedding (attention keys).
    pub(crate) region_keys: [[A; FGSIM_REGIONS * D_MODEL]; 2],
    /// Selected F_bev cells (row-major index), descending mask probability.
    pub(crate) region_idx: [[u16; FGSIM_REGIONS]; 2],
    /// The pooled FGSIM masks M per F_bev cell (row-major): F_R = M ⊙ F_bev.
    pub(crate) region_mask: [[f32; FBEV_TOKENS]; 2],
    /// Semantic class per 64×64 cell (argmax, first on ties).
    pub(crate) seg_argmax: [u8; SEG_H * SEG_W],
    /// Detection boxes: x, y, heading, length, width.
    pub(crate) agent_boxes: [[f32; AGENT_BOX_LEN]; NUM_AGENT_QUERIES],
    /// Detection class logits.
    pub(crate) agent_logits: [[f32; NUM_AGENT_CLASSES]; NUM_AGENT_QUERIES],
    /// The ego features of the perception in progress
    /// (`EgoStatus::features`), kept from [`Perception::begin`] for the
    /// decoder's unit.
    pub(crate) ego_features: [f32; EGO_STATUS_LEN],
}

/// Output rows per band of each encoder convolution (one unit of work of
/// the time-sliced plan each; docs/EMBEDDED.md has the instructions per
/// unit on the Cortex-M7).
pub(crate) const CONV_BAND_ROWS: [usize; 4] = [8, 4, 2, 1];
/// Output heights of the encoder convolutions.
const CONV_OH: [usize; 4] = [S64.h, S32.h, S16.h, FBEV.h];
/// Rows of the 64-cell seg head per unit.
pub(crate) const SEG64_BAND_ROWS: usize = 16;
/// F_bev tokens per unit of a decoder layer's cross-attention key and
/// value projections.
pub(crate) const KV_BAND_ROWS: usize = 64;
/// Decoder queries per unit of a cross-attention's heads.
pub(crate) const Q_BAND_ROWS: usize = 6;

const fn bands(n: usize, per: usize) -> usize {
    n.div_ceil(per)
}
const CONV_UNITS: usize = bands(CONV_OH[0], CONV_BAND_ROWS[0])
    + bands(CONV_OH[1], CONV_BAND_ROWS[1])
    + bands(CONV_OH[2], CONV_BAND_ROWS[2])
    + bands(CONV_OH[3], CONV_BAND_ROWS[3]);
const KV_UNITS: usize = bands(FBEV_TOKENS, KV_BAND_ROWS);
const Q_UNITS: usize = bands(DECODER_TOKENS, Q_BAND_ROWS);
/// Units of one decoder layer: self-attention, the K/V bands, the heads'
/// query bands, the output projection + norm, the FFN.
const LAYER_UNITS: usize = 1 + KV_UNITS + Q_UNITS + 1 + 1;
/// Units of work of the perception stage (a constant: no input changes
/// it): the encoder's bands, the two coarse seg heads, the 64-cell seg
/// head's bands, the region selection, the decoder's input, its layers,
/// the detection head and region gathering.
pub(crate) const UNITS: usize =
    CONV_UNITS + 2 + bands(SEG_H, SEG64_BAND_ROWS) + 1 + 1 + PERCEPTION_LAYERS * LAYER_UNITS + 1;

/// One unit of work of the perception stage (`[u8]` fields: layer and
/// band indices).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Unit {
    /// Output rows `band · CONV_BAND_ROWS[layer] ..` of encoder conv `layer`.
    Conv { layer: u8, band: u8 },
    /// The 1×1 seg head on the 32-cell map.
    SegS32,
    /// The 1×1 seg head on F_bev.
    SegFbev,
    /// Rows of the 64-cell seg head (argmax, pooled masks).
    Seg64 { band: u8 },
    /// The masks' means and the top-32 regions.
    Regions,
    /// Tokens, keys, ego encoding, queries.
    DecoderIn,
    /// Decoder layer `layer`'s self-attention block.
    SelfAttn { layer: u8 },
    /// A band of its cross-attention's key and value projections.
    CrossKv { layer: u8, band: u8 },
    /// A band of queries of its cross-attention heads.
    CrossHeads { layer: u8, band: u8 },
    /// Its cross-attention output projection + norm.
    CrossOut { layer: u8 },
    /// Its FFN block.
    Ffn { layer: u8 },
    /// Detection head, token outputs, FGSIM region gathering.
    Heads,
}

/// The perception stage's units in order.
pub(crate) const SCHEDULE: [Unit; UNITS] = {
    let mut s = [Unit::Heads; UNITS];
    let mut n = 0;
    let mut layer = 0;
    while layer < 4 {
        if layer == 2 {
            s[n] = Unit::SegS32;
            n += 1;
        }
        let mut b = 0;
        while b < bands(CONV_OH[layer], CONV_BAND_ROWS[layer]) {
            s[n] = Unit::Conv {
                layer: layer as u8,
                band: b as u8,
            };
            n += 1;
            b += 1;
        }
        layer += 1;
    }
    s[n] = Unit::SegFbev;
    n += 1;
    let mut b = 0;
    while b < bands(SEG_H, SEG64_BAND_ROWS) {
        s[n] = Unit::Seg64 { band: b as u8 };
        n += 1;
        b += 1;
    }
    s[n] = Unit::Regions;
    n += 1;
    s[n] = Unit::DecoderIn;
    n += 1;
    let mut l = 0;
    while l < PERCEPTION_LAYERS {
        let layer = l as u8;
        s[n] = Unit::SelfAttn { layer };
        n += 1;
        let mut b = 0;
        while b < KV_UNITS {
            s[n] = Unit::CrossKv {
                layer,
                band: b as u8,
            };
            n += 1;
            b += 1;
        }
        let mut b = 0;
        while b < Q_UNITS {
            s[n] = Unit::CrossHeads {
                layer,
                band: b as u8,
            };
            n += 1;
            b += 1;
        }
        s[n] = Unit::CrossOut { layer };
        n += 1;
        s[n] = Unit::Ffn { layer };
        n += 1;
        l += 1;
    }
    s[n] = Unit::Heads;
    n += 1;
    assert!(n == UNITS);
    s
};

/// Rows `band · per ..` (at most `n`) as `[start, end]`.
pub(crate) const fn band_rows(band: usize, per: usize, n: usize) -> [usize; 2] {
    let a = band * per;
    let b = a + per;
    let a = if a < n { a } else { n };
    [a, if b < n { b } else { n }]
}

/// One transformer decoder layer: self-attention, cross-attention to the
/// F_bev tokens, FFN (all post-norm).
pub(crate) struct DecoderLayer<'w, B: Backend<'w>> {
    self_attn: AttnBlock<'w, B>,
    cross_attn: AttnBlock<'w, B>,
    ffn: Ffn<'w, B>,
}

/// Points of one decoder layer.
struct LayerPoints {
    sa: AttnPoints,
    ca: AttnPoints,
    ffn: FfnPoints,
}

const LAYER_PREFIX: [&str; PERCEPTION_LAYERS] =
    ["perception.decoder.layer0", "perception.decoder.layer1"];
const LAYER_POINTS: [LayerPoints; PERCEPTION_LAYERS] = [
    LayerPoints {
        sa: attn_points!(L0SaQ, L0SaK, L0SaV, L0SaAttn, L0SaOut, L0SaNorm),
        ca: attn_points!(L0CaQ, L0CaK, L0CaV, L0CaAttn, L0CaOut, L0CaNorm),
        ffn: FfnPoints {
            hidden: Point::L0FfnHidden,
            out: Point::L0FfnOut,
            norm: Point::L0FfnNorm,
        },
    },
    LayerPoints {
        sa: attn_points!(L1SaQ, L1SaK, L1SaV, L1SaAttn, L1SaOut, L1SaNorm),
        ca: attn_points!(L1CaQ, L1CaK, L1CaV, L1CaAttn, L1CaOut, L1CaNorm),
        ffn: FfnPoints {
            hidden: Point::L1FfnHidden,
            out: Point::L1FfnOut,
            norm: Point::L1FfnNorm,
        },
    },
];
/// The decoder's output point (agent and planning tokens).
pub(crate) const TOKENS_POINT: Point = LAYER_POINTS[PERCEPTION_LAYERS - 1].ffn.norm;

const CONV_NAMES: [&str; 4] = [
    "perception.encoder.conv1",
    "perception.encoder.conv2",
    "perception.encoder.conv3",
    "perception.encoder.conv4",
];
const CONV_POINTS: [Point; 4] = [Point::Enc1, Point::Enc2, Point::Enc3, Point::Enc4];
/// F_bev's point (its tokens and the FGSIM regions share it).
pub(crate) const FBEV_POINT: Point = Point::Enc4;

/// Perception parameters (names under `perception.`).
pub(crate) struct Perception<'w, B: Backend<'w>> {
    convs: [B::Linear; 4],
    seg_fbev: B::Linear,
    seg_s32: B::Linear,
    seg_s64: B::Linear,
    ego_enc: B::Linear,
    /// Positional embedding of the F_bev cells `[256, D]` (also the FGSIM
    /// region embedding).
    pub bev_pos: B::Table,
    queries: B::Table,
    layers: [DecoderLayer<'w, B>; PERCEPTION_LAYERS],
    det_head: Mlp<'w, B>,
}

impl<'w, B: Backend<'w>> Perception<'w, B> {
    // Own frame: inlined, every part's temporaries share the loader's
    // (ffi/tests/api.rs runs dr_init on a 64 KiB thread).
    #[inline(never)]
    pub fn load(blob: &Blob<'w>) -> Result<Self, FormatError> {
        let conv = |i: usize| {
            let c_in = if i == 0 {
                RASTER_CHANNELS
            } else {
                ENC_CHANNELS[i - 1]
            };
            B::load_linear(blob, CONV_NAMES[i], &[ENC_CHANNELS[i], c_in, 3, 3])
        };
        let layer = |i: usize| -> Result<DecoderLayer<'w, B>, FormatError> {
            let p = LAYER_PREFIX[i];
            Ok(DecoderLayer {
                self_attn: AttnBlock::load(blob, join(&[p, ".self_attn"]).as_str())?,
                cross_attn: AttnBlock::load(blob, join(&[p, ".cross_attn"]).as_str())?,
                ffn: Ffn::load(blob, join(&[p, ".ffn"]).as_str())?,
            })
        };
        let seg = |s, c_in| load_linear::<B>(blob, "perception.seg.", s, c_in, NUM_SEM_CLASSES);
        Ok(Self {
            convs: [conv(0)?, conv(1)?, conv(2)?, conv(3)?],
            seg_fbev: seg("fbev", ENC_CHANNELS[3])?,
            seg_s32: seg("skip32", ENC_CHANNELS[1])?,
            seg_s64: seg("skip64", ENC_CHANNELS[0])?,
            ego_enc: load_linear::<B>(blob, "perception.ego_encoder", "", EGO_STATUS_LEN, D_MODEL)?,
            bev_pos: B::load_table(blob, "perception.bev_pos", FBEV_TOKENS, D_MODEL)?,
            queries: B::load_table(blob, "perception.queries", DECODER_TOKENS, D_MODEL)?,
            layers: [layer(0)?, layer(1)?],
            det_head: Mlp::load(blob, "perception.det_head", D_MODEL, D_MODEL, DET_HEAD_OUT)?,
        })
    }

    /// Starts a perception on `raster` and the ego `features`
    /// (`EgoStatus::features`): the raster as the network input into the
    /// activation arena, the features into `out`. Then [`Self::unit`]
    /// `0 .. UNITS` in order write every output into `out`; `act` and `f`
    /// are the workspace arenas, whose buffers every unit carves at the
    /// same offsets (what one unit leaves there, the next one reads).
    pub fn begin(
        &self,
        cx: &mut Cx<'_, 'w, B>,
        raster: &[u8],
        features: &[f32; EGO_STATUS_LEN],
        out: &mut Perceived<B::Act>,
        act: &mut [B::Act],
    ) -> Result<(), Error> {
        let (_, rest) = carve(act, len(S64))?;
        let (x32, _) = carve(rest, RASTER_LEN)?;
        cx.b.raster(raster, x32, cx.p(Point::Raster))?;
        out.ego_features = *features;
        Ok(())
    }

    /// Unit `u` of [`SCHEDULE`] (`KernelError::BadShape` past its end).
    // Not inlined, nor are the larger units: one unit's temporaries on the
    // stack at a time (the Cortex-M7 stack budget).
    #[inline(never)]
    pub fn unit(
        &self,
        cx: &mut Cx<'_, 'w, B>,
        u: usize,
        out: &mut Perceived<B::Act>,
        act: &mut [B::Act],
        f: &mut [f32],
    ) -> Result<(), Error> {
        match SCHEDULE.get(u).copied().ok_or(KernelError::BadShape)? {
            Unit::Conv { layer, band } => self.conv_band(cx, layer.into(), band.into(), out, act),
            Unit::SegS32 => {
                let (_, rest) = carve(act, len(S64))?;
                let (s32, _) = carve(rest, RASTER_LEN)?;
                let (_, rest) = carve(f, NUM_SEM_CLASSES * FBEV_TOKENS)?;
                let (a32, _) = carve(rest, NUM_SEM_CLASSES * S32.h * S32.w)?;
                self.seg_rows(cx, &self.seg_s32, S32, s32, CONV_POINTS[1], a32)
            }
            Unit::SegFbev => {
                let (a16, _) = carve(f, NUM_SEM_CLASSES * FBEV_TOKENS)?;
                self.seg_rows(cx, &self.seg_fbev, FBEV, &out.f_bev, FBEV_POINT, a16)
            }
            Unit::Seg64 { band } => self.seg64_band(cx, band.into(), out, act, f),
            Unit::Regions => {
                let (_, rest) = carve(f, NUM_SEM_CLASSES * (FBEV_TOKENS + S32.h * S32.w + SEG_W))?;
                let (pooled, _) = carve(rest, 2 * FBEV_TOKENS)?;
                let (pool_d, pool_a) = pooled.split_at_mut(FBEV_TOKENS);
                let masks = out.region_idx.iter_mut().zip(out.region_mask.iter_mut());
                for ((idx, keep), pool) in masks.zip([&mut *pool_d, &mut *pool_a]) {
                    // … then the mean over the cell's 4 rows.
                    pool.iter_mut().for_each(|p| *p *= 0.25);
                    select_regions(pool, idx);
                    keep.iter_mut().zip(pool.iter()).for_each(|(k, &p)| *k = p);
                }
                Ok(())
            }
            Unit::DecoderIn => self.decoder_in(cx, out, act, f),
            Unit::SelfAttn { layer } => {
                let (l, pts) = self.layer(layer)?;
                let (_, x, tmp) = decoder_buffers(act)?;
                let xp = match usize::from(layer).checked_sub(1) {
                    Some(prev) => LAYER_POINTS
                        .get(prev)
                        .map_or(Point::Queries, |p| p.ffn.norm),
                    None => Point::Queries,
                };
                l.self_attn.forward_self(cx, &pts.sa, x, xp, tmp)
            }
            Unit::CrossKv { layer, band } => {
                let (l, pts) = self.layer(layer)?;
                let ([tokens, keys, _], _, tmp) = decoder_buffers(act)?;
                let (k, rest) = carve(tmp, FBEV_TOKENS * D_MODEL)?;
                let (v, _) = carve(rest, FBEV_TOKENS * D_MODEL)?;
                let [r0, r1] = band_rows(band.into(), KV_BAND_ROWS, FBEV_TOKENS);
                let rows = r0 * D_MODEL..r1 * D_MODEL;
                let (Some(keys), Some(tokens), Some(k), Some(v)) = (
                    keys.get(rows.clone()),
                    tokens.get(rows.clone()),
                    k.get_mut(rows.clone()),
                    v.get_mut(rows),
                ) else {
                    return Err(KernelError::InputLen.into());
                };
                l.cross_attn.attn.project_kv(
                    cx,
                    &pts.ca,
                    keys,
                    Point::BevKeys,
                    tokens,
                    FBEV_POINT,
                    k,
                    v,
                )
            }
            Unit::CrossHeads { layer, band } => {
                let (l, pts) = self.layer(layer)?;
                let (_, x, tmp) = decoder_buffers(act)?;
                let (k, rest) = carve(tmp, FBEV_TOKENS * D_MODEL)?;
                let (v, rest) = carve(rest, FBEV_TOKENS * D_MODEL)?;
                let (a, rest) = carve(rest, x.len())?;
                let rows = band_rows(band.into(), Q_BAND_ROWS, DECODER_TOKENS);
                l.cross_attn
                    .attn
                    .heads_band(cx, &pts.ca, x, pts.sa.norm, k, v, a, rest, rows)
            }
            Unit::CrossOut { layer } => {
                let (l, pts) = self.layer(layer)?;
                let (_, x, tmp) = decoder_buffers(act)?;
                let (_, rest) = carve(tmp, 2 * FBEV_TOKENS * D_MODEL)?;
                let (a, _) = carve(rest, x.len())?;
                let xp = pts.sa.norm;
                l.cross_attn.out(cx, &pts.ca, x, xp, a)
            }
            Unit::Ffn { layer } => {
                let (l, pts) = self.layer(layer)?;
                let (_, x, tmp) = decoder_buffers(act)?;
                l.ffn.forward(cx, &pts.ffn, x, pts.ca.norm, tmp)
            }
            Unit::Heads => self.heads(cx, out, act, f),
        }
    }

    /// Decoder layer `i` and its points.
    fn layer(&self, i: u8) -> Result<(&DecoderLayer<'w, B>, &'static LayerPoints), Error> {
        let i = usize::from(i);
        match (self.layers.get(i), LAYER_POINTS.get(i)) {
            (Some(l), Some(p)) => Ok((l, p)),
            _ => Err(KernelError::BadShape.into()),
        }
    }

    /// Band `band` of encoder convolution `i` + ReLU.
    #[inline(never)]
    fn conv_band(
        &self,
        cx: &mut Cx<'_, 'w, B>,
        i: usize,
        band: usize,
        out: &mut Perceived<B::Act>,
        act: &mut [B::Act],
    ) -> Result<(), Error> {
        let (s64, rest) = carve(act, len(S64))?;
        let (x32, rest) = carve(rest, RASTER_LEN)?;
        let (s16, _) = carve(rest, len(S16))?;
        let shapes = [
            Conv2dShape::dense(RASTER_CHANNELS, RASTER_H, RASTER_W, S64.c, 3, 2, 1),
            Conv2dShape::dense(S64.c, S64.h, S64.w, S32.c, 3, 2, 1),
            Conv2dShape::dense(S32.c, S32.h, S32.w, S16.c, 3, 2, 1),
            Conv2dShape::dense(S16.c, S16.h, S16.w, FBEV.c, 3, 1, 1),
        ];
        let (per, oh) = match (CONV_BAND_ROWS.get(i), CONV_OH.get(i)) {
            (Some(&p), Some(&h)) => (p, h),
            _ => return Err(KernelError::BadShape.into()),
        };
        let rows = band_rows(band, per, oh);
        // conv1's input is dead once it ran: s32 reuses its buffer.
        match i {
            0 => self.conv(cx, 0, shapes[0], rows, x32, s64, Point::Raster),
            1 => self.conv(cx, 1, shapes[1], rows, s64, x32, CONV_POINTS[0]),
            2 => self.conv(cx, 2, shapes[2], rows, x32, s16, CONV_POINTS[1]),
            _ => self.conv(cx, 3, shapes[3], rows, s16, &mut out.f_bev, CONV_POINTS[2]),
        }
    }

    /// Rows of the 64-cell seg head: logits = (up4(a16) + up2(a32)) + g64
    /// (the trainer's order), then argmax and the pooled FGSIM masks (the
    /// first band zeroes the pooled sums).
    #[inline(never)]
    fn seg64_band(
        &self,
        cx: &mut Cx<'_, 'w, B>,
        band: usize,
        out: &mut Perceived<B::Act>,
        act: &mut [B::Act],
        f: &mut [f32],
    ) -> Result<(), Error> {
        let (s64, _) = carve(act, len(S64))?;
        let (a16, rest) = carve(f, NUM_SEM_CLASSES * FBEV_TOKENS)?;
        let (a32, rest) = carve(rest, NUM_SEM_CLASSES * S32.h * S32.w)?;
        let (g64, rest) = carve(rest, NUM_SEM_CLASSES * SEG_W)?;
        let (pooled, _) = carve(rest, 2 * FBEV_TOKENS)?;
        if band == 0 {
            pooled.iter_mut().for_each(|v| *v = 0.0);
        }
        let (pool_d, pool_a) = pooled.split_at_mut(FBEV_TOKENS);
        let [r0, r1] = band_rows(band, SEG64_BAND_ROWS, SEG_H);
        let rows = out.seg_argmax.chunks_exact_mut(SEG_W).enumerate();
        for (r, arg_row) in rows.skip(r0).take(r1 - r0) {
            let (xp, sp) = (cx.p(CONV_POINTS[0]), cx.p(Point::SegLogits));
            cx.b.pointwise_row_to_f32(&self.seg_s64, S64, s64, xp, r, g64, sp, cx.scratch)?;
            let rowmask = seg_pixels(r, g64, a16, a32, arg_row)?;
            let cells = (r / 4) * FBEV_W;
            for (pool, rm) in [&mut *pool_d, &mut *pool_a].into_iter().zip(rowmask) {
                for (p, m) in pool.iter_mut().skip(cells).zip(rm) {
                    *p += m * 0.25;
                }
            }
        }
        Ok(())
    }

    /// Encoder convolution `i` + ReLU, output rows `rows`.
    #[allow(clippy::too_many_arguments)]
    fn conv(
        &self,
        cx: &mut Cx<'_, 'w, B>,
        i: usize,
        s: Conv2dShape,
        rows: [usize; 2],
        x: &[B::Act],
        y: &mut [B::Act],
        xp: Point,
    ) -> Result<(), Error> {
        let l = self.convs.get(i).ok_or(KernelError::BadShape)?;
        let (xp, yp) = (
            cx.p(xp),
            cx.p(CONV_POINTS.get(i).copied().unwrap_or_default()),
        );
        cx.b.conv(l, s, rows, x, xp, y, yp, Activation::Relu, cx.scratch)
    }

    /// A 1×1 seg head over every row of `map` into `y` (`[row][class][col]`).
    fn seg_rows(
        &self,
        cx: &mut Cx<'_, 'w, B>,
        l: &B::Linear,
        map: MapShape,
        x: &[B::Act],
        xp: Point,
        y: &mut [f32],
    ) -> Result<(), Error> {
        let (xp, sp) = (cx.p(xp), cx.p(Point::SegLogits));
        for (r, yr) in y.chunks_exact_mut(NUM_SEM_CLASSES * map.w).enumerate() {
            cx.b.pointwise_row_to_f32(l, map, x, xp, r, yr, sp, cx.scratch)?;
        }
        Ok(())
    }

    /// The decoder's input: F_bev tokens and keys, the ego encoding, the
    /// queries.
    #[inline(never)]
    fn decoder_in(
        &self,
        cx: &mut Cx<'_, 'w, B>,
        out: &mut Perceived<B::Act>,
        act: &mut [B::Act],
        f: &mut [f32],
    ) -> Result<(), Error> {
        let ([tokens, keys, ego_tok], x, _) = decoder_buffers(act)?;
        // Tokens = F_bev cells row-major, channels last.
        for (i, t) in tokens.chunks_exact_mut(D_MODEL).enumerate() {
            for (c, v) in t.iter_mut().enumerate() {
                *v = out
                    .f_bev
                    .get(c * FBEV_TOKENS + i)
                    .copied()
                    .unwrap_or_default();
            }
        }
        cx.copy(tokens, FBEV_POINT, keys, Point::BevKeys)?;
        let (kp, bp) = (cx.p(Point::BevKeys), cx.p(Point::BevKeys));
        cx.b.add_rows(&self.bev_pos, None, keys, kp, bp)?;

        let (feat, _) = carve(f, EGO_STATUS_LEN)?;
        let features = &out.ego_features;
        for ((o, &v), &s) in feat.iter_mut().zip(features).zip(&EGO_FEATURE_SCALE) {
            *o = v * s;
        }
        cx.linear_from_f32(
            &self.ego_enc,
            feat,
            Point::EgoFeatures,
            ego_tok,
            Point::EgoToken,
            Activation::None,
        )?;
        let qp = cx.p(Point::Queries);
        cx.b.load_rows(&self.queries, None, x, qp)?;
        // The ego encoding is added to the planning query only.
        let plan_q = x
            .get_mut(NUM_AGENT_QUERIES * D_MODEL..)
            .ok_or(KernelError::InputLen)?;
        cx.add(
            plan_q,
            Point::Queries,
            ego_tok,
            Point::EgoToken,
            Point::Queries,
        )
    }

    /// Token outputs, detection head, FGSIM region gathering.
    #[inline(never)]
    fn heads(
        &self,
        cx: &mut Cx<'_, 'w, B>,
        out: &mut Perceived<B::Act>,
        act: &mut [B::Act],
        f: &mut [f32],
    ) -> Result<(), Error> {
        let ([tokens, _, _], x, tmp) = decoder_buffers(act)?;
        let xp = TOKENS_POINT;
        let (agents, plan) = x.split_at(NUM_AGENT_QUERIES * D_MODEL);
        out.agent_tokens.copy_from_slice(agents);
        out.planning_token.copy_from_slice(plan);

        // Detection head: x, y = tanh·32, heading = tanh·π, length, width, speed, logits.
        let (hidden, _) = carve(tmp, NUM_AGENT_QUERIES * D_MODEL)?;
        let (_, rest) = carve(f, EGO_STATUS_LEN)?;
        let (det, _) = carve(rest, NUM_AGENT_QUERIES * DET_HEAD_OUT)?;
        cx.linear(
            &self.det_head.fc1,
            agents,
            xp,
            hidden,
            Point::DetHidden,
            Activation::Relu,
        )?;
        cx.linear_to_f32(
            &self.det_head.fc2,
            hidden,
            Point::DetHidden,
            det,
            Point::DetOut,
        )?;
        for ((d, b), l) in det
            .chunks_exact(DET_HEAD_OUT)
            .zip(out.agent_boxes.iter_mut())
            .zip(out.agent_logits.iter_mut())
        {
            for (k, (bv, &dv)) in b.iter_mut().zip(d).enumerate() {
                *bv = match k {
                    0 | 1 => crate::blocks::times(libm::tanhf(dv), f64::from(AGENT_XY_RANGE)),
                    2 => crate::blocks::times_pi(libm::tanhf(dv)),
                    _ => dv,
                };
            }
            for (lv, &dv) in l.iter_mut().zip(d.iter().skip(AGENT_BOX_LEN)) {
                *lv = dv;
            }
        }

        // FGSIM regions: the selected tokens, and tokens + positional embedding.
        for m in 0..2 {
            let (regions, keys_m, idx) = match m {
                0 => (
                    &mut out.regions[0],
                    &mut out.region_keys[0],
                    &out.region_idx[0],
                ),
                _ => (
                    &mut out.regions[1],
                    &mut out.region_keys[1],
                    &out.region_idx[1],
                ),
            };
            for (r, &i) in regions.chunks_exact_mut(D_MODEL).zip(idx.iter()) {
                let src = tokens
                    .get(usize::from(i) * D_MODEL..(usize::from(i) + 1) * D_MODEL)
                    .ok_or(KernelError::InputLen)?;
                r.copy_from_slice(src);
            }
            let kp = if m == 0 {
                Point::FdRegionKeys
            } else {
                Point::FaRegionKeys
            };
            cx.copy(regions, FBEV_POINT, keys_m, kp)?;
            let kh = cx.p(kp);
            cx.b.add_rows(&self.bev_pos, Some(idx), keys_m, kh, kh)?;
        }
        Ok(())
    }
}

/// The decoder's buffers in the activation arena, at the same offsets in
/// every unit: [tokens, keys, ego token], the queries `x`, the rest.
#[allow(clippy::type_complexity)]
fn decoder_buffers<A>(act: &mut [A]) -> Result<([&mut [A]; 3], &mut [A], &mut [A]), Error> {
    let n = FBEV_TOKENS * D_MODEL;
    let (tokens, rest) = carve(act, n)?;
    let (keys, rest) = carve(rest, n)?;
    let (ego_tok, rest) = carve(rest, D_MODEL)?;
    let (x, tmp) = carve(rest, DECODER_TOKENS * D_MODEL)?;
    Ok(([tokens, keys, ego_tok], x, tmp))
}

/// The 64-cell seg head's row `r` from its own logits `g64` (`[class][col]`,
/// summed in place with the 16- and 32-cell ones: the trainer's order):
/// each pixel's argmax into `arg_row`, then every pixel's class softmax at
/// once (the same bits as one `softmax_row` per pixel), pooled into the
/// row's FGSIM mask sums per 16-cell column. Its own frame (`inline(never)`):
/// its arrays are not on the stack while the encoder's convs run (the
/// Cortex-M7 stack budget).
#[inline(never)]
fn seg_pixels(
    r: usize,
    g64: &mut [f32],
    a16: &[f32],
    a32: &[f32],
    arg_row: &mut [u8],
) -> Result<[[f32; FBEV_W]; 2], Error> {
    let ncls = NUM_SEM_CLASSES;
    // The row's logits `[class][col]`, in place in g64.
    let (logits, _) = g64.as_chunks_mut::<SEG_W>();
    let arg_row: &mut [u8; SEG_W] = arg_row.first_chunk_mut().ok_or(KernelError::OutputLen)?;
    if logits.len() != ncls {
        return Err(KernelError::InputLen.into());
    }
    for (c, l) in logits.iter_mut().enumerate() {
        let a: &[f32; FBEV_W] = a16
            .get((r / 4 * ncls + c) * FBEV_W..)
            .and_then(<[f32]>::first_chunk)
            .ok_or(KernelError::InputLen)?;
        let b: &[f32; S32.w] = a32
            .get((r / 2 * ncls + c) * S32.w..)
            .and_then(<[f32]>::first_chunk)
            .ok_or(KernelError::InputLen)?;
        for (q, g) in l.iter_mut().enumerate() {
            // (a16 + a32) + g64: IEEE addition commutes, so `+=` keeps it.
            *g += a[q / 4] + b[q / 2];
        }
    }
    // Each pixel's argmax, first on ties (`argmax` down the column: a
    // later class wins only if strictly greater).
    let mut best = [0.0f32; SEG_W];
    let mut arg = [0u8; SEG_W];
    for (c, l) in logits.iter().enumerate() {
        for ((b, a), &v) in best.iter_mut().zip(arg.iter_mut()).zip(l) {
            if c == 0 || v > *b {
                *b = v;
                *a = c as u8;
            }
        }
    }
    *arg_row = arg;
    // Every pixel's class softmax at once (the same bits as one
    // `softmax_row` per pixel).
    softmax_cols(logits);
    let mut rowmask = [[0.0f32; FBEV_W]; 2];
    for (m, cls) in rowmask
        .iter_mut()
        .zip([FGSIM_DRIVABLE_CLASSES, FGSIM_AGENT_CLASSES])
    {
        let (Some(p0), Some(p1)) = (logits.get(cls[0]), logits.get(cls[1])) else {
            return Err(KernelError::InputLen.into());
        };
        for (q, (&u, &v)) in p0.iter().zip(p1).enumerate() {
            // Sum of 4 columns, ×0.25 (the trainer's mean over a cell's
            // columns): each cell's 4 in column order.
            m[q / 4] += u + v;
        }
    }
    Ok(rowmask)
}

/// Index of the largest value, first on ties (the trainer's argmax).
pub(crate) fn argmax(v: &[f32]) -> usize {
    v.iter()
        .enumerate()
        .fold(0, |best, (i, &x)| match v.get(best) {
            Some(&b) if x > b => i,
            _ => best,
        })
}

/// The `FGSIM_REGIONS` cells of highest mask probability, descending, ties
/// by lower index (the trainer's `select_regions`). Fixed work: every round
/// scans all cells.
pub(crate) fn select_regions(mask: &[f32], idx: &mut [u16; FGSIM_REGIONS]) {
    let mut taken = [false; FBEV_TOKENS];
    for slot in idx.iter_mut() {
        let mut best: Option<(usize, f32)> = None;
        for ((i, &v), t) in mask.iter().enumerate().zip(taken.iter()) {
            // Strictly greater in the total order: equal values keep the lower index.
            let better = match best {
                None => !*t,
                Some((_, b)) => !*t && v.total_cmp(&b).is_gt(),
            };
            if better {
                best = Some((i, v));
            }
        }
        let i = best.map_or(0, |b| b.0);
        if let Some(t) = taken.get_mut(i) {
            *t = true;
        }
        *slot = i as u16;
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn regions_descend_and_break_ties_by_index() {
        let mut m = [0.5f32; FBEV_TOKENS];
        m[200] = 0.9;
        m[7] = 0.9;
        m[100] = 0.95;
        m[3] = 0.1;
        let mut idx = [0u16; FGSIM_REGIONS];
        select_regions(&m, &mut idx);
        assert_eq!(&idx[..3], &[100, 7, 200]);
        // Then the 0.5 cells in index order, skipping 3 (lower) and 7 (taken).
        let rest: [u16; 5] = [0, 1, 2, 4, 5];
        assert_eq!(&idx[3..8], &rest);
        let mut all: [u16; FGSIM_REGIONS] = idx;
        all.sort();
        assert!(all.windows(2).all(|w| w[0] < w[1]), "no cell twice");
    }

    #[test]
    fn argmax_takes_the_first_maximum() {
        assert_eq!(argmax(&[0.0, 2.0, 2.0, 1.0]), 1);
        assert_eq!(argmax(&[3.0, 2.0]), 0);
        assert_eq!(argmax(&[f32::NAN, 1.0]), 0);
    }

    #[test]
    fn arena_needs_cover_the_encoder() {
        assert_eq!(ENC_ACT, 65536 + 32768 + 16384);
    }
}
