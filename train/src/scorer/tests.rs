//! Scenario tests: each metric forced to 0 (or 0.5) and to 1 on hand-built scenes.

use super::metrics::{self, MapIndex};
use super::planners::{cv, cv_stop};
use super::*;
use crate::fmath::DetMath;
use crate::world::fixtures::*;
use crate::world::{AgentKind, Scene};
use diffrefiner::{Pose, Trajectory};

/// One lane per direction, 3.5 m wide, ego at 8 m/s (oncoming lane centre y = 3.5).
fn road() -> Scene {
    straight_road(1, 3.5, 8.0)
}

fn score(scene: &Scene, plan: &Trajectory) -> Metrics {
    score_plan(scene, plan, None)
}

/// Step of the first ego contact with each agent (independent of fault).
fn contacts(scene: &Scene, plan: &Trajectory) -> Vec<Option<usize>> {
    let states = tracker::track(scene, plan);
    let map = MapIndex::new(scene);
    let steps: Vec<_> = states.iter().map(|s| map.step_info(scene, s)).collect();
    metrics::no_at_fault_collision(scene, &states, &steps).1
}

fn with_agent(mut scene: Scene, kind: AgentKind, at: [f32; 2], heading: f32, speed: f32) -> Scene {
    scene.agents.push(straight_agent(
        scene.agents.len() as u32,
        kind,
        at,
        heading,
        speed,
    ));
    scene
}

/// Braking plan: x(t) = v·t − d·t²/2 until stopped.
fn braking_plan(v: f32, d: f32) -> Trajectory {
    plan_xy(|t| {
        let t = t.min(v / d);
        [v * t - 0.5 * d * t * t, 0.0]
    })
}

fn arc_plan(r: f32, v: f32) -> Trajectory {
    plan_xy(|t| {
        let th = v * t / r;
        [r * th.dsin(), r * (1.0 - th.dcos())]
    })
}

#[test]
fn expert_on_empty_road_scores_one_everywhere() {
    let s = road();
    let m = score(&s, &s.expert);
    for v in [
        m.nc, m.dac, m.ddc, m.tlc, m.ep, m.ttc, m.lk, m.hc, m.ec, m.epdms,
    ] {
        assert_eq!(v, 1.0, "{m:?}");
    }
}

#[test]
fn dac_fails_three_metres_off_the_road() {
    let s = road();
    assert_eq!(score(&s, &straight_plan(8.0, -3.0)).dac, 0.0);
    assert_eq!(score(&s, &straight_plan(8.0, 0.0)).dac, 1.0);
}

#[test]
fn nc_stopped_car_hit_is_at_fault_and_stopping_before_it_passes() {
    let s = with_agent(road(), AgentKind::Vehicle, [30.0, 0.0], 0.0, 0.0);
    assert_eq!(score(&s, &cv(&s)).nc, 0.0);
    // cv-stop stops well short of the car's rear (27.75 m).
    assert!(cv_stop(&s).poses[7].x + 2.3 < 26.0);
    assert_eq!(score(&s, &cv_stop(&s)).nc, 1.0);
    assert_eq!(contacts(&s, &cv_stop(&s)), vec![None]);
}

#[test]
fn nc_static_object_gives_half_and_pedestrian_zero() {
    let s = with_agent(road(), AgentKind::StaticObject, [20.0, 0.0], 0.0, 0.0);
    assert_eq!(score(&s, &cv(&s)).nc, 0.5);
    let p = with_agent(road(), AgentKind::Pedestrian, [20.0, 0.0], 0.0, 0.0);
    assert_eq!(score(&p, &cv(&p)).nc, 0.0);
}

#[test]
fn nc_rear_ended_ego_is_not_at_fault() {
    let s = with_agent(
        straight_road(1, 3.5, 5.0),
        AgentKind::Vehicle,
        [-10.0, 0.0],
        0.0,
        15.0,
    );
    let plan = cv(&s);
    assert!(
        contacts(&s, &plan)[0].is_some(),
        "the car must actually hit the ego"
    );
    let m = score(&s, &plan);
    assert_eq!(m.nc, 1.0);
    // Coming from behind is not a TTC violation either.
    assert_eq!(m.ttc, 1.0);
}

#[test]
fn nc_lateral_hit_is_at_fault_only_when_straddling_lanes() {
    // A car from the left lane, slightly behind, cuts into the ego's side.
    let base = straight_road(2, 3.5, 8.0);
    let in_lane = with_agent(base.clone(), AgentKind::Vehicle, [-1.0, 3.5], -0.3, 8.0);
    let plan = straight_plan(8.0, 0.0);
    assert!(contacts(&in_lane, &plan)[0].is_some());
    assert_eq!(score(&in_lane, &plan).nc, 1.0);
    // Same relative geometry, but the ego drives on the lane divider.
    let straddling = with_agent(
        shift_map(base, -1.75),
        AgentKind::Vehicle,
        [-1.0, 3.5],
        -0.3,
        8.0,
    );
    assert!(contacts(&straddling, &plan)[0].is_some());
    assert_eq!(score(&straddling, &plan).nc, 0.0);
}

#[test]
fn ddc_fails_in_the_oncoming_lane() {
    // Shift the road so the ego's lane is the oncoming one for the whole horizon.
    let s = shift_map(road(), -3.5);
    let m = score(&s, &straight_plan(8.0, 0.0));
    assert_eq!(m.ddc, 0.0);
    assert_eq!(m.dac, 1.0);
    assert_eq!(score(&road(), &straight_plan(8.0, 0.0)).ddc, 1.0);
}

#[test]
fn ddc_short_incursion_is_half() {
    // At 3 m/s, 1 s of oncoming lane covers 3 m ∈ [2, 6) → 0.5.
    let s = shift_map(straight_road(1, 3.5, 3.0), -3.5);
    assert_eq!(score(&s, &straight_plan(3.0, 0.0)).ddc, 0.5);
}

#[test]
fn tlc_fails_when_running_a_red_light() {
    let mut s = road();
    // Stop polygon 1 m past where cv-stop's front bumper comes to rest.
    let front = cv_stop(&s).poses[7].x + 2.3;
    s.traffic_lights
        .push(red_light(0, (front + 1.0, front + 2.0), (-1.75, 1.75)));
    assert_eq!(score(&s, &cv(&s)).tlc, 0.0);
    assert_eq!(score(&s, &cv_stop(&s)).tlc, 1.0);
    s.traffic_lights[0].red = vec![false; s.traffic_lights[0].red.len()];
    assert_eq!(score(&s, &cv(&s)).tlc, 1.0);
}

#[test]
fn ep_stopping_plan_gets_little_progress() {
    let s = road();
    let stop = Trajectory {
        poses: [Pose::default(); 8],
    };
    let m = score(&s, &stop);
    // Braking from 8 m/s at ≤ 6 m/s² (jerk-limited, through the 0.2 s lag)
    // takes about 8 m of the expert's 32 m (5.3 m at full braking at once).
    assert!(m.ep > 5.3 / 32.0 && m.ep < 0.3, "ep {}", m.ep);
    assert_eq!(score(&s, &s.expert).ep, 1.0);
    // A reference under 5 m makes EP 1 whatever the plan.
    let slow = straight_road(1, 3.5, 1.0);
    assert_eq!(score(&slow, &stop).ep, 1.0);
}

#[test]
fn ttc_stopped_car_close_ahead_triggers() {
    // Stops with 0.8 m to spare: no collision, but the 0.9 s projection meets the car.
    let stop = cv_stop(&road());
    let s = with_agent(
        road(),
        AgentKind::Vehicle,
        [stop.poses[7].x + 2.3 + 0.8 + 2.25, 0.0],
        0.0,
        0.0,
    );
    let m = score(&s, &stop);
    assert_eq!((m.nc, m.ttc), (1.0, 0.0));
    // EPDMS is the weighted sum with TTC = 0 (NC, DAC, DDC, TLC, LK, HC, EC all 1).
    assert_eq!(
        (m.dac, m.ddc, m.tlc, m.lk, m.hc, m.ec),
        (1.0, 1.0, 1.0, 1.0, 1.0, 1.0)
    );
    assert!((m.epdms - (5.0 * m.ep + 6.0) / 16.0).abs() < 1e-12);
    // The expert covers 32 m; the tracked stop about what the plan says.
    assert!(
        (m.ep - stop.poses[7].x as f64 / 32.0).abs() < 0.03,
        "ep {}",
        m.ep
    );
}

#[test]
fn ttc_head_on_car_in_ego_lane_triggers_but_not_in_its_own_lane() {
    let s = with_agent(
        road(),
        AgentKind::Vehicle,
        [45.0, 0.0],
        std::f32::consts::PI,
        8.0,
    );
    assert_eq!(score(&s, &cv(&s)).ttc, 0.0);
    let passing = with_agent(
        road(),
        AgentKind::Vehicle,
        [45.0, 3.5],
        std::f32::consts::PI,
        8.0,
    );
    let m = score(&passing, &cv(&passing));
    assert_eq!((m.ttc, m.nc), (1.0, 1.0));
}

#[test]
fn lk_fails_one_metre_off_centre_and_passes_at_30cm() {
    let s = straight_road(2, 3.5, 8.0);
    assert_eq!(score(&s, &straight_plan(8.0, 1.0)).lk, 0.0);
    assert_eq!(score(&s, &straight_plan(8.0, 0.3)).lk, 1.0);
}

#[test]
fn hc_fails_on_swerve_and_hard_brake() {
    let s = straight_road(2, 3.5, 8.0);
    let swerve = plan_xy(|t| [8.0 * t, 1.5 * (std::f32::consts::TAU * t / 1.5).dsin()]);
    assert_eq!(score(&s, &swerve).hc, 0.0);
    let fast = straight_road(2, 3.5, 10.0);
    assert_eq!(score(&fast, &braking_plan(10.0, 7.0)).hc, 0.0);
    assert_eq!(score(&fast, &braking_plan(10.0, 2.0)).hc, 1.0);
    assert_eq!(score(&s, &arc_plan(40.0, 8.0)).hc, 1.0);
}

#[test]
fn ec_compares_consecutive_plans() {
    let mut s = road();
    s.next_frame = Some(Box::new(road()));
    let plan = cv(&s);
    assert_eq!(score_plan(&s, &plan, Some(&plan)).ec, 1.0);
    assert_eq!(score_plan(&s, &plan, Some(&braking_plan(8.0, 3.5))).ec, 0.0);
    assert_eq!(score_plan(&s, &plan, None).ec, 1.0);
    // A steady curve continued 0.5 s later is consistent in the next frame.
    let arc = arc_plan(40.0, 8.0);
    s.expert = arc;
    s.next_frame = Some(Box::new(Scene {
        expert: arc,
        ..road()
    }));
    assert_eq!(score_plan(&s, &arc, Some(&arc)).ec, 1.0);
    assert_eq!(score_plan(&s, &arc, Some(&cv(&s))).ec, 0.0);
}

#[test]
fn epdms_formula() {
    // 0.5·1·0.5·1 × (5·0.8 + 0 + 2 + 2 + 0)/16 = 0.25 × 8/16.
    assert!(
        (Metrics::new(0.5, 1.0, 0.5, 1.0, 0.8, 0.0, 1.0, 1.0, 0.0).epdms - 0.125).abs() < 1e-12
    );
    assert_eq!(
        Metrics::new(1.0, 0.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0).epdms,
        0.0
    );
    assert_eq!(
        Metrics::new(1.0, 1.0, 1.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0).epdms,
        0.0
    );
}

#[test]
fn parallel_scoring_matches_sequential() {
    let scenes: Vec<Scene> = (0..6)
        .map(|i| {
            let s = straight_road(1 + i % 2, 3.5, 4.0 + i as f32);
            with_agent(
                s,
                AgentKind::Vehicle,
                [15.0 + 3.0 * i as f32, 0.0],
                0.0,
                i as f32,
            )
        })
        .collect();
    let seq = score_planner(&scenes, &mut |s: &Scene| cv(s));
    let par = score_planner_par(&scenes, &|s: &Scene| cv(s));
    assert_eq!(seq, par);
    assert_eq!(seq.scenes, 6);
    assert!(seq.mean.nc < 1.0, "some scenes must collide: {seq:?}");
}

#[test]
fn summary_means() {
    let s = road();
    let good = score(&s, &s.expert);
    let bad = score(&s, &straight_plan(8.0, -3.0));
    let sum = Summary::of(&[good, bad]);
    assert_eq!(sum.scenes, 2);
    assert!(
        (sum.mean.dac - 0.5).abs() < 1e-12
            && (sum.mean.epdms - (good.epdms + bad.epdms) / 2.0).abs() < 1e-12
    );
}

#[test]
fn expert_on_a_curved_road_scores_one() {
    // A single left-curving lane (radius 40 m) with its road area; the expert follows it at 8 m/s.
    let r = 40.0f32;
    let centre: Vec<[f32; 2]> = (-5..=60)
        .map(|i| {
            let th = i as f32 / r;
            [r * th.dsin(), r * (1.0 - th.dcos())]
        })
        .collect();
    let mut s = road();
    s.map.lanes = vec![crate::world::Lane {
        id: 0,
        centerline: centre.clone(),
        width: 3.5,
        in_intersection: false,
        successors: vec![],
    }];
    let mut poly = crate::geom::offset_polyline(&centre, 2.5);
    poly.extend(
        crate::geom::offset_polyline(&centre, -2.5)
            .into_iter()
            .rev(),
    );
    s.map.areas = vec![crate::world::Area {
        class: crate::world::AreaClass::Road,
        polygon: poly,
    }];
    s.map.markings.clear();
    s.route = centre;
    s.expert = arc_plan(r, 8.0);
    s.next_frame = Some(Box::new(s.clone()));
    let m = score_scene(&s, &mut |sc: &Scene| sc.expert);
    assert_eq!(m.epdms, 1.0, "{m:?}");
    // Going straight leaves the lane and, within 4 s, the road.
    let straight = score(&s, &cv(&s));
    assert_eq!((straight.dac, straight.lk), (0.0, 0.0));
}

fn with_intersection(mut scene: Scene, x: (f32, f32)) -> Scene {
    let rect = vec![[x.0, -1.75], [x.1, -1.75], [x.1, 12.25], [x.0, 12.25]];
    scene.map.areas.push(crate::world::Area {
        class: crate::world::AreaClass::Intersection,
        polygon: rect,
    });
    scene
}

#[test]
fn intersections_reset_lane_keeping_and_excuse_direction() {
    // 1 m off centre throughout, but the 8 m junction at x 12..20 splits the
    // deviation into stretches shorter than 2 s each.
    let plan = straight_plan(8.0, 1.0);
    let s = straight_road(2, 3.5, 8.0);
    assert_eq!(score(&s, &plan).lk, 0.0);
    assert_eq!(score(&with_intersection(s, (12.0, 20.0)), &plan).lk, 1.0);
    // In the oncoming lane, but all of it inside a junction.
    let oncoming = shift_map(road(), -3.5);
    let all_junction = with_intersection(oncoming.clone(), (-50.0, 200.0));
    assert_eq!(score(&oncoming, &straight_plan(8.0, 0.0)).ddc, 0.0);
    assert_eq!(score(&all_junction, &straight_plan(8.0, 0.0)).ddc, 1.0);
}
