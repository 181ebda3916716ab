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

/// Ego-status features: velocity (2), acceleration (2), command one-hot (4),
/// traffic signal one-hot (red, amber, green) and stop-line distance (4).
pub const EGO_STATUS_LEN: usize = 12;
/// Index of the first signal feature (red; then amber, green, distance).
pub const EGO_SIGNAL_FEATURE: usize = 8;
/// Stop-line distances are clamped to [0, this] in the features: beyond
/// 80 m a signal cannot matter within the 4 s horizon at 20 m/s.
pub const SIGNAL_FEATURE_MAX_M: f32 = 80.0;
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
/// Detection classes predicted per agent query (`types::AgentClass`:
/// vehicle, pedestrian, bicycle).
pub const NUM_AGENT_CLASSES: usize = 3;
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

// ---------------------------------------------------------------- network widths

/// Model width d of every token (F_bev channels, queries, agent and ego tokens).
pub const D_MODEL: usize = 64;
/// Attention heads of every multi-head attention (head width D_MODEL / 4).
pub const NUM_HEADS: usize = 4;
/// Channels of the four BEV-encoder convolutions (3×3; the first three stride
/// 2: 128 → 64 → 32 → 16, the last stride 1). The last is D_MODEL.
pub const ENC_CHANNELS: [usize; 4] = [16, 32, 64, D_MODEL];
/// F_bev rows (the raster downsampled 8×).
pub const FBEV_H: usize = RASTER_H / 8;
/// F_bev columns.
pub const FBEV_W: usize = RASTER_W / 8;
/// F_bev cells = tokens of the perception cross-attention.
pub const FBEV_TOKENS: usize = FBEV_H * FBEV_W;
/// Transformer-decoder layers of the perception (agent queries + planning token).
pub const PERCEPTION_LAYERS: usize = 2;
/// Hidden width of every transformer feed-forward network.
pub const FFN_DIM: usize = 128;
/// Sinusoidal frequencies per coordinate of the trajectory positional encoding
/// (sin and cos each): a pose's (x, y) gives 4·POSENC_FREQS values.
pub const POSENC_FREQS: usize = 8;
/// Width of one pose's positional encoding: sin and cos of x and of y.
pub const POSE_POSENC_DIM: usize = 4 * POSENC_FREQS;
/// Width of a whole trajectory's positional encoding (8 poses).
pub const TRAJ_POSENC_DIM: usize = TRAJ_POSES * POSE_POSENC_DIM;
/// Regions (F_bev cells with the highest predicted mask probability) each
/// FGSIM attends to globally.
pub const FGSIM_REGIONS: usize = 32;
/// Learned sampling offsets per waypoint of the FGSIM local deformable attention.
pub const DEFORM_POINTS: usize = 4;
/// Basis functions per coordinate of the refiner's trajectory offset head:
/// the refiner moves each input point by a *smooth* correction
/// Σ_j c_j·τ_i^(j+1) (τ_i = (i + 1)/TRAJ_POSES, zero at the ego) instead of
/// 8 free per-waypoint offsets. Why: trained on i.i.d. per-waypoint noise, a
/// free head learns per-waypoint "denoising" that turns clean proposals into
/// jittery plans (docs/RESULTS.md, first training run).
pub const REFINE_OFFSET_BASIS: usize = 4;

/// Reach (m, origin to the last input point) from which the refiner's
/// lateral (y) correction applies in full; below it scales with the square
/// of the reach, s = min(reach / REFINE_LATERAL_FULL_M, 1)². Why: a car that
/// moves d metres can move sideways only about κ·d²/2, and a free lateral
/// correction turns stopped and slow proposals into sideways hooks that the
/// next frame's plan does not repeat (EC, DAC). 40 m and the square were
/// chosen on validation scenes (docs/RESULTS.md, session 11).
pub const REFINE_LATERAL_FULL_M: f32 = 40.0;

/// `REFINE_BASIS[i][j]` = τ_i^(j+1) (exact in f32: τ_i is a multiple of 1/8).
pub const REFINE_BASIS: [[f32; REFINE_OFFSET_BASIS]; TRAJ_POSES] = refine_basis();

const fn refine_basis() -> [[f32; REFINE_OFFSET_BASIS]; TRAJ_POSES] {
    let mut b = [[0.0; REFINE_OFFSET_BASIS]; TRAJ_POSES];
    let mut i = 0;
    while i < TRAJ_POSES {
        let tau = (i + 1) as f32 / TRAJ_POSES as f32;
        let mut p = tau;
        let mut j = 0;
        while j < REFINE_OFFSET_BASIS {
            b[i][j] = p;
            p *= tau;
            j += 1;
        }
        i += 1;
    }
    b
}

/// Semantic classes forming the FGSIM drivable-area mask (road, centerline).
pub const FGSIM_DRIVABLE_CLASSES: [usize; 2] = [1, 3];
/// Semantic classes forming the FGSIM traffic-participant mask (vehicle, pedestrian).
pub const FGSIM_AGENT_CLASSES: [usize; 2] = [5, 6];
/// Scale applied to `EgoStatus::features` before the ego encoder (velocity by
/// the top speed, acceleration by 4 m/s², command and signal one-hots
/// unchanged, the clamped stop distance by 40 m so it stays within [0, 2]).
pub const EGO_FEATURE_SCALE: [f32; EGO_STATUS_LEN] = [
    1.0 / EGO_MAX_SPEED,
    1.0 / EGO_MAX_SPEED,
    0.25,
    0.25,
    1.0,
    1.0,
    1.0,
    1.0,
    1.0,
    1.0,
    1.0,
    1.0 / 40.0,
];
/// Detection-head box values: x, y, heading, length, width, and speed along
/// the heading (m/s; what a constant-velocity extrapolation of the box needs).
pub const AGENT_BOX_LEN: usize = 6;
/// Output width of the detection head: the box, then one logit per class.
pub const DET_HEAD_OUT: usize = AGENT_BOX_LEN + NUM_AGENT_CLASSES;
/// Tokens of the perception decoder: the agent queries, then the planning
/// query. The proposal decoder's cross-attention keys are the same tokens.
pub const DECODER_TOKENS: usize = NUM_AGENT_QUERIES + 1;
/// Output width of the proposal decoder's offset head: (dx, dy, heading) per pose.
pub const PROPOSAL_HEAD_OUT: usize = TRAJ_POSES * 3;
/// Output width of the refiner's trajectory head: `REFINE_OFFSET_BASIS`
/// coefficients for x, then for y, then one heading per pose.
pub const REFINE_HEAD_OUT: usize = 2 * REFINE_OFFSET_BASIS + TRAJ_POSES;
/// LayerNorm epsilon of every layer norm, runtime and trainer (PyTorch's default).
pub const LN_EPS: f32 = 1e-5;

/// Diffusion training steps of the full schedule.
pub const DDIM_TRAIN_STEPS: usize = 1000;
/// First beta of the scaled-linear schedule (diffusers' `scaled_linear`:
/// betas = linspace(√start, √end, T)²).
pub const DDIM_BETA_START: f64 = 0.00085;
/// Last beta of the scaled-linear schedule.
pub const DDIM_BETA_END: f64 = 0.012;
/// Truncated diffusion: training draws t ∈ 0..DDIM_TRUNC_STEPS (sampling uses
/// the narrower `DDIM_SAMPLE_SPAN`).
pub const DDIM_TRUNC_STEPS: usize = 50;
/// Most DDIM refinement steps the planner accepts (1 is the default).
pub const DDIM_MAX_STEPS: usize = 5;
/// Sampling timesteps lie in 0..DDIM_SAMPLE_SPAN, spaced by
/// DDIM_SAMPLE_SPAN / steps — DiffusionDrive's inference schedule
/// (`step_ratio = 20 / step_num`), narrower than the training range: spread
/// over the whole 0..50, 2 and 5 steps started the clean proposals at t = 25
/// and 40 and scored 0.04–0.06 EPDMS below 1 step (docs/RESULTS.md).
pub const DDIM_SAMPLE_SPAN: usize = 20;

/// ᾱ_t = ∏_{i ≤ t} (1 − β_i) of the scaled-linear schedule, computed in f64
/// with a fixed loop so trainer and runtime agree bit for bit. `None` when
/// t ≥ DDIM_TRAIN_STEPS.
pub fn ddim_alpha_cumprod(t: usize) -> Option<f64> {
    if t >= DDIM_TRAIN_STEPS {
        return None;
    }
    let (s0, s1) = (libm::sqrt(DDIM_BETA_START), libm::sqrt(DDIM_BETA_END));
    let mut prod = 1.0f64;
    let mut i = 0;
    while i <= t {
        let s = s0 + (s1 - s0) * i as f64 / (DDIM_TRAIN_STEPS - 1) as f64;
        prod *= 1.0 - s * s;
        i += 1;
    }
    Some(prod)
}

/// Timestep of DDIM refinement step `k` (0-based, in execution order) of a
/// `steps`-step run: t_k = round((steps−1−k)·S/steps) with S =
/// DDIM_SAMPLE_SPAN (no ties occur for steps ≤ 5), so 1 step = \[0\], 2 = \[10,
/// 0\], 3 = \[13, 7, 0\], 5 = \[16, 12, 8, 4, 0\]. The run starts from the
/// proposals, unnoised, at t_0, and the last step always predicts x0 at t = 0.
/// `None` for steps ∉ 1..=DDIM_MAX_STEPS or k ≥ steps.
pub fn ddim_timestep(steps: usize, k: usize) -> Option<usize> {
    if steps == 0 || steps > DDIM_MAX_STEPS || k >= steps {
        return None;
    }
    let j = steps - 1 - k;
    Some((2 * j * DDIM_SAMPLE_SPAN + steps) / (2 * steps))
}

// ---------------------------------------------------------------- fingerprint

/// Fingerprint of every constant above that shapes the network or gives its
/// inputs and outputs their meaning. Every weight blob stores it and the
/// loader rejects a blob whose fingerprint differs, so weights trained for
/// another configuration can never be bound silently (docs/WEIGHT_FORMAT.md).
/// Whoever adds a network constant (a width, a layer count, ...) appends it
/// here; the ego vehicle's size and the scorer's constants are left out on
/// purpose (they change no weight).
pub const FINGERPRINT: u64 = fingerprint(&[
    RASTER_CHANNELS as u64,
    RASTER_H as u64,
    RASTER_W as u64,
    RASTER_RES_M.to_bits() as u64,
    BEV_X_MIN.to_bits() as u64,
    BEV_X_MAX.to_bits() as u64,
    BEV_Y_MIN.to_bits() as u64,
    BEV_Y_MAX.to_bits() as u64,
    NUM_SEM_CLASSES as u64,
    SEG_H as u64,
    SEG_W as u64,
    EGO_STATUS_LEN as u64,
    NUM_COMMANDS as u64,
    TRAJ_POSES as u64,
    TRAJ_DT.to_bits() as u64,
    NUM_ANCHORS as u64,
    NORM_X_OFFSET.to_bits() as u64,
    NORM_X_RANGE.to_bits() as u64,
    NORM_Y_OFFSET.to_bits() as u64,
    NORM_Y_RANGE.to_bits() as u64,
    NUM_AGENT_QUERIES as u64,
    NUM_AGENT_CLASSES as u64,
    AGENT_XY_RANGE.to_bits() as u64,
    D_MODEL as u64,
    NUM_HEADS as u64,
    ENC_CHANNELS[0] as u64,
    ENC_CHANNELS[1] as u64,
    ENC_CHANNELS[2] as u64,
    ENC_CHANNELS[3] as u64,
    FBEV_H as u64,
    FBEV_W as u64,
    PERCEPTION_LAYERS as u64,
    FFN_DIM as u64,
    POSENC_FREQS as u64,
    FGSIM_REGIONS as u64,
    DEFORM_POINTS as u64,
    REFINE_OFFSET_BASIS as u64,
    REFINE_LATERAL_FULL_M.to_bits() as u64,
    FGSIM_DRIVABLE_CLASSES[0] as u64,
    FGSIM_DRIVABLE_CLASSES[1] as u64,
    FGSIM_AGENT_CLASSES[0] as u64,
    FGSIM_AGENT_CLASSES[1] as u64,
    EGO_FEATURE_SCALE[0].to_bits() as u64,
    EGO_FEATURE_SCALE[1].to_bits() as u64,
    EGO_FEATURE_SCALE[2].to_bits() as u64,
    EGO_FEATURE_SCALE[3].to_bits() as u64,
    EGO_FEATURE_SCALE[4].to_bits() as u64,
    EGO_FEATURE_SCALE[5].to_bits() as u64,
    EGO_FEATURE_SCALE[6].to_bits() as u64,
    EGO_FEATURE_SCALE[7].to_bits() as u64,
    EGO_FEATURE_SCALE[8].to_bits() as u64,
    EGO_FEATURE_SCALE[9].to_bits() as u64,
    EGO_FEATURE_SCALE[10].to_bits() as u64,
    EGO_FEATURE_SCALE[11].to_bits() as u64,
    EGO_SIGNAL_FEATURE as u64,
    SIGNAL_FEATURE_MAX_M.to_bits() as u64,
    AGENT_BOX_LEN as u64,
    DDIM_TRAIN_STEPS as u64,
    DDIM_BETA_START.to_bits(),
    DDIM_BETA_END.to_bits(),
    DDIM_TRUNC_STEPS as u64,
    DDIM_MAX_STEPS as u64,
    DDIM_SAMPLE_SPAN as u64,
]);

/// 64-bit FNV-1a over the 8 little-endian bytes of each word in order
/// (integers as `u64`, `f32` as their IEEE bits), evaluated at compile time.
pub const fn fingerprint(words: &[u64]) -> u64 {
    const OFFSET_BASIS: u64 = 0xcbf2_9ce4_8422_2325;
    const PRIME: u64 = 0x0000_0100_0000_01b3;
    let mut h = OFFSET_BASIS;
    let mut i = 0;
    while i < words.len() {
        let bytes = words[i].to_le_bytes();
        let mut k = 0;
        while k < 8 {
            h ^= bytes[k] as u64;
            h = h.wrapping_mul(PRIME);
            k += 1;
        }
        i += 1;
    }
    h
}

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

    #[test]
    fn fingerprint_is_fnv1a_and_sensitive() {
        // FNV-1a 64 reference: the empty input hashes to the offset basis, and
        // the single byte 'a' to 0xaf63dc4c8601ec8c (published test vector);
        // a word is its 8 LE bytes, so [0x61] as u64 is 'a' followed by 7 zeros.
        assert_eq!(fingerprint(&[]), 0xcbf2_9ce4_8422_2325);
        let mut h: u64 = 0xaf63_dc4c_8601_ec8c;
        for _ in 0..7 {
            h = h.wrapping_mul(0x0000_0100_0000_01b3); // xor with 0 is a no-op
        }
        assert_eq!(fingerprint(&[0x61]), h);
        // Changing or reordering one constant changes the fingerprint.
        assert_ne!(fingerprint(&[1, 2]), fingerprint(&[2, 1]));
        assert_ne!(
            fingerprint(&[NUM_ANCHORS as u64]),
            fingerprint(&[NUM_ANCHORS as u64 + 1])
        );
        assert_ne!(FINGERPRINT, 0);
    }

    #[test]
    fn refine_basis_is_powers_of_time() {
        // Independent: τ = 1/8 → 1/8, 1/64, 1/512, 1/4096; τ = 1 → all ones.
        assert_eq!(
            REFINE_BASIS[0],
            [0.125, 0.015625, 0.001953125, 1.0 / 4096.0]
        );
        assert_eq!(REFINE_BASIS[TRAJ_POSES - 1], [1.0; REFINE_OFFSET_BASIS]);
        assert_eq!(REFINE_BASIS[3][1], 0.25); // τ = 1/2, squared
    }
}
