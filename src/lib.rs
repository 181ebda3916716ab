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
#![forbid(unsafe_code)]
#![deny(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

pub mod config;
pub mod kernels;
pub mod types;

pub use types::{AgentClass, Command, EgoStatus, Pose, SemanticClass, Trajectory, TypeError};
