//! The expert driver: tracks the route (nudged around parked cars that partly
//! block the lane) with a curvature controller on a kinematic bicycle, and
//! turns the longitudinal command of the simulation (IDM toward leaders, stop
//! lines, crossing pedestrians, curve speed) into an acceleration that stays
//! within the comfort limits of NAVSIM's history comfort (docs/SCORER.md, HC).

use super::roads::{self, World};
use super::sim::{Ego, Path, DT};
use crate::fmath::DetMath;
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
/// Time constant of the final approach to a standstill, s.
pub const STOP_TAU: f32 = 1.1;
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
    // Braking fades out as the speed drops (v' >= -v / STOP_TAU), so coming to
    // a standstill needs no jerk beyond |a| / STOP_TAU.
    let mut a = a_des.clamp(ACCEL_MIN, ACCEL_MAX).max(-st.v / STOP_TAU);
    a = st.a + (a - st.a).clamp(-JERK_MAX * DT, JERK_MAX * DT);
    if st.v + a * DT < 0.02 && a < 0.0 {
        a = -st.v / DT;
    }
    let v_new = st.v + a * DT;
    // Lateral: curvature feed-forward slightly ahead plus a pure-pursuit-like
    // feedback on lateral and heading error.
    let pos = [st.x, st.y];
    let (s, lat) = path
        .project(pos, s_prev - 2.0, s_prev + 15.0)
        .unwrap_or((s_prev, 0.0));
    let (_, h_ref) = path.at(s);
    let e_h = wrap_angle(st.h - h_ref);
    let look = (0.9 * st.v).max(5.0);
    let k_ff = path.kappa(s + 0.3 * st.v + 1.0);
    let mut k = k_ff - 2.0 * lat / (look * look) - 2.0 * e_h / look;
    k = k.clamp(-KAPPA_MAX, KAPPA_MAX);
    let v_eff = v_new.max(0.5);
    k = k.clamp(-YAW_RATE_MAX / v_eff, YAW_RATE_MAX / v_eff);
    k = k.clamp(
        -LAT_ACCEL_MAX / (v_eff * v_eff),
        LAT_ACCEL_MAX / (v_eff * v_eff),
    );
    // Yaw-acceleration limit on the realised yaw rate.
    let r_prev = st.v * st.kappa;
    let r = (v_new * k).clamp(r_prev - YAW_ACCEL_MAX * DT, r_prev + YAW_ACCEL_MAX * DT);
    let k = if v_new > 0.5 {
        r / v_new
    } else {
        st.kappa + (k - st.kappa).clamp(-0.05, 0.05)
    };
    // Exact arc for the step.
    let d = st.v * DT + 0.5 * a * DT * DT;
    let dh = k * d;
    let hm = st.h + dh / 2.0;
    let state = EgoState {
        x: st.x + d * hm.dcos(),
        y: st.y + d * hm.dsin(),
        h: wrap_angle(st.h + dh),
        v: v_new,
        a,
        kappa: k,
    };
    let s_new = path
        .project([state.x, state.y], s - 1.0, s + 10.0)
        .map_or(s + d, |p| p.0);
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
pub fn nudged_route(
    route: &[P2],
    s_ego: f32,
    obstacles: &[Obb],
    lane_width: f32,
    speed: f32,
) -> Vec<P2> {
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
            let Some(p) = geom::project(&pts, c) else {
                continue;
            };
            lo = lo.min(p.lateral);
            hi = hi.max(p.lateral);
            s_lo = s_lo.min(p.s);
            s_hi = s_hi.max(p.s);
        }
        if s_hi < s_ego
            || s_lo > s_ego + 120.0
            || hi < -(hw + NUDGE_CLEARANCE)
            || lo > hw + NUDGE_CLEARANCE
        {
            continue;
        }
        let centre = 0.5 * (lo + hi);
        let off = if centre < 0.0 {
            hi + NUDGE_CLEARANCE + hw
        } else {
            lo - NUDGE_CLEARANCE - hw
        };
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
            let w = if s < a {
                smoothstep(1.0 - (a - s) / ramp)
            } else if s > b {
                smoothstep(1.0 - (s - b) / ramp)
            } else {
                1.0
            };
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

/// The ego at arc length `s0` of the route through `lanes`, offset by
/// `lateral` (left) and `dh` (heading), driving at `v`; it tracks the route
/// nudged around `obstacles`.
pub fn start(
    world: &World,
    lanes: &[u32],
    s0: f32,
    lateral: f32,
    dh: f32,
    v: f32,
    obstacles: &[Obb],
) -> Ego {
    let route = roads::chain(world, lanes);
    let lane_w = world.lane(lanes[0]).width;
    let nudged = nudged_route(&route, s0, obstacles, lane_w, world.speed_limit);
    let path = Path::new(&nudged, world.speed_limit, world, lanes);
    let (p, h) = Path::new(&route, world.speed_limit, world, lanes).at(s0);
    let pos = add(p, scale([-h.dsin(), h.dcos()], lateral));
    let s = path.project(pos, s0 - 5.0, s0 + 5.0).map_or(s0, |q| q.0);
    let state = EgoState {
        x: pos[0],
        y: pos[1],
        h: h + dh,
        v,
        a: 0.0,
        kappa: path.kappa(s),
    };
    Ego {
        state,
        path,
        s,
        committed: false,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geom::{point_in_polygon, project};
    use crate::world::roads::{self, JunctionKind, JunctionSpec, Section};
    use crate::world::scene::{AgentKind, AreaClass};
    use crate::world::sim::{simulate_steps, Actor, Pedestrian, SimAgent};
    use diffrefiner::config::EGO_LENGTH_M;
    use diffrefiner::Command;

    fn section(n: usize, width: f32) -> Section {
        Section {
            n_fwd: n,
            n_bwd: n,
            width,
            walk_w: 2.5,
            park_fwd: false,
            park_bwd: false,
            restricted_fwd: 0.0,
            restricted_bwd: 0.0,
            tram: false,
        }
    }

    fn ego_box(e: &EgoState) -> Obb {
        Obb {
            center: [e.x, e.y],
            heading: e.h,
            length: EGO_LENGTH_M,
            width: EGO_WIDTH_M,
        }
    }

    fn still(kind: AgentKind, obb: Obb) -> SimAgent {
        SimAgent {
            kind,
            length: obb.length,
            width: obb.width,
            actor: Actor::Still(obb),
        }
    }

    #[test]
    fn stops_behind_a_stopped_car_without_touching_it() {
        let world = roads::straight(section(1, 3.5), 12.0, None);
        let lane = world.ego_routes[0].0.clone();
        let (p, h) = geom::point_at(&world.lane(lane[0]).centerline, roads::BACK_M + 40.0).unwrap();
        let car = Obb {
            center: p,
            heading: h,
            length: 4.5,
            width: 1.9,
        };
        let ego = start(&world, &lane, roads::BACK_M, 0.0, 0.0, 10.0, &[car]);
        let trace = simulate_steps(&world, ego, vec![still(AgentKind::Vehicle, car)], 120);
        assert!(trace.ego.iter().all(|e| !ego_box(e).intersects(&car)));
        let last = trace.ego.last().unwrap();
        assert!(last.v < 0.2, "still moving at {}", last.v);
        let gap = (p[0] - car.length / 2.0) - (last.x + EGO_LENGTH_M / 2.0);
        assert!((0.5..6.0).contains(&gap), "stopped {gap} m behind");
    }

    #[test]
    fn stops_for_a_pedestrian_on_the_crosswalk_then_goes() {
        // Two lanes each way: the pedestrian needs ~5 s to clear the ego's lane.
        let world = roads::straight(section(2, 3.5), 12.0, Some(35.0));
        let lane = world.ego_routes[0].0.clone();
        let cw = world.crosswalks[0].clone();
        let lane_y = world.lane(lane[0]).centerline[0][1];
        let ego = start(&world, &lane, roads::BACK_M, 0.0, 0.0, 8.0, &[]);
        // A slow pedestrian already on the crosswalk, walking right, 1.5 m left of the ego's lane centre.
        let s_in = cw.b[1] - (lane_y + 1.5);
        let ped = Pedestrian {
            line: vec![cw.b, cw.a],
            s: s_in,
            speed: 0.4,
            t_start: 0.0,
            crosswalk: Some(0),
            started: true,
        };
        let agents = vec![SimAgent {
            kind: AgentKind::Pedestrian,
            length: 0.6,
            width: 0.6,
            actor: Actor::Pedestrian(ped),
        }];
        let trace = simulate_steps(&world, ego, agents, 200);
        let crosswalk = world
            .areas
            .iter()
            .find(|a| a.class == AreaClass::Crosswalk)
            .unwrap();
        let mut stopped = false;
        for (e, p) in trace.ego.iter().zip(trace.agents[0].iter()) {
            let b = ego_box(e);
            assert!(!b.intersects(&Obb {
                center: [p.x, p.y],
                heading: p.heading,
                length: 0.6,
                width: 0.6
            }));
            // While the pedestrian is within about a metre of the ego's sides, the ego stays off the crosswalk.
            if (p.y - lane_y).abs() < EGO_WIDTH_M / 2.0 + 1.0 && p.speed > 0.0 {
                assert!(
                    b.corners()
                        .iter()
                        .all(|c| !point_in_polygon(&crosswalk.polygon, *c)),
                    "on the crosswalk at x={}",
                    e.x
                );
            }
            stopped |= e.v < 0.1;
        }
        assert!(stopped, "never stopped");
        assert!(
            trace.ego.last().unwrap().v > 2.0,
            "did not go on after the pedestrian crossed"
        );
        assert!(trace.ego.last().unwrap().x > cw.a[0] + 5.0);
    }

    #[test]
    fn pedestrian_waits_for_a_car_that_cannot_stop() {
        let world = roads::straight(section(1, 3.5), 14.0, Some(20.0));
        let lane = world.ego_routes[0].0.clone();
        let cw = world.crosswalks[0].clone();
        let ego = start(&world, &lane, roads::BACK_M, 0.0, 0.0, 12.0, &[]);
        let ped = Pedestrian {
            line: vec![cw.a, cw.b],
            s: 0.0,
            speed: 1.2,
            t_start: 0.0,
            crosswalk: Some(0),
            started: false,
        };
        let agents = vec![SimAgent {
            kind: AgentKind::Pedestrian,
            length: 0.6,
            width: 0.6,
            actor: Actor::Pedestrian(ped),
        }];
        let trace = simulate_steps(&world, ego, agents, 60);
        // The pedestrian starts only once the ego's rear has passed the crosswalk, and the ego never brakes hard.
        let first_move = trace.agents[0]
            .iter()
            .position(|p| p.speed > 0.0)
            .expect("pedestrian never crossed");
        assert!(trace.ego[first_move].x - EGO_LENGTH_M / 2.0 > cw.a[0] + 1.5);
        assert!(trace.ego.iter().all(|e| e.a > -1.0));
    }

    #[test]
    fn follows_a_curve_within_half_a_metre() {
        for (radius, angle) in [(35.0, 1.3), (80.0, -1.0), (250.0, 0.5)] {
            let world = roads::curve(section(2, 3.4), 14.0, 5.0, radius, angle);
            let lanes = world.ego_routes[0].0.clone();
            let centre = world.lane(lanes[0]).centerline.clone();
            let ego = start(&world, &lanes, roads::BACK_M, 0.0, 0.0, 12.0, &[]);
            // Enter at most as fast as the curve allows (the generator caps the same way).
            let ego = Ego {
                state: EgoState {
                    v: ego.state.v.min(ego.path.vcap(ego.s)),
                    ..ego.state
                },
                ..ego
            };
            let trace = simulate_steps(&world, ego, vec![], 80);
            for e in &trace.ego {
                let d = project(&centre, [e.x, e.y]).unwrap().distance;
                assert!(d < 0.5, "R={radius}: {d} m off the centreline");
                assert!(
                    e.v * e.v * e.kappa.abs() < 2.3,
                    "R={radius}: lateral accel {}",
                    e.v * e.v * e.kappa
                );
            }
            let turned = geom::wrap_angle(trace.ego.last().unwrap().h);
            assert!(
                turned * angle > 0.0,
                "R={radius}: heading {turned} for a bend of {angle}"
            );
        }
    }

    #[test]
    fn turns_at_the_junction_as_commanded() {
        let spec = JunctionSpec {
            kind: JunctionKind::FourWay,
            main: section(2, 3.5),
            cross: section(1, 3.2),
            box_dist: 15.0,
            margin: 5.0,
            speed_limit: 11.0,
            main_major: true,
            signals: None,
        };
        let world = roads::junction(&spec);
        let j = world.junction.clone().unwrap();
        for (cmd, heading) in [
            (Command::Left, std::f32::consts::FRAC_PI_2),
            (Command::Straight, 0.0),
            (Command::Right, -std::f32::consts::FRAC_PI_2),
        ] {
            let (lanes, _) = world
                .ego_routes
                .iter()
                .find(|r| r.1 == cmd)
                .unwrap()
                .clone();
            let ego = start(&world, &lanes, roads::BACK_M, 0.0, 0.0, 7.0, &[]);
            let trace = simulate_steps(&world, ego, vec![], 100);
            let last = trace.ego.last().unwrap();
            assert!(
                geom::wrap_angle(last.h - heading).abs() < 0.15,
                "{cmd:?}: heading {}",
                last.h
            );
            let rel = geom::sub([last.x, last.y], j.center);
            match cmd {
                Command::Left => assert!(rel[1] > j.half[1], "{cmd:?} ended at {rel:?}"),
                Command::Right => assert!(rel[1] < -j.half[1], "{cmd:?} ended at {rel:?}"),
                _ => assert!(
                    rel[0] > j.half[0] && rel[1].abs() < 8.0,
                    "{cmd:?} ended at {rel:?}"
                ),
            }
            // On the exit lane's centreline by the end.
            let exit = world.lane(lanes[2]).centerline.clone();
            let d = project(&exit, [last.x, last.y]).unwrap().distance;
            assert!(d < 0.5, "{cmd:?}: {d} m off the exit lane");
        }
    }

    #[test]
    fn waits_at_a_red_light_and_goes_on_green() {
        // Main road red for the first 9 s (cycle 30 s, t = 0 is 21 s into it).
        let plan = roads::SignalPlan {
            green_main: 10.0,
            green_cross: 8.0,
            offset: 21.0,
        };
        assert_eq!(plan.aspect(true, 0.0), roads::Aspect::Red);
        assert_eq!(plan.aspect(false, 0.0), roads::Aspect::Green);
        assert_eq!(plan.aspect(false, 4.5), roads::Aspect::Amber);
        assert_eq!(plan.aspect(false, 8.5), roads::Aspect::Red);
        assert_eq!(plan.aspect(true, 9.1), roads::Aspect::Green);
        let spec = JunctionSpec {
            kind: JunctionKind::FourWay,
            main: section(1, 3.5),
            cross: section(1, 3.5),
            box_dist: 30.0,
            margin: 4.0,
            speed_limit: 11.0,
            main_major: true,
            signals: Some(plan),
        };
        let world = roads::junction(&spec);
        let j = world.junction.clone().unwrap();
        let stop_x = j.center[0] - j.half[0] - roads::STOP_LINE_DIST;
        let (lanes, _) = world
            .ego_routes
            .iter()
            .find(|r| r.1 == Command::Straight)
            .unwrap()
            .clone();
        let ego = start(&world, &lanes, roads::BACK_M, 0.0, 0.0, 9.0, &[]);
        let trace = simulate_steps(&world, ego, vec![], 180);
        for (k, e) in trace.ego.iter().enumerate() {
            if k < 90 {
                assert!(
                    e.x + EGO_LENGTH_M / 2.0 < stop_x,
                    "past the stop line at red (step {k})"
                );
            }
        }
        assert!(trace.ego[88].v < 0.1, "not stopped at red");
        assert!(
            trace.ego.last().unwrap().x > j.center[0] + j.half[0],
            "did not go on green"
        );
    }

    #[test]
    fn nudges_around_a_parked_car_that_sticks_into_the_lane() {
        let world = roads::straight(section(2, 3.5), 12.0, None);
        let lanes = world.ego_routes[0].0.clone();
        let lane_y = world.lane(lanes[0]).centerline[0][1];
        // The car sticks 0.7 m over the kerb into the ego lane.
        let car = Obb {
            center: [40.0, lane_y - 1.75 - 0.95 + 0.7],
            heading: 0.0,
            length: 4.6,
            width: 1.9,
        };
        let ego = start(&world, &lanes, roads::BACK_M, 0.0, 0.0, 9.0, &[car]);
        let trace = simulate_steps(&world, ego, vec![still(AgentKind::Vehicle, car)], 80);
        let mut max_y: f32 = 0.0;
        for e in &trace.ego {
            assert!(!ego_box(e).intersects(&car));
            max_y = max_y.max(e.y - lane_y);
            // Stays near its lane: its box crosses the lane line by at most ~0.6 m.
            assert!(
                e.y - lane_y < 1.75 - EGO_WIDTH_M / 2.0 + 0.65,
                "y offset {}",
                e.y - lane_y
            );
        }
        assert!(max_y > 0.3, "did not move over ({max_y})");
        let last = trace.ego.last().unwrap();
        assert!(
            last.x > 50.0 && last.v > 7.0,
            "did not pass: x={} v={}",
            last.x,
            last.v
        );
        assert!(
            (last.y - lane_y).abs() < 0.3,
            "did not return to its lane: y={}",
            last.y - lane_y
        );
    }
}
