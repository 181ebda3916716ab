//! The int8 backend (docs/ARCHITECTURE.md, Budgets): int8 activations with per-tensor affine
//! [`QParams`] per activation point, int8 weights symmetric per output
//! channel, int32 biases at `s_in · s_w[c]`, exact int32 accumulation and
//! TFLM requantisation by the blob's precomputed `W.mult` / `W.shift`
//! (`s_in · s_w[c] / s_out`, folded offline for the layer's fixed input and
//! output points). Every matmul and convolution is int8 × int8 → int32;
//! LayerNorm, softmax, Mish, bilinear weights and the element-wise
//! residual / gate / modulation ops dequantise to f32 and requantise (the
//! kernels' `_s8` variants). LayerNorm gains, tables (positional
//! embeddings, queries) and anchors stay F32 in the blob.
//!
//! Blob tensors (docs/WEIGHT_FORMAT.md): `X.weight` I8 + `X.weight.scale`
//! (F32) / `.mult` / `.shift` (I32) per output channel, `X.bias` I32, and for
//! every activation point `act.<point name>.scale` (F32 `[1]`) and
//! `act.<point name>.zero_point` (I32 `[1]`, in −128..=127).

use super::{Activation, Backend, Point};
use crate::error::Error;
use crate::format::{
    join, Blob, DType, FormatError, LeSlice, QuantizedView, TensorView, SUFFIX_MULT, SUFFIX_SCALE,
    SUFFIX_SHIFT,
};
use crate::kernels::layer_norm_f32;
use crate::kernels::opt::{isa, linear_s8_acc_by, requant_rows, store_block, StageWords, COLS};
use crate::kernels::{
    attention_s8_fast, block_outputs, conv2d_s8_fast_rows, conv2d_s8_fast_scratch_len,
    deformable_s8_fast, linear_s8_fast_scratch_len, mish_f32, pointwise_row_s8_acc,
    quantize_f32_fast, AttnShape, Conv2dShape, DeformShape, KernelError, MapShape, QParams,
    Requant, RowsShape, MAX_DOT_LEN,
};
use core::num::NonZeroUsize;

use super::float::typed;
use crate::config::LN_EPS;

/// Widest input row of the optimised kernels' int16 scratch: a linear
/// layer's input row or a convolution's receptive field (64 · 3 · 3).
const ROW_MAX: usize = 576;
/// Widest input row of a `*_from_f32` / `linear_f32` op (quantised on the
/// stack [`COLS`] rows at a time): the trajectory / anchor encodings, 256
/// (the others: the time embedding and modulation 64, the ego features
/// 12). Not `ROW_MAX`: the 1 280 B more would sit on the deepest stack of
/// `dr_refine` (Cortex-M7: under its 1 KiB margin, docs/FFI.md); a wider
/// layer fails with `BadShape`, which every plan test would show.
const F32_ROW_MAX: usize = crate::config::TRAJ_POSENC_DIM;
/// Most output channels of a convolution (its requantisation parameters
/// are copied to the stack for [`conv2d_s8_fast`]).
const CONV_OUT_MAX: usize = 128;
/// Most channels of a pointwise map row (the semantic head reads F_bev and
/// the encoder skips, at most `D_MODEL` channels).
const POINTWISE_C_MAX: usize = crate::config::D_MODEL;
/// int16 scratch of the optimised kernels (on the stack): [`COLS`]
/// receptive fields of the widest convolution (64 · 3 · 3) or input rows
/// of the widest linear layer.
const FAST_SCRATCH: usize = COLS * ROW_MAX;
const _: () = assert!(
    conv2d_s8_fast_scratch_len(&Conv2dShape::dense(
        crate::config::D_MODEL,
        1,
        1,
        crate::config::D_MODEL,
        3,
        1,
        1
    )) <= FAST_SCRATCH
        && linear_s8_fast_scratch_len(ROW_MAX) <= FAST_SCRATCH
);

/// Suffix of a point's scale tensor.
pub const ACT_SCALE_SUFFIX: &str = ".scale";
/// Suffix of a point's zero-point tensor.
pub const ACT_ZP_SUFFIX: &str = ".zero_point";
/// Prefix of activation-point tensors.
pub const ACT_PREFIX: &str = "act.";

/// The int8 backend (stateless: every parameter lives in the blob).
#[derive(Debug, Default, Clone, Copy)]
pub struct Int8Backend;

/// A quantised linear layer or convolution.
#[derive(Debug, Clone, Copy)]
pub struct Int8Linear<'w> {
    w: &'w [i8],
    /// Per-channel weight scale.
    scale: LeSlice<'w, f32>,
    mult: LeSlice<'w, i32>,
    shift: LeSlice<'w, i32>,
    /// int32 bias at `s_in · s_w[c]`.
    bias: LeSlice<'w, i32>,
    out: usize,
    per_out: usize,
}

/// A LayerNorm (F32 gain and bias).
#[derive(Debug, Clone, Copy)]
pub struct Int8Norm<'w> {
    g: LeSlice<'w, f32>,
    b: LeSlice<'w, f32>,
    d: usize,
}

/// A parameter table (F32, quantised when loaded into activations).
#[derive(Debug, Clone, Copy)]
pub struct Int8Table<'w> {
    t: LeSlice<'w, f32>,
    rows: usize,
    cols: usize,
}

/// A resolved activation point: its per-tensor quantisation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Int8Point {
    /// Real value of one step.
    pub scale: f32,
    /// Code of real 0.
    pub zero_point: i8,
}

impl Default for Int8Point {
    fn default() -> Self {
        Self {
            scale: 1.0,
            zero_point: 0,
        }
    }
}

impl Int8Point {
    fn q(self) -> QParams {
        QParams {
            scale: self.scale,
            zero_point: self.zero_point,
        }
    }

    #[inline]
    fn deq(self, q: i8) -> f32 {
        self.q().dequantize(q)
    }

    /// [`crate::kernels::quantize_f32`]'s bits, by its fast form.
    #[inline]
    fn quant(self, v: f32) -> i8 {
        quantize_f32_fast(v, self.scale, self.zero_point)
    }
}

/// `f` of every byte, indexed by the byte: a map from 8-bit codes costs 256
/// evaluations of the same expression (so the same bits) however long the
/// input it is applied to.
fn byte_lut(f: impl Fn(u8) -> i8) -> [i8; 256] {
    let mut lut = [0i8; 256];
    for (b, o) in (0..=u8::MAX).zip(lut.iter_mut()) {
        *o = f(b);
    }
    lut
}

fn same_len(a: usize, b: usize) -> Result<(), Error> {
    if a == b {
        Ok(())
    } else {
        Err(KernelError::OutputLen.into())
    }
}

fn i32_of<'w>(t: TensorView<'w>, shape: &[usize]) -> Result<LeSlice<'w, i32>, FormatError> {
    t.expect_dtype(DType::I32)?;
    t.shape_check(shape)?;
    t.i32()
}

/// How a linear op emits each accumulator (`acc` includes the bias).
#[derive(Clone, Copy)]
enum Emit {
    /// Requantise to the output point, clamped to `[lo, 127]`.
    Requant { zp: i8, lo: i8 },
    /// Real value `acc · s_in · s_w[c]`, then Mish, quantised to the output.
    Mish(Int8Point),
}

impl<'w> Int8Linear<'w> {
    fn check_rows(&self, n: usize) -> Result<usize, Error> {
        if self.per_out == 0 || self.per_out > MAX_DOT_LEN || !n.is_multiple_of(self.per_out) {
            return Err(KernelError::InputLen.into());
        }
        Ok(n / self.per_out)
    }

    /// Channel `o`: weight row, bias, mult, shift, weight scale.
    #[inline]
    fn channel(&self, o: usize) -> Result<(&'w [i8], i32, i32, i32, f32), Error> {
        let w = self
            .w
            .get(o * self.per_out..(o + 1) * self.per_out)
            .ok_or(KernelError::WeightLen)?;
        let get = |s: &LeSlice<'w, i32>| s.get(o).ok_or(KernelError::ParamLen);
        let sc = self.scale.get(o).ok_or(KernelError::ParamLen)?;
        Ok((w, get(&self.bias)?, get(&self.mult)?, get(&self.shift)?, sc))
    }

    /// Checks that every per-channel parameter has `out` entries (so the
    /// output stages below may read them with defaults that never apply).
    fn check_params(&self) -> Result<(), Error> {
        let n = self.out;
        if self.scale.len() < n || self.mult.len() < n || self.shift.len() < n {
            return Err(KernelError::ParamLen.into());
        }
        if self.bias.len() < n || self.w.len() != n * self.per_out {
            return Err(KernelError::WeightLen.into());
        }
        Ok(())
    }

    /// Every row of `x` times every weight row, by blocks
    /// ([`linear_s8_acc_blocks`]): `f(o, r0, sums, n)` with channel `o`'s
    /// sums (no bias) of rows `r0 ..`, whose outputs are `block_outputs(..,
    /// n, o, r0)`.
    fn rows_blocks<const WIDE: bool>(
        &self,
        x: &[i8],
        xp: Int8Point,
        out_len: usize,
        mut f: impl FnMut(usize, usize, &[i32], NonZeroUsize),
    ) -> Result<(), Error> {
        let rows = self.check_rows(x.len())?;
        same_len(out_len, rows * self.out)?;
        self.check_params()?;
        let n = NonZeroUsize::new(self.out).ok_or(KernelError::BadShape)?;
        let mut scratch = [0i16; FAST_SCRATCH];
        linear_s8_acc_by::<WIDE>(
            x,
            xp.zero_point,
            self.w,
            self.per_out,
            n.get(),
            &mut scratch,
            #[inline(always)]
            |o, r0, acc| f(o, r0, acc, n),
        )?;
        Ok(())
    }

    /// int8 rows `x` (zero point `x_zp`) to int8 rows `y`; each channel's
    /// parameters are read once per block.
    fn rows_s8(&self, x: &[i8], xp: Int8Point, y: &mut [i8], e: Emit) -> Result<(), Error> {
        let (mult, shift, scale, bias) = (&self.mult, &self.shift, &self.scale, &self.bias);
        // One closure per emitter, so the small requantising one inlines
        // into the gemm's per-ISA loop (`inline(always)`); with both arms
        // in one closure it was too big and stayed a baseline-ISA call.
        match e {
            Emit::Requant { zp, lo } => {
                // Whole little-endian words: one bounds check per parameter.
                let p = StageWords {
                    bias: words(bias),
                    mult: words(mult),
                    shift: words(shift),
                };
                let len = y.len();
                // Wide blocks: a 16-row block takes one 16-lane stage.
                self.rows_blocks::<true>(x, xp, len, requant_rows(y, p, zp, lo))
            }
            Emit::Mish(yp) => self.rows_blocks::<false>(x, xp, y.len(), |o, r0, acc, n| {
                let b = bias.get(o).unwrap_or(0);
                let s = xp.scale * scale.get(o).unwrap_or(0.0);
                for (yo, &a) in block_outputs(y, n, o, r0).take(acc.len()).zip(acc) {
                    let mut v = [a.saturating_add(b) as f32 * s];
                    mish_f32(&mut v);
                    *yo = yp.quant(v[0]);
                }
            }),
        }
    }

    /// int8 rows `x` to the real values of the accumulators (no activation).
    fn rows_to_f32(&self, x: &[i8], xp: Int8Point, y: &mut [f32]) -> Result<(), Error> {
        let (scale, bias) = (&self.scale, &self.bias);
        self.rows_blocks::<false>(
            x,
            xp,
            y.len(),
            #[inline(always)]
            |o, r0, acc, n| {
                let (b, s) = (
                    bias.get(o).unwrap_or(0),
                    xp.scale * scale.get(o).unwrap_or(0.0),
                );
                let v: [f32; COLS] = core::array::from_fn(|p| {
                    acc.get(p).map_or(0.0, |&a| a.saturating_add(b) as f32 * s)
                });
                store_block(y, n, o, r0, &v, acc.len());
            },
        )
    }

    /// Float rows, quantised at `xp` on the stack [`COLS`] rows at a time
    /// (one block of the optimised kernels), then `f(rows_q, first_row)`.
    fn per_f32_rows(
        &self,
        x: &[f32],
        xp: Int8Point,
        mut f: impl FnMut(&[i8], usize) -> Result<(), Error>,
    ) -> Result<(), Error> {
        self.check_rows(x.len())?;
        let mut buf = [0i8; COLS * F32_ROW_MAX];
        let n = self.per_out;
        if n > F32_ROW_MAX {
            return Err(KernelError::BadShape.into());
        }
        for (k, xr) in x.chunks(COLS * n).enumerate() {
            let q = buf.get_mut(..xr.len()).ok_or(KernelError::BadShape)?;
            for (q, &v) in q.iter_mut().zip(xr) {
                *q = xp.quant(v);
            }
            f(q, k * COLS)?;
        }
        Ok(())
    }
}

/// An I32 parameter tensor as whole little-endian words.
fn words<'w>(s: &LeSlice<'w, i32>) -> &'w [[u8; 4]] {
    s.bytes().as_chunks::<4>().0
}

fn emit_for(act: Activation, yp: Int8Point) -> Emit {
    match act {
        Activation::None => Emit::Requant {
            zp: yp.zero_point,
            lo: i8::MIN,
        },
        // ReLU in the quantised domain: clamp at the code of real 0.
        Activation::Relu => Emit::Requant {
            zp: yp.zero_point,
            lo: yp.zero_point,
        },
        Activation::Mish => Emit::Mish(yp),
    }
}

/// The activation scales the int8 path supports: `2⁻⁴⁰ ..= 2⁴⁰`. Within
/// it every dequantised value (at most 255 steps), every product of two
/// scales times an int32 accumulator (attention logits `s_q·s_k·acc`,
/// accumulator dequantisation `s_in·s_w[c]·acc`) and every sum of squares
/// of a row (LayerNorm over ≤ 576 values) is a finite f32, and a product
/// of two scales stays normal. Outside it (e.g. 1e-45 or 3e38) plans would
/// be silently wrong; the quantiser writes scales far inside.
pub const ACT_SCALE_RANGE: core::ops::RangeInclusive<f32> =
    1.0 / (1u64 << 40) as f32..=(1u64 << 40) as f32;
/// The per-channel weight scales the int8 path supports: normal, at most
/// 2⁴⁰ (the quantiser writes `max|w[c]| / 127`, 1 for an all-zero channel).
pub const WEIGHT_SCALE_RANGE: core::ops::RangeInclusive<f32> =
    f32::MIN_POSITIVE..=(1u64 << 40) as f32;
/// The requantisation shifts the kernels support ([`Requant`]'s check;
/// the optimised output stages clamp to the same range).
pub const SHIFT_RANGE: core::ops::RangeInclusive<i32> = -31..=31;
/// The requantisation multipliers the kernels support (Q31, non-negative:
/// [`Requant`]'s check; `quantize_multiplier` gives 0 or `[2³⁰, 2³¹)`).
pub const MULT_RANGE: core::ops::RangeInclusive<i32> = 0..=i32::MAX;

/// Checks every channel's weight scale, multiplier and shift of the
/// quantised weight `name` against the supported ranges, at load: the
/// reference conv kernel refuses a bad one only at plan time, and the
/// optimised linear output stages clamp it silently.
fn check_requant(name: &str, q: &QuantizedView<'_>) -> Result<(), FormatError> {
    let bad = |suffix: &str| FormatError::BadQuantParam {
        name: crate::format::TensorName::concat(name, suffix),
    };
    if !q.scale.iter().all(|s| WEIGHT_SCALE_RANGE.contains(&s)) {
        return Err(bad(SUFFIX_SCALE));
    }
    if !q.mult.iter().all(|m| MULT_RANGE.contains(&m)) {
        return Err(bad(SUFFIX_MULT));
    }
    if !q.shift.iter().all(|s| SHIFT_RANGE.contains(&s)) {
        return Err(bad(SUFFIX_SHIFT));
    }
    Ok(())
}

/// Name `act.<point>.<suffix>`.
fn point_tensor<'w>(
    blob: &Blob<'w>,
    p: Point,
    suffix: &str,
) -> Result<TensorView<'w>, FormatError> {
    let (a, b) = p.name_parts();
    blob.tensor(join(&[ACT_PREFIX, a, b, suffix]).as_str())
}

impl<'w> Backend<'w> for Int8Backend {
    type Act = i8;
    type Linear = Int8Linear<'w>;
    type Norm = Int8Norm<'w>;
    type Table = Int8Table<'w>;
    type Point = Int8Point;

    fn load_linear(
        blob: &Blob<'w>,
        name: &str,
        weight: &[usize],
    ) -> Result<Self::Linear, FormatError> {
        let out = weight.first().copied().unwrap_or(0);
        let per_out = weight.iter().skip(1).product();
        let wname = join(&[name, ".weight"]);
        let q = blob.quantized(wname.as_str())?;
        blob.tensor(wname.as_str())?.shape_check(weight)?;
        check_requant(wname.as_str(), &q)?;
        Ok(Int8Linear {
            w: q.weight,
            scale: q.scale,
            mult: q.mult,
            shift: q.shift,
            bias: i32_of(blob.tensor_with_suffix(name, ".bias")?, &[out])?,
            out,
            per_out,
        })
    }

    fn load_norm(blob: &Blob<'w>, name: &str, d: usize) -> Result<Self::Norm, FormatError> {
        Ok(Int8Norm {
            g: typed(blob.tensor_with_suffix(name, ".weight")?, &[d])?,
            b: typed(blob.tensor_with_suffix(name, ".bias")?, &[d])?,
            d,
        })
    }

    fn load_table(
        blob: &Blob<'w>,
        name: &str,
        rows: usize,
        cols: usize,
    ) -> Result<Self::Table, FormatError> {
        Ok(Int8Table {
            t: typed(blob.tensor(name)?, &[rows, cols])?,
            rows,
            cols,
        })
    }

    fn load_point(blob: &Blob<'w>, p: Point) -> Result<Int8Point, FormatError> {
        let st = point_tensor(blob, p, ACT_SCALE_SUFFIX)?;
        let scale = typed::<f32>(st, &[1])?.get(0).unwrap_or(0.0);
        let zt = point_tensor(blob, p, ACT_ZP_SUFFIX)?;
        let zp = i32_of(zt, &[1])?.get(0).unwrap_or(i32::MAX);
        let bad = |t: TensorView<'_>| FormatError::BadQuantParam {
            name: crate::format::TensorName::new(t.name()),
        };
        let zero_point = i8::try_from(zp).map_err(|_| bad(zt))?;
        if !ACT_SCALE_RANGE.contains(&scale) {
            return Err(bad(st));
        }
        Ok(Int8Point { scale, zero_point })
    }

    fn raster(&mut self, raster: &[u8], y: &mut [i8], yp: Int8Point) -> Result<(), Error> {
        same_len(raster.len(), y.len())?;
        let lut = byte_lut(|b| yp.quant(f32::from(b) / 255.0));
        for (o, &b) in y.iter_mut().zip(raster) {
            *o = lut[usize::from(b)];
        }
        Ok(())
    }

    fn conv(
        &mut self,
        l: &Self::Linear,
        s: Conv2dShape,
        rows: [usize; 2],
        x: &[i8],
        xp: Int8Point,
        y: &mut [i8],
        yp: Int8Point,
        act: Activation,
        _: &mut [f32],
    ) -> Result<(), Error> {
        let n = l.out;
        if n > CONV_OUT_MAX || n != s.out_c {
            return Err(KernelError::BadShape.into());
        }
        let (mut b, mut m, mut sh) = (
            [0i32; CONV_OUT_MAX],
            [0i32; CONV_OUT_MAX],
            [0i32; CONV_OUT_MAX],
        );
        for (o, ((b, m), sh)) in b.iter_mut().zip(&mut m).zip(&mut sh).take(n).enumerate() {
            let (_, bo, mo, so, _) = l.channel(o)?;
            (*b, *m, *sh) = (bo, mo, so);
        }
        let lo = match act {
            Activation::None => i8::MIN,
            Activation::Relu => yp.zero_point,
            Activation::Mish => return Err(KernelError::BadShape.into()),
        };
        let rq = Requant {
            mult: m.get(..n).ok_or(KernelError::ParamLen)?,
            shift: sh.get(..n).ok_or(KernelError::ParamLen)?,
            out_zp: yp.zero_point,
            act_min: lo,
            act_max: i8::MAX,
        };
        let bias = b.get(..n).ok_or(KernelError::ParamLen)?;
        let mut scratch = [0i16; FAST_SCRATCH];
        conv2d_s8_fast_rows(
            s,
            rows,
            x,
            xp.zero_point,
            l.w,
            Some(bias),
            &rq,
            &mut scratch,
            y,
        )?;
        Ok(())
    }

    fn pointwise_row_to_f32(
        &mut self,
        l: &Self::Linear,
        map: MapShape,
        x: &[i8],
        xp: Int8Point,
        row: usize,
        y: &mut [f32],
        _: Int8Point,
        _: &mut [f32],
    ) -> Result<(), Error> {
        let hw = map.h * map.w;
        if l.per_out != map.c || y.len() != l.out * map.w || row >= map.h || x.len() != map.c * hw {
            return Err(KernelError::BadShape.into());
        }
        if map.c > POINTWISE_C_MAX {
            return Err(KernelError::BadShape.into());
        }
        l.check_params()?;
        // Sized for these maps: zeroing the whole FAST_SCRATCH on each of the
        // 112 rows per plan cost ~0.5 M instructions.
        let mut scratch = [0i16; COLS * POINTWISE_C_MAX];
        let (w, out, zp) = (l.w, l.out, xp.zero_point);
        // `inline(always)`: the output stage belongs in the gemm's (per-ISA) loop.
        pointwise_row_s8_acc(
            map,
            x,
            zp,
            w,
            out,
            row,
            &mut scratch,
            #[inline(always)]
            |o: usize, col0: usize, acc: &[i32]| {
                let (b, sw) = (l.bias.get(o).unwrap_or(0), l.scale.get(o).unwrap_or(0.0));
                let s = xp.scale * sw;
                let at = o * map.w + col0;
                for (v, &a) in y
                    .get_mut(at..at + acc.len())
                    .unwrap_or(&mut [])
                    .iter_mut()
                    .zip(acc)
                {
                    *v = a.saturating_add(b) as f32 * s;
                }
            },
        )?;
        Ok(())
    }

    fn linear(
        &mut self,
        l: &Self::Linear,
        x: &[i8],
        xp: Int8Point,
        y: &mut [i8],
        yp: Int8Point,
        act: Activation,
        _: &mut [f32],
    ) -> Result<(), Error> {
        l.rows_s8(x, xp, y, emit_for(act, yp))
    }

    fn linear_from_f32(
        &mut self,
        l: &Self::Linear,
        x: &[f32],
        xp: Int8Point,
        y: &mut [i8],
        yp: Int8Point,
        act: Activation,
        _: &mut [f32],
    ) -> Result<(), Error> {
        let rows = l.check_rows(x.len())?;
        same_len(y.len(), rows * l.out)?;
        let e = emit_for(act, yp);
        l.per_f32_rows(x, xp, |q, k| {
            let yr = y
                .get_mut(k * l.out..(k * l.out + q.len() / l.per_out * l.out))
                .ok_or(KernelError::OutputLen)?;
            l.rows_s8(q, xp, yr, e)
        })
    }

    fn linear_to_f32(
        &mut self,
        l: &Self::Linear,
        x: &[i8],
        xp: Int8Point,
        y: &mut [f32],
        _: Int8Point,
        _: &mut [f32],
    ) -> Result<(), Error> {
        l.rows_to_f32(x, xp, y)
    }

    fn linear_f32(
        &mut self,
        l: &Self::Linear,
        x: &[f32],
        xp: Int8Point,
        y: &mut [f32],
        _: Int8Point,
        _: &mut [f32],
    ) -> Result<(), Error> {
        let rows = l.check_rows(x.len())?;
        same_len(y.len(), rows * l.out)?;
        l.per_f32_rows(x, xp, |q, k| {
            let yr = y
                .get_mut(k * l.out..(k * l.out + q.len() / l.per_out * l.out))
                .ok_or(KernelError::OutputLen)?;
            l.rows_to_f32(q, xp, yr)
        })
    }

    fn add_norm(
        &mut self,
        n: &Self::Norm,
        x: &mut [i8],
        xp: Int8Point,
        r: &[i8],
        rp: Int8Point,
        yp: Int8Point,
        scratch: &mut [f32],
    ) -> Result<(), Error> {
        same_len(x.len(), r.len())?;
        norm_rows(n, x, xp, |j| r.get(j).map(|&c| rp.deq(c)), yp, scratch)
    }

    fn linear_add_norm(
        &mut self,
        l: &Self::Linear,
        h: &[i8],
        hp: Int8Point,
        n: &Self::Norm,
        x: &mut [i8],
        xp: Int8Point,
        _: Int8Point,
        yp: Int8Point,
        scratch: &mut [f32],
    ) -> Result<(), Error> {
        let d = n.d;
        let rows = l.check_rows(h.len())?;
        if l.out != d {
            return Err(KernelError::BadShape.into());
        }
        same_len(x.len(), rows * d)?;
        // Scratch: the branch outputs of one engine block of rows, in f32
        // straight from the accumulators, then norm_rows' own.
        let (y, rest) = scratch
            .split_at_mut_checked(COLS * d)
            .ok_or(KernelError::ScratchLen)?;
        let per = l.per_out;
        let mut r0 = 0;
        while r0 < rows {
            let k = COLS.min(rows - r0);
            let (Some(hr), Some(xr), Some(yr)) = (
                h.get(r0 * per..(r0 + k) * per),
                x.get_mut(r0 * d..(r0 + k) * d),
                y.get_mut(..k * d),
            ) else {
                return Err(KernelError::BadShape.into());
            };
            l.rows_to_f32(hr, hp, yr)?;
            norm_rows(n, xr, xp, |j| yr.get(j).copied(), yp, rest)?;
            r0 += COLS;
        }
        Ok(())
    }

    fn attention(
        &mut self,
        s: AttnShape,
        q: &[i8],
        qp: Int8Point,
        k: &[i8],
        kp: Int8Point,
        v: &[i8],
        vp: Int8Point,
        out: &mut [i8],
        op: Int8Point,
        scratch: &mut [f32],
    ) -> Result<(), Error> {
        attention_s8_fast(s, q, qp.q(), k, kp.q(), v, vp.q(), scratch, op.q(), out)?;
        Ok(())
    }

    fn add(
        &mut self,
        x: &mut [i8],
        xp: Int8Point,
        r: &[i8],
        rp: Int8Point,
        yp: Int8Point,
    ) -> Result<(), Error> {
        if r.is_empty() || !x.len().is_multiple_of(r.len()) {
            return Err(KernelError::InputLen.into());
        }
        isa::vectorised(
            #[inline(always)]
            || {
                for xr in x.chunks_exact_mut(r.len()) {
                    for (a, &b) in xr.iter_mut().zip(r) {
                        *a = yp.quant(xp.deq(*a) + rp.deq(b));
                    }
                }
            },
        );
        Ok(())
    }

    fn load_rows(
        &mut self,
        t: &Self::Table,
        rows: Option<&[u16]>,
        y: &mut [i8],
        yp: Int8Point,
    ) -> Result<(), Error> {
        isa::vectorised(
            #[inline(always)]
            || table_rows(t, rows, y, |_, v| yp.quant(v)),
        )
    }

    fn add_rows(
        &mut self,
        t: &Self::Table,
        rows: Option<&[u16]>,
        x: &mut [i8],
        xp: Int8Point,
        yp: Int8Point,
    ) -> Result<(), Error> {
        isa::vectorised(
            #[inline(always)]
            || table_rows(t, rows, x, |q, v| yp.quant(xp.deq(q) + v)),
        )
    }

    fn copy(&mut self, x: &[i8], xp: Int8Point, y: &mut [i8], yp: Int8Point) -> Result<(), Error> {
        same_len(x.len(), y.len())?;
        if xp == yp {
            y.copy_from_slice(x);
        } else if x.len() > 256 {
            // Long runs (F_bev's regions): each of the 256 codes once.
            let lut = byte_lut(|b| yp.quant(xp.deq(b as i8)));
            for (o, &q) in y.iter_mut().zip(x) {
                *o = lut[usize::from(q as u8)];
            }
        } else {
            for (o, &q) in y.iter_mut().zip(x) {
                *o = yp.quant(xp.deq(q));
            }
        }
        Ok(())
    }

    fn read_f32(&mut self, x: &[i8], xp: Int8Point, y: &mut [f32]) -> Result<(), Error> {
        same_len(x.len(), y.len())?;
        isa::vectorised(
            #[inline(always)]
            || {
                for (o, &q) in y.iter_mut().zip(x) {
                    *o = xp.deq(q);
                }
            },
        );
        Ok(())
    }

    fn observe_f32(&mut self, _: Int8Point, _: &[f32]) {}

    fn sample(
        &mut self,
        fmap: &[i8],
        fp: Int8Point,
        map: MapShape,
        ds: DeformShape,
        refs: &[[f32; 2]],
        offsets: &[[f32; 2]],
        weights: &[f32],
        out: &mut [i8],
        op: Int8Point,
    ) -> Result<(), Error> {
        // One f32 accumulator row per query (map.c ≤ D_MODEL).
        let mut acc = [0.0f32; crate::config::D_MODEL];
        deformable_s8_fast(
            fmap,
            fp.q(),
            map,
            ds,
            refs,
            offsets,
            weights,
            &mut acc,
            op.q(),
            out,
        )?;
        Ok(())
    }

    fn mask_cells(
        &mut self,
        x: &[i8],
        xp: Int8Point,
        m: &[f32],
        y: &mut [i8],
        yp: Int8Point,
    ) -> Result<(), Error> {
        same_len(x.len(), y.len())?;
        if m.is_empty() || !x.len().is_multiple_of(m.len()) {
            return Err(KernelError::InputLen.into());
        }
        isa::vectorised(
            #[inline(always)]
            || {
                for (yr, xr) in y.chunks_exact_mut(m.len()).zip(x.chunks_exact(m.len())) {
                    for ((o, &v), &w) in yr.iter_mut().zip(xr).zip(m) {
                        *o = yp.quant(xp.deq(v) * w);
                    }
                }
            },
        );
        Ok(())
    }

    fn gate_mix(
        &mut self,
        a: &[i8],
        ap: Int8Point,
        b: &[i8],
        bp: Int8Point,
        g: &[f32],
        y: &mut [i8],
        yp: Int8Point,
    ) -> Result<(), Error> {
        same_len(a.len(), y.len())?;
        same_len(b.len(), y.len())?;
        same_len(g.len(), y.len())?;
        isa::vectorised(
            #[inline(always)]
            || {
                for (((o, &a), &b), &g) in y.iter_mut().zip(a).zip(b).zip(g) {
                    *o = yp.quant(ap.deq(a) * g + bp.deq(b) * (1.0 - g));
                }
            },
        );
        Ok(())
    }

    fn modulate(
        &mut self,
        x: &mut [i8],
        xp: Int8Point,
        scale: &[f32],
        shift: &[f32],
        yp: Int8Point,
    ) -> Result<(), Error> {
        same_len(scale.len(), shift.len())?;
        if scale.is_empty() || !x.len().is_multiple_of(scale.len()) {
            return Err(KernelError::InputLen.into());
        }
        isa::vectorised(
            #[inline(always)]
            || {
                for xr in x.chunks_exact_mut(scale.len()) {
                    for ((v, &s), &t) in xr.iter_mut().zip(scale).zip(shift) {
                        *v = yp.quant(xp.deq(*v) * (s + 1.0) + t);
                    }
                }
            },
        );
        Ok(())
    }
}

/// `y` row `k` ← `f(y, table row rows[k])` element-wise (row `k` for `None`).
/// Always inlined: into [`isa::vectorised`]'s instance.
#[inline(always)]
fn table_rows(
    t: &Int8Table<'_>,
    rows: Option<&[u16]>,
    y: &mut [i8],
    f: impl Fn(i8, f32) -> i8,
) -> Result<(), Error> {
    let n = rows.map_or(t.rows, <[u16]>::len);
    if t.cols == 0 || y.len() != n * t.cols {
        return Err(KernelError::OutputLen.into());
    }
    for (k, yr) in y.chunks_exact_mut(t.cols).enumerate() {
        let r = match rows {
            Some(idx) => usize::from(idx.get(k).copied().unwrap_or(u16::MAX)),
            None => k,
        };
        if r >= t.rows {
            return Err(KernelError::InputLen.into());
        }
        let src = t.t.range(r * t.cols, t.cols).ok_or(KernelError::InputLen)?;
        for (q, v) in yr.iter_mut().zip(src.iter()) {
            *q = f(*q, v);
        }
    }
    Ok(())
}

/// `x ← LayerNorm(x + r)` per row of `n.d`, `r(j)` the residual's value at
/// flat index `j` (None: shape mismatch), the sum in f32, the result
/// quantised at `yp`.
fn norm_rows(
    n: &Int8Norm<'_>,
    x: &mut [i8],
    xp: Int8Point,
    r: impl Fn(usize) -> Option<f32>,
    yp: Int8Point,
    scratch: &mut [f32],
) -> Result<(), Error> {
    let d = n.d;
    if d == 0 || !x.len().is_multiple_of(d) {
        return Err(KernelError::BadShape.into());
    }
    // Scratch: the summed row, its normalisation, gain, bias.
    let (sum, rest) = scratch
        .split_at_mut_checked(d)
        .ok_or(KernelError::ScratchLen)?;
    let (out, rest) = rest
        .split_at_mut_checked(d)
        .ok_or(KernelError::ScratchLen)?;
    let (g, rest) = rest
        .split_at_mut_checked(d)
        .ok_or(KernelError::ScratchLen)?;
    let b = rest.get_mut(..d).ok_or(KernelError::ScratchLen)?;
    crate::kernels::F32Source::decode(&n.g, 0, g)?;
    crate::kernels::F32Source::decode(&n.b, 0, b)?;
    let row = RowsShape { rows: 1, cols: d };
    // Rows by index (not `chunks_exact(d).zip(..)`, whose out-of-line
    // `Zip::new` keeps a divide-by-zero panic path in the image).
    let rows = x.len().checked_div(d).ok_or(KernelError::BadShape)?;
    // Row `i` (`xr`) plus its residual, into `sum`.
    let add = |i: usize, xr: &[i8], sum: &mut [f32]| -> Result<(), Error> {
        for (j, (s, &a)) in sum.iter_mut().zip(xr).enumerate() {
            *s = xp.deq(a) + r(i * d + j).ok_or(KernelError::BadShape)?;
        }
        Ok(())
    };
    let store = |xr: &mut [i8], out: &[f32]| {
        for (q, &v) in xr.iter_mut().zip(out) {
            *q = yp.quant(v);
        }
    };
    // Rows normalised 4 at a time (x86_64), then the rest one by one.
    #[cfg_attr(not(target_arch = "x86_64"), allow(unused_mut))]
    let mut i0 = 0;
    // x86_64: the model's rows 4 at a time, normalised side by side (their
    // sums are dependent add chains) in a 1 KiB block on the stack; the
    // Cortex-M7 stack stays as it is.
    #[cfg(target_arch = "x86_64")]
    if d == crate::config::D_MODEL {
        use crate::kernels::opt::norm::{layer_norm_rows4, ROWS4};
        let mut blk = [[0.0f32; crate::config::D_MODEL]; ROWS4];
        while i0 + ROWS4 <= rows {
            let Some(xb) = x.get_mut(i0 * d..(i0 + ROWS4) * d) else {
                return Err(KernelError::BadShape.into());
            };
            let xb = xb.as_chunks_mut::<{ crate::config::D_MODEL }>().0;
            for ((k, xr), s) in xb.iter().enumerate().zip(&mut blk) {
                add(i0 + k, xr, s)?;
            }
            layer_norm_rows4(&mut blk, g, b, LN_EPS)?;
            for (xr, o) in xb.iter_mut().zip(&blk) {
                store(xr, o);
            }
            i0 += ROWS4;
        }
    }
    for i in i0..rows {
        let Some(xr) = x.get_mut(i * d..(i + 1) * d) else {
            return Err(KernelError::BadShape.into());
        };
        add(i, xr, sum)?;
        layer_norm_f32(row, sum, g, b, LN_EPS, out)?;
        store(xr, out);
    }
    Ok(())
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::kernels::{linear_s8, quantize_multiplier, LinearShape};

    /// The little-endian bytes of two 4-byte values.
    fn le<T: Copy>(v: [T; 2], bytes: fn(T) -> [u8; 4]) -> [u8; 8] {
        let mut out = [0u8; 8];
        for (o, x) in out.chunks_exact_mut(4).zip(v) {
            o.copy_from_slice(&bytes(x));
        }
        out
    }

    #[test]
    fn linear_matches_the_kernel_and_pointwise_row_an_integer_reference() {
        // 3 → 2 layer; input point (0.05, zp 3), output point (0.1, zp −7).
        let w: [i8; 6] = [10, -20, 127, -128, 5, 0];
        let sw = [0.01f32, 0.02];
        let (xp, yp) = (
            Int8Point {
                scale: 0.05,
                zero_point: 3,
            },
            Int8Point {
                scale: 0.1,
                zero_point: -7,
            },
        );
        let mut m = [0i32; 2];
        let mut sh = [0i32; 2];
        for c in 0..2 {
            let r = f64::from(xp.scale) * f64::from(sw[c]) / f64::from(yp.scale);
            (m[c], sh[c]) = quantize_multiplier(r).unwrap();
        }
        let bias = [100i32, -3000];
        let (sb, mb, shb, bb) = (
            le(sw, f32::to_le_bytes),
            le(m, i32::to_le_bytes),
            le(sh, i32::to_le_bytes),
            le(bias, i32::to_le_bytes),
        );
        let l = Int8Linear {
            w: &w,
            scale: LeSlice::from_le_bytes(&sb).unwrap(),
            mult: LeSlice::from_le_bytes(&mb).unwrap(),
            shift: LeSlice::from_le_bytes(&shb).unwrap(),
            bias: LeSlice::from_le_bytes(&bb).unwrap(),
            out: 2,
            per_out: 3,
        };
        let x: [i8; 6] = [-128, 127, 0, 50, -60, 3];
        let mut be = Int8Backend;
        for (act, lo) in [
            (Activation::None, i8::MIN),
            (Activation::Relu, yp.zero_point),
        ] {
            let mut got = [0i8; 4];
            be.linear(&l, &x, xp, &mut got, yp, act, &mut []).unwrap();
            let mut want = [0i8; 4];
            let rq = Requant {
                mult: &m,
                shift: &sh,
                out_zp: yp.zero_point,
                act_min: lo,
                act_max: 127,
            };
            let s = LinearShape {
                rows: 2,
                in_dim: 3,
                out_dim: 2,
            };
            linear_s8(s, &x, xp.zero_point, &w, Some(&bias), &rq, &mut want).unwrap();
            assert_eq!(got, want);
        }
        // Float output: exactly (Σ (x − zp)·w + b) · s_in · s_w, by hand.
        let mut f = [0.0f32; 4];
        be.linear_to_f32(&l, &x, xp, &mut f, yp, &mut []).unwrap();
        for r in 0..2 {
            for o in 0..2 {
                let acc: i32 = (0..3)
                    .map(|i| (i32::from(x[r * 3 + i]) - 3) * i32::from(w[o * 3 + i]))
                    .sum::<i32>()
                    + bias[o];
                assert_eq!(f[r * 2 + o], acc as f32 * (xp.scale * sw[o]));
            }
        }
        // Pointwise row over a CHW map (c = 3, h = 2, w = 2): row 1.
        let map = MapShape { c: 3, h: 2, w: 2 };
        let fm: [i8; 12] = [1, 2, 3, 4, -5, -6, -7, -8, 9, 10, 11, 12];
        let mut y = [0.0f32; 4];
        be.pointwise_row_to_f32(&l, map, &fm, xp, 1, &mut y, yp, &mut [])
            .unwrap();
        for o in 0..2 {
            for col in 0..2 {
                let acc: i32 = (0..3)
                    .map(|c| (i32::from(fm[c * 4 + 2 + col]) - 3) * i32::from(w[o * 3 + c]))
                    .sum::<i32>()
                    + bias[o];
                assert_eq!(y[o * 2 + col], acc as f32 * (xp.scale * sw[o]));
            }
        }
    }

    #[test]
    fn linear_add_norm_sums_the_unrounded_branch_then_norms() {
        // 3 → 4 layer, d = 4, 6 rows (one full engine block of COLS and a
        // tail of 2). Reference by hand: the branch output
        // (Σ (h − zp)·w + b)·s_in·s_w unrounded, plus the dequantised
        // residual, LayerNorm in f64, quantised at the output point.
        let w: [i8; 12] = [10, -20, 127, -128, 5, 0, 33, -1, 64, 7, -90, 45];
        let sw = [0.01f32, 0.02, 0.005, 0.015];
        let bias = [100i32, -3000, 7, 250];
        let g = [1.0f32, 0.5, 2.0, -1.0];
        let beta = [0.0f32, 0.1, -0.2, 0.3];
        let bytes4 = |v: [f32; 4]| {
            let mut o = [0u8; 16];
            for (c, x) in o.chunks_exact_mut(4).zip(v) {
                c.copy_from_slice(&x.to_le_bytes());
            }
            o
        };
        let mut bb = [0u8; 16];
        for (c, x) in bb.chunks_exact_mut(4).zip(bias) {
            c.copy_from_slice(&x.to_le_bytes());
        }
        let (sb, gb, betab, zeros) = (bytes4(sw), bytes4(g), bytes4(beta), [0u8; 16]);
        let l = Int8Linear {
            w: &w,
            scale: LeSlice::from_le_bytes(&sb).unwrap(),
            // Unused on this path: the branch output is never requantised.
            mult: LeSlice::from_le_bytes(&zeros).unwrap(),
            shift: LeSlice::from_le_bytes(&zeros).unwrap(),
            bias: LeSlice::from_le_bytes(&bb).unwrap(),
            out: 4,
            per_out: 3,
        };
        let n = Int8Norm {
            g: LeSlice::from_le_bytes(&gb).unwrap(),
            b: LeSlice::from_le_bytes(&betab).unwrap(),
            d: 4,
        };
        let pt = |scale, zero_point| Int8Point { scale, zero_point };
        let (hp, xp, op, yp) = (pt(0.05, 3), pt(0.02, -5), pt(0.1, 0), pt(0.03, 2));
        let h: [i8; 18] = [
            -128, 127, 0, 50, -60, 3, 1, 2, 3, -7, 99, -100, 12, 13, -14, 88, 0, -1,
        ];
        let x0: [i8; 24] = [
            5, -5, 100, -100, 0, 1, 2, 3, 127, -128, 64, -64, 9, 8, 7, 6, -1, -2, -3, -4, 30, -30,
            60, -60,
        ];
        let mut x = x0;
        let mut scratch = [0.0f32; crate::backend::SCRATCH_LEN];
        Int8Backend
            .linear_add_norm(&l, &h, hp, &n, &mut x, xp, op, yp, &mut scratch)
            .unwrap();
        let mut exact = 0;
        for r in 0..6 {
            let sum: [f64; 4] = core::array::from_fn(|o| {
                let acc: i32 = (0..3)
                    .map(|i| (i32::from(h[r * 3 + i]) - 3) * i32::from(w[o * 3 + i]))
                    .sum::<i32>()
                    + bias[o];
                f64::from(acc as f32 * (hp.scale * sw[o]))
                    + f64::from(i32::from(x0[r * 4 + o]) + 5) * 0.02f64
            });
            let mean = sum.iter().sum::<f64>() / 4.0;
            let var = sum.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / 4.0;
            for o in 0..4 {
                let v = (sum[o] - mean) / libm::sqrt(var + f64::from(LN_EPS)) * f64::from(g[o])
                    + f64::from(beta[o]);
                let want = (libm::round(v / 0.03) + 2.0).clamp(-128.0, 127.0) as i32;
                let got = i32::from(x[r * 4 + o]);
                assert!((got - want).abs() <= 1, "row {r} out {o}: {got} vs {want}");
                exact += usize::from(got == want);
            }
        }
        assert!(exact >= 22, "{exact} of 24 codes exact");
        // Wrong shapes are errors: a residual of another row count, a
        // layer whose width is not the norm's.
        let mut short = [0i8; 20];
        assert!(Int8Backend
            .linear_add_norm(&l, &h, hp, &n, &mut short, xp, op, yp, &mut scratch)
            .is_err());
        let n3 = Int8Norm { d: 3, ..n };
        assert!(Int8Backend
            .linear_add_norm(&l, &h, hp, &n3, &mut x, xp, op, yp, &mut scratch)
            .is_err());
    }

    #[test]
    fn code_maps_equal_the_rounded_float_expression() {
        // Every input code, long enough for the lookup table, against an
        // f64 reference of round(x·s_x / s_y) + zp (away from ties: the
        // scales are chosen so no value lands within 1e-4 of a half).
        let (xp, yp) = (
            Int8Point {
                scale: 0.0371,
                zero_point: -9,
            },
            Int8Point {
                scale: 0.0523,
                zero_point: 17,
            },
        );
        let mut x = [0i8; 512];
        for (i, v) in x.iter_mut().enumerate() {
            *v = (i as u8).wrapping_mul(37) as i8;
        }
        let refq = |v: f64, s: f64, zp: i8| {
            let t = v / s;
            assert!((t - libm::floor(t) - 0.5).abs() > 1e-4, "tie-ish {t}");
            (libm::round(t) as i32 + i32::from(zp)).clamp(-128, 127) as i8
        };
        for n in [512, 200] {
            let mut y = [0i8; 512];
            Int8Backend.copy(&x[..n], xp, &mut y[..n], yp).unwrap();
            for (&q, &o) in x.iter().zip(&y).take(n) {
                let v = f64::from(i32::from(q) + 9) * 0.0371;
                assert_eq!(o, refq(v, 0.0523, 17), "code {q}, len {n}");
            }
        }
        // The raster: byte / 255 quantised.
        let mut r = [0u8; 512];
        for (i, v) in r.iter_mut().enumerate() {
            *v = (i as u8).wrapping_mul(11);
        }
        let mut y = [0i8; 512];
        Int8Backend.raster(&r, &mut y, yp).unwrap();
        for (&b, &o) in r.iter().zip(&y) {
            assert_eq!(o, refq(f64::from(b) / 255.0, 0.0523, 17), "byte {b}");
        }
    }
}
