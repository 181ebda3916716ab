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
        // Recovery starts come from their own stream, so the other splits'
        // scenes are the same draws as without them.
        let mut recovery = (split == Split::Train).then(|| {
            ChaCha8Rng::seed_from_u64(splitmix64(
                base ^ RECOVERY_TAG ^ (attempt as u64).wrapping_mul(0xD6E8_FEB8_6659_FD93),
            ))
        });
        let draft = draft(&mut rng, recovery.as_mut());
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

/// Mixed into a train scene's seed for its recovery start's own stream.
const RECOVERY_TAG: u64 = 0x7265_636f_7665_7279;

/// Share of train scenes whose ego starts off its lane centre and heading
/// (a recovery start: the expert's path back is the label). The closed
/// loop puts the planner in such states (docs/RESULTS.md "Closed loop":
/// a swerve it never steers back from); open-loop scenes rarely hold them.
pub const RECOVERY_SHARE: f64 = 0.3;

/// A recovery start's largest lateral offset as a share of the lane
/// width: below half a lane, so the lane to return to is the one the ego
/// is in (its only route input is the command).
pub const RECOVERY_LATERAL: f32 = 0.4;

/// A recovery start's largest heading error, radians (about 9°).
pub const RECOVERY_HEADING: f32 = 0.15;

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
    /// Whether the vehicle's signal pipeline reports the route's signal
    /// (else the scene's signal input is "unknown", as after a failure).
    pub signal_known: bool,
}

/// A random cross-section and the width of its raised median (0 = none;
/// about a fifth of the multi-lane roads have one, 1–4 m).
pub fn section(rng: &mut ChaCha8Rng, min_fwd: usize, parking: bool) -> (roads::Section, f32) {
    let pick = |rng: &mut ChaCha8Rng| match rng.gen_range(0..20) {
        0..=8 => 1,
        9..=16 => 2,
        _ => 3,
    };
    let n_fwd = pick(rng).max(min_fwd);
    let n_bwd = if rng.gen_bool(0.75) { n_fwd } else { pick(rng) };
    // A bike lane (1.5–2 m) on about a tenth of the sides, a bus lane
    // (3–3.5 m) on a tenth of the multi-lane ones.
    let restricted = |n: usize, rng: &mut ChaCha8Rng| match rng.gen_range(0..100) {
        0..=9 => (rng.gen_range(1.5f32..2.0) * 10.0).round() / 10.0,
        10..=19 if n >= 2 => (rng.gen_range(3.0f32..3.5) * 10.0).round() / 10.0,
        _ => 0.0,
    };
    let mut sec = roads::Section {
        n_fwd,
        n_bwd,
        width: (rng.gen_range(2.8f32..3.8) * 20.0).round() / 20.0,
        walk_w: rng.gen_range(1.8..3.0),
        park_fwd: parking && rng.gen_bool(0.4),
        park_bwd: parking && rng.gen_bool(0.3),
        restricted_fwd: restricted(n_fwd, rng),
        restricted_bwd: restricted(n_bwd, rng),
        tram: false,
    };
    let mut median = if n_fwd.max(n_bwd) >= 2 && rng.gen_bool(0.2) {
        (rng.gen_range(1.0f32..4.0) * 10.0).round() / 10.0
    } else {
        0.0
    };
    // Half of the medians are tram beds, one or two tracks wide.
    if median > 0.0 && rng.gen_bool(0.5) {
        sec.tram = true;
        median = roads::TRAM_TRACK_W * if rng.gen_bool(0.5) { 1.0 } else { 2.0 };
    }
    (sec, median)
}

/// Samples a road layout.
pub fn sample_world(rng: &mut ChaCha8Rng) -> roads::World {
    use roads::{JunctionKind, JunctionSpec, Topology};
    let topo = match rng.gen_range(0..100) {
        0..=16 => Topology::Straight,
        17..=36 => Topology::Curve,
        37..=58 => {
            // About a tenth of the junction scenes have five arms.
            if rng.gen_bool(0.22) {
                Topology::FiveWay
            } else {
                Topology::FourWay
            }
        }
        59..=71 => Topology::TeeStem,
        72..=84 => Topology::TeeSide,
        _ => Topology::Merge,
    };
    let limit = rng.gen_range(8.5..15.0);
    match topo {
        Topology::Straight => {
            let (sec, median) = section(rng, 1, true);
            let cw = rng.gen_bool(0.45).then(|| rng.gen_range(12.0..75.0));
            roads::straight_median(sec, median, limit, cw)
        }
        Topology::Curve => {
            let (sec, median) = section(rng, 1, false);
            let radius = (rng.gen_range(30.0f32.dln()..300.0f32.dln())).dexp();
            let max_angle = (150.0 / radius).min(1.7);
            let angle = rng.gen_range(0.35f32.min(max_angle * 0.9)..max_angle)
                * if rng.gen_bool(0.5) { 1.0 } else { -1.0 };
            roads::curve_median(
                sec,
                median,
                limit,
                rng.gen_range(-25.0..50.0),
                radius,
                angle,
            )
        }
        Topology::Merge => {
            // Merges have no median and no restricted strips.
            let (mut sec, _) = section(rng, 2, false);
            (sec.restricted_fwd, sec.restricted_bwd) = (0.0, 0.0);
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
                Topology::FiveWay => JunctionKind::FiveWay,
                Topology::TeeStem => JunctionKind::TeeStem,
                _ => JunctionKind::TeeSide {
                    side_left: rng.gen_bool(0.5),
                },
            };
            let main_major = match kind {
                JunctionKind::FourWay | JunctionKind::FiveWay => rng.gen_bool(0.8),
                JunctionKind::TeeStem => rng.gen_bool(0.1),
                JunctionKind::TeeSide { .. } => rng.gen_bool(0.9),
            };
            let (main, median_main) = section(rng, 1, true);
            let (mut cross, median_cross) = section(rng, 1, true);
            // Restricted strips only on the main road: wider cross arms at
            // skewed angles leave no convex junction box.
            (cross.restricted_fwd, cross.restricted_bwd) = (0.0, 0.0);
            let spec = JunctionSpec {
                kind,
                main,
                cross,
                // The ego's front starts before the stop line.
                box_dist: rng.gen_range(roads::STOP_LINE_DIST + 3.5..70.0),
                margin: rng.gen_range(3.0..6.5),
                speed_limit: limit.min(13.9),
                main_major,
                // Five-way junctions have no signals (the plan has two phases).
                signals: rng
                    .gen_bool(match kind {
                        // Signalised junctions are common on real roads and
                        // red lights are learnt only from these scenes.
                        JunctionKind::FourWay => 0.7,
                        JunctionKind::FiveWay => 0.0,
                        _ => 0.4,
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
            // Arms at irregular angles in most junction scenes (always with
            // five arms): N/S skewed by up to ±30°, E (straight on) by up to
            // ±20°, ≥ 50° between neighbouring arms.
            let mut shape = roads::JunctionShape {
                median: [median_main, median_cross],
                ..Default::default()
            };
            let five = kind == JunctionKind::FiveWay;
            use std::f32::consts::FRAC_PI_6;
            if five || rng.gen_bool(0.7) {
                let min_gap = 50f32.to_radians();
                let mut found = false;
                for _ in 0..60 {
                    let quadrant = rng.gen_range(0..4) as f32;
                    let cand = roads::JunctionShape {
                        skew: [
                            rng.gen_range(-FRAC_PI_6..FRAC_PI_6),
                            rng.gen_range(-0.349f32..0.349),
                            rng.gen_range(-FRAC_PI_6..FRAC_PI_6),
                        ],
                        diagonal: std::f32::consts::FRAC_PI_4
                            + quadrant * std::f32::consts::FRAC_PI_2
                            + rng.gen_range(-0.1745f32..0.1745),
                        ..shape
                    };
                    let h: Vec<f32> = roads::arm_headings(kind, &cand)
                        .iter()
                        .map(|x| x.1)
                        .collect();
                    if roads::min_arm_gap(&h) >= min_gap {
                        shape = cand;
                        found = true;
                        break;
                    }
                }
                if !found && five {
                    shape.skew = [0.17, -0.14, 0.0];
                    shape.diagonal = std::f32::consts::FRAC_PI_4;
                }
            }
            roads::junction_shaped(&spec, &shape)
        }
    }
}

/// Samples a complete initial situation.
///
/// `recovery` (train split only) may replace the small start offset by a
/// recovery start ([`RECOVERY_SHARE`]); its draws never touch `rng`.
pub fn draft(rng: &mut ChaCha8Rng, recovery: Option<&mut ChaCha8Rng>) -> Draft {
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
    let start = start_situation(&world, &plain, &route_lanes, rng);
    let s0 = start.s0;
    let mut lat = rng.gen_range(-0.3..0.3);
    let mut dh = rng.gen_range(-0.03..0.03);
    if let Some(r) = recovery {
        if r.gen_bool(RECOVERY_SHARE) {
            let m = RECOVERY_LATERAL * world.lane(route_lanes[0]).width;
            lat = r.gen_range(-m..m);
            dh = r.gen_range(-RECOVERY_HEADING..RECOVERY_HEADING);
        }
    }
    let v = start.v.unwrap_or_else(|| match rng.gen_range(0..100) {
        0..=6 => 0.0,
        7..=16 => rng.gen_range(0.0..3.0),
        _ => rng.gen_range(3.0..EGO_MAX_SPEED),
    });
    let v = v.min(plain.vcap(s0)).min(world.speed_limit + 1.5);
    let v = sim::signal_speed_cap(&world, &plain, s0, diffrefiner::config::EGO_LENGTH_M, v);
    let probe = expert::start(&world, &route_lanes, s0, lat, dh, v, &[]);
    let mut placed = vec![agents::Placed {
        obb: ego_box(&probe.state),
        v,
        path: Some((plain.clone(), s0)),
    }];
    let mut actors = vec![];
    if let Some(q) = start.queue {
        let front = s0 + diffrefiner::config::EGO_LENGTH_M / 2.0;
        agents::queue_ahead(
            &plain,
            front,
            q.gap,
            q.n,
            q.v,
            q.hold,
            q.keep_out,
            rng,
            &mut placed,
            &mut actors,
        );
    }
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
    if command == diffrefiner::Command::Left && rng.gen_bool(0.7) {
        agents::oncoming(&world, rng.gen_range(1..=4), rng, &mut placed, &mut actors);
    }
    let n_veh = rng.gen_range(0..=14);
    agents::vehicles(&world, n_veh, 0.08, rng, &mut placed, &mut actors);
    agents::pedestrians(&world, rng.gen_range(0..=6), 0.55, rng, &mut actors);
    if rng.gen_bool(0.35) {
        agents::bicycles(&world, rng.gen_range(1..=3), rng, &mut placed, &mut actors);
    }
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
        signal_known: rng.gen_bool(0.92),
    }
}

/// Where and how the ego starts: the arc length of its box centre on the
/// route, a speed (None: the usual mix) and a queue ahead of it.
struct Start {
    s0: f32,
    v: Option<f32>,
    queue: Option<Queue>,
}

/// A queue of vehicles ahead of the ego (`agents::queue_ahead`).
struct Queue {
    gap: f32,
    n: usize,
    v: f32,
    hold: f32,
    keep_out: Option<(f32, f32)>,
}

/// The junction pass of `path` with `s_in` at the end of the approach lane
/// (the box mouth, where stop lines and stop polygons are measured from)
/// when that comes first: where the path first touches the box polygon can
/// lie a little beyond it.
fn entry_pass(
    world: &roads::World,
    path: &sim::Path,
    route_lanes: &[u32],
) -> Option<sim::JunctionPass> {
    let mut p = path.pass?;
    if let Some(&first) = route_lanes.first() {
        p.s_in = p.s_in.min(roads::lane_length(world, first));
    }
    Some(p)
}

/// Road kept behind the ego at least (the BEV sees 8 m back).
const MIN_BEHIND_M: f32 = 15.0;

/// Samples the ego's start: anywhere along the route (a third of the
/// junction scenes near or inside the box, mid-turn included, so the ego
/// frame is often not aligned with the roads ahead), and in 26 % of the
/// scenes stopped or crawling 2–10 m behind a queue: at a red light
/// (the queue reaches back from the stop line), in congestion (the head
/// stands for the whole scene) or in stop-and-go traffic (it departs
/// after a few seconds).
fn start_situation(
    world: &roads::World,
    plain: &sim::Path,
    route_lanes: &[u32],
    rng: &mut ChaCha8Rng,
) -> Start {
    use diffrefiner::config::EGO_LENGTH_M;
    let half = EGO_LENGTH_M / 2.0;
    // Scenes keep ≥ 80 m of route ahead of the ego, the next frame's too.
    let max_s0 = (plain.len() - 90.0).max(MIN_BEHIND_M);
    let mut s0 = roads::BACK_M;
    let pass = entry_pass(world, plain, route_lanes);
    let signals = world.junction.as_ref().is_some_and(|j| j.signals.is_some());
    if let Some(p) = pass.filter(|_| rng.gen_bool(0.35)) {
        // The front from 10 m before the box to 1 m before its exit (with
        // signals half of those over the stop geometry move into the box).
        let mut front = rng.gen_range(p.s_in - 10.0..(p.s_out - 1.0).max(p.s_in - 9.0));
        if signals && front > p.s_in - roads::STOP_LINE_DIST - 0.5 && rng.gen_bool(0.5) {
            front = front.max((p.s_in + EGO_LENGTH_M + 0.5).min(p.s_out - 1.0));
        }
        s0 = front - half;
    } else if rng.gen_bool(0.25) {
        s0 += rng.gen_range(0.0..30.0);
    }
    s0 = s0.clamp(MIN_BEHIND_M, max_s0);
    // With signals, never start over the stop geometry (between the line
    // and the box), where the light may already be red.
    if let Some(p) = pass.filter(|_| signals) {
        let stop_s = p.s_in - roads::STOP_LINE_DIST;
        let front = s0 + half;
        if front > stop_s - 0.5 && front < p.s_in + EGO_LENGTH_M + 0.5 {
            s0 = stop_s - rng.gen_range(0.5..1.5) - half;
        }
    }
    if !rng.gen_bool(0.26) {
        return Start {
            s0,
            v: None,
            queue: None,
        };
    }
    let v = if rng.gen_bool(0.65) {
        0.0
    } else {
        rng.gen_range(0.3..3.0)
    };
    // Standstill gaps in real queues are mostly 2–4 m: skewed toward short.
    let u: f32 = rng.gen();
    let gap = (2.0 + 8.0 * u * u).max(2.0 + 1.2 * v);
    let box_arcs = pass.map(|p| (p.s_in - roads::STOP_LINE_DIST - 3.0, p.s_out + 3.0));
    let red = pass.is_some_and(|p| {
        world
            .junction
            .as_ref()
            .and_then(|j| j.aspect(p.arm, 0.0))
            .is_some_and(|a| a != roads::Aspect::Green)
    });
    if let (true, Some(p)) = (red && rng.gen_bool(0.75), pass) {
        // Red-light queue: n cars from the stop line back, the ego behind them.
        let stop_s = p.s_in - roads::STOP_LINE_DIST;
        let n = rng.gen_range(0..=4usize);
        let per_car = 4.7 + 2.5;
        let n = n.min(((stop_s - 1.0 - gap - half - MIN_BEHIND_M) / per_car).max(0.0) as usize);
        let front = stop_s - rng.gen_range(0.5..1.5) - n as f32 * per_car - gap;
        return Start {
            s0: (front - half).max(MIN_BEHIND_M),
            v: Some(if n == 0 { 0.0 } else { v }),
            queue: (n > 0).then_some(Queue {
                gap,
                n,
                v: 0.0,
                hold: 0.0,
                keep_out: Some((stop_s - 0.5, f32::INFINITY)),
            }),
        };
    }
    // Congestion (the head stands) or stop-and-go (it departs).
    let hold = if rng.gen_bool(0.4) {
        f32::INFINITY
    } else {
        rng.gen_range(0.5..6.0)
    };
    Start {
        s0,
        v: Some(v),
        queue: Some(Queue {
            gap,
            n: rng.gen_range(1..=3),
            v: if v < 0.5 { 0.0 } else { rng.gen_range(0.0..v) },
            hold,
            keep_out: box_arcs,
        }),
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
        // 0.17, not the 0.2 the tests allow: the scene's ego-frame map is
        // rounded to 1 cm, which can move a boundary by up to 0.7 cm.
        let shrunk = Obb {
            length: b.length - 0.17,
            width: b.width - 0.17,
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
            signal: signal_input(route_signal(d, &e, k0 as f32 / SIM_HZ as f32)),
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

/// The signal governing the ego's route when the ego is at `e` at time
/// `t`: its aspect and the distance along the route from the ego (box
/// centre) to its stop line, while that line is still ahead of the front
/// bumper; None without a signal, once past its line, or when the draft's
/// signal pipeline has failed.
fn route_signal(d: &Draft, e: &expert::EgoState, t: f32) -> Option<(roads::Aspect, f32)> {
    use diffrefiner::config::EGO_LENGTH_M;
    let j = d.world.junction.as_ref().filter(|j| j.signals.is_some())?;
    let path = &d.ego.path;
    let pass = entry_pass(&d.world, path, &d.route_lanes).filter(|_| d.signal_known)?;
    let (s, _) = path.project([e.x, e.y], 0.0, path.len())?;
    let dist = pass.s_in - roads::STOP_LINE_DIST - s;
    (dist > EGO_LENGTH_M / 2.0).then_some(())?;
    Some((j.aspect(pass.arm, t)?, dist))
}

/// The planner's signal input for [`route_signal`]'s answer: the aspect and
/// the distance (rounded to 1 cm like the rest of the scene), else unknown.
fn signal_input(s: Option<(roads::Aspect, f32)>) -> diffrefiner::Signal {
    use diffrefiner::{Signal, SignalState};
    match s {
        None => Signal::default(),
        Some((aspect, d)) => Signal {
            state: match aspect {
                roads::Aspect::Red => SignalState::Red,
                roads::Aspect::Amber => SignalState::Amber,
                roads::Aspect::Green => SignalState::Green,
            },
            stop_distance_m: q1(d, 100.0),
        },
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

#[cfg(test)]
mod coverage;
