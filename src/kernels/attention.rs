//! Multi-head scaled dot-product attention core (projections are separate
//! [`super::linear_f32`] / [`super::linear_s8`] calls):
//!
//! `out[i][h] = Σ_j softmax_j(q[i][h] · k[j][h] / √dh) · v[j][h]`
//!
//! with `Q [nq][d]`, `K [nk][d]`, `V [nk][d]`, `out [nq][d]`, head `h` owning
//! features `h·dh .. (h+1)·dh`, `dh = d / heads` (PyTorch
//! `MultiheadAttention` head split). Scores for one (query, head) pair at a
//! time live in the caller's scratch of [`attention_scratch_len`] floats.
//!
//! Order of operations (both variants): `score_j = dot_j · scale`, softmax as
//! [`super::softmax_rows_f32`], then per output feature `Σ_j p_j · v_j` in
//! key order from 0.0.

use super::activation::softmax_row;
use super::linear::dot_f32;
use super::requant::quantize_f32;
use super::{expect_len, mul, KernelError, QParams, MAX_DOT_LEN};

/// Shape of an attention call.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct AttnShape {
    /// Queries (may be 0).
    pub nq: usize,
    /// Keys / values (≥ 1).
    pub nk: usize,
    /// Model width (≥ 1, divisible by `heads`).
    pub d: usize,
    /// Heads (≥ 1).
    pub heads: usize,
}

/// Scratch floats needed by [`attention_f32`] / [`attention_s8`]: one score
/// row (`nk`). Independent of `nq` and `heads` because (query, head) pairs
/// are processed one at a time; the parameters are kept so callers need not
/// change if a batched kernel needs more.
pub const fn attention_scratch_len(nq: usize, nk: usize, heads: usize) -> usize {
    let _ = (nq, heads);
    nk
}

impl AttnShape {
    /// Validates shape and lengths; returns the head width.
    pub(crate) fn check(
        &self,
        q: usize,
        k: usize,
        v: usize,
        scratch: usize,
        out: usize,
    ) -> Result<usize, KernelError> {
        if self.nk == 0 || self.d == 0 || self.heads == 0 || !self.d.is_multiple_of(self.heads) {
            return Err(KernelError::BadShape);
        }
        let qn = mul(self.nq, self.d)?;
        let kn = mul(self.nk, self.d)?;
        expect_len(q, qn, KernelError::InputLen)?;
        expect_len(k, kn, KernelError::InputLen)?;
        expect_len(v, kn, KernelError::InputLen)?;
        if scratch < attention_scratch_len(self.nq, self.nk, self.heads) {
            return Err(KernelError::ScratchLen);
        }
        expect_len(out, qn, KernelError::OutputLen)?;
        Ok(self.d / self.heads)
    }
}

/// The features of head `h` in a row (always in range after `check`; the
/// empty fallback is unreachable and only avoids a panic path).
#[inline]
fn head<T>(row: &[T], h: usize, dh: usize) -> &[T] {
    row.get(h * dh..(h + 1) * dh).unwrap_or(&[])
}

/// Row `i` of a `[n][d]` matrix (in range after `check`; like [`head`],
/// the empty fallback only keeps a panic path out of the firmware).
#[inline]
fn row<T>(m: &[T], i: usize, d: usize) -> &[T] {
    m.get(i * d..(i + 1) * d).unwrap_or(&[])
}

/// The shared driver: for every (query, head) fills `scores` via `score`,
/// applies the softmax, then stores each output feature via `emit(i, c, p)`
/// where `p` are the probabilities and `c` the absolute feature index.
fn attention_loop(
    s: &AttnShape,
    dh: usize,
    scratch: &mut [f32],
    mut score: impl FnMut(usize, usize, usize) -> f32,
    mut emit: impl FnMut(usize, usize, &[f32]),
) {
    let scores = scratch.get_mut(..s.nk).unwrap_or(&mut []);
    for i in 0..s.nq {
        for h in 0..s.heads {
            for (j, sc) in scores.iter_mut().enumerate() {
                *sc = score(i, h, j);
            }
            softmax_row(scores);
            for c in h * dh..(h + 1) * dh {
                emit(i, c, scores);
            }
        }
    }
}

/// f32 attention; `scale = 1 / sqrtf(dh)`.
// Indexing cannot panic: i < nq, j < nk, c < d after `check`.
pub fn attention_f32(
    s: AttnShape,
    q: &[f32],
    k: &[f32],
    v: &[f32],
    scratch: &mut [f32],
    out: &mut [f32],
) -> Result<(), KernelError> {
    let dh = s.check(q.len(), k.len(), v.len(), scratch.len(), out.len())?;
    let scale = 1.0 / libm::sqrtf(dh as f32);
    let d = s.d;
    attention_loop(
        &s,
        dh,
        scratch,
        |i, h, j| {
            dot_f32(
                head(&q[i * d..(i + 1) * d], h, dh),
                head(&k[j * d..(j + 1) * d], h, dh),
            ) * scale
        },
        |i, c, p| {
            out[i * d + c] = p
                .iter()
                .enumerate()
                .fold(0.0f32, |acc, (j, &pj)| acc + pj * v[j * d + c]);
        },
    );
    Ok(())
}

/// Exact `Σ (a − za) · (b − zb)`; `len ≤ MAX_DOT_LEN` keeps it in int32.
#[inline]
pub(crate) fn dot_s8_asym(a: &[i8], za: i8, b: &[i8], zb: i8) -> i32 {
    let (za, zb) = (i32::from(za), i32::from(zb));
    a.iter().zip(b).fold(0i32, |acc, (&x, &y)| {
        acc + (i32::from(x) - za) * (i32::from(y) - zb)
    })
}

/// int8 attention: Q, K, V int8 with per-tensor [`QParams`]; exact int32
/// head dot products `Σ (q − zq)(k − zk)`, scores
/// `dot as f32 · ((sq · sk) · (1 / sqrtf(dh)))` in f32, f32 softmax, output
/// `o = Σ_j p_j · (v_j − zv) as f32` then `quantize_f32(o · sv, out_q)`.
#[allow(clippy::too_many_arguments)]
pub fn attention_s8(
    s: AttnShape,
    q: &[i8],
    q_q: QParams,
    k: &[i8],
    k_q: QParams,
    v: &[i8],
    v_q: QParams,
    scratch: &mut [f32],
    out_q: QParams,
    out: &mut [i8],
) -> Result<(), KernelError> {
    let dh = s.check(q.len(), k.len(), v.len(), scratch.len(), out.len())?;
    if dh > MAX_DOT_LEN {
        return Err(KernelError::BadShape);
    }
    for p in [q_q, k_q, v_q, out_q] {
        p.check()?;
    }
    let alpha = (q_q.scale * k_q.scale) * (1.0 / libm::sqrtf(dh as f32));
    let zv = i32::from(v_q.zero_point);
    let d = s.d;
    attention_loop(
        &s,
        dh,
        scratch,
        |i, h, j| {
            let qi = head(row(q, i, d), h, dh);
            let kj = head(row(k, j, d), h, dh);
            dot_s8_asym(qi, q_q.zero_point, kj, k_q.zero_point) as f32 * alpha
        },
        |i, c, p| {
            let o = p.iter().enumerate().fold(0.0f32, |acc, (j, &pj)| {
                let vj = v.get(j * d + c).map_or(0, |&x| i32::from(x) - zv);
                acc + pj * vj as f32
            });
            if let Some(o_ic) = out.get_mut(i * d + c) {
                *o_ic = quantize_f32(o * v_q.scale, out_q.scale, out_q.zero_point);
            }
        },
    );
    Ok(())
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::kernels::opt::isa::Isa;
    use crate::kernels::opt::{attention_s8_fast, attention_s8_fast_isa, AttnArgs};
    use crate::kernels::testutil::{real, Rng};

    // Bounds of `random_shape`, for the tests' fixed storage.
    const MAX_NQ: usize = 6;
    const MAX_NK: usize = 12;
    const MAX_D: usize = 4 * 16;

    /// Textbook f64 reference over real-valued Q, K, V (element `i` of each
    /// given by the closure), into `out[..nq·d]`.
    fn ref_attn(
        s: AttnShape,
        q: impl Fn(usize) -> f64,
        k: impl Fn(usize) -> f64,
        v: impl Fn(usize) -> f64,
        out: &mut [f64],
    ) -> &[f64] {
        let dh = s.d / s.heads;
        let out = &mut out[..s.nq * s.d];
        out.fill(0.0);
        let (mut sc, mut e) = ([0.0f64; MAX_NK], [0.0f64; MAX_NK]);
        let (sc, e) = (&mut sc[..s.nk], &mut e[..s.nk]);
        for i in 0..s.nq {
            for h in 0..s.heads {
                for (j, scj) in sc.iter_mut().enumerate() {
                    *scj = (0..dh)
                        .map(|c| q(i * s.d + h * dh + c) * k(j * s.d + h * dh + c))
                        .sum::<f64>()
                        / libm::sqrt(dh as f64);
                }
                let m = sc.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                for (ej, x) in e.iter_mut().zip(sc.iter()) {
                    *ej = libm::exp(x - m);
                }
                let z: f64 = e.iter().sum();
                for c in 0..dh {
                    out[i * s.d + h * dh + c] =
                        (0..s.nk).map(|j| e[j] / z * v(j * s.d + h * dh + c)).sum();
                }
            }
        }
        out
    }

    fn random_shape(rng: &mut Rng) -> AttnShape {
        let heads = rng.range_usize(1, 4);
        AttnShape {
            nq: rng.range_usize(0, MAX_NQ),
            nk: rng.range_usize(1, MAX_NK),
            d: heads * rng.range_usize(1, MAX_D / 4),
            heads,
        }
    }

    #[test]
    fn f32_matches_f64() {
        let mut rng = Rng::new(9);
        for _ in 0..60 {
            let s = random_shape(&mut rng);
            let (mut q, mut k, mut v) = (
                [0.0f32; MAX_NQ * MAX_D],
                [0.0f32; MAX_NK * MAX_D],
                [0.0f32; MAX_NK * MAX_D],
            );
            let q = rng.fill_f32(&mut q[..s.nq * s.d], -2.0, 2.0);
            let k = rng.fill_f32(&mut k[..s.nk * s.d], -2.0, 2.0);
            let v = rng.fill_f32(&mut v[..s.nk * s.d], -2.0, 2.0);
            let mut scratch = [0.0; MAX_NK];
            let scratch = &mut scratch[..attention_scratch_len(s.nq, s.nk, s.heads)];
            let mut out = [0.0; MAX_NQ * MAX_D];
            let out = &mut out[..s.nq * s.d];
            attention_f32(s, q, k, v, scratch, out).unwrap();
            let mut r = [0.0; MAX_NQ * MAX_D];
            let f = |x: &[f32], i: usize| f64::from(x[i]);
            let r = ref_attn(s, |i| f(q, i), |i| f(k, i), |i| f(v, i), &mut r);
            for (a, e) in out.iter().zip(r) {
                assert!((f64::from(*a) - e).abs() < 1e-5, "{s:?}: {a} vs {e}");
            }
        }
    }

    #[test]
    fn s8_within_one_lsb_of_dequantised_reference() {
        let mut rng = Rng::new(10);
        for _ in 0..60 {
            let s = random_shape(&mut rng);
            let qp = |rng: &mut Rng| QParams {
                scale: rng.f32(0.005, 0.03),
                zero_point: rng.i8(),
            };
            let (qq, kq, vq) = (qp(&mut rng), qp(&mut rng), qp(&mut rng));
            let oq = QParams {
                scale: rng.f32(0.005, 0.02),
                zero_point: rng.i8(),
            };
            let (mut q, mut k, mut v) = (
                [0i8; MAX_NQ * MAX_D],
                [0i8; MAX_NK * MAX_D],
                [0i8; MAX_NK * MAX_D],
            );
            let q = rng.fill_i8(&mut q[..s.nq * s.d]);
            let k = rng.fill_i8(&mut k[..s.nk * s.d]);
            let v = rng.fill_i8(&mut v[..s.nk * s.d]);
            let mut scratch = [0.0; MAX_NK];
            let scratch = &mut scratch[..s.nk];
            let mut out = [0i8; MAX_NQ * MAX_D];
            let out = &mut out[..s.nq * s.d];
            attention_s8(s, q, qq, k, kq, v, vq, scratch, oq, out).unwrap();
            // The optimised kernel at every level: the same bits (so the
            // same checks below).
            for isa in Isa::available() {
                let mut fast = [0i8; MAX_NQ * MAX_D];
                let fast = &mut fast[..out.len()];
                let args = AttnArgs {
                    s,
                    q,
                    q_q: qq,
                    k,
                    k_q: kq,
                    v,
                    v_q: vq,
                    out_q: oq,
                };
                attention_s8_fast_isa(isa, args, scratch, fast).unwrap();
                assert_eq!(fast, &out[..], "{s:?}: fast kernel, {isa:?}");
            }
            let mut r = [0.0; MAX_NQ * MAX_D];
            let r = ref_attn(
                s,
                |i| real(q[i], qq),
                |i| real(k[i], kq),
                |i| real(v[i], vq),
                &mut r,
            );
            for (&a, e) in out.iter().zip(r) {
                let eq = (libm::round(e / f64::from(oq.scale)) + f64::from(oq.zero_point))
                    .clamp(-128.0, 127.0);
                assert!((f64::from(a) - eq).abs() <= 1.0, "{s:?}: {a} vs {eq}");
            }
        }
    }

    /// The widest head the fast kernel takes (64) and the model's (16, its
    /// constant-width path) at the extremes of the score identity (|q − zq|
    /// = 255, |k| = 128, zk = ±128 / 127), every level against the
    /// reference.
    #[test]
    fn fast_extreme_heads_match_the_reference() {
        let mut rng = Rng::new(12);
        for case in 0..8 {
            let s = AttnShape {
                nq: 2,
                nk: 3,
                d: 128,
                heads: [2, 8][case / 4],
            };
            let case = case % 4;
            let (mut q, mut k, mut v) = ([-128i8; 256], [127i8; 384], [0i8; 384]);
            if case % 2 == 1 {
                k.iter_mut().step_by(3).for_each(|x| *x = -128);
                rng.fill_i8(&mut q[128..]);
            }
            rng.fill_i8(&mut v);
            let zp = [(127, -128), (127, 127), (-128, -128), (0, 5)][case];
            let p = |zero_point| QParams {
                scale: 0.002,
                zero_point,
            };
            let (qq, kq, vq, oq) = (p(zp.0), p(zp.1), p(3), p(-1));
            let mut sc = [0.0f32; 3];
            let mut want = [0i8; 256];
            attention_s8(s, &q, qq, &k, kq, &v, vq, &mut sc, oq, &mut want).unwrap();
            for isa in Isa::available() {
                let mut got = [0i8; 256];
                let args = AttnArgs {
                    s,
                    q: &q,
                    q_q: qq,
                    k: &k,
                    k_q: kq,
                    v: &v,
                    v_q: vq,
                    out_q: oq,
                };
                attention_s8_fast_isa(isa, args, &mut sc, &mut got).unwrap();
                assert_eq!(got, want, "case {case} {isa:?}");
            }
        }
    }

    #[test]
    fn one_key_copies_value_and_uniform_scores_average() {
        let s = AttnShape {
            nq: 2,
            nk: 1,
            d: 4,
            heads: 2,
        };
        let mut out = [0.0; 8];
        let v = [1.0, -2.0, 3.0, 4.5];
        attention_f32(s, &[9.0; 8], &[-3.0; 4], &v, &mut [0.0], &mut out).unwrap();
        assert_eq!(out, [1.0, -2.0, 3.0, 4.5, 1.0, -2.0, 3.0, 4.5]);
        // Zero queries: every key equally likely, output = mean of values.
        let s = AttnShape {
            nq: 1,
            nk: 2,
            d: 2,
            heads: 1,
        };
        let mut out = [0.0; 2];
        attention_f32(
            s,
            &[0.0; 2],
            &[5.0, 1.0, -7.0, 2.0],
            &[1.0, 2.0, 3.0, 6.0],
            &mut [0.0; 2],
            &mut out,
        )
        .unwrap();
        assert_eq!(out, [2.0, 4.0]);
    }

    #[test]
    fn errors() {
        let s = AttnShape {
            nq: 2,
            nk: 3,
            d: 4,
            heads: 2,
        };
        let (q, k, mut sc, mut out) = ([0.0f32; 8], [0.0f32; 12], [0.0f32; 3], [0.0f32; 8]);
        assert_eq!(attention_f32(s, &q, &k, &k, &mut sc, &mut out), Ok(()));
        assert_eq!(
            attention_f32(s, &q[1..], &k, &k, &mut sc, &mut out),
            Err(KernelError::InputLen)
        );
        assert_eq!(
            attention_f32(s, &q, &k[1..], &k, &mut sc, &mut out),
            Err(KernelError::InputLen)
        );
        assert_eq!(
            attention_f32(s, &q, &k, &k[1..], &mut sc, &mut out),
            Err(KernelError::InputLen)
        );
        assert_eq!(
            attention_f32(s, &q, &k, &k, &mut sc[1..], &mut out),
            Err(KernelError::ScratchLen)
        );
        assert_eq!(
            attention_f32(s, &q, &k, &k, &mut sc, &mut out[1..]),
            Err(KernelError::OutputLen)
        );
        let bad = AttnShape { heads: 3, ..s };
        assert_eq!(
            attention_f32(bad, &q, &k, &k, &mut sc, &mut out),
            Err(KernelError::BadShape)
        );
        let bad = AttnShape { nk: 0, ..s };
        assert_eq!(
            attention_f32(bad, &q, &[], &[], &mut sc, &mut out),
            Err(KernelError::BadShape)
        );
        let (q8, k8, mut o8) = ([0i8; 8], [0i8; 12], [0i8; 8]);
        let p = QParams {
            scale: 0.1,
            zero_point: 0,
        };
        let z = QParams {
            scale: f32::NAN,
            zero_point: 0,
        };
        assert_eq!(
            attention_s8(s, &q8, p, &k8, p, &k8, p, &mut sc, p, &mut o8),
            Ok(())
        );
        assert_eq!(
            attention_s8(s, &q8, p, &k8, z, &k8, p, &mut sc, p, &mut o8),
            Err(KernelError::BadQuantParam)
        );
        // The optimised kernel refuses the same arguments.
        assert_eq!(
            attention_s8_fast(s, &q8, p, &k8, p, &k8, p, &mut sc, p, &mut o8),
            Ok(())
        );
        assert_eq!(
            attention_s8_fast(s, &q8, p, &k8, z, &k8, p, &mut sc, p, &mut o8),
            Err(KernelError::BadQuantParam)
        );
        assert_eq!(
            attention_s8_fast(s, &q8[1..], p, &k8, p, &k8, p, &mut sc, p, &mut o8[1..]),
            Err(KernelError::InputLen)
        );
    }
}
