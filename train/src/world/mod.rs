//! The synthetic driving world: procedurally generated scenes and the expert.

pub mod fixtures;
pub mod gen;
pub mod scene;

pub use scene::*;

/// Dataset split. Scenes of different splits are generated from disjoint
/// seed streams, so the splits never share a scene.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, clap::ValueEnum, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Split {
    Train,
    Val,
    Test,
}

impl Split {
    pub fn as_str(self) -> &'static str {
        match self {
            Split::Train => "train",
            Split::Val => "val",
            Split::Test => "test",
        }
    }
}

/// Generates scene `index` of `split` from `seed`, with its `next_frame`.
/// Deterministic: the same arguments give the same scene on any machine.
pub fn generate(split: Split, seed: u64, index: u64) -> Scene {
    // Placeholder until the procedural generator lands: a fixture road.
    let _ = (split, seed, index);
    fixtures::straight_road(2, 3.5, 8.0)
}
