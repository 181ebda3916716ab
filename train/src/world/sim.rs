//! The 10 Hz world simulation: the ego (driven by the expert), vehicles that
//! follow lanes with IDM, junction right of way, pedestrians that walk along
//! walkways or cross at crosswalks when the approaching traffic can stop.

use super::expert::{self, EgoState};
use super::idm::Idm;
use super::roads::{Aspect, Junction, World, CROSSWALK_DEPTH, STOP_LINE_DIST};
use super::scene::{AgentKind, AgentState};
use crate::fmath::DetMath;
use crate::geom::{self, add, cross, dist, lerp, scale, sub, wrap_angle, Obb, P2};
use diffrefiner::Command;

/// Simulation rate and length: 4.5 s covers frame 0 (0..4 s) and the next
/// frame (0.5..4.5 s).
pub const DT: f32 = 0.1;
pub const STEPS: usize = 46;
/// Lateral acceleration the speed profile allows in curves, m/s².
pub const LAT_ACCEL: f32 = 2.0;
/// Deceleration the curve speed profile plans with, m/s².
const CURVE_DECEL: f32 = 1.5;
/// Stop-line distance before the junction box (crosswalk plus a gap).
const STOP_BEFORE_BOX: f32 = STOP_LINE_DIST;
/// Deceleration up to which a vehicle stops for amber, m/s².
const AMBER_DECEL: f32 = 3.0;
/// How far ahead vehicles look for leaders, metres.
const LOOKAHEAD: f32 = 70.0;

/// A junction crossing of a path.
#[derive(Debug, Clone, Copy)]
pub struct JunctionPass {
    /// Arc lengths where the path enters and leaves the junction box.
    pub s_in: f32,
    pub s_out: f32,
    pub arm: usize,
    pub turn: Command,
    pub major: bool,
}

/// A polyline resampled at ~1 m with headings, curvature and a speed cap.
#[derive(Debug, Clone)]
pub struct Path {
    pub pts: Vec<P2>,
    hdg: Vec<f32>,
    kap: Vec<f32>,
    vcap: Vec<f32>,
    ds: f32,
    pub pass: Option<JunctionPass>,
    /// (crosswalk index, arc length where the path crosses it).
    pub crossings: Vec<(usize, f32)>,
}

impl Path {
    /// `lanes` (the lane sequence the line came from) gives the junction pass.
    pub fn new(line: &[P2], v_limit: f32, world: &World, lanes: &[u32]) -> Path {
        let pts = geom::resample(line, 1.0);
        let n = pts.len();
        let ds = geom::polyline_length(&pts) / (n.max(2) - 1) as f32;
        let seg: Vec<f32> = pts
            .windows(2)
            .map(|w| {
                let d = sub(w[1], w[0]);
                d[1].datan2(d[0])
            })
            .collect();
        let mut hdg = Vec::with_capacity(n);
        for i in 0..n {
            let h = if i == 0 {
                seg[0]
            } else if i == n - 1 {
                seg[n - 2]
            } else {
                seg[i - 1] + 0.5 * wrap_angle(seg[i] - seg[i - 1])
            };
            hdg.push(h);
        }
        let mut kap: Vec<f32> = (0..n)
            .map(|i| {
                if i == 0 || i == n - 1 {
                    0.0
                } else {
                    wrap_angle(seg[i] - seg[i - 1]) / ds
                }
            })
            .collect();
        // Smooth joints between lane pieces (two passes of a 5-tap box).
        for _ in 0..2 {
            let k0 = kap.clone();
            for (i, k) in kap.iter_mut().enumerate() {
                let lo = i.saturating_sub(2);
                let hi = (i + 2).min(n - 1);
                *k = k0[lo..=hi].iter().sum::<f32>() / (hi - lo + 1) as f32;
            }
        }
        let mut vcap: Vec<f32> = kap
            .iter()
            .map(|k| v_limit.min((LAT_ACCEL / k.abs().max(1e-4)).sqrt()))
            .collect();
        for i in (0..n.saturating_sub(1)).rev() {
            vcap[i] = vcap[i].min((vcap[i + 1] * vcap[i + 1] + 2.0 * CURVE_DECEL * ds).sqrt());
        }
        let mut p = Path {
            pts,
            hdg,
            kap,
            vcap,
            ds,
            pass: None,
            crossings: vec![],
        };
        p.pass = p.junction_pass(world, lanes);
        p.crossings = world
            .crosswalks
            .iter()
            .enumerate()
            .filter_map(|(ci, c)| p.crossing_s(c.a, c.b).map(|s| (ci, s)))
            .collect();
        p
    }

    fn junction_pass(&self, world: &World, lanes: &[u32]) -> Option<JunctionPass> {
        let j = world.junction.as_ref()?;
        let conn = lanes.iter().find(|&&l| world.lane(l).in_intersection)?;
        let info = world.info[*conn as usize];
        let arm = info.arm?;
        let inside: Vec<usize> = (0..self.pts.len())
            .filter(|&i| geom::point_in_polygon(&j.polygon, self.pts[i]))
            .collect();
        let (first, last) = (*inside.first()?, *inside.last()?);
        Some(JunctionPass {
            s_in: first as f32 * self.ds,
            s_out: last as f32 * self.ds,
            arm,
            turn: info.turn.unwrap_or(Command::Straight),
            major: j.arms[arm].major,
        })
    }

    /// Arc length where the path crosses segment a–b.
    fn crossing_s(&self, a: P2, b: P2) -> Option<f32> {
        let e = sub(b, a);
        for (i, w) in self.pts.windows(2).enumerate() {
            let d = sub(w[1], w[0]);
            let den = cross(d, e);
            if den.abs() < 1e-9 {
                continue;
            }
            let t = cross(sub(a, w[0]), e) / den;
            let u = cross(sub(a, w[0]), d) / den;
            if (0.0..=1.0).contains(&t) && (0.0..=1.0).contains(&u) {
                return Some((i as f32 + t) * self.ds);
            }
        }
        None
    }

    pub fn len(&self) -> f32 {
        (self.pts.len() - 1) as f32 * self.ds
    }

    pub fn is_empty(&self) -> bool {
        self.pts.len() < 2
    }

    fn locate(&self, s: f32) -> (usize, f32) {
        let n = self.pts.len();
        let f = s / self.ds;
        let i = (f.floor().max(0.0) as usize).min(n - 2);
        (i, f - i as f32)
    }

    /// Point and heading at arc length `s` (straight extension past the ends).
    pub fn at(&self, s: f32) -> (P2, f32) {
        let (i, t) = self.locate(s);
        let p = lerp(self.pts[i], self.pts[i + 1], t);
        let tc = t.clamp(0.0, 1.0);
        let h = self.hdg[i] + tc * wrap_angle(self.hdg[i + 1] - self.hdg[i]);
        (p, wrap_angle(h))
    }

    /// Curvature at `s` (0 past the ends).
    pub fn kappa(&self, s: f32) -> f32 {
        if s < 0.0 || s > self.len() {
            return 0.0;
        }
        let (i, t) = self.locate(s);
        self.kap[i] + t * (self.kap[i + 1] - self.kap[i])
    }

    /// Speed cap at `s` from the curvature ahead.
    pub fn vcap(&self, s: f32) -> f32 {
        let (i, _) = self.locate(s.clamp(0.0, self.len()));
        self.vcap[i]
    }

    /// Projection of `p` onto the part of the path between `lo` and `hi`:
    /// (arc length, signed lateral offset). `None` when the foot is at the
    /// window's far end (the point is beyond it).
    pub fn project(&self, p: P2, lo: f32, hi: f32) -> Option<(f32, f32)> {
        let n = self.pts.len();
        let i0 = ((lo / self.ds).floor().max(0.0) as usize).min(n - 2);
        let i1 = ((hi / self.ds).ceil().max(0.0) as usize).clamp(i0 + 1, n - 1);
        let pr = geom::project(&self.pts[i0..=i1], p)?;
        let s = pr.s + i0 as f32 * self.ds;
        if i1 < n - 1 && s >= i1 as f32 * self.ds - 1e-3 {
            return None;
        }
        Some((s, pr.lateral))
    }
}

/// A vehicle that follows its path exactly, speed from IDM.
#[derive(Debug, Clone)]
pub struct Vehicle {
    pub path: Path,
    /// Arc length of the box centre along the path.
    pub s: f32,
    pub v: f32,
    /// Desired speed.
    pub v0: f32,
    pub length: f32,
    pub width: f32,
    pub committed: bool,
    /// Seconds it stays where it is (a queue's head waiting for the road
    /// ahead to clear, stop-and-go traffic); 0 = drives from the start.
    pub hold: f32,
}

/// A pedestrian walking along `line` from its start; a crossing pedestrian
/// waits at the kerb until `t_start` and until the approaching traffic can stop.
#[derive(Debug, Clone)]
pub struct Pedestrian {
    pub line: Vec<P2>,
    pub s: f32,
    pub speed: f32,
    pub t_start: f32,
    pub crosswalk: Option<usize>,
    pub started: bool,
}

/// Anything in the world besides the ego.
#[derive(Debug, Clone)]
pub enum Actor {
    Vehicle(Vehicle),
    Pedestrian(Pedestrian),
    /// Parked or stopped vehicle, static obstacle.
    Still(Obb),
}

/// One agent of the simulation with its scene identity.
#[derive(Debug, Clone)]
pub struct SimAgent {
    pub kind: AgentKind,
    pub length: f32,
    pub width: f32,
    pub actor: Actor,
}

/// The ego and its (nudged) path.
#[derive(Debug, Clone)]
pub struct Ego {
    pub state: EgoState,
    pub path: Path,
    pub s: f32,
    pub committed: bool,
}

/// States over `STEPS` steps.
#[derive(Debug, Clone)]
pub struct Trace {
    pub ego: Vec<EgoState>,
    pub agents: Vec<Vec<AgentState>>,
}

/// What a vehicle sees of another object at one instant.
#[derive(Debug, Clone, Copy)]
pub struct Obj {
    pub obb: Obb,
    pub speed: f32,
    /// Pedestrian that is walking across a crosswalk.
    pub crossing_ped: bool,
    pub vel: P2,
}

/// A participant of the junction right-of-way logic.
#[derive(Debug, Clone, Copy)]
pub struct Gate {
    pub pass: Option<JunctionPass>,
    pub front: f32,
    pub rear: f32,
    pub v: f32,
    pub committed: bool,
}

fn agent_state(a: &SimAgent) -> AgentState {
    match &a.actor {
        Actor::Vehicle(v) => {
            let (p, h) = v.path.at(v.s);
            AgentState {
                x: p[0],
                y: p[1],
                heading: h,
                speed: v.v,
            }
        }
        Actor::Pedestrian(p) => {
            let (q, h) = geom::point_at(&p.line, p.s).unwrap_or((p.line[0], 0.0));
            let moving = p.started && p.s < geom::polyline_length(&p.line);
            AgentState {
                x: q[0],
                y: q[1],
                heading: h,
                speed: if moving { p.speed } else { 0.0 },
            }
        }
        Actor::Still(o) => AgentState {
            x: o.center[0],
            y: o.center[1],
            heading: o.heading,
            speed: 0.0,
        },
    }
}

/// Nearest object ahead in the corridor of `path` (bumper gap, speed along the path).
pub fn leader(
    path: &Path,
    s: f32,
    length: f32,
    width: f32,
    me: usize,
    objs: &[Obj],
) -> Option<(f32, f32)> {
    leader_of(path, s, length, width, me, objs).map(|(g, v, _)| (g, v))
}

/// [`leader`] with the leader's index in `objs`.
pub fn leader_of(
    path: &Path,
    s: f32,
    length: f32,
    width: f32,
    me: usize,
    objs: &[Obj],
) -> Option<(f32, f32, usize)> {
    let (pos, _) = path.at(s);
    let mut best: Option<(f32, f32, usize)> = None;
    for (j, o) in objs.iter().enumerate() {
        if j == me || dist(o.obb.center, pos) > LOOKAHEAD + 10.0 {
            continue;
        }
        let margin = if o.crossing_ped { 0.9 } else { 0.3 };
        let probes: &[f32] = if o.crossing_ped {
            &[0.0, 0.8, 1.6]
        } else {
            &[0.0]
        };
        for &dt in probes {
            let c = add(o.obb.center, scale(o.vel, dt));
            let Some((sj, lat)) = path.project(c, s, s + LOOKAHEAD) else {
                continue;
            };
            if sj <= s + 0.1 {
                continue;
            }
            let dh = o.obb.heading - path.at(sj).1;
            let (sn, cs) = (dh.dsin().abs(), dh.dcos().abs());
            let lat_half = sn * o.obb.length / 2.0 + cs * o.obb.width / 2.0;
            if lat.abs() - lat_half > width / 2.0 + margin {
                continue;
            }
            let lon_half = cs * o.obb.length / 2.0 + sn * o.obb.width / 2.0;
            let gap = sj - s - length / 2.0 - lon_half;
            let v_lead = if o.crossing_ped {
                0.0
            } else {
                (o.speed * dh.dcos()).max(0.0)
            };
            if best.is_none_or(|b| gap < b.0) {
                best = Some((gap, v_lead, j));
            }
            break;
        }
    }
    best
}

/// Whether vehicle `i` may enter the junction now (right of way).
fn may_enter(i: usize, gates: &[Gate], junction: Option<&Junction>) -> bool {
    let Some(me) = gates[i].pass else { return true };
    let Some(j) = junction else {
        return true;
    };
    for (k, g) in gates.iter().enumerate() {
        let Some(other) = g.pass else { continue };
        if k == i || other.arm == me.arm {
            continue;
        }
        let in_box = g.committed && g.rear < other.s_out;
        let tte = if g.front < other.s_in {
            (other.s_in - g.front) / g.v.max(0.5)
        } else {
            0.0
        };
        let approaching =
            !g.committed && g.front < other.s_in && tte < 7.0 && other.s_in - g.front < 90.0;
        if !me.major {
            if in_box || (other.major && approaching) {
                return false;
            }
        } else if me.turn == Command::Left {
            // Opposite by the arms' nominal headings (W–E, N–S): skews
            // of up to ±30° leave the actual headings far from π apart.
            let opposite =
                wrap_angle(j.arms[other.arm].nominal - j.arms[me.arm].nominal).abs() > 3.0;
            if (other.major && opposite && (in_box || (approaching && tte < 6.0)))
                || (!other.major && in_box)
            {
                return false;
            }
        } else if !other.major && in_box {
            return false;
        }
    }
    true
}

/// Distance needed to stop from `v` braking at up to `decel`: the expert's
/// braking ramps up with limited jerk and fades near standstill
/// (`expert::STOP_TAU`), so it needs more than v²/2a.
pub fn stop_distance(v: f32, decel: f32) -> f32 {
    v * decel / expert::JERK_MAX + (v * v / (2.0 * decel)).max(v * expert::STOP_TAU) + 0.3
}

/// Highest initial speed (≤ `v`) of a vehicle on `path` at arc length `s`
/// (box centre, `length`) that can still stop comfortably for a signal that
/// is not green at t = 0: nobody starts out already committed to a red.
pub fn signal_speed_cap(world: &World, path: &Path, s: f32, length: f32, v: f32) -> f32 {
    let Some(pass) = path.pass else { return v };
    let Some(aspect) = world
        .junction
        .as_ref()
        .and_then(|j| j.aspect(pass.arm, 0.0))
    else {
        return v;
    };
    let to_stop = pass.s_in - STOP_BEFORE_BOX - (s + length / 2.0);
    if aspect == Aspect::Green || to_stop < 0.0 {
        return v;
    }
    let mut cap = v;
    while cap > 0.0 && stop_distance(cap, 2.5) > to_stop - 1.0 {
        cap -= 0.25;
    }
    cap.max(0.0)
}

/// Junction gating for one vehicle: returns a virtual stopped leader at the
/// stop line (bumper gap) while it must wait, and updates `committed`.
/// `junction` is the junction the passes of `gates` cross (a town has several).
pub fn gate(i: usize, gates: &mut [Gate], junction: Option<&Junction>, t: f32) -> Option<f32> {
    let g = gates[i];
    let pass = g.pass?;
    let to_stop = pass.s_in - STOP_BEFORE_BOX - g.front;
    // Signals: before the stop line, stop for amber and red when it can be
    // done comfortably (else drive on: amber lasts long enough to clear).
    // A vehicle that has not committed to go keeps stopping.
    if let Some(aspect) = junction.and_then(|j| j.aspect(pass.arm, t)) {
        if to_stop > -0.5 && aspect != Aspect::Green {
            if !g.committed || stop_distance(g.v, AMBER_DECEL) <= to_stop {
                gates[i].committed = false;
                return Some(to_stop + 1.0);
            }
            gates[i].committed = true;
            return None;
        }
    }
    if g.committed || g.front > pass.s_in {
        gates[i].committed = true;
        return None;
    }
    if to_stop > g.v * g.v / (2.0 * 2.0) + 8.0 {
        return None;
    }
    // Too close to stop comfortably: go (the other side yields to us).
    if stop_distance(g.v, 3.5) > to_stop + 0.5 || may_enter(i, gates, junction) {
        gates[i].committed = true;
        return None;
    }
    Some(to_stop + 1.0)
}

/// Whether traffic lets pedestrian `p` step onto crosswalk `cw`.
pub fn crossing_clear(cw: usize, gates: &[Gate], paths: &[&Path]) -> bool {
    for (g, path) in gates.iter().zip(paths.iter()) {
        for &(c, s_c) in &path.crossings {
            if c != cw {
                continue;
            }
            let d = s_c - CROSSWALK_DEPTH / 2.0 - g.front;
            let passed = g.rear > s_c + CROSSWALK_DEPTH / 2.0 + 1.0;
            let waiting = g.v < 0.5 && d > 0.5;
            if !passed && !waiting && d < g.v * g.v / (2.0 * 2.0) + g.v * 0.5 + 3.0 {
                return false;
            }
        }
    }
    true
}

/// Runs the world for `STEPS` steps from the given initial states.
pub fn simulate(world: &World, ego: Ego, agents: Vec<SimAgent>) -> Trace {
    simulate_steps(world, ego, agents, STEPS)
}

/// [`simulate`] for `steps` states.
pub fn simulate_steps(
    world: &World,
    mut ego: Ego,
    mut agents: Vec<SimAgent>,
    steps: usize,
) -> Trace {
    let ego_idm = Idm {
        a_max: 1.5,
        b: 2.0,
        s0: 3.0,
        headway: 1.4,
    };
    let mut trace = Trace {
        ego: Vec::with_capacity(steps),
        agents: vec![Vec::with_capacity(steps); agents.len()],
    };
    let veh_idx: Vec<usize> = (0..agents.len())
        .filter(|&i| matches!(agents[i].actor, Actor::Vehicle(_)))
        .collect();
    let mut committed: Vec<bool> = vec![ego.committed];
    committed.extend(
        veh_idx
            .iter()
            .map(|&i| matches!(&agents[i].actor, Actor::Vehicle(v) if v.committed)),
    );
    for step in 0..steps {
        let t = step as f32 * DT;
        trace.ego.push(ego.state);
        let states: Vec<AgentState> = agents.iter().map(agent_state).collect();
        for (k, st) in states.iter().enumerate() {
            trace.agents[k].push(*st);
        }
        if step + 1 == steps {
            break;
        }
        // Snapshot: index 0 is the ego, then agents in order.
        let mut objs = Vec::with_capacity(agents.len() + 1);
        let es = ego.state;
        objs.push(Obj {
            obb: Obb {
                center: [es.x, es.y],
                heading: es.h,
                length: diffrefiner::config::EGO_LENGTH_M,
                width: diffrefiner::config::EGO_WIDTH_M,
            },
            speed: es.v,
            crossing_ped: false,
            vel: [es.v * es.h.dcos(), es.v * es.h.dsin()],
        });
        for (a, st) in agents.iter().zip(states.iter()) {
            let crossing_ped = matches!(&a.actor, Actor::Pedestrian(p) if p.crosswalk.is_some() && p.started && st.speed > 0.0);
            objs.push(Obj {
                obb: Obb {
                    center: [st.x, st.y],
                    heading: st.heading,
                    length: a.length,
                    width: a.width,
                },
                speed: st.speed,
                crossing_ped,
                vel: [st.speed * st.heading.dcos(), st.speed * st.heading.dsin()],
            });
        }
        // Junction participants: ego first, then vehicles.
        let el = diffrefiner::config::EGO_LENGTH_M;
        let mut gates = vec![Gate {
            pass: ego.path.pass,
            front: ego.s + el / 2.0,
            rear: ego.s - el / 2.0,
            v: es.v,
            committed: committed[0],
        }];
        let mut paths: Vec<&Path> = vec![&ego.path];
        for (gi, &i) in veh_idx.iter().enumerate() {
            if let Actor::Vehicle(v) = &agents[i].actor {
                gates.push(Gate {
                    pass: v.path.pass,
                    front: v.s + v.length / 2.0,
                    rear: v.s - v.length / 2.0,
                    v: v.v,
                    committed: committed[gi + 1],
                });
                paths.push(&v.path);
            }
        }
        // Ego: IDM on its path toward the nearest of leader and stop line.
        let mut lead = leader(
            &ego.path,
            ego.s,
            el,
            diffrefiner::config::EGO_WIDTH_M,
            0,
            &objs,
        );
        if let Some(stop) = gate(0, &mut gates, world.junction.as_ref(), t) {
            if lead.is_none_or(|l| stop < l.0) {
                lead = Some((stop, 0.0));
            }
        }
        let v0 = ego.path.vcap(ego.s + es.v * 0.5).min(world.speed_limit);
        let a_des = ego_idm.accel(es.v, v0, lead);
        // Vehicles.
        let mut accels = vec![0.0; veh_idx.len()];
        for (gi, &i) in veh_idx.iter().enumerate() {
            let Actor::Vehicle(v) = &agents[i].actor else {
                continue;
            };
            let mut lead = leader(&v.path, v.s, v.length, v.width, i + 1, &objs);
            if let Some(stop) = gate(gi + 1, &mut gates, world.junction.as_ref(), t) {
                if lead.is_none_or(|l| stop < l.0) {
                    lead = Some((stop, 0.0));
                }
            }
            let v0 = v.path.vcap(v.s + v.v * 0.5).min(v.v0);
            accels[gi] = Idm::CAR.accel(v.v, v0, lead).clamp(-6.0, Idm::CAR.a_max);
            if t < v.hold {
                accels[gi] = accels[gi].min(-Idm::CAR.b);
            }
        }
        // Pedestrians decide on this step's traffic.
        let clear: Vec<bool> = (0..world.crosswalks.len())
            .map(|c| crossing_clear(c, &gates, &paths))
            .collect();
        for (k, g) in gates.iter().enumerate() {
            committed[k] = g.committed;
        }
        // Integrate.
        let (st, s) = expert::ego_step(&ego.state, &ego.path, ego.s, a_des);
        ego.state = st;
        ego.s = s;
        for (gi, &i) in veh_idx.iter().enumerate() {
            if let Actor::Vehicle(v) = &mut agents[i].actor {
                let a = accels[gi].max(-v.v / DT);
                v.s += v.v * DT + 0.5 * a * DT * DT;
                v.v = (v.v + a * DT).max(0.0);
            }
        }
        for a in agents.iter_mut() {
            if let Actor::Pedestrian(p) = &mut a.actor {
                if !p.started && t >= p.t_start && p.crosswalk.is_none_or(|c| clear[c]) {
                    p.started = true;
                }
                if p.started {
                    p.s = (p.s + p.speed * DT).min(geom::polyline_length(&p.line));
                }
            }
        }
    }
    trace
}
