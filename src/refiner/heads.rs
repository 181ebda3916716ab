//! The refiner's heads (trainer `apply_refine_head` and the score head):
//! each input point moves by a smooth correction Σ_j c_j·τ_i^(j+1)
//! (`config::REFINE_BASIS`), the lateral (y) part scaled by the square of
//! the input's reach up to `config::REFINE_LATERAL_FULL_M`, heading = tanh·π per pose;
//! the confidence is the proposal's logit plus the head's correction.

use crate::blocks::times_pi;
use crate::config::{
    REFINE_BASIS, REFINE_HEAD_OUT, REFINE_LATERAL_FULL_M, REFINE_OFFSET_BASIS, TRAJ_POSES,
};

/// One candidate from its head output `reg` and its input points `base`
/// (metres): `out[i] = (base_i + Σ_j c_x,j B[i][j], base_i + s·Σ_j c_y,j B[i][j],
/// tanh(h_i)·π)` with `s = min(|base_last| / REFINE_LATERAL_FULL_M, 1)²`.
pub(crate) fn apply_refine_head(
    reg: &[f32; REFINE_HEAD_OUT],
    base: &[[f32; 2]; TRAJ_POSES],
    out: &mut [[f32; 3]; TRAJ_POSES],
) {
    let (coef, heading) = reg.split_at(2 * REFINE_OFFSET_BASIS);
    let (cx, cy) = coef.split_at(REFINE_OFFSET_BASIS);
    let [lx, ly] = base[TRAJ_POSES - 1];
    let r = (libm::sqrtf(lx * lx + ly * ly) / REFINE_LATERAL_FULL_M).min(1.0);
    let s = r * r;
    for (((o, b), basis), &h) in out.iter_mut().zip(base).zip(&REFINE_BASIS).zip(heading) {
        let off = |c: &[f32]| {
            c.iter()
                .zip(basis)
                .fold(0.0f32, |acc, (&c, &t)| acc + c * t)
        };
        *o = [b[0] + off(cx), b[1] + s * off(cy), times_pi(libm::tanhf(h))];
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn head_adds_the_polynomial_and_wraps_heading() {
        // c_x = (8, 0, 0, 0): offsets 8·τ_i = i + 1; c_y = (0, 0, 0, 1): τ⁴.
        let mut reg = [0.0f32; REFINE_HEAD_OUT];
        reg[0] = 8.0;
        reg[2 * REFINE_OFFSET_BASIS - 1] = 1.0;
        reg[2 * REFINE_OFFSET_BASIS + 3] = 100.0; // tanh → 1: heading π
                                                  // Last input point 65 m out (≥ REFINE_LATERAL_FULL_M): full lateral.
        let mut base = [[1.0f32, -1.0]; TRAJ_POSES];
        base[TRAJ_POSES - 1] = [25.0, 60.0];
        let mut out = [[0.0f32; 3]; TRAJ_POSES];
        apply_refine_head(&reg, &base, &mut out);
        for (i, o) in out.iter().enumerate() {
            let tau = (i + 1) as f32 / TRAJ_POSES as f32;
            assert!((o[0] - (base[i][0] + (i + 1) as f32)).abs() < 1e-6);
            assert!((o[1] - (base[i][1] + tau * tau * tau * tau)).abs() < 1e-6);
            let h = if i == 3 { core::f32::consts::PI } else { 0.0 };
            assert!((o[2] - h).abs() < 1e-6);
        }
    }

    #[test]
    fn lateral_correction_scales_with_the_reach() {
        // c_y = (8, 0, 0, 0): a full lateral offset of 8·τ_i = i + 1 m; c_x = 0.
        let mut reg = [0.0f32; REFINE_HEAD_OUT];
        reg[REFINE_OFFSET_BASIS] = 8.0;
        let mut out = [[0.0f32; 3]; TRAJ_POSES];
        for (reach, want) in [
            (0.0f32, 0.0f32),
            (4.0, 0.01),
            (20.0, 0.25),
            (30.0, 0.5625),
            (40.0, 1.0),
            (60.0, 1.0),
        ] {
            // The last input point at `reach` metres (3-4-5 triangle), the rest at 0.
            let mut base = [[0.0f32; 2]; TRAJ_POSES];
            base[TRAJ_POSES - 1] = [0.8 * reach, 0.6 * reach];
            apply_refine_head(&reg, &base, &mut out);
            for (i, o) in out.iter().enumerate() {
                let full = (i + 1) as f32;
                assert!(
                    (o[1] - base[i][1] - want * full).abs() < 1e-5,
                    "reach {reach}, pose {i}: {o:?}"
                );
                // The longitudinal correction is never scaled (here zero).
                assert!((o[0] - base[i][0]).abs() < 1e-6);
            }
        }
    }
}
