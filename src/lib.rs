//! # diffrefiner
//!
//! A `#![no_std]`, heap-free runtime for a DiffRefiner-style coarse-to-fine
//! driving planner: BEV perception → anchor-based proposal decoder → one-step
//! diffusion refiner with fine-grained semantic interaction (FGSIM).
//!
//! ```no_run
//! use diffrefiner::{plan, Command, EgoStatus, Model, PlanOptions, Workspace};
//! # fn demo(weights: &'static [u8], raster: &[u8]) -> Result<(), diffrefiner::Error> {
//! let model = Model::from_bytes(weights)?; // validates and resolves every tensor
//! static mut WS: Workspace = Workspace::new(); // or a Box, or an arena
//! # let ws = unsafe { &mut *core::ptr::addr_of_mut!(WS) };
//! let ego = EgoStatus { velocity: [8.0, 0.0], acceleration: [0.0; 2], command: Command::Straight };
//! let p = plan(&model, ws, raster, &ego, &PlanOptions::default())?;
//! let _best = p.trajectory();
//! # Ok(()) }
//! ```
//!
//! The network ([`perception`](mod@perception) → [`proposal`](mod@proposal)
//! → [`refiner`]) is written once over the [`backend::Backend`] trait; F32
//! and F16 weights are two instantiations of [`backend::FloatBackend`].
//! Stages can run separately ([`perception()`], [`proposal()`], [`refine`]),
//! their outputs kept in the [`Workspace`].
//!
//! This crate is also the single source of truth for every shape and constant
//! ([`config`]) and for the plain data types shared with the companion training
//! crate ([`types`]).
#![no_std]
// `deny`, not `forbid`: the `&[u8]` -> `&[i8]` view in `format`, one float
// conversion and the x86 SIMD kernels allow it locally, each block with a
// SAFETY comment; docs/UNSAFE.md is the inventory (scripts/unsafe-inventory.sh).
#![deny(unsafe_code)]
#![deny(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

pub mod backend;
pub(crate) mod blocks;
pub mod config;
pub mod error;
pub mod fallback;
pub mod format;
pub mod hash;
pub mod kernels;
pub mod model;
pub mod perception;
pub mod plan;
pub mod proposal;
pub mod refiner;
pub mod types;
pub mod workspace;

pub use error::{Error, Stage};
pub use model::{perception, plan, proposal, refine, Model, Net};
pub use plan::{Plan, PlanOptions};
pub use types::{
    Agent, AgentClass, Command, EgoStatus, Pose, SemanticClass, Trajectory, TypeError,
};
pub use workspace::{Int8Workspace, Workspace, WorkspaceOf};
