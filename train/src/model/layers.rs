//! Building blocks shared by every stage: linear, LayerNorm, multi-head
//! attention, feed-forward, 2-layer MLP and the sinusoidal encodings. All are
//! plain candle ops, so autograd covers them and the runtime can mirror them
//! one formula at a time.

use super::init::{InitKind, Scope};
use crate::fmath::DetMath;
use candle_core::{Result, Tensor, D};
use diffrefiner::config::{
    LN_EPS, NORM_X_OFFSET, NORM_X_RANGE, NORM_Y_OFFSET, NORM_Y_RANGE, POSENC_FREQS, POSE_POSENC_DIM,
};

/// y = x Wᵀ + b over the last dimension; `weight` is [out, in] (PyTorch layout).
#[derive(Clone)]
pub struct Linear {
    pub weight: Tensor,
    pub bias: Tensor,
}

impl Linear {
    /// Xavier-initialised `name.weight`, zero `name.bias`.
    pub fn new(s: &Scope, name: &str, fan_in: usize, fan_out: usize) -> Result<Self> {
        Self::with_init(
            s,
            name,
            fan_in,
            fan_out,
            InitKind::Xavier { fan_in, fan_out },
        )
    }

    /// Kaiming-initialised (the layer feeds a ReLU / Mish).
    pub fn kaiming(s: &Scope, name: &str, fan_in: usize, fan_out: usize) -> Result<Self> {
        Self::with_init(s, name, fan_in, fan_out, InitKind::Kaiming { fan_in })
    }

    /// Explicit weight initialisation, zero bias.
    pub fn with_init(
        s: &Scope,
        name: &str,
        fan_in: usize,
        fan_out: usize,
        kind: InitKind,
    ) -> Result<Self> {
        let s = s.pp(name);
        Ok(Self {
            weight: s.param("weight", &[fan_out, fan_in], kind)?,
            bias: s.param("bias", &[fan_out], InitKind::Const(0.0))?,
        })
    }

    /// Applies the map to `x` [..., in].
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let dims = x.dims().to_vec();
        let fan_in = dims[dims.len() - 1];
        let rows = x.elem_count() / fan_in;
        let y = x
            .reshape((rows, fan_in))?
            .matmul(&self.weight.t()?)?
            .broadcast_add(&self.bias)?;
        let mut out = dims;
        let last = out.len() - 1;
        out[last] = self.weight.dim(0)?;
        y.reshape(out)
    }
}

/// LayerNorm over the last dimension, eps 1e-5, learned gain and bias.
#[derive(Clone)]
pub struct LayerNorm {
    pub gain: Tensor,
    pub bias: Tensor,
}

impl LayerNorm {
    pub fn new(s: &Scope, name: &str, d: usize) -> Result<Self> {
        let s = s.pp(name);
        Ok(Self {
            gain: s.param("weight", &[d], InitKind::Const(1.0))?,
            bias: s.param("bias", &[d], InitKind::Const(0.0))?,
        })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mean = x.mean_keepdim(D::Minus1)?;
        let xc = x.broadcast_sub(&mean)?;
        let var = xc.sqr()?.mean_keepdim(D::Minus1)?;
        xc.broadcast_div(&(var + f64::from(LN_EPS))?.sqrt()?)?
            .broadcast_mul(&self.gain)?
            .broadcast_add(&self.bias)
    }
}

/// Multi-head attention: separate q, k, v, out projections, `heads` heads.
#[derive(Clone)]
pub struct Mha {
    pub q: Linear,
    pub k: Linear,
    pub v: Linear,
    pub o: Linear,
    pub heads: usize,
}

impl Mha {
    pub fn new(s: &Scope, name: &str, d: usize, heads: usize) -> Result<Self> {
        let s = s.pp(name);
        Ok(Self {
            q: Linear::new(&s, "q", d, d)?,
            k: Linear::new(&s, "k", d, d)?,
            v: Linear::new(&s, "v", d, d)?,
            o: Linear::new(&s, "out", d, d)?,
            heads,
        })
    }

    /// softmax(Q Kᵀ / √d_h) V per head; q [B, Nq, d], k and v [B, Nk, d].
    pub fn forward(&self, q: &Tensor, k: &Tensor, v: &Tensor) -> Result<Tensor> {
        let (b, nq, d) = q.dims3()?;
        let nk = k.dim(1)?;
        let dh = d / self.heads;
        let split = |x: Tensor, n: usize| -> Result<Tensor> {
            x.reshape((b, n, self.heads, dh))?
                .transpose(1, 2)?
                .contiguous()
        };
        let qh = split(self.q.forward(q)?, nq)?;
        let kh = split(self.k.forward(k)?, nk)?;
        let vh = split(self.v.forward(v)?, nk)?;
        let scores = (qh.matmul(&kh.t()?)? / (dh as f64).sqrt())?;
        let attn = candle_nn::ops::softmax(&scores, D::Minus1)?;
        let out = attn.matmul(&vh)?.transpose(1, 2)?.reshape((b, nq, d))?;
        self.o.forward(&out)
    }
}

/// Linear → activation → Linear.
#[derive(Clone)]
pub struct Mlp {
    pub fc1: Linear,
    pub fc2: Linear,
    pub act: Act,
}

/// Hidden activation of an [`Mlp`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Act {
    Relu,
    Mish,
}

impl Mlp {
    /// Kaiming first layer, Xavier second.
    pub fn new(
        s: &Scope,
        name: &str,
        d_in: usize,
        d_hidden: usize,
        d_out: usize,
        act: Act,
    ) -> Result<Self> {
        let s = s.pp(name);
        Ok(Self {
            fc1: Linear::kaiming(&s, "fc1", d_in, d_hidden)?,
            fc2: Linear::new(&s, "fc2", d_hidden, d_out)?,
            act,
        })
    }

    /// Like [`Mlp::new`] but the output layer starts small (scale `out_bound`),
    /// so heads begin near their neutral output (offsets ≈ 0).
    pub fn small_out(
        s: &Scope,
        name: &str,
        d_in: usize,
        d_hidden: usize,
        d_out: usize,
        out_bound: f32,
    ) -> Result<Self> {
        let s = s.pp(name);
        Ok(Self {
            fc1: Linear::kaiming(&s, "fc1", d_in, d_hidden)?,
            fc2: Linear::with_init(&s, "fc2", d_hidden, d_out, InitKind::Uniform(out_bound))?,
            act: Act::Relu,
        })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let h = self.fc1.forward(x)?;
        let h = match self.act {
            Act::Relu => h.relu()?,
            Act::Mish => mish(&h)?,
        };
        self.fc2.forward(&h)
    }
}

/// mish(x) = x · tanh(softplus(x)), softplus computed stably as
/// max(x, 0) + ln(1 + e^{−|x|}).
pub fn mish(x: &Tensor) -> Result<Tensor> {
    let sp = (x.relu()? + (x.abs()?.neg()?.exp()? + 1.0)?.log()?)?;
    x * sp.tanh()?
}

/// Post-norm feed-forward block: LN(x + W₂ ReLU(W₁ x)).
#[derive(Clone)]
pub struct FfnBlock {
    pub mlp: Mlp,
    pub norm: LayerNorm,
}

impl FfnBlock {
    pub fn new(s: &Scope, name: &str, d: usize, hidden: usize) -> Result<Self> {
        let s = s.pp(name);
        Ok(Self {
            mlp: Mlp::new(&s, "mlp", d, hidden, d, Act::Relu)?,
            norm: LayerNorm::new(&s, "norm", d)?,
        })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.norm.forward(&(x + self.mlp.forward(x)?)?)
    }
}

/// Post-norm attention block: LN(q + MHA(q, k, v)).
#[derive(Clone)]
pub struct AttnBlock {
    pub attn: Mha,
    pub norm: LayerNorm,
}

impl AttnBlock {
    pub fn new(s: &Scope, name: &str, d: usize, heads: usize) -> Result<Self> {
        let s = s.pp(name);
        Ok(Self {
            attn: Mha::new(&s, "attn", d, heads)?,
            norm: LayerNorm::new(&s, "norm", d)?,
        })
    }

    pub fn forward(&self, q: &Tensor, k: &Tensor, v: &Tensor) -> Result<Tensor> {
        self.norm.forward(&(q + self.attn.forward(q, k, v)?)?)
    }
}

/// Angular frequencies of the trajectory positional encoding: ω_i = (π/2)·2^i,
/// i < POSENC_FREQS (wavelengths from 4 normalised units, beyond the [−1, 1]
/// range, down to 1/16 unit ≈ 1.8 m along x).
pub fn posenc_freqs() -> Vec<f32> {
    (0..POSENC_FREQS)
        .map(|i| core::f32::consts::FRAC_PI_2 * (1u32 << i) as f32)
        .collect()
}

/// Sinusoidal encoding of normalised trajectory points `xy` [..., P, 2] →
/// [..., P·4·F]; per pose the layout is sin(ω x) (F values), cos(ω x),
/// sin(ω y), cos(ω y).
pub fn traj_posenc(xy: &Tensor) -> Result<Tensor> {
    let freqs = Tensor::new(posenc_freqs().as_slice(), xy.device())?;
    let ang = xy.unsqueeze(D::Minus1)?.broadcast_mul(&freqs)?; // [..., P, 2, F]
    let enc = Tensor::stack(&[ang.sin()?, ang.cos()?], D::Minus2)?; // [..., P, 2, 2, F]
    let dims = xy.dims();
    let mut out: Vec<usize> = dims[..dims.len() - 2].to_vec();
    out.push(dims[dims.len() - 2] * POSE_POSENC_DIM);
    enc.reshape(out)
}

/// Sinusoidal timestep embedding (diffusers' `get_timestep_embedding`,
/// flip_sin_to_cos = false, shift 0): [sin(t·f_i), cos(t·f_i)], f_i = 10000^(−i/half).
/// `ts` gives one timestep per batch element; returns [B, dim].
pub fn timestep_embedding(
    ts: &[usize],
    dim: usize,
    device: &candle_core::Device,
) -> Result<Tensor> {
    let half = dim / 2;
    let mut v = Vec::with_capacity(ts.len() * dim);
    for &t in ts {
        let f: Vec<f64> = (0..half)
            .map(|i| (-(10000f64.dln()) * i as f64 / half as f64).dexp() * t as f64)
            .collect();
        v.extend(f.iter().map(|a| a.dsin() as f32));
        v.extend(f.iter().map(|a| a.dcos() as f32));
    }
    Tensor::from_vec(v, (ts.len(), dim), device)
}

/// Ego-frame metres → DiffusionDrive's normalised [−1, 1] coordinates; `xy` [..., 2].
pub fn normalise_xy(xy: &Tensor) -> Result<Tensor> {
    let x = xy.narrow(D::Minus1, 0, 1)?;
    let y = xy.narrow(D::Minus1, 1, 1)?;
    let xn = x.affine(
        2.0 / NORM_X_RANGE as f64,
        2.0 * NORM_X_OFFSET as f64 / NORM_X_RANGE as f64 - 1.0,
    )?;
    let yn = y.affine(
        2.0 / NORM_Y_RANGE as f64,
        2.0 * NORM_Y_OFFSET as f64 / NORM_Y_RANGE as f64 - 1.0,
    )?;
    Tensor::cat(&[xn, yn], D::Minus1)
}

/// Inverse of [`normalise_xy`].
pub fn denormalise_xy(xy: &Tensor) -> Result<Tensor> {
    let x = xy.narrow(D::Minus1, 0, 1)?;
    let y = xy.narrow(D::Minus1, 1, 1)?;
    let xm = x.affine(
        NORM_X_RANGE as f64 / 2.0,
        NORM_X_RANGE as f64 / 2.0 - NORM_X_OFFSET as f64,
    )?;
    let ym = y.affine(
        NORM_Y_RANGE as f64 / 2.0,
        NORM_Y_RANGE as f64 / 2.0 - NORM_Y_OFFSET as f64,
    )?;
    Tensor::cat(&[xm, ym], D::Minus1)
}
