//! [`ChannelRequant`] on one block of [`COLS`] accumulators with SIMD
//! (x86_64): LLVM keeps the portable sequence scalar (the signed 32 × 32 →
//! 64-bit products have no SSE2 instruction), so it is written out here.
//! Same steps as [`ChannelRequant::apply_n`], so the same bytes:
//!
//! - SSE2 (baseline): `pmuludq` gives the unsigned products; the signed
//!   one differs by `2³²·C`, `C = [a < 0]·m + [m < 0]·a` (mod 2⁶⁴), which
//!   changes `(p + 2³⁰) >> 31` by exactly `2C`: subtracted in 32-bit
//!   lanes. The low 32 bits of the logical 64-bit shift are those of the
//!   arithmetic one (the result fits i32). i32 min / max are compare and
//!   select.
//! - AVX2: from the raw parameters (nothing decoded per block): the four
//!   accumulators widen to i64 lanes, where `acc + bias` and the left
//!   shift are exact (`|acc + bias| < 2³²`, `left ≤ 31`) and one clamp to
//!   the i32 range does both saturations (`sat32(sat32(x)·2^left) =
//!   sat32(x·2^left)`: both are monotone and saturate the same x); then
//!   one signed `vpmuldq` (it reads the low dword of each lane).
//! - Both: the zero point and the activation clamp run on i16 lanes after
//!   a saturating pack (`clamp(r + zp, lo, hi)` equals
//!   `clamp(sat16(sat16(r) + zp), lo, hi)`: the saturations are monotone
//!   and only move values that lie outside `[lo, hi]` anyway), then a
//!   saturating pack to i8.

use super::gemm_s8::COLS;
#[cfg(doc)]
use super::isa;
use super::isa::Isa;
use crate::kernels::requant::ChannelRequant;

const _: () = assert!(COLS == 4, "the SIMD output stages take 4 lanes");

/// One channel's output stage as given (`requantize(acc.saturating_add(
/// bias), mult, shift, out_zp, act_min, act_max)`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub(crate) struct Stage {
    pub bias: i32,
    pub mult: i32,
    pub shift: i32,
    pub out_zp: i8,
    pub act_min: i8,
    pub act_max: i8,
}

impl Stage {
    /// The decoded form (a few scalar operations: once per channel).
    pub(crate) fn decoded(&self) -> ChannelRequant {
        let s = self;
        ChannelRequant::new(s.bias, s.mult, s.shift, s.out_zp, s.act_min, s.act_max)
    }
}

/// The stage on one block with the SIMD of `isa` (at most
/// [`isa::machine`]); equals `ChannelRequant::apply_n`.
#[inline(always)]
pub(crate) fn requant_block(isa: Isa, st: &Stage, acc: [i32; COLS]) -> [i8; COLS] {
    #[cfg(target_arch = "x86_64")]
    #[allow(unsafe_code)]
    // `mult = i32::MIN` is the one SRDHM overflow the SIMD does not take.
    if st.mult != i32::MIN {
        // Levels above AVX2 have it too.
        if isa >= Isa::Avx2 {
            // SAFETY: `isa` is at most `isa::machine()`, which saw AVX2 in
            // cpuid (and the OS saving YMM state).
            return unsafe { x86::avx2(st, acc) };
        }
        if isa == Isa::Sse2 {
            // SAFETY: SSE2 is part of the x86_64 baseline.
            return unsafe { x86::sse2(&st.decoded(), acc) };
        }
    }
    #[cfg(diffrefiner_arm_dsp)]
    if isa == Isa::Dsp {
        return arm_dsp::block(st, acc);
    }
    let _ = isa;
    st.decoded().apply_n(acc)
}

/// [`requant_block`] on the first `acc.len() ≤ COLS` sums of a block
/// (the rest of the result is padding). `isa` is at most
/// [`isa::machine`]: the callers read it once per product, not per block.
#[inline(always)]
pub(crate) fn requant_padded(isa: Isa, st: &Stage, acc: &[i32]) -> [i8; COLS] {
    // A fixed trip count: a copy of `acc.len()` values is a `memcpy` call.
    let a: [i32; COLS] = core::array::from_fn(|p| acc.get(p).copied().unwrap_or(0));
    requant_block(isa, st, a)
}

/// [`requant_padded`] written to `out` (`out.len() == acc.len()`).
#[inline(always)]
pub(crate) fn requant_into(isa: Isa, st: &Stage, acc: &[i32], out: &mut [i8]) {
    let q = requant_padded(isa, st, acc);
    match <&mut [i8; COLS]>::try_from(&mut *out) {
        Ok(o) => *o = q,
        // A short last block, element by element.
        Err(_) => {
            for (o, &q) in out.iter_mut().zip(&q) {
                *o = q;
            }
        }
    }
}

/// The stage on 8 accumulators: AVX2 ([`Lanes8`]) where `isa` has it
/// (and `mult != i32::MIN`), else two [`requant_block`]s. Equals
/// `ChannelRequant::apply_n`.
#[inline(always)]
pub(crate) fn requant8(isa: Isa, st: &Stage, acc: [i32; 8]) -> [i8; 8] {
    #[cfg(target_arch = "x86_64")]
    #[allow(unsafe_code)]
    if isa >= Isa::Avx2 {
        // SAFETY: `isa` is at most `isa::machine()`, which saw AVX2 in
        // cpuid (and the OS saving YMM state).
        if let Some(q) = unsafe { x86::avx2_8(&st.decoded(), acc) } {
            return q;
        }
    }
    let (a, b) = (
        [acc[0], acc[1], acc[2], acc[3]],
        [acc[4], acc[5], acc[6], acc[7]],
    );
    let (a, b) = (requant_block(isa, st, a), requant_block(isa, st, b));
    [a[0], a[1], a[2], a[3], b[0], b[1], b[2], b[3]]
}

/// The stage on 16 accumulators: two [`requant8`] halves (on AVX2 one
/// [`Lanes8`] and one pack for both). Equals `ChannelRequant::apply_n`.
#[inline(always)]
pub(crate) fn requant16(isa: Isa, st: &Stage, acc: [i32; 16]) -> [i8; 16] {
    #[cfg(target_arch = "x86_64")]
    #[allow(unsafe_code)]
    if isa >= Isa::Avx2 {
        // SAFETY: `isa` is at most `isa::machine()`, which saw AVX2 in
        // cpuid (and the OS saving YMM state).
        if let Some(q) = unsafe { x86::avx2_16(&st.decoded(), acc) } {
            return q;
        }
    }
    let half = |h: usize| {
        let a = core::array::from_fn(|j| acc.get(8 * h + j).copied().unwrap_or(0));
        requant8(isa, st, a)
    };
    let (a, b) = (half(0), half(1));
    core::array::from_fn(|j| a.get(j).or(b.get(j.wrapping_sub(8))).copied().unwrap_or(0))
}

#[cfg(target_arch = "x86_64")]
pub(crate) use x86::Lanes8;

#[cfg(target_arch = "x86_64")]
mod x86;

// Plain Rust: also compiled for the host's tests, which check it against
// the portable stage.
#[cfg(any(diffrefiner_arm_dsp, test))]
mod arm_dsp;

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::kernels::testutil::Rng;

    /// Every available level equals the portable `apply_n` on edge and
    /// random parameters (the latter equals the reference: requant.rs).
    /// Values at the steps' boundaries: the i32 extremes, ±2³⁰, small.
    const E: [i32; 15] = [
        i32::MIN,
        i32::MIN + 1,
        -(1 << 30) - 1,
        -(1 << 30),
        -65_537,
        -129,
        -1,
        0,
        1,
        2,
        127,
        65_536,
        1 << 30,
        i32::MAX - 1,
        i32::MAX,
    ];

    /// An edge value, a value in `±small` or any i32, a third each.
    fn pick(rng: &mut Rng, small: i32) -> i32 {
        match rng.next_u32() % 3 {
            0 => E[rng.range_usize(0, E.len() - 1)],
            1 => rng.range_i32(-small, small),
            _ => rng.next_u32() as i32,
        }
    }

    #[test]
    fn every_isa_equals_the_portable_stage() {
        let mut rng = Rng::new(0x51d);
        let n = if cfg!(miri) { 200 } else { 2_000_000 };
        for i in 0..n {
            let pick = |rng: &mut Rng| pick(rng, 100_000);
            let m = if i % 3 == 0 {
                rng.range_i32(1 << 30, i32::MAX)
            } else {
                pick(&mut rng)
            };
            let (x, y) = (rng.i8(), rng.i8());
            let st = Stage {
                bias: pick(&mut rng),
                mult: m,
                shift: rng.range_i32(-34, 34),
                out_zp: rng.i8(),
                act_min: x.min(y),
                act_max: x.max(y),
            };
            let acc = [0; COLS].map(|_| pick(&mut rng));
            let want = st.decoded().apply_n(acc);
            for isa in Isa::available() {
                assert_eq!(requant_block(isa, &st, acc), want, "{isa:?} {st:?} {acc:?}");
            }
        }
    }

    /// The Arm DSP level's stage (plain Rust, so checked here on the host)
    /// equals the portable one on edge and random parameters: every shift
    /// −34..=34 (its fast form takes shift ≤ 0), multipliers at the edges
    /// (`i32::MIN` included), saturating accumulators and biases.
    #[test]
    fn the_dsp_stage_equals_the_portable_one() {
        let mut rng = Rng::new(0xd5b);
        let n = if cfg!(miri) { 300 } else { 1_000_000 };
        for i in 0..n {
            let pick = |rng: &mut Rng| pick(rng, 600_000);
            let mult = match i % 4 {
                0 => rng.range_i32(1 << 30, i32::MAX),
                1 => E[rng.range_usize(0, E.len() - 1)],
                _ => pick(&mut rng),
            };
            let (x, y) = (rng.i8(), rng.i8());
            let st = Stage {
                bias: pick(&mut rng),
                mult,
                shift: i % 69 - 34,
                out_zp: rng.i8(),
                act_min: x.min(y),
                act_max: x.max(y),
            };
            let acc = [0; COLS].map(|_| pick(&mut rng));
            let want = st.decoded().apply_n(acc);
            assert_eq!(arm_dsp::block(&st, acc), want, "{st:?} {acc:?}");
        }
    }

    /// The 8-lane stage equals the reference [`requantize`] (after the
    /// saturating bias add) lane by lane at every level: every shift
    /// −31..=31 (and the clamped ±32..34), multipliers at the edges
    /// (`requant16` too, whole)
    /// (`i32::MIN` included, which the SIMD hands to the portable stage),
    /// saturating accumulators and biases, every zero point kind and
    /// activation range; on AVX2 also 16 lanes through one `pack16`
    /// (its lane order).
    #[test]
    fn requant8_equals_requantize_lane_by_lane() {
        use crate::kernels::requant::requantize;
        let mut rng = Rng::new(0x8a4e);
        let n: i32 = if cfg!(miri) { 300 } else { 400_000 };
        for i in 0..n {
            // ±600 000: the row conv's sums (18 taps · 255 · 128 < 2²⁰).
            let pick = |rng: &mut Rng| pick(rng, 600_000);
            let mult = match i % 4 {
                0 => rng.range_i32(1 << 30, i32::MAX),
                1 => E[rng.range_usize(0, E.len() - 1)],
                _ => pick(&mut rng),
            };
            let (x, y) = (rng.i8(), rng.i8());
            let st = Stage {
                bias: pick(&mut rng),
                mult,
                // Every shift, each ~6000 times; a few out of range.
                shift: if i % 50 == 0 {
                    rng.range_i32(-34, 34)
                } else {
                    i % 63 - 31
                },
                out_zp: rng.i8(),
                act_min: x.min(y),
                act_max: x.max(y),
            };
            let acc: [i32; 16] = core::array::from_fn(|_| pick(&mut rng));
            let want: [i8; 16] = acc.map(|a| {
                let (s, m) = (st, st.mult);
                requantize(
                    a.saturating_add(s.bias),
                    m,
                    s.shift,
                    s.out_zp,
                    s.act_min,
                    s.act_max,
                )
            });
            let lo8: [i32; 8] = core::array::from_fn(|j| acc[j]);
            for isa in Isa::available() {
                let got = requant8(isa, &st, lo8);
                assert_eq!(got[..], want[..8], "{isa:?} {st:?} {lo8:?}");
                assert_eq!(requant16(isa, &st, acc), want, "{isa:?} {st:?} {acc:?}");
            }
            #[cfg(target_arch = "x86_64")]
            if crate::kernels::opt::isa::machine() >= Isa::Avx2 {
                // SAFETY: the CPU has AVX2 (cpuid, above).
                #[allow(unsafe_code)]
                let got = unsafe { x86::avx2_16(&st.decoded(), acc) };
                match got {
                    Some(q) => assert_eq!(q, want, "{st:?} {acc:?}"),
                    None => assert_eq!(st.mult, i32::MIN),
                }
            }
        }
    }
}
