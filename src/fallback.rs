//! The safe fallback plan: braking to a stop straight ahead.
//!
//! Used by callers (the C API) when a plan cannot be produced, so a
//! controller always receives a physically sensible trajectory: the ego
//! keeps its heading (ego frame: along +x, y = 0, heading 0) and brakes from
//! `speed` with the constant deceleration [`BRAKING_DECEL`] until it stands
//! still, then stays there. It never moves backwards.

use crate::config::TRAJ_DT;
use crate::types::{Pose, Trajectory, EGO_MAX_ABS_VELOCITY};

/// Constant deceleration of the fallback (m/s²): firm but inside NAVSIM's
/// history-comfort bound on longitudinal acceleration, (−4.05, 2.40) m/s²,
/// with a margin (docs/SCORER.md, HC).
pub const BRAKING_DECEL: f32 = 3.0;

/// NAVSIM's comfort bound on braking (the magnitude of the lower limit of
/// longitudinal acceleration), m/s².
pub const COMFORT_MAX_DECEL: f32 = 4.05;

const _: () = assert!(BRAKING_DECEL < COMFORT_MAX_DECEL);

/// The speed the fallback brakes from: `speed` clamped to
/// `[0, EGO_MAX_ABS_VELOCITY]`; NaN and ±∞ (unknown speed) give 0, a
/// negative speed (reversing) gives 0: the fallback never plans backwards.
pub fn braking_speed(speed: f32) -> f32 {
    if speed.is_finite() {
        speed.clamp(0.0, EGO_MAX_ABS_VELOCITY)
    } else {
        0.0
    }
}

/// Braking to a stop along +x from `speed` (m/s, any value: see
/// [`braking_speed`]) at [`BRAKING_DECEL`]: pose k (t = 0.5·(k+1) s) is at
/// x = v·t − a·t²/2 while t < v/a, and at the stopping distance v²/(2a)
/// afterwards; y = 0 and heading = 0 throughout. Always finite.
pub fn braking_trajectory(speed: f32) -> Trajectory {
    let v = braking_speed(speed);
    let a = BRAKING_DECEL;
    let t_stop = v / a;
    let mut traj = Trajectory::default();
    for (k, pose) in traj.poses.iter_mut().enumerate() {
        let t = (k + 1) as f32 * TRAJ_DT;
        let t = if t < t_stop { t } else { t_stop };
        *pose = Pose {
            x: v * t - 0.5 * a * t * t,
            y: 0.0,
            heading: 0.0,
        };
    }
    traj
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::TRAJ_POSES;

    const SPEEDS: [f32; 12] = [
        0.0,
        0.5,
        3.0,
        8.0,
        15.0,
        40.0,
        1e9,
        -5.0,
        f32::NAN,
        f32::INFINITY,
        f32::NEG_INFINITY,
        f32::MIN_POSITIVE,
    ];

    /// Speed between consecutive poses, starting from the ego at the origin.
    fn xs(t: &Trajectory) -> [f32; TRAJ_POSES + 1] {
        let mut x = [0.0; TRAJ_POSES + 1];
        for (dst, p) in x.iter_mut().skip(1).zip(t.poses.iter()) {
            *dst = p.x;
        }
        x
    }

    #[test]
    fn finite_straight_and_never_backwards() {
        for &s in &SPEEDS {
            let t = braking_trajectory(s);
            assert!(t.is_finite(), "speed {s}");
            let x = xs(&t);
            for w in x.windows(2) {
                assert!(w[1] >= w[0], "speed {s}: {x:?}");
            }
            for p in &t.poses {
                assert_eq!((p.y, p.heading), (0.0, 0.0));
            }
        }
    }

    #[test]
    fn unknown_or_reversing_speed_stands_still() {
        for s in [-5.0, f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
            assert!(braking_trajectory(s).poses.iter().all(|p| p.x == 0.0));
        }
    }

    #[test]
    fn stops_at_the_stopping_distance() {
        // 6 m/s at 3 m/s² stops after 2 s, 6 m: poses 4..8 (t ≥ 2 s) stand still.
        let t = braking_trajectory(6.0);
        for p in t.poses.iter().skip(3) {
            assert!((p.x - 6.0).abs() < 1e-5, "{p:?}");
        }
        // Kinematics at t = 0.5 s: 6·0.5 − 1.5·0.25 = 2.625 m.
        assert!((t.poses[0].x - 2.625).abs() < 1e-6);
        // Fast enough not to stop within 4 s: the last step still moves.
        let t = braking_trajectory(15.0);
        assert!(t.poses[7].x > t.poses[6].x);
        assert!((t.poses[7].x - (15.0 * 4.0 - 1.5 * 16.0)).abs() < 1e-4);
    }

    #[test]
    fn deceleration_within_comfort_limits() {
        for &s in &SPEEDS {
            let v0 = braking_speed(s);
            let x = xs(&braking_trajectory(s));
            let dt = TRAJ_DT;
            // Mean speeds over each 0.5 s interval never exceed the start
            // speed, and each change between intervals (and from v0 into the
            // first half interval) is a deceleration of at most the comfort
            // bound (the finite-difference acceleration).
            let mut prev = v0;
            let mut prev_dt = 0.0;
            for w in x.windows(2) {
                let v = (w[1] - w[0]) / dt;
                let acc = (v - prev) / (prev_dt + dt / 2.0);
                assert!(acc <= 1e-3, "speed {s}: accelerates {acc}");
                assert!(acc > -COMFORT_MAX_DECEL, "speed {s}: brakes {acc}");
                prev = v;
                prev_dt = dt / 2.0;
            }
        }
    }
}
