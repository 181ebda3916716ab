//! The x86_64 row path of [`super::conv2d_s8_fast`]: a dense conv with few
//! taps (the encoder's first layer) on the portable / SSE2 levels
//! ([`RowConv::run`]) and on AVX2 / AVX-VNNI ([`RowConv::rows_avx`]).
//! Compiled only on x86_64 (its rows live on the stack, which the
//! Cortex-M7 build keeps for the column engine's small scratch); entered
//! only through [`rows`], from `super`'s dispatch.

use super::{stage, Conv2dShape, Isa, COLS};
use crate::kernels::conv2d::{tap_outputs, tap_range};
use crate::kernels::opt::requant::{requant_into, Lanes8, Stage};
use crate::kernels::requant::ChannelRequant;
use crate::kernels::Requant;
use core::arch::x86_64::{
    __m128i, __m256i, _mm256_add_epi32, _mm256_dpwssd_avx_epi32, _mm256_loadu_si256,
    _mm256_madd_epi16, _mm256_packs_epi32, _mm256_permute2x128_si256, _mm256_permute4x64_epi64,
    _mm256_set1_epi32, _mm256_setzero_si256, _mm256_slli_epi32, _mm256_srai_epi32,
    _mm256_storeu_si256, _mm256_unpackhi_epi16, _mm256_unpacklo_epi16, _mm_loadu_si128,
    _mm_storeu_si128,
};
use core::num::NonZeroUsize;

/// Runs the row path into `y` when the shape is one it takes (dense, at
/// most [`ROW_TAPS_MAX`] taps and [`ROW_OW_MAX`] output columns; `y`, `len
/// = in_c · k · k` and the parameters checked by the caller) and returns
/// whether it did. `isa` is at most `isa::machine()`.
#[allow(clippy::too_many_arguments)] // the conv's arguments + the level
#[inline(always)]
pub(super) fn rows(
    isa: Isa,
    s: Conv2dShape,
    (oh, ow, len): (usize, usize, usize),
    [oy0, oy1]: [usize; 2],
    x: &[i8],
    x_zp: i8,
    w: &[i8],
    bias: Option<&[i32]>,
    rq: &Requant<'_>,
    y: &mut [i8],
) -> bool {
    if s.groups != 1 || len > ROW_TAPS_MAX || ow > ROW_OW_MAX {
        return false;
    }
    let r = RowConv {
        s,
        oh,
        oy0,
        oy1,
        ow,
        len,
        x,
        zp: i16::from(x_zp),
        w,
        bias,
        rq,
    };
    #[allow(unsafe_code)]
    if isa >= Isa::Avx2 {
        // SAFETY: `isa` is at most `isa::machine()`, which saw AVX2
        // in cpuid (and the OS saving YMM state).
        unsafe { r.run_avx2(isa, y) };
    } else {
        r.run(isa, y);
    }
    true
}

/// Most taps (`in_c · k · k`) of the row path: 3 input channels, 3 × 3.
const ROW_TAPS_MAX: usize = 27;
/// Most output columns of the row path (the encoder's first conv: 64; a
/// multiple of its AVX2 level's 16-column blocks).
const ROW_OW_MAX: usize = 64;
/// Tap pairs of the AVX2 row path.
const ROW_PAIRS_MAX: usize = ROW_TAPS_MAX.div_ceil(2);
/// Output channels whose weight pairs and stages the AVX2 row path
/// decodes at a time (the encoder's first conv: 16).
const ROW_OC_CHUNK: usize = 16;

/// The row path (x86_64) for a dense conv with few taps, i.e. the encoder's
/// first layer (2 input channels: 18-long dots, which the column engine
/// blocks badly): per output row, the taps' input rows `x − x_zp` (0 for
/// padding) are laid out `[tap][ox]`, then every channel's row of sums is
/// `Σ_tap w · row_tap`, vectorised along the output row, and requantised
/// ([`requant_into`]; on AVX2 by tap pairs and 8-lane stages:
/// [`RowConv::rows_avx`]). The same exact integer sums, so the same bytes.
/// Its rows live on the stack (3.4 KiB; AVX2 ≈ 8 KiB), so the path is
/// x86_64-only (Cortex-M7 keeps the column engine's small scratch).
struct RowConv<'a> {
    s: Conv2dShape,
    oh: usize,
    /// The output rows computed, `oy0 .. oy1` (a band of the time-sliced
    /// plan, or all).
    oy0: usize,
    oy1: usize,
    ow: usize,
    /// Taps per output, `in_c · k · k`.
    len: usize,
    x: &'a [i8],
    zp: i16,
    w: &'a [i8],
    bias: Option<&'a [i32]>,
    rq: &'a Requant<'a>,
}

impl RowConv<'_> {
    /// The AVX2 row path ([`Self::rows_avx`]; `vpdpwssd` where `isa` has
    /// AVX-VNNI).
    #[target_feature(enable = "avx2")]
    fn run_avx2(&self, isa: Isa, y: &mut [i8]) {
        #[allow(unsafe_code)]
        if isa >= Isa::AvxVnni {
            // SAFETY: `isa` is at most `isa::machine()`, which saw
            // AVX-VNNI (with AVX2) in cpuid.
            unsafe { self.run_vnni(y) };
        } else {
            // SAFETY: this function is compiled with AVX2.
            unsafe { self.rows_avx(y, |a, x, w| _mm256_add_epi32(a, _mm256_madd_epi16(x, w))) };
        }
    }

    /// [`Self::rows_avx`] with the fused multiply-add of AVX-VNNI (the same
    /// pair products and adds; it wraps like `vpaddd`, which the exact sums
    /// never reach).
    #[target_feature(enable = "avx2,avxvnni")]
    fn run_vnni(&self, y: &mut [i8]) {
        // SAFETY: this function is compiled with AVX2 and AVX-VNNI.
        #[allow(unsafe_code)]
        unsafe {
            self.rows_avx(y, |a, x, w| _mm256_dpwssd_avx_epi32(a, x, w))
        };
    }

    /// Tap `t`'s inputs for output row `oy`, `x − x_zp` per output column
    /// (0 for padding), into `row` (`ow` long, zeroed by the caller).
    #[inline(always)]
    fn tap_row(&self, oy: usize, t: usize, row: &mut [i16]) {
        let s = &self.s;
        let (k, plane) = (s.k, s.in_h * s.in_w);
        // Tap t = (ic, ky, kx) reads input row oy·stride + ky − pad at
        // columns ox·stride + kx − pad: in range for ox in lo..hi.
        let (ic, ky, kx) = (t / (k * k), t / k % k, t % k);
        let (ky0, ky1) = tap_range(oy, s.stride, s.pad, k, s.in_h);
        if ky < ky0 || ky >= ky1 {
            return;
        }
        let iy = oy * s.stride + ky - s.pad;
        let (lo, hi) = tap_outputs(kx, s.stride, s.pad, s.in_w, self.ow);
        let at = ic * plane + iy * s.in_w;
        let src = self.x.get(at..at + s.in_w).unwrap_or(&[]);
        // ox = lo reads column lo·stride + kx − pad ≥ 0.
        let first = (lo * s.stride + kx).saturating_sub(s.pad);
        let (dst, src) = (row.get_mut(lo..hi).unwrap_or(&mut []), src.get(first..));
        let src = src.unwrap_or(&[]);
        // The encoder's strides as constants: the strided reads then
        // vectorise (shuffles) instead of stepping an iterator.
        match s.stride {
            1 => strided::<1>(dst, src, 1, self.zp),
            2 => strided::<2>(dst, src, 2, self.zp),
            st => strided::<0>(dst, src, st, self.zp),
        }
    }

    /// Every output row of every channel into `y` (`[out_c][oh][ow]`,
    /// checked by the caller, as are `len` and `ow`): the portable and
    /// SSE2 levels.
    #[inline(always)]
    fn run(&self, isa: Isa, y: &mut [i8]) {
        let (s, ow, len) = (&self.s, self.ow, self.len);
        let npix = self.oh * ow;
        let mut taps = [0i16; ROW_TAPS_MAX * ROW_OW_MAX];
        for oy in self.oy0..self.oy1 {
            for (t, row) in taps.chunks_exact_mut(ow).take(len).enumerate() {
                row.iter_mut().for_each(|v| *v = 0);
                self.tap_row(oy, t, row);
            }
            for oc in 0..s.out_c {
                let wr = self.w.get(oc * len..(oc + 1) * len).unwrap_or(&[]);
                let mut acc = [0i32; ROW_OW_MAX];
                let acc = acc.get_mut(..ow).unwrap_or(&mut []);
                for (&wv, row) in wr.iter().zip(taps.chunks_exact(ow)) {
                    let wv = i32::from(wv);
                    for (a, &v) in acc.iter_mut().zip(row) {
                        *a += wv * i32::from(v);
                    }
                }
                let st = stage(self.bias, self.rq, oc);
                let at = oc * npix + oy * ow;
                let yr = y.get_mut(at..at + ow).unwrap_or(&mut []);
                for (a, o) in acc.chunks(COLS).zip(yr.chunks_mut(COLS)) {
                    requant_into(isa, &st, a, o);
                }
            }
        }
    }

    /// The AVX2 row path, `mac(acc, x, w)` adding the pair products of `x`
    /// and `w` to `acc` (`vpmaddwd` + `vpaddd`, or `vpdpwssd`). Per output
    /// row, taps 2p and 2p + 1 are interleaved as i16 pairs, 8 output
    /// columns to a register (an odd last tap pairs with zeros); a
    /// channel's weight pair is one broadcast i32, so 16 columns take one
    /// `mac` per register and tap pair, and are requantised by
    /// [`Lanes8`] (built once per channel and row). Columns past `ow` in
    /// the last 16-block are computed on zero taps and not stored.
    ///
    /// # Safety
    /// The CPU has AVX2 and whatever `mac` uses.
    #[inline(always)]
    #[allow(unsafe_code)]
    unsafe fn rows_avx(&self, y: &mut [i8], mac: impl Fn(__m256i, __m256i, __m256i) -> __m256i) {
        let (s, ow, len) = (&self.s, self.ow, self.len);
        let npix = self.oh * ow;
        let np = len.div_ceil(2);
        let nb = ow.div_ceil(16);
        // [16-column block][pair][8-column half].
        let mut pairs = [[[_mm256_setzero_si256(); 2]; ROW_PAIRS_MAX]; ROW_OW_MAX / 16];
        // Strides 1 and 2 read their taps from the input rows widened once
        // (a shape-only choice).
        let widened =
            s.stride <= 2 && s.in_c * s.k <= ROW_INPUTS && s.pad + s.in_w <= ROW_INPUT_LEN;
        let mut inputs = [[0i16; ROW_INPUT_LEN]; ROW_INPUTS];
        // Channels in chunks: their weight pairs and stages decoded once.
        for oc0 in (0..s.out_c).step_by(ROW_OC_CHUNK) {
            let nc = (s.out_c - oc0).min(ROW_OC_CHUNK);
            let mut wp = [[0i32; ROW_PAIRS_MAX]; ROW_OC_CHUNK];
            let mut cr = [Stage::default().decoded(); ROW_OC_CHUNK];
            for (c, (wp, cr)) in wp.iter_mut().zip(&mut cr).take(nc).enumerate() {
                let oc = oc0 + c;
                let wr = self.w.get(oc * len..(oc + 1) * len).unwrap_or(&[]);
                // Low half tap 2p, high half 2p + 1 (0 past the row).
                for (p, v) in wp.iter_mut().take(np).enumerate() {
                    let at = |i: usize| u32::from(wr.get(i).copied().unwrap_or(0) as u8);
                    let (a, b) = (at(2 * p), at(2 * p + 1));
                    // Sign-extended to i16 each.
                    let ext = |v: u32| (v as u8 as i8 as i16 as u16) as u32;
                    *v = (ext(a) | ext(b) << 16) as i32;
                }
                *cr = stage(self.bias, self.rq, oc).decoded();
            }
            for oy in self.oy0..self.oy1 {
                if widened {
                    self.widen_rows(oy, &mut inputs);
                }
                let mut rows = [[0i16; ROW_OW_MAX]; 2];
                for (p, pair) in (0..np).zip(0..ROW_PAIRS_MAX) {
                    for (h, row) in rows.iter_mut().enumerate() {
                        let t = 2 * p + h;
                        if t >= len {
                            row.iter_mut().for_each(|v| *v = 0);
                        } else if widened {
                            // SAFETY: the caller's (AVX2).
                            unsafe { gather(&inputs, s.k, s.stride, t, row) };
                        } else {
                            row.iter_mut().for_each(|v| *v = 0);
                            self.tap_row(oy, t, row.get_mut(..ow).unwrap_or(&mut []));
                        }
                    }
                    let [ra, rb] = &rows;
                    for ((blk, a), b) in pairs
                        .iter_mut()
                        .zip(ra.chunks_exact(16))
                        .zip(rb.chunks_exact(16))
                        .take(nb)
                    {
                        // SAFETY: `a`, `b` are 16 i16 each (32 readable bytes).
                        let (a, b) = unsafe {
                            (
                                _mm256_loadu_si256(a.as_ptr().cast()),
                                _mm256_loadu_si256(b.as_ptr().cast()),
                            )
                        };
                        // In-lane interleaves: columns 0..4 | 8..12 and
                        // 4..8 | 12..16; then whole halves in order.
                        let (lo, hi) = (_mm256_unpacklo_epi16(a, b), _mm256_unpackhi_epi16(a, b));
                        if let Some(x) = blk.get_mut(pair) {
                            *x = [
                                _mm256_permute2x128_si256(lo, hi, 0x20),
                                _mm256_permute2x128_si256(lo, hi, 0x31),
                            ];
                        }
                    }
                }
                for (c, (wp, cr)) in wp.iter().zip(&cr).take(nc).enumerate() {
                    let at = (oc0 + c) * npix + oy * ow;
                    let yr = y.get_mut(at..at + ow).unwrap_or(&mut []);
                    let lanes = Lanes8::new(cr);
                    for (blk, out) in pairs.iter().zip(yr.chunks_mut(16)) {
                        let mut acc = [_mm256_setzero_si256(); 2];
                        for (x, &w) in blk.iter().zip(wp).take(np) {
                            let w = _mm256_set1_epi32(w);
                            acc = [mac(acc[0], x[0], w), mac(acc[1], x[1], w)];
                        }
                        let q = match lanes {
                            Some(l) => l.pack16(l.scale(acc[0]), l.scale(acc[1])),
                            None => reference16(cr, acc),
                        };
                        match <&mut [i8; 16]>::try_from(&mut *out) {
                            // SAFETY: `o` is 16 writable bytes.
                            Ok(o) => unsafe { _mm_storeu_si128(o.as_mut_ptr().cast(), q) },
                            // A short last block.
                            Err(_) => {
                                let mut b = [0i8; 16];
                                // SAFETY: `b` is 16 writable bytes.
                                unsafe { _mm_storeu_si128(b.as_mut_ptr().cast(), q) };
                                out.iter_mut().zip(b).for_each(|(o, v)| *o = v);
                            }
                        }
                    }
                }
            }
        }
    }
}

/// Rows `(ic, ky)` of the AVX2 row path's widened inputs (3 × 3: 9).
const ROW_INPUTS: usize = 9;
/// A widened input row: `pad` zeros, `x − x_zp`, zeros; long enough for
/// stride 2's loads of 32 values at `2·ox + kx` (`ox` < 64 by 16, `kx` < 5).
const ROW_INPUT_LEN: usize = 2 * (ROW_OW_MAX - 16) + 4 + 32;

impl RowConv<'_> {
    /// Input rows `oy·stride + ky − pad` of every channel as
    /// `inputs[ic·k + ky]`, `x − x_zp` after `pad` zeros (all zeros for a
    /// row in the padding). The caller checked `in_c · k ≤ ROW_INPUTS`
    /// and `pad + in_w ≤ ROW_INPUT_LEN`.
    #[inline(always)]
    fn widen_rows(&self, oy: usize, inputs: &mut [[i16; ROW_INPUT_LEN]; ROW_INPUTS]) {
        let s = &self.s;
        let (k, plane) = (s.k, s.in_h * s.in_w);
        let (ky0, ky1) = tap_range(oy, s.stride, s.pad, k, s.in_h);
        for (r, buf) in inputs.iter_mut().enumerate().take(s.in_c * k) {
            let (ic, ky) = (r / k, r % k);
            buf.iter_mut().for_each(|v| *v = 0);
            if ky < ky0 || ky >= ky1 {
                continue;
            }
            let at = ic * plane + (oy * s.stride + ky - s.pad) * s.in_w;
            let src = self.x.get(at..at + s.in_w).unwrap_or(&[]);
            let dst = buf.get_mut(s.pad..s.pad + s.in_w).unwrap_or(&mut []);
            for (d, &v) in dst.iter_mut().zip(src) {
                *d = i16::from(v) - self.zp;
            }
        }
    }
}

/// Tap `t`'s row for every one of the 64 output columns from the widened
/// inputs: `row[ox] = inputs[ic·k + ky][stride·ox + kx]` (stride 1 or 2;
/// the padding zeros are in the inputs; columns past `ow` are not used).
///
/// # Safety
/// The CPU has AVX2.
#[inline(always)]
#[allow(unsafe_code)]
unsafe fn gather(
    inputs: &[[i16; ROW_INPUT_LEN]; ROW_INPUTS],
    k: usize,
    stride: usize,
    t: usize,
    row: &mut [i16; ROW_OW_MAX],
) {
    let Some(buf) = inputs.get(t / k / k * k + t / k % k) else {
        return;
    };
    let kx = t % k;
    for (b, out) in row.chunks_exact_mut(16).enumerate() {
        let j = stride * 16 * b + kx;
        let v = if stride == 2 {
            let Some(src) = buf.get(j..j + 32) else {
                out.iter_mut().for_each(|v| *v = 0);
                continue;
            };
            // SAFETY: `src` is 32 i16 (64 readable bytes).
            let (v0, v1) = unsafe {
                (
                    _mm256_loadu_si256(src.as_ptr().cast()),
                    _mm256_loadu_si256(src.as_ptr().add(16).cast()),
                )
            };
            // The even i16 lanes sign-extended to i32, packed (exact:
            // |x − zp| ≤ 255), the in-lane pack's quarters put in order.
            let even = |v| _mm256_srai_epi32(_mm256_slli_epi32(v, 16), 16);
            _mm256_permute4x64_epi64(_mm256_packs_epi32(even(v0), even(v1)), 0b11_01_10_00)
        } else {
            let Some(src) = buf.get(j..j + 16) else {
                out.iter_mut().for_each(|v| *v = 0);
                continue;
            };
            // SAFETY: `src` is 16 i16 (32 readable bytes).
            unsafe { _mm256_loadu_si256(src.as_ptr().cast()) }
        };
        // SAFETY: `out` is 16 i16 (32 writable bytes).
        unsafe { _mm256_storeu_si256(out.as_mut_ptr().cast(), v) };
    }
}

/// 16 sums of a `mult == i32::MIN` channel by the portable stage.
#[inline(never)]
#[target_feature(enable = "avx2")]
fn reference16(c: &ChannelRequant, acc: [__m256i; 2]) -> __m128i {
    let mut a = [0i32; 16];
    // SAFETY: `a` is 64 writable bytes.
    #[allow(unsafe_code)]
    unsafe {
        _mm256_storeu_si256(a.as_mut_ptr().cast(), acc[0]);
        _mm256_storeu_si256(a.as_mut_ptr().add(8).cast(), acc[1]);
    }
    let q = c.apply_n(a);
    // SAFETY: `q` is 16 readable bytes.
    #[allow(unsafe_code)]
    unsafe {
        _mm_loadu_si128(q.as_ptr().cast())
    }
}

/// `dst[j] = src[j · stride] − zp` for every `j` whose source exists;
/// `S` is the stride if not 0.
#[inline(always)]
fn strided<const S: usize>(dst: &mut [i16], src: &[i8], stride: usize, zp: i16) {
    let Some(stride) = NonZeroUsize::new(if S != 0 { S } else { stride }) else {
        return;
    };
    for (v, c) in dst.iter_mut().zip(src.chunks(stride.get())) {
        if let Some(&q) = c.first() {
            *v = i16::from(q) - zp;
        }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::super::conv2d_s8_fast_isa;
    use super::*;
    use crate::kernels::conv2d_s8;
    use crate::kernels::testutil::Rng;

    // Bounds of `row_shape`: in_c ≤ 12, in_h ≤ 7, in_w ≤ 3·63 + 5 + 2,
    // out_c ≤ 20, oh ≤ in_h + k − 1 (pad ≤ k − 1, stride 1).
    const X: usize = 12 * 7 * 196;
    const Y: usize = 20 * 11 * 64;
    const W: usize = 20 * ROW_TAPS_MAX;

    /// A dense shape the row path takes (≤ 27 taps, ≤ 64 output columns):
    /// 1 × 1 to 5 × 5 kernels, strides 1–3, every padding up to `k − 1`,
    /// more input channels than the widened rows hold,
    /// output widths at and around the 16-column blocks, channel counts
    /// either side of `ROW_OC_CHUNK`.
    fn row_shape(rng: &mut Rng, case: usize) -> Conv2dShape {
        let k = rng.range_usize(1, 5);
        // Up to 12 channels of 1 × 1 or 2 × 2: more input rows than the
        // AVX2 path widens (ROW_INPUTS), so also its per-tap fill.
        let in_c = rng.range_usize(1, (ROW_TAPS_MAX / (k * k)).min(12));
        let stride = 1 + case % 3;
        let pad = rng.range_usize(0, k - 1);
        let ow = match case % 4 {
            0 => [1, 15, 16, 17, 31, 33, 48, 63, 64][rng.range_usize(0, 8)],
            _ => rng.range_usize(1, 64),
        };
        // The widest input with that output width: (in_w + 2·pad − k) /
        // stride + 1 = ow, less up to stride − 1 columns.
        let in_w = ((ow - 1) * stride + k + rng.range_usize(0, stride - 1))
            .saturating_sub(2 * pad)
            .max(1);
        let in_h = rng.range_usize(k.saturating_sub(2 * pad).max(1), 7);
        let out_c = [1, 3, 15, 16, 17, 20][rng.range_usize(0, 5)];
        Conv2dShape::dense(in_c, in_h, in_w, out_c, k, stride, pad)
    }

    /// The row path equals the reference `conv2d_s8` (itself checked
    /// against a textbook convolution in conv2d.rs) at every level, on
    /// random row-path shapes, random and extreme inputs and weights, and
    /// output stages with large biases, every shift and both activation
    /// ranges.
    #[test]
    fn row_path_matches_the_reference_at_every_level() {
        let mut rng = Rng::new(0x40c);
        for case in 0..400 {
            let s = row_shape(&mut rng, case);
            let (oh, ow) = s.out_hw().unwrap();
            let len = s.in_c * s.k * s.k;
            assert!(len <= ROW_TAPS_MAX && ow <= ROW_OW_MAX, "{s:?}");
            let (mut x, mut w) = ([0i8; X], [0i8; W]);
            let x = &mut x[..s.in_c * s.in_h * s.in_w];
            let w = &mut w[..s.out_c * len];
            let extreme = case % 7 == 3;
            if extreme {
                x.fill(if case % 2 == 0 { 127 } else { -128 });
                w.fill(-128);
            } else {
                rng.fill_i8(x);
                rng.fill_i8(w);
            }
            let x_zp = match (extreme, case % 2) {
                (true, 0) => -128,
                (true, _) => 127,
                _ => rng.i8(),
            };
            let (mut b, mut mult, mut shift) = ([0i32; 20], [0i32; 20], [0i32; 20]);
            for c in 0..s.out_c {
                b[c] = match rng.next_u32() % 4 {
                    0 => rng.next_u32() as i32,
                    _ => rng.range_i32(-600_000, 600_000),
                };
                mult[c] = match rng.next_u32() % 4 {
                    0 => [0, 1, 1 << 30, i32::MAX][rng.range_usize(0, 3)],
                    _ => rng.range_i32(1 << 30, i32::MAX),
                };
                shift[c] = rng.range_i32(-31, 31);
            }
            let (lo, hi) = if case % 2 == 0 {
                (-128, 127)
            } else {
                (rng.range_i32(-128, 0) as i8, rng.range_i32(0, 127) as i8)
            };
            let rq = Requant {
                mult: &mult[..s.out_c],
                shift: &shift[..s.out_c],
                out_zp: rng.i8(),
                act_min: lo,
                act_max: hi,
            };
            let b = (case % 5 != 0).then_some(&b[..s.out_c]);
            let mut want = [0i8; Y];
            let want = &mut want[..s.out_c * oh * ow];
            conv2d_s8(s, x, x_zp, w, b, &rq, want).unwrap();
            for isa in Isa::available() {
                let (mut y, mut scratch) = ([0i8; Y], [0i16; COLS * ROW_TAPS_MAX]);
                let y = &mut y[..want.len()];
                conv2d_s8_fast_isa(isa, s, x, x_zp, w, b, &rq, &mut scratch, y, None).unwrap();
                assert_eq!(y, &want[..], "case {case} {s:?} {isa:?}");
            }
        }
    }

    /// `mult = i32::MIN` (which `Requant::check` rejects before the row
    /// path) still gives the portable stage's bytes on the AVX2 levels.
    #[test]
    fn avx2_row_path_takes_i32_min_multipliers() {
        let s = Conv2dShape::dense(2, 6, 40, 18, 3, 2, 1);
        let (oh, ow) = s.out_hw().unwrap();
        let mut rng = Rng::new(0x31);
        let (mut x, mut w) = ([0i8; 2 * 6 * 40], [0i8; 18 * 18]);
        rng.fill_i8(&mut x);
        rng.fill_i8(&mut w);
        let mult: [i32; 18] = core::array::from_fn(|c| if c % 3 == 0 { i32::MIN } else { 1 << 30 });
        let shift: [i32; 18] = core::array::from_fn(|c| c as i32 % 5 + 10);
        let bias: [i32; 18] = core::array::from_fn(|c| if c % 2 == 0 { i32::MIN } else { 3 });
        let rq = Requant {
            mult: &mult,
            shift: &shift,
            out_zp: -3,
            act_min: -128,
            act_max: 127,
        };
        let r = RowConv {
            s,
            oh,
            oy0: 0,
            oy1: oh,
            ow,
            len: 18,
            x: &x,
            zp: 5,
            w: &w,
            bias: Some(&bias),
            rq: &rq,
        };
        let mut want = [0i8; 18 * 3 * 20];
        r.run(Isa::Portable, &mut want);
        for isa in Isa::available().filter(|&i| i >= Isa::Avx2) {
            let mut y = [0i8; 18 * 3 * 20];
            // SAFETY: `isa` is available, so the CPU has AVX2.
            #[allow(unsafe_code)]
            unsafe {
                r.run_avx2(isa, &mut y)
            };
            assert_eq!(y, want, "{isa:?}");
        }
        // The channels saturate (an independent check that the case bites).
        assert!(want.contains(&127) && want.contains(&-128));
    }
}
