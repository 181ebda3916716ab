//! One map row of a 1×1 convolution over an int8 CHW map, exact int32
//! sums handed to the caller's output stage (the int8 backend's semantic
//! head, which dequantises them): column `col` of the row is the pixel's
//! channel vector `x[c][row][col] − x_zp`, and the blob's `[out][c]` weight
//! rows multiply it in place ([`super::gemm_s8::gemm_s8_blocks`]).

use super::gemm_s8::{gemm_s8, raw_into, Fill, Tap, COLS};
use super::isa::{self, Isa};
use crate::kernels::{mul, KernelError, MapShape, MAX_DOT_LEN};
use core::num::NonZeroUsize;

/// Scratch int16 values [`pointwise_row_s8_acc`] needs: [`COLS`] channel
/// vectors.
pub const fn pointwise_row_s8_scratch_len(map: &MapShape) -> usize {
    COLS.saturating_mul(map.c)
}

/// For every block of at most [`COLS`] columns `col0 ..` of map row `row`
/// and output channel `o`, `emit(o, col0, sums)` with `sums[k] = Σ_c
/// (x[c][row][col0 + k] − x_zp) · w[o][c]` (no bias; by blocks so that the
/// output stage reads each channel's parameters once per block). `w` is
/// `[out][map.c]`.
#[allow(clippy::too_many_arguments)] // the map, its row, the weights and the output stage
pub fn pointwise_row_s8_acc(
    map: MapShape,
    x: &[i8],
    x_zp: i8,
    w: &[i8],
    out: usize,
    row: usize,
    scratch: &mut [i16],
    emit: impl FnMut(usize, usize, &[i32]),
) -> Result<(), KernelError> {
    let isa = isa::detected();
    pointwise_row_s8_acc_isa(isa, map, x, x_zp, w, out, row, scratch, emit)
}

/// [`pointwise_row_s8_acc`] with the instruction set `isa` (clamped to
/// [`isa::machine`]; the tests run every level).
#[allow(clippy::too_many_arguments)] // pointwise_row_s8_acc's arguments + the level
pub(crate) fn pointwise_row_s8_acc_isa(
    isa: Isa,
    map: MapShape,
    x: &[i8],
    x_zp: i8,
    w: &[i8],
    out: usize,
    row: usize,
    scratch: &mut [i16],
    emit: impl FnMut(usize, usize, &[i32]),
) -> Result<(), KernelError> {
    let hw = mul(map.h, map.w)?;
    if map.c == 0 || map.c > MAX_DOT_LEN || row >= map.h || x.len() != mul(map.c, hw)? {
        return Err(KernelError::InputLen);
    }
    // Non-zero strides: `chunks_exact` links no panic.
    let (Some(hwn), Some(cn)) = (NonZeroUsize::new(hw), NonZeroUsize::new(map.c)) else {
        return Err(KernelError::InputLen);
    };
    let fill = Pixels {
        x,
        zp: x_zp,
        at: row * map.w,
        hwn,
        cn,
    };
    gemm_s8(isa, w, out, map.c, map.w, scratch, fill, emit)
}

/// The pointwise product's columns: pixel `j` of the row (`x` from `at`)
/// as its channel vector.
struct Pixels<'a> {
    x: &'a [i8],
    zp: i8,
    /// The row's first pixel in each channel plane.
    at: usize,
    /// The plane size and the channel count, non-zero (`chunks_exact`
    /// links no panic).
    hwn: NonZeroUsize,
    cn: NonZeroUsize,
}

impl Pixels<'_> {
    /// Columns `j0 .. j0 + valid` into `cols` ([`COLS`] × channels), the
    /// rest padding. A block's COLS pixels are one contiguous run of each
    /// channel plane: one read per channel for all of them (column by
    /// column, the strided gather cost ~10 instructions a value).
    #[inline(always)]
    fn block<T: Tap>(&self, j0: usize, valid: usize, cols: &mut [T]) {
        let (zp, at) = (self.zp, self.at + j0);
        let mut cs = cols.chunks_exact_mut(self.cn.get());
        let [c0, c1, c2, c3]: [&mut [T]; COLS] =
            core::array::from_fn(|_| cs.next().unwrap_or_default());
        let planes = self.x.chunks_exact(self.hwn.get());
        let it = planes.zip(c0.iter_mut().zip(c1).zip(c2.iter_mut().zip(c3.iter_mut())));
        for (plane, ((d0, d1), (d2, d3))) in it {
            let run: [T; COLS] = match plane.get(at..at + COLS) {
                Some(r) if valid == COLS => {
                    core::array::from_fn(|p| r.get(p).map_or(T::pad(zp), |&q| T::tap(q, zp)))
                }
                _ => core::array::from_fn(|p| {
                    let q = plane.get(at + p).filter(|_| p < valid);
                    q.map_or(T::pad(zp), |&q| T::tap(q, zp))
                }),
            };
            [*d0, *d1, *d2, *d3] = run;
        }
    }
}

impl Fill for Pixels<'_> {
    #[inline(always)]
    fn fill(&mut self, j0: usize, valid: usize, _: usize, cols: &mut [i16]) {
        self.block(j0, valid, cols);
    }

    fn raw_zp(&self) -> Option<i8> {
        Some(self.zp)
    }

    #[inline(always)]
    fn raw<'b>(
        &'b mut self,
        j0: usize,
        valid: usize,
        _: usize,
        buf: &'b mut [i8],
    ) -> [&'b [i8]; COLS] {
        raw_into(buf, self.cn.get(), |b| self.block(j0, valid, b))
    }

    const INTERLEAVE: bool = true;

    /// Four channel planes at a time: the block's run of each (one read
    /// per channel for all its pixels), byte-interleaved; a short last
    /// group's missing channels are 0 bytes.
    #[inline(always)]
    fn interleave(
        &mut self,
        j0: usize,
        valid: usize,
        _: usize,
        cols: usize,
        blk: &mut [u8],
        _: &mut [i8],
    ) {
        let (at, step) = (self.at + j0, 4 * cols);
        let Some(step) = NonZeroUsize::new(step) else {
            return;
        };
        let mut planes = self.x.chunks_exact(self.hwn.get());
        for grp in blk.chunks_exact_mut(step.get()) {
            for b in 0..4 {
                let run = planes
                    .next()
                    .and_then(|pl| pl.get(at..at + valid))
                    .unwrap_or(&[]);
                for p in 0..valid {
                    if let Some(d) = grp.get_mut(4 * p + b) {
                        *d = run.get(p).map_or(0, |&q| q as u8 ^ 0x80);
                    }
                }
            }
        }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::kernels::testutil::Rng;

    /// Every level's sums equal a textbook i64 dot over the strided channel
    /// vectors, each (channel, column) emitted once: widths that leave
    /// every remainder of the column blocks, every row (the last block of
    /// the last row ends at the end of its plane), channel counts across
    /// the 8- / 16-lane tails, extreme values (−128 at zero point 127).
    #[test]
    fn every_level_equals_the_textbook_sums() {
        const C: usize = 40;
        const W: usize = 11;
        const H: usize = 3;
        const OUT: usize = 5;
        let mut rng = Rng::new(0x9017);
        let mut x = [0i8; C * H * W];
        let mut w = [0i8; OUT * C];
        let mut scratch = [0i16; COLS * C];
        for case in 0..60usize {
            let map = MapShape {
                c: 1 + (case * 7) % C,
                h: 1 + case % H,
                w: 1 + (case * 5) % W,
            };
            let out = 1 + case % OUT;
            let extreme = case % 11 == 3;
            let zp = if extreme { 127 } else { rng.i8() };
            let (n, hw) = (map.c * map.h * map.w, map.h * map.w);
            for v in x[..n].iter_mut() {
                *v = if extreme { -128 } else { rng.i8() };
            }
            for v in w[..out * map.c].iter_mut() {
                *v = if extreme { -128 } else { rng.i8() };
            }
            for row in 0..map.h {
                for isa in Isa::available() {
                    let mut seen = [[None; W]; OUT];
                    let (x, w) = (&x[..n], &w[..out * map.c]);
                    pointwise_row_s8_acc_isa(
                        isa,
                        map,
                        x,
                        zp,
                        w,
                        out,
                        row,
                        &mut scratch,
                        |o, c0, acc| {
                            for (k, &a) in acc.iter().enumerate() {
                                assert!(seen[o][c0 + k].is_none(), "{isa:?} twice");
                                seen[o][c0 + k] = Some(i64::from(a));
                            }
                        },
                    )
                    .unwrap();
                    for o in 0..out {
                        for col in 0..map.w {
                            let want: i64 = (0..map.c)
                                .map(|c| {
                                    let q = i64::from(x[c * hw + row * map.w + col]);
                                    (q - i64::from(zp)) * i64::from(w[o * map.c + c])
                                })
                                .sum();
                            assert_eq!(
                                seen[o][col],
                                Some(want),
                                "{isa:?} {map:?} row {row} o {o} col {col}"
                            );
                        }
                        assert!(seen[o][map.w..].iter().all(Option::is_none));
                    }
                }
            }
        }
    }

    /// A map of zero columns (so a zero channel stride) is an error, not the
    /// `step_by(0)` panic it used to reach.
    #[test]
    fn zero_width_map_is_an_error() {
        let map = MapShape { c: 2, h: 3, w: 0 };
        let (w, mut scratch) = ([1i8; 4], [0i16; 64]);
        let mut called = false;
        let r = pointwise_row_s8_acc(map, &[], 0, &w, 2, 0, &mut scratch, |_, _, _: &[i32]| {
            called = true
        });
        assert_eq!(r, Err(KernelError::InputLen));
        assert!(!called);
    }
}
