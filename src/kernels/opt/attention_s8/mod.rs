//! Optimised [`attention_s8`](crate::kernels::attention_s8): same
//! arguments, same output bits. The reference forms each output feature as
//! `Σ_j p_j · (v_j − zv)` with the key index inner (a strided walk down V,
//! one feature at a time); here the key index is outer and a whole head's
//! features accumulate at once (contiguous, vectorisable). Each feature
//! still receives the same f32 terms in the same key order from 0.0, so
//! every sum is bit-identical; scores are the same exact int32 dots,
//! formed as `Σ (q − zq) · k − zk · Σ (q − zq)` with `q − zq` widened once
//! per query head (a plain product sum, which vectorises), then the same f32
//! scaling; the softmax is the reference's own function; the output
//! quantisation is [`quantize_f32_fast`] (the reference's bits).
//!
//! On x86_64 with AVX2 the model's head width (16) with ≤ 256 keys takes
//! `x86.rs` (K transposed per head, 8 keys' scores per instruction, groups
//! of 4 queries per pass over V); other shapes run this loop compiled for
//! AVX2 (one `#[target_feature]` entry, like the gemm's). No FMA is
//! enabled, so every f32 op is the same one as in the portable build.

#[cfg(target_arch = "x86_64")]
mod x86;

// Plain Rust around one `asm!` pair, its layout tested on the host too.
#[cfg(any(diffrefiner_arm_dsp, test))]
mod arm_dsp;

use super::activation::softmax_row;
use super::isa::{self, Isa};
use crate::kernels::attention::attention_s8;
use crate::kernels::requant::quantize_f32_fast;
use crate::kernels::{AttnShape, KernelError, QParams, MAX_DOT_LEN};

/// Widest head the accumulator row holds; wider heads take the reference.
const HEAD_MAX: usize = 64;

/// int8 attention, bit-identical to [`attention_s8`] (same errors too:
/// the reference validates every argument first).
#[allow(clippy::too_many_arguments)] // attention_s8's arguments
pub fn attention_s8_fast(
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
    let args = Args {
        s,
        q,
        q_q,
        k,
        k_q,
        v,
        v_q,
        out_q,
    };
    attention_s8_fast_isa(isa::detected(), args, scratch, out)
}

/// [`attention_s8_fast`]'s inputs.
#[derive(Clone, Copy)]
pub(crate) struct Args<'a> {
    pub s: AttnShape,
    pub q: &'a [i8],
    pub q_q: QParams,
    pub k: &'a [i8],
    pub k_q: QParams,
    pub v: &'a [i8],
    pub v_q: QParams,
    pub out_q: QParams,
}

/// [`attention_s8_fast`] with the instruction set `isa` (clamped to
/// [`isa::machine`]; the tests run every level).
pub(crate) fn attention_s8_fast_isa(
    isa: Isa,
    a: Args<'_>,
    scratch: &mut [f32],
    out: &mut [i8],
) -> Result<(), KernelError> {
    let (vs, oq) = (a.v_q.scale, a.out_q);
    attention_s8_fast_each(isa, a, scratch, out, |_, _, acc, o| {
        for (o, &a) in o.iter_mut().zip(acc) {
            *o = quantize_f32_fast(a * vs, oq.scale, oq.zero_point);
        }
    })
}

/// [`attention_s8_fast_isa`] with the output stage `finish(query, head,
/// sums, out_head)` given (the tests see the f32 sums; the reference's
/// cases — errors, heads over [`HEAD_MAX`] — do not call it).
fn attention_s8_fast_each(
    isa: Isa,
    a: Args<'_>,
    scratch: &mut [f32],
    out: &mut [i8],
    finish: impl FnMut(usize, usize, &[f32], &mut [i8]),
) -> Result<(), KernelError> {
    let s = a.s;
    let dh = s.d.checked_div(s.heads).unwrap_or(0);
    let valid = s
        .check(a.q.len(), a.k.len(), a.v.len(), scratch.len(), out.len())
        .is_ok()
        && [a.q_q, a.k_q, a.v_q, a.out_q]
            .iter()
            .all(|p| p.check().is_ok());
    if !valid || dh > HEAD_MAX || dh > MAX_DOT_LEN {
        // The reference reports the error (or computes the rare wide head).
        let Args {
            s,
            q,
            q_q,
            k,
            k_q,
            v,
            v_q,
            out_q,
        } = a;
        return attention_s8(s, q, q_q, k, k_q, v, v_q, scratch, out_q, out);
    }
    let scores = scratch.get_mut(..s.nk).ok_or(KernelError::ScratchLen)?;
    #[cfg(target_arch = "x86_64")]
    #[allow(unsafe_code)]
    if isa.min(isa::machine()) >= Isa::Avx2 {
        if dh == DH_MODEL && s.nk <= x86::NK_MAX {
            // SAFETY: as below.
            unsafe { x86::heads16_avx2(a, out, finish) };
            return Ok(());
        }
        // SAFETY: the level is at most `isa::machine()`, which saw AVX2
        // in cpuid (and the OS saving YMM state).
        return unsafe { x86::heads_avx2(a, dh, scores, out, finish) };
    }
    // Arm DSP: the scores' dots on `smlad`.
    #[cfg(diffrefiner_arm_dsp)]
    if isa == Isa::Dsp {
        return by_width_with::<arm_dsp::Smlad>(a, dh, scores, out, finish);
    }
    let _ = isa;
    by_width(a, dh, scores, out, finish)
}

/// A query head's dots with the keys: `prepare` once per query head on
/// its `q − zq` (any layout the dot wants), then `dot(qz, k_head)` =
/// `Σ_i (q_i − zq) · k_i` per key (an exact integer sum, any order).
pub(super) trait QkDot {
    fn prepare(qz: &mut [i16]);
    fn dot(qz: &[i16], kh: &[i8]) -> i32;
}

/// The plain product sum (which vectorises).
pub(super) struct Portable;

impl QkDot for Portable {
    #[inline(always)]
    fn prepare(_: &mut [i16]) {}

    #[inline(always)]
    fn dot(qz: &[i16], kh: &[i8]) -> i32 {
        qz.iter().zip(kh).fold(0i32, |s, (&z, &k)| {
            s.wrapping_add(i32::from(z) * i32::from(k))
        })
    }
}

/// Head width of the model (`D_MODEL / NUM_HEADS`), compiled as a constant.
const DH_MODEL: usize = crate::config::D_MODEL / crate::config::NUM_HEADS;

/// [`heads`] with the model's head width as a constant (its dots and rows
/// then unroll into whole vectors), any other width as a variable.
#[inline(always)]
fn by_width(
    a: Args<'_>,
    dh: usize,
    scores: &mut [f32],
    out: &mut [i8],
    finish: impl FnMut(usize, usize, &[f32], &mut [i8]),
) -> Result<(), KernelError> {
    by_width_with::<Portable>(a, dh, scores, out, finish)
}

/// [`by_width`] with the dots of `D`.
#[inline(always)]
fn by_width_with<D: QkDot>(
    a: Args<'_>,
    dh: usize,
    scores: &mut [f32],
    out: &mut [i8],
    finish: impl FnMut(usize, usize, &[f32], &mut [i8]),
) -> Result<(), KernelError> {
    if dh == DH_MODEL {
        heads::<DH_MODEL, D>(a, dh, scores, out, finish)
    } else {
        heads::<0, D>(a, dh, scores, out, finish)
    }
}

/// Every query row and head, for validated arguments (`dh ≤ HEAD_MAX`,
/// `scores` `nk` long); `DH` is `dh` if not 0.
#[inline(always)]
fn heads<const DH: usize, D: QkDot>(
    x: Args<'_>,
    dh: usize,
    scores: &mut [f32],
    out: &mut [i8],
    mut finish: impl FnMut(usize, usize, &[f32], &mut [i8]),
) -> Result<(), KernelError> {
    let dh = if DH != 0 { DH } else { dh };
    let alpha = (x.q_q.scale * x.k_q.scale) * (1.0 / libm::sqrtf(dh as f32));
    let (zq, zk) = (i16::from(x.q_q.zero_point), i32::from(x.k_q.zero_point));
    let zv = i32::from(x.v_q.zero_point);
    let d = x.s.d;
    let mut acc = [0.0f32; HEAD_MAX];
    let acc = acc.get_mut(..dh).ok_or(KernelError::BadShape)?;
    let mut qz = [0i16; HEAD_MAX];
    let qz = qz.get_mut(..dh).ok_or(KernelError::BadShape)?;
    for (i, (qr, orow)) in x.q.chunks_exact(d).zip(out.chunks_exact_mut(d)).enumerate() {
        for ((qh, oh), h) in qr.chunks_exact(dh).zip(orow.chunks_exact_mut(dh)).zip(0..) {
            // Σ (q − zq)(k − zk) = Σ (q − zq)·k − zk·Σ (q − zq), exact in
            // i32 (|terms| ≤ 255 · 128, dh ≤ MAX_DOT_LEN).
            for (z, &v) in qz.iter_mut().zip(qh) {
                *z = i16::from(v) - zq;
            }
            let qsum = qz.iter().fold(0i32, |s, &z| s + i32::from(z));
            D::prepare(qz);
            for (sc, kr) in scores.iter_mut().zip(x.k.chunks_exact(d)) {
                let kh = kr.get(h * dh..(h + 1) * dh).unwrap_or(&[]);
                *sc = (D::dot(qz, kh) - zk * qsum) as f32 * alpha;
            }
            softmax_row(scores);
            acc.iter_mut().for_each(|a| *a = 0.0);
            for (&pj, vr) in scores.iter().zip(x.v.chunks_exact(d)) {
                let vh = vr.get(h * dh..(h + 1) * dh).unwrap_or(&[]);
                for (a, &v) in acc.iter_mut().zip(vh) {
                    *a += pj * (i32::from(v) - zv) as f32;
                }
            }
            finish(i, h, acc, oh);
        }
    }
    Ok(())
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::kernels::testutil::Rng;

    const MAX_NQ: usize = 11;
    /// Past the AVX2 path's key bound (which then takes the loop).
    const MAX_NK: usize = 300;
    const MAX_D: usize = 4 * DH_MODEL;

    /// The model's head width at key counts around the AVX2 path's 8-key
    /// chunks and its bound, query counts around its groups of 4, random
    /// and extreme values and zero points: every level equals the
    /// reference bit for bit.
    #[test]
    fn model_width_matches_the_reference_at_every_level() {
        let mut rng = Rng::new(61);
        let nks = [1, 7, 8, 9, 17, 20, 32, 255, 256, 257, MAX_NK];
        for case in 0..40 {
            let heads = rng.range_usize(1, 4);
            let s = AttnShape {
                nq: rng.range_usize(0, MAX_NQ),
                nk: nks[case % nks.len()],
                d: heads * DH_MODEL,
                heads,
            };
            let (mut q, mut k, mut v) = (
                [0i8; MAX_NQ * MAX_D],
                [0i8; MAX_NK * MAX_D],
                [0i8; MAX_NK * MAX_D],
            );
            let (q, k, v) = (
                &mut q[..s.nq * s.d],
                &mut k[..s.nk * s.d],
                &mut v[..s.nk * s.d],
            );
            rng.fill_i8(q);
            rng.fill_i8(k);
            rng.fill_i8(v);
            let extreme = case % 4 == 3;
            if extreme {
                // |q − zq| = 255 against |k| = 128: the widest int32 dots.
                q.fill(-128);
                k.iter_mut()
                    .for_each(|x| *x = if rng.i8() < 0 { -128 } else { 127 });
            }
            let p = |rng: &mut Rng, zp: Option<i8>| QParams {
                scale: rng.f32(0.002, 0.05),
                zero_point: zp.unwrap_or_else(|| rng.i8()),
            };
            let qq = p(&mut rng, extreme.then_some(127));
            let kq = p(&mut rng, extreme.then_some(-128));
            let (vq, oq) = (p(&mut rng, None), p(&mut rng, None));
            let mut sc = [0.0f32; MAX_NK];
            let sc = &mut sc[..s.nk];
            let mut want = [0i8; MAX_NQ * MAX_D];
            let want = &mut want[..s.nq * s.d];
            attention_s8(s, q, qq, k, kq, v, vq, sc, oq, want).unwrap();
            for isa in Isa::available() {
                let mut got = [0i8; MAX_NQ * MAX_D];
                let got = &mut got[..want.len()];
                let args = Args {
                    s,
                    q,
                    q_q: qq,
                    k,
                    k_q: kq,
                    v,
                    v_q: vq,
                    out_q: oq,
                };
                attention_s8_fast_isa(isa, args, sc, got).unwrap();
                assert_eq!(got, &want[..], "{s:?} case {case} {isa:?}");
                // The f32 sums before quantisation equal the portable
                // loop's (the reference's order) bit for bit: an i8 output
                // hides most one-ulp differences.
                let mut sums = |isa| {
                    let mut bits = [0u32; MAX_NQ * MAX_D];
                    let record = |i: usize, h: usize, acc: &[f32], _: &mut [i8]| {
                        for (f, a) in acc.iter().enumerate() {
                            bits[i * s.d + h * DH_MODEL + f] = a.to_bits();
                        }
                    };
                    let mut o = [0i8; MAX_NQ * MAX_D];
                    attention_s8_fast_each(isa, args, sc, &mut o[..s.nq * s.d], record).unwrap();
                    bits
                };
                let (got, want) = (sums(isa), sums(Isa::Portable));
                let bad = got.iter().zip(&want).position(|(g, w)| g != w);
                assert_eq!(bad, None, "{s:?} case {case} {isa:?}: first bad sum");
            }
        }
    }
}
