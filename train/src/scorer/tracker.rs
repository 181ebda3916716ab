//! Plan tracking: turns the 8 planned poses into the 41 simulated ego states
//! the metrics look at, with the ego of the closed loop ([`super::ego`]):
//! a kinematic bicycle with acceleration, jerk, steering-angle and
//! steering-rate limits, driven by the LQR tracker NAVSIM uses, so open and
//! closed loop track plans alike.
//!
//! The reference (this module): the plan's knots with the current ego state
//! prepended, their Menger curvatures, and a time-indexed arc length and
//! speed through every knot. Velocities implied by the plan are only used as
//! the reference; what the metrics see is what the bicycle actually did.

use super::ego::{self, Bicycle, Tracker};
use crate::fmath::DetMath;
use crate::geom::{self, P2};
use crate::world::Scene;
use diffrefiner::config::{EGO_WHEELBASE_M, SIM_HZ, SIM_STATES, TRAJ_DT, TRAJ_POSES};
use diffrefiner::Trajectory;

/// Simulation step, seconds.
pub const DT: f32 = 1.0 / SIM_HZ as f32;
const _: () = assert!(DT == ego::DT);
/// Steering limit of the bicycle: the reference path's curvature is clamped
/// to what it can drive.
pub const MAX_STEER: f32 = ego::STEER_MAX;

/// One simulated ego state (box centre, ego frame of t = 0).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct EgoSim {
    pub x: f32,
    pub y: f32,
    pub heading: f32,
    /// Speed along the heading, m/s (≥ 0: the tracker never reverses).
    pub speed: f32,
    /// Actual longitudinal acceleration applied from this state, m/s².
    pub accel: f32,
    /// Actual steering angle, radians.
    pub steer: f32,
    /// Yaw rate v·tan(δ)/L, rad/s.
    pub yaw_rate: f32,
}

impl EgoSim {
    pub fn pos(&self) -> P2 {
        [self.x, self.y]
    }
}

/// Current ego speed of a scene (the tracker's initial speed).
pub fn ego_speed(scene: &Scene) -> f32 {
    geom::norm(scene.ego.velocity)
}

/// The time-indexed longitudinal reference at 10 Hz: arc length along the
/// plan's knots (origin prepended), speed and acceleration.
#[derive(Debug, Clone)]
pub struct Reference {
    /// Arc length of the reference at t = k·DT.
    pub s: Vec<f32>,
    /// Reference speed at each step.
    pub v: Vec<f32>,
    /// Reference acceleration at each step.
    pub a: Vec<f32>,
}

/// Interpolates the knots' arc length in time with a monotone cubic
/// (Fritsch–Carlson) Hermite spline through every knot, starting at the
/// current speed `v0`: positions are reached on time, the speed is
/// continuous and a constant-acceleration plan is reproduced exactly.
pub fn reference(plan: &Trajectory, v0: f32) -> Reference {
    let mut knots_s = [0.0f32; TRAJ_POSES + 1];
    let mut prev = [0.0f32, 0.0];
    for (i, p) in plan.poses.iter().enumerate() {
        knots_s[i + 1] = knots_s[i] + geom::dist(prev, [p.x, p.y]);
        prev = [p.x, p.y];
    }
    let d: Vec<f32> = knots_s
        .windows(2)
        .map(|w| (w[1] - w[0]) / TRAJ_DT)
        .collect();
    let mut m = [0.0f32; TRAJ_POSES + 1];
    m[0] = v0.max(0.0);
    for i in 1..TRAJ_POSES {
        m[i] = 0.5 * (d[i - 1] + d[i]);
    }
    // End slope from a quadratic through the last two segments.
    m[TRAJ_POSES] = (1.5 * d[TRAJ_POSES - 1] - 0.5 * d[TRAJ_POSES - 2]).max(0.0);
    // Monotonicity: no reverse motion between knots.
    for i in 0..TRAJ_POSES {
        if d[i] <= 1e-6 {
            m[i] = 0.0;
            m[i + 1] = 0.0;
        } else {
            m[i] = m[i].min(3.0 * d[i]);
            m[i + 1] = m[i + 1].min(3.0 * d[i]);
        }
    }
    let per_knot = (TRAJ_DT * SIM_HZ as f32).round() as usize;
    let (mut s, mut v, mut a) = (
        Vec::with_capacity(SIM_STATES),
        Vec::with_capacity(SIM_STATES),
        Vec::with_capacity(SIM_STATES),
    );
    for k in 0..SIM_STATES {
        let seg = (k / per_knot).min(TRAJ_POSES - 1);
        let u = (k - seg * per_knot) as f32 / per_knot as f32;
        let (h, p0, p1) = (TRAJ_DT, knots_s[seg], knots_s[seg + 1]);
        let (m0, m1) = (m[seg] * h, m[seg + 1] * h);
        let (u2, u3) = (u * u, u * u * u);
        s.push(
            (2.0 * u3 - 3.0 * u2 + 1.0) * p0
                + (u3 - 2.0 * u2 + u) * m0
                + (-2.0 * u3 + 3.0 * u2) * p1
                + (u3 - u2) * m1,
        );
        let ds = (6.0 * u2 - 6.0 * u) * p0
            + (3.0 * u2 - 4.0 * u + 1.0) * m0
            + (-6.0 * u2 + 6.0 * u) * p1
            + (3.0 * u2 - 2.0 * u) * m1;
        let dds = (12.0 * u - 6.0) * p0
            + (6.0 * u - 4.0) * m0
            + (-12.0 * u + 6.0) * p1
            + (6.0 * u - 2.0) * m1;
        v.push((ds / h).max(0.0));
        a.push(dds / (h * h));
    }
    Reference { s, v, a }
}

/// The reference path: the plan's knots (origin first, repeats dropped)
/// read as circular arcs through the chords, with a curvature per knot from
/// positions only (so plans with poor headings are still followed), and a
/// straight extension past the end so an overshooting ego projects smoothly.
pub struct Path {
    points: Vec<P2>,
    arc: Vec<f32>,
    kappa: Vec<f32>,
}

impl Path {
    pub fn new(plan: &Trajectory) -> Self {
        let kappa_max = MAX_STEER.dtan() / EGO_WHEELBASE_M;
        let mut points: Vec<P2> = vec![[0.0, 0.0]];
        for p in &plan.poses {
            if points
                .last()
                .is_some_and(|q| geom::dist(*q, [p.x, p.y]) > 1e-3)
            {
                points.push([p.x, p.y]);
            }
        }
        let n = points.len();
        let mut kappa = vec![0.0f32; n];
        if n >= 2 {
            // Start: the circle tangent to the ego heading (0) through the next knot.
            let q = points[1];
            kappa[0] = 2.0 * q[1] / geom::dot(q, q);
        }
        for i in 1..n.saturating_sub(1) {
            // Menger curvature of three consecutive knots.
            let (a, b, c) = (points[i - 1], points[i], points[i + 1]);
            let den = geom::dist(a, b) * geom::dist(b, c) * geom::dist(a, c);
            kappa[i] = if den > 1e-9 {
                2.0 * geom::cross(geom::sub(b, a), geom::sub(c, a)) / den
            } else {
                0.0
            };
        }
        if n >= 2 {
            kappa[n - 1] = kappa[n - 2];
        }
        for k in &mut kappa {
            *k = k.clamp(-kappa_max, kappa_max);
        }
        let end_heading = if n >= 2 {
            let d = geom::sub(points[n - 1], points[n - 2]);
            d[1].datan2(d[0])
        } else {
            0.0
        };
        let last = points[n - 1];
        points.push(geom::add(
            last,
            [20.0 * end_heading.dcos(), 20.0 * end_heading.dsin()],
        ));
        kappa.push(if n >= 2 { 0.0 } else { kappa[n - 1] });
        let arc = geom::arc_lengths(&points);
        Path { points, arc, kappa }
    }

    /// Segment index and distance into it at arc length `s`.
    fn segment_at(&self, s: f32) -> (usize, f32) {
        let last = self.points.len() - 2;
        let i = self
            .arc
            .iter()
            .rposition(|&a| a <= s)
            .unwrap_or(0)
            .min(last);
        (i, s - self.arc[i])
    }

    /// Reference curvature at arc length `s` (linear between knots).
    pub fn curvature(&self, s: f32) -> f32 {
        let (i, u) = self.segment_at(s);
        let c = (self.arc[i + 1] - self.arc[i]).max(1e-6);
        let f = (u / c).clamp(0.0, 1.0);
        self.kappa[i] + (self.kappa[i + 1] - self.kappa[i]) * f
    }

    /// Arc length, signed lateral error and heading error of an ego pose
    /// relative to the arcs through the chords.
    pub fn errors(&self, p: P2, heading: f32) -> (f32, f32, f32) {
        let Some(pr) = geom::project(&self.points, p) else {
            return (0.0, 0.0, 0.0);
        };
        let i = pr.segment.min(self.points.len() - 2);
        let c = self.arc[i + 1] - self.arc[i];
        let u = (pr.s - self.arc[i]).clamp(0.0, c);
        let k = 0.5 * (self.kappa[i] + self.kappa[i + 1]);
        // A left-turning arc lies right of its chord by κ·u·(c−u)/2, and its
        // tangent turns by κ·(u − c/2) from the chord direction.
        let lateral = pr.lateral + 0.5 * k * u * (c - u);
        let path_heading = pr.heading + k * (u - 0.5 * c);
        (pr.s, lateral, geom::wrap_angle(heading - path_heading))
    }
}

/// Tracks `plan` from the current ego state of `scene`.
pub fn track(scene: &Scene, plan: &Trajectory) -> Vec<EgoSim> {
    track_from(plan, ego_speed(scene), scene.ego.acceleration[0])
}

/// Tracks `plan` from the origin with speed `v0` and acceleration `a0`.
pub fn track_from(plan: &Trajectory, v0: f32, a0: f32) -> Vec<EgoSim> {
    let path = Path::new(plan);
    let mut bike = Bicycle {
        v: v0.max(0.0),
        a: a0.clamp(ego::ACCEL_MIN, ego::ACCEL_MAX),
        accel_lag: ego::ACCEL_TIME_CONSTANT,
        delta: (EGO_WHEELBASE_M * path.curvature(0.0))
            .datan()
            .clamp(-ego::STEER_MAX, ego::STEER_MAX),
        ..Bicycle::default()
    };
    let mut tracker = Tracker::new();
    tracker.set_plan(plan, &bike);
    let mut out = Vec::with_capacity(SIM_STATES);
    for k in 0..SIM_STATES {
        let (a, rate) = tracker.control(&bike);
        bike.actuate(a, rate);
        out.push(EgoSim {
            x: bike.x,
            y: bike.y,
            heading: bike.h,
            speed: bike.v,
            accel: bike.a,
            steer: bike.delta,
            yaw_rate: bike.v * bike.kappa(),
        });
        if k + 1 == SIM_STATES {
            break;
        }
        bike.integrate();
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::world::fixtures;
    use diffrefiner::Pose;

    fn max_pose_error(plan: &Trajectory, states: &[EgoSim]) -> f32 {
        plan.poses
            .iter()
            .enumerate()
            .map(|(i, p)| geom::dist([p.x, p.y], states[(i + 1) * 5].pos()))
            .fold(0.0, f32::max)
    }

    #[test]
    fn straight_constant_speed_is_tracked_within_centimetres() {
        let scene = fixtures::straight_road(1, 3.5, 10.0);
        let plan = fixtures::straight_plan(10.0, 0.0);
        let states = track(&scene, &plan);
        assert_eq!(states.len(), SIM_STATES);
        let err = max_pose_error(&plan, &states);
        assert!(err < 0.03, "error {err}");
        assert!(states
            .iter()
            .all(|s| (s.speed - 10.0).abs() < 0.02 && s.heading.abs() < 1e-4));
    }

    #[test]
    fn gentle_curve_is_tracked_within_30cm() {
        // Arc of radius 40 m at 9 m/s (lateral accel ≈ 2 m/s²).
        let (r, v) = (40.0f32, 9.0f32);
        let mut poses = [Pose::default(); TRAJ_POSES];
        for (i, p) in poses.iter_mut().enumerate() {
            let th = v * TRAJ_DT * (i + 1) as f32 / r;
            *p = Pose {
                x: r * th.dsin(),
                y: r * (1.0 - th.dcos()),
                heading: th,
            };
        }
        let plan = Trajectory { poses };
        let states = track_from(&plan, v, 0.0);
        let err = max_pose_error(&plan, &states);
        assert!(err < 0.3, "error {err}");
        let yaw_rate = v / r;
        assert!(
            (states[30].yaw_rate - yaw_rate).abs() < 0.05,
            "yaw rate {}",
            states[30].yaw_rate
        );
    }

    #[test]
    fn lane_change_and_tight_turn_are_tracked_closely() {
        // 3.5 m smoothstep lane change over 3 s at 10 m/s.
        let lc = fixtures::plan_xy(|t| {
            let u = (t / 3.0).min(1.0);
            [10.0 * t, 3.5 * (3.0 * u * u - 2.0 * u * u * u)]
        });
        let err = max_pose_error(&lc, &track_from(&lc, 10.0, 0.0));
        assert!(err < 0.15, "lane change error {err}");
        // Quarter turn of radius 12 m at 5 m/s.
        let turn = fixtures::plan_xy(|t| {
            let th = 5.0 * t / 12.0;
            [12.0 * th.dsin(), 12.0 * (1.0 - th.dcos())]
        });
        let err = max_pose_error(&turn, &track_from(&turn, 5.0, 0.0));
        assert!(err < 0.1, "turn error {err}");
    }

    #[test]
    fn stopping_plan_stops_without_reversing() {
        let plan = Trajectory {
            poses: [Pose::default(); TRAJ_POSES],
        };
        let states = track_from(&plan, 5.0, 0.0);
        assert!(states.iter().all(|s| s.speed >= 0.0));
        let last = states[SIM_STATES - 1];
        assert!(last.speed < 0.05, "speed {}", last.speed);
        // Braking from 5 m/s with the lagged actuator travels a few metres at most.
        assert!(last.x < 4.0 && last.x > 0.5, "x {}", last.x);
    }

    #[test]
    fn reference_reaches_every_knot_from_current_speed() {
        let plan = fixtures::straight_plan(6.0, 0.0);
        let r = reference(&plan, 10.0);
        assert!((r.v[0] - 10.0).abs() < 1e-4 && (r.v[40] - 6.0).abs() < 1e-4);
        for (i, p) in plan.poses.iter().enumerate() {
            assert!((r.s[(i + 1) * 5] - p.x).abs() < 1e-4, "knot {i}");
        }
        // Constant acceleration is reproduced exactly: s = t², v = 2t, a = 2.
        let r = reference(&fixtures::plan_xy(|t| [t * t, 0.0]), 0.0);
        for k in 0..SIM_STATES {
            let t = k as f32 * DT;
            assert!(
                (r.s[k] - t * t).abs() < 1e-3
                    && (r.v[k] - 2.0 * t).abs() < 1e-3
                    && (r.a[k] - 2.0).abs() < 1e-2,
                "step {k}"
            );
        }
    }
}
