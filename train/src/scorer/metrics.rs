//! The PDM sub-metrics of one scene, computed on the tracked 10 Hz ego states
//! (see `docs/SCORER.md` for every rule and how it differs from NAVSIM).

use super::tracker::{self, EgoSim, DT};
use crate::fmath::DetMath;
use crate::geom::{self, Obb, P2};
use crate::world::{Agent, AgentKind, AreaClass, Lane, Scene};
use diffrefiner::config::SIM_STATES;
use diffrefiner::Trajectory;
use serde::Serialize;
use std::f32::consts::FRAC_PI_2;

/// Speed below which the ego / an agent counts as stopped in collision typing (nuPlan).
pub const STOPPED_SPEED: f32 = 5e-2;
/// "Ahead" cone half-angle of TTC, and the "behind" threshold, radians (nuPlan: 30°, 150°).
const AHEAD_ANGLE: f32 = 30.0 * std::f32::consts::PI / 180.0;
const BEHIND_ANGLE: f32 = 150.0 * std::f32::consts::PI / 180.0;
/// TTC look-ahead offsets in 10 Hz steps (0, 0.3, 0.6, 0.9 s) and the speed below which TTC is skipped.
const TTC_STEPS: [usize; 4] = [0, 3, 6, 9];
const TTC_MIN_SPEED: f32 = 5e-3;
/// DDC: oncoming progress window (steps) and thresholds, metres.
const DDC_WINDOW: usize = 10;
const DDC_LIMITS: (f32, f32) = (2.0, 6.0);
/// EP: reference progress at or below which EP is 1, metres.
const EP_MIN_REFERENCE: f32 = 5.0;
/// LK: allowed centreline deviation (m) and how long it may be exceeded (steps: 2 s).
const LK_MAX_DEVIATION: f32 = 0.5;
const LK_MAX_STEPS: usize = 20;
/// HC limits (NAVSIM).
const HC_LON_ACCEL: (f32, f32) = (-4.05, 2.40);
const HC_LAT_ACCEL: f32 = 4.89;
const HC_JERK: f32 = 8.37;
const HC_LON_JERK: f32 = 4.13;
const HC_YAW_ACCEL: f32 = 1.93;
const HC_YAW_RATE: f32 = 0.95;
/// EC limits on RMS differences (NAVSIM v2).
const EC_ACCEL: f32 = 0.7;
const EC_JERK: f32 = 0.5;
const EC_YAW_RATE: f32 = 0.1;
const EC_YAW_ACCEL: f32 = 0.1;
/// Savitzky–Golay windows (samples) for smoothed values and for derivatives.
pub const SMOOTH_WINDOW: usize = 7;
pub const DERIV_WINDOW: usize = 15;
/// Steps between consecutive plans (0.5 s).
const EC_SHIFT: usize = 5;

/// Per-scene PDM sub-scores, each in [0, 1].
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Metrics {
    /// No at-fault collision.
    pub nc: f64,
    /// Drivable area compliance.
    pub dac: f64,
    /// Driving direction compliance.
    pub ddc: f64,
    /// Traffic light compliance.
    pub tlc: f64,
    /// Ego progress relative to the reference (expert).
    pub ep: f64,
    /// Time to collision within bound.
    pub ttc: f64,
    /// Lane keeping.
    pub lk: f64,
    /// History comfort.
    pub hc: f64,
    /// Extended (two-frame) comfort.
    pub ec: f64,
    /// Extended PDM score.
    pub epdms: f64,
}

/// Printed names of the sub-scores, in the order of [`Metrics::values`].
pub const METRIC_NAMES: [&str; 10] = [
    "NC", "DAC", "DDC", "TLC", "EP", "TTC", "LK", "HC", "EC", "EPDMS",
];

impl Metrics {
    /// Every sub-score zero (the start of a sum).
    pub const ZERO: Metrics = Metrics {
        nc: 0.0,
        dac: 0.0,
        ddc: 0.0,
        tlc: 0.0,
        ep: 0.0,
        ttc: 0.0,
        lk: 0.0,
        hc: 0.0,
        ec: 0.0,
        epdms: 0.0,
    };

    /// The sub-scores in [`METRIC_NAMES`] order.
    pub fn values(&self) -> [f64; 10] {
        [
            self.nc, self.dac, self.ddc, self.tlc, self.ep, self.ttc, self.lk, self.hc, self.ec,
            self.epdms,
        ]
    }

    fn values_mut(&mut self) -> [&mut f64; 10] {
        [
            &mut self.nc,
            &mut self.dac,
            &mut self.ddc,
            &mut self.tlc,
            &mut self.ep,
            &mut self.ttc,
            &mut self.lk,
            &mut self.hc,
            &mut self.ec,
            &mut self.epdms,
        ]
    }

    /// Means of `metrics`, accumulated in the given order (so sequential and
    /// parallel scoring give bit-identical means). All zeros when empty.
    pub fn mean(metrics: &[Metrics]) -> Metrics {
        let mut sum = Metrics::ZERO;
        for m in metrics {
            for (acc, v) in sum.values_mut().into_iter().zip(m.values()) {
                *acc += v;
            }
        }
        let n = metrics.len().max(1) as f64;
        for acc in sum.values_mut() {
            *acc /= n;
        }
        sum
    }
    /// Sub-scores with EPDMS = NC·DAC·DDC·TLC × (5·EP + 5·TTC + 2·LK + 2·HC + 2·EC) / 16 filled in.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        nc: f64,
        dac: f64,
        ddc: f64,
        tlc: f64,
        ep: f64,
        ttc: f64,
        lk: f64,
        hc: f64,
        ec: f64,
    ) -> Self {
        let epdms =
            nc * dac * ddc * tlc * (5.0 * ep + 5.0 * ttc + 2.0 * lk + 2.0 * hc + 2.0 * ec) / 16.0;
        Metrics {
            nc,
            dac,
            ddc,
            tlc,
            ep,
            ttc,
            lk,
            hc,
            ec,
            epdms,
        }
    }
}

/// Scores `plan` on `scene`. `next_plan` is the plan made 0.5 s later on
/// `scene.next_frame` (in that frame's ego coordinates); EC is 1 without it.
/// A non-finite plan scores 0 everywhere; a non-finite next plan gets EC 0.
pub fn score_plan(scene: &Scene, plan: &Trajectory, next_plan: Option<&Trajectory>) -> Metrics {
    if !plan.is_finite() {
        return Metrics::new(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
    }
    let states = tracker::track(scene, plan);
    let reference = tracker::track(scene, &scene.expert);
    let map = MapIndex::new(scene);
    let steps: Vec<StepInfo> = states.iter().map(|s| map.step_info(scene, s)).collect();

    let (nc, collided_at) = no_at_fault_collision(scene, &states, &steps);
    let dac = if steps.iter().all(|s| !s.off_road) {
        1.0
    } else {
        0.0
    };
    let ddc = driving_direction(&map, &states);
    let tlc = traffic_lights(scene, &steps);
    let ep = ego_progress(scene, &states, &reference);
    let ttc = time_to_collision(scene, &states, &steps, &collided_at);
    let lk = lane_keeping(&map, &states);
    let kin = Kinematics::of(&states);
    let hc = if kin.comfortable() { 1.0 } else { 0.0 };
    let ec = match (next_plan, scene.next_frame.as_deref()) {
        (Some(np), Some(_)) if !np.is_finite() => 0.0,
        (Some(np), Some(next)) => {
            extended_comfort(scene, &kin, &Kinematics::of(&tracker::track(next, np)))
        }
        _ => 1.0,
    };
    Metrics::new(nc, dac, ddc, tlc, ep, ttc, lk, hc, ec)
}

// ------------------------------------------------------------------ geometry

/// The ego box of a tracked state.
pub fn ego_box(scene: &Scene, s: &EgoSim) -> Obb {
    Obb {
        center: s.pos(),
        heading: s.heading,
        length: scene.ego.length,
        width: scene.ego.width,
    }
}

/// An agent's box at step `k` (its last state beyond its future).
pub fn agent_box(agent: &Agent, k: usize) -> Option<Obb> {
    let st = agent
        .states
        .get(k.min(agent.states.len().saturating_sub(1)))?;
    Some(Obb {
        center: [st.x, st.y],
        heading: st.heading,
        length: agent.length,
        width: agent.width,
    })
}

/// Proper or touching intersection of segments a–b and c–d.
fn segments_intersect(a: P2, b: P2, c: P2, d: P2) -> bool {
    let o = |p: P2, q: P2, r: P2| geom::cross(geom::sub(q, p), geom::sub(r, p));
    let (d1, d2, d3, d4) = (o(c, d, a), o(c, d, b), o(a, b, c), o(a, b, d));
    if d1 == 0.0 && d2 == 0.0 && d3 == 0.0 && d4 == 0.0 {
        // Collinear: overlap of the bounding boxes.
        let ((lo, hi), (lo2, hi2)) = (geom::bounds(&[a, b]), geom::bounds(&[c, d]));
        return lo[0] <= hi2[0] && lo2[0] <= hi[0] && lo[1] <= hi2[1] && lo2[1] <= hi[1];
    }
    let straddle = |u: f32, v: f32| (u <= 0.0 && v >= 0.0) || (u >= 0.0 && v <= 0.0);
    straddle(d1, d2) && straddle(d3, d4)
}

/// Whether an oriented box and a polygon (vertex ring) overlap.
pub fn box_overlaps_polygon(b: &Obb, poly: &[P2]) -> bool {
    let corners = b.corners();
    if corners.iter().any(|c| geom::point_in_polygon(poly, *c))
        || poly.iter().any(|p| b.contains(*p))
    {
        return true;
    }
    (0..4).any(|i| {
        let (a, c) = (corners[i], corners[(i + 1) % 4]);
        (0..poly.len()).any(|j| segments_intersect(a, c, poly[j], poly[(j + 1) % poly.len()]))
    })
}

/// Angle between the heading of `from` and the direction to `to`.
fn bearing(from: P2, heading: f32, to: P2) -> f32 {
    let d = geom::sub(to, from);
    geom::wrap_angle(d[1].datan2(d[0]) - heading).abs()
}

/// A polygon with its bounds, so most point tests end at the bounds check.
struct Poly<'a> {
    ring: std::borrow::Cow<'a, [P2]>,
    lo: P2,
    hi: P2,
}

impl<'a> Poly<'a> {
    fn new(ring: std::borrow::Cow<'a, [P2]>) -> Self {
        let (lo, hi) = geom::bounds(&ring);
        Poly { ring, lo, hi }
    }

    fn contains(&self, p: P2) -> bool {
        p[0] >= self.lo[0]
            && p[0] <= self.hi[0]
            && p[1] >= self.lo[1]
            && p[1] <= self.hi[1]
            && geom::point_in_polygon(&self.ring, p)
    }
}

/// Lanes as polygons, plus the drivable and intersection areas of a scene.
pub struct MapIndex<'a> {
    lanes: Vec<(&'a Lane, Poly<'a>)>,
    drivable: Vec<Poly<'a>>,
    intersections: Vec<Poly<'a>>,
}

/// What the ego box touches at one step.
#[derive(Debug, Clone, Copy)]
pub struct StepInfo {
    pub ego: Obb,
    /// Some corner is outside every drivable polygon.
    pub off_road: bool,
    /// Corners in more than one lane and no lane holds all four.
    pub multiple_lanes: bool,
    /// Centre in an intersection area or intersection lane.
    pub in_intersection: bool,
}

impl<'a> MapIndex<'a> {
    pub fn new(scene: &'a Scene) -> Self {
        let lanes = scene
            .map
            .lanes
            .iter()
            .filter(|l| l.centerline.len() >= 2)
            .map(|l| {
                let mut poly = geom::offset_polyline(&l.centerline, l.width / 2.0);
                poly.extend(
                    geom::offset_polyline(&l.centerline, -l.width / 2.0)
                        .into_iter()
                        .rev(),
                );
                (l, Poly::new(poly.into()))
            })
            .collect();
        let areas = |f: fn(AreaClass) -> bool| {
            scene
                .map
                .areas
                .iter()
                .filter(|a| f(a.class))
                .map(|a| Poly::new(a.polygon.as_slice().into()))
                .collect()
        };
        MapIndex {
            lanes,
            drivable: areas(AreaClass::drivable),
            intersections: areas(|c| c == AreaClass::Intersection),
        }
    }

    fn on_drivable(&self, p: P2) -> bool {
        self.drivable.iter().any(|poly| poly.contains(p))
    }

    /// Whether `p` is in an intersection (area or connector lane).
    pub fn in_intersection(&self, p: P2) -> bool {
        self.intersections.iter().any(|poly| poly.contains(p))
            || self
                .lanes
                .iter()
                .any(|(l, poly)| l.in_intersection && poly.contains(p))
    }

    /// Non-intersection lanes containing `p`, with whether each runs against `heading`.
    fn lanes_at(&self, p: P2, heading: f32) -> impl Iterator<Item = (&'a Lane, bool)> + '_ {
        self.lanes
            .iter()
            .filter(move |(l, poly)| !l.in_intersection && poly.contains(p))
            .filter_map(move |(l, _)| {
                let pr = geom::project(&l.centerline, p)?;
                Some((*l, geom::wrap_angle(pr.heading - heading).abs() > FRAC_PI_2))
            })
    }

    pub fn step_info(&self, scene: &Scene, s: &EgoSim) -> StepInfo {
        let ego = ego_box(scene, s);
        let corners = ego.corners();
        let off_road = corners.iter().any(|c| !self.on_drivable(*c));
        let lanes_touched = self
            .lanes
            .iter()
            .filter(|(_, poly)| corners.iter().any(|c| poly.contains(*c)))
            .count();
        let lane_holds_all = self
            .lanes
            .iter()
            .any(|(_, poly)| corners.iter().all(|c| poly.contains(*c)));
        StepInfo {
            ego,
            off_road,
            multiple_lanes: lanes_touched > 1 && !lane_holds_all,
            in_intersection: self.in_intersection(s.pos()),
        }
    }
}

// ------------------------------------------------------------------ NC

/// NC and, per agent, the step of its first collision with the ego.
pub fn no_at_fault_collision(
    scene: &Scene,
    states: &[EgoSim],
    steps: &[StepInfo],
) -> (f64, Vec<Option<usize>>) {
    let mut nc = 1.0f64;
    let mut collided_at = vec![None; scene.agents.len()];
    for (k, (st, info)) in states.iter().zip(steps).enumerate() {
        for (ai, agent) in scene.agents.iter().enumerate() {
            if collided_at[ai].is_some() {
                continue;
            }
            let Some(abox) = agent_box(agent, k) else {
                continue;
            };
            if !info.ego.intersects(&abox) {
                continue;
            }
            collided_at[ai] = Some(k);
            let agent_speed = agent.states[k.min(agent.states.len() - 1)].speed.abs();
            let at_fault = if st.speed < STOPPED_SPEED {
                false
            } else if agent_speed < STOPPED_SPEED {
                true
            } else if bearing(st.pos(), st.heading, abox.center) > BEHIND_ANGLE {
                false // rear-ended
            } else if front_hit(&info.ego, &abox) {
                true
            } else {
                info.multiple_lanes || info.off_road // lateral
            };
            if at_fault {
                nc = nc.min(if agent.kind == AgentKind::StaticObject {
                    0.5
                } else {
                    0.0
                });
            }
        }
    }
    (nc, collided_at)
}

/// Whether the ego's front bumper (front-left to front-right edge) touches `other`.
fn front_hit(ego: &Obb, other: &Obb) -> bool {
    let c = ego.corners();
    let (fl, fr) = (c[0], c[3]);
    let oc = other.corners();
    other.contains(fl)
        || other.contains(fr)
        || (0..4).any(|i| segments_intersect(fl, fr, oc[i], oc[(i + 1) % 4]))
}

// ------------------------------------------------------------------ DDC

/// Steps where the ego centre is in an oncoming lane (and in no lane of its
/// own direction, nor an intersection).
pub fn driving_direction(map: &MapIndex, states: &[EgoSim]) -> f64 {
    let progress: Vec<f32> = states
        .windows(2)
        .map(|w| {
            let p = w[1].pos();
            let (mut oncoming, mut same) = (false, false);
            for (_, against) in map.lanes_at(p, w[1].heading) {
                if against {
                    oncoming = true;
                } else {
                    same = true;
                }
            }
            if oncoming && !same && !map.in_intersection(p) {
                geom::dist(w[0].pos(), p)
            } else {
                0.0
            }
        })
        .collect();
    let worst = progress
        .windows(DDC_WINDOW.min(progress.len()).max(1))
        .map(|w| w.iter().sum::<f32>())
        .fold(0.0, f32::max);
    if worst < DDC_LIMITS.0 {
        1.0
    } else if worst < DDC_LIMITS.1 {
        0.5
    } else {
        0.0
    }
}

// ------------------------------------------------------------------ TLC

/// 0 when the ego box enters a stop polygon while its light is red (boxes
/// already over the polygon at t = 0 are not entering).
pub fn traffic_lights(scene: &Scene, steps: &[StepInfo]) -> f64 {
    for light in &scene.traffic_lights {
        if light.stop_polygon.len() < 3
            || steps
                .first()
                .is_some_and(|s| box_overlaps_polygon(&s.ego, &light.stop_polygon))
        {
            continue;
        }
        let entered = steps.iter().enumerate().skip(1).any(|(k, s)| {
            light.red.get(k).copied().unwrap_or(false)
                && box_overlaps_polygon(&s.ego, &light.stop_polygon)
        });
        if entered {
            return 0.0;
        }
    }
    1.0
}

// ------------------------------------------------------------------ EP

/// Route progress (≥ 0) of the tracked states.
pub fn route_progress(route: &[P2], states: &[EgoSim]) -> f32 {
    match (states.first(), states.last()) {
        (Some(a), Some(b)) => {
            match (geom::project(route, a.pos()), geom::project(route, b.pos())) {
                (Some(pa), Some(pb)) => (pb.s - pa.s).max(0.0),
                _ => 0.0,
            }
        }
        _ => 0.0,
    }
}

/// Progress ratio to the reference (the tracked expert).
pub fn ego_progress(scene: &Scene, states: &[EgoSim], reference: &[EgoSim]) -> f64 {
    let r = route_progress(&scene.route, reference);
    // NaN (a non-finite expert) counts as no reference.
    if r.is_nan() || r <= EP_MIN_REFERENCE {
        return 1.0;
    }
    (route_progress(&scene.route, states) as f64 / r as f64).clamp(0.0, 1.0)
}

// ------------------------------------------------------------------ TTC

/// 0 when the ego box, projected ahead at its current speed and heading,
/// meets an agent ahead of it (or not behind it while in an intersection,
/// off-road or straddling lanes). Agents already collided with are skipped.
pub fn time_to_collision(
    scene: &Scene,
    states: &[EgoSim],
    steps: &[StepInfo],
    collided_at: &[Option<usize>],
) -> f64 {
    for (k, (st, info)) in states.iter().zip(steps).enumerate() {
        if st.speed < TTC_MIN_SPEED {
            continue;
        }
        let exposed = info.in_intersection || info.off_road || info.multiple_lanes;
        let dir = [st.heading.dcos(), st.heading.dsin()];
        for dk in TTC_STEPS {
            let kf = k + dk;
            if kf >= SIM_STATES {
                break;
            }
            let projected = Obb {
                center: geom::add(st.pos(), geom::scale(dir, st.speed * dk as f32 * DT)),
                ..info.ego
            };
            for (ai, agent) in scene.agents.iter().enumerate() {
                if collided_at[ai].is_some_and(|c| c <= k) {
                    continue;
                }
                let Some(abox) = agent_box(agent, kf) else {
                    continue;
                };
                if !projected.intersects(&abox) {
                    continue;
                }
                // Judged from the projected ego, and never for an agent that
                // is behind the ego now: traffic closing in from behind is
                // not the ego's time-to-collision.
                let now_behind = agent_box(agent, k)
                    .is_some_and(|a| bearing(st.pos(), st.heading, a.center) > BEHIND_ANGLE);
                let b = bearing(projected.center, st.heading, abox.center);
                if !now_behind && (b < AHEAD_ANGLE || (exposed && b <= BEHIND_ANGLE)) {
                    return 0.0;
                }
            }
        }
    }
    1.0
}

// ------------------------------------------------------------------ LK

/// 0 when the centre stays > 0.5 m from the nearest same-direction lane
/// centreline for 2 s; steps in intersections reset the count.
pub fn lane_keeping(map: &MapIndex, states: &[EgoSim]) -> f64 {
    let mut run = 0usize;
    for st in states {
        let p = st.pos();
        if map.in_intersection(p) {
            run = 0;
            continue;
        }
        let deviation = map
            .lanes
            .iter()
            .filter(|(l, _)| !l.in_intersection)
            .filter_map(|(l, _)| geom::project(&l.centerline, p))
            .filter(|pr| geom::wrap_angle(pr.heading - st.heading).abs() <= FRAC_PI_2)
            .map(|pr| pr.distance)
            .fold(f32::INFINITY, f32::min);
        if deviation > LK_MAX_DEVIATION {
            run += 1;
            if run >= LK_MAX_STEPS {
                return 0.0;
            }
        } else {
            run = 0;
        }
    }
    1.0
}

// ------------------------------------------------------------------ comfort

/// Savitzky–Golay filter with a quadratic fit over `window` samples: the
/// smoothed value (`deriv = 0`) or first derivative (`deriv = 1`, per second
/// for sample spacing `dt`). Near the ends the window is shifted inside the
/// signal and the fit evaluated off-centre, like scipy's `mode="interp"`.
pub fn savgol(y: &[f32], window: usize, deriv: usize, dt: f32) -> Vec<f32> {
    let n = y.len();
    let w = window.min(n);
    if w < 3 {
        return if deriv == 0 { y.to_vec() } else { vec![0.0; n] };
    }
    let half = w / 2;
    (0..n)
        .map(|i| {
            let start = i.saturating_sub(half).min(n - w);
            // Normal equations of y ≈ c0 + c1·u + c2·u², u = j − i.
            let mut m = [[0.0f64; 3]; 3];
            let mut r = [0.0f64; 3];
            for (j, &yj) in y.iter().enumerate().skip(start).take(w) {
                let u = j as f64 - i as f64;
                let pw = [1.0, u, u * u];
                for a in 0..3 {
                    for b in 0..3 {
                        m[a][b] += pw[a] * pw[b];
                    }
                    r[a] += pw[a] * yj as f64;
                }
            }
            let c = solve3(m, r);
            if deriv == 0 {
                c[0] as f32
            } else {
                (c[1] / dt as f64) as f32
            }
        })
        .collect()
}

/// Solves a 3×3 linear system by Gaussian elimination with partial pivoting.
fn solve3(mut m: [[f64; 3]; 3], mut r: [f64; 3]) -> [f64; 3] {
    for col in 0..3 {
        let piv = (col..3)
            .max_by(|&a, &b| m[a][col].abs().total_cmp(&m[b][col].abs()))
            .unwrap_or(col);
        m.swap(col, piv);
        r.swap(col, piv);
        if m[col][col].abs() < 1e-12 {
            return [0.0; 3];
        }
        for row in col + 1..3 {
            let f = m[row][col] / m[col][col];
            let pivot_row = m[col];
            for (dst, src) in m[row].iter_mut().zip(pivot_row).skip(col) {
                *dst -= f * src;
            }
            r[row] -= f * r[col];
        }
    }
    let mut x = [0.0; 3];
    for row in (0..3).rev() {
        let s: f64 = (row + 1..3).map(|k| m[row][k] * x[k]).sum();
        x[row] = (r[row] - s) / m[row][row];
    }
    x
}

/// Filtered kinematic signals of a tracked trajectory, at 10 Hz.
#[derive(Debug, Clone)]
pub struct Kinematics {
    pub lon_accel: Vec<f32>,
    pub lat_accel: Vec<f32>,
    /// d|a|/dt.
    pub jerk: Vec<f32>,
    pub lon_jerk: Vec<f32>,
    pub yaw_rate: Vec<f32>,
    pub yaw_accel: Vec<f32>,
    /// Acceleration and jerk vectors in the plan's frame (for EC).
    pub accel_vec: Vec<P2>,
    pub jerk_vec: Vec<P2>,
}

impl Kinematics {
    pub fn of(states: &[EgoSim]) -> Self {
        let lon_raw: Vec<f32> = states.iter().map(|s| s.accel).collect();
        let lat_raw: Vec<f32> = states.iter().map(|s| s.speed * s.yaw_rate).collect();
        let yaw_raw: Vec<f32> = states.iter().map(|s| s.yaw_rate).collect();
        let mag_raw: Vec<f32> = lon_raw
            .iter()
            .zip(&lat_raw)
            .map(|(a, b)| a.dhypot(*b))
            .collect();
        let lon_accel = savgol(&lon_raw, SMOOTH_WINDOW, 0, DT);
        let lat_accel = savgol(&lat_raw, SMOOTH_WINDOW, 0, DT);
        let accel_vec: Vec<P2> = states
            .iter()
            .zip(lon_accel.iter().zip(&lat_accel))
            .map(|(s, (lo, la))| geom::rotate([*lo, *la], s.heading))
            .collect();
        let ax = savgol(
            &accel_vec.iter().map(|a| a[0]).collect::<Vec<_>>(),
            DERIV_WINDOW,
            1,
            DT,
        );
        let ay = savgol(
            &accel_vec.iter().map(|a| a[1]).collect::<Vec<_>>(),
            DERIV_WINDOW,
            1,
            DT,
        );
        Kinematics {
            jerk: savgol(&mag_raw, DERIV_WINDOW, 1, DT),
            lon_jerk: savgol(&lon_raw, DERIV_WINDOW, 1, DT),
            yaw_rate: savgol(&yaw_raw, SMOOTH_WINDOW, 0, DT),
            yaw_accel: savgol(&yaw_raw, DERIV_WINDOW, 1, DT),
            jerk_vec: ax.into_iter().zip(ay).map(|(x, y)| [x, y]).collect(),
            lon_accel,
            lat_accel,
            accel_vec,
        }
    }

    /// NAVSIM's history-comfort limits, all satisfied at every step.
    pub fn comfortable(&self) -> bool {
        let all = |v: &[f32], ok: &dyn Fn(f32) -> bool| v.iter().all(|x| ok(*x));
        all(&self.lon_accel, &|a| {
            a > HC_LON_ACCEL.0 && a < HC_LON_ACCEL.1
        }) && all(&self.lat_accel, &|a| a.abs() < HC_LAT_ACCEL)
            && all(&self.jerk, &|j| j.abs() < HC_JERK)
            && all(&self.lon_jerk, &|j| j.abs() < HC_LON_JERK)
            && all(&self.yaw_accel, &|a| a.abs() < HC_YAW_ACCEL)
            && all(&self.yaw_rate, &|r| r.abs() < HC_YAW_RATE)
    }
}

/// Two-frame comfort: the current plan's signals from 0.5 s on against the
/// next plan's from 0 s, vectors rotated into the next frame (whose pose in
/// the current frame is the expert's at 0.5 s, as `next_frame` is defined).
pub fn extended_comfort(scene: &Scene, cur: &Kinematics, next: &Kinematics) -> f64 {
    let h0 = scene.expert.poses[0].heading;
    let n = cur
        .accel_vec
        .len()
        .saturating_sub(EC_SHIFT)
        .min(next.accel_vec.len());
    if n == 0 {
        return 1.0;
    }
    let rms_vec = |a: &[P2], b: &[P2]| {
        let s: f32 = (0..n)
            .map(|i| geom::dist(geom::rotate(a[i + EC_SHIFT], -h0), b[i]).dpowi(2))
            .sum();
        (s / n as f32).sqrt()
    };
    let rms = |a: &[f32], b: &[f32]| {
        ((0..n)
            .map(|i| (a[i + EC_SHIFT] - b[i]).dpowi(2))
            .sum::<f32>()
            / n as f32)
            .sqrt()
    };
    let ok = rms_vec(&cur.accel_vec, &next.accel_vec) <= EC_ACCEL
        && rms_vec(&cur.jerk_vec, &next.jerk_vec) <= EC_JERK
        && rms(&cur.yaw_rate, &next.yaw_rate) <= EC_YAW_RATE
        && rms(&cur.yaw_accel, &next.yaw_accel) <= EC_YAW_ACCEL;
    if ok {
        1.0
    } else {
        0.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn savgol_is_exact_on_quadratics() {
        // y = 3 + 2t − 0.5t² sampled at 0.1 s: value and derivative 2 − t everywhere, edges included.
        let y: Vec<f32> = (0..41)
            .map(|k| {
                let t = k as f32 * 0.1;
                3.0 + 2.0 * t - 0.5 * t * t
            })
            .collect();
        let v = savgol(&y, DERIV_WINDOW, 0, 0.1);
        let d = savgol(&y, DERIV_WINDOW, 1, 0.1);
        for k in 0..41 {
            let t = k as f32 * 0.1;
            assert!((v[k] - y[k]).abs() < 1e-4, "value at {k}");
            assert!(
                (d[k] - (2.0 - t)).abs() < 1e-3,
                "derivative at {k}: {}",
                d[k]
            );
        }
    }

    #[test]
    fn savgol_smooths_noise() {
        let y: Vec<f32> = (0..41)
            .map(|k| if k % 2 == 0 { 1.0 } else { -1.0 })
            .collect();
        let v = savgol(&y, SMOOTH_WINDOW, 0, 0.1);
        assert!(v[10..30].iter().all(|x| x.abs() < 0.3), "{v:?}");
    }

    #[test]
    fn box_polygon_overlap() {
        let b = Obb {
            center: [0.0, 0.0],
            heading: 0.3,
            length: 4.0,
            width: 2.0,
        };
        let far = [[5.0, -1.0], [6.0, -1.0], [6.0, 1.0], [5.0, 1.0]];
        let thin = [[1.0, -10.0], [1.2, -10.0], [1.2, 10.0], [1.0, 10.0]]; // crosses, no vertex inside either
        assert!(!box_overlaps_polygon(&b, &far));
        assert!(box_overlaps_polygon(&b, &thin));
    }

    #[test]
    fn non_finite_plan_scores_zero() {
        let s = crate::world::fixtures::straight_road(1, 3.5, 8.0);
        let mut p = s.expert;
        p.poses[3].y = f32::NAN;
        assert_eq!(score_plan(&s, &p, None).epdms, 0.0);
    }
}
