//! Road geometry in the world frame: straight roads, curves, merges and
//! junctions (4-way, T, 5-way; arms at irregular angles), with lanes, drivable
//! areas, raised medians, walkways, crosswalks and paint. The ego's approach always runs along +x from near the world origin;
//! `mod.rs` re-expresses everything in the ego frame at the end.

use super::scene::*;
use crate::fmath::DetMath;
use crate::geom::{
    self, add, dist, offset_polyline, point_at, polyline_length, scale, sub, wrap_angle, P2,
};
use diffrefiner::Command;
use std::f32::consts::{FRAC_PI_2, PI};

/// Metres of road kept behind the ego (the ego starts this far along its lane).
pub const BACK_M: f32 = 32.0;
/// Forward end (world x) of the roads along the ego's direction.
const FRONT_X: f32 = 125.0;
/// Depth of a crosswalk (along the road), metres.
pub const CROSSWALK_DEPTH: f32 = 3.0;
/// Distance of the stop lines before the junction box, metres.
pub const STOP_LINE_DIST: f32 = CROSSWALK_DEPTH + 1.2;
/// Width of a parking strip at the kerb, metres.
pub const PARKING_W: f32 = 2.4;
/// Width of a tram bed per track (gauge 1.435 m plus the tram's swept width).
pub const TRAM_TRACK_W: f32 = 3.2;

/// Road layouts the generator produces.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Topology {
    Straight,
    Curve,
    FourWay,
    /// Four arms plus a diagonal one.
    FiveWay,
    /// The ego's road ends at a T: turn left or right.
    TeeStem,
    /// The ego drives on the through road of a T; a side road leaves it.
    TeeSide,
    /// A lane of the ego's direction ends (lane drop) or begins (lane gain).
    Merge,
}

impl Topology {
    pub const ALL: [Topology; 7] = [
        Topology::Straight,
        Topology::Curve,
        Topology::FourWay,
        Topology::FiveWay,
        Topology::TeeStem,
        Topology::TeeSide,
        Topology::Merge,
    ];
}

/// A crosswalk: pedestrians walk from `a` to `b` (or back); both ends lie on walkways.
#[derive(Debug, Clone)]
pub struct Crosswalk {
    pub a: P2,
    pub b: P2,
}

/// A kerbside strip where cars park; `line` runs in the direction of the
/// adjacent traffic, the road is on its left.
#[derive(Debug, Clone)]
pub struct ParkingStrip {
    pub line: Vec<P2>,
}

/// Per-lane facts the simulation needs beyond the scene's `Lane`.
#[derive(Debug, Clone, Copy, Default)]
pub struct LaneInfo {
    /// Junction arm this lane approaches (incoming lanes) or, for connectors, comes from.
    pub arm: Option<usize>,
    /// Turn a connector makes.
    pub turn: Option<Command>,
    /// Lane of a road the ego may be placed on (its own direction).
    pub ego_side: bool,
    /// Width of the restricted (bus- or bike-only) strip to the right of
    /// this lane (rightmost lanes only), 0 = none.
    pub kerb_strip: f32,
}

/// A junction arm.
#[derive(Debug, Clone)]
pub struct Arm {
    /// Heading pointing away from the junction.
    pub heading: f32,
    /// Heading of the arm before its skew (W = π, N = π/2, E = 0, S = −π/2;
    /// a diagonal arm's own heading): decides the signal phase and which
    /// arm is opposite.
    pub nominal: f32,
    /// Major-road arms have priority over minor ones.
    pub major: bool,
    /// Lanes driving toward the junction, index 0 = rightmost.
    pub incoming: Vec<u32>,
    /// Lanes driving away, index 0 = rightmost.
    pub outgoing: Vec<u32>,
}

/// Signal aspect of a junction arm.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Aspect {
    Green,
    /// Stop if you comfortably can; not "red" for the scorer.
    Amber,
    Red,
}

/// Fixed-time signal plan: the W/E arms and the N/S arms take turns
/// (green, 4 s amber, 2 s all-red).
#[derive(Debug, Clone, Copy)]
pub struct SignalPlan {
    pub green_main: f32,
    pub green_cross: f32,
    /// Seconds into the cycle at t = 0.
    pub offset: f32,
}

impl SignalPlan {
    pub const AMBER: f32 = 4.0;
    pub const ALL_RED: f32 = 2.0;

    /// Aspect for the main (W/E) or cross (N/S) arms at time `t`.
    pub fn aspect(&self, main: bool, t: f32) -> Aspect {
        let a = Self::AMBER;
        let r = Self::ALL_RED;
        let cycle = self.green_main + self.green_cross + 2.0 * (a + r);
        let x = (t + self.offset).rem_euclid(cycle);
        // Main phase first, then the cross phase.
        let (start, green) = if main {
            (0.0, self.green_main)
        } else {
            (self.green_main + a + r, self.green_cross)
        };
        let y = (x - start).rem_euclid(cycle);
        if y < green {
            Aspect::Green
        } else if y < green + a {
            Aspect::Amber
        } else {
            Aspect::Red
        }
    }
}

/// A junction: the convex box spanned by its arms' mouths, and the arms.
#[derive(Debug, Clone)]
pub struct Junction {
    /// Where the arms' axes meet.
    pub center: P2,
    /// Half-extents of the smallest axis-aligned box about `center` that
    /// holds `polygon`; the box reaches exactly `center[0] - half[0]` on the
    /// ego's (W) side, where the ego's arm's mouth is.
    pub half: [f32; 2],
    pub arms: Vec<Arm>,
    /// Convex, counter-clockwise: each arm's mouth (its road end across the
    /// full width plus the margin) is an edge.
    pub polygon: Vec<P2>,
    /// Traffic signals, when the junction has them.
    pub signals: Option<SignalPlan>,
}

impl Junction {
    /// Aspect of arm `arm` at time `t` (None without signals).
    pub fn aspect(&self, arm: usize, t: f32) -> Option<Aspect> {
        let plan = self.signals?;
        let main = self.arms[arm].nominal.dcos().abs() > 0.9;
        Some(plan.aspect(main, t))
    }

    /// Stop geometry of an incoming lane: from its stop line to the box.
    pub fn stop_polygon(&self, lane: &Lane) -> Vec<P2> {
        let c = &lane.centerline;
        let end = c[c.len() - 1];
        let d = sub(end, c[c.len() - 2]);
        let h = d[1].datan2(d[0]);
        let f = [h.dcos(), h.dsin()];
        let l = scale([-h.dsin(), h.dcos()], lane.width / 2.0);
        let back = scale(f, -STOP_LINE_DIST);
        vec![
            add(end, l),
            add(add(end, l), back),
            sub(add(end, back), l),
            sub(end, l),
        ]
    }
}

/// The static world.
#[derive(Debug, Clone)]
pub struct World {
    pub topology: Topology,
    pub lanes: Vec<Lane>,
    pub info: Vec<LaneInfo>,
    pub areas: Vec<Area>,
    pub markings: Vec<Marking>,
    pub crosswalks: Vec<Crosswalk>,
    /// Centre lines of walkway strips (pedestrians walk along them).
    pub walkways: Vec<Vec<P2>>,
    pub parking: Vec<ParkingStrip>,
    /// Parking strip along the ego's lanes, if any.
    pub ego_strip: Option<usize>,
    /// Rightmost lane of the ego's direction on its road.
    pub kerb_lane: u32,
    pub junction: Option<Junction>,
    /// Ego placements: lane sequence of the route (the ego starts `BACK_M`
    /// along the first lane) and the matching command.
    pub ego_routes: Vec<(Vec<u32>, Command)>,
    /// Speed limit, m/s.
    pub speed_limit: f32,
    /// Cross-sections of the roads: (lanes forward, lanes backward, lane width).
    pub sections: Vec<(usize, usize, f32)>,
    /// Raised medians: (reference line along the median's middle, width).
    pub medians: Vec<(Vec<P2>, f32)>,
}

/// Parameters of one road.
#[derive(Debug, Clone)]
pub struct RoadSpec {
    /// Centre divider, in the forward direction.
    pub reference: Vec<P2>,
    pub n_fwd: usize,
    pub n_bwd: usize,
    pub width: f32,
    /// Width of a raised (non-drivable) median between the directions, 0 = none.
    pub median: f32,
    /// The median is a tram bed (restricted asphalt with rails, not raised).
    pub tram: bool,
    /// Width of a restricted (bus- or bike-only) strip beyond the rightmost
    /// forward / backward lane, 0 = none.
    pub restricted_fwd: f32,
    pub restricted_bwd: f32,
    pub walk_w: f32,
    /// Parking strip on the kerb of the forward (right) / backward (left) side.
    pub park_fwd: bool,
    pub park_bwd: bool,
    /// Forward lanes are the ego's direction.
    pub ego_fwd: bool,
    /// Backward lanes are the ego's direction.
    pub ego_bwd: bool,
}

/// Lane ids a road created, index 0 = rightmost of its direction.
#[derive(Debug, Clone, Default)]
pub struct RoadLanes {
    pub fwd: Vec<u32>,
    pub bwd: Vec<u32>,
}

/// Ring of the strip between lateral offsets `d0` and `d1` of `line`.
pub fn strip(line: &[P2], d0: f32, d1: f32) -> Vec<P2> {
    let mut ring = offset_polyline(line, d0);
    let mut other = offset_polyline(line, d1);
    other.reverse();
    ring.extend(other);
    ring
}

/// Part of `line` between arc lengths `s0` and `s1`, sampled every `step` metres.
pub fn sub_line(line: &[P2], s0: f32, s1: f32, step: f32) -> Vec<P2> {
    let n = ((s1 - s0) / step).ceil().max(1.0) as usize;
    (0..=n)
        .filter_map(|k| point_at(line, s0 + (s1 - s0) * k as f32 / n as f32).map(|(p, _)| p))
        .collect()
}

/// Polyline offset by a lateral distance that varies with arc length.
fn offset_var(line: &[P2], d: impl Fn(f32) -> f32) -> Vec<P2> {
    let s = geom::arc_lengths(line);
    let n = line.len();
    (0..n)
        .map(|i| {
            let t = sub(line[(i + 1).min(n - 1)], line[i.saturating_sub(1)]);
            let l = geom::norm(t).max(1e-9);
            add(line[i], scale([-t[1] / l, t[0] / l], d(s[i])))
        })
        .collect()
}

fn reversed(mut v: Vec<P2>) -> Vec<P2> {
    v.reverse();
    v
}

/// Cubic Bézier from `p0` (heading `h0`) to `p3` (heading `h3`), `n` + 1 points.
fn bezier(p0: P2, h0: f32, p3: P2, h3: f32, n: usize) -> Vec<P2> {
    let k = 0.39 * dist(p0, p3);
    let p1 = add(p0, scale([h0.dcos(), h0.dsin()], k));
    let p2 = sub(p3, scale([h3.dcos(), h3.dsin()], k));
    (0..=n)
        .map(|i| {
            let t = i as f32 / n as f32;
            let u = 1.0 - t;
            let c = [u * u * u, 3.0 * u * u * t, 3.0 * u * t * t, t * t * t];
            [
                c[0] * p0[0] + c[1] * p1[0] + c[2] * p2[0] + c[3] * p3[0],
                c[0] * p0[1] + c[1] * p1[1] + c[2] * p2[1] + c[3] * p3[1],
            ]
        })
        .collect()
}

impl World {
    fn new(topology: Topology, speed_limit: f32) -> Self {
        World {
            topology,
            lanes: vec![],
            info: vec![],
            areas: vec![],
            markings: vec![],
            crosswalks: vec![],
            walkways: vec![],
            parking: vec![],
            ego_strip: None,
            kerb_lane: 0,
            junction: None,
            ego_routes: vec![],
            speed_limit,
            sections: vec![],
            medians: vec![],
        }
    }

    fn add_lane(&mut self, centerline: Vec<P2>, width: f32, info: LaneInfo) -> u32 {
        let id = self.lanes.len() as u32;
        self.lanes.push(Lane {
            id,
            centerline,
            width,
            in_intersection: false,
            successors: vec![],
        });
        self.info.push(info);
        id
    }

    pub fn lane(&self, id: u32) -> &Lane {
        &self.lanes[id as usize]
    }

    /// An empty world (towns are assembled from junction worlds with [`World::append`]).
    pub fn empty(topology: Topology, speed_limit: f32) -> Self {
        World::new(topology, speed_limit)
    }

    /// Moves `other` by `d` and adds its map content to this world; its lane
    /// ids are renumbered after ours. Returns the first new lane id and its
    /// junction (moved). Ego placements and the parking strip marker are not
    /// carried over.
    pub fn append(&mut self, other: World, d: P2) -> (u32, Option<Junction>) {
        let base = self.lanes.len() as u32;
        let mv = |l: &[P2]| l.iter().map(|p| add(*p, d)).collect::<Vec<P2>>();
        for l in other.lanes {
            self.lanes.push(Lane {
                id: l.id + base,
                centerline: mv(&l.centerline),
                successors: l.successors.iter().map(|s| s + base).collect(),
                ..l
            });
        }
        self.info.extend(other.info);
        for a in other.areas {
            self.area(a.class, mv(&a.polygon));
        }
        for m in other.markings {
            self.mark(m.class, m.dashed, mv(&m.points));
        }
        for c in other.crosswalks {
            self.crosswalks.push(Crosswalk {
                a: add(c.a, d),
                b: add(c.b, d),
            });
        }
        self.walkways.extend(other.walkways.iter().map(|w| mv(w)));
        for p in other.parking {
            self.parking.push(ParkingStrip { line: mv(&p.line) });
        }
        self.sections.extend(other.sections);
        for (m, w) in other.medians {
            self.medians.push((mv(&m), w));
        }
        let junction = other.junction.map(|j| Junction {
            center: add(j.center, d),
            polygon: mv(&j.polygon),
            ..j
        });
        (base, junction)
    }

    fn mark(&mut self, class: MarkingClass, dashed: bool, points: Vec<P2>) {
        if points.len() >= 2 {
            self.markings.push(Marking {
                class,
                dashed,
                points,
            });
        }
    }

    fn area(&mut self, class: AreaClass, polygon: Vec<P2>) {
        if polygon.len() >= 3 {
            self.areas.push(Area { class, polygon });
        }
    }

    /// Adds a two-way road: lanes, road/parking/walkway areas and paint.
    pub fn add_road(&mut self, r: &RoadSpec) -> RoadLanes {
        let w = r.width;
        let line = &r.reference;
        let m = r.median / 2.0;
        self.sections.push((r.n_fwd, r.n_bwd, w));
        let mut out = RoadLanes::default();
        for k in 0..r.n_fwd {
            let c = offset_polyline(line, -(r.n_fwd as f32 - 0.5 - k as f32) * w - m);
            out.fwd.push(self.add_lane(
                c,
                w,
                LaneInfo {
                    ego_side: r.ego_fwd,
                    ..Default::default()
                },
            ));
        }
        for k in 0..r.n_bwd {
            let c = reversed(offset_polyline(
                line,
                (r.n_bwd as f32 - 0.5 - k as f32) * w + m,
            ));
            out.bwd.push(self.add_lane(
                c,
                w,
                LaneInfo {
                    ego_side: r.ego_bwd,
                    ..Default::default()
                },
            ));
        }
        // Lane edges, then the restricted strips' outer edges.
        let (lanes_right, lanes_left) = (-(r.n_fwd as f32) * w - m, r.n_bwd as f32 * w + m);
        let right = lanes_right - r.restricted_fwd;
        let left = lanes_left + r.restricted_bwd;
        for (k, rw) in [(0usize, r.restricted_fwd), (1, r.restricted_bwd)] {
            if rw <= 0.0 {
                continue;
            }
            let (inner, outer) = if k == 0 {
                (lanes_right, right)
            } else {
                (lanes_left, left)
            };
            // Coloured asphalt behind a solid line: a bus or bike lane.
            self.area(
                AreaClass::Restricted,
                strip(line, outer.min(inner), outer.max(inner)),
            );
            self.mark(
                MarkingClass::LaneDivider,
                false,
                offset_polyline(line, inner),
            );
            let ids = if k == 0 { &out.fwd } else { &out.bwd };
            if let Some(&id) = ids.first() {
                self.info[id as usize].kerb_strip = rw;
            }
        }
        if m > 0.0 && r.tram {
            // A tram bed between the directions: restricted, at road level,
            // with the rails of one track per 3.2 m, between two carriageways.
            self.area(AreaClass::Road, strip(line, lanes_right, -m));
            self.area(AreaClass::Road, strip(line, m, lanes_left));
            self.area(AreaClass::Restricted, strip(line, -m, m));
            self.mark(MarkingClass::LaneDivider, false, offset_polyline(line, -m));
            self.mark(MarkingClass::LaneDivider, false, offset_polyline(line, m));
            let tracks = (r.median / TRAM_TRACK_W).floor().max(1.0) as usize;
            for t in 0..tracks {
                let c = -m + (t as f32 + 0.5) * r.median / tracks as f32;
                for rail in [-0.72, 0.72] {
                    self.mark(MarkingClass::Rail, false, offset_polyline(line, c + rail));
                }
            }
            self.medians.push((line.clone(), r.median));
        } else if m > 0.0 {
            // Two carriageways; the median between them is no area (not drivable).
            self.area(AreaClass::Road, strip(line, lanes_right, -m));
            self.area(AreaClass::Road, strip(line, m, lanes_left));
            self.mark(MarkingClass::RoadEdge, false, offset_polyline(line, -m));
            self.mark(MarkingClass::RoadEdge, false, offset_polyline(line, m));
            self.medians.push((line.clone(), r.median));
        } else {
            self.area(AreaClass::Road, strip(line, lanes_right, lanes_left));
            self.mark(MarkingClass::CenterDivider, false, line.clone());
        }
        for j in 1..r.n_fwd {
            self.mark(
                MarkingClass::LaneDivider,
                true,
                offset_polyline(line, -(j as f32) * w - m),
            );
        }
        for j in 1..r.n_bwd {
            self.mark(
                MarkingClass::LaneDivider,
                true,
                offset_polyline(line, j as f32 * w + m),
            );
        }
        self.mark(MarkingClass::RoadEdge, false, offset_polyline(line, right));
        self.mark(MarkingClass::RoadEdge, false, offset_polyline(line, left));
        let mut walk_right = right;
        if r.park_fwd {
            if r.ego_fwd {
                self.ego_strip = Some(self.parking.len());
            }
            self.area(AreaClass::Parking, strip(line, right - PARKING_W, right));
            self.parking.push(ParkingStrip {
                line: offset_polyline(line, right - PARKING_W / 2.0),
            });
            walk_right -= PARKING_W;
        }
        let mut walk_left = left;
        if r.park_bwd {
            if r.ego_bwd {
                self.ego_strip = Some(self.parking.len());
            }
            self.area(AreaClass::Parking, strip(line, left, left + PARKING_W));
            self.parking.push(ParkingStrip {
                line: reversed(offset_polyline(line, left + PARKING_W / 2.0)),
            });
            walk_left += PARKING_W;
        }
        self.area(
            AreaClass::Walkway,
            strip(line, walk_right - r.walk_w, walk_right),
        );
        self.area(
            AreaClass::Walkway,
            strip(line, walk_left, walk_left + r.walk_w),
        );
        self.walkways
            .push(offset_polyline(line, walk_right - r.walk_w / 2.0));
        self.walkways
            .push(reversed(offset_polyline(line, walk_left + r.walk_w / 2.0)));
        out
    }

    /// A crosswalk across road `r` at arc length `s` of its reference line.
    pub fn add_crosswalk(&mut self, r: &RoadSpec, s: f32) {
        let Some((c, h)) = point_at(&r.reference, s) else {
            return;
        };
        let dir = [h.dcos(), h.dsin()];
        let nrm = [-h.dsin(), h.dcos()];
        let m = r.median / 2.0;
        let right = -(r.n_fwd as f32) * r.width
            - m
            - r.restricted_fwd
            - if r.park_fwd { PARKING_W } else { 0.0 };
        let left = r.n_bwd as f32 * r.width
            + m
            + r.restricted_bwd
            + if r.park_bwd { PARKING_W } else { 0.0 };
        let at = |lat: f32, lon: f32| add(add(c, scale(nrm, lat)), scale(dir, lon));
        let d = CROSSWALK_DEPTH / 2.0;
        self.area(
            AreaClass::Crosswalk,
            vec![at(right, -d), at(right, d), at(left, d), at(left, -d)],
        );
        let mut lat = right + 0.5;
        while lat < left - 0.3 {
            self.mark(
                MarkingClass::CrosswalkStripe,
                false,
                vec![at(lat, -d + 0.2), at(lat, d - 0.2)],
            );
            lat += 1.1;
        }
        self.crosswalks.push(Crosswalk {
            a: at(right - r.walk_w / 2.0, 0.0),
            b: at(left + r.walk_w / 2.0, 0.0),
        });
    }

    /// Stop line across the backward (incoming) lanes of `r` at arc length `s`.
    fn stop_line_bwd(&mut self, r: &RoadSpec, s: f32) {
        let l = sub_line(&r.reference, s, s + 0.01, 1.0);
        let m = r.median / 2.0;
        let a = offset_polyline(&l, m)[0];
        let b = offset_polyline(&l, r.n_bwd as f32 * r.width + m)[0];
        self.mark(MarkingClass::StopLine, false, vec![a, b]);
    }

    /// Adds a connector lane in the junction from the end of `from` to the start of `to`.
    fn connect(&mut self, from: u32, to: u32, turn: Command, arm: usize) -> u32 {
        let a = self.lane(from).centerline.clone();
        let b = self.lane(to).centerline.clone();
        let p0 = a[a.len() - 1];
        let h0 = {
            let d = sub(p0, a[a.len() - 2]);
            d[1].datan2(d[0])
        };
        let p3 = b[0];
        let h3 = {
            let d = sub(b[1], b[0]);
            d[1].datan2(d[0])
        };
        let straight = wrap_angle(h3 - h0).abs() < 0.05
            && geom::project(&[p0, add(p0, [h0.dcos(), h0.dsin()])], p3)
                .is_some_and(|p| p.lateral.abs() < 0.05);
        let line = if straight {
            vec![p0, p3]
        } else {
            bezier(p0, h0, p3, h3, 14)
        };
        let w = self.lane(from).width.min(self.lane(to).width);
        let id = self.add_lane(
            line,
            w,
            LaneInfo {
                arm: Some(arm),
                turn: Some(turn),
                ..Default::default()
            },
        );
        self.lanes[id as usize].in_intersection = true;
        self.lanes[id as usize].successors.push(to);
        self.lanes[from as usize].successors.push(id);
        id
    }
}

/// Random parameters of a road cross-section.
#[derive(Debug, Clone, Copy)]
pub struct Section {
    pub n_fwd: usize,
    pub n_bwd: usize,
    pub width: f32,
    pub walk_w: f32,
    pub park_fwd: bool,
    pub park_bwd: bool,
    /// Restricted (bus- or bike-only) strips beyond the rightmost lanes, 0 = none.
    pub restricted_fwd: f32,
    pub restricted_bwd: f32,
    /// A median, if any, is a tram bed.
    pub tram: bool,
}

impl Section {
    /// Half-width from the reference line to the outer edge of the wider
    /// carriageway side (lanes and restricted strip), median excluded.
    pub fn side_width(&self) -> f32 {
        (self.n_fwd as f32 * self.width + self.restricted_fwd)
            .max(self.n_bwd as f32 * self.width + self.restricted_bwd)
    }

    fn spec(&self, reference: Vec<P2>, ego_fwd: bool, ego_bwd: bool, median: f32) -> RoadSpec {
        RoadSpec {
            reference,
            n_fwd: self.n_fwd,
            n_bwd: self.n_bwd,
            width: self.width,
            median,
            tram: self.tram,
            restricted_fwd: self.restricted_fwd,
            restricted_bwd: self.restricted_bwd,
            walk_w: self.walk_w,
            park_fwd: self.park_fwd,
            park_bwd: self.park_bwd,
            ego_fwd,
            ego_bwd,
        }
    }
}

/// A straight road along +x, optionally with a mid-block crosswalk at x = `crosswalk_x`.
pub fn straight(sec: Section, speed_limit: f32, crosswalk_x: Option<f32>) -> World {
    straight_median(sec, 0.0, speed_limit, crosswalk_x)
}

/// [`straight`] with a raised median of width `median` (0 = none).
pub fn straight_median(
    sec: Section,
    median: f32,
    speed_limit: f32,
    crosswalk_x: Option<f32>,
) -> World {
    let mut w = World::new(Topology::Straight, speed_limit);
    let spec = sec.spec(vec![[-BACK_M, 0.0], [FRONT_X, 0.0]], true, false, median);
    let lanes = w.add_road(&spec);
    if let Some(x) = crosswalk_x {
        w.add_crosswalk(&spec, x + BACK_M);
    }
    w.kerb_lane = lanes.fwd[0];
    w.ego_routes = lanes
        .fwd
        .iter()
        .map(|&l| (vec![l], Command::Straight))
        .collect();
    w
}

/// A road that runs straight for `lead` metres past the ego, then bends by
/// `angle` (positive = left) with radius `radius`, then runs straight.
pub fn curve(sec: Section, speed_limit: f32, lead: f32, radius: f32, angle: f32) -> World {
    curve_median(sec, 0.0, speed_limit, lead, radius, angle)
}

/// [`curve`] with a raised median of width `median` (0 = none).
pub fn curve_median(
    sec: Section,
    median: f32,
    speed_limit: f32,
    lead: f32,
    radius: f32,
    angle: f32,
) -> World {
    let mut w = World::new(Topology::Curve, speed_limit);
    let mut line = vec![[-BACK_M, 0.0], [lead, 0.0]];
    let arc = radius * angle.abs();
    let n = ((arc / 2.5).ceil() as usize).max(4);
    let sign = angle.signum();
    let centre = [lead, sign * radius];
    for k in 1..=n {
        let a = angle.abs() * k as f32 / n as f32;
        // Point on the circle about `centre`, starting at (lead, 0) heading +x.
        line.push(add(centre, [radius * a.dsin(), -sign * radius * a.dcos()]));
    }
    let remaining = (FRONT_X + 10.0 - lead - arc).max(10.0);
    let end = line[line.len() - 1];
    line.push(add(end, scale([angle.dcos(), angle.dsin()], remaining)));
    // Keep the content near the BEV: stop where the road leaves the area of interest.
    let mut kept = vec![line[0]];
    for p in line.iter().skip(1) {
        kept.push(*p);
        if p[1].abs() > 70.0 || p[0] > FRONT_X + 3.0 || p[0] < -BACK_M - 1.0 {
            break;
        }
    }
    let spec = sec.spec(kept, true, false, median);
    let lanes = w.add_road(&spec);
    w.kerb_lane = lanes.fwd[0];
    w.ego_routes = lanes
        .fwd
        .iter()
        .map(|&l| (vec![l], Command::Straight))
        .collect();
    w
}

/// Lane drop (`gain` = false: the rightmost lane ends, tapering into the next
/// one between x0 and x0 + taper) or lane gain (a rightmost lane appears there).
pub fn merge(sec: Section, speed_limit: f32, x0: f32, taper: f32, gain: bool) -> World {
    let mut w = World::new(Topology::Merge, speed_limit);
    let n = sec.n_fwd.max(2);
    let lw = sec.width;
    let reference = vec![[-BACK_M, 0.0], [FRONT_X, 0.0]];
    let fine = geom::resample(&reference, 2.0);
    // Fraction of the outer lane present at arc length s.
    let present = move |s: f32| {
        let x = s - BACK_M;
        let t = ((x - x0) / taper).clamp(0.0, 1.0);
        let smooth = 0.5 - 0.5 * (PI * t).dcos();
        if gain {
            smooth
        } else {
            1.0 - smooth
        }
    };
    w.sections.push((n, sec.n_bwd, lw));
    let right_of_inner = -((n - 1) as f32) * lw;
    let mut ids = vec![];
    // Outer lane: its centre moves from the inner neighbour's centre out to its own.
    let outer_full = offset_var(&fine, |s| right_of_inner + lw * 0.5 - lw * present(s));
    let (s_a, s_b) = if gain {
        (x0 + BACK_M, f32::INFINITY)
    } else {
        (0.0, x0 + taper + BACK_M)
    };
    let outer: Vec<P2> = geom::arc_lengths(&fine)
        .iter()
        .zip(outer_full.iter())
        .filter(|(s, _)| **s >= s_a - 1e-3 && **s <= s_b + 1e-3)
        .map(|(_, p)| *p)
        .collect();
    ids.push(w.add_lane(
        outer,
        lw,
        LaneInfo {
            ego_side: true,
            ..Default::default()
        },
    ));
    for k in 1..n {
        let c = offset_polyline(&reference, -(n as f32 - 0.5 - k as f32) * lw);
        ids.push(w.add_lane(
            c,
            lw,
            LaneInfo {
                ego_side: true,
                ..Default::default()
            },
        ));
    }
    if !gain {
        w.lanes[ids[0] as usize].successors.push(ids[1]);
    } else {
        w.lanes[ids[1] as usize].successors.push(ids[0]);
    }
    for k in 0..sec.n_bwd {
        let c = reversed(offset_polyline(
            &reference,
            (sec.n_bwd as f32 - 0.5 - k as f32) * lw,
        ));
        w.add_lane(c, lw, LaneInfo::default());
    }
    let left = sec.n_bwd as f32 * lw;
    let right_edge = offset_var(&fine, |s| right_of_inner - lw * present(s));
    let mut ring = right_edge.clone();
    ring.extend(reversed(offset_polyline(&reference, left)));
    w.area(AreaClass::Road, ring);
    w.mark(MarkingClass::CenterDivider, false, reference.clone());
    for j in 1..n - 1 {
        w.mark(
            MarkingClass::LaneDivider,
            true,
            offset_polyline(&reference, -(j as f32) * lw),
        );
    }
    for j in 1..sec.n_bwd {
        w.mark(
            MarkingClass::LaneDivider,
            true,
            offset_polyline(&reference, j as f32 * lw),
        );
    }
    // The divider of the outer lane is painted where the lane is at full width.
    let div: Vec<P2> = geom::arc_lengths(&fine)
        .iter()
        .zip(offset_polyline(&fine, right_of_inner).iter())
        .filter(|(s, _)| present(**s) > 0.999)
        .map(|(_, p)| *p)
        .collect();
    w.mark(MarkingClass::LaneDivider, true, div);
    w.mark(MarkingClass::RoadEdge, false, right_edge.clone());
    w.mark(
        MarkingClass::RoadEdge,
        false,
        offset_polyline(&reference, left),
    );
    let walk_in = right_edge;
    let walk_out = offset_var(&fine, |s| right_of_inner - lw * present(s) - sec.walk_w);
    let mut wring = walk_out.clone();
    wring.extend(reversed(walk_in));
    w.area(AreaClass::Walkway, wring);
    w.walkways.push(offset_var(&fine, |s| {
        right_of_inner - lw * present(s) - sec.walk_w / 2.0
    }));
    w.area(
        AreaClass::Walkway,
        strip(&reference, left, left + sec.walk_w),
    );
    w.walkways.push(reversed(offset_polyline(
        &reference,
        left + sec.walk_w / 2.0,
    )));
    w.kerb_lane = ids[0];
    // The ego starts `BACK_M` along its lane: not in a lane that only begins ahead.
    w.ego_routes = ids
        .iter()
        .enumerate()
        .filter(|(k, _)| !(gain && *k == 0))
        .map(|(k, &l)| {
            if k == 0 {
                (vec![ids[0], ids[1]], Command::Straight)
            } else {
                (vec![l], Command::Straight)
            }
        })
        .collect();
    w
}

/// Junction layouts.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum JunctionKind {
    FourWay,
    /// Arms W (ego), N, E, S and a diagonal one (`JunctionShape::diagonal`);
    /// the diagonal road is minor.
    FiveWay,
    /// Arms W (ego), N, S.
    TeeStem,
    /// Arms W (ego), E and one side arm (N when `side_left`).
    TeeSide {
        side_left: bool,
    },
}

/// Parameters of a junction scene.
#[derive(Debug, Clone, Copy)]
pub struct JunctionSpec {
    pub kind: JunctionKind,
    /// Cross-section of the ego's road (W and E arms).
    pub main: Section,
    /// Cross-section of the crossing road (N and S arms; the diagonal arm too).
    pub cross: Section,
    /// Distance from the ego to the junction box, metres.
    pub box_dist: f32,
    /// Extra room around the lanes inside the box (turn radius), metres.
    pub margin: f32,
    pub speed_limit: f32,
    /// The W/E road has priority (else the N/S road does); ignored with signals.
    pub main_major: bool,
    /// Traffic signals (then no arm yields to another except left turns to oncoming traffic).
    pub signals: Option<SignalPlan>,
}

/// Geometry of a junction beyond its [`JunctionSpec`]; the default is the
/// axis-aligned junction without medians.
#[derive(Debug, Clone, Copy, Default)]
pub struct JunctionShape {
    /// Heading skews of the N, E and S arms from their nominal headings, radians.
    pub skew: [f32; 3],
    /// Heading of the diagonal arm of a [`JunctionKind::FiveWay`].
    pub diagonal: f32,
    /// Median widths of the main (W/E) and the crossing (N/S) road, 0 = none.
    pub median: [f32; 2],
}

/// Smallest angle between neighbouring arms of the headings `h`.
pub fn min_arm_gap(h: &[f32]) -> f32 {
    let mut a: Vec<f32> = h.iter().map(|x| x.rem_euclid(2.0 * PI)).collect();
    a.sort_by(f32::total_cmp);
    (0..a.len())
        .map(|i| {
            if i + 1 < a.len() {
                a[i + 1] - a[i]
            } else {
                a[0] + 2.0 * PI - a[i]
            }
        })
        .fold(f32::MAX, f32::min)
}

/// Relative angles below this (radians) count as driving straight on.
pub const STRAIGHT_TOL: f32 = 0.42;

/// Headings (nominal, actual) of the arms of a junction, ego's W arm first,
/// then N, E, S (those present) and the diagonal.
pub fn arm_headings(kind: JunctionKind, shape: &JunctionShape) -> Vec<(f32, f32)> {
    let (e, n, s) = match kind {
        JunctionKind::FourWay | JunctionKind::FiveWay => (true, true, true),
        JunctionKind::TeeStem => (false, true, true),
        JunctionKind::TeeSide { side_left } => (true, side_left, !side_left),
    };
    let mut out = vec![(PI, PI)];
    if n {
        out.push((FRAC_PI_2, FRAC_PI_2 + shape.skew[0]));
    }
    if e {
        out.push((0.0, shape.skew[1]));
    }
    if s {
        out.push((-FRAC_PI_2, -FRAC_PI_2 + shape.skew[2]));
    }
    if kind == JunctionKind::FiveWay {
        out.push((shape.diagonal, shape.diagonal));
    }
    out
}

/// A junction with the ego approaching along +x on the W arm (axis-aligned arms).
pub fn junction(j: &JunctionSpec) -> World {
    junction_shaped(j, &JunctionShape::default())
}

/// A junction with the ego approaching along +x on the W arm; the other arms
/// are skewed by `shape`. The box is the convex region spanned by the arms'
/// mouths; each mouth is far enough out that neighbouring arms' roads (and
/// their walkways) do not overlap outside the box.
pub fn junction_shaped(j: &JunctionSpec, shape: &JunctionShape) -> World {
    junction_arms(j, shape, None)
}

/// [`junction_shaped`] with every arm's road `arm_len(arm, mouth distance)`
/// metres long beyond its mouth instead of the scene lengths (the towns of
/// `drive` end each arm halfway to the next junction).
pub fn junction_arms(
    j: &JunctionSpec,
    shape: &JunctionShape,
    arm_len: Option<&dyn Fn(usize, f32) -> f32>,
) -> World {
    let topo = match j.kind {
        JunctionKind::FourWay => Topology::FourWay,
        JunctionKind::FiveWay => Topology::FiveWay,
        JunctionKind::TeeStem => Topology::TeeStem,
        JunctionKind::TeeSide { .. } => Topology::TeeSide,
    };
    let mut w = World::new(topo, j.speed_limit);
    let main_major = j.main_major || j.signals.is_some();
    let cross_major = !j.main_major || j.signals.is_some();
    struct ArmGeo {
        nominal: f32,
        h: f32,
        sec: Section,
        median: f32,
        major: bool,
        /// Half-width of the mouth (road plus margin), of the road, of road + parking + walkway.
        w: f32,
        r: f32,
        o: f32,
        d: f32,
    }
    let headings = arm_headings(j.kind, shape);
    let mut arms_g: Vec<ArmGeo> = headings
        .iter()
        .enumerate()
        .map(|(ai, &(nominal, h))| {
            let diag = j.kind == JunctionKind::FiveWay && ai + 1 == headings.len();
            let main = nominal.dcos().abs() > 0.9 && !diag;
            let (sec, median) = if main {
                (j.main, shape.median[0])
            } else if diag {
                (j.cross, 0.0)
            } else {
                (j.cross, shape.median[1])
            };
            let r = sec.side_width() + median / 2.0;
            let park = if sec.park_fwd || sec.park_bwd {
                PARKING_W
            } else {
                0.0
            };
            ArmGeo {
                nominal,
                h,
                sec,
                median,
                major: if diag {
                    j.signals.is_some()
                } else if main {
                    main_major
                } else {
                    cross_major
                },
                w: r + j.margin,
                r,
                o: r + park + sec.walk_w,
                d: 0.0,
            }
        })
        .collect();
    // Counter-clockwise order of the arms.
    let mut ccw: Vec<usize> = (0..arms_g.len()).collect();
    ccw.sort_by(|&a, &b| {
        arms_g[a]
            .h
            .rem_euclid(2.0 * PI)
            .total_cmp(&arms_g[b].h.rem_euclid(2.0 * PI))
    });
    let n_arms = ccw.len();
    // Mouth distances: neighbouring arms' road edges (and a walkway against
    // the neighbour's road) meet no further out than the mouths.
    for k in 0..n_arms {
        let (a, b) = (ccw[k], ccw[(k + 1) % n_arms]);
        let gap = (arms_g[b].h - arms_g[a].h).rem_euclid(2.0 * PI);
        if gap > 150f32.to_radians() {
            continue;
        }
        let (sn, cs) = (gap.dsin(), gap.dcos());
        let (wa, wb) = (arms_g[a].w, arms_g[b].w);
        let (ra, rb, oa, ob) = (arms_g[a].r, arms_g[b].r, arms_g[a].o, arms_g[b].o);
        let da = ((wb + wa * cs) / sn).max((rb + oa * cs) / sn);
        let db = ((wa + wb * cs) / sn).max((ra + ob * cs) / sn);
        arms_g[a].d = arms_g[a].d.max(da).max(2.0);
        arms_g[b].d = arms_g[b].d.max(db).max(2.0);
    }
    let mouth = |g: &ArmGeo| -> [P2; 2] {
        let u = [g.h.dcos(), g.h.dsin()];
        let n = [-u[1], u[0]];
        let m = scale(u, g.d);
        [sub(m, scale(n, g.w)), add(m, scale(n, g.w))]
    };
    // Convex position: every mouth is a supporting line of the others' mouths.
    for _ in 0..50 {
        let mut moved = false;
        for a in 0..n_arms {
            let u = [arms_g[a].h.dcos(), arms_g[a].h.dsin()];
            let mut need = arms_g[a].d;
            for (b, g) in arms_g.iter().enumerate() {
                if b != a {
                    for q in mouth(g) {
                        need = need.max(geom::dot(q, u));
                    }
                }
            }
            if need > arms_g[a].d + 1e-4 {
                arms_g[a].d = need;
                moved = true;
            }
        }
        if !moved {
            break;
        }
    }
    let d_w = arms_g[0].d;
    let center = [j.box_dist + d_w, 0.0];
    let polygon: Vec<P2> = ccw
        .iter()
        .flat_map(|&a| mouth(&arms_g[a]))
        .map(|p| add(center, p))
        .collect();
    // Side arms reach ~62 m out, further when the junction is close so that
    // a turning route still runs ≥ 80 m ahead of the ego (next frame
    // included) even when a skewed arm's mouth is close to the ego's; 92 m
    // keeps ≥ 80 m beyond the box for an ego that starts inside it.
    let mut arms = vec![];
    for (ai, g) in arms_g.iter().enumerate() {
        let len = if let Some(f) = arm_len {
            f(ai, g.d)
        } else if ai == 0 {
            center[0] - d_w + BACK_M
        } else if g.nominal == 0.0 {
            (FRONT_X - center[0] - g.d).max(92.0)
        } else {
            (92.0 - g.d).max(95.0 - j.box_dist)
        };
        let dir = [g.h.dcos(), g.h.dsin()];
        let start = add(center, scale(dir, g.d));
        let reference = vec![start, add(start, scale(dir, len))];
        // The ego drives toward the junction on the W arm: its backward lanes.
        let spec = g.sec.spec(reference, false, ai == 0, g.median);
        let lanes = w.add_road(&spec);
        for &l in &lanes.bwd {
            w.info[l as usize].arm = Some(ai);
        }
        w.add_crosswalk(&spec, 0.6 + CROSSWALK_DEPTH / 2.0);
        w.stop_line_bwd(&spec, STOP_LINE_DIST);
        arms.push(Arm {
            heading: g.h,
            nominal: g.nominal,
            major: g.major,
            incoming: lanes.bwd.clone(),
            outgoing: lanes.fwd.clone(),
        });
    }
    // The area reaches 10 cm past the box into the roads: where a mouth
    // edge and a road end are collinear but do not share corners, rounding
    // the map to 1 cm in the ego frame could otherwise open a crack between
    // them that a box corner on the seam falls into.
    let grown: Vec<P2> = polygon
        .iter()
        .map(|&p| {
            let r = sub(p, center);
            let n = (r[0] * r[0] + r[1] * r[1]).sqrt().max(1e-3);
            add(p, scale(r, 0.1 / n))
        })
        .collect();
    w.area(AreaClass::Intersection, grown);
    // A missing arm leaves a walkway (and a road edge) along that side of the box.
    let ww = j.main.walk_w.max(j.cross.walk_w);
    for missing in [0.0, FRAC_PI_2, -FRAC_PI_2] {
        if headings.iter().any(|x| x.0 == missing) {
            continue;
        }
        let Some(k) = (0..n_arms).find(|&k| {
            let (a, b) = (ccw[k], ccw[(k + 1) % n_arms]);
            let gap = (arms_g[b].h - arms_g[a].h).rem_euclid(2.0 * PI);
            (missing - arms_g[a].h).rem_euclid(2.0 * PI) < gap
        }) else {
            continue;
        };
        // Edge from arm k's left mouth end to the next arm's right mouth end.
        let pa = polygon[2 * k + 1];
        let pb = polygon[(2 * k + 2) % polygon.len()];
        let t = scale(sub(pb, pa), 1.0 / dist(pa, pb).max(1e-6));
        let out = [t[1], -t[0]];
        let a0 = sub(pa, scale(t, ww));
        let b0 = add(pb, scale(t, ww));
        let ring = vec![a0, b0, add(b0, scale(out, ww)), add(a0, scale(out, ww))];
        let walk_line = vec![add(a0, scale(out, ww / 2.0)), add(b0, scale(out, ww / 2.0))];
        w.area(AreaClass::Walkway, ring);
        w.walkways.push(walk_line);
        w.mark(MarkingClass::RoadEdge, false, vec![pa, pb]);
    }
    let half = polygon.iter().fold([0.0f32; 2], |h, p| {
        [
            h[0].max((p[0] - center[0]).abs()),
            h[1].max((p[1] - center[1]).abs()),
        ]
    });
    let junc = Junction {
        center,
        half,
        arms: arms.clone(),
        polygon,
        signals: j.signals,
    };
    // Connectors: right turns from/to the rightmost lanes, left turns between
    // the leftmost lanes, straight lane k to lane k.
    let mut ego_routes = vec![];
    for (ai, a) in arms.iter().enumerate() {
        for (bi, b) in arms.iter().enumerate() {
            if ai == bi || a.incoming.is_empty() || b.outgoing.is_empty() {
                continue;
            }
            let turn = turn_between(a.heading, b.heading);
            let pairs: Vec<(usize, usize)> = match turn {
                Command::Right => vec![(0, 0)],
                Command::Left => vec![(a.incoming.len() - 1, b.outgoing.len() - 1)],
                _ => (0..a.incoming.len())
                    .map(|k| (k, k.min(b.outgoing.len() - 1)))
                    .collect(),
            };
            for (ka, kb) in pairs {
                let c = w.connect(a.incoming[ka], b.outgoing[kb], turn, ai);
                if ai == 0 {
                    ego_routes.push((vec![a.incoming[ka], c, b.outgoing[kb]], turn));
                }
            }
        }
    }
    w.kerb_lane = arms[0].incoming[0];
    w.ego_routes = ego_routes;
    w.junction = Some(junc);
    w
}

/// The turn from the arm with heading `from` (pointing away from the
/// junction) into the arm with heading `to`.
pub fn turn_between(from: f32, to: f32) -> Command {
    let rel = wrap_angle(to - (from + PI));
    if rel.abs() < STRAIGHT_TOL {
        Command::Straight
    } else if rel > 0.0 {
        Command::Left
    } else {
        Command::Right
    }
}

/// Concatenates lane centrelines into one polyline; a successor that is
/// joined mid-lane (lane drop) contributes only its part past the join.
pub fn chain(world: &World, lanes: &[u32]) -> Vec<P2> {
    let mut out: Vec<P2> = vec![];
    for &id in lanes {
        let c = &world.lane(id).centerline;
        if out.is_empty() {
            out.extend_from_slice(c);
            continue;
        }
        let last = out[out.len() - 1];
        let s_join = geom::project(c, last).map_or(0.0, |p| p.s);
        let arc = geom::arc_lengths(c);
        out.extend(
            c.iter()
                .zip(arc.iter())
                .filter(|(_, s)| **s > s_join + 0.5)
                .map(|(p, _)| *p),
        );
    }
    out
}

/// Total arc length of a lane.
pub fn lane_length(world: &World, id: u32) -> f32 {
    polyline_length(&world.lane(id).centerline)
}
