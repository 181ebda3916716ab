//! The ego vehicle of both loops: a kinematic bicycle with acceleration,
//! jerk, steering-angle and steering-rate limits, driven by an LQR tracker
//! (as NAVSIM's: lateral state [lateral error, heading error, steering
//! angle] with the steering rate as input; longitudinal [arc-length error,
//! speed error] with the acceleration as input), gains from the discrete
//! Riccati equation solved by iteration with nalgebra. The scorer's open
//! loop ([`super::tracker::track`]) and `drive`'s closed loop run the same
//! bicycle and the same tracker.

use super::tracker::{self, Reference};
use crate::fmath::DetMath;
use crate::geom::{self, P2};
use crate::world::Frame;
use diffrefiner::config::EGO_WHEELBASE_M;
use diffrefiner::Trajectory;
use nalgebra::{SMatrix, SVector};

/// Control period, seconds (the 10 Hz simulation).
pub const DT: f32 = 0.1;
/// Acceleration limits, m/s² (emergency braking to firm acceleration).
pub const ACCEL_MIN: f32 = -6.0;
pub const ACCEL_MAX: f32 = 3.0;
/// Jerk limit, m/s³ (full braking reached in under a second).
pub const JERK_MAX: f32 = 8.0;
/// Time constant of the acceleration actuator's first-order lag in the
/// scorer's open loop, seconds (NAVSIM / nuPlan's kinematic bicycle). The
/// closed loop's ego has none (its plans react to the lag-free vehicle it
/// drives; with 0.2 s there the expert's DS fell 0.913 → 0.893).
pub const ACCEL_TIME_CONSTANT: f32 = 0.2;
/// Steering-angle limit, radians (about 34°: κ ≤ 0.23 /m).
pub const STEER_MAX: f32 = 0.6;
/// Steering-rate limit, rad/s.
pub const STEER_RATE_MAX: f32 = 0.7;
/// Integration sub-steps per control period.
const SUBSTEPS: usize = 5;

/// Bicycle state in the world frame.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Bicycle {
    pub x: f32,
    pub y: f32,
    pub h: f32,
    /// Speed, m/s (never negative: the ego does not reverse).
    pub v: f32,
    /// Longitudinal acceleration, m/s².
    pub a: f32,
    /// Steering angle, radians.
    pub delta: f32,
    /// Time constant of the acceleration's first-order lag, seconds (0: none).
    pub accel_lag: f32,
}

impl Bicycle {
    pub fn pos(&self) -> P2 {
        [self.x, self.y]
    }

    /// Path curvature of the current steering angle, 1/m.
    pub fn kappa(&self) -> f32 {
        self.delta.dtan() / EGO_WHEELBASE_M
    }

    /// One control period: the acceleration command goes through the jerk
    /// limit, the steering-rate command through the rate and angle limits.
    pub fn step(&mut self, a_cmd: f32, steer_rate_cmd: f32) {
        self.actuate(a_cmd, steer_rate_cmd);
        self.integrate();
    }

    /// The actuators' part of a period: the acceleration and steering angle
    /// applied during it.
    pub fn actuate(&mut self, a_cmd: f32, steer_rate_cmd: f32) {
        let a = a_cmd.clamp(ACCEL_MIN, ACCEL_MAX);
        // The drivetrain's first-order lag (the scorer's, NAVSIM's bicycle),
        // then the jerk limit.
        let lagged = if self.accel_lag > 0.0 {
            self.a + DT / (DT + self.accel_lag) * (a - self.a)
        } else {
            a
        };
        self.a += (lagged - self.a).clamp(-JERK_MAX * DT, JERK_MAX * DT);
        let rate = steer_rate_cmd.clamp(-STEER_RATE_MAX, STEER_RATE_MAX);
        self.delta = (self.delta + rate * DT).clamp(-STEER_MAX, STEER_MAX);
    }

    /// The motion of a period under the applied acceleration and steering.
    pub fn integrate(&mut self) {
        let h = DT / SUBSTEPS as f32;
        for _ in 0..SUBSTEPS {
            let v_next = (self.v + self.a * h).max(0.0);
            let v_mid = 0.5 * (self.v + v_next);
            let w = v_mid * self.delta.dtan() / EGO_WHEELBASE_M;
            let hm = self.h + 0.5 * w * h;
            self.x += v_mid * hm.dcos() * h;
            self.y += v_mid * hm.dsin() * h;
            self.h += w * h;
            self.v = v_next;
        }
        if self.v <= 0.0 && self.a < 0.0 {
            self.a = 0.0;
        }
        self.h = geom::wrap_angle(self.h);
    }
}

/// Infinite-horizon discrete LQR gain K (u = −K x) by Riccati iteration.
pub fn lqr_gain<const N: usize>(
    a: &SMatrix<f64, N, N>,
    b: &SMatrix<f64, N, 1>,
    q: &SMatrix<f64, N, N>,
    r: f64,
) -> SMatrix<f64, 1, N> {
    let mut p = *q;
    for _ in 0..2000 {
        let bp = b.transpose() * p;
        let s = r + (bp * b)[(0, 0)];
        let k = (bp * a) / s;
        let next = q + a.transpose() * p * a - a.transpose() * p * b * k;
        let done = (next - p).abs().max() < 1e-9 * (1.0 + p.abs().max());
        p = next;
        if done {
            break;
        }
    }
    let bp = b.transpose() * p;
    (bp * a) / (r + (bp * b)[(0, 0)])
}

/// Lateral weights on [lateral error m, heading error rad, steering error rad] and the steering rate.
const LAT_Q: [f64; 3] = [1.0, 3.0, 0.5];
const LAT_R: f64 = 2.0;
/// Longitudinal weights on [arc-length error m, speed error m/s] and the acceleration.
const LON_Q: [f64; 2] = [1.0, 2.0];
const LON_R: f64 = 2.0;

/// Lateral gain at speed `v` (the model is linearised about it).
pub fn lateral_gain(v: f32) -> [f32; 3] {
    let v = v.max(1.0) as f64;
    let (dt, l) = (DT as f64, EGO_WHEELBASE_M as f64);
    let a = SMatrix::<f64, 3, 3>::new(1.0, v * dt, 0.0, 0.0, 1.0, v * dt / l, 0.0, 0.0, 1.0);
    let b = SMatrix::<f64, 3, 1>::new(0.0, 0.0, dt);
    let q = SMatrix::<f64, 3, 3>::from_diagonal(&SVector::from(LAT_Q));
    let k = lqr_gain(&a, &b, &q, LAT_R);
    [k[0] as f32, k[1] as f32, k[2] as f32]
}

/// Longitudinal gain (a double integrator: independent of the speed).
pub fn longitudinal_gain() -> [f32; 2] {
    let dt = DT as f64;
    let a = SMatrix::<f64, 2, 2>::new(1.0, dt, 0.0, 1.0);
    let b = SMatrix::<f64, 2, 1>::new(0.5 * dt * dt, dt);
    let q = SMatrix::<f64, 2, 2>::from_diagonal(&SVector::from(LON_Q));
    let k = lqr_gain(&a, &b, &q, LON_R);
    [k[0] as f32, k[1] as f32]
}

/// The longitudinal gain and the lateral gains per 0.5 m/s of speed
/// (0–40 m/s), solved once per process: the scorer builds a tracker per
/// candidate.
fn gains() -> &'static ([f32; 2], Vec<[f32; 3]>) {
    static GAINS: std::sync::OnceLock<([f32; 2], Vec<[f32; 3]>)> = std::sync::OnceLock::new();
    GAINS.get_or_init(|| {
        (
            longitudinal_gain(),
            (0..=80).map(|i| lateral_gain(i as f32 * 0.5)).collect(),
        )
    })
}

/// Follows the latest plan: the scorer's reference (knot path with
/// curvatures, time-indexed arc length and speed) in the frame the plan
/// was made in.
pub struct Tracker {
    frame: Frame,
    path: tracker::Path,
    reference: Reference,
    /// Control periods since the plan.
    k: usize,
    lon: [f32; 2],
    /// Lateral gains per 0.5 m/s of speed.
    lat: &'static [[f32; 3]],
}

impl Tracker {
    pub fn new() -> Self {
        Tracker {
            frame: Frame {
                origin: [0.0, 0.0],
                heading: 0.0,
            },
            path: tracker::Path::new(&Trajectory::default()),
            reference: tracker::reference(&Trajectory::default(), 0.0),
            k: 0,
            lon: gains().0,
            lat: &gains().1,
        }
    }

    /// A new plan, in the ego frame of `ego` (its state now).
    pub fn set_plan(&mut self, plan: &Trajectory, ego: &Bicycle) {
        self.frame = Frame {
            origin: ego.pos(),
            heading: ego.h,
        };
        self.path = tracker::Path::new(plan);
        self.reference = tracker::reference(plan, ego.v);
        self.k = 0;
    }

    /// Commands (acceleration, steering rate) for the current state.
    pub fn control(&mut self, ego: &Bicycle) -> (f32, f32) {
        let p = self.frame.point(ego.pos());
        let h = geom::wrap_angle(ego.h - self.frame.heading);
        let (s, lat, e_h) = self.path.errors(p, h);
        let r = &self.reference;
        let k = self.k.min(r.s.len() - 1);
        let k1 = (self.k + 1).min(r.s.len() - 1);
        self.k += 1;
        // Longitudinal: feed-forward of the reference acceleration plus LQR on the errors.
        // The feed-forward leads by the actuator's time constant.
        let lead = (ego.accel_lag / DT).round() as usize;
        let a_ff = r.a[(k + lead).min(r.a.len() - 1)];
        let a = a_ff - self.lon[0] * (s - r.s[k]) - self.lon[1] * (ego.v - r.v[k]);
        // Lateral: steering feed-forward from the curvature half a period ahead.
        let kappa = self.path.curvature(s + ego.v * DT * 0.5);
        let delta_ff = (EGO_WHEELBASE_M * kappa).datan();
        let g = self.lat[((ego.v / 0.5).round() as usize).min(self.lat.len() - 1)];
        let rate = -(g[0] * lat + g[1] * e_h + g[2] * (ego.delta - delta_ff));
        // A stopped plan: hold the wheel and brake to a standstill.
        if r.v[k1] < 0.05 && r.s[r.s.len() - 1] - r.s[k] < 0.05 {
            return (a.min(-ego.v / 0.5), 0.0);
        }
        (a, rate)
    }
}

impl Default for Tracker {
    fn default() -> Self {
        Self::new()
    }
}
