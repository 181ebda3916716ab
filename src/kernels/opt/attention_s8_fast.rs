//! Optimised [`attention_s8`](crate::kernels::attention_s8): same
//! arguments, same output bits. The reference forms each output feature as
//! `Σ_j p_j · (v_j − zv)` with the key index inner (a strided walk down V,
//! one feature at a time); here the key index is outer and a whole head's
//! features accumulate at once (contiguous, vectorisable). Each feature
//! still receives the same f32 terms in the same key order from 0.0, so
//! every sum is bit-identical; scores (exact int32 dots, then the same f32
//! scaling) and the softmax are the reference's own functions; the output
//! quantisation is [`quantize_f32_fast`] (the reference's bits).

use crate::kernels::activation::softmax_row;
use crate::kernels::attention::{attention_s8, dot_s8_asym};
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
    let dh = s.d.checked_div(s.heads).unwrap_or(0);
    let valid = s
        .check(q.len(), k.len(), v.len(), scratch.len(), out.len())
        .is_ok()
        && [q_q, k_q, v_q, out_q].iter().all(|p| p.check().is_ok());
    if !valid || dh > HEAD_MAX || dh > MAX_DOT_LEN {
        // The reference reports the error (or computes the rare wide head).
        return attention_s8(s, q, q_q, k, k_q, v, v_q, scratch, out_q, out);
    }
    let alpha = (q_q.scale * k_q.scale) * (1.0 / libm::sqrtf(dh as f32));
    let zv = i32::from(v_q.zero_point);
    let d = s.d;
    let scores = scratch.get_mut(..s.nk).ok_or(KernelError::ScratchLen)?;
    let mut acc = [0.0f32; HEAD_MAX];
    let acc = acc.get_mut(..dh).ok_or(KernelError::BadShape)?;
    for (qr, orow) in q.chunks_exact(d).zip(out.chunks_exact_mut(d)) {
        for ((qh, oh), h) in qr.chunks_exact(dh).zip(orow.chunks_exact_mut(dh)).zip(0..) {
            for (sc, kr) in scores.iter_mut().zip(k.chunks_exact(d)) {
                let kh = kr.get(h * dh..(h + 1) * dh).unwrap_or(&[]);
                *sc = dot_s8_asym(qh, q_q.zero_point, kh, k_q.zero_point) as f32 * alpha;
            }
            softmax_row(scores);
            acc.iter_mut().for_each(|a| *a = 0.0);
            for (&pj, vr) in scores.iter().zip(v.chunks_exact(d)) {
                let vh = vr.get(h * dh..(h + 1) * dh).unwrap_or(&[]);
                for (a, &x) in acc.iter_mut().zip(vh) {
                    *a += pj * (i32::from(x) - zv) as f32;
                }
            }
            for (o, &a) in oh.iter_mut().zip(acc.iter()) {
                *o = quantize_f32_fast(a * v_q.scale, out_q.scale, out_q.zero_point);
            }
        }
    }
    Ok(())
}
