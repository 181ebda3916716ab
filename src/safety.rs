//! The runtime safety filter: a selection among the refined candidates that
//! rejects every candidate leaving the model's own predicted drivable area
//! or running into its own detected agents (their boxes moved at their
//! detected speed along their heading), and takes the best-scoring
//! candidate left, else brakes ([`crate::fallback::braking_trajectory`]).
//!
//! It checks the network against itself: what it can catch is a selected
//! candidate the network's own perception contradicts, not a perception
//! error. Fixed cost: every candidate, sample time and agent slot is
//! visited on every call (a weak agent or an off-grid point is skipped by a
//! test inside the loops, never by a shorter loop). docs/RUNTIME.md,
//! "Safety filter", has the rules and their figures.

use crate::config::{
    bev_point_to_grid, EGO_LENGTH_M, EGO_WIDTH_M, NUM_AGENT_QUERIES, NUM_ANCHORS, SEG_H, SEG_RES_M,
    SEG_W, TRAJ_DT, TRAJ_POSES,
};
use crate::fallback::braking_trajectory;
use crate::plan::Plan;
use crate::types::{Agent, Pose, SemanticClass, Trajectory};

/// Detections are agents above this confidence ([`Agent::confidence`]):
/// more likely than not (an all-zero slot, σ(0) = 0.5, is none).
pub const SAFETY_MIN_CONFIDENCE: f32 = 0.5;
/// Sample times per candidate: each plan pose and the midpoint before it
/// (every 0.25 s, so a 15 m/s candidate moves < 4 m between checks: less
/// than a car's length).
pub const SAFETY_SAMPLES: usize = 2 * TRAJ_POSES;
/// The samples checked: the first 2 s. Nearer, the network's perception is
/// reliable and the plan is what the vehicle follows before its next
/// replans; over the whole 4 s the filter rejected far more often than the
/// scorer found fault (docs/RUNTIME.md, "Safety filter").
pub const SAFETY_CHECKED_SAMPLES: usize = SAFETY_SAMPLES / 2;
/// Below this speed (m/s) a candidate is standing: a box reaching it then
/// is the other's fault (the scorer's rule), so it does not reject it.
pub const SAFETY_STANDING_SPEED: f32 = 0.05;
/// Off-road points are the ego box's corners pulled in by half a semantic
/// cell on every side, so that a box flush with the road edge is not
/// rejected by the 1 m cells' quantisation.
const OFF_ROAD_INSET_M: f32 = SEG_RES_M / 2.0;
/// An agent whose centre lies more than this far behind the ego's heading
/// (radians from straight ahead) is behind it: its running into the ego is
/// its own fault (the scorer's rear-end rule, nuPlan's 150°).
const BEHIND_ANGLE: f32 = 150.0 * core::f32::consts::PI / 180.0;
/// Regressed box sizes are clamped to this range (m): a degenerate or huge
/// box from unusual input must neither vanish nor cover the grid.
const AGENT_SIZE_RANGE: [f32; 2] = [0.3, 20.0];
// The verdict's candidate bit masks are u32.
const _: () = assert!(NUM_ANCHORS <= 32);
/// Regressed speeds are clamped to ± this (m/s), the planner's own bound.
const AGENT_MAX_SPEED: f32 = crate::types::EGO_MAX_ABS_VELOCITY;

/// Why a candidate was rejected.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Rejections {
    /// Bit `i`: candidate `i` leaves the predicted drivable area.
    pub off_road: u32,
    /// Bit `i`: candidate `i` runs into a detected agent.
    pub collision: u32,
}

impl Rejections {
    /// Bit `i`: candidate `i` is rejected for either reason.
    pub fn any(&self) -> u32 {
        self.off_road | self.collision
    }
}

/// What the filter chose.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Choice {
    /// Follow this candidate (the plan's own selection when it passed).
    Candidate(usize),
    /// Every candidate was rejected: brake ([`braking_trajectory`]).
    Brake,
}

/// The filter's verdict on one plan.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Verdict {
    /// The candidate to follow, or braking.
    pub choice: Choice,
    /// The rejected candidates and why.
    pub rejected: Rejections,
}

impl Verdict {
    /// True when the filter's choice differs from the plan's selection.
    pub fn changed(&self, plan: &Plan) -> bool {
        self.choice != Choice::Candidate(plan.selected)
    }

    /// The trajectory to follow: the chosen candidate, or the braking
    /// trajectory from `speed` (m/s, the ego's forward speed).
    pub fn trajectory(&self, plan: &Plan, speed: f32) -> Trajectory {
        match self.choice {
            Choice::Candidate(i) => plan.candidates.get(i).copied().unwrap_or_default(),
            Choice::Brake => braking_trajectory(speed),
        }
    }
}

/// Filters `plan` with the perception that produced it: `seg` the semantic
/// map ([`crate::Planner::seg_argmax`]), `agents` the detections
/// ([`crate::Planner::agents`]). Among the candidates neither off the
/// predicted road nor colliding, the highest score wins (first on ties, the
/// plan's own rule); none left → [`Choice::Brake`].
pub fn filter(
    plan: &Plan,
    seg: &[u8; SEG_H * SEG_W],
    agents: &[Agent; NUM_AGENT_QUERIES],
) -> Verdict {
    let boxes = agent_boxes(agents);
    let mut rejected = Rejections::default();
    for (i, t) in plan.candidates.iter().enumerate() {
        let (off_road, collision) = check(t, seg, &boxes);
        rejected.off_road |= u32::from(off_road) << i;
        rejected.collision |= u32::from(collision) << i;
    }
    let bad = rejected.any();
    let mut best: Option<usize> = None;
    for (i, s) in plan.scores.iter().enumerate() {
        let better = best.and_then(|b| plan.scores.get(b)).is_none_or(|b| s > b);
        if bad & (1 << i) == 0 && better {
            best = Some(i);
        }
    }
    Verdict {
        choice: best.map_or(Choice::Brake, Choice::Candidate),
        rejected,
    }
}

/// A detection as the filter uses it: `None` when too weak to be an agent.
#[derive(Debug, Clone, Copy)]
struct Moving {
    x: f32,
    y: f32,
    cos: f32,
    sin: f32,
    half_len: f32,
    half_wid: f32,
    speed: f32,
}

fn agent_boxes(agents: &[Agent; NUM_AGENT_QUERIES]) -> [Option<Moving>; NUM_AGENT_QUERIES] {
    let mut out = [None; NUM_AGENT_QUERIES];
    for (o, a) in out.iter_mut().zip(agents) {
        let finite = [a.x, a.y, a.heading, a.length, a.width, a.speed]
            .iter()
            .all(|v| v.is_finite());
        // `>` is false for NaN: a non-finite confidence is no agent.
        if finite && a.confidence() > SAFETY_MIN_CONFIDENCE {
            let size =
                |v: f32| libm::fminf(libm::fmaxf(v, AGENT_SIZE_RANGE[0]), AGENT_SIZE_RANGE[1]);
            *o = Some(Moving {
                x: a.x,
                y: a.y,
                cos: libm::cosf(a.heading),
                sin: libm::sinf(a.heading),
                half_len: size(a.length) / 2.0,
                half_wid: size(a.width) / 2.0,
                speed: libm::fminf(libm::fmaxf(a.speed, -AGENT_MAX_SPEED), AGENT_MAX_SPEED),
            });
        }
    }
    out
}

/// The ego poses checked along `t`: each plan pose preceded by the
/// midpoint from the pose before it (the origin before the first), so
/// sample `k` is at `(k + 1) · TRAJ_DT / 2` seconds.
fn samples(t: &Trajectory) -> [Pose; SAFETY_SAMPLES] {
    let mut out = [Pose::default(); SAFETY_SAMPLES];
    let mut prev = Pose::default();
    for (pair, &p) in out.chunks_exact_mut(2).zip(t.poses.iter()) {
        // Heading halfway along the shorter arc.
        let dh = wrap(p.heading - prev.heading);
        let mid = Pose {
            x: (prev.x + p.x) / 2.0,
            y: (prev.y + p.y) / 2.0,
            heading: wrap(prev.heading + dh / 2.0),
        };
        if let [a, b] = pair {
            *a = mid;
            *b = p;
        }
        prev = p;
    }
    out
}

/// `a` wrapped into (−π, π].
fn wrap(a: f32) -> f32 {
    use core::f32::consts::{PI, TAU};
    let r = libm::remainderf(a, TAU);
    if r <= -PI {
        r + TAU
    } else {
        r
    }
}

/// The semantic class of the cell under ego-frame point (x, y); `None`
/// outside the grid (the filter then cannot judge the point).
fn seg_class(seg: &[u8; SEG_H * SEG_W], x: f32, y: f32) -> Option<u8> {
    let (r, c) = bev_point_to_grid(x, y, SEG_H, SEG_W);
    // Cell centres sit at integer (r, c): the containing cell is the nearest.
    let (r, c) = (libm::floorf(r + 0.5), libm::floorf(c + 0.5));
    let inside = (0.0..SEG_H as f32).contains(&r) && (0.0..SEG_W as f32).contains(&c);
    inside.then(|| seg.get(r as usize * SEG_W + c as usize).copied())?
}

/// Off the road: background or a static object. Walkway cells count as
/// passable, since crosswalks are walkway cells in the semantic map and a
/// junction crossing runs over them.
fn off_road_class(c: u8) -> bool {
    c == SemanticClass::Background as u8 || c == SemanticClass::StaticObject as u8
}

/// Whether `t` leaves the predicted road, and whether it runs into one of
/// `boxes` while moving.
fn check(
    t: &Trajectory,
    seg: &[u8; SEG_H * SEG_W],
    boxes: &[Option<Moving>; NUM_AGENT_QUERIES],
) -> (bool, bool) {
    let (hl, hw) = (EGO_LENGTH_M / 2.0, EGO_WIDTH_M / 2.0);
    let (il, iw) = (hl - OFF_ROAD_INSET_M, hw - OFF_ROAD_INSET_M);
    let (mut off_road, mut collision) = (false, false);
    let mut prev = Pose::default();
    let mut touched = [false; NUM_AGENT_QUERIES];
    for (k, p) in samples(t).iter().enumerate().take(SAFETY_CHECKED_SAMPLES) {
        let (cos, sin) = (libm::cosf(p.heading), libm::sinf(p.heading));
        for (dl, dw) in [(il, iw), (il, -iw), (-il, iw), (-il, -iw)] {
            let (x, y) = (p.x + dl * cos - dw * sin, p.y + dl * sin + dw * cos);
            off_road |= seg_class(seg, x, y).is_some_and(off_road_class);
        }
        let speed = libm::hypotf(p.x - prev.x, p.y - prev.y) / (TRAJ_DT / 2.0);
        let time = (k + 1) as f32 * (TRAJ_DT / 2.0);
        let ego = Obb {
            x: p.x,
            y: p.y,
            cos,
            sin,
            half_len: hl,
            half_wid: hw,
        };
        for (b, seen) in boxes.iter().zip(touched.iter_mut()) {
            let Some(b) = b else { continue };
            let other = Obb {
                x: b.x + b.speed * time * b.cos,
                y: b.y + b.speed * time * b.sin,
                cos: b.cos,
                sin: b.sin,
                half_len: b.half_len,
                half_wid: b.half_wid,
            };
            // Fault is judged at the first contact only (the scorer's
            // rule): an agent extrapolated through the ego from behind
            // must not count once its centre has passed the ego's.
            if !*seen && ego.overlaps(&other) {
                *seen = true;
                let behind = bearing(p, other.x, other.y) > BEHIND_ANGLE;
                collision |= speed >= SAFETY_STANDING_SPEED && !behind;
            }
        }
        prev = *p;
    }
    (off_road, collision)
}

/// Angle (radians, [0, π]) between the heading of `p` and the direction
/// from `p` to (x, y).
fn bearing(p: &Pose, x: f32, y: f32) -> f32 {
    libm::fabsf(wrap(libm::atan2f(y - p.y, x - p.x) - p.heading))
}

/// An oriented box: centre, heading's cosine and sine, half extents.
#[derive(Debug, Clone, Copy)]
struct Obb {
    x: f32,
    y: f32,
    cos: f32,
    sin: f32,
    half_len: f32,
    half_wid: f32,
}

impl Obb {
    /// Separating-axis test on the four edge normals (touching counts as
    /// overlapping).
    fn overlaps(&self, o: &Obb) -> bool {
        let (dx, dy) = (o.x - self.x, o.y - self.y);
        // Half the extent of box `b` projected on unit axis (ax, ay).
        let radius = |b: &Obb, ax: f32, ay: f32| {
            b.half_len * libm::fabsf(b.cos * ax + b.sin * ay)
                + b.half_wid * libm::fabsf(-b.sin * ax + b.cos * ay)
        };
        [
            (self.cos, self.sin),
            (-self.sin, self.cos),
            (o.cos, o.sin),
            (-o.sin, o.cos),
        ]
        .iter()
        .all(|&(ax, ay)| libm::fabsf(dx * ax + dy * ay) <= radius(self, ax, ay) + radius(o, ax, ay))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::bev_cell_center;
    use crate::types::AgentClass;

    const ROAD: u8 = SemanticClass::Road as u8;
    const BACKGROUND: u8 = SemanticClass::Background as u8;

    /// A semantic map that is `class_of(x, y)` at each cell centre.
    fn seg(class_of: impl Fn(f32, f32) -> u8) -> [u8; SEG_H * SEG_W] {
        let mut m = [0u8; SEG_H * SEG_W];
        for (i, c) in m.iter_mut().enumerate() {
            let (x, y) = bev_cell_center(i / SEG_W, i % SEG_W, SEG_H, SEG_W);
            *c = class_of(x, y);
        }
        m
    }

    /// A straight road along +x, `half` metres either side of y = 0.
    fn road(half: f32) -> [u8; SEG_H * SEG_W] {
        seg(|_, y| if y.abs() < half { ROAD } else { BACKGROUND })
    }

    /// Constant speed `v` along +x with lateral drift `vy` (m/s).
    fn line(v: f32, vy: f32) -> Trajectory {
        let mut t = Trajectory::default();
        for (k, p) in t.poses.iter_mut().enumerate() {
            let s = (k + 1) as f32 * TRAJ_DT;
            *p = Pose {
                x: v * s,
                y: vy * s,
                heading: libm::atan2f(vy, v),
            };
        }
        t
    }

    /// Every candidate `t`, candidate `i` scored `scores[i]`, the best selected.
    fn plan_of(cands: &[(Trajectory, f32)]) -> Plan {
        let mut p = Plan::empty(1);
        for (i, &(t, s)) in cands.iter().enumerate() {
            p.candidates[i] = t;
            p.scores[i] = s;
        }
        for i in cands.len()..NUM_ANCHORS {
            p.scores[i] = -100.0 - i as f32;
        }
        p.selected = (0..NUM_ANCHORS).fold(0, |b, i| if p.scores[i] > p.scores[b] { i } else { b });
        p
    }

    fn car(x: f32, y: f32, heading: f32, speed: f32) -> Agent {
        Agent {
            x,
            y,
            heading,
            length: 4.5,
            width: 1.9,
            speed,
            class: AgentClass::Vehicle,
            logits: [6.0, -6.0, -6.0],
        }
    }

    fn no_agents() -> [Agent; NUM_AGENT_QUERIES] {
        [Agent::default(); NUM_AGENT_QUERIES]
    }

    fn with(agents: &[Agent]) -> [Agent; NUM_AGENT_QUERIES] {
        let mut a = no_agents();
        a[..agents.len()].copy_from_slice(agents);
        a
    }

    #[test]
    fn a_clean_plan_keeps_its_selection() {
        let p = plan_of(&[(line(5.0, 0.0), 1.0), (line(8.0, 0.0), 2.0)]);
        let v = filter(&p, &road(4.0), &no_agents());
        assert_eq!(v.choice, Choice::Candidate(1));
        assert_eq!(v.rejected, Rejections::default());
        assert!(!v.changed(&p));
        assert_eq!(v.trajectory(&p, 8.0), p.candidates[1]);
    }

    #[test]
    fn leaving_the_road_is_rejected_for_the_next_best() {
        // Drifting 2 m/s sideways leaves a ±3 m road after about 1.3 s;
        // the worse-scored straight candidate stays on it.
        let p = plan_of(&[
            (line(6.0, 2.0), 3.0),
            (line(6.0, 0.0), 1.0),
            (line(6.0, -2.0), 2.0),
        ]);
        let v = filter(&p, &road(3.0), &no_agents());
        assert_eq!(v.rejected.off_road & 0b111, 0b101);
        assert_eq!(v.rejected.collision, 0);
        assert_eq!(v.choice, Choice::Candidate(1));
        assert!(v.changed(&p));
    }

    #[test]
    fn a_box_flush_with_the_road_edge_is_not_off_road() {
        // The ego is 1.9 m wide: centred on a ±1.0 m road its sides overhang
        // by 0.05 m, within the half-cell inset.
        let p = plan_of(&[(line(6.0, 0.0), 1.0)]);
        assert_eq!(
            filter(&p, &road(1.0), &no_agents()).rejected.off_road & 1,
            0
        );
        // Half a metre off centre it is off.
        let mut shifted = line(6.0, 0.0);
        shifted.poses.iter_mut().for_each(|q| q.y = 1.0);
        let p = plan_of(&[(shifted, 1.0)]);
        assert_eq!(
            filter(&p, &road(1.0), &no_agents()).rejected.off_road & 1,
            1
        );
    }

    #[test]
    fn walkway_is_passable_static_objects_are_not() {
        let walk = SemanticClass::Walkway as u8;
        let stat = SemanticClass::StaticObject as u8;
        let crossing = seg(|x, y| {
            if (10.0..14.0).contains(&x) {
                walk
            } else if y.abs() < 3.0 {
                ROAD
            } else {
                BACKGROUND
            }
        });
        let p = plan_of(&[(line(6.0, 0.0), 1.0)]);
        assert_eq!(
            filter(&p, &crossing, &no_agents()).choice,
            Choice::Candidate(0)
        );
        let blocked = seg(|x, y| {
            if (10.0..12.0).contains(&x) && y.abs() < 1.0 {
                stat
            } else {
                ROAD
            }
        });
        let v = filter(&p, &blocked, &no_agents());
        assert_eq!(v.rejected.off_road & 1, 1);
        // The best one left: `plan_of`'s filler candidate 1, standing.
        assert_eq!(v.choice, Choice::Candidate(1));
    }

    #[test]
    fn points_beyond_the_grid_are_not_judged() {
        // A (finite, in-range) candidate 60 m ahead from its first pose:
        // past the grid's forward edge (56 m), where the map has nothing to
        // say; 50 m ahead it lies on this map's background.
        let mut far = line(0.0, 0.0);
        far.poses.iter_mut().for_each(|q| q.x = 60.0);
        let m = seg(|x, _| if x < 45.0 { ROAD } else { BACKGROUND });
        let p = plan_of(&[(far, 1.0)]);
        assert_eq!(filter(&p, &m, &no_agents()).rejected.off_road & 1, 0);
        far.poses.iter_mut().for_each(|q| q.x = 50.0);
        let p = plan_of(&[(far, 1.0)]);
        assert_eq!(filter(&p, &m, &no_agents()).rejected.off_road & 1, 1);
    }

    #[test]
    fn only_the_first_two_seconds_are_checked() {
        // Leaving a ±3 m road after 2.5 s (0.9 m/s sideways; the box's
        // front corner, turned with the heading, first) is not judged.
        let p = plan_of(&[(line(6.0, 0.9), 1.0)]);
        assert_eq!(
            filter(&p, &road(3.0), &no_agents()).rejected.off_road & 1,
            0
        );
        // At 1.5 m/s it is (1.7 s).
        let p = plan_of(&[(line(6.0, 1.5), 1.0)]);
        assert_eq!(
            filter(&p, &road(3.0), &no_agents()).rejected.off_road & 1,
            1
        );
        // Nor is a standing car reached at 3 s.
        let agents = with(&[car(6.0 * 3.0 + 2.3 + 2.25, 0.0, 0.0, 0.0)]);
        let p = plan_of(&[(line(6.0, 0.0), 1.0)]);
        assert_eq!(filter(&p, &road(4.0), &agents).rejected.collision & 1, 0);
    }

    #[test]
    fn a_stopped_car_ahead_rejects_driving_into_it_not_stopping() {
        // Car standing with its rear at x = 9.75 m: in 2 s, 6 m/s reaches
        // it (front bumper at 2.3 + 12 m), 3 m/s stays short (2.3 + 6 m).
        let agents = with(&[car(12.0, 0.0, 0.0, 0.0)]);
        let p = plan_of(&[(line(6.0, 0.0), 2.0), (line(3.0, 0.0), 1.0)]);
        let v = filter(&p, &road(4.0), &agents);
        assert_eq!(v.rejected.collision & 0b11, 0b01);
        assert_eq!(v.choice, Choice::Candidate(1));
    }

    #[test]
    fn a_leader_is_extrapolated_at_its_speed() {
        // A leader 12 m ahead at the ego's 8 m/s: never reached. Standing
        // still at the same place it would be.
        let p = plan_of(&[(line(8.0, 0.0), 1.0)]);
        let moving = with(&[car(12.0, 0.0, 0.0, 8.0)]);
        assert_eq!(filter(&p, &road(4.0), &moving).rejected.collision, 0);
        let standing = with(&[car(12.0, 0.0, 0.0, 0.0)]);
        assert_eq!(filter(&p, &road(4.0), &standing).rejected.collision & 1, 1);
        // Its heading carries the speed: crossing from the right at 5 m/s
        // it meets the ego at (10, 0) after 2 s.
        let crossing = with(&[car(10.0, -10.0, core::f32::consts::FRAC_PI_2, 5.0)]);
        let p = plan_of(&[(line(5.0, 0.0), 1.0)]);
        assert_eq!(filter(&p, &road(20.0), &crossing).rejected.collision & 1, 1);
    }

    #[test]
    fn rear_and_standing_contacts_are_the_others_fault() {
        // Catching up from behind at 12 m/s on an ego doing 4 m/s.
        let p = plan_of(&[(line(4.0, 0.0), 1.0)]);
        let behind = with(&[car(-8.0, 0.0, 0.0, 12.0)]);
        assert_eq!(filter(&p, &road(4.0), &behind).rejected.collision, 0);
        // A standing candidate with a car driving into it from ahead.
        let p = plan_of(&[(Trajectory::default(), 1.0)]);
        let oncoming = with(&[car(10.0, 0.0, core::f32::consts::PI, 5.0)]);
        assert_eq!(filter(&p, &road(4.0), &oncoming).rejected.collision, 0);
    }

    #[test]
    fn weak_or_broken_detections_are_ignored() {
        let p = plan_of(&[(line(6.0, 0.0), 1.0)]);
        let mut weak = car(20.0, 0.0, 0.0, 0.0);
        weak.logits = [-1.0, -6.0, -6.0];
        assert_eq!(filter(&p, &road(4.0), &with(&[weak])).rejected.collision, 0);
        let mut nan = car(20.0, 0.0, 0.0, 0.0);
        nan.speed = f32::NAN;
        assert_eq!(filter(&p, &road(4.0), &with(&[nan])).rejected.collision, 0);
        // An all-zero slot (σ(0) = 0.5) is no agent either.
        let zero = Agent {
            x: 20.0,
            length: 4.0,
            width: 2.0,
            ..Agent::default()
        };
        assert_eq!(filter(&p, &road(4.0), &with(&[zero])).rejected.collision, 0);
    }

    #[test]
    fn nothing_left_brakes() {
        let p = plan_of(&[(line(6.0, 0.0), 1.0)]);
        let wall = with(&[car(8.0, 0.0, 0.0, 0.0)]);
        // Every other slot of `plan_of` stands still at the origin, and a
        // standing candidate never collides: put them all off the road.
        let mut p = p;
        for t in p.candidates.iter_mut().skip(1) {
            *t = line(2.0, 5.0);
        }
        let v = filter(&p, &road(3.0), &wall);
        assert_eq!(v.rejected.any(), (1 << NUM_ANCHORS) - 1);
        assert_eq!(v.choice, Choice::Brake);
        assert_eq!(v.trajectory(&p, 6.0), braking_trajectory(6.0));
    }

    #[test]
    fn obb_overlap_matches_corner_geometry() {
        let b = |x: f32, y: f32, h: f32| Obb {
            x,
            y,
            cos: libm::cosf(h),
            sin: libm::sinf(h),
            half_len: 2.0,
            half_wid: 1.0,
        };
        let a = b(0.0, 0.0, 0.0);
        // Side by side along x: touching at 4 m, apart beyond.
        assert!(a.overlaps(&b(3.99, 0.0, 0.0)));
        assert!(!a.overlaps(&b(4.01, 0.0, 0.0)));
        // Rotated 45°: its corner reaches 2.121 m along x from its centre
        // (half-diagonal of a 4 × 2 box projected: (2 + 1)/√2).
        let r = core::f32::consts::FRAC_PI_4;
        assert!(a.overlaps(&b(2.0 + 2.12, 0.0, r)));
        assert!(!a.overlaps(&b(2.0 + 2.13, 0.0, r)));
        // A diagonal near-miss the axis-aligned bounds alone would call a hit.
        assert!(!a.overlaps(&b(3.9, 2.9, r)));
    }
}
