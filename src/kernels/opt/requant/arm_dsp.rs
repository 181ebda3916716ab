//! The output stage on the Arm DSP level: [`ChannelRequant::apply_n`]'s
//! arithmetic from the raw [`Stage`] (no decoding per block) for the
//! usual channel, `shift ≤ 0` (a multiplier below 1) and `mult ≠
//! i32::MIN`; any other channel takes the portable stage.
//!
//! With no left shift the portable stage's clamp of `acc` to `[acc_lo,
//! acc_hi]` plus `bias` is `acc.saturating_add(bias)` (one `qadd`), and
//! its `fill` bits are 0; the doubling high multiply, the rounding divide
//! (`right = min(−shift, 31)`, its mask and half mask) and the clamp to
//! `[act_min − zp, act_max − zp]` are the same expressions, so the same
//! bits.

use super::{Stage, COLS};
#[cfg(doc)]
use crate::kernels::requant::ChannelRequant;

/// `requant_block` on this level.
#[inline(always)]
pub(super) fn block(st: &Stage, acc: [i32; COLS]) -> [i8; COLS] {
    if st.shift > 0 || st.mult == i32::MIN {
        return st.decoded().apply_n(acc);
    }
    // shift ≤ 0: `left` 0, `right` = −shift clamped to 31.
    let right = st.shift.unsigned_abs().min(31);
    let mask = ((1u32 << right) - 1) as i32;
    let half = mask >> 1;
    let zp = i32::from(st.out_zp);
    let (lo, hi) = (i32::from(st.act_min) - zp, i32::from(st.act_max) - zp);
    let (bias, mult) = (st.bias, i64::from(st.mult));
    acc.map(
        #[inline(always)]
        |a| {
            let x = a.saturating_add(bias);
            let h = ((i64::from(x) * mult + (1 << 30)) >> 31) as i32;
            let r = (h >> right) + i32::from((h & mask) > half - (h >> 31));
            (r.max(lo).min(hi) + zp) as i8
        },
    )
}
