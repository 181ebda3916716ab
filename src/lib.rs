//! # diffrefiner
//!
//! A `#![no_std]`, heap-free runtime for a DiffRefiner-style coarse-to-fine
//! driving planner: BEV perception → anchor-based proposal decoder → one-step
//! diffusion refiner with fine-grained semantic interaction (FGSIM).
//!
//! This crate is also the single source of truth for every shape and constant
//! ([`config`]) and for the plain data types shared with the companion training
//! crate ([`types`]).
#![no_std]
// `deny`, not `forbid`: `format` has the one audited `unsafe` (`&[u8]` -> `&[i8]`).
#![deny(unsafe_code)]
#![deny(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

pub mod config;
pub mod format;
pub mod hash;
pub mod kernels;
pub mod types;

pub use types::{AgentClass, Command, EgoStatus, Pose, SemanticClass, Trajectory, TypeError};
