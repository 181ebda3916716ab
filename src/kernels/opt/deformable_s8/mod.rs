//! Optimised [`deformable_s8`]: same arguments, same output bits. The
//! reference gathers each channel's four tap values by a stride of `h·w`
//! through the CHW map, one channel at a time. On x86_64 with AVX2 the map
//! is copied once per call into HWC order (a tap's channels contiguous),
//! and 8 channels go at once: per tap an 8-byte load widened to f32, the
//! same `w·(q − zp)` terms summed over the taps in tap order from +0.0,
//! scaled, weighted and added to the channel's accumulator in point order
//! from +0.0 — each channel's f32 ops exactly the reference's (no FMA), so
//! the same bits. Other levels and shapes take the reference.

use super::isa::{self, Isa};
use crate::kernels::requant::quantize_f32_fast;
#[cfg(test)]
use crate::kernels::sample::deformable_s8;
use crate::kernels::sample::{deformable_s8_each, DeformArgs as Args};
use crate::kernels::{DeformShape, KernelError, MapShape, QParams};

/// Deformable sampling of an int8 map, bit-identical to [`deformable_s8`](crate::kernels::sample::deformable_s8)
/// (same errors too: the reference reports them).
#[allow(clippy::too_many_arguments)] // deformable_s8's arguments
pub fn deformable_s8_fast(
    fmap: &[i8],
    fq: QParams,
    map: MapShape,
    ds: DeformShape,
    refs: &[[f32; 2]],
    offsets: &[[f32; 2]],
    weights: &[f32],
    scratch: &mut [f32],
    out_q: QParams,
    out: &mut [i8],
) -> Result<(), KernelError> {
    let a = Args {
        fmap,
        fq,
        map,
        ds,
        refs,
        offsets,
        weights,
        out_q,
    };
    deformable_s8_fast_isa(isa::detected(), a, scratch, out, |acc, row| {
        for (o, &v) in row.iter_mut().zip(acc) {
            *o = quantize_f32_fast(v, out_q.scale, out_q.zero_point);
        }
    })
}

/// [`deformable_s8_fast`] with the instruction set `isa` (clamped to
/// [`isa::machine`]; the tests run every level) and the output stage
/// `finish(sums, out_row)` (as [`deformable_s8_each`]'s).
pub(crate) fn deformable_s8_fast_isa(
    isa: Isa,
    a: Args<'_>,
    scratch: &mut [f32],
    out: &mut [i8],
    finish: impl FnMut(&[f32], &mut [i8]),
) -> Result<(), KernelError> {
    #[cfg(target_arch = "x86_64")]
    #[allow(unsafe_code)]
    if isa.min(isa::machine()) >= Isa::Avx2 {
        let scratch_ok = scratch.len() >= crate::kernels::deformable_s8_scratch_len(a.map.c);
        if let (Ok((hw, ch, per_q)), true) = (a.check(out.len()), scratch_ok) {
            if x86::fits(&a.map, hw, ch) {
                // SAFETY: the level is at most `isa::machine()`, which saw
                // AVX2 in cpuid (and the OS saving YMM state).
                unsafe { x86::deform_avx2(&a, hw, ch, per_q, out, finish) };
                return Ok(());
            }
        }
    }
    let _ = isa;
    deformable_s8_each(a, scratch, out, finish)
}

#[cfg(target_arch = "x86_64")]
mod x86;

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::kernels::testutil::Rng;

    const MAX_C: usize = 64;
    const MAX_HW: usize = 17 * 17;
    const MAX_NQ: usize = 20;
    /// Points of one query over all its heads.
    const MAX_PQ: usize = 32;

    /// Points around and outside the map, its borders and cell centres, and
    /// non-finite ones (which sample 0).
    fn point(rng: &mut Rng, map: MapShape) -> [f32; 2] {
        let (h, w) = (map.h as f32, map.w as f32);
        match rng.range_usize(0, 9) {
            0 => [f32::NAN, 1.0],
            1 => [0.5, f32::INFINITY],
            2 => [f32::NEG_INFINITY, f32::NAN],
            3 => [1e30, -1e30],
            4 => [-1.0, w - 1.0],
            5 => [h - 1.0, -0.5],
            6 => [
                rng.range_usize(0, map.h) as f32,
                rng.range_usize(0, map.w) as f32,
            ],
            _ => [rng.f32(-2.5, h + 1.5), rng.f32(-2.5, w + 1.5)],
        }
    }

    /// Random shapes (the model's, heads of whole and partial vectors, maps
    /// past the HWC copy's bound), points and weights: every level equals
    /// the reference bit for bit.
    #[test]
    fn matches_the_reference_at_every_level() {
        let mut rng = Rng::new(62);
        for case in 0..60 {
            let (map, ds) = if case == 0 {
                // The model's: F_bev, one head, the refiner's 32 points.
                let map = MapShape {
                    c: 64,
                    h: 16,
                    w: 16,
                };
                (
                    map,
                    DeformShape {
                        nq: 20,
                        heads: 1,
                        points: 32,
                    },
                )
            } else {
                let (c, heads) = [
                    (8, 1),
                    (16, 2),
                    (24, 1),
                    (64, 1),
                    (64, 8),
                    (64, 4),
                    (12, 1),
                    (48, 2),
                ][rng.range_usize(0, 7)];
                let map = MapShape {
                    c,
                    h: rng.range_usize(1, 17),
                    w: rng.range_usize(1, 17),
                };
                let points = rng.range_usize(1, MAX_PQ / heads);
                (
                    map,
                    DeformShape {
                        nq: rng.range_usize(0, MAX_NQ),
                        heads,
                        points,
                    },
                )
            };
            let n = ds.nq * ds.heads * ds.points;
            let mut f = [0i8; MAX_C * MAX_HW];
            let f = rng.fill_i8(&mut f[..map.c * map.h * map.w]);
            let (mut refs, mut offs, mut wts) = (
                [[0.0f32; 2]; MAX_NQ],
                [[0.0f32; 2]; MAX_NQ * MAX_PQ],
                [0.0f32; MAX_NQ * MAX_PQ],
            );
            let refs = &mut refs[..ds.nq];
            let (offs, wts) = (&mut offs[..n], &mut wts[..n]);
            for r in refs.iter_mut() {
                *r = [rng.f32(-1.0, 1.0), rng.f32(-1.0, 1.0)];
            }
            offs.iter_mut().for_each(|o| *o = point(&mut rng, map));
            rng.fill_f32(wts, -1.0, 1.0);
            wts.iter_mut().step_by(5).for_each(|w| *w = 0.0);
            let p = |rng: &mut Rng| QParams {
                scale: rng.f32(0.005, 0.1),
                zero_point: rng.i8(),
            };
            let (fq, oq) = (p(&mut rng), p(&mut rng));
            let mut sc = [0.0f32; MAX_C];
            let mut want = [0i8; MAX_NQ * MAX_C];
            let want = &mut want[..ds.nq * map.c];
            deformable_s8(f, fq, map, ds, refs, offs, wts, &mut sc, oq, want).unwrap();
            let mut got = [0i8; MAX_NQ * MAX_C];
            let got = &mut got[..want.len()];
            deformable_s8_fast(f, fq, map, ds, refs, offs, wts, &mut sc, oq, got).unwrap();
            assert_eq!(got, &want[..], "{map:?} {ds:?} case {case}");
            let a = Args {
                fmap: f,
                fq,
                map,
                ds,
                refs,
                offsets: offs,
                weights: wts,
                out_q: oq,
            };
            // The f32 sums before quantisation, bit for bit (an i8 output
            // hides most one-ulp differences).
            let want = sums(None, a, &mut sc);
            for isa in Isa::available() {
                let got = sums(Some(isa), a, &mut sc);
                let bad = got.iter().zip(&want).position(|(g, w)| g != w);
                assert_eq!(
                    bad, None,
                    "{map:?} {ds:?} case {case} {isa:?}: first bad sum"
                );
            }
        }
    }

    /// The bits of every f32 sum, in output order, of the reference (`None`)
    /// or the fast kernel at `isa`.
    fn sums(isa: Option<Isa>, a: Args<'_>, sc: &mut [f32]) -> [u32; MAX_NQ * MAX_C] {
        let mut bits = [0u32; MAX_NQ * MAX_C];
        let mut out = [0i8; MAX_NQ * MAX_C];
        let out = &mut out[..a.ds.nq * a.map.c];
        let mut at = 0;
        let record = |acc: &[f32], _: &mut [i8]| {
            for &v in acc {
                bits[at] = v.to_bits();
                at += 1;
            }
        };
        match isa {
            None => deformable_s8_each(a, sc, out, record),
            Some(isa) => deformable_s8_fast_isa(isa, a, sc, out, record),
        }
        .unwrap();
        bits
    }

    /// Bad arguments: the reference's errors at every level.
    #[test]
    fn errors_are_the_reference_ones() {
        let map = MapShape { c: 8, h: 2, w: 2 };
        let ds = DeformShape {
            nq: 1,
            heads: 1,
            points: 1,
        };
        let f = [0i8; 32];
        let ok = QParams {
            scale: 0.1,
            zero_point: 0,
        };
        let bad = QParams {
            scale: 0.0,
            zero_point: 0,
        };
        let cases: [(usize, usize, QParams, usize); 4] = [
            (32, 8, ok, 8),
            (31, 8, ok, 8),
            (32, 8, bad, 8),
            (32, 7, ok, 8),
        ];
        for (flen, slen, fq, olen) in cases {
            let mut sc = [0.0f32; 8];
            let (mut o1, mut o2) = ([0i8; 8], [0i8; 8]); // outputs: the main test
            let want = deformable_s8(
                &f[..flen],
                fq,
                map,
                ds,
                &[[0.0; 2]],
                &[[0.5; 2]],
                &[1.0],
                &mut sc[..slen],
                ok,
                &mut o1[..olen],
            );
            for isa in Isa::available() {
                let a = Args {
                    fmap: &f[..flen],
                    fq,
                    map,
                    ds,
                    refs: &[[0.0; 2]],
                    offsets: &[[0.5; 2]],
                    weights: &[1.0],
                    out_q: ok,
                };
                let got =
                    deformable_s8_fast_isa(isa, a, &mut sc[..slen], &mut o2[..olen], |_, _| {});
                assert_eq!(got, want, "{flen} {slen} {isa:?}");
            }
        }
    }
}
