//! Placing agents in a world: parked cars, static obstacles, stopped and
//! moving vehicles on lanes (through junctions too), walking and crossing
//! pedestrians. Placement keeps initial situations physically possible: no
//! overlaps, and a follower always has room to brake comfortably for what
//! is ahead of it in its lane.

use super::roads::{self, World};
use super::scene::AgentKind;
use super::sim::{Actor, Path, Pedestrian, SimAgent, Vehicle};
use crate::fmath::DetMath;
use crate::geom::{self, add, point_at, scale, Obb, P2};
use rand::Rng;
use rand_chacha::ChaCha8Rng;

/// An object already placed, for the placement checks.
pub struct Placed {
    pub obb: Obb,
    pub v: f32,
    /// Path and arc length for objects that drive.
    pub path: Option<(Path, f32)>,
}

/// Whether `b` sits ahead in `a`'s path closer than `a` can comfortably stop for it.
fn too_close_ahead(a: &Placed, b: &Placed) -> bool {
    let Some((path, s)) = &a.path else {
        return false;
    };
    let s = *s;
    let Some((sb, lat)) = path.project(b.obb.center, s, s + 90.0) else {
        return false;
    };
    if sb <= s || lat.abs() > a.obb.width / 2.0 + b.obb.width.max(b.obb.length * 0.5) / 2.0 + 0.6 {
        return false;
    }
    let gap = sb - s - (a.obb.length + b.obb.length) / 2.0;
    let need = (a.v * a.v - b.v * b.v).max(0.0) / (2.0 * 2.5) + 4.0 + 0.8 * a.v;
    gap < need
}

/// Whether `cand` can be added next to `placed`.
pub fn fits(cand: &Placed, placed: &[Placed]) -> bool {
    let grown = Obb {
        length: cand.obb.length + 1.5,
        width: cand.obb.width + 0.6,
        ..cand.obb
    };
    placed.iter().all(|p| {
        !grown.intersects(&p.obb) && !too_close_ahead(cand, p) && !too_close_ahead(p, cand)
    })
}

fn vehicle_size(rng: &mut ChaCha8Rng) -> (f32, f32) {
    if rng.gen_bool(0.1) {
        (rng.gen_range(7.0..10.5), rng.gen_range(2.3..2.55))
    } else {
        (rng.gen_range(4.0..5.2), rng.gen_range(1.7..2.0))
    }
}

/// Parked cars along the parking strips; with `block_from` = Some(s), one car
/// in the ego's strip past arc length s sticks out into the lane by 0.35–1.25 m.
pub fn parked_cars(
    world: &World,
    rng: &mut ChaCha8Rng,
    block_from: Option<f32>,
    placed: &mut Vec<Placed>,
    out: &mut Vec<SimAgent>,
) {
    let mut blocked = block_from.is_none();
    let block_from = block_from.unwrap_or(f32::INFINITY);
    for (k, strip) in world.parking.iter().enumerate() {
        let ego_strip = world.ego_strip == Some(k);
        let occupancy = rng.gen_range(0.2..0.8);
        let len = geom::polyline_length(&strip.line);
        let mut s = rng.gen_range(1.0..8.0);
        while s < len - 4.0 {
            let (l, w) = (rng.gen_range(4.0..5.0), rng.gen_range(1.75..1.95));
            let c_s = s + l / 2.0;
            s += l + rng.gen_range(0.8..3.0);
            if !rng.gen_bool(occupancy) {
                continue;
            }
            let Some((p, h)) = point_at(&strip.line, c_s) else {
                continue;
            };
            if world
                .crosswalks
                .iter()
                .any(|c| geom::project(&[c.a, c.b], p).is_some_and(|q| q.distance < 5.0))
            {
                continue;
            }
            let shift = if !blocked && ego_strip && c_s > block_from && rng.gen_bool(0.5) {
                blocked = true;
                rng.gen_range(0.6..1.5)
            } else {
                rng.gen_range(-0.15..0.15)
            };
            let c = add(p, scale([-h.dsin(), h.dcos()], shift));
            let obb = Obb {
                center: c,
                heading: h + rng.gen_range(-0.03..0.03),
                length: l,
                width: w,
            };
            place_still_vehicle(obb, placed, out);
        }
    }
}

/// Cones or a barrier at the kerb of `lane`, sticking into it by 0.2–0.9 m,
/// between `s_lo` and `s_hi` along it.
pub fn kerb_obstacles(
    world: &World,
    lane: u32,
    s_lo: f32,
    s_hi: f32,
    rng: &mut ChaCha8Rng,
    placed: &mut Vec<Placed>,
    out: &mut Vec<SimAgent>,
) {
    let ln = world.lane(lane);
    let len = geom::polyline_length(&ln.centerline);
    if s_hi.min(len - 5.0) <= s_lo {
        return;
    }
    let s0 = rng.gen_range(s_lo..s_hi.min(len - 5.0));
    let intrude = rng.gen_range(0.2..0.9);
    let (items, size, step) = if rng.gen_bool(0.6) {
        (rng.gen_range(3..=5), (0.4, 0.4), rng.gen_range(1.5..3.0))
    } else {
        (1, (2.5, 0.45), 0.0)
    };
    for i in 0..items {
        let Some((p, h)) = point_at(&ln.centerline, s0 + i as f32 * step) else {
            continue;
        };
        let lat = -ln.width / 2.0 + intrude - size.1 / 2.0;
        let obb = Obb {
            center: add(p, scale([-h.dsin(), h.dcos()], lat)),
            heading: h,
            length: size.0,
            width: size.1,
        };
        let cand = Placed {
            obb,
            v: 0.0,
            path: None,
        };
        if fits(&cand, placed) {
            placed.push(cand);
            out.push(SimAgent {
                kind: AgentKind::StaticObject,
                length: size.0,
                width: size.1,
                actor: Actor::Still(obb),
            });
        }
    }
}

/// A random lane sequence starting with `first`, long enough for `needed` metres.
pub fn random_lanes(world: &World, first: u32, needed: f32, rng: &mut ChaCha8Rng) -> Vec<u32> {
    let mut lanes = vec![first];
    let mut total = roads::lane_length(world, first);
    while total < needed && lanes.len() < 6 {
        let succ = &world.lane(lanes[lanes.len() - 1]).successors;
        if succ.is_empty() {
            break;
        }
        let next = succ[rng.gen_range(0..succ.len())];
        total += roads::lane_length(world, next);
        lanes.push(next);
    }
    lanes
}

/// Whether a world point is inside the area scenes keep (ego near the origin).
fn in_area(p: P2) -> bool {
    (-35.0..125.0).contains(&p[0]) && p[1].abs() < 62.0
}

/// Up to `count` moving (or, with `stopped_prob`, stopped) vehicles on random lanes.
pub fn vehicles(
    world: &World,
    count: usize,
    stopped_prob: f64,
    rng: &mut ChaCha8Rng,
    placed: &mut Vec<Placed>,
    out: &mut Vec<SimAgent>,
) {
    let lanes: Vec<u32> = world
        .lanes
        .iter()
        .filter(|l| !l.in_intersection)
        .map(|l| l.id)
        .collect();
    vehicles_on(world, &lanes, count, stopped_prob, rng, placed, out);
}

/// Oncoming traffic for a left turn: up to `count` vehicles on the incoming
/// lanes of the arm opposite the ego's (arm 0), so the expert has gaps to wait for.
pub fn oncoming(
    world: &World,
    count: usize,
    rng: &mut ChaCha8Rng,
    placed: &mut Vec<Placed>,
    out: &mut Vec<SimAgent>,
) {
    let Some(j) = &world.junction else { return };
    let Some(ego_arm) = j.arms.first() else {
        return;
    };
    let lanes: Vec<u32> = j
        .arms
        .iter()
        .filter(|a| geom::wrap_angle(a.heading - ego_arm.heading).abs() > 2.4)
        .flat_map(|a| a.incoming.iter().copied())
        .collect();
    vehicles_on(world, &lanes, count, 0.0, rng, placed, out);
}

/// [`vehicles`] on the given lanes.
fn vehicles_on(
    world: &World,
    lanes: &[u32],
    count: usize,
    stopped_prob: f64,
    rng: &mut ChaCha8Rng,
    placed: &mut Vec<Placed>,
    out: &mut Vec<SimAgent>,
) {
    if lanes.is_empty() {
        return;
    }
    let mut made = 0;
    for _ in 0..count * 4 {
        if made >= count {
            break;
        }
        let lane = lanes[rng.gen_range(0..lanes.len())];
        let len = roads::lane_length(world, lane);
        if len < 12.0 {
            continue;
        }
        let s = rng.gen_range(3.0..len - 3.0);
        let ids = random_lanes(world, lane, s + 100.0, rng);
        let line = roads::chain(world, &ids);
        let (l, w) = vehicle_size(rng);
        let v0 = world.speed_limit * rng.gen_range(0.7..1.05);
        let path = Path::new(&line, v0, world, &ids);
        let (p, h) = path.at(s);
        if !in_area(p) {
            continue;
        }
        if let Some(j) = &world.junction {
            if geom::point_in_polygon(&j.polygon, p) {
                continue;
            }
        }
        let stopped = rng.gen_bool(stopped_prob);
        let v = if stopped || rng.gen_bool(0.1) {
            0.0
        } else {
            (v0 * rng.gen_range(0.5..1.0)).min(path.vcap(s))
        };
        let v = super::sim::signal_speed_cap(world, &path, s, l, v);
        let obb = Obb {
            center: p,
            heading: h,
            length: l,
            width: w,
        };
        let cand = Placed {
            obb,
            v,
            path: if stopped {
                None
            } else {
                Some((path.clone(), s))
            },
        };
        if !fits(&cand, placed) {
            continue;
        }
        made += 1;
        if stopped {
            placed.push(cand);
            out.push(SimAgent {
                kind: AgentKind::Vehicle,
                length: l,
                width: w,
                actor: Actor::Still(obb),
            });
        } else {
            placed.push(cand);
            out.push(moving_vehicle(path, s, v, v0, l, w));
        }
    }
}

/// Bicycle frame with rider, length × width (m).
pub const BICYCLE_SIZE: (f32, f32) = (1.8, 0.7);
/// Distance of a cyclist's centre from the lane's right edge (m).
const BICYCLE_EDGE_M: f32 = 0.6;

/// Whether `lane` is the rightmost of its direction: no other lane runs
/// the same way one lane width to its right (at its middle).
fn kerb_side(world: &World, lane: u32) -> bool {
    let l = world.lane(lane);
    let len = geom::polyline_length(&l.centerline);
    let Some((mid, h)) = point_at(&l.centerline, 0.5 * len) else {
        return false;
    };
    let right = add(mid, scale([h.dsin(), -h.dcos()], l.width));
    !world.lanes.iter().any(|o| {
        o.id != lane
            && !o.in_intersection
            && geom::project(&o.centerline, right).is_some_and(|p| {
                p.lateral.abs() < 0.5 * o.width && geom::wrap_angle(p.heading - h).abs() < 0.5
            })
    })
}

/// Up to `count` cyclists riding in bike lanes, else near the right edge of
/// rightmost lanes (through junctions too) at 3–7 m/s, as IDM road users: vehicles in the
/// lane queue behind them, as on a road without room to overtake.
pub fn bicycles(
    world: &World,
    count: usize,
    rng: &mut ChaCha8Rng,
    placed: &mut Vec<Placed>,
    out: &mut Vec<SimAgent>,
) {
    let lanes: Vec<u32> = world
        .lanes
        .iter()
        .filter(|l| !l.in_intersection && kerb_side(world, l.id))
        .map(|l| l.id)
        .collect();
    if lanes.is_empty() {
        return;
    }
    let (l, w) = BICYCLE_SIZE;
    let mut made = 0;
    for _ in 0..count * 4 {
        if made >= count {
            break;
        }
        let lane = lanes[rng.gen_range(0..lanes.len())];
        let len = roads::lane_length(world, lane);
        if len < 12.0 {
            continue;
        }
        let s = rng.gen_range(3.0..len - 3.0);
        let ids = random_lanes(world, lane, s + 60.0, rng);
        // In the bike lane when there is one, at the right of a bus lane,
        // else near the lane's right edge.
        let strip = world.info[lane as usize].kerb_strip;
        let half = 0.5 * world.lane(lane).width;
        let edge = match strip {
            s if s > 0.0 && s < 2.5 => half + 0.5 * s,
            s if s > 0.0 => half + s - BICYCLE_EDGE_M,
            _ => half - BICYCLE_EDGE_M,
        };
        let line = geom::offset_polyline(&roads::chain(world, &ids), -edge);
        let v0 = rng.gen_range(3.0..7.0);
        let path = Path::new(&line, v0, world, &ids);
        let (p, h) = path.at(s);
        if !in_area(p)
            || world
                .junction
                .as_ref()
                .is_some_and(|j| geom::point_in_polygon(&j.polygon, p))
        {
            continue;
        }
        let v = (v0 * rng.gen_range(0.6..1.0)).min(path.vcap(s));
        let v = super::sim::signal_speed_cap(world, &path, s, l, v);
        let cand = Placed {
            obb: Obb {
                center: p,
                heading: h,
                length: l,
                width: w,
            },
            v,
            path: Some((path.clone(), s)),
        };
        if !fits(&cand, placed) {
            continue;
        }
        made += 1;
        placed.push(cand);
        let mut a = moving_vehicle(path, s, v, v0, l, w);
        a.kind = AgentKind::Bicycle;
        out.push(a);
    }
}

/// An IDM vehicle `l` × `w` at arc length `s` of `path`, at `v` toward `v0`.
fn moving_vehicle(path: Path, s: f32, v: f32, v0: f32, l: f32, w: f32) -> SimAgent {
    SimAgent {
        kind: AgentKind::Vehicle,
        length: l,
        width: w,
        actor: Actor::Vehicle(Vehicle {
            path,
            s,
            v,
            v0,
            length: l,
            width: w,
            committed: false,
            hold: 0.0,
        }),
    }
}

/// A stopped vehicle ahead of the ego in its lane (`path` at arc length `s_lo..s_hi`).
pub fn stopped_ahead(
    path: &Path,
    s_lo: f32,
    s_hi: f32,
    rng: &mut ChaCha8Rng,
    placed: &mut Vec<Placed>,
    out: &mut Vec<SimAgent>,
) {
    if s_hi <= s_lo {
        return;
    }
    let s = rng.gen_range(s_lo..s_hi);
    let (l, w) = vehicle_size(rng);
    let (p, h) = path.at(s);
    let obb = Obb {
        center: p,
        heading: h,
        length: l,
        width: w,
    };
    place_still_vehicle(obb, placed, out);
}

/// Adds a standing vehicle with box `obb` unless it overlaps what is placed.
fn place_still_vehicle(obb: Obb, placed: &mut Vec<Placed>, out: &mut Vec<SimAgent>) {
    let cand = Placed {
        obb,
        v: 0.0,
        path: None,
    };
    if fits(&cand, placed) {
        placed.push(cand);
        out.push(SimAgent {
            kind: AgentKind::Vehicle,
            length: obb.length,
            width: obb.width,
            actor: Actor::Still(obb),
        });
    }
}

/// Pedestrians: `walkers` along walkways, and at each crosswalk with
/// probability `cross_prob` one to three who cross after a delay.
pub fn pedestrians(
    world: &World,
    walkers: usize,
    cross_prob: f64,
    rng: &mut ChaCha8Rng,
    out: &mut Vec<SimAgent>,
) {
    let size = |rng: &mut ChaCha8Rng| rng.gen_range(0.45..0.7);
    for _ in 0..walkers {
        if world.walkways.is_empty() {
            break;
        }
        let mut line = world.walkways[rng.gen_range(0..world.walkways.len())].clone();
        if rng.gen_bool(0.5) {
            line.reverse();
        }
        let len = geom::polyline_length(&line);
        if len < 6.0 {
            continue;
        }
        let s = rng.gen_range(1.0..len - 2.0);
        if !point_at(&line, s).is_some_and(|(p, _)| in_area(p)) {
            continue;
        }
        let d = size(rng);
        let speed = if rng.gen_bool(0.15) {
            0.0
        } else {
            rng.gen_range(0.9..1.7)
        };
        out.push(SimAgent {
            kind: AgentKind::Pedestrian,
            length: d,
            width: d,
            actor: Actor::Pedestrian(Pedestrian {
                line,
                s,
                speed,
                t_start: 0.0,
                crosswalk: None,
                started: true,
            }),
        });
    }
    for (ci, c) in world.crosswalks.iter().enumerate() {
        if !rng.gen_bool(cross_prob) || !in_area(c.a) {
            continue;
        }
        let n = rng.gen_range(1..=3);
        let dir = geom::sub(c.b, c.a);
        let nrm = scale([-dir[1], dir[0]], 1.0 / geom::norm(dir).max(1e-6));
        for k in 0..n {
            let off = scale(nrm, rng.gen_range(-1.0..1.0));
            let along = scale(dir, 1.0 / geom::norm(dir).max(1e-6));
            let (a, b) = if rng.gen_bool(0.5) {
                (c.a, c.b)
            } else {
                (c.b, c.a)
            };
            let back = if a == c.a {
                -0.8 * k as f32
            } else {
                0.8 * k as f32
            };
            let start = add(add(a, off), scale(along, back));
            let d = size(rng);
            out.push(SimAgent {
                kind: AgentKind::Pedestrian,
                length: d,
                width: d,
                actor: Actor::Pedestrian(Pedestrian {
                    line: vec![start, add(b, off)],
                    s: 0.0,
                    speed: rng.gen_range(1.0..1.6),
                    t_start: rng.gen_range(0.0..3.5),
                    crosswalk: Some(ci),
                    started: false,
                }),
            });
        }
    }
}

/// A queue on `path` ahead of the ego's front bumper at arc length `front_s`
/// (queues at lights, congestion, stop-and-go): up to `n` vehicles, the
/// nearest `gap` metres ahead, then bumper to bumper with 1.5–4 m gaps, all
/// at `v`. The head waits `hold` seconds and the rest follow it by IDM (a
/// signal ahead gates them as usual). They skip the usual clearance check
/// against the ego, since standing close to it is the point, but not the
/// overlap check; a vehicle whose centre would fall in `keep_out` (arc
/// lengths, e.g. the junction box) ends the queue there. Returns how many
/// were placed.
#[allow(clippy::too_many_arguments)]
pub fn queue_ahead(
    path: &Path,
    front_s: f32,
    gap: f32,
    n: usize,
    v: f32,
    hold: f32,
    keep_out: Option<(f32, f32)>,
    rng: &mut ChaCha8Rng,
    placed: &mut Vec<Placed>,
    out: &mut Vec<SimAgent>,
) -> usize {
    let mut rear = front_s + gap;
    let mut made = 0;
    let v0 = rng.gen_range(8.0..13.0);
    for _ in 0..n {
        let (l, w) = vehicle_size(rng);
        let s = rear + l / 2.0;
        if s + l / 2.0 > path.len() - 2.0 || keep_out.is_some_and(|(a, b)| s > a && s < b) {
            break;
        }
        let (p, h) = path.at(s);
        let obb = Obb {
            center: p,
            heading: h,
            length: l,
            width: w,
        };
        let grown = Obb {
            length: l + 0.6,
            width: w + 0.3,
            ..obb
        };
        if placed.iter().any(|q| grown.intersects(&q.obb)) {
            break;
        }
        placed.push(Placed {
            obb,
            v,
            path: Some((path.clone(), s)),
        });
        out.push(moving_vehicle(path.clone(), s, v, v0, l, w));
        made += 1;
        rear = s + l / 2.0 + rng.gen_range(1.5..4.0);
    }
    // Placed from the ego outwards: the last one is the head.
    if let Some(SimAgent {
        actor: Actor::Vehicle(head),
        ..
    }) = out.last_mut().filter(|_| made > 0)
    {
        head.hold = hold;
    }
    made
}
