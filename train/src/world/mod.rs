//! The synthetic driving world: procedurally generated scenes and the expert.

use crate::fmath::DetMath;
pub mod agents;
pub mod expert;
pub mod fixtures;
pub mod gen;
pub mod idm;
pub mod roads;
pub mod scene;
pub mod sim;

pub use scene::*;

use crate::geom::{self, Obb, P2};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Dataset split. Scenes of different splits are generated from disjoint
/// seed streams, so the splits never share a scene.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Hash, clap::ValueEnum, serde::Serialize, serde::Deserialize,
)]
#[serde(rename_all = "snake_case")]
pub enum Split {
    Train,
    Val,
    Test,
}

impl Split {
    pub fn as_str(self) -> &'static str {
        match self {
            Split::Train => "train",
            Split::Val => "val",
            Split::Test => "test",
        }
    }
}

/// Name of generated scene `index` of `split` from `seed`: `test-s0-000042`.
pub fn scene_name(split: Split, seed: u64, index: u64) -> String {
    format!("{}-s{seed}-{index:06}", split.as_str())
}

/// The (split, seed, index) of a generated scene's name ([`scene_name`]
/// exactly: `test-s0-42` or `test-s0-000042-next` are not).
pub fn parse_scene_name(name: &str) -> Option<(Split, u64, u64)> {
    let mut parts = name.splitn(3, '-');
    let split = match parts.next()? {
        "train" => Split::Train,
        "val" => Split::Val,
        "test" => Split::Test,
        _ => return None,
    };
    let seed = parts.next()?.strip_prefix('s')?.parse().ok()?;
    let index = parts.next()?.parse().ok()?;
    (scene_name(split, seed, index) == name).then_some((split, seed, index))
}

/// Generates scene `index` of `split` from `seed`, with its `next_frame`.
/// Deterministic: the same arguments give the same scene on any machine.
pub fn generate(split: Split, seed: u64, index: u64) -> Scene {
    generate_counted(split, seed, index).0
}

/// [`generate`], also returning how many drafts were rejected before it (a
/// draft is rejected when the expert's 4.5 s touch an agent or leave the
/// drivable area, which the generator cannot rule out in advance).
pub fn generate_counted(split: Split, seed: u64, index: u64) -> (Scene, u32) {
    let g = generate_full(split, seed, index);
    (g.scene, g.rejected)
}

/// A generated scene with what produced it (for tests and diagnostics).
pub struct Generated {
    pub scene: Scene,
    pub draft: Draft,
    /// The simulation in the world frame (10 Hz, `sim::STEPS` states).
    pub trace: sim::Trace,
    pub rejected: u32,
}

/// [`generate`] with the draft, the 10 Hz trace and the rejection count.
pub fn generate_full(split: Split, seed: u64, index: u64) -> Generated {
    let base = scene_seed(split, seed, index);
    let name = scene_name(split, seed, index);
    let mut attempt = 0;
    loop {
        let mut rng = ChaCha8Rng::seed_from_u64(splitmix64(
            base ^ (attempt as u64).wrapping_mul(0xD6E8_FEB8_6659_FD93),
        ));
        let draft = draft(&mut rng);
        let trace = sim::simulate(&draft.world, draft.ego.clone(), draft.agents.clone());
        let ok = draft_ok(&draft, &trace);
        if ok || attempt + 1 >= MAX_DRAFTS {
            let scene = build_scene(&draft, &trace, &name);
            return Generated {
                scene,
                draft,
                trace,
                rejected: attempt + u32::from(!ok),
            };
        }
        attempt += 1;
    }
}

/// Drafts tried per scene before the last one is kept regardless.
const MAX_DRAFTS: u32 = 12;

/// SplitMix64 finaliser: decorrelates nearby seeds.
pub fn splitmix64(x: u64) -> u64 {
    let mut z = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The RNG seed of one scene: split tag, dataset seed and index mixed so each
/// split draws from its own stream.
pub fn scene_seed(split: Split, seed: u64, index: u64) -> u64 {
    let tag = match split {
        Split::Train => 0x7472_6169_6e00_0001u64,
        Split::Val => 0x7661_6c00_0000_0002,
        Split::Test => 0x7465_7374_0000_0003,
    };
    splitmix64(splitmix64(splitmix64(tag) ^ seed) ^ index)
}

/// A world with the ego and agents at t = 0, before simulation.
#[derive(Debug, Clone)]
pub struct Draft {
    pub world: roads::World,
    pub route_lanes: Vec<u32>,
    pub command: diffrefiner::Command,
    pub ego: sim::Ego,
    pub agents: Vec<sim::SimAgent>,
}

fn section(rng: &mut ChaCha8Rng, min_fwd: usize, parking: bool) -> roads::Section {
    let pick = |rng: &mut ChaCha8Rng| match rng.gen_range(0..20) {
        0..=8 => 1,
        9..=16 => 2,
        _ => 3,
    };
    let n_fwd = pick(rng).max(min_fwd);
    let n_bwd = if rng.gen_bool(0.75) { n_fwd } else { pick(rng) };
    roads::Section {
        n_fwd,
        n_bwd,
        width: (rng.gen_range(3.0f32..3.8) * 20.0).round() / 20.0,
        walk_w: rng.gen_range(1.8..3.0),
        park_fwd: parking && rng.gen_bool(0.4),
        park_bwd: parking && rng.gen_bool(0.3),
    }
}

/// Samples a road layout.
pub fn sample_world(rng: &mut ChaCha8Rng) -> roads::World {
    use roads::{JunctionKind, JunctionSpec, Topology};
    let topo = match rng.gen_range(0..100) {
        0..=16 => Topology::Straight,
        17..=36 => Topology::Curve,
        37..=58 => Topology::FourWay,
        59..=71 => Topology::TeeStem,
        72..=84 => Topology::TeeSide,
        _ => Topology::Merge,
    };
    let limit = rng.gen_range(8.5..15.0);
    match topo {
        Topology::Straight => {
            let sec = section(rng, 1, true);
            let cw = rng.gen_bool(0.45).then(|| rng.gen_range(12.0..75.0));
            roads::straight(sec, limit, cw)
        }
        Topology::Curve => {
            let sec = section(rng, 1, false);
            let radius = (rng.gen_range(30.0f32.dln()..300.0f32.dln())).dexp();
            let max_angle = (150.0 / radius).min(1.7);
            let angle = rng.gen_range(0.35f32.min(max_angle * 0.9)..max_angle)
                * if rng.gen_bool(0.5) { 1.0 } else { -1.0 };
            roads::curve(sec, limit, rng.gen_range(-25.0..50.0), radius, angle)
        }
        Topology::Merge => {
            let sec = section(rng, 2, false);
            roads::merge(
                sec,
                limit,
                rng.gen_range(-10.0..50.0),
                rng.gen_range(30.0..60.0),
                rng.gen_bool(0.4),
            )
        }
        _ => {
            let kind = match topo {
                Topology::FourWay => JunctionKind::FourWay,
                Topology::TeeStem => JunctionKind::TeeStem,
                _ => JunctionKind::TeeSide {
                    side_left: rng.gen_bool(0.5),
                },
            };
            let main_major = match kind {
                JunctionKind::FourWay => rng.gen_bool(0.8),
                JunctionKind::TeeStem => rng.gen_bool(0.1),
                JunctionKind::TeeSide { .. } => rng.gen_bool(0.9),
            };
            let spec = JunctionSpec {
                kind,
                main: section(rng, 1, true),
                cross: section(rng, 1, true),
                // The ego's front starts before the stop line.
                box_dist: rng.gen_range(roads::STOP_LINE_DIST + 3.5..70.0),
                margin: rng.gen_range(3.0..6.5),
                speed_limit: limit.min(13.9),
                main_major,
                signals: rng
                    .gen_bool(if kind == JunctionKind::FourWay {
                        0.4
                    } else {
                        0.2
                    })
                    .then(|| {
                        let (green_main, green_cross) =
                            (rng.gen_range(5.0..20.0), rng.gen_range(5.0..20.0));
                        let cycle = green_main
                            + green_cross
                            + 2.0 * (roads::SignalPlan::AMBER + roads::SignalPlan::ALL_RED);
                        // Half of the time the ego's road has red for at least 5 s from t = 0.
                        let red_from = green_main + roads::SignalPlan::AMBER;
                        let offset = if rng.gen_bool(0.5) {
                            rng.gen_range(red_from..cycle - 5.0)
                        } else {
                            rng.gen_range(0.0..cycle)
                        };
                        roads::SignalPlan {
                            green_main,
                            green_cross,
                            offset,
                        }
                    }),
            };
            roads::junction(&spec)
        }
    }
}

/// Samples a complete initial situation.
pub fn draft(rng: &mut ChaCha8Rng) -> Draft {
    use diffrefiner::config::EGO_MAX_SPEED;
    let world = sample_world(rng);
    // Command first (so turns are as common as straight driving at junctions), then a lane for it.
    let mut commands: Vec<diffrefiner::Command> = world.ego_routes.iter().map(|r| r.1).collect();
    commands.sort_by_key(|c| c.index());
    commands.dedup();
    let command = commands[rng.gen_range(0..commands.len())];
    let options: Vec<&(Vec<u32>, diffrefiner::Command)> =
        world.ego_routes.iter().filter(|r| r.1 == command).collect();
    let route_lanes = options[rng.gen_range(0..options.len())].0.clone();
    let route = roads::chain(&world, &route_lanes);
    let plain = sim::Path::new(&route, world.speed_limit, &world, &route_lanes);
    let s0 = roads::BACK_M;
    let lat = rng.gen_range(-0.3..0.3);
    let dh = rng.gen_range(-0.03..0.03);
    let v = match rng.gen_range(0..100) {
        0..=11 => 0.0,
        12..=24 => rng.gen_range(0.0..3.0),
        _ => rng.gen_range(3.0..EGO_MAX_SPEED),
    };
    let v = v.min(plain.vcap(s0)).min(world.speed_limit + 1.5);
    let v = sim::signal_speed_cap(&world, &plain, s0, diffrefiner::config::EGO_LENGTH_M, v);
    let probe = expert::start(&world, &route_lanes, s0, lat, dh, v, &[]);
    let mut placed = vec![agents::Placed {
        obb: ego_box(&probe.state),
        v,
        path: Some((plain.clone(), s0)),
    }];
    let mut actors = vec![];
    // Static things first: the ego's path bends around them.
    let block = rng.gen_bool(0.7).then_some(s0 + v * v / 5.0 + 12.0);
    agents::parked_cars(&world, rng, block, &mut placed, &mut actors);
    if rng.gen_bool(0.25) {
        let s_lo = s0 + v * v / 5.0 + 12.0;
        agents::kerb_obstacles(
            &world,
            world.kerb_lane,
            s_lo,
            s_lo + 50.0,
            rng,
            &mut placed,
            &mut actors,
        );
    }
    if rng.gen_bool(0.12) {
        let s_lo = s0 + v * v / 5.0 + 12.0;
        agents::stopped_ahead(&plain, s_lo, s_lo + 40.0, rng, &mut placed, &mut actors);
    }
    let obstacles: Vec<Obb> = actors
        .iter()
        .filter_map(|a| match &a.actor {
            sim::Actor::Still(o) => Some(*o),
            _ => None,
        })
        .collect();
    let mut ego = expert::start(&world, &route_lanes, s0, lat, dh, v, &obstacles);
    placed[0].path = Some((ego.path.clone(), ego.s));
    let n_veh = rng.gen_range(0..=10);
    agents::vehicles(&world, n_veh, 0.08, rng, &mut placed, &mut actors);
    agents::pedestrians(&world, rng.gen_range(0..=6), 0.55, rng, &mut actors);
    ego.state.a = if v > 0.5 {
        rng.gen_range(-0.8..0.8)
    } else {
        0.0
    };
    Draft {
        world,
        route_lanes,
        command,
        ego,
        agents: actors,
    }
}

fn ego_box(e: &expert::EgoState) -> Obb {
    use diffrefiner::config::{EGO_LENGTH_M, EGO_WIDTH_M};
    Obb {
        center: [e.x, e.y],
        heading: e.h,
        length: EGO_LENGTH_M,
        width: EGO_WIDTH_M,
    }
}

/// A draft is kept when the expert never touches an agent, its box stays on
/// drivable ground (10 cm tolerance) over the whole simulation, and agents
/// do not run into each other (pedestrians may brush past pedestrians).
fn draft_ok(d: &Draft, t: &sim::Trace) -> bool {
    let drivable: Vec<&Vec<P2>> = d
        .world
        .areas
        .iter()
        .filter(|a| a.class.drivable())
        .map(|a| &a.polygon)
        .collect();
    for (k, e) in t.ego.iter().enumerate() {
        if !(e.x.is_finite() && e.y.is_finite() && e.h.is_finite()) {
            return false;
        }
        let b = ego_box(e);
        let shrunk = Obb {
            length: b.length - 0.2,
            width: b.width - 0.2,
            ..b
        };
        if shrunk
            .corners()
            .iter()
            .any(|c| !drivable.iter().any(|poly| geom::point_in_polygon(poly, *c)))
        {
            return false;
        }
        for (a, states) in d.agents.iter().zip(t.agents.iter()) {
            let s = states[k];
            if b.intersects(&Obb {
                center: [s.x, s.y],
                heading: s.heading,
                length: a.length,
                width: a.width,
            }) {
                return false;
            }
        }
    }
    let boxes = |k: usize| -> Vec<Obb> {
        d.agents
            .iter()
            .zip(t.agents.iter())
            .map(|(a, s)| Obb {
                center: [s[k].x, s[k].y],
                heading: s[k].heading,
                length: a.length,
                width: a.width,
            })
            .collect()
    };
    for k in (0..t.ego.len()).step_by(2) {
        let b = boxes(k);
        for i in 0..b.len() {
            for j in i + 1..b.len() {
                let both_peds = d.agents[i].kind == AgentKind::Pedestrian
                    && d.agents[j].kind == AgentKind::Pedestrian;
                let reach = (b[i].length + b[j].length) / 2.0 + (b[i].width + b[j].width) / 2.0;
                if !both_peds
                    && geom::dist(b[i].center, b[j].center) < reach
                    && b[i].intersects(&b[j])
                {
                    return false;
                }
            }
        }
    }
    true
}

/// Keeps scene content near the BEV (ego frame at t = 0).
fn in_scene_area(p: P2) -> bool {
    (-30.0..=120.0).contains(&p[0]) && (-60.0..=60.0).contains(&p[1])
}

/// Re-expresses the simulated world in the ego frame of step `k0`.
fn frame(d: &Draft, t: &sim::Trace, keep: &[bool], k0: usize, name: String) -> Scene {
    use diffrefiner::config::{EGO_LENGTH_M, EGO_WIDTH_M, SIM_HZ, SIM_STATES, TRAJ_DT, TRAJ_POSES};
    let e = t.ego[k0];
    let tf = Frame {
        origin: [e.x, e.y],
        heading: e.h,
    };
    let w = &d.world;
    let lanes = w
        .lanes
        .iter()
        .map(|l| Lane {
            centerline: tf.line(&l.centerline),
            ..l.clone()
        })
        .collect();
    let areas = w
        .areas
        .iter()
        .map(|a| Area {
            class: a.class,
            polygon: tf.line(&a.polygon),
        })
        .collect();
    let markings = w
        .markings
        .iter()
        .map(|m| Marking {
            points: tf.line(&m.points),
            ..m.clone()
        })
        .collect();
    let mut agents = vec![];
    for (i, (a, states)) in d.agents.iter().zip(t.agents.iter()).enumerate() {
        if !keep[i] {
            continue;
        }
        agents.push(Agent {
            id: i as u32 + 1,
            kind: a.kind,
            length: q1(a.length, 1000.0),
            width: q1(a.width, 1000.0),
            states: states[k0..k0 + SIM_STATES]
                .iter()
                .map(|s| {
                    let p = q(tf.point([s.x, s.y]), 1000.0);
                    AgentState {
                        x: p[0],
                        y: p[1],
                        heading: q1(geom::wrap_angle(s.heading - e.h), 1e4),
                        speed: q1(s.speed, 1000.0),
                    }
                })
                .collect(),
        });
    }
    let step = (TRAJ_DT * SIM_HZ as f32).round() as usize;
    let mut expert = diffrefiner::Trajectory::default();
    for (i, pose) in expert.poses.iter_mut().enumerate().take(TRAJ_POSES) {
        let s = t.ego[k0 + step * (i + 1)];
        let p = tf.point([s.x, s.y]);
        *pose = diffrefiner::Pose {
            x: p[0],
            y: p[1],
            heading: geom::wrap_angle(s.h - e.h),
        };
    }
    Scene {
        format_version: SCENE_FORMAT_VERSION,
        name,
        ego: EgoState {
            velocity: [e.v, 0.0],
            acceleration: [e.a, e.v * e.v * e.kappa],
            length: EGO_LENGTH_M,
            width: EGO_WIDTH_M,
            signal: diffrefiner::Signal::default(),
        },
        command: d.command,
        map: Map {
            lanes,
            areas,
            markings,
        },
        agents,
        traffic_lights: lights(w, &tf, k0),
        route: tf.line(&roads::chain(w, &d.route_lanes)),
        expert,
        next_frame: None,
    }
}

/// Traffic lights of the incoming lanes of a signalised junction, red from step `k0` on.
fn lights(w: &roads::World, tf: &Frame, k0: usize) -> Vec<TrafficLight> {
    use diffrefiner::config::{SIM_HZ, SIM_STATES};
    let Some(j) = w.junction.as_ref().filter(|j| j.signals.is_some()) else {
        return vec![];
    };
    let mut out = vec![];
    for (ai, arm) in j.arms.iter().enumerate() {
        for &l in &arm.incoming {
            let red = (k0..k0 + SIM_STATES)
                .map(|k| j.aspect(ai, k as f32 / SIM_HZ as f32) == Some(roads::Aspect::Red))
                .collect();
            out.push(TrafficLight {
                lane_id: l,
                stop_polygon: tf.line(&j.stop_polygon(w.lane(l))),
                red,
            });
        }
    }
    out
}

fn build_scene(d: &Draft, t: &sim::Trace, name: &str) -> Scene {
    use diffrefiner::config::{SIM_HZ, SIM_STATES, TRAJ_DT};
    let e = t.ego[0];
    let tf = Frame {
        origin: [e.x, e.y],
        heading: e.h,
    };
    let keep: Vec<bool> = t
        .agents
        .iter()
        .map(|s| {
            s[..SIM_STATES]
                .iter()
                .any(|q| in_scene_area(tf.point([q.x, q.y])))
        })
        .collect();
    let mut scene = frame(d, t, &keep, 0, name.to_string());
    let k1 = (TRAJ_DT * SIM_HZ as f32).round() as usize;
    scene.next_frame = Some(Box::new(frame(d, t, &keep, k1, format!("{name}-next"))));
    scene
}

/// Rounds a point to 1/`per_m` metres: keeps the JSON form short.
fn q(p: P2, per_m: f32) -> P2 {
    [
        (p[0] * per_m).round() / per_m,
        (p[1] * per_m).round() / per_m,
    ]
}

fn q1(x: f32, per: f32) -> f32 {
    (x * per).round() / per
}

/// A rigid transform into the frame of a pose (origin, heading).
#[derive(Debug, Clone, Copy)]
pub struct Frame {
    pub origin: P2,
    pub heading: f32,
}

impl Frame {
    pub fn point(&self, p: P2) -> P2 {
        geom::rotate(geom::sub(p, self.origin), -self.heading)
    }
    pub fn line(&self, l: &[P2]) -> Vec<P2> {
        l.iter().map(|p| q(self.point(*p), 100.0)).collect()
    }
}

#[cfg(test)]
mod tests;
