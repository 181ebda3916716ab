//! # diffrefiner
//!
//! A `#![no_std]`, heap-free runtime for a DiffRefiner-style coarse-to-fine
//! driving planner: BEV perception → anchor-based proposal decoder → one-step
//! diffusion refiner with fine-grained semantic interaction (FGSIM).
//!
//! Plan the shipped `left_turn` demo scene with the shipped int8 weights
//! (`weights/`; the demo input file holds the sensor raster and the ego
//! status, written by `diffrefiner-train export`):
//!
//! ```
//! use diffrefiner::format::Blob;
//! use diffrefiner::{plan, EgoStatus, Int8Workspace, Model, PlanOptions};
//!
//! # fn main() -> Result<(), diffrefiner::Error> {
//! let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/weights");
//! // A control loop reads the weights in place (flash, a static byte slice).
//! let weights = std::fs::read(format!("{dir}/diffrefiner-int8.bin")).expect("committed");
//! let model = Model::from_bytes(&weights)?; // validates and resolves every tensor
//! assert!(model.is_int8());
//!
//! let scene = std::fs::read(format!("{dir}/demo/left_turn.bin")).expect("committed");
//! let scene = Blob::parse(&scene)?;
//! let raster = scene.tensor("raster")?.bytes(); // 2 × 128 × 128 u8
//! let ego: Vec<f32> = scene.tensor("ego")?.f32()?.iter().collect();
//! let ego = EgoStatus::from_features(&ego.try_into().expect("12 ego values"))?;
//!
//! // Every activation lives in the workspace: a compile-time size, no heap
//! // (boxed here only to keep it off the doctest's stack).
//! let mut ws = Box::new(Int8Workspace::new());
//! let p = plan(&model, &mut ws, raster, &ego, &PlanOptions::default())?;
//! p.check()?; // every pose in range, every score finite
//! let best = p.trajectory(); // the highest-scoring of the 20 refined candidates
//! assert!(p.scores.iter().all(|&s| s <= p.scores[p.selected]));
//! assert!(best.poses[7].x > 0.0); // 8 poses at 0.5 s, x forward
//! // Bit-exact on every target: the int8 plan of this scene is pinned.
//! assert_eq!(p.output_hash(), 0xae360153f805ba3c);
//! # Ok(()) }
//! ```
//!
//! Without a heap the workspace is a `static` (or lives in an arena):
//!
//! ```no_run
//! use diffrefiner::{plan, Command, EgoStatus, Model, PlanOptions, Signal, SignalState, Workspace};
//! # fn demo(weights: &'static [u8], raster: &[u8]) -> Result<(), diffrefiner::Error> {
//! let model = Model::from_bytes(weights)?;
//! static mut WS: Workspace = Workspace::new();
//! # let ws = unsafe { &mut *core::ptr::addr_of_mut!(WS) };
//! let ego = EgoStatus {
//!     velocity: [8.0, 0.0],
//!     acceleration: [0.0; 2],
//!     command: Command::Straight,
//!     // A red light whose stop line is 25 m ahead along the route.
//!     signal: Signal { state: SignalState::Red, stop_distance_m: 25.0 },
//! };
//! let p = plan(&model, ws, raster, &ego, &PlanOptions::default())?;
//! let _best = p.trajectory();
//! # Ok(()) }
//! ```
//!
//! The network (the crate-private stage modules `perception` → `proposal`
//! → `refiner`, docs/ARCHITECTURE.md) is written once over the
//! [`backend::Backend`] trait; F32 and F16 weights are two instantiations of
//! [`backend::FloatBackend`]. Stages can run separately ([`perception()`],
//! [`proposal()`], [`refine()`]), their outputs kept in the [`Workspace`];
//! a [`Planner`] pairs a model with the workspace of its path.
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

mod arena;
pub mod backend;
pub(crate) mod blocks;
pub mod config;
pub mod error;
pub mod fallback;
pub mod format;
pub mod hash;
pub mod kernels;
pub mod model;
pub(crate) mod perception;
mod plan;
pub mod planner;
pub(crate) mod proposal;
pub(crate) mod refiner;
pub mod safety;
pub mod types;
pub mod workspace;

pub use error::{Error, SliceError, Stage};
pub use model::{
    perception, plan, plan_begin, plan_step, plan_step_into, plan_units, proposal, refine, Model,
    Net, PlanState, PERCEPTION_UNITS, PROPOSAL_UNITS,
};
pub use plan::{Plan, PlanOptions, PLAN_HEADING_RANGE, PLAN_MARGIN_M, PLAN_X_RANGE, PLAN_Y_RANGE};
pub use planner::{Planner, PlannerWorkspace};
pub use types::{
    Agent, AgentClass, Command, EgoStatus, Pose, SemanticClass, Signal, SignalState, Trajectory,
    TypeError,
};
pub use workspace::{Int8Workspace, Workspace, WorkspaceOf};
