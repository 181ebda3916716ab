//! One map row of a 1×1 convolution over an int8 CHW map, exact int32
//! sums handed to the caller's output stage (the int8 backend's semantic
//! head, which dequantises them): column `col` of the row is the pixel's
//! channel vector `x[c][row][col] − x_zp`, and the blob's `[out][c]` weight
//! rows multiply it in place ([`gemm_s8_blocks`]).

use super::gemm_s8::{gemm_s8_blocks, COLS};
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
    let hw = mul(map.h, map.w)?;
    if map.c == 0 || map.c > MAX_DOT_LEN || row >= map.h || x.len() != mul(map.c, hw)? {
        return Err(KernelError::InputLen);
    }
    // A stride the compiler knows is non-zero: `step_by` links no panic.
    let Some(hwn) = NonZeroUsize::new(hw) else {
        return Err(KernelError::InputLen);
    };
    let zp = i16::from(x_zp);
    let fill = |col: usize, v: &mut [i16]| {
        // Channel c of pixel (row, col) is x[c·hw + at].
        let at = row * map.w + col;
        for (v, &q) in v.iter_mut().zip(x.iter().skip(at).step_by(hwn.get())) {
            *v = i16::from(q) - zp;
        }
    };
    gemm_s8_blocks(w, out, map.c, map.w, scratch, fill, emit)
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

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
