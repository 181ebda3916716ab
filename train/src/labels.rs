//! Training labels rendered from a scene: BEV semantic map, agent boxes.

use crate::world::Scene;
use diffrefiner::config::{SEG_H, SEG_W};
use diffrefiner::AgentClass;

/// A ground-truth agent box in the ego frame.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct AgentBox {
    pub x: f32,
    pub y: f32,
    pub heading: f32,
    pub length: f32,
    pub width: f32,
    pub class: AgentClass,
}

/// The 7-class semantic map (`SEG_H` × `SEG_W`, row-major, values are
/// `SemanticClass` indices) of `scene`.
pub fn semantic_map(scene: &Scene) -> Vec<u8> {
    // Placeholder until the label renderer lands.
    let _ = scene;
    vec![0; SEG_H * SEG_W]
}

/// Agent boxes (vehicles and pedestrians) within the BEV at t = 0.
pub fn agent_boxes(scene: &Scene) -> Vec<AgentBox> {
    let _ = scene;
    Vec::new()
}
