//! `diffrefiner-train`: the companion training crate of `diffrefiner`.
//!
//! It owns the synthetic driving world ([`world`]), the expert planner that
//! gives ground truth, the sensor renderer ([`sensor`], [`labels`]), the
//! NAVSIM-style scorer ([`scorer`]), the JSON scene format ([`scene_json`]),
//! the BEV renderer ([`render`]) and the weight-blob writer ([`blob`]). Shapes
//! and constants come from `diffrefiner::config`, the single source of truth
//! shared with the runtime.

pub mod anchors;
pub mod bench_peer;
pub mod blob;
pub mod drive;
pub mod eval;
pub mod export;
pub mod fmath;
pub mod geom;
pub mod labels;
pub mod model;
pub mod quantize;
pub mod reference;
pub mod render;
pub mod scene_json;
pub mod scorer;
pub mod sensor;
pub mod train;
pub mod world;
