//! Plan tracking: turns the 8 planned poses into the 41 simulated ego states
//! the metrics look at, like NAVSIM's LQR tracker on a kinematic bicycle.
//!
//! The plan (with the current ego state prepended) is linearly interpolated to
//! 10 Hz; a lateral controller (curvature feed-forward plus error feedback
//! on the reference path) and a longitudinal controller (time-indexed arc
//! length and speed feedback) drive a kinematic bicycle whose acceleration and
//! steering follow their commands through NAVSIM's first-order lags.
//! Velocities implied by the plan are only used as the reference; what the
//! metrics see is what the bicycle actually did.

use crate::geom::{self, P2};
use crate::world::Scene;
use diffrefiner::config::{EGO_WHEELBASE_M, SIM_HZ, SIM_STATES, TRAJ_DT, TRAJ_POSES};
use diffrefiner::Trajectory;

/// Simulation step, seconds.
pub const DT: f32 = 1.0 / SIM_HZ as f32;
/// Steering limit of the bicycle (NAVSIM: π/3).
pub const MAX_STEER: f32 = std::f32::consts::FRAC_PI_3;
/// Acceleration limits of the bicycle, m/s² (hard emergency braking to firm acceleration).
pub const ACCEL_LIMITS: (f32, f32) = (-8.0, 4.0);
/// First-order lag time constants of the actuators (NAVSIM / nuPlan bicycle).
const ACCEL_TIME_CONSTANT: f32 = 0.2;
const STEER_TIME_CONSTANT: f32 = 0.05;
/// Integration sub-steps per 0.1 s step.
const SUBSTEPS: usize = 5;
/// Closed-loop bandwidth of the lateral (rad/s) and longitudinal controllers.
const LAT_OMEGA: f32 = 1.2;
const LAT_ZETA: f32 = 0.9;
const LON_KP: f32 = 1.0;
const LON_KV: f32 = 2.0;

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

/// The reference: the plan with the origin prepended, at 10 Hz.
#[derive(Debug, Clone)]
pub struct Reference {
    /// Interpolated positions and headings at t = k·DT.
    pub poses: Vec<(P2, f32)>,
    /// Arc length travelled by the reference at each step.
    pub s: Vec<f32>,
    /// Reference speed at each step.
    pub v: Vec<f32>,
}

/// Interpolates the plan (origin prepended) to `SIM_STATES` states.
pub fn reference(plan: &Trajectory, v0: f32) -> Reference {
    let mut knots: Vec<(P2, f32)> = vec![([0.0, 0.0], 0.0)];
    let mut prev_h = 0.0;
    for p in &plan.poses {
        // Unwrap headings so interpolation never spins the long way round.
        let h = prev_h + geom::wrap_angle(p.heading - prev_h);
        knots.push(([p.x, p.y], h));
        prev_h = h;
    }
    let per_knot = (TRAJ_DT * SIM_HZ as f32).round() as usize;
    let mut poses = Vec::with_capacity(SIM_STATES);
    for k in 0..SIM_STATES {
        let seg = (k / per_knot).min(TRAJ_POSES - 1);
        let t = (k - seg * per_knot) as f32 / per_knot as f32;
        let (a, b) = (knots[seg], knots[seg + 1]);
        poses.push((geom::lerp(a.0, b.0, t), a.1 + (b.1 - a.1) * t));
    }
    let s = geom::arc_lengths(&poses.iter().map(|p| p.0).collect::<Vec<_>>());
    // Segment speeds belong to segment mid-times; interpolate between them,
    // starting from the current speed, so the reference speed is continuous.
    let seg_v: Vec<f32> = (0..TRAJ_POSES).map(|i| geom::dist(knots[i].0, knots[i + 1].0) / TRAJ_DT).collect();
    let mut times = vec![0.0f32];
    let mut vals = vec![v0];
    for (i, v) in seg_v.iter().enumerate() {
        times.push((i as f32 + 0.5) * TRAJ_DT);
        vals.push(*v);
    }
    let v = (0..SIM_STATES)
        .map(|k| {
            let t = k as f32 * DT;
            match times.iter().rposition(|&tt| tt <= t) {
                Some(i) if i + 1 < times.len() => {
                    let f = (t - times[i]) / (times[i + 1] - times[i]);
                    vals[i] + (vals[i + 1] - vals[i]) * f
                }
                _ => vals[vals.len() - 1],
            }
        })
        .collect();
    Reference { poses, s, v }
}

/// The reference path: the plan's knots (origin first, repeats dropped)
/// read as circular arcs through the chords, with a curvature per knot from
/// positions only (so plans with poor headings are still followed), and a
/// straight extension past the end so an overshooting ego projects smoothly.
struct Path {
    points: Vec<P2>,
    arc: Vec<f32>,
    kappa: Vec<f32>,
}

impl Path {
    fn new(plan: &Trajectory) -> Self {
        let kappa_max = MAX_STEER.tan() / EGO_WHEELBASE_M;
        let mut points: Vec<P2> = vec![[0.0, 0.0]];
        for p in &plan.poses {
            if points.last().is_some_and(|q| geom::dist(*q, [p.x, p.y]) > 1e-3) {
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
            kappa[i] = if den > 1e-9 { 2.0 * geom::cross(geom::sub(b, a), geom::sub(c, a)) / den } else { 0.0 };
        }
        if n >= 2 {
            kappa[n - 1] = kappa[n - 2];
        }
        for k in &mut kappa {
            *k = k.clamp(-kappa_max, kappa_max);
        }
        let end_heading = if n >= 2 {
            let d = geom::sub(points[n - 1], points[n - 2]);
            d[1].atan2(d[0])
        } else {
            0.0
        };
        let last = points[n - 1];
        points.push(geom::add(last, [20.0 * end_heading.cos(), 20.0 * end_heading.sin()]));
        kappa.push(if n >= 2 { 0.0 } else { kappa[n - 1] });
        let arc = geom::arc_lengths(&points);
        Path { points, arc, kappa }
    }

    /// Segment index and distance into it at arc length `s`.
    fn segment_at(&self, s: f32) -> (usize, f32) {
        let last = self.points.len() - 2;
        let i = self.arc.iter().rposition(|&a| a <= s).unwrap_or(0).min(last);
        (i, s - self.arc[i])
    }

    /// Reference curvature at arc length `s` (linear between knots).
    fn curvature(&self, s: f32) -> f32 {
        let (i, u) = self.segment_at(s);
        let c = (self.arc[i + 1] - self.arc[i]).max(1e-6);
        let f = (u / c).clamp(0.0, 1.0);
        self.kappa[i] + (self.kappa[i + 1] - self.kappa[i]) * f
    }

    /// Arc length, signed lateral error and heading error of an ego pose
    /// relative to the arcs through the chords.
    fn errors(&self, p: P2, heading: f32) -> (f32, f32, f32) {
        let Some(pr) = geom::project(&self.points, p) else { return (0.0, 0.0, 0.0) };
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
    let r = reference(plan, v0);
    let path = Path::new(plan);
    let l = EGO_WHEELBASE_M;
    // Start on the reference curvature: the scene gives no yaw rate, and a
    // straight-wheeled start on a curve would be an artefact of the tracker.
    let mut st = EgoSim {
        speed: v0.max(0.0),
        accel: a0.clamp(ACCEL_LIMITS.0, ACCEL_LIMITS.1),
        steer: (l * path.curvature(0.0)).atan().clamp(-MAX_STEER, MAX_STEER),
        ..EgoSim::default()
    };
    let alpha_a = DT / (DT + ACCEL_TIME_CONSTANT);
    let alpha_s = DT / (DT + STEER_TIME_CONSTANT);
    let mut out = Vec::with_capacity(SIM_STATES);
    for k in 0..SIM_STATES {
        let (s_ego, lat, e_h) = path.errors(st.pos(), st.heading);

        // Longitudinal: time-indexed reference with speed feed-forward.
        let kn = (k + 1).min(SIM_STATES - 1);
        let a_ff = (r.v[kn] - r.v[k]) / DT;
        let a_cmd = (a_ff + LON_KP * (r.s[k] - s_ego) + LON_KV * (r.v[k] - st.speed)).clamp(ACCEL_LIMITS.0, ACCEL_LIMITS.1);

        // Lateral: curvature feed-forward (previewed by half a step) plus
        // second-order error dynamics in time, e'' = −ω² e − 2ζω e'.
        let v_eff = st.speed.max(2.0);
        let kappa_ref = path.curvature(s_ego + st.speed * DT * 0.5);
        let kappa = kappa_ref - (LAT_OMEGA / v_eff).powi(2) * lat - 2.0 * LAT_ZETA * LAT_OMEGA / v_eff * e_h.sin();
        let steer_cmd = (l * kappa).atan().clamp(-MAX_STEER, MAX_STEER);

        st.accel += alpha_a * (a_cmd - st.accel);
        st.steer += alpha_s * (steer_cmd - st.steer);
        if st.speed <= 0.0 && st.accel < 0.0 {
            st.accel = 0.0;
        }
        st.yaw_rate = st.speed * st.steer.tan() / l;
        out.push(st);
        if k + 1 == SIM_STATES {
            break;
        }
        let h = DT / SUBSTEPS as f32;
        for _ in 0..SUBSTEPS {
            let v_next = (st.speed + st.accel * h).max(0.0);
            let v_mid = 0.5 * (st.speed + v_next);
            let w = v_mid * st.steer.tan() / l;
            let h_mid = st.heading + 0.5 * w * h;
            st.x += v_mid * h_mid.cos() * h;
            st.y += v_mid * h_mid.sin() * h;
            st.heading += w * h;
            st.speed = v_next;
        }
        st.heading = geom::wrap_angle(st.heading);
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
        assert!(states.iter().all(|s| (s.speed - 10.0).abs() < 0.02 && s.heading.abs() < 1e-4));
    }

    #[test]
    fn gentle_curve_is_tracked_within_30cm() {
        // Arc of radius 40 m at 9 m/s (lateral accel ≈ 2 m/s²).
        let (r, v) = (40.0f32, 9.0f32);
        let mut poses = [Pose::default(); TRAJ_POSES];
        for (i, p) in poses.iter_mut().enumerate() {
            let th = v * TRAJ_DT * (i + 1) as f32 / r;
            *p = Pose { x: r * th.sin(), y: r * (1.0 - th.cos()), heading: th };
        }
        let plan = Trajectory { poses };
        let states = track_from(&plan, v, 0.0);
        let err = max_pose_error(&plan, &states);
        assert!(err < 0.3, "error {err}");
        let yaw_rate = v / r;
        assert!((states[30].yaw_rate - yaw_rate).abs() < 0.05, "yaw rate {}", states[30].yaw_rate);
    }

    #[test]
    fn stopping_plan_stops_without_reversing() {
        let plan = Trajectory { poses: [Pose::default(); TRAJ_POSES] };
        let states = track_from(&plan, 5.0, 0.0);
        assert!(states.iter().all(|s| s.speed >= 0.0));
        let last = states[SIM_STATES - 1];
        assert!(last.speed < 0.05, "speed {}", last.speed);
        // Braking from 5 m/s with the lagged actuator travels a few metres at most.
        assert!(last.x < 4.0 && last.x > 0.5, "x {}", last.x);
    }

    #[test]
    fn reference_speed_is_continuous_from_current_speed() {
        let r = reference(&fixtures::straight_plan(6.0, 0.0), 10.0);
        assert!((r.v[0] - 10.0).abs() < 1e-5);
        assert!((r.v[40] - 6.0).abs() < 1e-5);
        // From 10 m/s at t = 0 to the first segment's 6 m/s at its mid-time 0.25 s.
        assert!((r.v[2] - 6.8).abs() < 1e-4, "v {}", r.v[2]);
        assert!(r.v.windows(2).all(|w| w[1] <= w[0] + 1e-5));
    }
}
