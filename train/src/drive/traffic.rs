//! Reactive town traffic at 10 Hz with the world simulation's own pieces
//! (`world::sim`): IDM vehicles following the nearest leader (the ego
//! included), the junction right-of-way gate per junction, signals,
//! pedestrians crossing at crosswalks when the traffic can stop.

use super::town::Town;
use crate::fmath::DetMath;
use crate::geom::{self, Obb};
use crate::world::agents::{self, Placed};
use crate::world::idm::Idm;
use crate::world::roads;
use crate::world::sim::{self, Actor, Gate, JunctionPass, Obj, Path, Pedestrian};
use diffrefiner::config::{EGO_LENGTH_M, EGO_WIDTH_M};
use diffrefiner::Command;
use rand::Rng;
use rand_chacha::ChaCha8Rng;

/// A junction crossing of a path, with its junction.
#[derive(Debug, Clone, Copy)]
pub struct Pass {
    pub junction: usize,
    pub pass: JunctionPass,
}

/// The passes of `path` (built from `lanes`): one per connector lane.
pub fn passes(town: &Town, path: &Path, lanes: &[u32]) -> Vec<Pass> {
    let w = &town.world;
    let mut out = vec![];
    let mut s0 = 0.0;
    for &l in lanes {
        let len = roads::lane_length(w, l);
        if let (Some(j), Some(arm)) = (town.lane_junction[l as usize], w.info[l as usize].arm) {
            let poly = &town.junctions[j].polygon;
            let n = path.pts.len();
            let ds = path.len() / (n.max(2) - 1) as f32;
            let lo = ((s0 - 25.0) / ds).max(0.0) as usize;
            let hi = (((s0 + len + 25.0) / ds) as usize).min(n);
            let inside: Vec<usize> = (lo..hi)
                .filter(|&i| geom::point_in_polygon(poly, path.pts[i]))
                .collect();
            if let (Some(&a), Some(&b)) = (inside.first(), inside.last()) {
                out.push(Pass {
                    junction: j,
                    pass: JunctionPass {
                        s_in: a as f32 * ds,
                        s_out: b as f32 * ds,
                        arm,
                        turn: w.info[l as usize].turn.unwrap_or(Command::Straight),
                        major: town.junctions[j].arms[arm].major,
                    },
                });
            }
        }
        s0 += len;
    }
    out
}

/// Whether the movements `a` and `b` through `j` can meet: not from the
/// same arm (a queue), not two right turns, not straight/right from opposite arms.
fn conflict(j: &roads::Junction, a: &JunctionPass, b: &JunctionPass) -> bool {
    if a.arm == b.arm || (a.turn == Command::Right && b.turn == Command::Right) {
        return false;
    }
    let opposite = geom::wrap_angle(j.arms[a.arm].nominal - j.arms[b.arm].nominal).abs() > 3.0;
    !(opposite && a.turn != Command::Left && b.turn != Command::Left)
}

/// Something that follows a path through the junctions (a car or the ego).
#[derive(Debug, Clone)]
pub struct Mover {
    pub path: Path,
    pub passes: Vec<Pass>,
    /// Box centre's arc length, speed.
    pub s: f32,
    pub v: f32,
    pub length: f32,
    /// Committed to the current pass.
    pub committed: bool,
    /// Index of the first pass not yet left.
    pub next: usize,
}

impl Mover {
    /// The pass not yet left (advances past the ones behind).
    fn current(&mut self) -> Option<Pass> {
        while self
            .passes
            .get(self.next)
            .is_some_and(|p| self.s - self.length / 2.0 > p.pass.s_out)
        {
            self.next += 1;
            self.committed = false;
        }
        self.passes.get(self.next).copied()
    }
}

/// A traffic car.
#[derive(Debug, Clone)]
pub struct Car {
    pub m: Mover,
    pub v0: f32,
    pub width: f32,
    /// Off the map, waiting to re-enter.
    pub parked_out: bool,
    /// Seconds it has stood waiting for right of way.
    pub waited: f32,
}

/// The moving world around the ego.
pub struct Traffic {
    pub cars: Vec<Car>,
    pub peds: Vec<Pedestrian>,
    /// Parked cars and obstacles.
    pub still: Vec<Obb>,
    /// Next spawn time per crosswalk.
    ped_next: Vec<f32>,
    rng: ChaCha8Rng,
}

/// What the gate said for the ego this step.
#[derive(Debug, Clone, Copy, Default)]
pub struct EgoGate {
    /// Bumper gap to the virtual stop the rules impose now (None = may go).
    pub stop: Option<f32>,
    /// The stop is for a signal (amber/red) rather than right of way.
    pub signal: bool,
}

/// Waiting time after which a car takes its turn, seconds.
pub const FORCE_AFTER_S: f32 = 6.0;

const PED_SIZE: (f32, f32) = (0.6, 0.6);

fn car_path(town: &Town, first: u32, rng: &mut ChaCha8Rng) -> (Vec<u32>, Path) {
    let w = &town.world;
    let mut lanes = vec![first];
    let mut total = roads::lane_length(w, first);
    while total < 400.0 {
        let more = agents::random_lanes(w, lanes[lanes.len() - 1], 400.0 - total, rng);
        if more.len() < 2 {
            break;
        }
        for &l in &more[1..] {
            total += roads::lane_length(w, l);
            lanes.push(l);
        }
    }
    let path = Path::new(&roads::chain(w, &lanes), w.speed_limit, w, &lanes);
    (lanes, path)
}

fn new_car(town: &Town, first: u32, s: f32, rng: &mut ChaCha8Rng) -> Car {
    let (lanes, path) = car_path(town, first, rng);
    let passes = passes(town, &path, &lanes);
    let big = rng.gen_bool(0.1);
    let (l, w) = if big {
        (rng.gen_range(7.0..10.0), rng.gen_range(2.3..2.5))
    } else {
        (rng.gen_range(4.0..5.2), rng.gen_range(1.7..2.0))
    };
    let v0 = town.world.speed_limit * rng.gen_range(0.8..1.05);
    Car {
        m: Mover {
            path,
            passes,
            s,
            v: 0.0,
            length: l,
            committed: false,
            next: 0,
        },
        v0,
        width: w,
        parked_out: false,
        waited: 0.0,
    }
}

/// A car's box.
pub fn car_box(c: &Car) -> Obb {
    car_obb(c)
}

fn car_obb(c: &Car) -> Obb {
    let (p, h) = c.m.path.at(c.m.s);
    Obb {
        center: p,
        heading: h,
        length: c.m.length,
        width: c.width,
    }
}

/// Pedestrian box.
pub fn ped_obb(p: &Pedestrian) -> Obb {
    let (q, h) = geom::point_at(&p.line, p.s).unwrap_or((p.line[0], 0.0));
    Obb {
        center: q,
        heading: h,
        length: PED_SIZE.0,
        width: PED_SIZE.1,
    }
}

/// Whether a pedestrian is on its way across.
pub fn ped_moving(p: &Pedestrian) -> bool {
    p.started && p.s < geom::polyline_length(&p.line)
}

impl Traffic {
    /// Cars spread over the road lanes (about one per `spacing` metres of
    /// lane), none within 40 m of the ego's start; no pedestrians yet.
    pub fn new(town: &Town, ego_start: Obb, mut rng: ChaCha8Rng) -> Self {
        let w = &town.world;
        let spacing = rng.gen_range(35.0..70.0f32);
        let mut placed: Vec<Placed> = vec![Placed {
            obb: Obb {
                length: 80.0,
                width: 12.0,
                ..ego_start
            },
            v: 0.0,
            path: None,
        }];
        let still: Vec<Obb> = town
            .parked
            .iter()
            .filter_map(|a| match &a.actor {
                Actor::Still(o) => Some(*o),
                _ => None,
            })
            .collect();
        placed.extend(still.iter().map(|o| Placed {
            obb: *o,
            v: 0.0,
            path: None,
        }));
        let mut cars = vec![];
        for l in 0..w.lanes.len() as u32 {
            if w.lane(l).in_intersection {
                continue;
            }
            let len = roads::lane_length(w, l);
            let mut s = rng.gen_range(0.0..spacing);
            while s < len - 5.0 {
                let mut c = new_car(town, l, s, &mut rng);
                c.m.v = rng.gen_range(0.0..c.v0);
                let obb = car_obb(&c);
                let cand = Placed {
                    obb,
                    v: c.m.v,
                    path: Some((c.m.path.clone(), c.m.s)),
                };
                if agents::fits(&cand, &placed) {
                    placed.push(cand);
                    cars.push(c);
                }
                s += rng.gen_range(0.6..1.4) * spacing;
            }
        }
        Traffic {
            cars,
            peds: vec![],
            still,
            ped_next: (0..w.crosswalks.len())
                .map(|_| rng.gen_range(0.0..20.0))
                .collect(),
            rng,
        }
    }

    /// Objects as vehicles see them: the ego first, then cars, pedestrians, still objects.
    pub fn objects(&self, ego: &Obb, ego_v: f32) -> Vec<Obj> {
        let mut objs = vec![Obj {
            obb: *ego,
            speed: ego_v,
            crossing_ped: false,
            vel: [ego_v * ego.heading.dcos(), ego_v * ego.heading.dsin()],
        }];
        for c in &self.cars {
            let mut obb = car_obb(c);
            if c.parked_out {
                obb.center = [1e6, 1e6];
            }
            let v = c.m.v;
            objs.push(Obj {
                obb,
                speed: v,
                crossing_ped: false,
                vel: [v * obb.heading.dcos(), v * obb.heading.dsin()],
            });
        }
        for p in &self.peds {
            let obb = ped_obb(p);
            let moving = ped_moving(p);
            let v = if moving { p.speed } else { 0.0 };
            objs.push(Obj {
                obb,
                speed: v,
                crossing_ped: moving,
                vel: [v * obb.heading.dcos(), v * obb.heading.dsin()],
            });
        }
        for o in &self.still {
            objs.push(Obj {
                obb: *o,
                speed: 0.0,
                crossing_ped: false,
                vel: [0.0, 0.0],
            });
        }
        objs
    }

    /// One 0.1 s step at time `t`. `ego` is the ego's route mover (its `s`
    /// and `v` set from the actual ego by the caller); returns what the
    /// junction rules said for the ego.
    pub fn step(&mut self, town: &Town, t: f32, ego: &mut Mover, ego_obb: &Obb) -> EgoGate {
        let objs = self.objects(ego_obb, ego.v);
        // Gates per junction: participant 0 is the ego, then the cars.
        let nj = town.junctions.len();
        let mut groups: Vec<Vec<(usize, Gate)>> = vec![vec![]; nj];
        let mut all_gates = vec![];
        let mut paths: Vec<&Path> = vec![];
        let movers: Vec<(usize, Option<Pass>)> = {
            let mut v = vec![(0usize, ego.current())];
            for (i, c) in self.cars.iter_mut().enumerate() {
                if !c.parked_out {
                    v.push((i + 1, c.m.current()));
                }
            }
            v
        };
        for &(i, pass) in &movers {
            let m: &Mover = if i == 0 { ego } else { &self.cars[i - 1].m };
            let g = Gate {
                pass: pass.map(|p| p.pass),
                front: m.s + m.length / 2.0,
                rear: m.s - m.length / 2.0,
                v: m.v,
                committed: m.committed,
            };
            if let Some(p) = pass {
                groups[p.junction].push((i, g));
            }
            all_gates.push(g);
            paths.push(&m.path);
        }
        let mut stops = vec![None; self.cars.len() + 1];
        let mut commits: Vec<(usize, bool)> = vec![];
        let mut ego_gate = EgoGate::default();
        for (j, grp) in groups.iter().enumerate() {
            let mut gates: Vec<Gate> = grp.iter().map(|g| g.1).collect();
            let junction = &town.junctions[j];
            for k in 0..gates.len() {
                let who = grp[k].0;
                let was = gates[k].committed;
                let mut stop = sim::gate(k, &mut gates, Some(junction), t);
                // Over minutes the gate's gaps are not enough: a new
                // commitment also waits for every conflicting participant
                // already committed and not yet out of the box (clearing
                // after amber, two minor arms starting together).
                if !was
                    && gates[k].committed
                    && gates[k].front <= gates[k].pass.map_or(0.0, |p| p.s_in)
                {
                    let me = gates[k].pass.expect("grouped by pass");
                    let busy = gates.iter().enumerate().any(|(o, g)| {
                        o != k
                            && g.committed
                            && g.pass.is_some_and(|p| {
                                // Only those at their stop line or past it: a
                                // committed car queued further back moves only
                                // when its queue does.
                                g.front > p.s_in - roads::STOP_LINE_DIST - 2.0
                                    && g.rear < p.s_out
                                    && conflict(junction, &me, &p)
                            })
                    });
                    if busy {
                        gates[k].committed = false;
                        stop = Some(me.s_in - roads::STOP_LINE_DIST - gates[k].front + 1.0);
                    }
                }
                stops[who] = stop;
                if who == 0 && stop.is_some() {
                    let pass = gates[k].pass.expect("grouped by pass");
                    let aspect = junction.aspect(pass.arm, t);
                    ego_gate = EgoGate {
                        stop,
                        signal: aspect.is_some_and(|a| a != roads::Aspect::Green),
                    };
                }
            }
            for (k, g) in gates.iter().enumerate() {
                commits.push((grp[k].0, g.committed));
            }
        }
        let clear: Vec<bool> = (0..town.world.crosswalks.len())
            .map(|c| sim::crossing_clear(c, &all_gates, &paths))
            .collect();
        for (who, c) in commits {
            if who == 0 {
                ego.committed = c;
            } else {
                self.cars[who - 1].m.committed = c;
            }
        }
        // The world's rules are made for 4 s scenes: over minutes, two
        // cars can wait for each other for ever (opposite left turns, a
        // queue read as approaching). A car that has waited FORCE_AFTER_S
        // at its stop takes its turn, like a driver would; the others then
        // see it in the box and yield. Signals still hold it (the gate's
        // signal check comes first).
        let box_busy: Vec<bool> = (0..nj)
            .map(|j| {
                groups[j].iter().any(|(who, g)| {
                    let committed = if *who == 0 {
                        ego.committed
                    } else {
                        self.cars[who - 1].m.committed
                    };
                    committed && g.pass.is_some_and(|p| g.front > p.s_in && g.rear < p.s_out)
                })
            })
            .collect();
        for (i, c) in self.cars.iter_mut().enumerate() {
            let busy =
                c.m.passes
                    .get(c.m.next)
                    .is_some_and(|p| box_busy[p.junction]);
            if stops[i + 1].is_some() && c.m.v < 0.3 && !busy {
                c.waited += sim::DT;
                if c.waited > FORCE_AFTER_S {
                    c.m.committed = true;
                    c.waited = 0.0;
                }
            } else {
                c.waited = 0.0;
            }
        }
        // The ego itself commits once its front is in the box.
        if let Some(p) = ego.current() {
            if ego.s + ego.length / 2.0 > p.pass.s_in {
                ego.committed = true;
            }
        }
        // Cars: IDM toward the nearest of leader and stop.
        for i in 0..self.cars.len() {
            let c = &self.cars[i];
            if c.parked_out {
                continue;
            }
            let m = &c.m;
            // Inside a box, a car does not wait for a crossing car of a
            // higher index in the same box: two crossing cars that each
            // see the other ahead would otherwise stand there for ever
            // (the world's 4 s scenes never get there). The ego is never
            // ignored.
            let me = objs[i + 1].obb;
            let boxed = town
                .junctions
                .iter()
                .position(|j| geom::point_in_polygon(&j.polygon, me.center));
            let view;
            let seen: &[Obj] = match boxed {
                Some(jb) => {
                    let poly = &town.junctions[jb].polygon;
                    let mut v = objs.clone();
                    for (k, o) in v
                        .iter_mut()
                        .enumerate()
                        .take(self.cars.len() + 1)
                        .skip(i + 2)
                    {
                        let crossing = geom::wrap_angle(o.obb.heading - me.heading).abs() > 0.7;
                        if crossing && geom::point_in_polygon(poly, o.obb.center) {
                            let _ = k;
                            o.obb.center = [1e6, 1e6];
                        }
                    }
                    view = v;
                    &view
                }
                None => &objs,
            };
            let mut lead = sim::leader(&m.path, m.s, m.length, c.width, i + 1, seen);
            if let Some(stop) = stops[i + 1] {
                if lead.is_none_or(|l| stop < l.0) {
                    lead = Some((stop, 0.0));
                }
            }
            let v0 = m.path.vcap(m.s + m.v * 0.5).min(c.v0);
            let a = Idm::CAR
                .accel(m.v, v0, lead)
                .clamp(-6.0, Idm::CAR.a_max)
                .max(-m.v / sim::DT);
            let c = &mut self.cars[i];
            c.m.s += c.m.v * sim::DT + 0.5 * a * sim::DT * sim::DT;
            c.m.v = (c.m.v + a * sim::DT).max(0.0);
        }
        // Cars at their path's end leave; they come back at a free entry.
        for i in 0..self.cars.len() {
            let end = self.cars[i].m.path.len() - self.cars[i].m.length / 2.0;
            if self.cars[i].m.s >= end {
                self.cars[i].parked_out = true;
            }
            if self.cars[i].parked_out && self.rng.gen_bool(0.1) {
                let first = town.entries[self.rng.gen_range(0..town.entries.len())];
                let mut c = new_car(town, first, 3.0, &mut self.rng);
                c.m.v = c.v0 * 0.6;
                let obb = car_obb(&c);
                let free = objs.iter().all(|o| {
                    geom::dist(o.obb.center, obb.center) > 25.0 || !o.obb.intersects(&obb)
                }) && objs
                    .iter()
                    .all(|o| geom::dist(o.obb.center, obb.center) > 20.0);
                if free {
                    self.cars[i] = c;
                }
            }
        }
        // Pedestrians.
        for p in self.peds.iter_mut() {
            if !p.started && t >= p.t_start && p.crosswalk.is_none_or(|c| clear[c]) {
                p.started = true;
            }
            if p.started {
                p.s = (p.s + p.speed * sim::DT).min(geom::polyline_length(&p.line));
            }
        }
        self.peds.retain(|p| !p.started || ped_moving(p));
        for (ci, cw) in town.world.crosswalks.iter().enumerate() {
            if t >= self.ped_next[ci] {
                self.ped_next[ci] = t + self.rng.gen_range(15.0..60.0);
                let line = if self.rng.gen_bool(0.5) {
                    vec![cw.a, cw.b]
                } else {
                    vec![cw.b, cw.a]
                };
                self.peds.push(Pedestrian {
                    line,
                    s: 0.0,
                    speed: self.rng.gen_range(1.0..1.6),
                    t_start: t,
                    crosswalk: Some(ci),
                    started: false,
                });
            }
        }
        ego_gate
    }
}

/// The ego's box.
pub fn ego_obb(x: f32, y: f32, h: f32) -> Obb {
    Obb {
        center: [x, y],
        heading: h,
        length: EGO_LENGTH_M,
        width: EGO_WIDTH_M,
    }
}
