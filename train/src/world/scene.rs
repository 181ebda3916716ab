//! The scene: plain data describing one driving situation at t = 0, in the
//! ego frame (ego at the origin, heading 0, x forward, y left). This is the
//! interface between the world generator, the sensor renderer, the scorer and
//! the JSON scene format (`docs/SCENE_FORMAT.md`), so scenes from another
//! simulator only need to be expressed in this form.

use crate::geom::P2;
use diffrefiner::{Command, Trajectory};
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
