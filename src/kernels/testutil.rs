//! Test helpers: a small deterministic xorshift PRNG.

extern crate std;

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

    /// Fills `out` as [`Rng::vec_f32`] would (the same draws), in the
    /// caller's fixed storage.
    pub(crate) fn fill_f32<'a>(&mut self, out: &'a mut [f32], lo: f32, hi: f32) -> &'a [f32] {
        out.iter_mut().for_each(|v| *v = self.f32(lo, hi));
        out
    }

    /// Fills `out` as [`Rng::vec_i8`] would.
    pub(crate) fn fill_i8<'a>(&mut self, out: &'a mut [i8]) -> &'a [i8] {
        out.iter_mut().for_each(|v| *v = self.i8());
        out
    }

    pub(crate) fn vec_f32(&mut self, n: usize, lo: f32, hi: f32) -> std::vec::Vec<f32> {
        (0..n).map(|_| self.f32(lo, hi)).collect()
    }

    pub(crate) fn vec_i8(&mut self, n: usize) -> std::vec::Vec<i8> {
        (0..n).map(|_| self.i8()).collect()
    }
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
