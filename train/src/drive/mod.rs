//! `drive`: closed-loop driving of routes through generated towns with
//! reactive traffic, Bench2Drive-style metrics (docs/CLOSED_LOOP.md).

/// The ego vehicle and its LQR tracker: the scorer's (open loop tracks plans alike).
pub use crate::scorer::ego;
pub mod metrics;
pub mod pictures;
pub mod planner;
pub mod town;
pub mod traffic;

#[cfg(test)]
mod tests;

use crate::geom::{self, Obb, P2};
use crate::scorer::planners as baselines;
use crate::world::roads::{self, Aspect};
use crate::world::sim::Path;
use crate::world::{
    self as w, Agent, AgentKind, AgentState, Area, Frame, Lane, Map, Marking, Scene, TrafficLight,
};
use clap::{Parser, ValueEnum};
use diffrefiner::config::{EGO_LENGTH_M, EGO_WIDTH_M, SIM_STATES};
use diffrefiner::types::SIGNAL_MAX_DISTANCE_M;
use diffrefiner::{EgoStatus, Signal, SignalState, Trajectory};
use ego::{Bicycle, Tracker};
use metrics::{End, Infraction, RouteResult};
use planner::{FfiPlanner, Weights};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use std::collections::{BTreeMap, BTreeSet};
use std::path::PathBuf;
use town::{Route, Town};
use traffic::{Mover, Traffic};

/// The planners `drive` can run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum PlannerKind {
    Expert,
    Cv,
    CvStop,
    Model,
}

/// A switch.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum OnOff {
    On,
    Off,
}

#[derive(Debug, Clone, Parser)]
pub struct DriveArgs {
    #[arg(long, value_enum, default_value = "expert")]
    pub planner: PlannerKind,
    /// Number of routes.
    #[arg(long, default_value_t = 100)]
    pub routes: u64,
    /// Run seed: route i is generated from (seed, i).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Replanning rate, Hz (2 or 10).
    #[arg(long, default_value_t = 2)]
    pub hz: u32,
    /// Weight blob of the model planner (int8, f32 or f16).
    #[arg(long, default_value = "weights/diffrefiner-int8.bin")]
    pub weights: PathBuf,
    /// DDIM steps of the model planner.
    #[arg(long, default_value_t = 1)]
    pub steps: u32,
    /// The model planner's runtime safety filter (`dr_plan_options.safety_filter`,
    /// docs/RUNTIME.md "Safety filter").
    #[arg(long, value_enum, default_value = "off")]
    pub safety_filter: OnOff,
    /// One JSON line per route.
    #[arg(long)]
    pub per_route: Option<PathBuf>,
    /// Print one JSON object (deterministic: no wall-clock figures).
    #[arg(long)]
    pub json: bool,
    /// With --json: add the (non-deterministic) planner time as `timing`.
    #[arg(long)]
    pub timing: bool,
    /// No progress bar.
    #[arg(long)]
    pub quiet: bool,
    /// Cap the route lengths (metres; smoke tests): the routes are the
    /// same towns and starts, cut shorter.
    #[arg(long)]
    pub max_route_m: Option<f32>,
    /// Drive only these route indices (debugging; comma-separated).
    #[arg(long, value_delimiter = ',')]
    pub only: Vec<u64>,
    /// Write pictures of each route into this directory (created if
    /// missing): `route-<index>.gif`, the BEV around the ego every 0.5 s of
    /// sim time, and `route-<index>.png`, the route's map and timeline
    /// (docs/CLOSED_LOOP.md "Pictures"). The driving is unchanged.
    #[arg(long)]
    pub gif: Option<PathBuf>,
    /// Width of the GIF's view in pixels (100 m across; a status bar below).
    #[arg(long, default_value_t = 400)]
    pub gif_px: u32,
}

/// Corridor around the route inside which progress counts, metres.
pub const CORRIDOR_M: f32 = 4.0;
/// Route deviation that ends a route, metres.
pub const DEVIATION_M: f32 = 30.0;
/// No progress for this long ends a route as blocked, seconds.
pub const BLOCKED_S: f32 = 60.0;
/// Standing still inside a junction box this long is blocking it, seconds.
pub const JUNCTION_BLOCK_S: f32 = 20.0;
/// Timeout: this much time plus the route driven at `TIMEOUT_SPEED`.
pub const TIMEOUT_BASE_S: f32 = 60.0;
pub const TIMEOUT_SPEED: f32 = 3.0;
/// Where the ego starts on its route (its box inside the road), metres.
pub const START_S: f32 = 6.0;
/// Its initial speed, m/s: rolling, so that constant velocity is a baseline that moves.
pub const START_SPEED: f32 = 5.0;
/// Radius of the map and agents put into the planner's scene, metres.
const SCENE_RADIUS: f32 = 90.0;

/// Drivable areas with their bounding boxes (for the road-layout check).
struct Drivable {
    areas: Vec<(P2, P2, Vec<P2>)>,
}

impl Drivable {
    fn new(town: &Town) -> Self {
        Drivable {
            areas: town
                .world
                .areas
                .iter()
                .filter(|a| a.class.drivable())
                .map(|a| {
                    let (lo, hi) = geom::bounds(&a.polygon);
                    (lo, hi, a.polygon.clone())
                })
                .collect(),
        }
    }

    fn contains(&self, p: P2) -> bool {
        self.areas.iter().any(|(lo, hi, poly)| {
            p[0] >= lo[0] - 0.01
                && p[0] <= hi[0] + 0.01
                && p[1] >= lo[1] - 0.01
                && p[1] <= hi[1] + 0.01
                && geom::point_in_polygon(poly, p)
        })
    }
}

fn near(lo: P2, hi: P2, c: P2, r: f32) -> bool {
    lo[0] <= c[0] + r && hi[0] >= c[0] - r && lo[1] <= c[1] + r && hi[1] >= c[1] - r
}

/// The planner's view at one instant: the scene in the ego frame (map and
/// agents near the ego, traffic lights, the route), from which the sensor
/// raster is rendered, as for the trainer's scenes.
#[allow(clippy::too_many_arguments)]
fn scene_at(
    town: &Town,
    traffic: &Traffic,
    ego: &Bicycle,
    route: &Route,
    s: f32,
    t: f32,
    status: &EgoStatus,
) -> Scene {
    let c = ego.pos();
    let tf = Frame {
        origin: c,
        heading: ego.h,
    };
    let wd = &town.world;
    let r = SCENE_RADIUS;
    let close = |l: &[P2]| {
        let (lo, hi) = geom::bounds(l);
        near(lo, hi, c, r)
    };
    let lanes = wd
        .lanes
        .iter()
        .filter(|l| close(&l.centerline))
        .map(|l| Lane {
            centerline: tf.line(&l.centerline),
            ..l.clone()
        })
        .collect();
    let areas = wd
        .areas
        .iter()
        .filter(|a| close(&a.polygon))
        .map(|a| Area {
            class: a.class,
            polygon: tf.line(&a.polygon),
        })
        .collect();
    let markings = wd
        .markings
        .iter()
        .filter(|m| close(&m.points))
        .map(|m| Marking {
            points: tf.line(&m.points),
            ..m.clone()
        })
        .collect();
    let mut agents = vec![];
    let objs = traffic.objects(&traffic::ego_obb(ego.x, ego.y, ego.h), ego.v);
    let n_cars = traffic.cars.len();
    for (i, o) in objs.iter().enumerate().skip(1) {
        if geom::dist(o.obb.center, c) > r {
            continue;
        }
        let kind = if i > n_cars && i <= n_cars + traffic.peds.len() {
            AgentKind::Pedestrian
        } else {
            AgentKind::Vehicle
        };
        let states = (0..SIM_STATES)
            .map(|k| {
                let dt = k as f32 * ego::DT;
                let p = tf.point(geom::add(o.obb.center, geom::scale(o.vel, dt)));
                AgentState {
                    x: p[0],
                    y: p[1],
                    heading: geom::wrap_angle(o.obb.heading - ego.h),
                    speed: o.speed,
                }
            })
            .collect();
        agents.push(Agent {
            id: i as u32,
            kind,
            length: o.obb.length,
            width: o.obb.width,
            states,
        });
    }
    let mut traffic_lights = vec![];
    for j in &town.junctions {
        if j.signals.is_none() || geom::dist(j.center, c) > r + 30.0 {
            continue;
        }
        for (ai, arm) in j.arms.iter().enumerate() {
            for &l in &arm.incoming {
                traffic_lights.push(TrafficLight {
                    lane_id: l,
                    stop_polygon: tf.line(&j.stop_polygon(wd.lane(l))),
                    red: (0..SIM_STATES)
                        .map(|k| j.aspect(ai, t + k as f32 * ego::DT) == Some(Aspect::Red))
                        .collect(),
                });
            }
        }
    }
    let route_local = roads::sub_line(&route.line, (s - 30.0).max(0.0), s + 120.0, 1.0);
    Scene {
        format_version: w::SCENE_FORMAT_VERSION,
        name: "drive".into(),
        ego: w::EgoState {
            velocity: status.velocity,
            acceleration: status.acceleration,
            length: EGO_LENGTH_M,
            width: EGO_WIDTH_M,
            signal: status.signal,
        },
        command: status.command,
        map: Map {
            lanes,
            areas,
            markings,
        },
        agents,
        traffic_lights,
        route: tf.line(&route_local),
        expert: Trajectory::default(),
        next_frame: None,
    }
}

/// The signal input for the ego at route arc length `s` (box centre): the
/// aspect of its next signalised junction and the distance to its stop
/// line while that line is ahead of the front bumper (as the world's
/// scenes give it).
fn signal_input(town: &Town, mover: &Mover, t: f32) -> Signal {
    for p in mover.passes.iter().skip(mover.next) {
        let j = &town.junctions[p.junction];
        let d = p.pass.s_in - roads::STOP_LINE_DIST - mover.s;
        if d > SIGNAL_MAX_DISTANCE_M {
            break;
        }
        if d <= EGO_LENGTH_M / 2.0 {
            continue;
        }
        if let Some(a) = j.aspect(p.pass.arm, t) {
            return Signal {
                state: match a {
                    Aspect::Red => SignalState::Red,
                    Aspect::Amber => SignalState::Amber,
                    Aspect::Green => SignalState::Green,
                },
                stop_distance_m: d,
            };
        }
        break;
    }
    Signal::default()
}

/// The objects in contact with the ego, keyed by who they are: a contact is
/// one collision however many ticks it lasts (CARLA counts a collision
/// event, not its duration); touching the same object again after a tick
/// apart is a new one.
#[derive(Default)]
struct Contacts(BTreeSet<(u8, u64)>);

impl Contacts {
    /// This tick's contacts (`(key, item)`); returns the items whose key was
    /// not in contact on the previous tick.
    fn update<T>(&mut self, now: impl Iterator<Item = ((u8, u64), T)>) -> Vec<T> {
        let mut keys = BTreeSet::new();
        let mut fresh = vec![];
        for (k, item) in now {
            if !self.0.contains(&k) && keys.insert(k) {
                fresh.push(item);
            }
            keys.insert(k);
        }
        self.0 = keys;
        fresh
    }
}

/// Drives route `index` of run seed `seed` with `kind`.
pub fn run_route(
    seed: u64,
    index: u64,
    kind: PlannerKind,
    hz: u32,
    max_route_m: Option<f32>,
    model: Option<&mut FfiPlanner>,
    film: Option<&mut pictures::Film>,
) -> RouteResult {
    let rseed = town::route_seed(seed, index);
    let (town, mut route) = town::town_and_route(rseed);
    if let Some(m) = max_route_m.filter(|&m| m < route.length) {
        route.length = m.max(20.0);
        route.line = roads::sub_line(&route.line, 0.0, route.length, 1.0);
    }
    let mut model = model;
    let mut film = film;
    let wd = &town.world;
    let path = Path::new(&route.line, wd.speed_limit, wd, &route.lanes);
    let passes = traffic::passes(&town, &path, &route.lanes);
    let (p0, h0) = path.at(START_S);
    let mut ego = Bicycle {
        x: p0[0],
        y: p0[1],
        h: h0,
        v: START_SPEED,
        ..Default::default()
    };
    let mut mover = Mover {
        path,
        passes,
        s: START_S,
        v: START_SPEED,
        length: EGO_LENGTH_M,
        committed: false,
        next: 0,
        forced: false,
        waited: 0.0,
    };
    let mut trf = Traffic::new(
        &town,
        traffic::ego_obb(ego.x, ego.y, ego.h),
        ChaCha8Rng::seed_from_u64(rseed ^ 0x7af1c),
    );
    let drivable = Drivable::new(&town);
    let mut tracker = Tracker::new();
    let period = (10 / hz.clamp(1, 10)) as usize;
    let timeout = TIMEOUT_BASE_S + route.length / TIMEOUT_SPEED;
    let mut counts: BTreeMap<&'static str, u32> =
        Infraction::ALL.iter().map(|i| (i.name(), 0)).collect();
    // This step's infractions (counted, and drawn with --gif).
    let mut fresh_inf: Vec<Infraction> = vec![];
    let mut s_max = START_S;
    let mut s_ref = START_S;
    let mut last_progress_t = 0.0f32;
    let mut s_progress = START_S;
    let mut contacts = Contacts::default();
    let mut off_road = false;
    let mut still_in_box = 0.0f32;
    let mut box_flagged = false;
    let mut gate = traffic::EgoGate::default();
    let (mut dist, mut plans, mut fallbacks, mut plan_secs) = (0.0f32, 0u32, 0u32, 0.0f64);
    let (mut jerk, mut lat): (Vec<f32>, Vec<f32>) = (vec![], vec![]);
    let mut prev_a = 0.0f32;
    let mut tick = 0usize;
    // Diagnostics: DRIVE_TRACE=1 prints who waits for whom when a route
    // ends blocked (stderr; the results are unchanged).
    let trace_on = std::env::var_os("DRIVE_TRACE").is_some();
    let end = loop {
        let t = tick as f32 * ego::DT;
        // Progress along the route (only inside the corridor).
        let pr = town::project_window(&route.line, ego.pos(), s_ref - 10.0, s_ref + 30.0)
            .or_else(|| geom::project(&route.line, ego.pos()).map(|p| (p.s, p.lateral)));
        let (s, lat_err) = pr.unwrap_or((s_ref, f32::INFINITY));
        if lat_err.abs() > DEVIATION_M {
            break End::RouteDeviation;
        }
        s_ref = s;
        if lat_err.abs() < CORRIDOR_M && s > s_max {
            s_max = s;
        }
        // Progress: half a metre beyond where it was last seen progressing.
        if s_max > s_progress + 0.5 {
            s_progress = s_max;
            last_progress_t = t;
        }
        if s_max >= route.length - 1.0 {
            break End::Completed;
        }
        if t - last_progress_t > BLOCKED_S {
            if trace_on {
                eprintln!(
                    "route {index} blocked at t {t:.1} s {s:.0}/{:.0}\n{}",
                    route.length,
                    traffic::trace(
                        &town,
                        t,
                        &trf,
                        &mover,
                        &traffic::ego_obb(ego.x, ego.y, ego.h),
                        &gate
                    )
                );
            }
            break End::Blocked;
        }
        if t > timeout {
            break End::Timeout;
        }
        let front_prev = mover.s + EGO_LENGTH_M / 2.0;
        mover.s = s;
        mover.v = ego.v;
        // Replan.
        if tick.is_multiple_of(period) {
            let command = route.command(s);
            let status = EgoStatus {
                velocity: [ego.v, 0.0],
                acceleration: [ego.a, ego.v * ego.v * ego.kappa()],
                command,
                signal: signal_input(&town, &mover, t),
            };
            let started = std::time::Instant::now();
            let mut model_out = None;
            let plan = match kind {
                PlannerKind::Expert => {
                    let objs = trf.objects(&traffic::ego_obb(ego.x, ego.y, ego.h), ego.v);
                    let st = w::expert::EgoState {
                        x: ego.x,
                        y: ego.y,
                        h: ego.h,
                        v: ego.v,
                        a: ego.a,
                        kappa: ego.kappa(),
                    };
                    planner::expert_plan(&st, &mover, &objs, &gate, wd.speed_limit)
                }
                PlannerKind::Cv | PlannerKind::CvStop | PlannerKind::Model => {
                    let scene = scene_at(&town, &trf, &ego, &route, s, t, &status);
                    match kind {
                        PlannerKind::Cv => baselines::cv(&scene),
                        PlannerKind::CvStop => baselines::cv_stop(&scene),
                        _ => {
                            let raster = crate::sensor::render_raster(
                                &scene,
                                w::splitmix64(rseed ^ tick as u64),
                            );
                            let m = model.as_deref_mut().expect("model planner has a context");
                            let out = m.plan(&raster, &status);
                            fallbacks += out.fallback as u32;
                            let plan = out.plan;
                            model_out = Some(out);
                            plan
                        }
                    }
                }
            };
            if std::env::var_os("DRIVE_TRACE_PLAN").is_some() {
                let q = &plan.poses;
                eprintln!(
                    "PLAN route {index} t {t:.1} s {s:.1} lat {lat_err:.2} v {:.1} cmd {:?} sig {:?} p2 ({:.1},{:.1}) p4 ({:.1},{:.1}) p8 ({:.1},{:.1})",
                    ego.v, command, status.signal.state, q[1].x, q[1].y, q[3].x, q[3].y, q[7].x, q[7].y
                );
            }
            plan_secs += started.elapsed().as_secs_f64();
            plans += 1;
            tracker.set_plan(&plan, &ego);
            if let Some(f) = film.as_deref_mut() {
                if tick.is_multiple_of(pictures::FRAME_TICKS) {
                    let shot = model_out
                        .as_ref()
                        .map_or_else(|| pictures::Shot::single(plan), pictures::Shot::from);
                    let now = pictures::Now {
                        town: &town,
                        traffic: &trf,
                        ego: &ego,
                        route: &route,
                        s,
                        t,
                        status: &status,
                    };
                    f.frame(&now, &shot);
                }
            }
        }
        // Control and the world step.
        let (a_cmd, rate) = tracker.control(&ego);
        let obb_now = traffic::ego_obb(ego.x, ego.y, ego.h);
        gate = trf.step(&town, t, &mut mover, &obb_now);
        ego.step(a_cmd, rate);
        dist += ego.v * ego::DT;
        jerk.push((ego.a - prev_a) / ego::DT);
        prev_a = ego.a;
        lat.push(ego.v * ego.v * ego.kappa());
        tick += 1;
        // Infractions at the new state.
        let obb = traffic::ego_obb(ego.x, ego.y, ego.h);
        let mut now: BTreeSet<(u8, usize)> = BTreeSet::new();
        let hit = |o: &Obb| geom::dist(o.center, obb.center) < 12.0 && o.intersects(&obb);
        for (i, c) in trf.cars.iter().enumerate() {
            if !c.parked_out && hit(&traffic::car_box(c)) {
                now.insert((0, i));
            }
        }
        for (i, p) in trf.peds.iter().enumerate() {
            if hit(&traffic::ped_obb(p)) {
                now.insert((1, i));
            }
        }
        // Pedestrians leave the list when across: key their contacts by
        // who they are (crosswalk, start time), not by the shifting index.
        let key = |k: &(u8, usize)| match k.0 {
            1 => {
                let p = &trf.peds[k.1];
                (
                    1u8,
                    (p.crosswalk.unwrap_or(usize::MAX) as u64) << 32 | p.t_start.to_bits() as u64,
                )
            }
            n => (n, k.1 as u64),
        };
        for (i, o) in trf.still.iter().enumerate() {
            if hit(o) {
                now.insert((2, i));
            }
        }
        let fresh = contacts.update(now.iter().map(|k| (key(k), *k)));
        for k in &fresh {
            if trace_on {
                let (o, what, speed) = match k.0 {
                    0 => (traffic::car_box(&trf.cars[k.1]), "car", trf.cars[k.1].m.v),
                    1 => (traffic::ped_obb(&trf.peds[k.1]), "pedestrian", f32::NAN),
                    _ => (trf.still[k.1], "still", 0.0),
                };
                let ped = (k.0 == 1).then(|| {
                    let p = &trf.peds[k.1];
                    (p.s, geom::polyline_length(&p.line), p.t_start)
                });
                eprintln!(
                    "route {index} t {t:.1}: hit {what} {} at ({:.1},{:.1}) h {:.2} v {speed:.1} ped {ped:?}; ego ({:.1},{:.1}) h {:.2} v {:.1} a {:.1} gate {gate:?}",
                    k.1, o.center[0], o.center[1], o.heading, ego.x, ego.y, ego.h, ego.v, ego.a
                );
            }
            fresh_inf.push(match k.0 {
                0 => Infraction::CollisionVehicle,
                1 => Infraction::CollisionPedestrian,
                // Parked cars are vehicles, as in CARLA.
                _ => Infraction::CollisionVehicle,
            });
        }
        let outside = obb.corners().iter().any(|&p| !drivable.contains(p));
        if outside && !off_road {
            fresh_inf.push(Infraction::CollisionLayout);
        }
        off_road = outside;
        // Red lights and right of way, on the ego's current pass.
        let (s_new, lat_new) =
            town::project_window(&route.line, ego.pos(), s - 5.0, s + 20.0).unwrap_or((s, 0.0));
        let front = s_new + EGO_LENGTH_M / 2.0;
        if let Some(p) = mover.passes.get(mover.next) {
            if lat_new.abs() < CORRIDOR_M {
                let j = &town.junctions[p.junction];
                let line = p.pass.s_in - roads::STOP_LINE_DIST;
                if front_prev < line
                    && front >= line
                    && j.aspect(p.pass.arm, t) == Some(Aspect::Red)
                {
                    fresh_inf.push(Infraction::RedLight);
                }
                if front_prev < p.pass.s_in
                    && front >= p.pass.s_in
                    && gate.stop.is_some()
                    && !gate.signal
                    && !gate.exit_full
                {
                    fresh_inf.push(Infraction::FailedToYield);
                }
            }
        }
        let in_box = town
            .junctions
            .iter()
            .any(|j| geom::point_in_polygon(&j.polygon, ego.pos()));
        if in_box && ego.v < 0.1 {
            still_in_box += ego::DT;
            if still_in_box >= JUNCTION_BLOCK_S && !box_flagged {
                fresh_inf.push(Infraction::JunctionBlocked);
                box_flagged = true;
            }
        } else {
            still_in_box = 0.0;
            box_flagged = false;
        }
        let t_new = tick as f32 * ego::DT;
        for i in fresh_inf.drain(..) {
            *counts.entry(i.name()).or_default() += 1;
            if let Some(f) = film.as_deref_mut() {
                f.infraction(t_new, ego.pos(), i);
            }
        }
        if let Some(f) = film.as_deref_mut() {
            f.step(t_new, &ego);
        }
    };
    let t_end = tick as f32 * ego::DT;
    let rc = metrics::route_completion(s_max, route.length);
    let penalty = metrics::penalty_of(&counts);
    let rms = |v: &[f32]| {
        if v.is_empty() {
            0.0
        } else {
            (v.iter().map(|x| x * x).sum::<f32>() / v.len() as f32).sqrt()
        }
    };
    let amax = |v: &[f32]| v.iter().fold(0.0f32, |m, x| m.max(x.abs()));
    let result = RouteResult {
        route: index,
        seed: rseed,
        junctions: town.junctions.len(),
        length_m: route.length,
        end,
        rc,
        penalty,
        ds: rc * penalty,
        infractions: counts,
        sim_time_s: t_end,
        mean_speed: if t_end > 0.0 { dist / t_end } else { 0.0 },
        jerk_rms: rms(&jerk),
        jerk_max: amax(&jerk),
        lat_acc_rms: rms(&lat),
        lat_acc_max: amax(&lat),
        fallbacks,
        plans,
        plan_seconds: plan_secs,
    };
    if let Some(f) = film {
        f.end(&town, &route, &result);
    }
    result
}

/// Drives every route (in parallel; results in route order).
pub fn drive(args: &DriveArgs) -> anyhow::Result<Vec<RouteResult>> {
    anyhow::ensure!(
        args.hz == 2 || args.hz == 10,
        "--hz must be 2 or 10, got {}",
        args.hz
    );
    let weights = match args.planner {
        PlannerKind::Model => Some(Weights::read(&args.weights)?),
        _ => None,
    };
    if let Some(dir) = &args.gif {
        anyhow::ensure!(
            pictures::GIF_PX.contains(&args.gif_px),
            "--gif-px must be in {:?}, got {}",
            pictures::GIF_PX,
            args.gif_px
        );
        std::fs::create_dir_all(dir)
            .map_err(|e| anyhow::anyhow!("--gif: creating {}: {e}", dir.display()))?;
    }
    let pb = crate::scorer::report::progress_bar(args.routes, "drive");
    if args.quiet {
        pb.set_draw_target(indicatif::ProgressDrawTarget::hidden());
    }
    let indices: Vec<u64> = if args.only.is_empty() {
        (0..args.routes).collect()
    } else {
        args.only.clone()
    };
    let results: anyhow::Result<Vec<RouteResult>> = indices
        .into_par_iter()
        .map(|i| {
            let mut ctx = match &weights {
                Some(wt) => Some(FfiPlanner::new(
                    wt,
                    args.steps,
                    args.safety_filter == OnOff::On,
                )?),
                None => None,
            };
            let mut film = match &args.gif {
                Some(dir) => Some(pictures::Film::new(
                    dir,
                    i,
                    args.gif_px,
                    &planner_name(args),
                )?),
                None => None,
            };
            let r = run_route(
                args.seed,
                i,
                args.planner,
                args.hz,
                args.max_route_m,
                ctx.as_mut(),
                film.as_mut(),
            );
            if let Some(f) = film {
                f.finish()?;
            }
            pb.inc(1);
            Ok(r)
        })
        .collect();
    pb.finish_and_clear();
    results
}

/// The planner's name as `--planner` spells it.
fn planner_name(args: &DriveArgs) -> String {
    args.planner
        .to_possible_value()
        .map(|p| p.get_name().to_string())
        .unwrap_or_default()
}

/// The deterministic JSON summary.
pub fn to_json(args: &DriveArgs, rs: &[RouteResult]) -> anyhow::Result<serde_json::Value> {
    let mut v = serde_json::to_value(metrics::summarize(rs))?;
    let o = v.as_object_mut().expect("a struct serialises to an object");
    o.insert("planner".into(), serde_json::to_value(planner_name(args))?);
    // Per town type (the grid's junction count), as the issue asks.
    let mut by_town = serde_json::Map::new();
    let kinds: BTreeSet<usize> = rs.iter().map(|r| r.junctions).collect();
    for k in kinds {
        let sub: Vec<RouteResult> = rs.iter().filter(|r| r.junctions == k).cloned().collect();
        let s = metrics::summarize(&sub);
        by_town.insert(
            format!("{k}_junctions"),
            serde_json::json!({"routes": s.routes, "ds": s.ds, "sr": s.sr, "rc": s.rc,
                "infractions": s.infractions, "ends": s.ends}),
        );
    }
    o.insert("by_town".into(), by_town.into());
    o.insert("hz".into(), args.hz.into());
    o.insert("seed".into(), args.seed.into());
    o.insert(
        "safety_filter".into(),
        (args.safety_filter == OnOff::On).into(),
    );
    Ok(v)
}

fn timing(rs: &[RouteResult]) -> (f64, u32) {
    let secs: f64 = rs.iter().map(|r| r.plan_seconds).sum();
    let plans: u32 = rs.iter().map(|r| r.plans).sum();
    (secs, plans)
}

pub fn run(args: &DriveArgs) -> anyhow::Result<()> {
    let rs = drive(args)?;
    if let Some(p) = &args.per_route {
        let mut s = String::new();
        for r in &rs {
            s.push_str(&serde_json::to_string(r)?);
            s.push('\n');
        }
        std::fs::write(p, s).map_err(|e| anyhow::anyhow!("writing {}: {e}", p.display()))?;
    }
    let (secs, plans) = timing(&rs);
    let ms = if plans > 0 {
        1000.0 * secs / plans as f64
    } else {
        0.0
    };
    if args.json {
        let mut v = to_json(args, &rs)?;
        if args.timing {
            v.as_object_mut().expect("object").insert(
                "timing".into(),
                serde_json::json!({ "nondeterministic": true, "planner_ms_per_plan": ms }),
            );
        }
        println!("{}", serde_json::to_string(&v)?);
    } else {
        let s = metrics::summarize(&rs);
        println!(
            "{:?} routes {} hz {}: DS {:.3} SR {:.3} RC {:.3} penalty {:.3}",
            args.planner, s.routes, args.hz, s.ds, s.sr, s.rc, s.penalty
        );
        for (k, v) in &s.infractions {
            println!("  {k:<22} {v}");
        }
        println!("  ends {:?}", s.ends);
        println!(
            "  mean speed {:.2} m/s, jerk rms {:.2} m/s³, lat acc rms {:.2} max {:.2} m/s², fallbacks {}/{}",
            s.mean_speed, s.jerk_rms, s.lat_acc_rms, s.lat_acc_max, s.fallbacks, s.plans
        );
        println!("  planner time {ms:.2} ms per plan (wall clock, not deterministic)");
    }
    Ok(())
}
