use super::ego::{self, Bicycle, Tracker};
use super::metrics::{self, End, Infraction, RouteResult};
use super::*;
use crate::fmath::DetMath;
use crate::world::idm::Idm;
use diffrefiner::config::{TRAJ_DT, TRAJ_POSES};
use diffrefiner::Pose;
use nalgebra::SMatrix;

/// Drives `ref_pose(t)` (world pose at time t, moving at `speed`) closed
/// loop: a plan from the reference every 0.5 s, the tracker every 0.1 s.
/// Returns the lateral errors at each step.
fn follow(ref_pose: impl Fn(f32) -> (P2, f32), mut ego: Bicycle, steps: usize) -> Vec<(f32, f32)> {
    let mut tr = Tracker::new();
    let mut out = vec![];
    for k in 0..steps {
        let t = k as f32 * ego::DT;
        if k % 5 == 0 {
            let f = Frame {
                origin: ego.pos(),
                heading: ego.h,
            };
            let mut poses = [Pose::default(); TRAJ_POSES];
            for (i, p) in poses.iter_mut().enumerate() {
                let (q, h) = ref_pose(t + TRAJ_DT * (i + 1) as f32);
                let l = f.point(q);
                *p = Pose {
                    x: l[0],
                    y: l[1],
                    heading: geom::wrap_angle(h - ego.h),
                };
            }
            tr.set_plan(&Trajectory { poses }, &ego);
        }
        let (a, r) = tr.control(&ego);
        ego.step(a, r);
        let (q, h) = ref_pose(t + ego::DT);
        let d = geom::sub(ego.pos(), q);
        // Lateral (left of the reference heading) and longitudinal errors.
        let lat = -d[0] * h.dsin() + d[1] * h.dcos();
        let lon = d[0] * h.dcos() + d[1] * h.dsin();
        out.push((lat, lon));
    }
    out
}

#[test]
fn lqr_gain_matches_the_scalar_riccati_solution() {
    // x' = x + u, q = r = 1: P = (1 + √5)/2 solves P = 1 + P − P²/(1 + P), K = P/(1 + P).
    let a = SMatrix::<f64, 1, 1>::new(1.0);
    let b = SMatrix::<f64, 1, 1>::new(1.0);
    let q = SMatrix::<f64, 1, 1>::new(1.0);
    let k = ego::lqr_gain(&a, &b, &q, 1.0)[(0, 0)];
    let p = (1.0 + 5f64.sqrt()) / 2.0;
    assert!((k - p / (1.0 + p)).abs() < 1e-6, "{k}");
}

#[test]
fn lqr_tracks_a_straight_reference_from_an_offset() {
    let v = 8.0;
    let ego0 = Bicycle {
        y: 0.8,
        v,
        ..Default::default()
    };
    let e = follow(|t| ([v * t, 0.0], 0.0), ego0, 100);
    // Settles from 0.8 m to within 5 cm in 6 s and stays there; on time within 10 cm.
    for &(lat, lon) in &e[60..] {
        assert!(lat.abs() < 0.05 && lon.abs() < 0.10, "lat {lat} lon {lon}");
    }
    // Overshoot to the other side: bounded by a third of the initial offset.
    let over = e.iter().fold(0.0f32, |m, x| m.min(x.0));
    eprintln!("straight: overshoot {over} m");
    assert!(over > -0.25, "overshoot {over}");
}

#[test]
fn lqr_tracks_a_curve_within_fifteen_centimetres() {
    // A left circle of radius 40 m at 8 m/s (1.6 m/s² lateral), started on it.
    let (r, v) = (40.0f32, 8.0f32);
    let pose = |t: f32| {
        let th = v * t / r;
        ([r * th.dsin(), r - r * th.dcos()], th)
    };
    let kappa = 1.0 / r;
    let ego0 = Bicycle {
        v,
        delta: (diffrefiner::config::EGO_WHEELBASE_M * kappa).datan(),
        ..Default::default()
    };
    let e = follow(pose, ego0, 150);
    let worst = e.iter().fold(0.0f32, |m, x| m.max(x.0.abs()));
    let worst_lon = e.iter().fold(0.0f32, |m, x| m.max(x.1.abs()));
    assert!(
        worst < 0.15 && worst_lon < 0.2,
        "lat {worst} lon {worst_lon}"
    );
}

#[test]
fn bicycle_respects_jerk_accel_and_steering_limits() {
    let mut b = Bicycle {
        v: 10.0,
        ..Default::default()
    };
    b.step(-100.0, 10.0);
    assert!((b.a + ego::JERK_MAX * ego::DT).abs() < 1e-5, "{}", b.a);
    assert!((b.delta - ego::STEER_RATE_MAX * ego::DT).abs() < 1e-6);
    for _ in 0..30 {
        b.step(-100.0, 10.0);
        assert!(b.a >= ego::ACCEL_MIN - 1e-6 && b.delta <= ego::STEER_MAX + 1e-6);
        assert!(b.v >= 0.0);
    }
    assert!((b.delta - ego::STEER_MAX).abs() < 1e-6);
    // Stopped: braking does not reverse it.
    assert_eq!(b.v, 0.0);
    let mut c = Bicycle::default();
    c.step(100.0, 0.0);
    assert!((c.a - ego::JERK_MAX * ego::DT).abs() < 1e-5);
    for _ in 0..20 {
        c.step(100.0, 0.0);
    }
    assert!((c.a - ego::ACCEL_MAX).abs() < 1e-6);
    // The scorer's bicycle lags: the gap to the command shrinks by
    // τ/(τ + DT) a period, and below the jerk limit only the lag acts.
    let mut e = Bicycle {
        accel_lag: ego::ACCEL_TIME_CONSTANT,
        ..Default::default()
    };
    for _ in 0..60 {
        e.step(100.0, 0.0);
    }
    assert!((e.a - ego::ACCEL_MAX).abs() < 1e-6);
    let mut d = Bicycle {
        accel_lag: ego::ACCEL_TIME_CONSTANT,
        ..Default::default()
    };
    d.step(1.2, 0.0);
    let want = 1.2 * ego::DT / (ego::DT + ego::ACCEL_TIME_CONSTANT);
    assert!((d.a - want).abs() < 1e-6, "{} {want}", d.a);
}

#[test]
fn idm_follower_stops_behind_a_standing_car() {
    // 10 Hz integration as the traffic does it: 12 m/s, 60 m bumper gap to a stopped car.
    let (mut x, mut v) = (0.0f32, 12.0f32);
    let lead = 60.0;
    let mut min_gap = f32::MAX;
    for _ in 0..300 {
        let a = Idm::CAR
            .accel(v, 13.0, Some((lead - x, 0.0)))
            .clamp(-6.0, Idm::CAR.a_max)
            .max(-v / 0.1);
        x += v * 0.1 + 0.5 * a * 0.01;
        v = (v + a * 0.1).max(0.0);
        min_gap = min_gap.min(lead - x);
    }
    assert!(v < 0.05, "{v}");
    assert!(min_gap > 1.0 && min_gap < Idm::CAR.s0 + 1.0, "{min_gap}");
}

fn result(rc: f64, counts: &[(Infraction, u32)], end: End) -> RouteResult {
    let mut infractions: BTreeMap<&'static str, u32> =
        Infraction::ALL.iter().map(|i| (i.name(), 0)).collect();
    for &(i, c) in counts {
        infractions.insert(i.name(), c);
    }
    let penalty = metrics::penalty_of(&infractions);
    RouteResult {
        route: 0,
        seed: 0,
        junctions: 4,
        length_m: 500.0,
        end,
        rc,
        penalty,
        ds: rc * penalty,
        infractions,
        sim_time_s: 100.0,
        mean_speed: 5.0,
        jerk_rms: 0.0,
        jerk_max: 0.0,
        lat_acc_rms: 0.0,
        lat_acc_max: 0.0,
        fallbacks: 0,
        plans: 200,
        plan_seconds: 0.0,
    }
}

#[test]
fn driving_score_arithmetic_on_hand_cases() {
    let a = result(1.0, &[], End::Completed);
    // One pedestrian and two vehicle collisions: 0.5 · 0.6² = 0.18.
    let b = result(
        0.5,
        &[
            (Infraction::CollisionPedestrian, 1),
            (Infraction::CollisionVehicle, 2),
        ],
        End::Blocked,
    );
    assert!((b.penalty - 0.18).abs() < 1e-12);
    // Completed but ran a red light: not a success.
    let c = result(1.0, &[(Infraction::RedLight, 1)], End::Completed);
    let s = metrics::summarize(&[a, b, c]);
    assert!(
        (s.ds - (1.0 + 0.5 * 0.18 + 0.7) / 3.0).abs() < 1e-12,
        "{}",
        s.ds
    );
    assert!((s.rc - 2.5 / 3.0).abs() < 1e-12);
    assert!((s.sr - 1.0 / 3.0).abs() < 1e-12);
    assert_eq!(s.infractions["collision_vehicle"], 2);
    assert_eq!(s.infractions["red_light"], 1);
    assert_eq!(s.ends["blocked"], 1);
    assert!((metrics::route_completion(250.0, 500.0) - 0.5).abs() < 1e-12);
    assert_eq!(metrics::route_completion(600.0, 500.0), 1.0);
}

#[test]
fn towns_have_four_junctions_and_routes_of_the_stated_length() {
    for i in 0..4 {
        let (t, r) = town::town_and_route(town::route_seed(3, i));
        assert!(t.junctions.len() >= 4);
        assert!(t.junctions.iter().all(|j| j.arms.len() == 4));
        assert!(!t.world.crosswalks.is_empty());
        assert!((town::ROUTE_MIN_M..town::ROUTE_MAX_M).contains(&r.length));
        let len = geom::polyline_length(&r.line);
        assert!((len - r.length).abs() < 2.0, "{len} vs {}", r.length);
        // Connected: consecutive lanes are successors.
        for w2 in r.lanes.windows(2) {
            assert!(t.world.lane(w2[0]).successors.contains(&w2[1]));
        }
    }
}

fn args(planner: PlannerKind, routes: u64) -> DriveArgs {
    DriveArgs {
        planner,
        routes,
        seed: 11,
        hz: 2,
        weights: PathBuf::from(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../weights/diffrefiner-int8.bin"
        )),
        steps: 1,
        safety_filter: super::OnOff::Off,
        per_route: None,
        json: true,
        timing: false,
        quiet: true,
        max_route_m: Some(120.0),
        only: vec![],
        gif: None,
        gif_px: 400,
    }
}

#[test]
fn same_seed_gives_identical_json_on_one_and_two_threads() {
    let a = args(PlannerKind::CvStop, 2);
    let one = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap()
        .install(|| drive(&a).unwrap());
    let two = rayon::ThreadPoolBuilder::new()
        .num_threads(2)
        .build()
        .unwrap()
        .install(|| drive(&a).unwrap());
    let j1 = serde_json::to_string(&to_json(&a, &one).unwrap()).unwrap();
    let j2 = serde_json::to_string(&to_json(&a, &two).unwrap()).unwrap();
    assert_eq!(j1, j2);
    let l1: Vec<String> = one
        .iter()
        .map(|r| serde_json::to_string(r).unwrap())
        .collect();
    let l2: Vec<String> = two
        .iter()
        .map(|r| serde_json::to_string(r).unwrap())
        .collect();
    assert_eq!(l1, l2);
}

/// A junction without signals of some town, with a minor arm and a major one.
fn priority_junction() -> (Town, usize, usize, usize) {
    for i in 0.. {
        let (t, _) = town::town_and_route(town::route_seed(5, i));
        for (j, jn) in t.junctions.iter().enumerate() {
            let minor = jn.arms.iter().position(|a| !a.major);
            let major = jn.arms.iter().position(|a| a.major);
            if let (None, Some(m), Some(a)) = (jn.signals, minor, major) {
                return (t, j, m, a);
            }
        }
    }
    unreachable!()
}

/// Lanes from arm `arm` of junction `j` straight across: incoming lane,
/// connector, and the road beyond.
fn straight_across(t: &Town, j: usize, arm: usize) -> Vec<u32> {
    let w = &t.world;
    for &l in &t.junctions[j].arms[arm].incoming {
        for &c in &w.lane(l).successors {
            if w.info[c as usize].turn == Some(diffrefiner::Command::Straight) {
                let mut lanes = vec![l, c];
                while lanes.len() < 4 {
                    match w.lane(lanes[lanes.len() - 1]).successors.first() {
                        Some(&n) => lanes.push(n),
                        None => break,
                    }
                }
                return lanes;
            }
        }
    }
    panic!("no straight connector")
}

/// A car crossing a major road from a minor arm, the major road carrying a
/// steady stream, one car every 8 s. The world's gate wants 7 s free of
/// approaching major cars, which such a stream never leaves, and the old
/// forced turn needed 6 s of empty box in a row, which it never leaves
/// either: the car stood there for ever (the 'blocked' routes). Now, having
/// waited, it takes a 4 s gap and gets across, and nobody hits anybody.
#[test]
fn a_minor_arm_gets_across_a_steady_major_stream() {
    let (t, j, minor, major) = priority_junction();
    let w = &t.world;
    let car = |lanes: &[u32], s: f32, v: f32| {
        let path = Path::new(&roads::chain(w, lanes), w.speed_limit, w, lanes);
        let mut c = traffic::Car::on(&t, lanes, path, s, (4.5, 1.8), w.speed_limit);
        c.m.v = v;
        c
    };
    let minor_lanes = straight_across(&t, j, minor);
    let probe = car(&minor_lanes, 0.0, 0.0);
    let s_in = probe.m.passes[0].pass.s_in;
    let s_out = probe.m.passes[0].pass.s_out;
    let waiting = car(&minor_lanes, s_in - roads::STOP_LINE_DIST - 4.0, 0.0);
    let stream = straight_across(&t, j, major);
    // Each stream car appears 6 s before the box: the gate always sees one
    // approaching within its 7 s or in the box.
    let v = 0.9 * w.speed_limit;
    let s_spawn = (car(&stream, 0.0, 0.0).m.passes[0].pass.s_in - 6.0 * v).max(3.0);
    let far = traffic::ego_obb(1e4, 1e4, 0.0);
    let mut trf = Traffic::new(&t, far, ChaCha8Rng::seed_from_u64(1));
    trf.without_pedestrians();
    trf.cars = vec![waiting];
    let mut ego = Mover {
        passes: vec![],
        ..probe.m.clone()
    };
    let mut across = None;
    for step in 0..900 {
        if step % 80 == 0 {
            trf.cars.push(car(&stream, s_spawn, v));
        }
        trf.step(&t, step as f32 * 0.1, &mut ego, &far);
        let boxes: Vec<Obb> = trf
            .cars
            .iter()
            .filter(|c| !c.parked_out)
            .map(traffic::car_box)
            .collect();
        for a in 0..boxes.len() {
            for b in a + 1..boxes.len() {
                assert!(!boxes[a].intersects(&boxes[b]), "collision at step {step}");
            }
        }
        let m = &trf.cars[0].m;
        if across.is_none() && m.s - m.length / 2.0 > s_out {
            across = Some(step);
        }
        // Keep to these cars: none re-enters elsewhere.
        if across.is_some() {
            break;
        }
    }
    let across = across.expect("the minor car never got across");
    eprintln!("across after {:.1} s", across as f32 * 0.1);
    assert!(across < 600, "{across}");
}

/// A contact is one collision however long it lasts, for every kind of
/// object (a parked car the ego scrapes along for a second was once counted
/// on each of its ten ticks); a new contact, or the same object touched
/// again after a tick apart, counts again.
#[test]
fn a_lasting_contact_counts_once() {
    let mut c = Contacts::default();
    let parked = (2u8, 5u64);
    let car = (0u8, 5u64);
    let ped = (1u8, 7u64 << 32 | 3);
    let tick = |c: &mut Contacts, now: &[(u8, u64)]| c.update(now.iter().map(|&k| (k, k)));
    assert_eq!(tick(&mut c, &[parked]), vec![parked]);
    for _ in 0..10 {
        assert_eq!(tick(&mut c, &[parked]), vec![]);
    }
    // Same index, another kind: another object.
    assert_eq!(tick(&mut c, &[parked, car]), vec![car]);
    assert_eq!(tick(&mut c, &[car, ped, ped]), vec![ped]);
    assert_eq!(tick(&mut c, &[]), vec![]);
    assert_eq!(tick(&mut c, &[parked, car]), vec![parked, car]);
}

/// The command follows the trainer's scenes: Straight while the next
/// junction's box is beyond the horizon, its turn from there until the ego
/// is past the box's exit (not only 2 m into it), then the next one's.
#[test]
fn the_command_is_the_junction_ahead_within_the_horizon_and_through_its_box() {
    use diffrefiner::Command;
    let h = super::town::COMMAND_HORIZON_M;
    let route = super::town::Route {
        lanes: vec![],
        line: vec![],
        length: 400.0,
        turns: vec![
            (100.0, 120.0, Command::Left),
            (200.0, 215.0, Command::Right),
        ],
    };
    assert_eq!(route.command(0.0), Command::Straight);
    assert_eq!(route.command(100.0 - h - 0.5), Command::Straight);
    assert_eq!(route.command(100.0 - h + 0.5), Command::Left);
    // Inside the first box, past its first metres: still the left turn.
    assert_eq!(route.command(110.0), Command::Left);
    assert_eq!(route.command(119.5), Command::Left);
    // Past it: the right turn is 80 m ahead, beyond the horizon.
    assert_eq!(route.command(120.5), Command::Straight);
    assert_eq!(route.command(200.0 - h + 0.5), Command::Right);
    assert_eq!(route.command(214.0), Command::Right);
    assert_eq!(route.command(300.0), Command::Straight);
}

/// Route 3 of the tests' seed (11), cut to 120 m: cv runs into a car there
/// (and fails to yield), so the pictures have infraction markers to show.
const PICTURE_ROUTE: u64 = 3;

fn decode_gif(path: &std::path::Path) -> (u32, u32, Vec<image::RgbaImage>) {
    use image::{AnimationDecoder, ImageDecoder};
    let f = std::io::BufReader::new(std::fs::File::open(path).unwrap());
    let d = image::codecs::gif::GifDecoder::new(f).unwrap();
    let (w, h) = d.dimensions();
    let frames = d
        .into_frames()
        .collect_frames()
        .unwrap()
        .into_iter()
        .map(|f| f.into_buffer())
        .collect();
    (w, h, frames)
}

#[test]
fn gif_and_summary_show_the_route_and_leave_the_driving_alone() {
    let dir = tempfile::tempdir().unwrap();
    let mut a = args(PlannerKind::Cv, 1);
    a.only = vec![PICTURE_ROUTE];
    a.gif_px = 100;
    let plain = drive(&a).unwrap();
    a.gif = Some(dir.path().join("pics"));
    let with = drive(&a).unwrap();
    // The driving is the same: JSON and per-route lines byte-identical.
    let j = |rs: &[RouteResult]| serde_json::to_string(&to_json(&a, rs).unwrap()).unwrap();
    assert_eq!(j(&plain), j(&with));
    assert_eq!(
        serde_json::to_string(&plain[0]).unwrap(),
        serde_json::to_string(&with[0]).unwrap()
    );
    let r = &with[0];
    assert!(
        r.infractions["collision_vehicle"] >= 1,
        "{:?}",
        r.infractions
    );

    // The GIF: one frame per plan (2 Hz), the view plus the status bar.
    let gif = dir.path().join(format!("pics/route-{PICTURE_ROUTE}.gif"));
    let (w, h, frames) = decode_gif(&gif);
    assert_eq!((w, h), (100, 100 + pictures::BAR_PX));
    assert_eq!(frames.len(), r.plans as usize);
    assert!(frames.iter().all(|f| f.dimensions() == (w, h)));
    let png = dir.path().join(format!("pics/route-{PICTURE_ROUTE}.png"));
    let summary = image::open(&png).unwrap().to_rgba8();
    assert_eq!(summary.width(), pictures::SUMMARY_W);

    // The same route driven with a film of its own: the same bytes, and the
    // infractions where the report says they happened.
    let dir2 = tempfile::tempdir().unwrap();
    let mut film = pictures::Film::new(dir2.path(), PICTURE_ROUTE, 100, "cv").unwrap();
    let r2 = run_route(
        a.seed,
        PICTURE_ROUTE,
        PlannerKind::Cv,
        2,
        a.max_route_m,
        None,
        Some(&mut film),
    );
    let rep = film.finish().unwrap();
    assert_eq!(
        std::fs::read(&rep.gif).unwrap(),
        std::fs::read(&gif).unwrap()
    );
    assert_eq!(
        std::fs::read(&rep.png).unwrap(),
        std::fs::read(&png).unwrap()
    );
    assert_eq!(rep.frames, r2.plans);
    let total: u32 = r2.infractions.values().sum();
    assert_eq!(rep.events.len(), total as usize);
    let hit = rep
        .events
        .iter()
        .find(|e| e.what == Infraction::CollisionVehicle)
        .expect("a vehicle collision");
    let (rgb, _) = pictures::marker(Infraction::CollisionVehicle);
    let at = |img: &image::RgbaImage, p: [f32; 2]| {
        let q = img.get_pixel(p[0] as u32, p[1] as u32).0;
        [q[0], q[1], q[2]]
    };
    assert_eq!(at(&summary, rep.map.pixel(hit.at)), rgb);
    // In the GIF: in every frame after it while in view (the marker stays),
    // and nowhere before it.
    assert_eq!(rep.views.len(), frames.len());
    let mut shown = 0;
    for ((t, view), f) in rep.views.iter().zip(&frames) {
        if *t < hit.t {
            assert!(f.pixels().all(|p| [p.0[0], p.0[1], p.0[2]] != rgb), "t {t}");
        } else if view.contains(hit.at) {
            assert_eq!(at(f, view.pixel(hit.at)), rgb, "t {t}");
            shown += 1;
        }
    }
    assert!(shown >= 5, "{shown} frames show the collision");
}

#[test]
fn an_unwritable_gif_directory_is_an_error() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("a-file");
    std::fs::write(&file, b"x").unwrap();
    let mut a = args(PlannerKind::Cv, 1);
    a.gif = Some(file.join("pics"));
    let e = drive(&a).unwrap_err().to_string();
    assert!(e.contains("--gif") && e.contains("a-file"), "{e}");
    // A directory in place of the GIF file: the route's file cannot be made.
    let d = dir.path().join("d");
    std::fs::create_dir_all(d.join("route-0.gif")).unwrap();
    a.gif = Some(d);
    let e = format!("{:#}", drive(&a).unwrap_err());
    assert!(e.contains("route-0.gif"), "{e}");
}
