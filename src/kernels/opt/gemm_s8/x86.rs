//! x86_64 micro-kernels and the per-level entry points of the blocked
//! product ([`super::blocks`] instantiated inside each level's
//! `#[target_feature]` function, so it, the micro-kernel and the callers'
//! closures are all compiled for that level and inline into one loop).
//!
//! A micro-kernel sums whole 16- (8-) lane chunks, then, for a length that
//! is not a multiple of the lanes, the last 16 (8) elements once more with
//! the weight lanes already summed masked to zero (the same set of products,
//! so the same exact sum); lengths below one chunk take the portable loop.
//! The micro-kernels are `#[inline(always)] unsafe fn`s (a
//! `#[target_feature]` function cannot be forced inline, and a call per
//! block costs more than the block's work at these lengths): their callers,
//! the entry points, enable the features they use.

#![allow(unsafe_code)]

use super::{blocks, dot_portable, Fill, Raw, Wide, BCAST_COLS, COLS};
use crate::kernels::KernelError;
use core::arch::x86_64::{
    __m128i, __m256i, _mm256_add_epi32, _mm256_and_si256, _mm256_castsi256_si128,
    _mm256_cvtepi8_epi16, _mm256_dpbusd_avx_epi32, _mm256_dpwssd_avx_epi32,
    _mm256_extracti128_si256, _mm256_hadd_epi32, _mm256_loadu_si256, _mm256_madd_epi16,
    _mm256_set1_epi32, _mm256_set1_epi8, _mm256_setzero_si256, _mm256_storeu_si256,
    _mm256_sub_epi32, _mm256_xor_si256, _mm_add_epi32, _mm_and_si128, _mm_loadl_epi64,
    _mm_loadu_si128, _mm_madd_epi16, _mm_setzero_si128, _mm_srai_epi16, _mm_storeu_si128,
    _mm_unpackhi_epi32, _mm_unpackhi_epi64, _mm_unpacklo_epi32, _mm_unpacklo_epi64,
    _mm_unpacklo_epi8,
};
use core::num::NonZeroUsize;

/// Channels per micro-kernel call (each loaded column serves both). 2 on
/// every level, measured: AVX2 4 × 4 blocks need 16 accumulators + 4
/// weight vectors > 16 ymm registers, and the spills made a 256×64×128
/// product 15–25 % slower.
const R: usize = 2;

/// 32 zero bytes then 32 all-ones bytes: the `V` bytes from `MASK[32 − V
/// + b]` keep the last `b` bytes of a `V`-byte vector.
static MASK: [u8; 64] = {
    let mut m = [0u8; 64];
    let mut i = 32;
    while i < 64 {
        m[i] = 0xff;
        i += 1;
    }
    m
};

/// The slices' common length if they all have it, else `None`.
#[inline(always)]
fn common_len<T>(w: [&[i8]; R], c: [&[T]; COLS]) -> Option<usize> {
    let len = c[0].len();
    let same = w.iter().all(|w| w.len() == len) && c.iter().all(|c| c.len() == len);
    same.then_some(len)
}

/// A micro-kernel's body ([`dot_portable`] over `$lanes` column elements
/// at a time, `$bytes` bytes of them): `$ldw` / `$ldc` load a chunk of
/// weights (as the kernel multiplies them) / columns at a pointer, `$ldm`
/// the [`MASK`] vector at a pointer, `$mac(acc, w, c)` adds the products
/// of `w` and `c` to `acc`, `$and` masks, `$reduce` turns a channel's 4
/// accumulators into its 4 column sums (an `__m128i`). Expanded inside an
/// `unsafe fn` whose contract is the CPU features these use.
macro_rules! simd_dot {
    ($w:expr, $c:expr, $lanes:literal, $bytes:literal, $zero:expr, $ldw:expr, $ldc:expr,
     $ldm:expr, $and:ident, $mac:expr, $reduce:expr) => {{
        let (w, c) = ($w, $c);
        let Some(len) = common_len(w, c).filter(|&l| l >= $lanes) else {
            return dot_portable(w, c);
        };
        // SAFETY: the features by the caller's contract; every load reads
        // `$lanes` elements at `i ≤ len − $lanes` of slices `len` long
        // (checked above), or `$bytes` bytes of `MASK` at `32 − $bytes + b`
        // for `b < $bytes`; the store writes a `[i32; 4]`.
        unsafe {
            let (ldw, ldc, mac, z) = ($ldw, $ldc, $mac, $zero);
            let mut pw = [core::ptr::null::<i8>(); R];
            for (p, w) in pw.iter_mut().zip(w) {
                *p = w.as_ptr();
            }
            let pc = [c[0].as_ptr(), c[1].as_ptr(), c[2].as_ptr(), c[3].as_ptr()];
            let mut acc = [[z; COLS]; R];
            let mut step = |x: [_; R], i: usize| {
                for p in 0..COLS {
                    let v = ldc(pc[p].add(i));
                    for o in 0..R {
                        acc[o][p] = mac(acc[o][p], x[o], v);
                    }
                }
            };
            let mut i = 0;
            while i + $lanes <= len {
                let mut x = [z; R];
                for o in 0..R {
                    x[o] = ldw(pw[o].add(i));
                }
                step(x, i);
                i += $lanes;
            }
            if i < len {
                // The last chunk again, its lanes already summed masked off.
                let b = (len - i) * ($bytes / $lanes);
                let keep = $ldm(MASK.as_ptr().add(32 - $bytes + b));
                let t = len - $lanes;
                let mut x = [z; R];
                for o in 0..R {
                    x[o] = $and(ldw(pw[o].add(t)), keep);
                }
                step(x, t);
            }
            let mut out = [[0i32; COLS]; R];
            for o in 0..R {
                _mm_storeu_si128(out[o].as_mut_ptr().cast(), $reduce(acc[o]));
            }
            out
        }
    }};
}

/// An entry point: the blocked product compiled with `$feat`, `$dot` its
/// micro-kernel.
macro_rules! entry {
    ($(#[$doc:meta])* $name:ident, $feat:literal, $dot:expr) => {
        $(#[$doc])*
        #[target_feature(enable = $feat)]
        pub(super) fn $name(
            w: &[i8],
            n_out: usize,
            len: NonZeroUsize,
            n_cols: usize,
            cols: &mut [i16],
            fill: impl Fill,
            emit: impl FnMut(usize, usize, &[i32]),
        ) -> Result<(), KernelError> {
            let src = Wide { fill, len, cols };
            blocks::<R, _>(w, n_out, len, n_cols, src, emit, $dot);
            Ok(())
        }
    };
}

// ---- SSE2 (the x86_64 baseline): 8 lanes ----

/// [`dot_portable`] with `pmaddwd` over 8 lanes at a time.
///
/// # Safety
/// The CPU has SSE2 (every x86_64 does).
#[inline(always)]
unsafe fn dot_sse2(w: [&[i8]; R], c: [&[i16]; COLS]) -> [[i32; COLS]; R] {
    simd_dot!(
        w,
        c,
        8,
        16,
        _mm_setzero_si128(),
        // 8 weights sign-extended to i16 lanes (byte duplicated, shifted).
        |p: *const i8| {
            let v = _mm_loadl_epi64(p.cast());
            _mm_srai_epi16(_mm_unpacklo_epi8(v, v), 8)
        },
        |p: *const i16| _mm_loadu_si128(p.cast()),
        |p: *const u8| _mm_loadu_si128(p.cast()),
        _mm_and_si128,
        |a, x, v| _mm_add_epi32(a, _mm_madd_epi16(x, v)),
        // A 4 × 4 transpose by unpacks, then adds: the 4 column sums.
        |[a0, a1, a2, a3]: [__m128i; COLS]| {
            let u0 = _mm_add_epi32(_mm_unpacklo_epi32(a0, a1), _mm_unpackhi_epi32(a0, a1));
            let u1 = _mm_add_epi32(_mm_unpacklo_epi32(a2, a3), _mm_unpackhi_epi32(a2, a3));
            _mm_add_epi32(_mm_unpacklo_epi64(u0, u1), _mm_unpackhi_epi64(u0, u1))
        }
    )
}

entry!(
    /// The blocked product with the SSE2 micro-kernel.
    gemm_sse2,
    "sse2",
    // SAFETY: this function is compiled with SSE2 and only runs with it.
    |_, w: [&[i8]; R], c: [&[i16]; COLS]| unsafe { dot_sse2(w, c) }
);

// ---- AVX2 and AVX-VNNI: 16 lanes ----

/// hadd tree: each lane half's 4 column sums, then the halves.
///
/// # Safety
/// The CPU has AVX2.
#[inline(always)]
unsafe fn reduce8([a0, a1, a2, a3]: [__m256i; COLS]) -> __m128i {
    let h = _mm256_hadd_epi32(_mm256_hadd_epi32(a0, a1), _mm256_hadd_epi32(a2, a3));
    _mm_add_epi32(_mm256_castsi256_si128(h), _mm256_extracti128_si256(h, 1))
}

/// [`dot_portable`] over 16 lanes at a time, `mac(acc, w, c)` adding the
/// pair products of `w` and `c` to `acc`.
///
/// # Safety
/// The CPU has AVX2 and whatever `mac` uses.
#[inline(always)]
unsafe fn dot_avx(
    w: [&[i8]; R],
    c: [&[i16]; COLS],
    mac: impl Fn(__m256i, __m256i, __m256i) -> __m256i,
) -> [[i32; COLS]; R] {
    simd_dot!(
        w,
        c,
        16,
        32,
        _mm256_setzero_si256(),
        |p: *const i8| _mm256_cvtepi8_epi16(_mm_loadu_si128(p.cast())),
        |p: *const i16| _mm256_loadu_si256(p.cast()),
        |p: *const u8| _mm256_loadu_si256(p.cast()),
        _mm256_and_si256,
        mac,
        reduce8
    )
}

entry!(
    /// The blocked product with the AVX2 micro-kernel (`vpmaddwd`, `vpaddd`).
    gemm_avx2,
    "avx2",
    // SAFETY: this function is compiled with AVX2 and only runs with it.
    |_, w: [&[i8]; R], c: [&[i16]; COLS]| unsafe {
        dot_avx(w, c, |a, x, v| _mm256_add_epi32(a, _mm256_madd_epi16(x, v)))
    }
);

entry!(
    /// The blocked product with the AVX-VNNI int16 micro-kernel (`vpdpwssd`:
    /// the same pair products and adds, fused; it wraps like `vpaddd`, which
    /// the exact sums never reach), for products the byte engine
    /// ([`gemm_vnni_raw`]) does not take.
    gemm_vnni,
    "avx2,avxvnni",
    // SAFETY: this function is compiled with AVX2 + AVX-VNNI and only runs
    // with them.
    |_, w: [&[i8]; R], c: [&[i16]; COLS]| unsafe {
        dot_avx(w, c, |a, x, v| _mm256_dpwssd_avx_epi32(a, x, v))
    }
);

// ---- AVX-VNNI bytes: 32 lanes ----

/// Shortest dot of the byte engine (one whole 32-byte chunk).
const RAW_MIN_LEN: usize = 32;
/// Most output channels of the byte engine (its per-channel corrections
/// live on the stack: 2 KiB).
const RAW_MAX_OUT: usize = 512;

/// Whether [`gemm_vnni_raw`] takes a product of `n_out` dots of `len` over
/// `n_cols` columns with `bytes` bytes of scratch, `interleave` whether
/// its fill has [`Fill::interleave`]: the 2 × [`COLS`] blocks need one
/// whole 32-byte chunk, the broadcast engine one 4-tap
/// group ([`bcast_vectors`]).
pub(super) fn raw_fits(
    len: usize,
    n_out: usize,
    n_cols: usize,
    bytes: usize,
    interleave: bool,
) -> bool {
    n_out <= RAW_MAX_OUT
        && (len >= RAW_MIN_LEN || interleave && bcast_vectors(len, n_cols, bytes).is_some())
}

/// `Σ_i w[o][i] · (c[p][i] + 128)` ([`dot_portable`] of raw columns) by
/// `vpdpbusd` over 32 bytes at a time: the columns flipped to `u8` `x +
/// 128` (`x ^ 0x80`) as they are loaded, times the raw int8 weights, four
/// products summed per lane (each `|w · u| ≤ 128 · 255`; it wraps like
/// `vpaddd`, which the exact sums never reach).
///
/// # Safety
/// The CPU has AVX2 and AVX-VNNI.
#[inline(always)]
unsafe fn dot_vnni_raw(w: [&[i8]; R], c: [&[i8]; COLS]) -> [[i32; COLS]; R] {
    let flip = _mm256_set1_epi8(i8::MIN);
    simd_dot!(
        w,
        c,
        32,
        32,
        _mm256_setzero_si256(),
        |p: *const i8| _mm256_loadu_si256(p.cast()),
        |p: *const i8| _mm256_xor_si256(_mm256_loadu_si256(p.cast()), flip),
        |p: *const u8| _mm256_loadu_si256(p.cast()),
        _mm256_and_si256,
        |a, x, v| _mm256_dpbusd_avx_epi32(a, v, x),
        reduce8
    )
}

/// Accumulators of the broadcast micro-kernel ([`dot_bcast`]): `8 / V`
/// output channels × `V` column vectors, plus the `V` column vectors and
/// a broadcast weight word: ≤ 11 of the 16 ymm registers.
const BCAST_ACC: usize = 8;
/// Longest dot of the broadcast engine (its one-column room for the fills
/// that need one is on the stack: 512 B). Measured: the 64→64 3×3 conv
/// (576 taps) ran 148 → 200 µs on it (174 µs with 16-column blocks); the
/// convs of 144 and 288 taps and the token linears (64, 128) gain.
const BCAST_MAX_LEN: usize = 512;

/// Bytes of a broadcast engine block of `cols` columns of dots `len` long.
const fn bcast_bytes(len: usize, cols: usize) -> usize {
    4 * cols * len.div_ceil(4)
}

/// Column vectors per block (16-column blocks where there are 16 columns
/// and room for them, else 8) if the broadcast engine takes a product of
/// `n_cols` columns of `len` taps with `bytes` bytes of scratch.
fn bcast_vectors(len: usize, n_cols: usize, bytes: usize) -> Option<usize> {
    if !(4..=BCAST_MAX_LEN).contains(&len) {
        return None;
    }
    [2, 1]
        .into_iter()
        .find(|&v| n_cols >= 8 * v && bcast_bytes(len, 8 * v) <= bytes)
}

/// `Σ_i w[c][i] · u[p][i]` for `8 / V` weight rows `c` (the first of
/// `rows`) and the `8 · V` columns `p` of an interleaved block `blk`
/// ([`Fill::interleave`]): per group of 4 taps, `V` loads of the columns'
/// bytes (`u8`), one `vpbroadcastd` of each row's 4 weights, one
/// `vpdpbusd` per (row, vector); lane `p % 8` of result `c · V + p / 8` is
/// its sum (no horizontal reduction). A row's last partial group is built
/// from its valid bytes (the rows end where the weights do); the columns'
/// bytes past `len` are 0. Rows not `len` long or a short block: all sums
/// 0 (never: the caller sizes them).
///
/// # Safety
/// The CPU has AVX2 and AVX-VNNI.
#[inline(always)]
unsafe fn dot_bcast<const V: usize>(
    rows: [&[i8]; BCAST_ACC],
    blk: &[u8],
    len: usize,
) -> [__m256i; BCAST_ACC] {
    let mut acc = [_mm256_setzero_si256(); BCAST_ACC];
    let ch = BCAST_ACC / V;
    if !rows.iter().all(|r| r.len() == len) || blk.len() < bcast_bytes(len, 8 * V) {
        return acc;
    }
    let groups = len / 4;
    let pw = rows.map(<[i8]>::as_ptr);
    let pb = blk.as_ptr();
    // SAFETY: the features by the caller's contract; group `g < len / 4`
    // reads bytes `4g .. 4g + 4` of each row (`len` long, checked) and
    // bytes `32Vg .. 32V(g + 1)` of `blk` (≥ `32V · ⌈len / 4⌉`, checked).
    unsafe {
        for g in 0..groups {
            let mut x = [_mm256_setzero_si256(); BCAST_ACC];
            for c in 0..ch {
                x[c] = _mm256_set1_epi32(pw[c].add(4 * g).cast::<i32>().read_unaligned());
            }
            mac_bcast::<V>(&mut acc, pb.add(32 * V * g), x);
        }
        if !len.is_multiple_of(4) {
            let mut x = [_mm256_setzero_si256(); BCAST_ACC];
            for c in 0..ch {
                let mut b = [0u8; 4];
                let tail = rows[c].get(4 * groups..).unwrap_or(&[]);
                for (d, &s) in b.iter_mut().zip(tail) {
                    *d = s as u8;
                }
                x[c] = _mm256_set1_epi32(i32::from_le_bytes(b));
            }
            mac_bcast::<V>(&mut acc, pb.add(32 * V * groups), x);
        }
    }
    acc
}

/// One 4-tap group of [`dot_bcast`]: the `V` column vectors at `at` times
/// the broadcast weight words `x` (one per channel).
///
/// # Safety
/// The CPU has AVX2 and AVX-VNNI; `at` has `32 · V` readable bytes.
#[inline(always)]
unsafe fn mac_bcast<const V: usize>(
    acc: &mut [__m256i; BCAST_ACC],
    at: *const u8,
    x: [__m256i; BCAST_ACC],
) {
    // SAFETY: by the contract.
    unsafe {
        let mut v = [_mm256_setzero_si256(); V];
        for (k, v) in v.iter_mut().enumerate() {
            *v = _mm256_loadu_si256(at.add(32 * k).cast());
        }
        for c in 0..BCAST_ACC / V {
            for k in 0..V {
                acc[c * V + k] = _mm256_dpbusd_avx_epi32(acc[c * V + k], v[k], x[c]);
            }
        }
    }
}

/// The broadcast engine's state for one product.
struct Bcast<'s, const WIDE: bool, F, E> {
    w: &'s [i8],
    n_out: usize,
    len: NonZeroUsize,
    /// Per channel `(128 + zp) · Σ w`.
    corr: &'s [i32],
    /// The block's scratch and the fill's column room.
    blk: &'s mut [u8],
    tmp: &'s mut [i8],
    fill: F,
    emit: E,
}

impl<const WIDE: bool, F: Fill, E: FnMut(usize, usize, &[i32])> Bcast<'_, WIDE, F, E> {
    /// Every block of `8 · V` columns, the full ones with a constant count
    /// (so the callers' closures see constant lengths there).
    #[inline(always)]
    fn run<const V: usize>(&mut self, n_cols: usize) {
        let p = 8 * V;
        let full = n_cols - n_cols % p;
        for j0 in (0..full).step_by(p) {
            self.block::<V>(j0, p);
        }
        if full < n_cols {
            self.block::<V>(full, n_cols - full);
        }
    }

    /// Columns `j0 ..`, `valid ≤ 8 · V` of them real: corrected sums
    /// emitted per channel, whole (`WIDE`) or in [`COLS`]-long pieces
    /// (for output stages that take at most [`COLS`]).
    #[inline(always)]
    fn block<const V: usize>(&mut self, j0: usize, valid: usize) {
        let (len, p, ch) = (self.len.get(), 8 * V, BCAST_ACC / V);
        let blk = self.blk.get_mut(..bcast_bytes(len, p)).unwrap_or(&mut []);
        self.fill.interleave(j0, valid, len, p, blk, self.tmp);
        let mut wr = self.w.chunks_exact(len);
        let mut last: &[i8] = &[];
        for o in (0..self.n_out).step_by(ch) {
            // A short last group repeats its last row; the twins are dropped.
            let mut rows: [&[i8]; BCAST_ACC] = [&[]; BCAST_ACC];
            for r in rows.iter_mut().take(ch) {
                if let Some(row) = wr.next() {
                    last = row;
                }
                *r = last;
            }
            for r in rows.iter_mut().skip(ch) {
                *r = last;
            }
            // SAFETY: only reached from `gemm_vnni_raw`, compiled with AVX2
            // + AVX-VNNI and only run with them.
            let acc = unsafe { dot_bcast::<V>(rows, blk, len) };
            for c in 0..(self.n_out - o).min(ch) {
                let k = self.corr.get(o + c).copied().unwrap_or(0);
                let mut s = [0i32; BCAST_COLS];
                for (v, s) in s.chunks_exact_mut(8).take(V).enumerate() {
                    if let Some(&a) = acc.get(c * V + v) {
                        // SAFETY: AVX2 as above; `s` is 8 writable i32s.
                        unsafe {
                            let a = _mm256_sub_epi32(a, _mm256_set1_epi32(k));
                            _mm256_storeu_si256(s.as_mut_ptr().cast(), a);
                        }
                    }
                }
                if WIDE {
                    (self.emit)(o + c, j0, s.get(..valid).unwrap_or(&[]));
                    continue;
                }
                for q in (0..valid).step_by(COLS) {
                    let piece = s.get(q..valid.min(q + COLS)).unwrap_or(&[]);
                    (self.emit)(o + c, j0 + q, piece);
                }
            }
        }
    }
}

/// The blocked product with the byte micro-kernels on `fill`'s raw columns
/// (zero point `zp`), each channel's sums corrected by `(128 + zp) · Σ_i
/// w_i` (computed once per product): the exact `Σ w · (x − zp)` of the
/// other levels. Products with many columns whose fill interleaves them
/// take the broadcast engine ([`dot_bcast`]), the rest the 2 × [`COLS`]
/// blocks ([`dot_vnni_raw`]). The caller checks [`raw_fits`].
#[target_feature(enable = "avx2,avxvnni")]
#[allow(clippy::too_many_arguments)] // the int16 entry points' arguments + the zero point
pub(super) fn gemm_vnni_raw<const WIDE: bool, F: Fill>(
    w: &[i8],
    n_out: usize,
    len: NonZeroUsize,
    n_cols: usize,
    zp: i8,
    cols: &mut [i16],
    fill: F,
    emit: impl FnMut(usize, usize, &[i32]),
) -> Result<(), KernelError> {
    let k = 128 + i32::from(zp);
    let mut corr = [0i32; RAW_MAX_OUT];
    for (c, row) in corr.iter_mut().zip(w.chunks_exact(len.get())) {
        *c = k.wrapping_mul(row.iter().map(|&v| i32::from(v)).sum::<i32>());
    }
    let bytes = 2 * cols.len();
    match bcast_vectors(len.get(), n_cols, bytes).filter(|_| F::INTERLEAVE) {
        Some(v) => bcast_engine::<WIDE, F>(w, n_out, len, n_cols, &corr, v, cols, fill, emit),
        None => pair_engine(w, n_out, len, n_cols, &corr, cols, fill, emit),
    }
    Ok(())
}

/// [`gemm_vnni_raw`]'s broadcast engine, `v` column vectors per block.
/// Not inlined: each engine is compiled on its own, so neither's inlining
/// and register use depend on the other's.
#[target_feature(enable = "avx2,avxvnni")]
#[inline(never)]
#[allow(clippy::too_many_arguments)] // gemm_vnni_raw's arguments + the corrections and block width
fn bcast_engine<const WIDE: bool, F: Fill>(
    w: &[i8],
    n_out: usize,
    len: NonZeroUsize,
    n_cols: usize,
    corr: &[i32],
    v: usize,
    cols: &mut [i16],
    fill: F,
    emit: impl FnMut(usize, usize, &[i32]),
) {
    let (ptr, bytes) = (cols.as_mut_ptr(), 2 * cols.len());
    // SAFETY: a byte view of the int16 scratch: the same memory (`2 ·
    // len` bytes), exclusively borrowed for the view's whole life, and
    // every bit pattern is valid for both types (alignment 1 ≤ 2).
    let buf = unsafe { core::slice::from_raw_parts_mut(ptr.cast::<u8>(), bytes) };
    let mut tmp = [0i8; BCAST_MAX_LEN];
    let mut e = Bcast::<WIDE, _, _> {
        w,
        n_out,
        len,
        corr,
        blk: buf,
        tmp: &mut tmp,
        fill,
        emit,
    };
    if v == 2 {
        e.run::<2>(n_cols);
    } else {
        e.run::<1>(n_cols);
    }
}

/// [`gemm_vnni_raw`]'s 2 × [`COLS`] blocks ([`dot_vnni_raw`]).
#[target_feature(enable = "avx2,avxvnni")]
#[inline(never)]
#[allow(clippy::too_many_arguments)] // gemm_vnni_raw's arguments + the corrections
fn pair_engine(
    w: &[i8],
    n_out: usize,
    len: NonZeroUsize,
    n_cols: usize,
    corr: &[i32],
    cols: &mut [i16],
    fill: impl Fill,
    emit: impl FnMut(usize, usize, &[i32]),
) {
    let (ptr, bytes) = (cols.as_mut_ptr(), 2 * cols.len());
    // SAFETY: as in `bcast_engine`, as `i8`.
    let buf = unsafe { core::slice::from_raw_parts_mut(ptr.cast::<i8>(), bytes) };
    let src = Raw { fill, len, buf };
    let dot = |o: usize, w: [&[i8]; R], c: [&[i8]; COLS]| {
        // SAFETY: this function is compiled with AVX2 + AVX-VNNI and only
        // runs with them.
        let mut a = unsafe { dot_vnni_raw(w, c) };
        for (r, a) in a.iter_mut().enumerate() {
            let k = corr.get(o + r).copied().unwrap_or(0);
            a.iter_mut().for_each(|v| *v = v.wrapping_sub(k));
        }
        a
    };
    blocks::<R, _>(w, n_out, len, n_cols, src, emit, dot);
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::super::put_column;
    use super::*;
    use crate::kernels::opt::isa::{self, Isa};
    use crate::kernels::testutil::Rng;

    /// The broadcast micro-kernel (8 and 16 columns) equals
    /// [`dot_portable`] on raw columns for every lane and row: every len
    /// 1..=40 (whole and partial 4-tap groups), the longest dot the engine
    /// takes, the rows the tail of one weight slice (the last row's partial
    /// group at its very end), random and extreme bytes (−128 / 127
    /// weights and inputs), stale bytes in the block past the columns.
    #[test]
    fn the_broadcast_kernel_equals_the_portable_dot() {
        const L: usize = BCAST_MAX_LEN;
        if isa::machine() < Isa::AvxVnni {
            return;
        }
        let mut rng = Rng::new(0xbca5);
        let mut w = [0i8; BCAST_ACC * L];
        let mut x = [0i8; BCAST_COLS * L];
        let mut blk = [0u8; 4 * BCAST_COLS * (L / 4)];
        let lens = (1..=40).chain([L - 1, L]);
        for (case, len) in lens.enumerate() {
            let pick = |rng: &mut Rng, i: usize| match case % 3 {
                0 => rng.i8(),
                1 => [-128, 127][i % 2],
                _ => [-128, 127][(i / len) % 2],
            };
            for (i, v) in w[..BCAST_ACC * len].iter_mut().enumerate() {
                *v = pick(&mut rng, i);
            }
            for (i, v) in x[..BCAST_COLS * len].iter_mut().enumerate() {
                *v = pick(&mut rng, i + 1);
            }
            for vectors in [1, 2] {
                let (p_cols, ch) = (8 * vectors, BCAST_ACC / vectors);
                blk.iter_mut().for_each(|b| *b = 0x5a);
                let bytes = bcast_bytes(len, p_cols);
                let cols: [&[i8]; BCAST_COLS] =
                    core::array::from_fn(|p| &x[p * len..(p + 1) * len]);
                for (p, c) in cols.iter().take(p_cols).enumerate() {
                    put_column(&mut blk[..bytes], p_cols, p, c);
                }
                // The group's rows end the weight slice.
                let ws = &w[..ch * len];
                let rows: [&[i8]; BCAST_ACC] =
                    core::array::from_fn(|c| &ws[(c % ch) * len..(c % ch + 1) * len]);
                // SAFETY: the CPU has AVX2 and AVX-VNNI (checked above).
                let acc = unsafe {
                    if vectors == 2 {
                        dot_bcast::<2>(rows, &blk[..bytes], len)
                    } else {
                        dot_bcast::<1>(rows, &blk[..bytes], len)
                    }
                };
                for c in 0..ch {
                    let mut got = [0i32; BCAST_COLS];
                    for v in 0..vectors {
                        // SAFETY: `got` has 8 writable i32s at `8v`.
                        unsafe {
                            _mm256_storeu_si256(
                                got[8 * v..].as_mut_ptr().cast(),
                                acc[c * vectors + v],
                            )
                        };
                    }
                    for p in (0..p_cols).step_by(COLS) {
                        let c4: [&[i8]; COLS] = core::array::from_fn(|q| cols[p + q]);
                        let want = dot_portable([rows[c], rows[c]], c4)[0];
                        assert_eq!(
                            got[p..p + COLS],
                            want,
                            "len {len} V {vectors} row {c} cols {p}.."
                        );
                    }
                }
            }
        }
    }
}
