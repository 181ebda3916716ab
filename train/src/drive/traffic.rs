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
    /// The connector lane.
    pub lane: u32,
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
                    lane: l,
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
    /// Took its turn by `Traffic::step`'s rules on the current pass (the
    /// gate no longer holds it, not even for an amber).
    pub forced: bool,
    /// Seconds it has stood at its stop line waiting for right of way.
    pub waited: f32,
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
            self.forced = false;
            self.waited = 0.0;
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
    /// What held it at the last step: the rules' stop (bumper gap) and
    /// its leader (gap, index in `Traffic::objects`), for the trace.
    pub why: (Option<f32>, Option<(f32, usize)>),
}

/// The moving world around the ego.
pub struct Traffic {
    pub cars: Vec<Car>,
    pub peds: Vec<Pedestrian>,
    /// Per pedestrian: paused for a vehicle in its way.
    pub paused: Vec<bool>,
    /// Parked cars and obstacles.
    pub still: Vec<Obb>,
    /// Next spawn time per crosswalk.
    ped_next: Vec<f32>,
    /// Next car arrival per entry lane (`Town::entries`).
    entry_next: Vec<f32>,
    rng: ChaCha8Rng,
}

/// What the gate said for the ego this step.
#[derive(Debug, Clone, Copy, Default)]
pub struct EgoGate {
    /// Bumper gap to the virtual stop the rules impose now (None = may go).
    pub stop: Option<f32>,
    /// The stop is for a signal (amber/red) rather than right of way.
    pub signal: bool,
    /// The stop is for want of room beyond the box (don't block the box).
    pub exit_full: bool,
}

/// Why the rules hold a participant.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Why {
    Go,
    Signal,
    Priority,
    ExitFull,
}

/// Waiting time at the stop line after which a participant takes its turn
/// when its conflicts are clear, seconds.
pub const FORCE_AFTER_S: f32 = 6.0;
/// The gap a participant taking its turn needs: no conflicting one due at
/// its box within this, seconds.
pub const GAP_S: f32 = 4.0;

/// Time between car arrivals at an entry lane, seconds (180–600 cars/h).
const ARRIVAL_S: std::ops::Range<f32> = 6.0..20.0;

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
    let big = rng.gen_bool(0.1);
    let (l, w) = if big {
        (rng.gen_range(7.0..10.0), rng.gen_range(2.3..2.5))
    } else {
        (rng.gen_range(4.0..5.2), rng.gen_range(1.7..2.0))
    };
    let v0 = town.world.speed_limit * rng.gen_range(0.8..1.05);
    Car::on(town, &lanes, path, s, (l, w), v0)
}

impl Car {
    /// A standing car of size (length, width) at arc length `s` of `path`
    /// (made of `lanes`) with desired speed `v0`.
    pub fn on(town: &Town, lanes: &[u32], path: Path, s: f32, (l, w): (f32, f32), v0: f32) -> Car {
        let passes = passes(town, &path, lanes);
        Car {
            m: Mover {
                path,
                passes,
                s,
                v: 0.0,
                length: l,
                committed: false,
                next: 0,
                forced: false,
                waited: 0.0,
            },
            v0,
            width: w,
            parked_out: false,
            why: (None, None),
        }
    }
}

impl Traffic {
    /// No pedestrians from now on (tests of the vehicle rules).
    #[cfg(test)]
    pub fn without_pedestrians(&mut self) {
        self.ped_next.iter_mut().for_each(|t| *t = f32::INFINITY);
        self.peds.clear();
        self.paused.clear();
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
    let (mut q, h) = geom::point_at(&p.line, p.s).unwrap_or((p.line[0], 0.0));
    if !p.started {
        // Waiting on the pavement, a step back from the kerb, not on the
        // road edge where the rightmost lane's cars took it for an obstacle.
        q = geom::sub(q, [h.dcos(), h.dsin()]);
    }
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
            // Parked cars that reach into a lane's corridor (a strip's end
            // at a mouth) would block that lane for good: they are not
            // parked there.
            .filter(|o| {
                w.lanes.iter().all(|l| {
                    geom::project(&l.centerline, o.center).is_none_or(|p| {
                        p.s <= 0.0
                            || p.s >= geom::polyline_length(&l.centerline)
                            || p.lateral.abs() - o.width / 2.0 > 1.6
                    })
                })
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
            paused: vec![],
            still,
            ped_next: (0..w.crosswalks.len())
                .map(|_| rng.gen_range(0.0..20.0))
                .collect(),
            entry_next: (0..town.entries.len())
                .map(|_| rng.gen_range(ARRIVAL_S))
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
        for (p, &paused) in self.peds.iter().zip(&self.paused) {
            let obb = ped_obb(p);
            // A paused pedestrian is a standing obstacle, not a crossing
            // one: vehicles beside it may go on (it waits for them).
            let moving = ped_moving(p) && !paused;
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
        let n_cars = self.cars.len();
        // Participant 0 is the ego, k > 0 is car k − 1 (as in `objs`).
        for k in 0..=n_cars {
            if k == 0 {
                ego.current();
            } else if !self.cars[k - 1].parked_out {
                self.cars[k - 1].m.current();
            }
        }
        let leads: Vec<Option<(f32, f32, usize)>> = (0..=n_cars)
            .map(|k| {
                if k == 0 {
                    return sim::leader_of(&ego.path, ego.s, ego.length, EGO_WIDTH_M, 0, &objs);
                }
                let c = &self.cars[k - 1];
                if c.parked_out {
                    return None;
                }
                let view = in_box_view(town, &objs, k, n_cars);
                let seen = view.as_deref().unwrap_or(&objs);
                sim::leader_of(&c.m.path, c.m.s, c.m.length, c.width, k, seen)
            })
            .collect();
        let ego_ro: &Mover = ego;
        let mover = |k: usize| -> &Mover {
            if k == 0 {
                ego_ro
            } else {
                &self.cars[k - 1].m
            }
        };
        // Participants per junction, with their connector lanes.
        let nj = town.junctions.len();
        let mut groups: Vec<Vec<(usize, u32, Gate)>> = vec![vec![]; nj];
        let mut all_gates = vec![];
        let mut paths: Vec<&Path> = vec![];
        for k in 0..=n_cars {
            if k > 0 && self.cars[k - 1].parked_out {
                continue;
            }
            let m = mover(k);
            let pass = m.passes.get(m.next).copied();
            let g = Gate {
                pass: pass.map(|p| p.pass),
                front: m.s + m.length / 2.0,
                rear: m.s - m.length / 2.0,
                v: m.v,
                committed: m.committed,
            };
            if let Some(p) = pass {
                groups[p.junction].push((k, p.lane, g));
            }
            all_gates.push(g);
            paths.push(&m.path);
        }
        let mut stops = vec![None; n_cars + 1];
        // (participant, committed, forced, waited) after the rules.
        let mut updates: Vec<(usize, bool, bool, f32)> = vec![];
        let mut ego_gate = EgoGate::default();
        for (j, grp) in groups.iter().enumerate() {
            let junction = &town.junctions[j];
            let mut gates: Vec<Gate> = grp.iter().map(|g| g.2).collect();
            for k in 0..gates.len() {
                let (who, lane, _) = grp[k];
                let m = mover(who);
                let me = gates[k].pass.expect("grouped by pass");
                let line = me.s_in - roads::STOP_LINE_DIST;
                let to_line = line - gates[k].front;
                let conf: Vec<usize> = (0..gates.len())
                    .filter(|&o| {
                        // The same arm is a queue, not a conflict.
                        grp[o].2.pass.is_some_and(|p| p.arm != me.arm)
                            && town.conflict(lane, grp[o].1)
                    })
                    .collect();
                let aspect = junction.aspect(me.arm, t);
                let mut why = Why::Go;
                let mut forced = m.forced;
                let mut stop = None;
                if !forced {
                    // The world's gate, shown only the participants whose
                    // paths cross ours: waiting for a car that cannot meet
                    // us (the far side of the road, a parallel right turn)
                    // starved minor arms for minutes.
                    let mut sub: Vec<Gate> = std::iter::once(gates[k])
                        .chain(conf.iter().map(|&o| gates[o]))
                        .collect();
                    stop = sim::gate(0, &mut sub, Some(junction), t);
                    gates[k].committed = sub[0].committed;
                    if stop.is_some() {
                        why = if aspect.is_some_and(|a| a != roads::Aspect::Green) && to_line > -0.5
                        {
                            Why::Signal
                        } else {
                            Why::Priority
                        };
                    }
                    // On green, one waiting for right of way (a left turn
                    // for the oncoming stream) pulls forward to the box, past
                    // the stop line, as drivers do: it then clears when the
                    // oncoming traffic stops for amber instead of waiting at
                    // the line for the next green, and for ever in a steady
                    // stream.
                    if why == Why::Priority && aspect == Some(roads::Aspect::Green) {
                        stop = Some(me.s_in + 1.5 - gates[k].front);
                    }
                }
                let before_box = !forced && gates[k].committed && gates[k].front <= me.s_in;
                let hold = |gates: &mut Vec<Gate>| {
                    gates[k].committed = false;
                    Some(to_line + 1.0)
                };
                let full = exit_full(m, &me, &leads, leads[who], &objs);
                if before_box {
                    // Over minutes the gate's gaps are not enough: a new
                    // commitment also waits for every conflicting participant
                    // already committed and at its stop line or in the box
                    // (clearing after amber, two minor arms starting together;
                    // a committed car queued further back moves only when its
                    // queue does).
                    let busy = conf.iter().any(|&o| {
                        let g = &gates[o];
                        g.committed
                            && g.pass.is_some_and(|p| {
                                g.front > p.s_in - roads::STOP_LINE_DIST - 2.0 && g.rear < p.s_out
                            })
                    });
                    if busy && !m.committed {
                        stop = hold(&mut gates);
                        why = Why::Priority;
                    } else if full && sim::stop_distance(m.v, 4.0) <= to_line + 1.0 {
                        // Don't block the box: enter only when there is room
                        // beyond it (queues backing into a box locked the
                        // cross roads, then the whole town).
                        stop = hold(&mut gates);
                        why = Why::ExitFull;
                    }
                }
                // Standing at the line (or pulled forward) waiting for right of way.
                let at_line = to_line < 4.0 && gates[k].front <= me.s_in + 0.5 && m.v < 0.5;
                let waited = if why == Why::Priority && at_line {
                    m.waited + sim::DT
                } else {
                    0.0
                };
                // Taking one's turn: after FORCE_AFTER_S waiting for right of
                // way a participant goes once its conflicts are clear —
                // nobody in their box, nobody committed at the line, nobody
                // due within GAP_S (drivers accept shorter gaps the longer
                // they wait; the gate's 7 s never come in a steady stream).
                // Processed in order, so two waiting at once never both go:
                // the second sees the first committed.
                if why == Why::Priority && waited >= FORCE_AFTER_S && !full {
                    let clear = conf.iter().all(|&o| {
                        let g = &gates[o];
                        let p = g.pass.expect("grouped by pass");
                        let in_box = g.front > p.s_in && g.rear < p.s_out;
                        let at = g.committed && g.front > p.s_in - roads::STOP_LINE_DIST - 2.0;
                        let due =
                            g.front <= p.s_in && g.v > 0.5 && (p.s_in - g.front) / g.v < GAP_S;
                        g.rear >= p.s_out || !(in_box || at || due)
                    });
                    if clear {
                        gates[k].committed = true;
                        forced = true;
                        stop = None;
                        why = Why::Go;
                    }
                }
                stops[who] = stop;
                if who == 0 && stop.is_some() {
                    ego_gate = EgoGate {
                        stop,
                        signal: why == Why::Signal,
                        exit_full: why == Why::ExitFull,
                    };
                }
                updates.push((
                    who,
                    gates[k].committed,
                    forced,
                    if stop.is_some() { waited } else { 0.0 },
                ));
            }
        }
        let clear: Vec<bool> = (0..town.world.crosswalks.len())
            .map(|c| sim::crossing_clear(c, &all_gates, &paths))
            .collect();
        for (who, committed, forced, waited) in updates {
            let m = if who == 0 {
                &mut *ego
            } else {
                &mut self.cars[who - 1].m
            };
            m.committed = committed;
            m.forced = forced;
            m.waited = waited;
        }
        // The ego itself commits once its front is in the box.
        if let Some(p) = ego.current() {
            if ego.s + ego.length / 2.0 > p.pass.s_in {
                ego.committed = true;
            }
        }
        // Cars: IDM toward the nearest of leader and stop.
        for i in 0..n_cars {
            let c = &self.cars[i];
            if c.parked_out {
                continue;
            }
            let m = &c.m;
            let why = (stops[i + 1], leads[i + 1].map(|l| (l.0, l.2)));
            let mut lead = leads[i + 1].map(|l| (l.0, l.1));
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
            c.why = why;
            c.m.s += c.m.v * sim::DT + 0.5 * a * sim::DT * sim::DT;
            c.m.v = (c.m.v + a * sim::DT).max(0.0);
        }
        // Cars at their path's end leave the town; traffic arrives at each
        // entry lane as a demand of one car per ARRIVAL_S (drawn per
        // arrival), not whenever the entry has room: refilling at once made
        // the outer roads saturated streams that minor arms could never cross.
        for c in self.cars.iter_mut() {
            if !c.parked_out && c.m.s >= c.m.path.len() - c.m.length / 2.0 {
                c.parked_out = true;
            }
        }
        for e in 0..town.entries.len() {
            if t < self.entry_next[e] {
                continue;
            }
            let Some(i) = self.cars.iter().position(|c| c.parked_out) else {
                self.entry_next[e] = t + self.rng.gen_range(ARRIVAL_S);
                continue;
            };
            let mut c = new_car(town, town.entries[e], 3.0, &mut self.rng);
            c.m.v = c.v0 * 0.6;
            let obb = car_obb(&c);
            // Room at the entry: else the arrival waits (it stays due).
            if objs
                .iter()
                .all(|o| geom::dist(o.obb.center, obb.center) > 20.0)
            {
                self.cars[i] = c;
                self.entry_next[e] = t + self.rng.gen_range(ARRIVAL_S);
            }
        }
        // Pedestrians.
        for (p, paused) in self.peds.iter_mut().zip(self.paused.iter_mut()) {
            if !p.started && t >= p.t_start && p.crosswalk.is_none_or(|c| clear[c]) {
                p.started = true;
            }
            if p.started {
                // A pedestrian does not walk into the side of a vehicle: it
                // pauses while one's box (with 0.4 m to spare) is where it
                // would be in 0.8 s. Paused, it is a standing obstacle for
                // the vehicles (they do not wait for it as for a crossing
                // one, which would lock both); one driving into it still
                // hits it.
                let len = geom::polyline_length(&p.line);
                let ahead = Pedestrian {
                    s: (p.s + p.speed * 0.8).min(len),
                    ..p.clone()
                };
                let me = ped_obb(&ahead);
                // (A standing one only when really in the way: it cannot
                // be waiting for a pedestrian that passes in front of it.)
                let blocked = objs.iter().take(self.cars.len() + 1).any(|o| {
                    let spare = if o.speed > 0.1 { 0.8 } else { 0.0 };
                    geom::dist(o.obb.center, me.center) < 8.0
                        && Obb {
                            length: o.obb.length + spare,
                            width: o.obb.width + spare,
                            ..o.obb
                        }
                        .intersects(&me)
                });
                *paused = blocked;
                if !blocked {
                    p.s = (p.s + p.speed * sim::DT).min(len);
                }
            }
        }
        let keep: Vec<bool> = self
            .peds
            .iter()
            .map(|p| !p.started || ped_moving(p))
            .collect();
        let mut it = keep.iter();
        self.peds
            .retain(|_| *it.next().expect("one per pedestrian"));
        let mut it = keep.iter();
        self.paused
            .retain(|_| *it.next().expect("one per pedestrian"));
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
                self.paused.push(false);
            }
        }
        ego_gate
    }
}

/// Whether the road beyond the box on `m`'s pass is too full to take it
/// (don't block the box): along its chain of leaders (`leads`, by object
/// index), the first slow one (< 1.5 m/s) leaves less room past the box
/// than `m` and the movers between need (their lengths plus 2.5 m each).
fn exit_full(
    m: &Mover,
    pass: &JunctionPass,
    leads: &[Option<(f32, f32, usize)>],
    lead: Option<(f32, f32, usize)>,
    objs: &[Obj],
) -> bool {
    let mut need = m.length + 2.5;
    let mut at = m.s + m.length / 2.0;
    let mut next = lead;
    for _ in 0..6 {
        let Some((gap, v, i)) = next else {
            return false;
        };
        if i >= leads.len() {
            return false;
        }
        let rear = at + gap;
        if rear > pass.s_out + need + 10.0 {
            return false;
        }
        if v < 1.5 {
            return rear < pass.s_out + need;
        }
        need += objs[i].obb.length + 2.5;
        at = rear + objs[i].obb.length;
        next = leads[i];
    }
    false
}

/// What car `k` (object index) sees while inside a junction box: crossing
/// cars of a higher index in the same box are left out, or two crossing
/// cars that each see the other ahead would stand there for ever. The ego
/// is never left out. None outside a box (the plain objects).
fn in_box_view(town: &Town, objs: &[Obj], k: usize, n_cars: usize) -> Option<Vec<Obj>> {
    let me = objs[k].obb;
    let jb = town
        .junctions
        .iter()
        .position(|j| geom::point_in_polygon(&j.polygon, me.center))?;
    let poly = &town.junctions[jb].polygon;
    let mut v = objs.to_vec();
    for o in v.iter_mut().take(n_cars + 1).skip(k + 1) {
        let crossing = geom::wrap_angle(o.obb.heading - me.heading).abs() > 0.7;
        if crossing && geom::point_in_polygon(poly, o.obb.center) {
            o.obb.center = [1e6, 1e6];
        }
    }
    Some(v)
}

/// A text dump of who waits for whom around the ego (`DRIVE_TRACE`):
/// the ego, then the cars within `radius` m with their pass, commitment,
/// stop and leader (object index: 0 = ego, k = car k − 1).
pub fn trace(
    town: &Town,
    t: f32,
    trf: &Traffic,
    ego: &Mover,
    ego_obb: &Obb,
    gate: &EgoGate,
) -> String {
    use std::fmt::Write;
    let objs = trf.objects(ego_obb, ego.v);
    let pass = |m: &Mover| {
        m.passes.get(m.next).map_or("-".to_string(), |p| {
            format!(
                "j{} {:?} arm{} {:?}{} in{:.0} out{:.0}",
                p.junction,
                town.junctions[p.junction].aspect(p.pass.arm, t),
                p.pass.arm,
                p.pass.turn,
                if p.pass.major { " major" } else { "" },
                p.pass.s_in - (m.s + m.length / 2.0),
                p.pass.s_out - (m.s - m.length / 2.0),
            )
        })
    };
    let lead = sim::leader_of(&ego.path, ego.s, ego.length, EGO_WIDTH_M, 0, &objs);
    let n = trf.cars.len();
    let kind = |l: Option<(f32, usize)>| {
        l.map(|(g, i)| {
            let k = if i <= n {
                "car"
            } else if i <= n + trf.peds.len() {
                if trf.paused[i - n - 1] {
                    "paused pedestrian"
                } else {
                    "pedestrian"
                }
            } else {
                "still"
            };
            format!("{k} {i} at {g:.1}")
        })
    };
    let mut out = format!(
        "ego at ({:.0},{:.0}) v {:.1} committed {} forced {} waited {:.0} [{}] stop {:?} signal {} leader {:?}\n",
        ego_obb.center[0],
        ego_obb.center[1],
        ego.v,
        ego.committed,
        ego.forced,
        ego.waited,
        pass(ego),
        gate.stop,
        gate.signal,
        kind(lead.map(|l| (l.0, l.2))),
    );
    for (i, c) in trf.cars.iter().enumerate() {
        let o = &objs[i + 1].obb;
        if c.parked_out || geom::dist(o.center, ego_obb.center) > 80.0 {
            continue;
        }
        let _ = writeln!(
            out,
            "  car {} at ({:.0},{:.0}) v {:.1} committed {} waited {:.0} [{}] stop {:?} leader {:?}",
            i + 1,
            o.center[0],
            o.center[1],
            c.m.v,
            c.m.committed,
            c.m.waited,
            pass(&c.m),
            c.why.0,
            kind(c.why.1),
        );
    }
    out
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
