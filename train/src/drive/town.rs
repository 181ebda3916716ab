//! Towns: a grid of junctions from the world's own junction generator
//! (`roads::junction_arms`), each arm ending halfway to the next junction so
//! that neighbouring halves join into one road; routes through them.

use crate::geom::{self, dist, sub, P2};
use crate::world::agents::{self, Placed};
use crate::world::roads::{self, Junction, JunctionKind, JunctionShape, JunctionSpec, World};
use crate::world::sim::SimAgent;
use crate::world::{section, splitmix64};
use diffrefiner::Command;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::collections::BTreeSet;

/// Length of the arms at the town's edge beyond their mouths, metres.
pub const OUTER_ARM_M: f32 = 80.0;
/// Route lengths, metres.
pub const ROUTE_MIN_M: f32 = 300.0;
pub const ROUTE_MAX_M: f32 = 800.0;

/// A town: the merged static world, its junctions and the lane graph facts.
pub struct Town {
    pub world: World,
    pub junctions: Vec<Junction>,
    /// Junction of each connector lane (None for road lanes).
    pub lane_junction: Vec<Option<usize>>,
    /// Lanes nothing leads into: where traffic enters the town.
    pub entries: Vec<u32>,
    /// Grid size (rows, columns).
    pub grid: (usize, usize),
    /// Parked cars on the parking strips.
    pub parked: Vec<SimAgent>,
    /// Pairs of connector lanes of one junction whose paths meet (both
    /// orders).
    pub conflicts: BTreeSet<(u32, u32)>,
}

/// Connector centrelines closer than this meet, metres: two cars side by
/// side on them would touch (2.5 m is the widest car).
pub const CONFLICT_M: f32 = 2.6;

impl Town {
    /// Whether connector lanes `a` and `b` (of one junction) cross or merge.
    pub fn conflict(&self, a: u32, b: u32) -> bool {
        self.conflicts.contains(&(a, b))
    }
}

/// The conflict pairs of every junction's connectors, from their geometry:
/// crossing and merging paths meet, parallel ones do not.
fn lane_conflicts(w: &World, lane_junction: &[Option<usize>]) -> BTreeSet<(u32, u32)> {
    let pts: Vec<Vec<P2>> = w
        .lanes
        .iter()
        .map(|l| geom::resample(&l.centerline, 0.5))
        .collect();
    let mut out = BTreeSet::new();
    for a in 0..w.lanes.len() {
        for b in a + 1..w.lanes.len() {
            if lane_junction[a].is_none() || lane_junction[a] != lane_junction[b] {
                continue;
            }
            let meet = pts[a]
                .iter()
                .any(|p| pts[b].iter().any(|q| dist(*p, *q) < CONFLICT_M));
            if meet {
                out.insert((a as u32, b as u32));
                out.insert((b as u32, a as u32));
            }
        }
    }
    out
}

/// A route: the lane sequence, its centreline cut to `length`, and the
/// command of each connector it takes, with the arc length where that
/// connector begins.
#[derive(Debug, Clone)]
pub struct Route {
    pub lanes: Vec<u32>,
    pub line: Vec<P2>,
    pub length: f32,
    /// The connectors the route takes through junction boxes: (arc length
    /// of the box entry, of the exit, the turn).
    pub turns: Vec<(f32, f32, Command)>,
}

impl Route {
    /// The command at arc length `s` (the ego's box centre), as the
    /// trainer's scenes give it: the turn of the junction ahead once its
    /// box is within [`COMMAND_HORIZON_M`] (the scenes' junctions lie
    /// 7.7–70 m ahead of the ego, `world::sample_world`'s `box_dist`), kept
    /// through the box until the ego is past its exit; Straight otherwise
    /// (the scenes without a junction).
    pub fn command(&self, s: f32) -> Command {
        self.turns
            .iter()
            .find(|t| t.1 > s)
            .filter(|t| t.0 - s <= COMMAND_HORIZON_M)
            .map_or(Command::Straight, |t| t.2)
    }
}

/// How far ahead a junction's turn becomes the command (metres from the
/// ego's centre to the box entry): the farthest box of the trainer's
/// scenes.
pub const COMMAND_HORIZON_M: f32 = 70.0;

/// Seed of route `index` of run seed `seed`: every route is independent.
pub fn route_seed(seed: u64, index: u64) -> u64 {
    splitmix64(splitmix64(seed ^ 0xd71e_c0de) ^ index)
}

/// Generates the town of a route seed.
pub fn town(rng: &mut ChaCha8Rng) -> Town {
    let rows = 2;
    let cols = rng.gen_range(2..=3usize);
    let sx = rng.gen_range(120.0..170.0f32);
    let sy = rng.gen_range(110.0..160.0f32);
    let limit = rng.gen_range(8.5..13.9f32);
    // Both directions alike so that the two halves of a road line up.
    let sym = |rng: &mut ChaCha8Rng| {
        let (mut s, median) = section(rng, 1, true);
        s.n_bwd = s.n_fwd;
        s.park_bwd = s.park_fwd;
        (s, median)
    };
    let row_sec: Vec<_> = (0..rows).map(|_| sym(rng)).collect();
    let col_sec: Vec<_> = (0..cols).map(|_| sym(rng)).collect();
    let mut world = World::empty(roads::Topology::FourWay, limit);
    let mut junctions = vec![];
    let mut lane_junction = vec![];
    for (r, rs) in row_sec.iter().enumerate() {
        for (c, cs) in col_sec.iter().enumerate() {
            let signals = rng.gen_bool(0.5).then(|| {
                let (gm, gc) = (rng.gen_range(8.0..20.0), rng.gen_range(8.0..20.0));
                let cycle = gm + gc + 2.0 * (roads::SignalPlan::AMBER + roads::SignalPlan::ALL_RED);
                roads::SignalPlan {
                    green_main: gm,
                    green_cross: gc,
                    offset: rng.gen_range(0.0..cycle),
                }
            });
            let spec = JunctionSpec {
                kind: JunctionKind::FourWay,
                main: rs.0,
                cross: cs.0,
                box_dist: 0.0,
                margin: rng.gen_range(3.0..6.0),
                speed_limit: limit,
                main_major: rng.gen_bool(0.7),
                signals,
            };
            let shape = JunctionShape {
                median: [rs.1, cs.1],
                ..Default::default()
            };
            // Arms W, N, E, S (`roads::arm_headings`).
            let len = |ai: usize, d: f32| {
                let (neighbour, half) = match ai {
                    0 => (c > 0, sx / 2.0),
                    1 => (r + 1 < rows, sy / 2.0),
                    2 => (c + 1 < cols, sx / 2.0),
                    _ => (r > 0, sy / 2.0),
                };
                if neighbour {
                    half - d
                } else {
                    OUTER_ARM_M
                }
            };
            let jw = roads::junction_arms(&spec, &shape, Some(&len));
            let center = jw.junction.as_ref().map_or([0.0, 0.0], |j| j.center);
            let at = [c as f32 * sx, r as f32 * sy];
            let n = jw.lanes.len();
            let conn: Vec<bool> = jw.lanes.iter().map(|l| l.in_intersection).collect();
            let (_, j) = world.append(jw, sub(at, center));
            let ji = junctions.len();
            lane_junction.extend((0..n).map(|k| conn[k].then_some(ji)));
            junctions.push(j.expect("a junction world has its junction"));
        }
    }
    link_halves(&mut world);
    let has_pred: Vec<bool> = {
        let mut v = vec![false; world.lanes.len()];
        for l in &world.lanes {
            for &s in &l.successors {
                v[s as usize] = true;
            }
        }
        v
    };
    let entries = (0..world.lanes.len() as u32)
        .filter(|&l| !has_pred[l as usize])
        .collect();
    let mut placed: Vec<Placed> = vec![];
    let mut parked = vec![];
    agents::parked_cars(&world, rng, None, &mut placed, &mut parked);
    let conflicts = lane_conflicts(&world, &lane_junction);
    Town {
        world,
        junctions,
        lane_junction,
        entries,
        grid: (rows, cols),
        parked,
        conflicts,
    }
}

/// Joins the lane ends that meet halfway between two junctions.
fn link_halves(w: &mut World) {
    let n = w.lanes.len();
    for a in 0..n {
        if w.lanes[a].in_intersection {
            continue;
        }
        let ca = &w.lanes[a].centerline;
        let end = ca[ca.len() - 1];
        for b in 0..n {
            let cb = &w.lanes[b].centerline;
            if a != b && !w.lanes[b].in_intersection && dist(cb[0], end) < 0.3 {
                w.lanes[a].successors.push(b as u32);
            }
        }
    }
}

/// A random route through `town`: from an entry lane, random turns at the
/// junctions, until the length drawn in [ROUTE_MIN_M, ROUTE_MAX_M] is
/// reached; None when the walk dead-ends first.
pub fn route(town: &Town, rng: &mut ChaCha8Rng) -> Option<Route> {
    let w = &town.world;
    let target = rng.gen_range(ROUTE_MIN_M..ROUTE_MAX_M);
    let first = town.entries[rng.gen_range(0..town.entries.len())];
    let mut lanes = vec![first];
    let mut total = roads::lane_length(w, first);
    // The world's random walk, extended from its last lane until long enough.
    while total < target + 10.0 {
        let last = lanes[lanes.len() - 1];
        let more = agents::random_lanes(w, last, target + 10.0 - total, rng);
        if more.len() < 2 {
            return None;
        }
        for &l in &more[1..] {
            total += roads::lane_length(w, l);
            lanes.push(l);
        }
    }
    let full = roads::chain(w, &lanes);
    let line = roads::sub_line(&full, 0.0, target, 1.0);
    let mut turns = vec![];
    let mut s = 0.0;
    for &l in &lanes {
        let info = w.info[l as usize];
        if w.lane(l).in_intersection && s < target {
            let len = roads::lane_length(w, l);
            turns.push((s, s + len, info.turn.unwrap_or(Command::Straight)));
        }
        s += roads::lane_length(w, l);
    }
    Some(Route {
        lanes,
        line,
        length: target,
        turns,
    })
}

/// Town and route of route seed `seed`: towns whose walk dead-ends early
/// are redrawn from the same stream (deterministically).
pub fn town_and_route(seed: u64) -> (Town, Route) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    loop {
        let t = town(&mut rng);
        for _ in 0..8 {
            if let Some(r) = route(&t, &mut rng) {
                return (t, r);
            }
        }
    }
}

/// Point of `line` nearest to `p` within a window, as (arc length, signed lateral).
pub fn project_window(line: &[P2], p: P2, s_lo: f32, s_hi: f32) -> Option<(f32, f32)> {
    let s = geom::arc_lengths(line);
    let i0 = s.partition_point(|&x| x < s_lo).saturating_sub(1);
    let i1 = (s.partition_point(|&x| x <= s_hi) + 1).min(line.len());
    if i1 < i0 + 2 {
        return None;
    }
    let pr = geom::project(&line[i0..i1], p)?;
    Some((pr.s + s[i0], pr.lateral))
}
