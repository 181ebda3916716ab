//! Every shape and constant of the planner, shared by the runtime and the
//! trainer (`diffrefiner-train` imports this module), so the two can never
//! disagree on a size.
//!
//! Frames: the ego frame at t = 0, x forward, y left, heading counter-clockwise
//! in radians, metres and seconds throughout.

// ---------------------------------------------------------------- sensor raster

/// Channels of the LiDAR-like BEV raster: 0 = above-ground returns (occupancy
/// density, occluded by ray casting), 1 = ground-return intensity (road surface
/// and paint).
pub const RASTER_CHANNELS: usize = 2;
/// Raster rows (along x).
pub const RASTER_H: usize = 128;
/// Raster columns (along y).
pub const RASTER_W: usize = 128;
/// Metres per raster pixel.
pub const RASTER_RES_M: f32 = 0.5;
/// Raster coverage in the ego frame: x ∈ [X_MIN, X_MAX), y ∈ [Y_MIN, Y_MAX).
pub const BEV_X_MIN: f32 = -8.0;
/// Forward edge of the BEV.
pub const BEV_X_MAX: f32 = 56.0;
/// Right edge of the BEV (y is left-positive).
pub const BEV_Y_MIN: f32 = -32.0;
/// Left edge of the BEV.
pub const BEV_Y_MAX: f32 = 32.0;
/// Values per raster, channel-major `[c][row][col]`.
pub const RASTER_LEN: usize = RASTER_CHANNELS * RASTER_H * RASTER_W;

/// Row/column convention shared by every BEV grid (raster, semantic map,
/// F_bev): row 0 is the forward edge (x = X_MAX), column 0 the left edge
/// (y = Y_MAX), so a grid printed as an image shows the road ahead at the top.
/// Returns the ego-frame centre of cell (row, col) of a grid with `h` × `w`
/// cells covering the BEV.
pub fn bev_cell_center(row: usize, col: usize, h: usize, w: usize) -> (f32, f32) {
    let dx = (BEV_X_MAX - BEV_X_MIN) / h as f32;
    let dy = (BEV_Y_MAX - BEV_Y_MIN) / w as f32;
    (
        BEV_X_MAX - (row as f32 + 0.5) * dx,
        BEV_Y_MAX - (col as f32 + 0.5) * dy,
    )
}

/// Continuous (row, col) coordinates of an ego-frame point in a grid with
/// `h` × `w` cells covering the BEV (cell centres at integer + 0.5 offsets
/// removed: the centre of cell (0, 0) maps to (0.0, 0.0)). Used by bilinear
/// sampling.
pub fn bev_point_to_grid(x: f32, y: f32, h: usize, w: usize) -> (f32, f32) {
    let dx = (BEV_X_MAX - BEV_X_MIN) / h as f32;
    let dy = (BEV_Y_MAX - BEV_Y_MIN) / w as f32;
    ((BEV_X_MAX - x) / dx - 0.5, (BEV_Y_MAX - y) / dy - 0.5)
}

// ---------------------------------------------------------------- semantics

/// BEV semantic classes (Transfuser's seven).
pub const NUM_SEM_CLASSES: usize = 7;
/// Rows of the semantic label map / segmentation head output.
pub const SEG_H: usize = 64;
/// Columns of the semantic label map / segmentation head output.
pub const SEG_W: usize = 64;
/// Metres per semantic-map cell.
pub const SEG_RES_M: f32 = (BEV_X_MAX - BEV_X_MIN) / SEG_H as f32;

// ---------------------------------------------------------------- ego and plan

/// Ego-status features: velocity (2), acceleration (2), command one-hot (4).
pub const EGO_STATUS_LEN: usize = 8;
/// Driving commands (left, straight, right, unknown), as in NAVSIM.
pub const NUM_COMMANDS: usize = 4;
/// Poses per trajectory.
pub const TRAJ_POSES: usize = 8;
/// Seconds between trajectory poses.
pub const TRAJ_DT: f32 = 0.5;
/// Planning horizon in seconds.
pub const HORIZON_S: f32 = TRAJ_POSES as f32 * TRAJ_DT;
/// Simulation / scoring rate (NAVSIM interpolates plans to 10 Hz).
pub const SIM_HZ: usize = 10;
/// States in a 10 Hz future including t = 0 (41 for a 4 s horizon).
pub const SIM_STATES: usize = HORIZON_S as usize * SIM_HZ + 1;

/// Anchors / proposals / refined candidates (DiffusionDrive's 20).
pub const NUM_ANCHORS: usize = 20;

/// Trajectory normalisation to [-1, 1] (DiffusionDrive):
/// x' = 2 (x + X_OFFSET) / X_RANGE − 1, y' = 2 (y + Y_OFFSET) / Y_RANGE − 1.
pub const NORM_X_OFFSET: f32 = 1.2;
/// See [`NORM_X_OFFSET`].
pub const NORM_X_RANGE: f32 = 56.9;
/// See [`NORM_X_OFFSET`].
pub const NORM_Y_OFFSET: f32 = 20.0;
/// See [`NORM_X_OFFSET`].
pub const NORM_Y_RANGE: f32 = 46.0;

// ---------------------------------------------------------------- agents

/// Agent (detection) queries of the perception decoder.
pub const NUM_AGENT_QUERIES: usize = 16;
/// Detection classes predicted per agent query.
pub const NUM_AGENT_CLASSES: usize = 2;
/// Box extent of agent detections: |x|, |y| ≤ this (DiffusionDrive: tanh·32).
pub const AGENT_XY_RANGE: f32 = 32.0;

// ---------------------------------------------------------------- ego vehicle

/// Ego vehicle length in metres (used by the scorer and fallback).
pub const EGO_LENGTH_M: f32 = 4.6;
/// Ego vehicle width in metres.
pub const EGO_WIDTH_M: f32 = 1.9;
/// Ego wheelbase in metres (kinematic bicycle).
pub const EGO_WHEELBASE_M: f32 = 2.8;
/// Highest ego speed the world generates and the planner is trained for (m/s).
pub const EGO_MAX_SPEED: f32 = 15.0;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grid_round_trip() {
        for &(h, w) in &[(RASTER_H, RASTER_W), (SEG_H, SEG_W), (16usize, 16usize)] {
            for &(r, c) in &[(0usize, 0usize), (h - 1, w - 1), (h / 2, w / 3)] {
                let (x, y) = bev_cell_center(r, c, h, w);
                let (gr, gc) = bev_point_to_grid(x, y, h, w);
                assert!((gr - r as f32).abs() < 1e-4 && (gc - c as f32).abs() < 1e-4);
            }
        }
    }

    #[test]
    fn ego_at_expected_cell() {
        // The ego (origin) sits 8 m from the rear edge, centred laterally.
        let (r, c) = bev_point_to_grid(0.0, 0.0, RASTER_H, RASTER_W);
        assert!((r - 111.5).abs() < 1e-4, "row {r}");
        assert!((c - 63.5).abs() < 1e-4, "col {c}");
        assert_eq!(SIM_STATES, 41);
        assert!((SEG_RES_M - 1.0).abs() < 1e-6);
    }
}
