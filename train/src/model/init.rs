//! Deterministic parameter creation.
//!
//! candle's CPU RNG cannot be seeded, so every parameter is drawn from our own
//! ChaCha8 stream and stored in a [`VarMap`] under a stable dotted name
//! (`perception.encoder.conv1.weight`, …) — these names are the safetensors
//! checkpoint names. Each tensor gets its own stream, selected by a hash of its
//! name, so its values depend only on (seed, name, shape) and never on the
//! order in which modules are built.

use candle_core::{Device, Result, Tensor, Var};
use candle_nn::VarMap;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// How a parameter is initialised.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum InitKind {
    /// U(−b, b), b = √(6 / fan_in) (Kaiming-uniform, ReLU gain): layers followed by a ReLU.
    Kaiming { fan_in: usize },
    /// U(−b, b), b = √(6 / (fan_in + fan_out)) (Xavier-uniform): linear maps.
    Xavier { fan_in: usize, fan_out: usize },
    /// U(−b, b) with an explicit bound: embeddings and small output heads.
    Uniform(f32),
    /// Every value equal (biases 0, LayerNorm gains 1).
    Const(f32),
}

/// Creates named parameters in a [`VarMap`] from a seeded ChaCha RNG.
pub struct ParamInit {
    varmap: VarMap,
    seed: u64,
    device: Device,
}

/// FNV-1a of a name: the ChaCha stream of that tensor.
fn name_stream(name: &str) -> u64 {
    name.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| {
        (h ^ b as u64).wrapping_mul(0x0100_0000_01b3)
    })
}

impl ParamInit {
    /// A fresh, empty map filled from `seed`.
    pub fn new(seed: u64) -> Self {
        Self {
            varmap: VarMap::new(),
            seed,
            device: Device::Cpu,
        }
    }

    /// The map holding every parameter created so far.
    pub fn varmap(&self) -> &VarMap {
        &self.varmap
    }

    /// Creates (or fails on a duplicate name) the parameter `name` of `shape`.
    pub fn param(&self, name: &str, shape: &[usize], kind: InitKind) -> Result<Tensor> {
        let n: usize = shape.iter().product();
        let bound = match kind {
            InitKind::Kaiming { fan_in } => (6.0 / fan_in as f32).sqrt(),
            InitKind::Xavier { fan_in, fan_out } => (6.0 / (fan_in + fan_out) as f32).sqrt(),
            InitKind::Uniform(b) => b,
            InitKind::Const(_) => 0.0,
        };
        let values: Vec<f32> = match kind {
            InitKind::Const(c) => vec![c; n],
            _ => {
                let mut rng = ChaCha8Rng::seed_from_u64(self.seed);
                rng.set_stream(name_stream(name));
                (0..n).map(|_| rng.gen_range(-bound..=bound)).collect()
            }
        };
        let var = Var::from_tensor(&Tensor::from_vec(values, shape, &self.device)?)?;
        let mut data = self
            .varmap
            .data()
            .lock()
            .map_err(|_| candle_core::Error::Msg("varmap lock poisoned".into()))?;
        if data.contains_key(name) {
            candle_core::bail!("duplicate parameter name {name}");
        }
        let t = var.as_tensor().clone();
        data.insert(name.to_string(), var);
        Ok(t)
    }
}

/// A dotted name prefix, so modules name their parameters relative to their parent.
#[derive(Clone)]
pub struct Scope<'a> {
    init: &'a ParamInit,
    prefix: String,
}

impl<'a> Scope<'a> {
    /// The root scope (no prefix).
    pub fn root(init: &'a ParamInit) -> Self {
        Self {
            init,
            prefix: String::new(),
        }
    }

    /// Full name of `leaf` in this scope.
    pub fn name(&self, leaf: &str) -> String {
        if self.prefix.is_empty() {
            leaf.to_string()
        } else {
            format!("{}.{leaf}", self.prefix)
        }
    }

    /// The child scope `prefix.child`.
    pub fn pp(&self, child: &str) -> Scope<'a> {
        Scope {
            init: self.init,
            prefix: self.name(child),
        }
    }

    /// Creates `leaf` under this scope.
    pub fn param(&self, leaf: &str, shape: &[usize], kind: InitKind) -> Result<Tensor> {
        self.init.param(&self.name(leaf), shape, kind)
    }
}
