//! `sin x` and `cos x` over a slice, bit-identical to `libm::sinf` and
//! `libm::cosf` (libm 0.2.16: FreeBSD `s_sinf`/`s_cosf`, which reduce and
//! evaluate in f64). The portable level is libm itself; on x86_64 with
//! AVX2, [`x86::sincos_x8`] computes libm's f64 operations 4 lanes per ymm
//! (two halves for 8 f32), one reduction shared by sin and cos. Only `avx2`
//! is enabled, so no multiply-add is ever fused.

use super::isa::{self, Isa};

/// [`sincos_in_place`] at the level in use, chosen once (for callers with
/// many short slices: the positional encodings' 8 angles per coordinate).
#[derive(Debug, Clone, Copy)]
pub(crate) struct Sincos(Isa);

impl Sincos {
    /// The level in use now ([`isa::detected`]).
    #[inline]
    pub(crate) fn new() -> Self {
        Sincos(isa::detected())
    }

    /// `x[i] = sinf(x[i])`, `cos[i] = cosf(x[i])` (see [`sincos_in_place`]).
    #[inline]
    pub(crate) fn apply(self, x: &mut [f32], cos: &mut [f32]) {
        sincos_in_place(self.0, x, cos);
    }
}

/// `x[i] = libm::sinf(x[i])` and `cos[i] = libm::cosf(x[i])` for every
/// `i < min(x.len(), cos.len())` (the rest is left alone), with the
/// instruction set `isa` (clamped to [`machine`](super::isa::machine)).
pub(crate) fn sincos_in_place(isa: Isa, x: &mut [f32], cos: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    #[allow(unsafe_code)]
    if isa.min(super::isa::machine()) >= Isa::Avx2 {
        // SAFETY: the level is at most `isa::machine()`, which saw AVX2
        // in cpuid (and the OS saving YMM state).
        unsafe { x86::sincos_avx2(x, cos) };
        return;
    }
    let _ = isa;
    for (s, c) in x.iter_mut().zip(cos.iter_mut()) {
        *c = libm::cosf(*s);
        *s = libm::sinf(*s);
    }
}

#[cfg(target_arch = "x86_64")]
pub(crate) mod x86;

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    use crate::kernels::testutil::{around, in_batches, same_f32 as same, strided_bits};

    /// `sincos_in_place` at `isa` over `bits` equals libm per element.
    fn check(isa: Isa, bits: impl Iterator<Item = u32>) {
        in_batches(bits, |buf| {
            let (mut s, mut c) = ([0.0f32; 1024], [0.0f32; 1024]);
            let (s, c) = (&mut s[..buf.len()], &mut c[..buf.len()]);
            s.copy_from_slice(buf);
            sincos_in_place(isa, s, c);
            for ((&x, &vs), &vc) in buf.iter().zip(s.iter()).zip(c.iter()) {
                let (ws, wc) = (libm::sinf(x), libm::cosf(x));
                assert!(
                    same(vs, ws) && same(vc, wc),
                    "{isa:?} x {x:e} ({:#010x}): sin {vs:e} cos {vc:e}, libm {ws:e} {wc:e}",
                    x.to_bits()
                );
            }
        });
    }

    /// Every 1024th bit pattern of the whole f32 range (both signs, NaN,
    /// inf and the scalar-fallback range included), each block's low bits
    /// varied, at every level: 4 M inputs.
    #[test]
    fn sweep_equals_libm() {
        let step = if cfg!(miri) { 1 << 24 } else { 1 << 10 };
        for isa in Isa::available() {
            check(isa, strided_bits(step));
        }
    }

    /// libm's branch thresholds and the values around them, both signs:
    /// ±0, subnormals, 2^−12, π/4 … 9π/4, 2^28·π/2, the largest finite,
    /// ±inf, NaN; and densely the plan's range |x| ≤ 2^9 (angles
    /// v·(π/2)·2^i, |v| ≲ 2, i < 8).
    #[test]
    fn boundaries_equal_libm() {
        const EDGES: [u32; 14] = [
            0,
            1,
            0x0080_0000,
            0x3980_0000,
            0x3f49_0fda,
            0x4016_cbe3,
            0x407b_53d1,
            0x40af_eddf,
            0x40e2_31d5,
            0x4b40_0000, // 2^23·1.5: f_n stops having a fraction
            0x4dc9_0fdb,
            0x7f7f_ffff,
            0x7f80_0000,
            0x7fc0_0000,
        ];
        for isa in Isa::available() {
            check(isa, around(&EDGES, 16));
            check(
                isa,
                (0x3980_0000u32..0x4400_0000)
                    .step_by(61)
                    .flat_map(|b| [b, b | 0x8000_0000]),
            );
        }
    }

    /// Every length 0..=40 (whole chunks and each tail), `cos` longer or
    /// shorter than `x`, every level.
    #[test]
    fn every_length_equals_libm() {
        let mut rng = crate::kernels::testutil::Rng::new(0x51c);
        for isa in Isa::available() {
            for len in 0..=40usize {
                for clen in [len, len + 3, len.saturating_sub(5)] {
                    let (mut x, mut c) = ([0.0f32; 48], [7.0f32; 48]);
                    rng.fill_f32(&mut x[..len], -600.0, 600.0);
                    let orig = x;
                    sincos_in_place(isa, &mut x[..len], &mut c[..clen]);
                    let n = len.min(clen);
                    for i in 0..n {
                        let o = orig[i];
                        assert!(same(x[i], libm::sinf(o)), "{isa:?} len {len} x {o}");
                        assert!(same(c[i], libm::cosf(o)), "{isa:?} len {len} x {o}");
                    }
                    assert_eq!(x[n..], orig[n..], "x written past min length");
                    assert!(c[n..].iter().all(|&v| v == 7.0), "cos written past");
                }
            }
        }
    }

    /// All 2^32 bit patterns at the detected level (release: ~1 min;
    /// `cargo test --release -p diffrefiner --lib sincos -- --ignored`).
    #[test]
    #[ignore]
    fn exhaustive_equals_libm() {
        check(crate::kernels::opt::isa::machine(), 0..=u32::MAX);
    }
}
