//! Hand-built scenes for unit tests (scorer, sensor, JSON): small, readable
//! situations whose correct scores are known without running the generator.

use super::scene::*;
use crate::fmath::DetMath;
use diffrefiner::config::{EGO_LENGTH_M, EGO_WIDTH_M, SIM_HZ, SIM_STATES, TRAJ_DT, TRAJ_POSES};
use diffrefiner::{Command, Pose, Trajectory};

/// x extent of fixture roads.
pub const ROAD_X: (f32, f32) = (-40.0, 140.0);

/// A straight two-way road along x. The ego drives in the rightmost of
/// `lanes_per_dir` lanes (centre y = 0) at `speed` m/s; oncoming lanes are to
/// the left. Walkways 2.5 m wide on both sides. The expert keeps its speed.
/// Lane ids: 0.. for the ego direction (0 = ego lane, rightmost), 100.. oncoming.
pub fn straight_road(lanes_per_dir: usize, lane_width: f32, speed: f32) -> Scene {
    let n = lanes_per_dir.max(1);
    let (x0, x1) = ROAD_X;
    let right_edge = -lane_width / 2.0;
    let left_edge = right_edge + 2.0 * n as f32 * lane_width;
    let centre = right_edge + n as f32 * lane_width;
    let mut lanes = Vec::new();
    let mut markings = Vec::new();
    for i in 0..n {
        let y = i as f32 * lane_width;
        lanes.push(Lane {
            id: i as u32,
            centerline: vec![[x0, y], [x1, y]],
            width: lane_width,
            in_intersection: false,
            successors: vec![],
        });
        let yo = centre + (i as f32 + 0.5) * lane_width;
        lanes.push(Lane {
            id: 100 + i as u32,
            centerline: vec![[x1, yo], [x0, yo]],
            width: lane_width,
            in_intersection: false,
            successors: vec![],
        });
        if i > 0 {
            let yd = right_edge + i as f32 * lane_width;
            markings.push(Marking {
                class: MarkingClass::LaneDivider,
                dashed: true,
                points: vec![[x0, yd], [x1, yd]],
            });
            let yd2 = centre + i as f32 * lane_width;
            markings.push(Marking {
                class: MarkingClass::LaneDivider,
                dashed: true,
                points: vec![[x0, yd2], [x1, yd2]],
            });
        }
    }
    markings.push(Marking {
        class: MarkingClass::CenterDivider,
        dashed: false,
        points: vec![[x0, centre], [x1, centre]],
    });
    markings.push(Marking {
        class: MarkingClass::RoadEdge,
        dashed: false,
        points: vec![[x0, right_edge], [x1, right_edge]],
    });
    markings.push(Marking {
        class: MarkingClass::RoadEdge,
        dashed: false,
        points: vec![[x0, left_edge], [x1, left_edge]],
    });
    let rect = |ya: f32, yb: f32| vec![[x0, ya], [x1, ya], [x1, yb], [x0, yb]];
    let areas = vec![
        Area {
            class: AreaClass::Road,
            polygon: rect(right_edge, left_edge),
        },
        Area {
            class: AreaClass::Walkway,
            polygon: rect(right_edge - 2.5, right_edge),
        },
        Area {
            class: AreaClass::Walkway,
            polygon: rect(left_edge, left_edge + 2.5),
        },
    ];
    let mut poses = [Pose::default(); TRAJ_POSES];
    for (k, p) in poses.iter_mut().enumerate() {
        p.x = speed * TRAJ_DT * (k + 1) as f32;
    }
    Scene {
        format_version: SCENE_FORMAT_VERSION,
        name: format!("fixture-straight-{n}x{lane_width}-{speed}"),
        ego: EgoState {
            velocity: [speed, 0.0],
            acceleration: [0.0, 0.0],
            length: EGO_LENGTH_M,
            width: EGO_WIDTH_M,
            signal: diffrefiner::Signal::default(),
        },
        command: Command::Straight,
        map: Map {
            lanes,
            areas,
            markings,
        },
        agents: vec![],
        traffic_lights: vec![],
        route: vec![[x0, 0.0], [x1, 0.0]],
        expert: Trajectory { poses },
        next_frame: None,
    }
}

/// An agent moving in a straight line at constant speed (0 = parked / standing).
pub fn straight_agent(
    id: u32,
    kind: AgentKind,
    start: [f32; 2],
    heading: f32,
    speed: f32,
) -> Agent {
    let (length, width) = match kind {
        AgentKind::Vehicle => (4.5, 1.9),
        AgentKind::Pedestrian => (0.6, 0.6),
        AgentKind::Bicycle => (1.8, 0.7),
        AgentKind::StaticObject => (1.0, 1.0),
    };
    let (s, c) = heading.dsin_cos();
    let states = (0..SIM_STATES)
        .map(|k| {
            let t = k as f32 / SIM_HZ as f32;
            AgentState {
                x: start[0] + c * speed * t,
                y: start[1] + s * speed * t,
                heading,
                speed,
            }
        })
        .collect();
    Agent {
        id,
        kind,
        length,
        width,
        states,
    }
}

/// A trajectory driving straight along +x at constant `speed` with lateral offset `y`.
pub fn straight_plan(speed: f32, y: f32) -> Trajectory {
    let mut poses = [Pose::default(); TRAJ_POSES];
    for (k, p) in poses.iter_mut().enumerate() {
        p.x = speed * TRAJ_DT * (k + 1) as f32;
        p.y = y;
    }
    Trajectory { poses }
}

/// A trajectory through `f(t)` at t = 0.5 … 4 s, headings along the motion.
pub fn plan_xy(f: impl Fn(f32) -> [f32; 2]) -> Trajectory {
    let mut poses = [Pose::default(); TRAJ_POSES];
    for (k, p) in poses.iter_mut().enumerate() {
        let t = TRAJ_DT * (k + 1) as f32;
        let ([x, y], a, b) = (f(t), f(t - 0.05), f(t + 0.05));
        let heading = if crate::geom::dist(a, b) > 1e-6 {
            (b[1] - a[1]).datan2(b[0] - a[0])
        } else {
            0.0
        };
        *p = Pose { x, y, heading };
    }
    Trajectory { poses }
}

/// A traffic light on `lane_id` whose stop polygon is the rectangle
/// `x0..x1` × `y0..y1`, red at every step.
pub fn red_light(lane_id: u32, x: (f32, f32), y: (f32, f32)) -> TrafficLight {
    TrafficLight {
        lane_id,
        stop_polygon: vec![[x.0, y.0], [x.1, y.0], [x.1, y.1], [x.0, y.1]],
        red: vec![true; SIM_STATES],
    }
}

/// Moves the whole map and route of `scene` sideways by `dy` (the ego stays
/// at the origin), e.g. to put the ego on a lane boundary or in another lane.
pub fn shift_map(mut scene: Scene, dy: f32) -> Scene {
    let sh = |p: &mut [f32; 2]| p[1] += dy;
    scene
        .map
        .lanes
        .iter_mut()
        .for_each(|l| l.centerline.iter_mut().for_each(sh));
    scene
        .map
        .areas
        .iter_mut()
        .for_each(|a| a.polygon.iter_mut().for_each(sh));
    scene
        .map
        .markings
        .iter_mut()
        .for_each(|m| m.points.iter_mut().for_each(sh));
    scene.route.iter_mut().for_each(sh);
    scene
}

/// `straight_road(2, 3.5, 8.0)` with objects for sensor and label tests: a
/// parked van (6 × 2.2 m) centred 15 m ahead in the ego lane (id 1), a car
/// (id 2) right behind it at x = 25 that it fully hides from the ego, a
/// pedestrian standing on the right walkway at (10, -3) (id 3) and a static
/// cone at (30, 3.5) (id 4).
pub fn occlusion_scene() -> Scene {
    let mut scene = straight_road(2, 3.5, 8.0);
    scene.name = "fixture-occlusion".into();
    scene.agents = vec![
        Agent {
            length: 6.0,
            width: 2.2,
            ..straight_agent(1, AgentKind::Vehicle, [15.0, 0.0], 0.0, 0.0)
        },
        straight_agent(2, AgentKind::Vehicle, [25.0, 0.0], 0.0, 0.0),
        straight_agent(3, AgentKind::Pedestrian, [10.0, -3.0], 0.0, 0.0),
        straight_agent(4, AgentKind::StaticObject, [30.0, 3.5], 0.0, 0.0),
    ];
    scene
}
