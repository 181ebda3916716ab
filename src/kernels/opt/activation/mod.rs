//! `e^x` over a slice, bit-identical to `libm::expf` (libm 0.2.16: FreeBSD
//! `e_expf` in f32 arithmetic, then `scalbnf`). The portable level is
//! `libm::expf` itself; on x86_64 with AVX2, `x86::expf_x8_by` evaluates the
//! same f32 operations 8 lanes at a time: libm's branches on `|x|` become
//! per-lane selects, and `scalbnf`'s two-step scale becomes two multiplies
//! (the first by 1.0, exact, where libm skips it). Only `avx2` is enabled,
//! so no multiply-add is ever fused and every operation rounds as libm's.

use super::isa::Isa;

/// `x[i] = libm::expf(x[i])` for every element, with the instruction set
/// `isa` (clamped to [`machine`](super::isa::machine); the tests run every level).
pub(crate) fn expf_in_place(isa: Isa, x: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    #[allow(unsafe_code)]
    if isa.min(super::isa::machine()) >= Isa::Avx2 {
        // SAFETY: the level is at most `isa::machine()`, which saw AVX2
        // in cpuid (and the OS saving YMM state).
        unsafe { x86::expf_avx2(x) };
        return;
    }
    let _ = isa;
    x.iter_mut().for_each(|v| *v = libm::expf(*v));
}

#[cfg(target_arch = "x86_64")]
pub(crate) mod x86;

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    /// Bit-identical, or both NaN.
    fn same(a: f32, b: f32) -> bool {
        a.to_bits() == b.to_bits() || (a.is_nan() && b.is_nan())
    }

    /// `expf_in_place` at `isa` over `bits` equals `libm::expf` per element.
    fn check(isa: Isa, bits: impl Iterator<Item = u32>) {
        let mut buf = [0.0f32; 1024];
        let mut n = 0;
        let run = |buf: &mut [f32]| {
            let mut y = [0.0f32; 1024];
            let y = &mut y[..buf.len()];
            y.copy_from_slice(buf);
            expf_in_place(isa, y);
            for (&x, &v) in buf.iter().zip(y.iter()) {
                let want = libm::expf(x);
                assert!(
                    same(v, want),
                    "{isa:?} expf({x:e} = {:#010x}) = {v:e} ({:#010x}), libm {want:e} ({:#010x})",
                    x.to_bits(),
                    v.to_bits(),
                    want.to_bits()
                );
            }
        };
        for b in bits {
            buf[n] = f32::from_bits(b);
            n += 1;
            if n == buf.len() {
                run(&mut buf);
                n = 0;
            }
        }
        run(&mut buf[..n]);
    }

    /// Every 4096th bit pattern of the whole f32 range (both signs, NaN and
    /// inf included), each block's low bits varied, at every level.
    #[test]
    fn sweep_equals_libm() {
        let step = if cfg!(miri) { 1 << 24 } else { 1 << 12 };
        for isa in Isa::available() {
            let pats = (0..(1u64 << 32) / step).map(|i| {
                let i = i as u32;
                i.wrapping_mul(step as u32) | (i.wrapping_mul(0x9e37) & (step as u32 - 1))
            });
            check(isa, pats);
        }
    }

    /// libm's branch thresholds and the values around them, both signs:
    /// ±0, the smallest subnormal, 2^−14, 0.5 ln2, 1.5 ln2, the underflow
    /// start −87.33655, the zero result −103.972084, overflow 88.722839,
    /// subnormal results, ±inf, NaN.
    #[test]
    fn boundaries_equal_libm() {
        const EDGES: [u32; 14] = [
            0,
            1,
            0x0080_0000,
            0x3900_0000,
            0x3eb1_7218,
            0x3f31_7218,
            0x3f85_1592,
            0x42ae_ac50,
            0x42b1_7218,
            0x42b8_0000, // −92: subnormal result
            0x42c8_0000, // −100: subnormal result
            0x42cf_f1b5,
            0x7f80_0000,
            0x7fc0_0000,
        ];
        for isa in Isa::available() {
            let near = EDGES.iter().flat_map(|&b| {
                (-8i32..=8).flat_map(move |d| {
                    let m = b.wrapping_add_signed(d) & 0x7fff_ffff;
                    [m, m | 0x8000_0000]
                })
            });
            check(isa, near);
            // The subnormal-result range, densely: x in [−103.98, −87.3].
            check(
                isa,
                (0x42ae_0000u32..0x42d0_0000)
                    .step_by(7)
                    .map(|b| b | 0x8000_0000),
            );
        }
    }

    /// Every length 0..=40 (whole chunks and each tail), every level.
    #[test]
    fn every_length_equals_libm() {
        let mut rng = crate::kernels::testutil::Rng::new(0xe8f);
        for isa in Isa::available() {
            for len in 0..=40 {
                let mut x = [0.0f32; 40];
                rng.fill_f32(&mut x[..len], -110.0, 90.0);
                let orig = x;
                expf_in_place(isa, &mut x[..len]);
                for (&v, &o) in x[..len].iter().zip(&orig[..len]) {
                    assert!(same(v, libm::expf(o)), "{isa:?} len {len} x {o}");
                }
                assert_eq!(x[len..], orig[len..], "written past the slice");
            }
        }
    }

    /// The softmax form (lanes ≤ 0, +0 or NaN) equals `libm::expf` on
    /// every 2^11-th non-positive bit pattern (low bits varied), densely
    /// over the subnormal results, at ±0, −inf and NaNs of both signs.
    #[test]
    #[cfg(target_arch = "x86_64")]
    fn nonpos_form_equals_libm() {
        check_nonpos(11);
    }

    /// Every non-positive bit pattern (release: ~40 s; `cargo test
    /// --release -p diffrefiner --lib nonpos -- --ignored`).
    #[test]
    #[ignore]
    #[cfg(target_arch = "x86_64")]
    fn nonpos_form_exhaustive() {
        check_nonpos(0);
    }

    /// The softmax form against libm on every `2^shift`-th non-positive
    /// bit pattern (low bits varied) and the special ones.
    #[cfg(target_arch = "x86_64")]
    #[allow(unsafe_code)]
    fn check_nonpos(shift: u32) {
        if crate::kernels::opt::isa::machine() < Isa::Avx2 {
            return;
        }
        let low = (1u32 << shift) - 1;
        let sweep = (0..1u32 << (31 - shift))
            .map(|i| 0x8000_0000 | (i << shift) | (i.wrapping_mul(0x9e37) & low));
        let dense = (0x42ae_0000u32..0x42d0_0000)
            .step_by(3)
            .map(|b| b | 0x8000_0000);
        let special = [
            0,
            0x8000_0000,
            0xff80_0000,
            0x7fc0_0000,
            0x7f80_0001,
            0xffc0_0000,
            0xff80_0001,
        ];
        let mut lanes = [0.0f32; 8];
        let mut n = 0;
        let check = |lanes: &[f32; 8]| {
            // SAFETY: AVX2 was detected above.
            let got = unsafe { x86::expf_nonpos_avx2(*lanes) };
            for (&x, &v) in lanes.iter().zip(&got) {
                let w = libm::expf(x);
                assert!(
                    same(v, w),
                    "expf({x:e} = {:#010x}) = {v:e}, libm {w:e}",
                    x.to_bits()
                );
            }
        };
        for b in sweep.chain(dense).chain(special) {
            lanes[n] = f32::from_bits(b);
            n = (n + 1) % 8;
            if n == 0 {
                check(&lanes);
            }
        }
        check(&lanes);
    }

    /// All 2^32 bit patterns at the detected level (release: ~1 min;
    /// `cargo test --release -p diffrefiner --lib expf_x8 -- --ignored`).
    #[test]
    #[ignore]
    fn exhaustive_equals_libm() {
        check(crate::kernels::opt::isa::machine(), 0..=u32::MAX);
    }
}
