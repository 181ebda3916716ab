//! Properties of generated scenes: determinism, disjoint splits, the next
//! frame, expert safety and comfort, and the variety of the content.

use super::roads::Topology;
use super::*;
use crate::geom::{point_in_polygon, polyline_length, project, rotate, sub, wrap_angle};
use diffrefiner::config::{EGO_LENGTH_M, EGO_WIDTH_M, SIM_STATES};
use diffrefiner::Command;
use std::collections::BTreeSet;

fn without_names(mut s: Scene) -> String {
    s.name.clear();
    if let Some(n) = s.next_frame.as_mut() {
        n.name.clear();
    }
    serde_json::to_string(&s).unwrap()
}

#[test]
fn deterministic_and_splits_disjoint() {
    let mut seen = BTreeSet::new();
    for split in [Split::Train, Split::Val, Split::Test] {
        for i in 0..200 {
            let a = serde_json::to_string(&generate(split, 7, i)).unwrap();
            if i % 40 == 0 {
                assert_eq!(
                    a,
                    serde_json::to_string(&generate(split, 7, i)).unwrap(),
                    "{split:?} {i} not reproducible"
                );
            }
            let key = without_names(serde_json::from_str(&a).unwrap());
            assert!(
                seen.insert(key),
                "{split:?} scene {i} duplicates an earlier one"
            );
        }
    }
    // Another dataset seed gives other scenes.
    assert_ne!(
        without_names(generate(Split::Train, 8, 0)),
        without_names(generate(Split::Train, 7, 0))
    );
}

/// World-frame point of an ego-frame point of pose (x, y, heading).
fn from_pose(p: [f32; 2], pose: &diffrefiner::Pose) -> [f32; 2] {
    let r = rotate(p, pose.heading);
    [r[0] + pose.x, r[1] + pose.y]
}

#[test]
fn next_frame_is_the_same_world_half_a_second_later() {
    for i in 0..30 {
        let s = generate(Split::Val, 1, i);
        let n = s.next_frame.as_deref().expect("next_frame");
        assert!(n.next_frame.is_none());
        assert_eq!(n.command, s.command);
        assert_eq!(n.agents.len(), s.agents.len());
        let p0 = s.expert.poses[0];
        // The map: every lane vertex of the next frame maps back onto frame 0 (1 cm rounding).
        for (a, b) in s.map.lanes.iter().zip(n.map.lanes.iter()) {
            for (pa, pb) in a.centerline.iter().zip(b.centerline.iter()) {
                assert!(
                    dist(from_pose(*pb, &p0), *pa) < 0.03,
                    "scene {i}: lane vertex moved"
                );
            }
        }
        // Agents: state k of the next frame is state k + 5 of frame 0.
        for (a, b) in s.agents.iter().zip(n.agents.iter()) {
            assert_eq!(a.id, b.id);
            for k in 0..SIM_STATES - 5 {
                let pa = [a.states[k + 5].x, a.states[k + 5].y];
                let pb = from_pose([b.states[k].x, b.states[k].y], &p0);
                assert!(dist(pa, pb) < 0.01, "scene {i} agent {} state {k}", a.id);
            }
        }
        // The expert continues: next poses 0..7 are frame-0 poses 1..8.
        for k in 0..7 {
            let q = n.expert.poses[k];
            let w = from_pose([q.x, q.y], &p0);
            let e = s.expert.poses[k + 1];
            assert!(dist(w, [e.x, e.y]) < 1e-3, "scene {i} pose {k}");
            assert!(wrap_angle(q.heading + p0.heading - e.heading).abs() < 1e-3);
        }
        // Ego speed in the next frame matches the distance covered around t = 0.5 s.
        let v_fd = dist([p0.x, p0.y], [s.expert.poses[1].x, s.expert.poses[1].y]) / 0.5;
        assert!((n.ego.velocity[0] - v_fd).abs() < 2.0);
    }
}

fn ego_corners(x: f32, y: f32, h: f32, shrink: f32) -> [[f32; 2]; 4] {
    Obb {
        center: [x, y],
        heading: h,
        length: EGO_LENGTH_M - shrink,
        width: EGO_WIDTH_M - shrink,
    }
    .corners()
}

/// Comfort metrics from 10 Hz poses by finite differences: the largest
/// (lon accel min, lon accel max, |lat accel|, |jerk|, |lon jerk|, |yaw rate|, |yaw accel|).
fn comfort(poses: &[(f32, f32, f32)]) -> [f32; 7] {
    let dt = 0.1;
    let n = poses.len();
    let p: Vec<[f32; 2]> = poses.iter().map(|q| [q.0, q.1]).collect();
    let v: Vec<f32> = (0..n - 1).map(|k| dist(p[k + 1], p[k]) / dt).collect();
    let a: Vec<f32> = (0..v.len() - 1).map(|k| (v[k + 1] - v[k]) / dt).collect();
    let r: Vec<f32> = (0..n - 1)
        .map(|k| wrap_angle(poses[k + 1].2 - poses[k].2) / dt)
        .collect();
    let acc: Vec<[f32; 2]> = (0..n - 2)
        .map(|k| {
            [
                (p[k + 2][0] - 2.0 * p[k + 1][0] + p[k][0]) / (dt * dt),
                (p[k + 2][1] - 2.0 * p[k + 1][1] + p[k][1]) / (dt * dt),
            ]
        })
        .collect();
    let mx = |it: &mut dyn Iterator<Item = f32>| it.fold(0.0f32, |m, x| m.max(x));
    [
        a.iter().cloned().fold(0.0, f32::min),
        a.iter().cloned().fold(0.0, f32::max),
        mx(&mut (0..r.len()).map(|k| (v[k] * r[k]).abs())),
        mx(&mut (0..acc.len() - 1).map(|k| dist(acc[k + 1], acc[k]) / dt)),
        mx(&mut (0..a.len() - 1).map(|k| ((a[k + 1] - a[k]) / dt).abs())),
        mx(&mut r.iter().map(|x| x.abs())),
        mx(&mut (0..r.len() - 1).map(|k| ((r[k + 1] - r[k]) / dt).abs())),
    ]
}

#[test]
fn comfort_metric_detects_hard_braking() {
    // Independent check of the finite differences: 10 m/s braking at 5 m/s².
    let poses: Vec<(f32, f32, f32)> = (0..20)
        .map(|k| {
            let t = k as f32 * 0.1;
            (10.0 * t - 2.5 * t * t, 0.0, 0.0)
        })
        .collect();
    let c = comfort(&poses);
    assert!(
        (c[0] + 5.0).abs() < 0.01 && c[2] < 1e-3 && c[5] < 1e-6,
        "{c:?}"
    );
}

#[test]
fn expert_is_safe_on_road_and_comfortable() {
    let mut worst = [0.0f32; 7];
    let mut rejected = 0;
    let (mut lights, mut stopped_at_red) = (0, 0);
    for i in 0..300 {
        let g = generate_full(Split::Test, 2, i);
        rejected += g.rejected;
        let s = &g.scene;
        assert!(s.expert.is_finite());
        // Expert poses: on drivable ground (10 cm tolerance) and clear of every agent.
        let drivable: Vec<&Vec<[f32; 2]>> = s
            .map
            .areas
            .iter()
            .filter(|a| a.class.drivable())
            .map(|a| &a.polygon)
            .collect();
        for (k, p) in s.expert.poses.iter().enumerate() {
            for c in ego_corners(p.x, p.y, p.heading, 0.2) {
                assert!(
                    drivable.iter().any(|poly| point_in_polygon(poly, c)),
                    "scene {i} pose {k} leaves the drivable area at {c:?}"
                );
            }
            let ego = Obb {
                center: [p.x, p.y],
                heading: p.heading,
                length: EGO_LENGTH_M,
                width: EGO_WIDTH_M,
            };
            let boxes: Vec<Obb> = s
                .agents
                .iter()
                .map(|a| {
                    let st = a.states[5 * (k + 1)];
                    Obb {
                        center: [st.x, st.y],
                        heading: st.heading,
                        length: a.length,
                        width: a.width,
                    }
                })
                .collect();
            for (a, b) in s.agents.iter().zip(boxes.iter()) {
                assert!(!ego.intersects(b), "scene {i} pose {k} hits agent {}", a.id);
            }
            // Agents do not run into each other either (pedestrian pairs aside).
            for x in 0..boxes.len() {
                for y in x + 1..boxes.len() {
                    let peds = s.agents[x].kind == AgentKind::Pedestrian
                        && s.agents[y].kind == AgentKind::Pedestrian;
                    assert!(
                        peds || !boxes[x].intersects(&boxes[y]),
                        "scene {i}: agents {} and {} overlap",
                        s.agents[x].id,
                        s.agents[y].id
                    );
                }
            }
        }
        // Never inside a red light's stop geometry (centre or front corners).
        for tl in &s.traffic_lights {
            for (k, p) in s.expert.poses.iter().enumerate() {
                let c = ego_corners(p.x, p.y, p.heading, 0.0);
                let inside = [[p.x, p.y], c[0], c[3]]
                    .iter()
                    .any(|q| point_in_polygon(&tl.stop_polygon, *q));
                assert!(
                    !(inside && tl.red[5 * (k + 1)]),
                    "scene {i} pose {k} runs the red light of lane {}",
                    tl.lane_id
                );
            }
        }
        lights += usize::from(!s.traffic_lights.is_empty());
        if let Some(tl) = s
            .traffic_lights
            .iter()
            .find(|tl| tl.lane_id == g.draft.route_lanes[0])
        {
            let (a, b) = (s.expert.poses[6], s.expert.poses[7]);
            let v_end = dist([a.x, a.y], [b.x, b.y]) / 0.5;
            stopped_at_red += usize::from(
                tl.red.iter().all(|r| *r) && (v_end < 0.5 || v_end < s.ego.velocity[0] - 2.0),
            );
        }
        // The 10 Hz drive of frame 0 (t = 0..4 s) plus the next frame's.
        let poses: Vec<(f32, f32, f32)> = g.trace.ego.iter().map(|e| (e.x, e.y, e.h)).collect();
        let c = comfort(&poses);
        worst[0] = worst[0].min(c[0]);
        for k in 1..7 {
            worst[k] = worst[k].max(c[k]);
        }
    }
    eprintln!("worst comfort over 300 scenes: {worst:?}; {rejected} drafts rejected; {lights} with lights, {stopped_at_red}");
    assert!(worst[0] > -4.05 && worst[1] < 2.40, "lon accel {worst:?}");
    assert!(worst[2] < 4.89, "lat accel {worst:?}");
    assert!(worst[3] < 8.37, "jerk {worst:?}");
    assert!(worst[4] < 4.13, "lon jerk {worst:?}");
    assert!(worst[5] < 0.95, "yaw rate {worst:?}");
    assert!(worst[6] < 1.93, "yaw accel {worst:?}");
    assert!(
        lights > 20 && stopped_at_red > 3,
        "{lights} scenes with lights, {stopped_at_red} stopped at red"
    );
    // Rejections are a safety net, not the mechanism.
    assert!(rejected < 30, "{rejected} drafts rejected");
}

#[test]
fn scenes_are_varied_and_well_formed() {
    let mut topologies = BTreeSet::new();
    let mut lane_counts = BTreeSet::new();
    let (mut w_min, mut w_max) = (f32::MAX, f32::MIN);
    let mut commands = BTreeSet::new();
    let (mut v_min, mut v_max, mut slow) = (f32::MAX, f32::MIN, 0);
    let (
        mut parked,
        mut blocking,
        mut crossing,
        mut moving,
        mut statics,
        mut oncoming,
        mut in_junction,
    ) = (0, 0, 0, 0, 0, 0, 0);
    let (mut bicycles, mut bike_lane, mut restricted_scenes, mut rails) = (0, 0, 0, 0);
    for i in 0..500 {
        let g = generate_full(Split::Train, 11, i);
        let s = &g.scene;
        topologies.insert(format!("{:?}", g.draft.world.topology));
        for &(f, b, w) in &g.draft.world.sections {
            lane_counts.insert(f);
            lane_counts.insert(b);
            w_min = w_min.min(w);
            w_max = w_max.max(w);
            assert!((2.8..=3.8).contains(&w));
        }
        commands.insert(s.command.index());
        let v = s.ego.velocity[0];
        v_min = v_min.min(v);
        v_max = v_max.max(v);
        slow += usize::from(v > 0.0 && v < 3.0);
        // Commands follow the route: left/right only where it turns at a
        // junction (measured from the route's start: the ego may start mid-turn).
        let (_, h_end) = crate::geom::point_at(&s.route, polyline_length(&s.route)).unwrap();
        let (_, h_start) = crate::geom::point_at(&s.route, 0.0).unwrap();
        let turn = wrap_angle(h_end - h_start);
        match s.command {
            // Skewed arms: straight on within ±20°, a diagonal arm ≥ 35° off straight.
            Command::Left => assert!(turn > 0.55, "scene {i}: left but route ends at {turn}"),
            Command::Right => assert!(turn < -0.55, "scene {i}: right but route ends at {turn}"),
            Command::Straight => assert!(
                turn.abs() < 0.45 || g.draft.world.topology == Topology::Curve,
                "scene {i}: straight but the route turns by {turn}"
            ),
            Command::Unknown => panic!("unknown command"),
        }
        if matches!(
            g.draft.world.topology,
            Topology::Straight | Topology::Curve | Topology::Merge
        ) {
            assert_eq!(s.command, Command::Straight);
        }
        // Route: from behind the ego to at least 80 m ahead.
        let pr = project(&s.route, [0.0, 0.0]).unwrap();
        assert!(
            pr.s > 0.0 && polyline_length(&s.route) - pr.s >= 80.0,
            "scene {i} ({:?} {:?}): route {} m ahead",
            g.draft.world.topology,
            s.command,
            polyline_length(&s.route) - pr.s
        );
        // The route passes under the ego (a recovery start: up to 0.4 lanes off).
        assert!(
            pr.distance < 0.5 + RECOVERY_LATERAL * 3.8,
            "scene {i}: {}",
            pr.distance
        );
        for l in &s.map.lanes {
            assert!(
                l.centerline.len() >= 2
                    && l.centerline
                        .iter()
                        .all(|p| p[0].is_finite() && p[1].is_finite())
            );
        }
        for a in s.map.areas.iter() {
            assert!(a.polygon.len() >= 3);
        }
        let area = |class: AreaClass, p: [f32; 2]| {
            s.map
                .areas
                .iter()
                .any(|a| a.class == class && point_in_polygon(&a.polygon, p))
        };
        restricted_scenes +=
            usize::from(s.map.areas.iter().any(|a| a.class == AreaClass::Restricted));
        rails += usize::from(
            s.map
                .markings
                .iter()
                .any(|m| m.class == crate::world::MarkingClass::Rail),
        );
        for a in &s.agents {
            assert_eq!(a.states.len(), SIM_STATES);
            assert!(a.states.iter().all(|q| q.x.is_finite()
                && q.y.is_finite()
                && q.heading.is_finite()
                && q.speed.is_finite()));
            let max_v = a.states.iter().map(|q| q.speed).fold(0.0, f32::max);
            let p0 = [a.states[0].x, a.states[0].y];
            match a.kind {
                AgentKind::Vehicle if max_v == 0.0 && area(AreaClass::Parking, p0) => {
                    parked += 1;
                    // Sticks into a lane when a corner leaves the parking strip onto the road.
                    let o = Obb {
                        center: p0,
                        heading: a.states[0].heading,
                        length: a.length,
                        width: a.width,
                    };
                    blocking += usize::from(
                        o.corners()
                            .iter()
                            .any(|c| !area(AreaClass::Parking, *c) && area(AreaClass::Road, *c)),
                    );
                }
                AgentKind::Vehicle if max_v > 1.0 => {
                    moving += 1;
                    oncoming += usize::from(wrap_angle(a.states[0].heading).abs() > 2.5);
                    in_junction += usize::from(
                        a.states
                            .iter()
                            .any(|q| area(AreaClass::Intersection, [q.x, q.y])),
                    );
                }
                AgentKind::Pedestrian => {
                    crossing += usize::from(
                        a.states
                            .iter()
                            .any(|q| q.speed > 0.0 && area(AreaClass::Crosswalk, [q.x, q.y])),
                    );
                }
                AgentKind::StaticObject => statics += 1,
                AgentKind::Bicycle => {
                    bicycles += 1;
                    // At cycling speed in a restricted strip, else on the
                    // carriageway near a lane's right edge.
                    let restricted = area(AreaClass::Restricted, p0);
                    bike_lane += usize::from(restricted);
                    assert!(
                        max_v < 7.5
                            && (area(AreaClass::Road, p0)
                                || area(AreaClass::Intersection, p0)
                                || restricted),
                        "scene {i}: bicycle at {p0:?}, up to {max_v} m/s"
                    );
                    let edge = s.map.lanes.iter().filter(|l| !l.in_intersection).any(|l| {
                        project(&l.centerline, p0).is_some_and(|q| {
                            (q.lateral + 0.5 * l.width - 0.6).abs() < 0.2
                                && wrap_angle(q.heading - a.states[0].heading).abs() < 0.3
                        })
                    });
                    assert!(
                        edge || restricted || area(AreaClass::Intersection, p0),
                        "scene {i}: bicycle off the lane edge at {p0:?}"
                    );
                }
                _ => {}
            }
        }
    }
    for t in Topology::ALL {
        assert!(
            topologies.contains(&format!("{t:?}")),
            "no {t:?} in {topologies:?}"
        );
    }
    assert_eq!(lane_counts, BTreeSet::from([1, 2, 3]));
    assert!(w_min < 2.95 && w_max > 3.65, "widths {w_min}..{w_max}");
    assert_eq!(commands, BTreeSet::from([0, 1, 2]));
    assert!(
        v_min == 0.0 && v_max > 13.5 && slow > 10,
        "ego speeds {v_min}..{v_max}, {slow} slow"
    );
    eprintln!("parked {parked} (blocking {blocking}), crossing peds {crossing}, moving {moving} (oncoming {oncoming}, in junction {in_junction}), static {statics}, bicycles {bicycles} (in a restricted strip {bike_lane}), scenes with restricted strips {restricted_scenes}, with rails {rails}");
    assert!(
        parked > 100
            && blocking > 10
            && crossing > 30
            && moving > 300
            && oncoming > 50
            && in_junction > 30
            && statics > 20
            && bicycles > 40
            && bike_lane > 5
            && restricted_scenes > 40
            && rails > 5
    );
}

fn dist(a: [f32; 2], b: [f32; 2]) -> f32 {
    crate::geom::norm(sub(a, b))
}

#[test]
fn generated_names_parse_back_and_give_the_dataset_sensor_seed() {
    let s = generate(Split::Val, 7, 12);
    assert_eq!(s.name, "val-s7-000012");
    assert_eq!(parse_scene_name(&s.name), Some((Split::Val, 7, 12)));
    assert_eq!(
        gen::scene_sensor_seed(&s),
        gen::sensor_seed(Split::Val, 7, 12)
    );
    for other in [
        "val-s7-12",
        "val-s7-000012-next",
        "dev-s7-000012",
        "val-7-000012",
        "example-two-way-road",
        "",
    ] {
        assert_eq!(parse_scene_name(other), None, "{other}");
    }
    let mut foreign = s.clone();
    foreign.name = "my-scene".into();
    assert_eq!(gen::scene_sensor_seed(&foreign), 0);
    // The next frame's seed is the one eval has always used.
    assert_eq!(
        crate::eval::next_frame_sensor_seed(Split::Test, 2, 4),
        splitmix64(gen::sensor_seed(Split::Test, 2, 4) ^ 0x4E58_7446_7261_6D65)
    );
}

/// Diagnostic (not run by default): mean rejected drafts per scene and the
/// share of scenes whose drafts were all rejected, over 2 000 train scenes.
#[test]
#[ignore]
fn rejection_figures() {
    use rayon::prelude::*;
    let n = 2000u64;
    let r: Vec<(u32, bool)> = (0..n)
        .into_par_iter()
        .map(|i| {
            let g = generate_full(Split::Train, 0, i);
            (g.rejected, g.draft.world.junction.is_some())
        })
        .collect();
    let total: u32 = r.iter().map(|x| x.0).sum();
    let all = r.iter().filter(|x| x.0 >= MAX_DRAFTS).count();
    let junc: Vec<u32> = r.iter().filter(|x| x.1).map(|x| x.0).collect();
    eprintln!(
        "REJECTIONS: {n} scenes, mean {:.4} rejected per scene, {} all-rejected ({:.2} %); junction scenes {} mean {:.4}",
        total as f32 / n as f32,
        all,
        100.0 * all as f32 / n as f32,
        junc.len(),
        junc.iter().sum::<u32>() as f32 / junc.len().max(1) as f32
    );
}

/// Signed area of a ring (positive counter-clockwise).
fn ring_area(p: &[[f32; 2]]) -> f32 {
    (0..p.len())
        .map(|i| {
            let (a, b) = (p[i], p[(i + 1) % p.len()]);
            a[0] * b[1] - a[1] * b[0]
        })
        .sum::<f32>()
        / 2.0
}

#[test]
fn skewed_junctions_have_bounded_arms_and_a_convex_box_holding_the_connectors() {
    let (mut skewed, mut five, mut medians, mut multi) = (0, 0, 0, 0);
    let mut rng_scenes = 0;
    for i in 0..3000u64 {
        let mut rng = ChaCha8Rng::seed_from_u64(i);
        let w = sample_world(&mut rng);
        for &(f, b, _) in &w.sections {
            multi += usize::from(f.max(b) >= 2 && w.topology != Topology::Merge);
        }
        medians += w.medians.len();
        let Some(j) = w.junction.as_ref() else {
            continue;
        };
        rng_scenes += 1;
        five += usize::from(w.topology == Topology::FiveWay);
        let mut hs = vec![];
        for (ai, a) in j.arms.iter().enumerate() {
            let skew = wrap_angle(a.heading - a.nominal);
            if ai == 0 {
                assert_eq!(a.heading, std::f32::consts::PI, "world {i}: ego arm");
            } else if a.nominal == 0.0 {
                assert!(skew.abs() <= 0.35, "world {i}: straight-on arm skew {skew}");
            } else {
                assert!(skew.abs() <= 0.524, "world {i}: arm skew {skew}");
            }
            hs.push(a.heading);
        }
        skewed += usize::from(j.arms.iter().any(|a| a.heading != a.nominal));
        assert!(
            roads::min_arm_gap(&hs) >= 50f32.to_radians() - 1e-4,
            "world {i}: arms {hs:?}"
        );
        // Convex and counter-clockwise.
        let p = &j.polygon;
        assert!(ring_area(p) > 0.0, "world {i}");
        for k in 0..p.len() {
            let (a, b, c) = (p[k], p[(k + 1) % p.len()], p[(k + 2) % p.len()]);
            // The dent in metres (the shorter edge's far end off the longer
            // edge's line): a mouth end that the convex-position pass left on
            // a neighbour's mouth line is collinear up to f32 rounding, which
            // an absolute cross product of 30 m edges magnifies.
            let dent =
                crate::geom::cross(sub(b, a), sub(c, b)) / dist(a, b).max(dist(b, c)).max(1e-6);
            assert!(
                dent > -1e-3,
                "world {i}: box not convex at vertex {k} ({dent} m)"
            );
        }
        // Every connector inside the box (2 cm tolerance at the mouths).
        for l in w.lanes.iter().filter(|l| l.in_intersection) {
            for q in crate::geom::resample(&l.centerline, 0.5) {
                let inside = point_in_polygon(p, q)
                    || p.iter().enumerate().any(|(k, a)| {
                        let b = p[(k + 1) % p.len()];
                        project(&[*a, b], q).is_some_and(|r| r.distance < 0.02)
                    });
                assert!(
                    inside,
                    "world {i}: connector {} leaves the box at {q:?}",
                    l.id
                );
            }
        }
        // The ego's commands match the route's final heading.
        for (lanes, cmd) in &w.ego_routes {
            let exit = &w.lane(*lanes.last().unwrap()).centerline;
            let d = sub(exit[1], exit[0]);
            let h = d[1].datan2(d[0]);
            match cmd {
                Command::Straight => assert!(h.abs() < roads::STRAIGHT_TOL),
                Command::Left => assert!(h > roads::STRAIGHT_TOL),
                Command::Right => assert!(h < -roads::STRAIGHT_TOL),
                Command::Unknown => panic!(),
            }
        }
    }
    eprintln!("{rng_scenes} junction worlds: {skewed} skewed, {five} five-arm; {medians} medians on {multi} multi-lane roads");
    assert!(skewed * 100 > rng_scenes * 60 && skewed * 100 < rng_scenes * 85);
    assert!(five * 100 > rng_scenes * 6 && five * 100 < rng_scenes * 15);
    assert!(medians * 100 > multi * 12 && medians * 100 < multi * 30);
}

#[test]
fn five_arm_junction_has_all_three_ego_commands() {
    use roads::{JunctionKind, JunctionShape, JunctionSpec, Section};
    let sec = Section {
        n_fwd: 2,
        n_bwd: 1,
        width: 3.2,
        walk_w: 2.0,
        park_fwd: false,
        park_bwd: true,
        restricted_fwd: 1.8,
        restricted_bwd: 3.2,
        tram: false,
    };
    for diagonal in [0.8f32, 2.2, -0.8, -2.2] {
        let spec = JunctionSpec {
            kind: JunctionKind::FiveWay,
            main: sec,
            cross: sec,
            box_dist: 20.0,
            margin: 4.0,
            speed_limit: 11.0,
            main_major: true,
            signals: None,
        };
        let shape = JunctionShape {
            skew: [
                if diagonal > 2.0 { -0.25 } else { 0.25 },
                if diagonal.abs() < 1.0 {
                    -diagonal.signum() * 0.15
                } else {
                    0.0
                },
                if diagonal < -2.0 { 0.25 } else { -0.25 },
            ],
            diagonal,
            median: [2.0, 0.0],
        };
        let w = roads::junction_shaped(&spec, &shape);
        assert_eq!(w.junction.as_ref().unwrap().arms.len(), 5);
        let cmds: BTreeSet<usize> = w.ego_routes.iter().map(|r| r.1.index()).collect();
        assert_eq!(cmds, BTreeSet::from([0, 1, 2]), "diagonal {diagonal}");
        // The expert drives every route through the box on drivable ground.
        let drivable: Vec<&Vec<[f32; 2]>> = w
            .areas
            .iter()
            .filter(|a| a.class.drivable())
            .map(|a| &a.polygon)
            .collect();
        for (lanes, cmd) in &w.ego_routes {
            let ego = expert::start(&w, lanes, roads::BACK_M, 0.0, 0.0, 6.0, &[]);
            let trace = sim::simulate_steps(&w, ego, vec![], 120);
            for e in &trace.ego {
                for c in ego_corners(e.x, e.y, e.h, 0.2) {
                    assert!(
                        drivable.iter().any(|p| point_in_polygon(p, c)),
                        "diagonal {diagonal} {cmd:?}: off road at {c:?}"
                    );
                }
            }
        }
    }
}

#[test]
fn medians_are_not_drivable_and_lanes_leave_them_out() {
    let mut checked = 0;
    for i in 0..600u64 {
        let mut rng = ChaCha8Rng::seed_from_u64(1000 + i);
        let w = sample_world(&mut rng);
        let drivable: Vec<&Vec<[f32; 2]>> = w
            .areas
            .iter()
            .filter(|a| a.class.drivable() && a.class != AreaClass::Crosswalk)
            .map(|a| &a.polygon)
            .collect();
        for (line, width) in &w.medians {
            checked += 1;
            let len = polyline_length(line);
            let mut s = 6.0;
            while s < len - 1.0 {
                let (c, h) = crate::geom::point_at(line, s).unwrap();
                let n = [-h.dsin(), h.dcos()];
                for lat in [-0.45, 0.0, 0.45] {
                    let q = [c[0] + n[0] * lat * width, c[1] + n[1] * lat * width];
                    assert!(
                        !drivable.iter().any(|p| point_in_polygon(p, q)),
                        "world {i}: median drivable at {q:?}"
                    );
                    // No lane covers the median.
                    for l in &w.lanes {
                        if let Some(pr) = project(&l.centerline, q) {
                            assert!(
                                pr.distance > l.width / 2.0 - 0.01,
                                "world {i}: lane {} overlaps the median",
                                l.id
                            );
                        }
                    }
                }
                s += 5.0;
            }
        }
    }
    assert!(checked > 20, "{checked} medians");
}

/// The ego's start offset from its plain route and its offset from its own
/// (nudged) path at the end of the trace.
fn start_and_end_offsets(g: &Generated) -> (f32, f32) {
    let d = &g.draft;
    let route = roads::chain(&d.world, &d.route_lanes);
    let plain = sim::Path::new(&route, d.world.speed_limit, &d.world, &d.route_lanes);
    let e0 = &g.trace.ego[0];
    let s = d.ego.s;
    let lat0 = plain
        .project([e0.x, e0.y], s - 8.0, s + 8.0)
        .map_or(0.0, |p| p.1);
    let e1 = g.trace.ego.last().unwrap();
    let lat1 = d
        .ego
        .path
        .project([e1.x, e1.y], s - 5.0, s + 80.0)
        .map_or(f32::INFINITY, |p| p.1);
    (lat0, lat1)
}

#[test]
fn recovery_starts_are_train_only_and_the_expert_steers_back() {
    // Val and test: the small start offset of before (|lateral| ≤ 0.3 m).
    for split in [Split::Val, Split::Test] {
        for i in 0..60 {
            let (lat0, _) = start_and_end_offsets(&generate_full(split, 5, i));
            assert!(lat0.abs() <= 0.31, "{split:?} {i}: start {lat0} m off");
        }
    }
    // Train: about RECOVERY_SHARE of the scenes start up to 0.4 lanes off,
    // and the expert's 4.5 s bring the ego back towards its path.
    let (mut off, mut back) = (0, 0);
    let n = 300;
    for i in 0..n {
        let g = generate_full(Split::Train, 5, i);
        let (lat0, lat1) = start_and_end_offsets(&g);
        let w = g.draft.world.lane(g.draft.route_lanes[0]).width;
        assert!(lat0.abs() <= RECOVERY_LATERAL * w + 0.01, "{i}: {lat0}");
        // Only a moving ego can steer back (a queued one waits where it is).
        let e = (&g.trace.ego[0], g.trace.ego.last().unwrap());
        let driven = dist([e.0.x, e.0.y], [e.1.x, e.1.y]);
        if lat0.abs() > 0.4 && driven > 15.0 {
            off += 1;
            back += usize::from(lat1.abs() < 0.5 * lat0.abs());
        }
    }
    // 0.3 × P(|U(−m, m)| > 0.4 m) for m = 0.4 × (2.8 … 3.8 m) is 0.19 …
    // 0.22, of which the moving egos.
    let share = off as f64 / n as f64;
    eprintln!("recovery starts of moving egos: {off} of {n}, {back} steered back");
    assert!((0.08..0.30).contains(&share), "share {share}");
    assert!(back * 10 >= off * 9, "{back} of {off} steered back");
}
