//! Test helpers: a small deterministic xorshift PRNG, and conversions into
//! the caller's fixed storage (the core's tests use no heap either).

use crate::format::f16;
use crate::kernels::QParams;

/// xorshift64* generator; deterministic test data without dependencies.
pub(crate) struct Rng(u64);

impl Rng {
    pub(crate) fn new(seed: u64) -> Self {
        Rng(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1)
    }

    pub(crate) fn next_u64(&mut self) -> u64 {
        let mut x = self.0;
        x ^= x >> 12;
        x ^= x << 25;
        x ^= x >> 27;
        self.0 = x;
        x.wrapping_mul(0x2545_F491_4F6C_DD1D)
    }

    pub(crate) fn next_u32(&mut self) -> u32 {
        (self.next_u64() >> 32) as u32
    }

    /// Uniform in `[lo, hi]` (inclusive).
    pub(crate) fn range_i32(&mut self, lo: i32, hi: i32) -> i32 {
        let span = (i64::from(hi) - i64::from(lo) + 1) as u64;
        (i64::from(lo) + (self.next_u64() % span) as i64) as i32
    }

    /// Uniform in `[lo, hi]` (inclusive).
    pub(crate) fn range_usize(&mut self, lo: usize, hi: usize) -> usize {
        lo + (self.next_u64() % (hi - lo + 1) as u64) as usize
    }

    /// Uniform in `[lo, hi)`.
    pub(crate) fn range_f64(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * ((self.next_u64() >> 11) as f64 / (1u64 << 53) as f64)
    }

    pub(crate) fn f32(&mut self, lo: f32, hi: f32) -> f32 {
        self.range_f64(f64::from(lo), f64::from(hi)) as f32
    }

    pub(crate) fn i8(&mut self) -> i8 {
        self.next_u32() as i8
    }

    /// Fills `out` with uniform draws in `[lo, hi)`, in order.
    pub(crate) fn fill_f32<'a>(&mut self, out: &'a mut [f32], lo: f32, hi: f32) -> &'a [f32] {
        out.iter_mut().for_each(|v| *v = self.f32(lo, hi));
        out
    }

    /// Fills `out` with uniform `i8` draws, in order.
    pub(crate) fn fill_i8<'a>(&mut self, out: &'a mut [i8]) -> &'a [i8] {
        out.iter_mut().for_each(|v| *v = self.i8());
        out
    }
}

/// `x` widened to f64 into `out[..x.len()]`.
pub(crate) fn widen<'a>(x: &[f32], out: &'a mut [f64]) -> &'a [f64] {
    let out = &mut out[..x.len()];
    out.iter_mut().zip(x).for_each(|(o, &v)| *o = f64::from(v));
    out
}

/// Real value `scale · (q − zero_point)` of `q`, in f64 (independent of the
/// kernels' f32 dequantisation).
pub(crate) fn real(q: i8, p: QParams) -> f64 {
    f64::from(p.scale) * (f64::from(q) - f64::from(p.zero_point))
}

/// [`real`] of each `x` into `out[..x.len()]`.
pub(crate) fn dequant<'a>(x: &[i8], p: QParams, out: &'a mut [f64]) -> &'a [f64] {
    let out = &mut out[..x.len()];
    out.iter_mut().zip(x).for_each(|(o, &q)| *o = real(q, p));
    out
}

/// Little-endian f32 bytes of `v`, as a blob stores them, into `out[..4·len]`.
pub(crate) fn le_f32<'a>(v: &[f32], out: &'a mut [u8]) -> &'a [u8] {
    let out = &mut out[..4 * v.len()];
    for (o, x) in out.chunks_exact_mut(4).zip(v) {
        o.copy_from_slice(&x.to_le_bytes());
    }
    out
}

/// Little-endian f16 bytes of `v` (rounded to nearest) into `out[..2·len]`.
pub(crate) fn le_f16<'a>(v: &[f32], out: &'a mut [u8]) -> &'a [u8] {
    let out = &mut out[..2 * v.len()];
    for (o, &x) in out.chunks_exact_mut(2).zip(v) {
        o.copy_from_slice(&f16::from_f32(x).to_le_bytes());
    }
    out
}

/// Independent exact reference of the requantisation: round(acc · mult ·
/// 2^(shift − 31)) with gemmlowp's two roundings written as i128 arithmetic
/// (first nearest with ties toward +inf, then nearest with ties away from 0).
pub(crate) fn ref_mbqm(acc: i32, mult: i32, shift: i32) -> i32 {
    let left = shift.max(0);
    let right = (-shift).max(0);
    let a = (i128::from(acc) << left).clamp(i32::MIN as i128, i32::MAX as i128);
    let d = 1i128 << 31;
    let hi = (a * i128::from(mult) + d / 2).div_euclid(d);
    let hi = hi.clamp(i32::MIN as i128, i32::MAX as i128);
    if right == 0 {
        return hi as i32;
    }
    let d = 1i128 << right;
    let r = if hi >= 0 {
        (hi + d / 2) / d
    } else {
        -((-hi + d / 2) / d)
    };
    r as i32
}

/// Output stage reference: i64 accumulator saturated to i32 (the kernels'
/// saturating bias add), [`ref_mbqm`], + zero point, clamp.
pub(crate) fn ref_requant(acc: i64, m: i32, s: i32, zp: i8, lo: i8, hi: i8) -> i8 {
    let acc = acc.clamp(i64::from(i32::MIN), i64::from(i32::MAX)) as i32;
    let v = i64::from(ref_mbqm(acc, m, s)) + i64::from(zp);
    v.clamp(i64::from(lo), i64::from(hi)) as i8
}

/// Bit-identical, or both NaN (libm ports are compared bit for bit, but
/// NaN payloads are not part of the contract).
pub(crate) fn same_f32(a: f32, b: f32) -> bool {
    a.to_bits() == b.to_bits() || (a.is_nan() && b.is_nan())
}

/// Calls `f` on the f32s of `bits` in batches of at most 1024 (sweeps of
/// bit patterns through a kernel, without a heap).
pub(crate) fn in_batches(bits: impl Iterator<Item = u32>, mut f: impl FnMut(&[f32])) {
    let mut buf = [0.0f32; 1024];
    let mut n = 0;
    for b in bits {
        if let Some(v) = buf.get_mut(n) {
            *v = f32::from_bits(b);
            n += 1;
        }
        if n == buf.len() {
            f(&buf);
            n = 0;
        }
    }
    f(buf.get(..n).unwrap_or(&[]));
}

/// Every `step`-th f32 bit pattern (`step` a power of two) of the whole
/// range, both signs, NaN and inf included, each block's low bits varied.
pub(crate) fn strided_bits(step: u32) -> impl Iterator<Item = u32> {
    (0..=u32::MAX / step).map(move |i| i.wrapping_mul(step) | (i.wrapping_mul(0x9e37) & (step - 1)))
}

/// The bit patterns within `±d` ulps of each of `edges`, both signs.
pub(crate) fn around(edges: &[u32], d: i32) -> impl Iterator<Item = u32> + '_ {
    edges.iter().flat_map(move |&b| {
        (-d..=d).flat_map(move |o| {
            let m = b.wrapping_add_signed(o) & 0x7fff_ffff;
            [m, m | 0x8000_0000]
        })
    })
}
