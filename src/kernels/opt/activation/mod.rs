//! The optimised activations, each bit-identical to its reference in
//! [`crate::kernels::activation`]: [`sigmoid_f32_fast`],
//! [`softmax_rows_f32_fast`], the softmax of one row, of 4 rows side by
//! side and down columns, all over [`expf_in_place`], at the level in use
//! ([`isa::detected`]) or a given one (the tests run every level).
//!
//! `e^x` over a slice, bit-identical to `libm::expf` (libm 0.2.16: FreeBSD
//! `e_expf` in f32 arithmetic, then `scalbnf`). The portable level is
//! `libm::expf` itself; on x86_64 with AVX2, `x86::expf_x8_by` evaluates the
//! same f32 operations 8 lanes at a time: libm's branches on `|x|` become
//! per-lane selects, and `scalbnf`'s two-step scale becomes two multiplies
//! (the first by 1.0, exact, where libm skips it). Only `avx2` is enabled,
//! so no multiply-add is ever fused and every operation rounds as libm's.

use super::isa::{self, Isa};
use crate::kernels::activation::softmax_row_by;
use crate::kernels::{KernelError, RowsShape};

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

/// [`sigmoid_f32`](crate::kernels::sigmoid_f32)'s bits with its `expf`s
/// 8 wide where the CPU allows (`expf_in_place`: `libm::expf`'s bits).
pub fn sigmoid_f32_fast(x: &mut [f32]) {
    x.iter_mut().for_each(|v| *v = -*v);
    expf_in_place(isa::detected(), x);
    x.iter_mut().for_each(|v| *v = 1.0 / (1.0 + *v));
}

/// [`softmax_rows_f32`](crate::kernels::softmax_rows_f32)'s bits (the
/// same errors) at the level in use.
pub fn softmax_rows_f32_fast(shape: RowsShape, x: &mut [f32]) -> Result<(), KernelError> {
    if x.len() != shape.len()? {
        return Err(KernelError::InputLen);
    }
    if shape.cols == 0 {
        return Ok(());
    }
    let isa = isa::detected();
    for row in x.chunks_exact_mut(shape.cols) {
        softmax_row_isa(isa, row);
    }
    Ok(())
}

/// The reference `softmax_row`'s bits at the level in use (the AVX2 one
/// takes 8 `expf`s at a time).
pub(crate) fn softmax_row(row: &mut [f32]) {
    softmax_row_isa(isa::detected(), row);
}

/// [`softmax_row`] with the instruction set `isa` for its `expf`s (the
/// bit-exact 8-lane `expf` on AVX2): the same f32 values at every level.
pub(crate) fn softmax_row_isa(isa: Isa, row: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    #[allow(unsafe_code)]
    if isa.min(isa::machine()) >= Isa::Avx2 {
        // SAFETY: the level is at most `isa::machine()`, which saw AVX2
        // in cpuid (and the OS saving YMM state).
        unsafe { x86::softmax_row_avx2(row) };
        return;
    }
    let _ = isa;
    softmax_row_by(row, |a| a.map(libm::expf));
}

/// [`softmax_row`] of each of four rows `x[r][..n]` (`n` clamped to `N`)
/// with the instruction set `isa`: each row's bits, the rows side by side
/// on AVX2 (their sums as the lanes of one vector: the one-row sum is a
/// dependent add chain in key order). x86_64 only: its one caller is the
/// AVX2 attention.
#[cfg(target_arch = "x86_64")]
pub(crate) fn softmax_rows4<const N: usize>(isa: Isa, x: &mut [[f32; N]; 4], n: usize) {
    #[allow(unsafe_code)]
    if isa.min(isa::machine()) >= Isa::Avx2 {
        // SAFETY: the level is at most `isa::machine()`, which saw AVX2
        // in cpuid (and the OS saving YMM state).
        unsafe { x86::softmax_rows4_avx2(x, n) };
        return;
    }
    for r in x.iter_mut() {
        softmax_row_isa(isa, r.get_mut(..n.min(N)).unwrap_or(&mut []));
    }
}

/// Softmax down every column of `x` (`[n][W]`: column `j` is one softmax
/// over `x[0][j] … x[n − 1][j]`), with the instruction set `isa`. Each
/// column gets exactly [`softmax_row`]'s operations in its order (the max
/// folded from −∞, `expf(v − m)`, the sum in row order from 0.0, `e / s`),
/// so the bits of transposing and calling it per column; the columns run
/// side by side, which many short rows (the seg head's 7 classes per
/// pixel) cannot do. At the level in use, the element loops compiled for
/// it ([`isa::vectorised`]).
pub(crate) fn softmax_cols<const W: usize>(x: &mut [[f32; W]]) {
    let isa = isa::detected();
    isa::vectorised(
        #[inline(always)]
        || softmax_cols_isa(isa, x),
    )
}

/// [`softmax_cols`] with the instruction set `isa` for its `expf`s.
#[inline(always)]
pub(crate) fn softmax_cols_isa<const W: usize>(isa: Isa, x: &mut [[f32; W]]) {
    let mut m = [f32::NEG_INFINITY; W];
    for r in x.iter() {
        for (m, &v) in m.iter_mut().zip(r) {
            *m = m.max(v);
        }
    }
    let mut sum = [0.0f32; W];
    for r in x.iter_mut() {
        for (v, &m) in r.iter_mut().zip(&m) {
            *v -= m;
        }
        expf_in_place(isa, r);
        for (s, &v) in sum.iter_mut().zip(r.iter()) {
            *s += v;
        }
    }
    for r in x.iter_mut() {
        for (v, &s) in r.iter_mut().zip(&sum) {
            *v /= s;
        }
    }
}

#[cfg(target_arch = "x86_64")]
pub(crate) mod x86;

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::kernels::activation::tests::{softmax_row_libm, test_row};
    use crate::kernels::testutil::Rng;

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

    /// Every level's softmax equals the scalar libm one bit for bit (NaN:
    /// both NaN) on rows of every length 1..=300, with ±inf, ±f32::MAX,
    /// NaN, large spreads, ties and all −inf rows.
    #[test]
    fn softmax_every_isa_equals_scalar_libm() {
        let mut rng = Rng::new(0x50f7);
        for isa in Isa::available() {
            for len in 1..=300 {
                for case in 0..6 {
                    let mut x = [0.0f32; 300];
                    let x = &mut x[..len];
                    test_row(&mut rng, x, case, len % 7 == 0);
                    let mut want = [0.0f32; 300];
                    let want = &mut want[..len];
                    want.copy_from_slice(x);
                    softmax_row_libm(want);
                    softmax_row_isa(isa, x);
                    for (i, (&v, &w)) in x.iter().zip(want.iter()).enumerate() {
                        assert!(
                            same(v, w),
                            "{isa:?} len {len} case {case} [{i}]: {v:e} vs {w:e}"
                        );
                    }
                }
            }
        }
    }

    /// Four rows side by side equal the scalar libm softmax of each row,
    /// bit for bit, at every level: lengths 1..=300 (whole 8-key chunks
    /// and every tail), the rows of one call of different kinds (spreads,
    /// specials, ties, all −inf), entries past `n` untouched.
    #[test]
    #[cfg(target_arch = "x86_64")]
    fn softmax_rows4_equal_the_row_softmax_of_each_row() {
        const N: usize = 300;
        let mut rng = Rng::new(0x4a0e);
        for isa in Isa::available() {
            for n in 1..=N {
                let mut x = [[0.0f32; N]; 4];
                for (r, row) in x.iter_mut().enumerate() {
                    let case = (n + r) % 6;
                    test_row(&mut rng, &mut row[..n], case, (n + r) % 11 == 0);
                    rng.fill_f32(&mut row[n..], -5.0, 5.0);
                }
                let mut want = x;
                for row in want.iter_mut() {
                    softmax_row_libm(&mut row[..n]);
                }
                softmax_rows4(isa, &mut x, n);
                for (r, (got, want)) in x.iter().zip(&want).enumerate() {
                    for (i, (&v, &w)) in got.iter().zip(want).enumerate() {
                        assert!(same(v, w), "{isa:?} n {n} row {r} [{i}]: {v:e} vs {w:e}");
                    }
                }
            }
        }
    }

    /// Column softmaxes equal the scalar libm softmax of each column, bit
    /// for bit, at every level: 1..=9 rows, widths 64 (the seg head's) and
    /// 5, spreads up to 1e30, ±inf / ±MAX / ±0 mixed in.
    #[test]
    fn softmax_cols_equal_the_row_softmax_of_each_column() {
        const SPECIAL: [f32; 6] = [f32::NEG_INFINITY, f32::MAX, -f32::MAX, 0.0, -0.0, 1e-30];
        fn check<const W: usize>(rng: &mut Rng) {
            for isa in Isa::available() {
                for n in 1..=9 {
                    for case in 0..4 {
                        let mut x = [[0.0f32; W]; 9];
                        let x = &mut x[..n];
                        let spread = [1.0, 30.0, 200.0, 1e30][case];
                        for r in x.iter_mut() {
                            rng.fill_f32(r, -spread, spread);
                        }
                        if case >= 2 {
                            for _ in 0..rng.range_usize(1, 6) {
                                let v = SPECIAL[rng.range_usize(0, SPECIAL.len() - 1)];
                                x[rng.range_usize(0, n - 1)][rng.range_usize(0, W - 1)] = v;
                            }
                        }
                        let mut want = [[0.0f32; W]; 9];
                        for j in 0..W {
                            let mut col = [0.0f32; 9];
                            for i in 0..n {
                                col[i] = x[i][j];
                            }
                            softmax_row_libm(&mut col[..n]);
                            for i in 0..n {
                                want[i][j] = col[i];
                            }
                        }
                        softmax_cols_isa(isa, x);
                        for i in 0..n {
                            for j in 0..W {
                                let (v, w) = (x[i][j], want[i][j]);
                                assert!(
                                    v.to_bits() == w.to_bits() || (v.is_nan() && w.is_nan()),
                                    "{isa:?} n {n} case {case} [{i}][{j}]: {v:e} vs {w:e}"
                                );
                            }
                        }
                    }
                }
            }
        }
        let mut rng = Rng::new(0xc015);
        check::<64>(&mut rng);
        check::<5>(&mut rng);
    }

    /// The fast sigmoid and row softmax equal the reference ones bit for
    /// bit (NaN: both NaN) at the level in use, with the same errors.
    #[test]
    fn fast_sigmoid_and_softmax_rows_equal_the_reference() {
        use crate::kernels::{sigmoid_f32, softmax_rows_f32};
        let mut rng = Rng::new(0x5f57);
        for len in [0usize, 1, 7, 8, 9, 20, 64, 203] {
            let mut x = [0.0f32; 203];
            rng.fill_f32(&mut x, -120.0, 120.0);
            x[..8.min(len)].copy_from_slice(
                &[
                    0.0,
                    -0.0,
                    f32::INFINITY,
                    -f32::INFINITY,
                    f32::NAN,
                    1e-8,
                    88.8,
                    -104.0,
                ][..8.min(len)],
            );
            let (mut a, mut b) = (x, x);
            sigmoid_f32(&mut a[..len]);
            sigmoid_f32_fast(&mut b[..len]);
            assert!(
                a.iter().zip(&b).all(|(&v, &w)| same(v, w)),
                "sigmoid len {len}"
            );
            for cols in [1usize, 5, 8, 20] {
                let rows = len / cols;
                let shape = RowsShape { rows, cols };
                let (mut a, mut b) = (x, x);
                softmax_rows_f32(shape, &mut a[..rows * cols]).unwrap();
                softmax_rows_f32_fast(shape, &mut b[..rows * cols]).unwrap();
                assert!(
                    a.iter().zip(&b).all(|(&v, &w)| same(v, w)),
                    "softmax {shape:?}"
                );
            }
        }
        let mut x = [0.0f32; 6];
        for shape in [
            RowsShape { rows: 2, cols: 4 },
            RowsShape { rows: 2, cols: 0 },
        ] {
            assert_eq!(
                softmax_rows_f32_fast(shape, &mut x),
                softmax_rows_f32(shape, &mut [0.0f32; 6])
            );
        }
    }
}
