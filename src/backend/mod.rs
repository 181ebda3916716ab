//! The numeric path of the network as a trait, so the network
//! (the stages `perception` → `proposal` → `refiner`) is
//! written once and instantiated per weight storage / arithmetic:
//!
//! - [`FloatBackend<f32>`](FloatBackend): F32 weights, f32 activations (the
//!   validation path);
//! - [`FloatBackend<f16>`](FloatBackend): F16 weights read in place, f32
//!   compute — the same code instantiated with another [`WeightElem`];
//! - an int8 backend (next): `Act = i8`, per-channel int8 weights with
//!   precomputed requantisation, per-tensor activation scales.
//!
//! # Design
//!
//! A backend supplies **handles** resolved once at load ([`Backend::load_linear`],
//! …: every tensor checked for name, dtype and shape, weights borrowed in
//! place) and **ops** over activation buffers of its element type
//! [`Backend::Act`]. Every activation an op reads or writes is tagged with a
//! [`Point`] — a stable id and name for each tensor of the data flow — also
//! resolved at load into a backend handle ([`Backend::Point`]). The float
//! backend uses the id to report values to an [`Observer`] (the trainer can
//! calibrate int8 scales by running this very code); an int8 backend would
//! resolve each point to its per-tensor `QParams` (`act.<name>` tensors of
//! the int8 blob) so that `linear(x @ p, y @ q)` knows both zero points and
//! the layer's precomputed `W.mult`/`W.shift` fold in both scales.
//!
//! Values that are float by nature (positional encodings, softmax weights,
//! sampling offsets, gates, boxes, trajectories) cross the boundary through
//! the `*_f32` ops ([`Backend::linear_to_f32`], [`Backend::linear_from_f32`],
//! [`Backend::read_f32`]), which are copies (or nothing) for the float backend
//! and (de)quantisation for int8. The network never inspects `Act` values.

mod float;
mod int8;
pub(crate) mod points;

pub use float::{FloatBackend, WeightElem};
pub use int8::{
    Int8Backend, Int8Point, ACT_PREFIX, ACT_SCALE_RANGE, ACT_SCALE_SUFFIX, ACT_ZP_SUFFIX,
    MULT_RANGE, SHIFT_RANGE, WEIGHT_SCALE_RANGE,
};
pub use points::Point;

use crate::error::Error;
use crate::format::{Blob, FormatError};
use crate::kernels::{AttnShape, Conv2dShape, DeformShape, MapShape};

/// Elements of activation buffers (`f32` for the float paths, `i8`).
pub trait ActElem: Copy + Default + PartialEq + core::fmt::Debug + 'static {
    /// The zero value (for `const` workspace construction).
    const ZERO: Self;
}

impl ActElem for f32 {
    const ZERO: Self = 0.0;
}

impl ActElem for i8 {
    const ZERO: Self = 0;
}

/// Activation function fused after a linear / conv op.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Activation {
    /// Identity.
    None,
    /// max(x, 0).
    Relu,
    /// x · tanh(softplus(x)).
    Mish,
}

/// Receives every activation the float path computes (calibration of int8
/// scales, debugging). `values` are the f32 values at `point`; a point may
/// be reported several times per plan (per row block, per DDIM step).
pub trait Observer {
    /// Called after `point` was computed.
    fn observe(&mut self, point: Point, values: &[f32]);

    /// Called when the linear layer or convolution `name` (its parameter
    /// prefix, without `.weight`) runs from input point `x` to output point
    /// `y` (the quantiser folds both points' scales into the layer's
    /// requantisation). Ignored by default.
    fn layer(&mut self, name: &str, x: Point, y: Point) {
        let _ = (name, x, y);
    }

    /// Called on a computed output `point` just before [`Observer::observe`],
    /// and may change its values in place (fake quantisation: the
    /// quantiser's per-point sensitivity analysis runs the float path with
    /// chosen points rounded to their int8 grid). Leaves them by default.
    fn rewrite(&mut self, point: Point, values: &mut [f32]) {
        let _ = (point, values);
    }
}

/// The observer that ignores everything (the default; compiles to nothing).
#[derive(Clone, Copy, Debug, Default)]
pub struct NoObserver;

impl Observer for NoObserver {
    #[inline(always)]
    fn observe(&mut self, _: Point, _: &[f32]) {}
}

/// Floats of scratch every op may use (weight-row decoding: the widest
/// row is the last encoder convolution's 64·3·3; an attention score row: ≤
/// 256 keys).
pub const SCRATCH_LEN: usize = 576;

/// The numeric path: resolved parameter handles and the ops of the network.
/// See the module docs. Shapes are checked by the kernels; a wrong length
/// is a [`Error::Kernel`] (unreachable from the public API, whose buffers
/// all have compile-time sizes).
#[allow(clippy::too_many_arguments)] // ops name input and output points explicitly
pub trait Backend<'w> {
    /// Activation element.
    type Act: ActElem;
    /// A linear layer or convolution: weight (`[out, in]` or `[out, in, k,
    /// k]`) and bias `[out]`.
    type Linear: Copy;
    /// A LayerNorm: gain and bias `[d]`.
    type Norm: Copy;
    /// A parameter table `[rows, cols]` added to / loaded into activations
    /// (positional embeddings, learned queries).
    type Table: Copy;
    /// A resolved activation point.
    type Point: Copy + Default;

    /// Resolves `name.weight` (shape `weight`) and `name.bias` (`[weight[0]]`).
    fn load_linear(
        blob: &Blob<'w>,
        name: &str,
        weight: &[usize],
    ) -> Result<Self::Linear, FormatError>;
    /// Resolves `name.weight` and `name.bias`, both `[d]`.
    fn load_norm(blob: &Blob<'w>, name: &str, d: usize) -> Result<Self::Norm, FormatError>;
    /// Resolves the table `name` of shape `[rows, cols]`.
    fn load_table(
        blob: &Blob<'w>,
        name: &str,
        rows: usize,
        cols: usize,
    ) -> Result<Self::Table, FormatError>;
    /// Resolves activation point `p`.
    fn load_point(blob: &Blob<'w>, p: Point) -> Result<Self::Point, FormatError>;

    /// The raster bytes as the network input (`byte / 255`).
    fn raster(&mut self, raster: &[u8], y: &mut [Self::Act], yp: Self::Point) -> Result<(), Error>;

    /// Convolution `y = act(conv(x))` for the output rows `rows[0] ..
    /// rows[1]` of every channel (a band; the rest of `y` is left as it
    /// is): the same values as the whole convolution's rows. The float
    /// backend reports `y` to its observer after the band that ends at the
    /// last row.
    fn conv(
        &mut self,
        l: &Self::Linear,
        s: Conv2dShape,
        rows: [usize; 2],
        x: &[Self::Act],
        xp: Self::Point,
        y: &mut [Self::Act],
        yp: Self::Point,
        act: Activation,
        scratch: &mut [f32],
    ) -> Result<(), Error>;

    /// Row of a 1×1 convolution of a CHW map, f32 out (`y [out][map.w]`).
    fn pointwise_row_to_f32(
        &mut self,
        l: &Self::Linear,
        map: MapShape,
        x: &[Self::Act],
        xp: Self::Point,
        row: usize,
        y: &mut [f32],
        yp: Self::Point,
        scratch: &mut [f32],
    ) -> Result<(), Error>;

    /// Linear map of every row: `y = act(x Wᵀ + b)`.
    fn linear(
        &mut self,
        l: &Self::Linear,
        x: &[Self::Act],
        xp: Self::Point,
        y: &mut [Self::Act],
        yp: Self::Point,
        act: Activation,
        scratch: &mut [f32],
    ) -> Result<(), Error>;

    /// [`Backend::linear`] of float input values.
    fn linear_from_f32(
        &mut self,
        l: &Self::Linear,
        x: &[f32],
        xp: Self::Point,
        y: &mut [Self::Act],
        yp: Self::Point,
        act: Activation,
        scratch: &mut [f32],
    ) -> Result<(), Error>;

    /// [`Backend::linear`] (no activation) with float output values.
    fn linear_to_f32(
        &mut self,
        l: &Self::Linear,
        x: &[Self::Act],
        xp: Self::Point,
        y: &mut [f32],
        yp: Self::Point,
        scratch: &mut [f32],
    ) -> Result<(), Error>;

    /// Float in, float out linear map (no activation).
    fn linear_f32(
        &mut self,
        l: &Self::Linear,
        x: &[f32],
        xp: Self::Point,
        y: &mut [f32],
        yp: Self::Point,
        scratch: &mut [f32],
    ) -> Result<(), Error>;

    /// Residual + post-norm in place: `x ← LayerNorm(x + r)` per row.
    fn add_norm(
        &mut self,
        n: &Self::Norm,
        x: &mut [Self::Act],
        xp: Self::Point,
        r: &[Self::Act],
        rp: Self::Point,
        yp: Self::Point,
        scratch: &mut [f32],
    ) -> Result<(), Error>;

    /// A residual branch's last linear layer fused with the post-norm:
    /// `x ← LayerNorm(x + l(h))` per row. The branch output (point `op`,
    /// observed for calibration) reaches the sum at the accumulator's
    /// precision — int8 never rounds it to its own grid, which removes a
    /// rounding on every residual branch (quant_diag: −22 % of the int8
    /// score-margin error, docs/RESULTS.md).
    #[allow(clippy::too_many_arguments)]
    fn linear_add_norm(
        &mut self,
        l: &Self::Linear,
        h: &[Self::Act],
        hp: Self::Point,
        n: &Self::Norm,
        x: &mut [Self::Act],
        xp: Self::Point,
        op: Self::Point,
        yp: Self::Point,
        scratch: &mut [f32],
    ) -> Result<(), Error>;

    /// Multi-head attention core `softmax(q kᵀ / √dh) v` (projections are
    /// separate linear ops).
    fn attention(
        &mut self,
        s: AttnShape,
        q: &[Self::Act],
        qp: Self::Point,
        k: &[Self::Act],
        kp: Self::Point,
        v: &[Self::Act],
        vp: Self::Point,
        out: &mut [Self::Act],
        op: Self::Point,
        scratch: &mut [f32],
    ) -> Result<(), Error>;

    /// `x[i] ← x[i] + r[i mod r.len()]` (`r` one row broadcast over `x`'s
    /// rows, or the same length).
    fn add(
        &mut self,
        x: &mut [Self::Act],
        xp: Self::Point,
        r: &[Self::Act],
        rp: Self::Point,
        yp: Self::Point,
    ) -> Result<(), Error>;

    /// `y` = the table's rows `rows` (all rows in order for `None`).
    fn load_rows(
        &mut self,
        t: &Self::Table,
        rows: Option<&[u16]>,
        y: &mut [Self::Act],
        yp: Self::Point,
    ) -> Result<(), Error>;

    /// `x` row `k` ← `x` row `k` + table row `rows[k]` (row `k` for `None`).
    fn add_rows(
        &mut self,
        t: &Self::Table,
        rows: Option<&[u16]>,
        x: &mut [Self::Act],
        xp: Self::Point,
        yp: Self::Point,
    ) -> Result<(), Error>;

    /// `y = x` re-expressed at point `yp` (a copy for floats).
    fn copy(
        &mut self,
        x: &[Self::Act],
        xp: Self::Point,
        y: &mut [Self::Act],
        yp: Self::Point,
    ) -> Result<(), Error>;

    /// The float values of `x`.
    fn read_f32(&mut self, x: &[Self::Act], xp: Self::Point, y: &mut [f32]) -> Result<(), Error>;

    /// Reports float values computed by the network itself at `p`
    /// (encodings, softmax weights; inputs of `*_from_f32` ops are reported
    /// by those ops).
    fn observe_f32(&mut self, p: Self::Point, v: &[f32]);

    /// Deformable (weighted multi-point bilinear) sampling of a CHW map, see
    /// [`crate::kernels::deformable_f32`].
    fn sample(
        &mut self,
        fmap: &[Self::Act],
        fp: Self::Point,
        map: MapShape,
        ds: DeformShape,
        refs: &[[f32; 2]],
        offsets: &[[f32; 2]],
        weights: &[f32],
        out: &mut [Self::Act],
        op: Self::Point,
    ) -> Result<(), Error>;

    /// FGSIM masked features: `y[r][i] = x[r][i]·m[i]` for every row `r`
    /// of `x` (`x.len()` a multiple of `m.len()`).
    fn mask_cells(
        &mut self,
        x: &[Self::Act],
        xp: Self::Point,
        m: &[f32],
        y: &mut [Self::Act],
        yp: Self::Point,
    ) -> Result<(), Error>;

    /// FGSIM gate: `y = a·g + b·(1 − g)` element-wise.
    fn gate_mix(
        &mut self,
        a: &[Self::Act],
        ap: Self::Point,
        b: &[Self::Act],
        bp: Self::Point,
        g: &[f32],
        y: &mut [Self::Act],
        yp: Self::Point,
    ) -> Result<(), Error>;

    /// Time modulation in place: `x ← x·(scale + 1) + shift`, `scale` and
    /// `shift` one row each, broadcast over `x`'s rows.
    fn modulate(
        &mut self,
        x: &mut [Self::Act],
        xp: Self::Point,
        scale: &[f32],
        shift: &[f32],
        yp: Self::Point,
    ) -> Result<(), Error>;
}
