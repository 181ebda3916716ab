//! The LiDAR-like BEV sensor raster rendered from a scene.
