//! Building blocks shared by every stage, mirroring the trainer's
//! `model/layers.rs`: multi-head attention, post-norm attention and FFN
//! blocks, 2-layer MLPs, the sinusoidal encodings and the trajectory
//! normalisation. Parameter structs hold backend handles resolved at load;
//! the forward functions run through a [`Cx`] (backend + resolved points +
//! scratch) over buffers carved from the workspace.

use crate::arena::carve;
use crate::backend::points::{AttnPoints, FfnPoints};
use crate::backend::{Activation, Backend, Point};
use crate::config::{
    D_MODEL, FFN_DIM, NORM_X_OFFSET, NORM_X_RANGE, NORM_Y_OFFSET, NORM_Y_RANGE, NUM_HEADS,
    POSENC_FREQS, POSE_POSENC_DIM, TRAJ_POSES,
};
use crate::error::Error;
use crate::format::{join, Blob, FormatError};
use crate::kernels::opt::Sincos;
use crate::kernels::{AttnShape, KernelError};

/// Everything an op call needs besides its buffers.
pub(crate) struct Cx<'a, 'w, B: Backend<'w>> {
    /// The backend (observer state for the float path).
    pub b: &'a mut B,
    /// Resolved activation points, by [`Point::index`].
    pub points: &'a [B::Point; Point::COUNT],
    /// Scratch floats of every op ([`crate::backend::SCRATCH_LEN`]).
    pub scratch: &'a mut [f32],
}

impl<'w, B: Backend<'w>> Cx<'_, 'w, B> {
    /// The resolved handle of point `p`.
    #[inline]
    pub fn p(&self, p: Point) -> B::Point {
        self.points.get(p.index()).copied().unwrap_or_default()
    }

    /// `y = act(x Wᵀ + b)` between activation points.
    pub fn linear(
        &mut self,
        l: &B::Linear,
        x: &[B::Act],
        xp: Point,
        y: &mut [B::Act],
        yp: Point,
        act: Activation,
    ) -> Result<(), Error> {
        let (xp, yp) = (self.p(xp), self.p(yp));
        self.b.linear(l, x, xp, y, yp, act, self.scratch)
    }

    /// Linear map of float inputs.
    pub fn linear_from_f32(
        &mut self,
        l: &B::Linear,
        x: &[f32],
        xp: Point,
        y: &mut [B::Act],
        yp: Point,
        act: Activation,
    ) -> Result<(), Error> {
        let (xp, yp) = (self.p(xp), self.p(yp));
        self.b.linear_from_f32(l, x, xp, y, yp, act, self.scratch)
    }

    /// Linear map with float outputs.
    pub fn linear_to_f32(
        &mut self,
        l: &B::Linear,
        x: &[B::Act],
        xp: Point,
        y: &mut [f32],
        yp: Point,
    ) -> Result<(), Error> {
        let (xp, yp) = (self.p(xp), self.p(yp));
        self.b.linear_to_f32(l, x, xp, y, yp, self.scratch)
    }

    /// `x ← LayerNorm(x + r)`.
    pub fn add_norm(
        &mut self,
        n: &B::Norm,
        x: &mut [B::Act],
        xp: Point,
        r: &[B::Act],
        rp: Point,
        yp: Point,
    ) -> Result<(), Error> {
        let (xp, rp, yp) = (self.p(xp), self.p(rp), self.p(yp));
        self.b.add_norm(n, x, xp, r, rp, yp, self.scratch)
    }

    /// `x ← LayerNorm(x + l(h))`, the branch output `op` kept at full
    /// precision ([`Backend::linear_add_norm`]).
    #[allow(clippy::too_many_arguments)]
    pub fn linear_add_norm(
        &mut self,
        l: &B::Linear,
        h: &[B::Act],
        hp: Point,
        n: &B::Norm,
        x: &mut [B::Act],
        xp: Point,
        op: Point,
        yp: Point,
    ) -> Result<(), Error> {
        let (hp, xp, op, yp) = (self.p(hp), self.p(xp), self.p(op), self.p(yp));
        self.b
            .linear_add_norm(l, h, hp, n, x, xp, op, yp, self.scratch)
    }

    /// `x[i] += r[i mod r.len()]`.
    pub fn add(
        &mut self,
        x: &mut [B::Act],
        xp: Point,
        r: &[B::Act],
        rp: Point,
        yp: Point,
    ) -> Result<(), Error> {
        let (xp, rp, yp) = (self.p(xp), self.p(rp), self.p(yp));
        self.b.add(x, xp, r, rp, yp)
    }

    /// `y = x` at another point.
    pub fn copy(
        &mut self,
        x: &[B::Act],
        xp: Point,
        y: &mut [B::Act],
        yp: Point,
    ) -> Result<(), Error> {
        let (xp, yp) = (self.p(xp), self.p(yp));
        self.b.copy(x, xp, y, yp)
    }

    /// Float values of `x`.
    pub fn read_f32(&mut self, x: &[B::Act], xp: Point, y: &mut [f32]) -> Result<(), Error> {
        let xp = self.p(xp);
        self.b.read_f32(x, xp, y)
    }

    /// Reports network-computed float values.
    pub fn observe(&mut self, p: Point, v: &[f32]) {
        let p = self.p(p);
        self.b.observe_f32(p, v);
    }
}

/// Loads `prefix + suffix` as a `[out, in]` linear layer.
pub(crate) fn load_linear<'w, B: Backend<'w>>(
    blob: &Blob<'w>,
    prefix: &str,
    suffix: &str,
    in_dim: usize,
    out_dim: usize,
) -> Result<B::Linear, FormatError> {
    B::load_linear(blob, join(&[prefix, suffix]).as_str(), &[out_dim, in_dim])
}

/// Loads `prefix + suffix` as a LayerNorm of width `D_MODEL`.
pub(crate) fn load_norm<'w, B: Backend<'w>>(
    blob: &Blob<'w>,
    prefix: &str,
    suffix: &str,
) -> Result<B::Norm, FormatError> {
    B::load_norm(blob, join(&[prefix, suffix]).as_str(), D_MODEL)
}

/// Multi-head attention projections (`q`, `k`, `v`, `out`), trainer `Mha`.
pub(crate) struct Mha<'w, B: Backend<'w>> {
    pub q: B::Linear,
    pub k: B::Linear,
    pub v: B::Linear,
    pub out: B::Linear,
}

impl<'w, B: Backend<'w>> Mha<'w, B> {
    /// `prefix.{q,k,v,out}`, each `[D, D]`.
    pub fn load(blob: &Blob<'w>, prefix: &str) -> Result<Self, FormatError> {
        let l = |s| load_linear::<B>(blob, prefix, s, D_MODEL, D_MODEL);
        Ok(Self {
            q: l(".q")?,
            k: l(".k")?,
            v: l(".v")?,
            out: l(".out")?,
        })
    }

    /// Key and value projections of `keys` / `values` (`[nk][D]`) into `k`, `v`.
    #[allow(clippy::too_many_arguments)]
    pub fn project_kv(
        &self,
        cx: &mut Cx<'_, 'w, B>,
        pts: &AttnPoints,
        keys: &[B::Act],
        kp: Point,
        values: &[B::Act],
        vp: Point,
        k: &mut [B::Act],
        v: &mut [B::Act],
    ) -> Result<(), Error> {
        cx.linear(&self.k, keys, kp, k, pts.k, Activation::None)?;
        cx.linear(&self.v, values, vp, v, pts.v, Activation::None)
    }

    /// `out = W_o · attention(W_q x, k, v)` for projected `k`, `v` `[nk][D]`;
    /// `tmp` holds ≥ 2·len(x) elements.
    #[allow(clippy::too_many_arguments)]
    pub fn attend(
        &self,
        cx: &mut Cx<'_, 'w, B>,
        pts: &AttnPoints,
        x: &[B::Act],
        xp: Point,
        k: &[B::Act],
        v: &[B::Act],
        out: &mut [B::Act],
        tmp: &mut [B::Act],
    ) -> Result<(), Error> {
        let (a, rest) = carve(tmp, x.len())?;
        self.heads(cx, pts, x, xp, k, v, a, rest)?;
        cx.linear(&self.out, a, pts.attn, out, pts.out, Activation::None)
    }

    /// The attention heads before the output projection: `a ← softmax(q kᵀ
    /// / √dh) v` with `q` projected from `x`; `tmp` ≥ len(x).
    #[allow(clippy::too_many_arguments)]
    pub fn heads(
        &self,
        cx: &mut Cx<'_, 'w, B>,
        pts: &AttnPoints,
        x: &[B::Act],
        xp: Point,
        k: &[B::Act],
        v: &[B::Act],
        a: &mut [B::Act],
        tmp: &mut [B::Act],
    ) -> Result<(), Error> {
        let rows = [0, x.len() / D_MODEL];
        self.heads_band(cx, pts, x, xp, k, v, a, tmp, rows)
    }

    /// [`Self::heads`] for the query rows `rows[0] .. rows[1]` of `x` only
    /// (into the same rows of `a`; their projected queries at the same rows
    /// of `tmp`): each query's attention is its own, so bands give the
    /// whole call's values (the time-sliced plan runs the decoder's
    /// cross-attention by query bands).
    #[allow(clippy::too_many_arguments)]
    pub fn heads_band(
        &self,
        cx: &mut Cx<'_, 'w, B>,
        pts: &AttnPoints,
        x: &[B::Act],
        xp: Point,
        k: &[B::Act],
        v: &[B::Act],
        a: &mut [B::Act],
        tmp: &mut [B::Act],
        rows: [usize; 2],
    ) -> Result<(), Error> {
        let n = x.len();
        let (q, _) = carve(tmp, n)?;
        let band = rows[0] * D_MODEL..rows[1] * D_MODEL;
        let (Some(x), Some(q), Some(a)) = (
            x.get(band.clone()),
            q.get_mut(band.clone()),
            a.get_mut(band.clone()),
        ) else {
            return Err(KernelError::InputLen.into());
        };
        cx.linear(&self.q, x, xp, q, pts.q, Activation::None)?;
        let s = AttnShape {
            nq: rows[1] - rows[0],
            nk: k.len() / D_MODEL,
            d: D_MODEL,
            heads: NUM_HEADS,
        };
        let (qp, kp, vp, ap) = (cx.p(pts.q), cx.p(pts.k), cx.p(pts.v), cx.p(pts.attn));
        cx.b.attention(s, q, qp, k, kp, v, vp, a, ap, cx.scratch)
    }
}

/// Post-norm attention block `x ← LN(x + MHA(x, k, v))`, trainer `AttnBlock`.
pub(crate) struct AttnBlock<'w, B: Backend<'w>> {
    pub attn: Mha<'w, B>,
    pub norm: B::Norm,
}

impl<'w, B: Backend<'w>> AttnBlock<'w, B> {
    /// `prefix.attn.*` and `prefix.norm`.
    pub fn load(blob: &Blob<'w>, prefix: &str) -> Result<Self, FormatError> {
        Ok(Self {
            attn: Mha::load(blob, join(&[prefix, ".attn"]).as_str())?,
            norm: load_norm::<B>(blob, prefix, ".norm")?,
        })
    }

    /// `x ← LN(x + MHA(x; k, v))` with `k`, `v` already projected
    /// ([`Mha::project_kv`]); `tmp` ≥ 2·len(x).
    #[allow(clippy::too_many_arguments)]
    pub fn forward_kv(
        &self,
        cx: &mut Cx<'_, 'w, B>,
        pts: &AttnPoints,
        x: &mut [B::Act],
        xp: Point,
        k: &[B::Act],
        v: &[B::Act],
        tmp: &mut [B::Act],
    ) -> Result<(), Error> {
        let (a, rest) = carve(tmp, x.len())?;
        self.attn.heads(cx, pts, x, xp, k, v, a, rest)?;
        self.out(cx, pts, x, xp, a)
    }

    /// `x ← LN(x + W_o a)` for the heads' output `a` ([`Mha::heads`]).
    pub fn out(
        &self,
        cx: &mut Cx<'_, 'w, B>,
        pts: &AttnPoints,
        x: &mut [B::Act],
        xp: Point,
        a: &[B::Act],
    ) -> Result<(), Error> {
        let out = &self.attn.out;
        cx.linear_add_norm(out, a, pts.attn, &self.norm, x, xp, pts.out, pts.norm)
    }

    /// `x ← LN(x + MHA(x, keys, values))`; `tmp` ≥ 2·len(x) + 2·len(keys).
    #[allow(clippy::too_many_arguments)]
    pub fn forward(
        &self,
        cx: &mut Cx<'_, 'w, B>,
        pts: &AttnPoints,
        x: &mut [B::Act],
        xp: Point,
        keys: &[B::Act],
        kp: Point,
        values: &[B::Act],
        vp: Point,
        tmp: &mut [B::Act],
    ) -> Result<(), Error> {
        let (k, rest) = carve(tmp, keys.len())?;
        let (v, rest) = carve(rest, values.len())?;
        self.attn.project_kv(cx, pts, keys, kp, values, vp, k, v)?;
        self.forward_kv(cx, pts, x, xp, k, v, rest)
    }

    /// Self-attention `x ← LN(x + MHA(x, x, x))`; `tmp` ≥ 5·len(x).
    pub fn forward_self(
        &self,
        cx: &mut Cx<'_, 'w, B>,
        pts: &AttnPoints,
        x: &mut [B::Act],
        xp: Point,
        tmp: &mut [B::Act],
    ) -> Result<(), Error> {
        let (k, rest) = carve(tmp, x.len())?;
        let (v, rest) = carve(rest, x.len())?;
        self.attn.project_kv(cx, pts, x, xp, x, xp, k, v)?;
        self.forward_kv(cx, pts, x, xp, k, v, rest)
    }
}

/// 2-layer MLP `fc2(act(fc1 x))`, trainer `Mlp`.
pub(crate) struct Mlp<'w, B: Backend<'w>> {
    pub fc1: B::Linear,
    pub fc2: B::Linear,
}

impl<'w, B: Backend<'w>> Mlp<'w, B> {
    /// `prefix.fc1` `[hidden, in]`, `prefix.fc2` `[out, hidden]`.
    pub fn load(
        blob: &Blob<'w>,
        prefix: &str,
        d_in: usize,
        hidden: usize,
        d_out: usize,
    ) -> Result<Self, FormatError> {
        Ok(Self {
            fc1: load_linear::<B>(blob, prefix, ".fc1", d_in, hidden)?,
            fc2: load_linear::<B>(blob, prefix, ".fc2", hidden, d_out)?,
        })
    }
}

/// Post-norm FFN block `x ← LN(x + fc2(ReLU(fc1 x)))`, trainer `FfnBlock`.
pub(crate) struct Ffn<'w, B: Backend<'w>> {
    pub mlp: Mlp<'w, B>,
    pub norm: B::Norm,
}

impl<'w, B: Backend<'w>> Ffn<'w, B> {
    /// `prefix.mlp.fc{1,2}` (D → FFN_DIM → D) and `prefix.norm`.
    pub fn load(blob: &Blob<'w>, prefix: &str) -> Result<Self, FormatError> {
        Ok(Self {
            mlp: Mlp::load(
                blob,
                join(&[prefix, ".mlp"]).as_str(),
                D_MODEL,
                FFN_DIM,
                D_MODEL,
            )?,
            norm: load_norm::<B>(blob, prefix, ".norm")?,
        })
    }

    /// The block on `x` (`[n][D]`); `tmp` ≥ len(x)·FFN_DIM/D.
    pub fn forward(
        &self,
        cx: &mut Cx<'_, 'w, B>,
        pts: &FfnPoints,
        x: &mut [B::Act],
        xp: Point,
        tmp: &mut [B::Act],
    ) -> Result<(), Error> {
        let rows = x.len() / D_MODEL;
        let (h, _) = carve(tmp, rows * FFN_DIM)?;
        cx.linear(&self.mlp.fc1, x, xp, h, pts.hidden, Activation::Relu)?;
        let fc2 = &self.mlp.fc2;
        cx.linear_add_norm(fc2, h, pts.hidden, &self.norm, x, xp, pts.out, pts.norm)
    }
}

/// Elements of `tmp` [`AttnBlock::forward`] needs for `nq` queries and `nk` keys.
pub(crate) const fn attn_tmp(nq: usize, nk: usize) -> usize {
    (2 * nq + 2 * nk) * D_MODEL
}

/// Elements of `tmp` [`Ffn::forward`] needs for `n` rows.
pub(crate) const fn ffn_tmp(n: usize) -> usize {
    n * FFN_DIM
}

// ---------------------------------------------------------------- encodings

/// The encoding's frequencies ω_i = (π/2)·2^i in f32, a constant array so
/// that the angles `v·ω` are vector multiplies (whole stores, which
/// [`Sincos::apply`]'s loads forward from).
const OMEGA: [f32; POSENC_FREQS] = {
    let mut w = [0.0; POSENC_FREQS];
    let mut i = 0;
    while i < POSENC_FREQS {
        w[i] = core::f32::consts::FRAC_PI_2 * (1u32 << i) as f32;
        i += 1;
    }
    w
};

/// Sinusoidal encoding of normalised trajectories `xy` (`[n][TRAJ_POSES]`
/// points) into `out` (`[n][TRAJ_POSES·4·F]`): per pose sin(ω x) (F values),
/// cos(ω x), sin(ω y), cos(ω y), ω_i = (π/2)·2^i (trainer `traj_posenc`).
pub(crate) fn traj_posenc(xy: &[[f32; 2]], out: &mut [f32]) -> Result<(), Error> {
    if out.len() != xy.len() * POSE_POSENC_DIM || !xy.len().is_multiple_of(TRAJ_POSES) {
        return Err(KernelError::OutputLen.into());
    }
    let sincos = Sincos::new();
    for (p, enc) in xy.iter().zip(out.chunks_exact_mut(POSE_POSENC_DIM)) {
        let (ex, ey) = enc.split_at_mut(2 * POSENC_FREQS);
        for (&v, e) in p.iter().zip([ex, ey]) {
            // The angles go in the sine slots, which the sines then replace.
            let (s, c) = e.split_at_mut(POSENC_FREQS);
            s.iter_mut().zip(OMEGA).for_each(|(a, w)| *a = v * w);
            sincos.apply(s, c);
        }
    }
    Ok(())
}

/// Sinusoidal timestep embedding (trainer `timestep_embedding`, diffusers'
/// `get_timestep_embedding`): `[sin(t·f_i), cos(t·f_i)]`, `f_i =
/// 10000^(−i/half)`, computed in f64 with `libm` exactly as the trainer does.
pub(crate) fn timestep_embedding(t: usize, out: &mut [f32]) {
    let half = out.len() / 2;
    let (s, c) = out.split_at_mut(half);
    for (i, (sv, cv)) in s.iter_mut().zip(c.iter_mut()).enumerate() {
        let f = libm::exp(-libm::log(10000.0) * i as f64 / half as f64) * t as f64;
        *sv = libm::sin(f) as f32;
        *cv = libm::cos(f) as f32;
    }
}

/// The trainer's `affine(mul, add)` on f32 data: constants rounded from
/// f64, then `v·mul + add` (candle's CPU affine).
#[inline]
fn affine(v: f32, mul: f64, add: f64) -> f32 {
    v * mul as f32 + add as f32
}

/// Ego-frame metres → DiffusionDrive's normalised [−1, 1] coordinates
/// (trainer `normalise_xy`).
pub(crate) fn normalise(p: [f32; 2]) -> [f32; 2] {
    let (xr, yr) = (f64::from(NORM_X_RANGE), f64::from(NORM_Y_RANGE));
    [
        affine(p[0], 2.0 / xr, 2.0 * f64::from(NORM_X_OFFSET) / xr - 1.0),
        affine(p[1], 2.0 / yr, 2.0 * f64::from(NORM_Y_OFFSET) / yr - 1.0),
    ]
}

/// Inverse of [`normalise`] (trainer `denormalise_xy`).
pub(crate) fn denormalise(p: [f32; 2]) -> [f32; 2] {
    let (xr, yr) = (f64::from(NORM_X_RANGE), f64::from(NORM_Y_RANGE));
    [
        affine(p[0], xr / 2.0, xr / 2.0 - f64::from(NORM_X_OFFSET)),
        affine(p[1], yr / 2.0, yr / 2.0 - f64::from(NORM_Y_OFFSET)),
    ]
}

/// `v · π` as the trainer's `tensor * PI` (affine with f64 π).
#[inline]
pub(crate) fn times_pi(v: f32) -> f32 {
    affine(v, core::f64::consts::PI, 0.0)
}

/// `v · k` as the trainer's `tensor * k` for an f64 constant.
#[inline]
pub(crate) fn times(v: f32, k: f64) -> f32 {
    affine(v, k, 0.0)
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn normalisation_maps_the_documented_box_and_round_trips() {
        // x' = 2 (x + 1.2) / 56.9 − 1: x = −1.2 → −1, x = 55.7 → 1; y likewise.
        let lo = normalise([-NORM_X_OFFSET, -NORM_Y_OFFSET]);
        let hi = normalise([NORM_X_RANGE - NORM_X_OFFSET, NORM_Y_RANGE - NORM_Y_OFFSET]);
        for v in lo {
            assert!((v + 1.0).abs() < 1e-6);
        }
        for v in hi {
            assert!((v - 1.0).abs() < 1e-6);
        }
        let p = [12.5f32, -3.25];
        let q = denormalise(normalise(p));
        assert!((q[0] - p[0]).abs() < 1e-5 && (q[1] - p[1]).abs() < 1e-5);
    }

    #[test]
    fn posenc_layout_and_values() {
        let mut xy = [[0.0f32; 2]; TRAJ_POSES];
        xy[1] = [0.5, -1.0];
        let mut out = [0.0f32; TRAJ_POSES * POSE_POSENC_DIM];
        traj_posenc(&xy, &mut out).unwrap();
        // Pose 0 at the origin: sines 0, cosines 1.
        assert!(out[..POSENC_FREQS].iter().all(|&v| v == 0.0));
        assert!(out[POSENC_FREQS..2 * POSENC_FREQS]
            .iter()
            .all(|&v| v == 1.0));
        // Pose 1: sin(π/2 · 0.5) = sin(π/4); cos(π/2 · 2 · −1) = cos(−π) = −1.
        let p1 = &out[POSE_POSENC_DIM..2 * POSE_POSENC_DIM];
        assert!((p1[0] - core::f32::consts::FRAC_1_SQRT_2).abs() < 1e-6);
        assert!((p1[3 * POSENC_FREQS + 1] + 1.0).abs() < 1e-6);
        assert!(traj_posenc(&xy[..3], &mut out[..3 * POSE_POSENC_DIM]).is_err());
    }

    #[test]
    fn timestep_embedding_matches_its_definition() {
        let mut e = [0.0f32; 8];
        timestep_embedding(0, &mut e);
        assert_eq!(e, [0.0, 0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 1.0]);
        timestep_embedding(25, &mut e);
        // f_1 = 10000^(−1/4) = 0.1, so sin(2.5), cos(2.5).
        assert!((f64::from(e[1]) - libm::sin(2.5)).abs() < 1e-6);
        assert!((f64::from(e[5]) - libm::cos(2.5)).abs() < 1e-6);
        assert!((f64::from(e[0]) - libm::sin(25.0)).abs() < 1e-6);
    }
}
