//! The runtime's error type: every way loading or planning can fail, each
//! with the values needed to diagnose it (no allocation).

use crate::format::{DType, FormatError};
use crate::kernels::KernelError;
use crate::types::TypeError;
use core::fmt;

/// A pipeline stage, for [`Error::StageOrder`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stage {
    /// BEV perception.
    Perception,
    /// Anchor proposal decoder.
    Proposal,
}

/// Why [`crate::plan_step`] refused a step (the workspace is left as it
/// was).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SliceError {
    /// The plan is done: its last step returned it.
    Done,
    /// The model is not the one the plan began with.
    OtherModel,
    /// The workspace is not at this plan's next unit: the plan was not
    /// begun in it (another workspace), a later `plan_begin` or another
    /// stage call used it since, or a step failed (every error ends the
    /// plan).
    NotInWorkspace,
}

/// Errors of [`crate::Model::from_bytes`] and the planning functions.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Error {
    /// The weight blob is invalid (header, CRC, fingerprint of another
    /// configuration, table), or a tensor the network needs is missing or
    /// has another dtype or shape — the [`FormatError`] names the tensor.
    Format(FormatError),
    /// The network's weights are stored as `dtype`, for which this build has
    /// no backend (F32, F16 and I8 are supported).
    UnsupportedWeights {
        /// Dtype of `perception.encoder.conv1.weight`.
        dtype: DType,
    },
    /// The raster is not `RASTER_LEN` bytes.
    RasterLength {
        /// Bytes given.
        len: usize,
        /// `config::RASTER_LEN`.
        expected: usize,
    },
    /// The ego status is non-finite or out of range.
    Ego(TypeError),
    /// DDIM steps outside `1..=config::DDIM_MAX_STEPS`.
    Steps {
        /// Steps asked for.
        steps: usize,
    },
    /// A stage ran before the stage it reads ([`Stage`]), or the workspace
    /// holds that stage's outputs from another model.
    StageOrder {
        /// The stage whose outputs are missing.
        missing: Stage,
    },
    /// The workspace's activation type does not match the model's path.
    WrongWorkspace {
        /// The model is int8 (it needs an `Int8Workspace`); else it is a
        /// float model given an int8 workspace.
        int8: bool,
    },
    /// The network's plan is not finite or leaves the documented output
    /// ranges ([`crate::Plan::check`]: poses within 8 m of the BEV grid,
    /// headings in [−π, π], finite scores) — pathological weights, or an
    /// input far from any the model was trained on (a raster of random
    /// bytes) sending an unbounded head's candidate out; the plan is
    /// withheld (the C API returns its braking fallback).
    OutputOutOfRange {
        /// The first offending candidate (its pose or score), or the
        /// out-of-range `selected` index.
        candidate: usize,
    },
    /// A time-sliced plan's step was refused ([`SliceError`]).
    Slice(SliceError),
    /// A kernel rejected a shape or length. Unreachable through the public
    /// API (every buffer has a compile-time size); reported rather than
    /// panicking.
    Kernel(KernelError),
}

impl From<FormatError> for Error {
    fn from(e: FormatError) -> Self {
        Error::Format(e)
    }
}

impl From<KernelError> for Error {
    fn from(e: KernelError) -> Self {
        Error::Kernel(e)
    }
}

impl From<TypeError> for Error {
    fn from(e: TypeError) -> Self {
        Error::Ego(e)
    }
}

impl fmt::Display for Error {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Error::Format(e) => write!(f, "weight blob: {e}"),
            Error::UnsupportedWeights { dtype } => {
                write!(
                    f,
                    "network weights stored as {dtype:?}: no backend in this build"
                )
            }
            Error::RasterLength { len, expected } => {
                write!(f, "raster has {len} bytes, expected {expected}")
            }
            Error::Ego(e) => write!(f, "ego status: {e:?}"),
            Error::Steps { steps } => write!(
                f,
                "{steps} DDIM steps requested, supported 1..={}",
                crate::config::DDIM_MAX_STEPS
            ),
            Error::StageOrder { missing } => write!(
                f,
                "the workspace holds no {missing:?} outputs of this model: run that stage first"
            ),
            Error::WrongWorkspace { int8: true } => {
                write!(f, "int8 weights need an Int8Workspace (WorkspaceOf<i8>)")
            }
            Error::WrongWorkspace { int8: false } => {
                write!(f, "float weights need a Workspace (WorkspaceOf<f32>)")
            }
            Error::OutputOutOfRange { candidate } => write!(
                f,
                "plan candidate {candidate} is not finite or outside the documented output range"
            ),
            Error::Slice(SliceError::Done) => {
                write!(f, "the time-sliced plan is done: begin another")
            }
            Error::Slice(SliceError::OtherModel) => {
                write!(f, "the time-sliced plan began with another model")
            }
            Error::Slice(SliceError::NotInWorkspace) => write!(
                f,
                "the workspace is not at this time-sliced plan's next step (not begun \
                 there, used since, or a step failed)"
            ),
            Error::Kernel(e) => write!(f, "internal kernel shape error: {e:?}"),
        }
    }
}

impl core::error::Error for Error {}
