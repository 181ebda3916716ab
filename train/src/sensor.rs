//! The LiDAR-like BEV sensor raster rendered from a scene.

use crate::world::Scene;
use diffrefiner::config::RASTER_LEN;

/// Renders the 2-channel u8 raster (`config::RASTER_LEN` values, channel-major,
/// grid convention of `config::bev_cell_center`) of `scene`; `seed` drives the
/// sensor noise and dropout.
pub fn render_raster(scene: &Scene, seed: u64) -> Vec<u8> {
    // Placeholder until the renderer lands.
    let _ = (scene, seed);
    vec![0; RASTER_LEN]
}
