//! Baseline planners: the expert (ground truth), constant velocity, and
//! constant velocity braking to a stop.

use super::tracker::ego_speed;
use crate::world::Scene;
use diffrefiner::config::{TRAJ_DT, TRAJ_POSES};
use diffrefiner::{Pose, Trajectory};

/// Deceleration of [`cv_stop`], m/s² (inside HC's −4.05 limit).
pub const CV_STOP_DECEL: f32 = 3.0;

/// The scene's expert trajectory.
pub fn expert(scene: &Scene) -> Trajectory {
    scene.expert
}

/// Straight ahead along the current heading at the current speed.
pub fn cv(scene: &Scene) -> Trajectory {
    along_heading(|t| ego_speed(scene) * t)
}

/// Straight ahead, braking at [`CV_STOP_DECEL`] until stopped.
pub fn cv_stop(scene: &Scene) -> Trajectory {
    let v = ego_speed(scene);
    let t_stop = v / CV_STOP_DECEL;
    along_heading(|t| {
        let t = t.min(t_stop);
        v * t - 0.5 * CV_STOP_DECEL * t * t
    })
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
        assert!((c.poses[7].x - 24.0).abs() < 1e-4 && c.poses.iter().all(|p| p.y == 0.0 && p.heading == 0.0));
        let s = cv_stop(&scene);
        // 6 m/s at 3 m/s²: stops after 2 s and 6 m, then stays.
        assert!((s.poses[1].x - (6.0 - 1.5)).abs() < 1e-4);
        assert!((s.poses[3].x - 6.0).abs() < 1e-4 && (s.poses[7].x - 6.0).abs() < 1e-4);
        assert_eq!(expert(&scene), scene.expert);
    }
}
