//! The scene: plain data describing one driving situation at t = 0, in the
//! ego frame (ego at the origin, heading 0, x forward, y left). This is the
//! interface between the world generator, the sensor renderer, the scorer and
//! the JSON scene format (`docs/SCENE_FORMAT.md`), so scenes from another
//! simulator only need to be expressed in this form.

use crate::geom::{self, P2};
use diffrefiner::types::{SIGNAL_MAX_DISTANCE_M, SIGNAL_MIN_DISTANCE_M};
use diffrefiner::{Command, Signal, SignalState, Trajectory};
use serde::{Deserialize, Serialize};

/// Version of the scene data model / JSON form.
pub const SCENE_FORMAT_VERSION: u32 = 1;

/// One driving situation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Scene {
    /// Must equal [`SCENE_FORMAT_VERSION`].
    pub format_version: u32,
    /// Human-readable identifier, e.g. `test-s7-000042`.
    pub name: String,
    /// Ego state at t = 0 (pose is the origin by definition).
    pub ego: EgoState,
    /// Driving command consistent with `route`.
    pub command: Command,
    /// Static map.
    pub map: Map,
    /// Other road users and static obstacles, with their futures.
    pub agents: Vec<Agent>,
    /// Traffic lights (empty when the scene has none).
    #[serde(default)]
    pub traffic_lights: Vec<TrafficLight>,
    /// Route centreline the ego should follow (direction of travel, starting
    /// at or behind the ego): used for progress (EP) and lane keeping (LK).
    pub route: Vec<P2>,
    /// Ground-truth (expert) trajectory: 8 poses at 0.5 s.
    pub expert: Trajectory,
    /// The same world 0.5 s later (ego moved along the expert), expressed in
    /// the ego frame of that moment; used by the scorer's extended comfort
    /// (EC), which compares consecutive plans. Absent → EC counts as 1.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub next_frame: Option<Box<Scene>>,
}

/// Ego vehicle state at t = 0.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EgoState {
    /// Velocity (vx, vy) in the ego frame, m/s.
    pub velocity: [f32; 2],
    /// Acceleration (ax, ay) in the ego frame, m/s².
    pub acceleration: [f32; 2],
    /// Box length, metres.
    pub length: f32,
    /// Box width, metres.
    pub width: f32,
    /// The traffic signal governing the route ahead and the distance along
    /// the route to its stop line (the planner's signal input). Optional in
    /// JSON: when absent the importer derives it with [`derive_signal`];
    /// serde's own default (a dataset line without it) is `Unknown`.
    #[serde(default)]
    pub signal: Signal,
}

/// Static map: lanes, areas and paint.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Map {
    /// Lanes with centrelines in the direction of travel.
    pub lanes: Vec<Lane>,
    /// Polygonal areas (drivable surface, walkways, crosswalks...).
    pub areas: Vec<Area>,
    /// Painted lines and edges (what the ground-intensity channel shows).
    pub markings: Vec<Marking>,
}

/// One lane.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Lane {
    /// Unique within the scene.
    pub id: u32,
    /// Centreline vertices in the direction of travel (≥ 2).
    pub centerline: Vec<P2>,
    /// Lane width, metres.
    pub width: f32,
    /// True for connector lanes inside an intersection (LK and DDC skip them).
    #[serde(default)]
    pub in_intersection: bool,
    /// Lanes this one leads into.
    #[serde(default)]
    pub successors: Vec<u32>,
}

/// Classes of polygonal map areas.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AreaClass {
    /// Drivable road surface between junctions.
    Road,
    /// Drivable junction area.
    Intersection,
    /// Drivable car park / lay-by.
    Parking,
    /// Walkway (not drivable).
    Walkway,
    /// Crosswalk (lies on drivable road; pedestrians have priority).
    Crosswalk,
    /// Asphalt the ego may not drive on: a bus- or bike-only lane, a tram
    /// bed (not drivable).
    Restricted,
}

impl AreaClass {
    /// Whether the ego may drive on this area (NAVSIM: lanes, intersections, car parks).
    pub fn drivable(self) -> bool {
        matches!(
            self,
            AreaClass::Road | AreaClass::Intersection | AreaClass::Parking | AreaClass::Crosswalk
        )
    }
}

/// A polygonal area.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Area {
    /// What the area is.
    pub class: AreaClass,
    /// Vertex ring (not closed: the last vertex connects to the first), ≥ 3.
    pub polygon: Vec<P2>,
}

/// Classes of painted lines.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MarkingClass {
    /// Between lanes of the same direction.
    LaneDivider,
    /// Between opposing directions.
    CenterDivider,
    /// Road edge line.
    RoadEdge,
    /// Stop line at a junction.
    StopLine,
    /// Crosswalk stripe.
    CrosswalkStripe,
    /// A tram rail (steel, flush with the road).
    Rail,
}

/// A painted polyline.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Marking {
    /// What the line is.
    pub class: MarkingClass,
    /// Whether it is painted dashed.
    #[serde(default)]
    pub dashed: bool,
    /// Vertices (≥ 2).
    pub points: Vec<P2>,
}

/// Kinds of agents.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AgentKind {
    /// Car, truck, bus (moving or parked).
    Vehicle,
    /// Pedestrian.
    Pedestrian,
    /// Static obstacle: barrier, cone, debris.
    StaticObject,
    /// Bicycle with its rider, on the carriageway or a bike lane.
    Bicycle,
}

/// One agent's state at one instant.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AgentState {
    /// Box centre x, metres.
    pub x: f32,
    /// Box centre y, metres.
    pub y: f32,
    /// Heading, radians CCW.
    pub heading: f32,
    /// Speed along the heading, m/s.
    pub speed: f32,
}

/// An agent with its future.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Agent {
    /// Unique within the scene.
    pub id: u32,
    /// What it is.
    pub kind: AgentKind,
    /// Box length, metres.
    pub length: f32,
    /// Box width, metres.
    pub width: f32,
    /// States at 10 Hz from t = 0 to t = 4 s: exactly `SIM_STATES` (41) entries.
    pub states: Vec<AgentState>,
}

/// A traffic light controlling entry past a stop geometry.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrafficLight {
    /// Lane the light controls.
    pub lane_id: u32,
    /// Stop geometry (polygon) the ego must not enter while red.
    pub stop_polygon: Vec<P2>,
    /// Red at each 10 Hz step from t = 0 (41 entries).
    pub red: Vec<bool>,
}

/// The signal of `scene` as its map implies it: walking the route forward
/// from the ego (its projection onto the route), the first traffic-light
/// `stop_polygon` the route enters gives `Red` when that light is red at
/// t = 0 (`red[0]`), else `Green`, at the distance along the route to where
/// it enters the polygon. A polygon the ego is already inside counts, with
/// the (negative) distance back to its entry, if that lies within
/// `SIGNAL_MIN_DISTANCE_M`: the ego is crossing the line. No such polygon
/// within `SIGNAL_MAX_DISTANCE_M` → `Unknown` (distance 0).
pub fn derive_signal(scene: &Scene) -> Signal {
    let route = &scene.route;
    let Some(ego) = geom::project(route, [0.0, 0.0]) else {
        return Signal::default();
    };
    let ego_inside = |poly: &[P2]| {
        geom::point_at(route, ego.s).is_some_and(|(p, _)| geom::point_in_polygon(poly, p))
    };
    let mut best: Option<(f32, bool)> = None;
    for tl in &scene.traffic_lights {
        let inside_now = ego_inside(&tl.stop_polygon);
        for s_in in route_entries(route, &tl.stop_polygon) {
            let d = s_in - ego.s;
            // Behind the ego only while the ego is still inside it.
            let ahead = d >= 0.0 || (inside_now && d >= SIGNAL_MIN_DISTANCE_M);
            if ahead && d <= SIGNAL_MAX_DISTANCE_M && best.is_none_or(|(b, _)| d < b) {
                best = Some((d, tl.red.first().copied().unwrap_or(false)));
            }
        }
    }
    match best {
        Some((d, red)) => Signal {
            state: if red {
                SignalState::Red
            } else {
                SignalState::Green
            },
            stop_distance_m: d,
        },
        None => Signal::default(),
    }
}

/// Arc lengths along `route` where it passes from outside `poly` to inside
/// (0 when the route starts inside), in order. Crossings of the boundary
/// are found per route segment; whether each one is an entry is decided by
/// testing the midpoints between crossings, so a route touching a vertex
/// or running along an edge is not miscounted.
fn route_entries(route: &[P2], poly: &[P2]) -> Vec<f32> {
    if poly.len() < 3 || route.len() < 2 {
        return vec![];
    }
    let arc = geom::arc_lengths(route);
    let total = arc.last().copied().unwrap_or(0.0);
    let mut cuts = vec![];
    for (i, w) in route.windows(2).enumerate() {
        let (a, b) = (w[0], w[1]);
        let len = arc[i + 1] - arc[i];
        for k in 0..poly.len() {
            let (c, e) = (poly[k], poly[(k + 1) % poly.len()]);
            if let Some(t) = segment_cross(a, b, c, e) {
                cuts.push(arc[i] + t * len);
            }
        }
    }
    cuts.sort_by(f32::total_cmp);
    cuts.dedup_by(|x, y| (*x - *y).abs() < 1e-4);
    let inside = |s: f32| {
        geom::point_at(route, s.clamp(0.0, total))
            .is_some_and(|(p, _)| geom::point_in_polygon(poly, p))
    };
    let mut out: Vec<f32> = vec![];
    if inside(0.0) {
        out.push(0.0);
    }
    for (k, &s) in cuts.iter().enumerate() {
        let before = if k == 0 {
            s * 0.5
        } else {
            (cuts[k - 1] + s) * 0.5
        };
        let after = cuts.get(k + 1).map_or(s + 1e-2, |&n| (s + n) * 0.5);
        let new = out.last().is_none_or(|&l| s - l > 1e-3);
        if new && !inside(before) && inside(after) {
            out.push(s);
        }
    }
    out
}

/// Where segment `a`–`b` meets segment `c`–`d`: the parameter along `a`–`b`
/// (0..=1), or `None` (parallel or apart).
fn segment_cross(a: P2, b: P2, c: P2, d: P2) -> Option<f32> {
    let r = geom::sub(b, a);
    let q = geom::sub(d, c);
    let den = geom::cross(r, q);
    if den.abs() < 1e-12 {
        return None;
    }
    let ac = geom::sub(c, a);
    let t = geom::cross(ac, q) / den;
    let u = geom::cross(ac, r) / den;
    ((0.0..=1.0).contains(&t) && (0.0..=1.0).contains(&u)).then_some(t)
}

#[cfg(test)]
mod signal_tests {
    use super::*;
    use diffrefiner::config::SIM_STATES;

    /// A straight route along +x from x = -20 to `end`, no map, and lights
    /// with rectangular stop polygons x0..x0 + 1 across the lane.
    fn scene(end: f32, lights: &[(f32, bool)]) -> Scene {
        Scene {
            format_version: SCENE_FORMAT_VERSION,
            name: "signal".into(),
            ego: EgoState {
                velocity: [5.0, 0.0],
                acceleration: [0.0; 2],
                length: 4.6,
                width: 1.9,
                signal: Signal::default(),
            },
            command: Command::Straight,
            map: Map::default(),
            agents: vec![],
            traffic_lights: lights
                .iter()
                .map(|&(x, red)| TrafficLight {
                    lane_id: 0,
                    stop_polygon: vec![[x, -1.75], [x + 1.0, -1.75], [x + 1.0, 1.75], [x, 1.75]],
                    red: vec![red; SIM_STATES],
                })
                .collect(),
            route: vec![[-20.0, 0.0], [0.0, 0.0], [end, 0.0]],
            expert: Trajectory::default(),
            next_frame: None,
        }
    }

    fn near(s: Signal, state: SignalState, d: f32) {
        assert_eq!(s.state, state, "{s:?}");
        assert!((s.stop_distance_m - d).abs() < 1e-3, "{s:?}, want {d}");
    }

    #[test]
    fn a_red_light_ahead() {
        near(
            derive_signal(&scene(80.0, &[(29.0, true)])),
            SignalState::Red,
            29.0,
        );
    }

    #[test]
    fn a_green_light_ahead_and_the_nearest_wins() {
        near(
            derive_signal(&scene(80.0, &[(29.0, false)])),
            SignalState::Green,
            29.0,
        );
        // The first polygon along the route decides, whatever the list order.
        let s = scene(120.0, &[(60.0, true), (12.5, false)]);
        near(derive_signal(&s), SignalState::Green, 12.5);
        // Red only at t = 0 counts: a light turning red later is green now.
        let mut s = scene(80.0, &[(29.0, false)]);
        s.traffic_lights[0].red[5] = true;
        near(derive_signal(&s), SignalState::Green, 29.0);
    }

    #[test]
    fn a_light_behind_the_ego_is_ignored() {
        assert_eq!(
            derive_signal(&scene(80.0, &[(-15.0, true)])),
            Signal::default()
        );
        // Behind, and a red one ahead: the one ahead.
        near(
            derive_signal(&scene(80.0, &[(-15.0, false), (40.0, true)])),
            SignalState::Red,
            40.0,
        );
        // The ego on the line (inside the polygon): slightly negative.
        near(
            derive_signal(&scene(80.0, &[(-0.5, true)])),
            SignalState::Red,
            -0.5,
        );
    }

    #[test]
    fn no_lights_or_none_on_the_route_is_unknown() {
        assert_eq!(derive_signal(&scene(80.0, &[])), Signal::default());
        // A light the route never reaches (the route ends before it).
        assert_eq!(
            derive_signal(&scene(20.0, &[(29.0, true)])),
            Signal::default()
        );
        // A light beside the route (another lane).
        let mut s = scene(80.0, &[(29.0, true)]);
        for p in &mut s.traffic_lights[0].stop_polygon {
            p[1] += 7.0;
        }
        assert_eq!(derive_signal(&s), Signal::default());
        // Beyond SIGNAL_MAX_DISTANCE_M.
        assert_eq!(
            derive_signal(&scene(1200.0, &[(1100.0, true)])),
            Signal::default()
        );
        near(
            derive_signal(&scene(1200.0, &[(999.0, true)])),
            SignalState::Red,
            999.0,
        );
    }

    #[test]
    fn a_curved_route_measures_along_the_route() {
        // 10 m ahead, then 90° left, the light 10 m up the new leg: 20 m
        // along the route (10√2 ≈ 14.1 m as the crow flies).
        let mut s = scene(10.0, &[]);
        s.route.push([10.0, 40.0]);
        s.traffic_lights.push(TrafficLight {
            lane_id: 0,
            stop_polygon: vec![[8.25, 10.0], [11.75, 10.0], [11.75, 11.0], [8.25, 11.0]],
            red: vec![true; SIM_STATES],
        });
        near(derive_signal(&s), SignalState::Red, 20.0);
    }
}
