//! The expert driver: tracks the route (nudged around parked cars that partly
//! block the lane) with a curvature controller on a kinematic bicycle, and
//! turns the longitudinal command of the simulation (IDM toward leaders, stop
//! lines, crossing pedestrians, curve speed) into an acceleration that stays
//! within the comfort limits of NAVSIM's history comfort (ANCHORS.md).

use super::sim::{Path, DT};
use crate::geom::{self, add, scale, wrap_angle, Obb, P2};
use diffrefiner::config::EGO_WIDTH_M;

/// Longitudinal acceleration range, m/s² (NAVSIM: (-4.05, 2.40)).
pub const ACCEL_MIN: f32 = -3.9;
pub const ACCEL_MAX: f32 = 2.0;
/// Longitudinal jerk bound, m/s³ (NAVSIM: 4.13).
pub const JERK_MAX: f32 = 3.6;
/// Yaw-rate bound, rad/s (NAVSIM: 0.95).
pub const YAW_RATE_MAX: f32 = 0.85;
/// Yaw-acceleration bound, rad/s² (NAVSIM: 1.93).
pub const YAW_ACCEL_MAX: f32 = 1.6;
/// Lateral-acceleration bound, m/s² (NAVSIM: 4.89).
pub const LAT_ACCEL_MAX: f32 = 3.8;
/// Tightest turn the vehicle can make, 1/m.
const KAPPA_MAX: f32 = 0.2;
/// Lateral clearance kept to parked cars and obstacles when nudging, m.
pub const NUDGE_CLEARANCE: f32 = 0.4;

/// Ego state in the world frame.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct EgoState {
    pub x: f32,
    pub y: f32,
    /// Heading, radians.
    pub h: f32,
    /// Speed, m/s.
    pub v: f32,
    /// Longitudinal acceleration applied during the last step, m/s².
    pub a: f32,
    /// Path curvature driven during the last step, 1/m.
    pub kappa: f32,
}

/// One 0.1 s step: `a_des` is the desired longitudinal acceleration. Returns
/// the new state and the new arc length along `path`.
pub fn ego_step(st: &EgoState, path: &Path, s_prev: f32, a_des: f32) -> (EgoState, f32) {
    // Longitudinal: clamp, rate-limit (jerk), never reverse.
    let mut a = a_des.clamp(ACCEL_MIN, ACCEL_MAX);
    a = st.a + (a - st.a).clamp(-JERK_MAX * DT, JERK_MAX * DT);
    if st.v + a * DT < 0.0 {
        a = -st.v / DT;
    }
    let v_new = st.v + a * DT;
    // Lateral: curvature feed-forward slightly ahead plus a pure-pursuit-like
    // feedback on lateral and heading error.
    let pos = [st.x, st.y];
    let (s, lat) = path.project(pos, s_prev - 2.0, s_prev + 15.0).unwrap_or((s_prev, 0.0));
    let (_, h_ref) = path.at(s);
    let e_h = wrap_angle(st.h - h_ref);
    let look = (0.9 * st.v).max(5.0);
    let k_ff = path.kappa(s + 0.3 * st.v + 1.0);
    let mut k = k_ff - 2.0 * lat / (look * look) - 2.0 * e_h / look;
    k = k.clamp(-KAPPA_MAX, KAPPA_MAX);
    let v_eff = v_new.max(0.5);
    k = k.clamp(-YAW_RATE_MAX / v_eff, YAW_RATE_MAX / v_eff);
    k = k.clamp(-LAT_ACCEL_MAX / (v_eff * v_eff), LAT_ACCEL_MAX / (v_eff * v_eff));
    // Yaw-acceleration limit on the realised yaw rate.
    let r_prev = st.v * st.kappa;
    let r = (v_new * k).clamp(r_prev - YAW_ACCEL_MAX * DT, r_prev + YAW_ACCEL_MAX * DT);
    let k = if v_new > 0.5 { r / v_new } else { st.kappa + (k - st.kappa).clamp(-0.05, 0.05) };
    // Exact arc for the step.
    let d = st.v * DT + 0.5 * a * DT * DT;
    let dh = k * d;
    let hm = st.h + dh / 2.0;
    let state = EgoState { x: st.x + d * hm.cos(), y: st.y + d * hm.sin(), h: wrap_angle(st.h + dh), v: v_new, a, kappa: k };
    let s_new = path.project([state.x, state.y], s - 1.0, s + 10.0).map_or(s + d, |p| p.0);
    (state, s_new)
}

fn smoothstep(x: f32) -> f32 {
    let x = x.clamp(0.0, 1.0);
    x * x * (3.0 - 2.0 * x)
}

/// The route shifted sideways around obstacles that intrude into the ego's
/// corridor by less than the lane allows (`lane_width`); the others stay in
/// the path and the ego stops behind them. `speed` sets the ramp length so the
/// lateral acceleration of the manoeuvre stays low.
pub fn nudged_route(route: &[P2], s_ego: f32, obstacles: &[Obb], lane_width: f32, speed: f32) -> Vec<P2> {
    let pts = geom::resample(route, 1.0);
    if pts.len() < 2 {
        return pts;
    }
    let arc = geom::arc_lengths(&pts);
    let hw = EGO_WIDTH_M / 2.0;
    let max_nudge = (lane_width - EGO_WIDTH_M) / 2.0 + 0.5;
    let ramp = (2.2 * speed).max(10.0);
    let mut bumps: Vec<(f32, f32, f32)> = vec![]; // (s_start, s_end, offset)
    for o in obstacles {
        let mut lo = f32::INFINITY;
        let mut hi = f32::NEG_INFINITY;
        let mut s_lo = f32::INFINITY;
        let mut s_hi = f32::NEG_INFINITY;
        for c in o.corners() {
            let Some(p) = geom::project(&pts, c) else { continue };
            lo = lo.min(p.lateral);
            hi = hi.max(p.lateral);
            s_lo = s_lo.min(p.s);
            s_hi = s_hi.max(p.s);
        }
        if s_hi < s_ego || s_lo > s_ego + 120.0 || hi < -(hw + NUDGE_CLEARANCE) || lo > hw + NUDGE_CLEARANCE {
            continue;
        }
        let centre = 0.5 * (lo + hi);
        let off = if centre < 0.0 { hi + NUDGE_CLEARANCE + hw } else { lo - NUDGE_CLEARANCE - hw };
        if off.abs() <= max_nudge {
            bumps.push((s_lo - 1.5, s_hi + 1.5, off));
        }
    }
    if bumps.is_empty() {
        return pts;
    }
    let offset_at = |s: f32| {
        let mut left: f32 = 0.0;
        let mut right: f32 = 0.0;
        for &(a, b, off) in &bumps {
            let w = if s < a { smoothstep(1.0 - (a - s) / ramp) } else if s > b { smoothstep(1.0 - (s - b) / ramp) } else { 1.0 };
            if off > 0.0 {
                left = left.max(off * w);
            } else {
                right = right.min(off * w);
            }
        }
        left + right
    };
    let n = pts.len();
    (0..n)
        .map(|i| {
            let t = geom::sub(pts[(i + 1).min(n - 1)], pts[i.saturating_sub(1)]);
            let l = geom::norm(t).max(1e-9);
            add(pts[i], scale([-t[1] / l, t[0] / l], offset_at(arc[i])))
        })
        .collect()
}
