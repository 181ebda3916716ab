//! The stand-in workload run by the Cortex-M7 firmware and, bit for bit the
//! same, by the host (`tests/firmware_hash.rs`): the core's int8 conv,
//! linear, layer-norm and attention kernels over weights read in place from
//! an embedded blob (`standin.bin`, see `spec.rs`), one run per [`Scene`].
//!
//! It is included with `#[path]` (not a crate) so that firmware and host
//! compile the very same source against the very same `diffrefiner`.
//!
//! Swapping in the real network (see `docs/EMBEDDED.md`): [`Model`] becomes
//! `diffrefiner::Model` bound from `weights/diffrefiner-int8.bin`,
//! [`Workspace`] becomes the runtime's workspace, [`Scene`] holds an embedded
//! demo input file, [`run_scene`] calls `plan()`, and [`Workspace::output_hash`]
//! hashes the planned trajectory.

// Each includer uses a different part of this module.
#![allow(dead_code)]

pub mod spec;

use core::fmt;
use diffrefiner::format::{Blob, FormatError, LeScalar, LeSlice, SUFFIX_MULT};
use diffrefiner::hash::Fnv1a64;
use diffrefiner::kernels::{
    attention_s8, attention_scratch_len, conv2d_s8, layer_norm_s8, linear_s8, KernelError, Requant,
};
use spec::*;

/// The embedded weight blob, 16-byte aligned (in flash on the device).
pub fn blob() -> &'static [u8] {
    diffrefiner::aligned_bytes!("standin.bin")
}

/// Why the workload could not run.
#[derive(Debug)]
pub enum Error {
    /// The blob is invalid or lacks / mis-shapes a tensor.
    Format(FormatError),
    /// A kernel refused its arguments.
    Kernel(KernelError),
}

impl From<FormatError> for Error {
    fn from(e: FormatError) -> Self {
        Self::Format(e)
    }
}

impl From<KernelError> for Error {
    fn from(e: KernelError) -> Self {
        Self::Kernel(e)
    }
}

impl fmt::Display for Error {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Format(e) => write!(f, "weight blob: {e}"),
            Self::Kernel(e) => write!(f, "kernel: {e:?}"),
        }
    }
}

/// Copies a blob's little-endian `N` values into RAM (the kernels take
/// `&[i32]` / `&[f32]`; the int8 weights themselves stay in flash).
fn to_array<T: LeScalar + Default, const N: usize>(src: LeSlice<'_, T>) -> [T; N] {
    let mut a = [T::default(); N];
    for (d, s) in a.iter_mut().zip(src.iter()) {
        *d = s;
    }
    a
}

/// One int8 layer bound to the blob: weights in place, per-channel
/// parameters copied (`C` output channels).
struct Layer<'a, const C: usize> {
    weight: &'a [i8],
    bias: [i32; C],
    mult: [i32; C],
    shift: [i32; C],
    spec: QLayer,
}

impl<'a, const C: usize> Layer<'a, C> {
    fn bind(blob: &Blob<'a>, spec: QLayer) -> Result<Self, Error> {
        blob.tensor(spec.weight)?.shape_check(spec.dims)?;
        // `quantized` checks the companions against dims[0]; this ties dims[0] to C.
        blob.tensor_with_suffix(spec.weight, SUFFIX_MULT)?
            .shape_check(&[C])?;
        let q = blob.quantized(spec.weight)?;
        let bias = blob.tensor(spec.bias)?;
        bias.shape_check(&[C])?;
        Ok(Self {
            weight: q.weight,
            bias: to_array(bias.i32()?),
            mult: to_array(q.mult),
            shift: to_array(q.shift),
            spec,
        })
    }

    fn requant(&self) -> Requant<'_> {
        let zp = self.spec.output.zero_point;
        Requant {
            mult: &self.mult,
            shift: &self.shift,
            out_zp: zp,
            act_min: if self.spec.relu { zp } else { i8::MIN },
            act_max: i8::MAX,
        }
    }
}

/// The stand-in network bound to a blob (bind once, run many scenes).
pub struct Model<'a> {
    stem: Layer<'a, WIDTH>,
    dw: Layer<'a, WIDTH>,
    proj: Layer<'a, D>,
    head: Layer<'a, OUT>,
    gamma: [f32; D],
    beta: [f32; D],
}

impl<'a> Model<'a> {
    /// Parses and validates `bytes` (the whole blob, CRCs included) and
    /// binds every tensor, checking names, dtypes and shapes.
    pub fn bind(bytes: &'a [u8]) -> Result<Self, Error> {
        let blob = Blob::parse_with_fingerprint(bytes, FINGERPRINT)?;
        let norm = |name| -> Result<[f32; D], Error> {
            let t = blob.tensor(name)?;
            t.shape_check(&[D])?;
            Ok(to_array(t.f32()?))
        };
        Ok(Self {
            stem: Layer::bind(&blob, STEM)?,
            dw: Layer::bind(&blob, DW)?,
            proj: Layer::bind(&blob, PROJ)?,
            head: Layer::bind(&blob, HEAD)?,
            gamma: norm(NORM_GAMMA)?,
            beta: norm(NORM_BETA)?,
        })
    }
}

const IN_LEN: usize = IN_C * IN_H * IN_W;
const FEAT_LEN: usize = WIDTH * FEAT_H * FEAT_W;
const TOK_LEN: usize = WIDTH * D;
const SCORES_LEN: usize = attention_scratch_len(WIDTH, WIDTH, HEADS);

/// Every buffer of a run, fixed-size: lives in a `static` on the device
/// (`.bss`, never on the stack) and in a `Box` on the host.
pub struct Workspace {
    input: [i8; IN_LEN],
    stem: [i8; FEAT_LEN],
    dw: [i8; FEAT_LEN],
    proj: [i8; TOK_LEN],
    norm: [i8; TOK_LEN],
    attn: [i8; TOK_LEN],
    head: [i8; WIDTH * OUT],
    scores: [f32; SCORES_LEN],
}

impl Default for Workspace {
    fn default() -> Self {
        Self::new()
    }
}

impl Workspace {
    /// All zeros (`const`, so a `static` of it is zero-initialised `.bss`).
    pub const fn new() -> Self {
        Self {
            input: [0; IN_LEN],
            stem: [0; FEAT_LEN],
            dw: [0; FEAT_LEN],
            proj: [0; TOK_LEN],
            norm: [0; TOK_LEN],
            attn: [0; TOK_LEN],
            head: [0; WIDTH * OUT],
            scores: [0.0; SCORES_LEN],
        }
    }

    /// Each stage's output of the last run, in network order.
    pub fn stages(&self) -> [(&'static str, &[i8]); 6] {
        [
            ("stem", &self.stem),
            ("dw", &self.dw),
            ("proj", &self.proj),
            ("norm", &self.norm),
            ("attn", &self.attn),
            ("head", &self.head),
        ]
    }

    /// FNV-1a 64 over every stage's output bytes, in [`Self::stages`] order:
    /// what the firmware prints and the host compares.
    pub fn output_hash(&self) -> u64 {
        let mut h = Fnv1a64::new();
        for (_, out) in self.stages() {
            for &v in out {
                h.write(&[v as u8]);
            }
        }
        h.finish()
    }
}

/// How a scene's input image is drawn.
#[derive(Clone, Copy, Debug)]
pub enum Pattern {
    /// Every value the same.
    Flat(i8),
    /// Diagonal sawtooth, shifted per channel.
    Ramp,
    /// `cell`-pixel squares of ±96, inverted on odd channels.
    Checker { cell: usize },
    /// xorshift32 noise from `seed` (≠ 0).
    Noise { seed: u32 },
}

/// One named input of the workload.
#[derive(Clone, Copy, Debug)]
pub struct Scene {
    pub name: &'static str,
    pub pattern: Pattern,
}

/// The scenes, in the order they are run and printed.
pub const SCENES: [Scene; 4] = [
    Scene {
        name: "flat",
        pattern: Pattern::Flat(0),
    },
    Scene {
        name: "ramp",
        pattern: Pattern::Ramp,
    },
    Scene {
        name: "checker",
        pattern: Pattern::Checker { cell: 8 },
    },
    Scene {
        name: "noise",
        pattern: Pattern::Noise { seed: 0x9e37_79b9 },
    },
];

impl Scene {
    /// Draws the input image `[IN_C][IN_H][IN_W]` into `x`.
    pub fn fill(&self, x: &mut [i8]) {
        let mut state = match self.pattern {
            Pattern::Noise { seed } => seed | 1,
            _ => 1,
        };
        for (i, v) in x.iter_mut().enumerate() {
            let (c, r, col) = (i / (IN_H * IN_W), (i / IN_W) % IN_H, i % IN_W);
            *v = match self.pattern {
                Pattern::Flat(q) => q,
                Pattern::Ramp => ((r + 2 * col + 64 * c) % 256) as u8 as i8,
                Pattern::Checker { cell } => {
                    if (r / cell.max(1) + col / cell.max(1) + c) % 2 == 0 {
                        96
                    } else {
                        -96
                    }
                }
                Pattern::Noise { .. } => {
                    state ^= state << 13;
                    state ^= state >> 17;
                    state ^= state << 5;
                    (state >> 24) as u8 as i8
                }
            };
        }
    }
}

/// Runs the network on `scene`, leaving every stage's output in `ws`
/// (hash it with [`Workspace::output_hash`]). Overwrites all of `ws`, so
/// the result does not depend on earlier runs.
pub fn run_scene(m: &Model<'_>, ws: &mut Workspace, scene: &Scene) -> Result<(), Error> {
    scene.fill(&mut ws.input);
    let l = &m.stem;
    conv2d_s8(
        STEM_SHAPE,
        &ws.input,
        l.spec.input.zero_point,
        l.weight,
        Some(&l.bias),
        &l.requant(),
        &mut ws.stem,
    )?;
    let l = &m.dw;
    conv2d_s8(
        DW_SHAPE,
        &ws.stem,
        l.spec.input.zero_point,
        l.weight,
        Some(&l.bias),
        &l.requant(),
        &mut ws.dw,
    )?;
    // Each of the 16 channel planes is one token of 64·64 features.
    let l = &m.proj;
    linear_s8(
        PROJ_SHAPE,
        &ws.dw,
        l.spec.input.zero_point,
        l.weight,
        Some(&l.bias),
        &l.requant(),
        &mut ws.proj,
    )?;
    layer_norm_s8(
        NORM_SHAPE,
        &ws.proj,
        Q_TOKEN,
        &m.gamma,
        &m.beta,
        NORM_EPS,
        Q_TOKEN,
        &mut ws.norm,
    )?;
    attention_s8(
        ATTN_SHAPE,
        &ws.norm,
        Q_TOKEN,
        &ws.norm,
        Q_TOKEN,
        &ws.norm,
        Q_TOKEN,
        &mut ws.scores,
        Q_TOKEN,
        &mut ws.attn,
    )?;
    let l = &m.head;
    linear_s8(
        HEAD_SHAPE,
        &ws.attn,
        l.spec.input.zero_point,
        l.weight,
        Some(&l.bias),
        &l.requant(),
        &mut ws.head,
    )?;
    Ok(())
}
