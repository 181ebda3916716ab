//! Baseline planners: the expert (ground truth), constant velocity, and
//! constant velocity braking to a stop.

use super::tracker::ego_speed;
use crate::world::Scene;
use diffrefiner::config::{TRAJ_DT, TRAJ_POSES};
use diffrefiner::{Pose, Trajectory};

/// Deceleration of [`cv_stop`], m/s² (inside HC's −4.05 limit).
pub const CV_STOP_DECEL: f32 = 3.0;
/// Jerk of [`cv_stop`] when braking starts and ends, m/s³ (inside HC's 4.13).
pub const CV_STOP_JERK: f32 = 2.5;

/// The scene's expert trajectory.
pub fn expert(scene: &Scene) -> Trajectory {
    scene.expert
}

/// Straight ahead along the current heading at the current speed.
pub fn cv(scene: &Scene) -> Trajectory {
    let v = ego_speed(scene);
    along_heading(|t| v * t)
}

/// Straight ahead, braking to a stop: the deceleration ramps up to
/// [`CV_STOP_DECEL`] and back down to 0 at standstill with jerk
/// [`CV_STOP_JERK`], so the stop itself is comfortable.
pub fn cv_stop(scene: &Scene) -> Trajectory {
    // Integrate finely, sample at the pose times.
    const H: f32 = 0.005;
    let (mut v, mut x, mut a) = (ego_speed(scene), 0.0f32, 0.0f32);
    let steps_per_pose = (TRAJ_DT / H).round() as usize;
    let mut xs = [0.0f32; TRAJ_POSES];
    for x_out in xs.iter_mut() {
        for _ in 0..steps_per_pose {
            // Decel that still lets it reach 0 exactly at v = 0 with the jerk limit.
            let taper = (2.0 * CV_STOP_JERK * v).sqrt();
            a = (a + CV_STOP_JERK * H).min(CV_STOP_DECEL).min(taper);
            let v_next = (v - a * H).max(0.0);
            x += 0.5 * (v + v_next) * H;
            v = v_next;
        }
        *x_out = x;
    }
    along_heading(|t| xs[((t / TRAJ_DT).round() as usize).clamp(1, TRAJ_POSES) - 1])
}

/// Poses on the x axis at distance `s(t)` for t = 0.5, 1.0, … 4.0 s.
fn along_heading(s: impl Fn(f32) -> f32) -> Trajectory {
    let mut poses = [Pose::default(); TRAJ_POSES];
    for (k, p) in poses.iter_mut().enumerate() {
        p.x = s(TRAJ_DT * (k + 1) as f32);
    }
    Trajectory { poses }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::world::fixtures;

    #[test]
    fn baselines_move_as_specified() {
        let scene = fixtures::straight_road(1, 3.5, 6.0);
        let c = cv(&scene);
        assert!(
            (c.poses[7].x - 24.0).abs() < 1e-4
                && c.poses.iter().all(|p| p.y == 0.0 && p.heading == 0.0)
        );
        let s = cv_stop(&scene);
        // Slower than cv from the start, monotone, and stopped before 4 s.
        assert!(s.poses[0].x < 3.0 && s.poses[0].x > 2.5);
        assert!(s.poses.windows(2).all(|w| w[1].x >= w[0].x));
        assert!((s.poses[7].x - s.poses[6].x).abs() < 1e-4);
        // A hard 3 m/s² stop from 6 m/s takes 6 m; the jerk-limited one takes longer but not much.
        assert!(
            s.poses[7].x > 6.0 && s.poses[7].x < 10.0,
            "{}",
            s.poses[7].x
        );
        assert_eq!(expert(&scene), scene.expert);
    }
}
