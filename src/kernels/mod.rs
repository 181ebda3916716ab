//! Numeric kernels of the runtime: stateless functions over caller-provided
//! slices, no allocation, no recursion, no panics on the public path (every
//! shape and length is checked up front and a [`KernelError`] returned), loop
//! counts that depend only on shapes. One kernel family per file.
//!
//! # Conventions (the trainer's quantiser and candle model must match these)
//!
//! **Layouts.** Token sets are row-major `[rows][features]`. Linear weights are
//! row-major `[out][in]` (PyTorch / candle `Linear` layout). Images and feature
//! maps are single-image CHW `[c][h][w]`; conv weights `[out_c][in_c/groups][k][k]`
//! (PyTorch `Conv2d` layout). Sampling points are `[row, col]` in grid cells.
//!
//! **Quantisation scheme** (TFLM int8):
//! - activations: int8, asymmetric, per tensor: `real = scale · (q − zero_point)`;
//! - weights: int8, symmetric (zero point 0), per output channel, range
//!   −127..=127 recommended (−128 is accepted and computed exactly);
//! - bias: int32 with scale `input_scale · weight_scale[o]` and zero point 0;
//! - accumulation: exact int32 (`Σ (x − x_zp) · w`, whose length is capped at
//!   [`MAX_DOT_LEN`] so it can never overflow), then `saturating_add(bias)`;
//! - requantisation: per output channel `(multiplier, shift)` from
//!   [`quantize_multiplier`]`(input_scale · weight_scale[o] / output_scale)`,
//!   applied by [`multiply_by_quantized_multiplier`] (gemmlowp / TFLM reference
//!   semantics: saturating rounding doubling high multiply — nearest, exact
//!   ties toward +∞ — then rounding right shift — nearest, ties away from
//!   zero), then `+ output_zero_point` (saturating),
//!   clamp to `[act_min, act_max]`.
//!
//! **Float ↔ int8 outside integer kernels** ([`quantize_f32`]):
//! `q = clamp(round_half_away(v / scale) + zp, −128, 127)` via `libm::roundf`;
//! NaN maps to `zp`. Float-internal int8 kernels (layer norm, attention
//! softmax, bilinear sampling) dequantise with `scale · (q − zp) as f32`.
//!
//! **Float math.** Plain IEEE `+ − × ÷` in source order (no `mul_add`, no
//! reassociation) and `libm` for every transcendental, so results are
//! bit-identical on every target. Dot products accumulate sequentially from
//! index 0 starting at 0.0, then add the bias. The trainer is matched within a
//! tolerance (1e-4 relative), not bit-exactly, since candle sums in its own order.
//!
//! **Activations.** GELU is the tanh approximation (candle's `Tensor::gelu`,
//! PyTorch `gelu(approximate="tanh")`); softplus is the stable
//! `max(x, 0) + log1p(exp(−|x|))`; mish `x · tanh(softplus(x))`.
//!
//! **Sampling grid.** Integer coordinates are cell centres (as
//! `config::bev_point_to_grid`); taps outside the map read zero (PyTorch
//! `grid_sample(padding_mode="zeros", align_corners=False)` with
//! `x_norm = (2·col + 1)/W − 1`, `y_norm = (2·row + 1)/H − 1`).
//!
//! **Scratch.** Kernels that need scratch take it as a `&mut [f32]` sized by a
//! `const fn *_scratch_len` (like CMSIS-NN's `*_get_buffer_size`).
//!
//! **Two implementations.** The files above are the reference kernels;
//! [`opt`] holds optimised int8 kernels (`*_fast`, one per file, like
//! CMSIS-NN beside the TFLM reference) that return the same bits for the
//! same arguments, checked by running the reference tests on both.

pub mod activation;
pub mod attention;
pub mod conv2d;
pub mod linear;
pub mod norm;
pub mod opt;
pub mod requant;
pub mod sample;
pub mod source;

#[cfg(test)]
pub(crate) mod testutil;

pub use activation::{
    gelu_f32, mish_f32, relu_f32, relu_s8, sigmoid_f32, softmax_rows_f32, softplus, tanh_f32,
};
pub use attention::{attention_f32, attention_s8, attention_scratch_len, AttnShape};
pub use conv2d::{
    conv2d_f32, conv2d_s8, conv2d_src, conv2d_src_rows, conv2d_src_scratch_len, Conv2dShape,
};
pub use linear::{linear_f32, linear_s8, linear_src, LinearShape};
pub use norm::{layer_norm_f32, layer_norm_s8};
pub(crate) use opt::softmax_cols;
pub use opt::{
    attention_s8_fast, block_outputs, conv2d_s8_fast, conv2d_s8_fast_rows,
    conv2d_s8_fast_scratch_len, deformable_s8_fast, linear_s8_acc_blocks, linear_s8_fast,
    linear_s8_fast_scratch_len, pointwise_row_s8_acc, pointwise_row_s8_scratch_len,
    sigmoid_f32_fast, softmax_rows_f32_fast,
};
pub use requant::{
    multiply_by_quantized_multiplier, quantize_f32, quantize_f32_fast, quantize_multiplier,
    requantize, rounding_divide_by_pot, saturate_i8, saturating_rounding_doubling_high_mul,
    ChannelRequant,
};
pub use sample::{
    bilinear_f32, bilinear_grad_features, bilinear_grad_locations, bilinear_s8, deformable_f32,
    deformable_s8, deformable_s8_scratch_len, DeformShape, MapShape,
};
pub use source::{pointwise_row_src, F32Source, FloatElem, Floats};

/// Longest int8 dot product a kernel accepts: with |x − zp| ≤ 255 and
/// |w| ≤ 128 (or |k − zp| ≤ 255), `32767 · 65025 < 2³¹`, so the int32
/// accumulator is exact.
pub const MAX_DOT_LEN: usize = 32767;

/// Why a kernel refused its arguments. Nothing is written to the output when
/// an error is returned.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum KernelError {
    /// The shape itself is invalid: a zero dimension where one is required,
    /// `d % heads != 0`, a kernel larger than the padded input, a dot product
    /// longer than [`MAX_DOT_LEN`], or a size that overflows `usize`.
    BadShape,
    /// The (main) input slice length does not match the shape.
    InputLen,
    /// The weight slice length does not match the shape.
    WeightLen,
    /// The bias slice length does not match the shape.
    BiasLen,
    /// A per-channel / per-feature parameter slice (multipliers, shifts,
    /// gamma, beta, offsets, attention weights, points) has the wrong length.
    ParamLen,
    /// The output slice length does not match the shape.
    OutputLen,
    /// The scratch slice is shorter than the kernel's `*_scratch_len`.
    ScratchLen,
    /// A quantisation parameter is invalid: negative multiplier, shift outside
    /// −31..=31, `act_min > act_max`, non-finite or non-positive scale, or
    /// non-finite / negative real multiplier.
    BadQuantParam,
}

/// Output requantisation of an int8 conv / linear: per-output-channel
/// multiplier and shift, output zero point and activation clamp.
#[derive(Debug, Clone, Copy)]
pub struct Requant<'a> {
    /// Q31 multipliers, one per output channel (≥ 0).
    pub mult: &'a [i32],
    /// Power-of-two exponents, one per output channel (> 0: left shift).
    pub shift: &'a [i32],
    /// Output zero point.
    pub out_zp: i8,
    /// Lowest output value (fused activation: ReLU clamps at `out_zp`).
    pub act_min: i8,
    /// Highest output value.
    pub act_max: i8,
}

impl Requant<'_> {
    /// Checks the parameter slices against `channels` and their ranges.
    pub(crate) fn check(&self, channels: usize) -> Result<(), KernelError> {
        if self.mult.len() != channels || self.shift.len() != channels {
            return Err(KernelError::ParamLen);
        }
        if self.act_min > self.act_max
            || self.mult.iter().any(|&m| m < 0)
            || self.shift.iter().any(|&s| !(-31..=31).contains(&s))
        {
            return Err(KernelError::BadQuantParam);
        }
        Ok(())
    }
}

/// Per-tensor affine quantisation of an int8 activation:
/// `real = scale · (q − zero_point)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct QParams {
    /// Real value of one quantisation step (finite, > 0).
    pub scale: f32,
    /// The int8 code of real 0.
    pub zero_point: i8,
}

impl QParams {
    /// Checks that the scale is finite and positive.
    pub(crate) fn check(&self) -> Result<(), KernelError> {
        if self.scale.is_finite() && self.scale > 0.0 {
            Ok(())
        } else {
            Err(KernelError::BadQuantParam)
        }
    }

    /// Dequantises one code.
    #[inline]
    pub fn dequantize(&self, q: i8) -> f32 {
        self.scale * (i32::from(q) - i32::from(self.zero_point)) as f32
    }
}

/// Shape of a row-wise kernel (softmax, layer norm): `rows` × `cols`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RowsShape {
    /// Number of rows (tokens).
    pub rows: usize,
    /// Features per row (the normalised / softmaxed dimension).
    pub cols: usize,
}

impl RowsShape {
    /// `rows · cols`, or `BadShape` on overflow or a zero `cols` with rows.
    pub(crate) fn len(&self) -> Result<usize, KernelError> {
        if self.cols == 0 && self.rows != 0 {
            return Err(KernelError::BadShape);
        }
        mul(self.rows, self.cols)
    }
}

/// Checked `a · b`.
#[inline]
pub(crate) fn mul(a: usize, b: usize) -> Result<usize, KernelError> {
    a.checked_mul(b).ok_or(KernelError::BadShape)
}

/// Returns `Err(e)` unless `len == want`.
#[inline]
pub(crate) fn expect_len(len: usize, want: usize, e: KernelError) -> Result<(), KernelError> {
    if len == want {
        Ok(())
    } else {
        Err(e)
    }
}
