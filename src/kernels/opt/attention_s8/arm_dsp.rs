//! The attention's scores on the Arm DSP level: each query head's `q − zq`
//! reordered `[q0, q2, q1, q3]` per group of 4 once ([`Smlad::prepare`]),
//! so that a key's 4 int8 taps, sign-extended in pairs by `sxtb16` (`(k0,
//! k2)`, `(k1, k3)`), meet their two query pairs in two `smlad`: 5
//! instructions per 4 taps with the load, where the compiler's loop took ≈
//! 3 per tap. The same exact integer sum in another order (|terms| ≤ 255 ·
//! 128, at most `HEAD_MAX` of them), so the same scores; the last `dh % 4`
//! taps in order.
//!
//! On the host (tests) the two instructions are emulated in Rust, so the
//! layout and the grouping are checked there against [`super::Portable`];
//! the instructions themselves through the firmware's hashes.

use super::QkDot;

/// The `smlad` dots.
pub(super) struct Smlad;

impl QkDot for Smlad {
    #[inline(always)]
    fn prepare(qz: &mut [i16]) {
        for g in qz.as_chunks_mut::<4>().0 {
            g.swap(1, 2);
        }
    }

    #[inline(always)]
    fn dot(qz: &[i16], kh: &[i8]) -> i32 {
        let (qg, qt) = qz.as_chunks::<4>();
        let (kg, kt) = kh.as_chunks::<4>();
        let mut acc = 0i32;
        for (q, k) in qg.iter().zip(kg) {
            let pair = |a: i16, b: i16| u32::from(a as u16) | u32::from(b as u16) << 16;
            let k = u32::from_le_bytes(k.map(|b| b as u8));
            acc = dot4(acc, k, pair(q[0], q[1]), pair(q[2], q[3]));
        }
        for (&z, &k) in qt.iter().zip(kt) {
            acc = acc.wrapping_add(i32::from(z) * i32::from(k));
        }
        acc
    }
}

/// `acc + k0·q0 + k2·q2 + k1·q1 + k3·q3` for the 4 bytes `k` (little
/// endian) and the pairs `q02 = (q0, q2)`, `q13 = (q1, q3)` (low half
/// first), modulo 2³² as `smlad` adds (its Q flag is never read).
#[cfg(diffrefiner_arm_dsp)]
#[inline(always)]
fn dot4(acc: i32, k: u32, q02: u32, q13: u32) -> i32 {
    let mut acc = acc;
    // SAFETY: register-only arithmetic (`sxtb16`, `smlad`): no memory, no
    // stack, no flags read (`smlad` sets only Q).
    #[allow(unsafe_code)]
    unsafe {
        core::arch::asm!(
            "sxtb16 {t}, {k}",
            "smlad {acc}, {t}, {q02}, {acc}",
            "sxtb16 {t}, {k}, ror #8",
            "smlad {acc}, {t}, {q13}, {acc}",
            acc = inout(reg) acc,
            t = out(reg) _,
            k = in(reg) k,
            q02 = in(reg) q02,
            q13 = in(reg) q13,
            options(pure, nomem, nostack),
        );
    }
    acc
}

/// The host's emulation of [`dot4`]'s two `sxtb16` / `smlad` pairs.
#[cfg(not(diffrefiner_arm_dsp))]
fn dot4(acc: i32, k: u32, q02: u32, q13: u32) -> i32 {
    let lo = |w: u32| i32::from(w as u16 as i16);
    let hi = |w: u32| i32::from((w >> 16) as u16 as i16);
    let byte = |i: u32| i32::from((k >> (8 * i)) as u8 as i8);
    acc.wrapping_add(byte(0) * lo(q02))
        .wrapping_add(byte(2) * hi(q02))
        .wrapping_add(byte(1) * lo(q13))
        .wrapping_add(byte(3) * hi(q13))
}

#[cfg(test)]
mod tests {
    use super::super::Portable;
    use super::*;
    use crate::kernels::testutil::Rng;

    /// Every head width up to 64 (the tails included) and extreme values.
    #[test]
    fn smlad_dots_equal_the_portable_ones() {
        let mut rng = Rng::new(0xa77);
        for case in 0..2000usize {
            let n = case % 65;
            let (mut q, mut k) = ([0i16; 64], [0i8; 64]);
            for (q, k) in q.iter_mut().zip(k.iter_mut()).take(n) {
                (*q, *k) = if case % 7 == 0 {
                    (-255, -128)
                } else {
                    (i16::from(rng.i8()) - i16::from(rng.i8()), rng.i8())
                };
            }
            let want = Portable::dot(&q[..n], &k[..n]);
            Smlad::prepare(&mut q[..n]);
            assert_eq!(Smlad::dot(&q[..n], &k[..n]), want, "n = {n}");
        }
    }
}
