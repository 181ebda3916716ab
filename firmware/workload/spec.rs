//! What the stand-in workload's weight blob holds: tensor names, shapes and
//! the activation quantisation each layer was quantised for. Shared, by
//! `#[path]`, between the workload (`mod.rs`, on the device and the host) and
//! the generator of `standin.bin` (`train/tests/standin_blob.rs`), so the two
//! cannot disagree.
//!
//! The network (one "scene" = one input image):
//!
//! ```text
//! input  i8 [2][128][128]                      (raster-sized)
//! stem   conv 3×3 stride 2, 2 → 16, ReLU  -> [16][64][64]
//! dw     depthwise 3×3, ReLU              -> [16][64][64]
//! proj   linear 4096 → 32 per channel row -> [16][32]   (16 tokens)
//! norm   layer norm (f32 inside)          -> [16][32]
//! attn   self-attention, 4 heads (f32 softmax) -> [16][32]
//! head   linear 32 → 8                    -> [16][8]
//! ```

use diffrefiner::kernels::{AttnShape, Conv2dShape, LinearShape, QParams, RowsShape};

/// Fingerprint stamped in `standin.bin`. Not `config::FINGERPRINT`: these
/// weights do not belong to the network's configuration, so changing the
/// network's constants must not invalidate them (nor make them look valid
/// to the real loader).
pub const FINGERPRINT: u64 = diffrefiner::hash::fnv1a64(b"diffrefiner stand-in workload v1");

/// Input channels, rows, columns.
pub const IN_C: usize = 2;
pub const IN_H: usize = 128;
pub const IN_W: usize = 128;
/// Channels of the conv stages = tokens of the token stages.
pub const WIDTH: usize = 16;
/// Feature map after the stride-2 stem.
pub const FEAT_H: usize = 64;
pub const FEAT_W: usize = 64;
/// Token width, attention heads, outputs per token.
pub const D: usize = 32;
pub const HEADS: usize = 4;
pub const OUT: usize = 8;

pub const STEM_SHAPE: Conv2dShape = Conv2dShape::dense(IN_C, IN_H, IN_W, WIDTH, 3, 2, 1);
pub const DW_SHAPE: Conv2dShape = Conv2dShape::depthwise(WIDTH, FEAT_H, FEAT_W, 3, 1, 1);
pub const PROJ_SHAPE: LinearShape = LinearShape {
    rows: WIDTH,
    in_dim: FEAT_H * FEAT_W,
    out_dim: D,
};
pub const NORM_SHAPE: RowsShape = RowsShape {
    rows: WIDTH,
    cols: D,
};
pub const ATTN_SHAPE: AttnShape = AttnShape {
    nq: WIDTH,
    nk: WIDTH,
    d: D,
    heads: HEADS,
};
pub const HEAD_SHAPE: LinearShape = LinearShape {
    rows: WIDTH,
    in_dim: D,
    out_dim: OUT,
};

/// Layer-norm epsilon.
pub const NORM_EPS: f32 = 1e-5;
/// Layer-norm parameters (F32 `[D]` each).
pub const NORM_GAMMA: &str = "norm.gamma";
pub const NORM_BETA: &str = "norm.beta";

/// Activation quantisation: the input (real values in [-1, 1)), ReLU outputs
/// (real [0, 4], zero point at the bottom) and token activations (±4).
pub const Q_INPUT: QParams = QParams {
    scale: 1.0 / 128.0,
    zero_point: 0,
};
pub const Q_RELU: QParams = QParams {
    scale: 4.0 / 255.0,
    zero_point: -128,
};
pub const Q_TOKEN: QParams = QParams {
    scale: 1.0 / 32.0,
    zero_point: 0,
};

/// One int8 conv / linear layer of the blob: the quantised weight `weight`
/// (with its `.scale`, `.mult`, `.shift` companions) and the I32 `bias`.
#[derive(Clone, Copy, Debug)]
pub struct QLayer {
    pub weight: &'static str,
    pub bias: &'static str,
    /// Weight shape, output channels first (PyTorch layout).
    pub dims: &'static [usize],
    /// Quantisation of the layer's input and output activations, from which
    /// the generator derives the bias scale and the requantisation multipliers.
    pub input: QParams,
    pub output: QParams,
    /// Fused ReLU (clamp at the output zero point).
    pub relu: bool,
}

impl QLayer {
    /// Output channels.
    pub const fn channels(&self) -> usize {
        match self.dims.first() {
            Some(&c) => c,
            None => 1,
        }
    }

    /// Inputs of one output (fan-in).
    pub fn fan_in(&self) -> usize {
        self.dims.iter().skip(1).product()
    }
}

pub const STEM: QLayer = QLayer {
    weight: "stem.weight",
    bias: "stem.bias",
    dims: &[WIDTH, IN_C, 3, 3],
    input: Q_INPUT,
    output: Q_RELU,
    relu: true,
};
pub const DW: QLayer = QLayer {
    weight: "dw.weight",
    bias: "dw.bias",
    dims: &[WIDTH, 1, 3, 3],
    input: Q_RELU,
    output: Q_RELU,
    relu: true,
};
pub const PROJ: QLayer = QLayer {
    weight: "proj.weight",
    bias: "proj.bias",
    dims: &[D, FEAT_H * FEAT_W],
    input: Q_RELU,
    output: Q_TOKEN,
    relu: false,
};
pub const HEAD: QLayer = QLayer {
    weight: "head.weight",
    bias: "head.bias",
    dims: &[OUT, D],
    input: Q_TOKEN,
    output: Q_TOKEN,
    relu: false,
};

/// Every int8 layer, in network order.
pub const LAYERS: [QLayer; 4] = [STEM, DW, PROJ, HEAD];
