//! Hostile inputs: corrupt weights and arbitrary plan inputs. Every case is
//! a plan or a precise error, never a panic, and any plan is finite and
//! inside the documented ranges (docs/RUNTIME.md, "Output ranges").

use diffrefiner::backend::ActElem;
use diffrefiner::config::{BEV_X_MAX, BEV_X_MIN, BEV_Y_MAX, BEV_Y_MIN, NUM_ANCHORS, RASTER_LEN};
use diffrefiner::format::{Blob, FormatError, HEADER_LEN};
use diffrefiner::{
    plan, Command, EgoStatus, Error, Int8Workspace, Model, PlanOptions, Signal, SignalState,
    Workspace, WorkspaceOf,
};
use std::path::Path;

mod common;
use common::{aligned, bytemuck_bytes, demo_raster, view, Rng};

/// The weights the corruption test attacks: the shipped int8 blob (the
/// embedded product). It is committed: a missing file fails the test rather
/// than attacking another blob.
fn shipped_weights() -> (String, Vec<u8>) {
    let name = "diffrefiner-int8.bin";
    let path = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("weights")
        .join(name);
    let b = std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    (name.to_string(), b)
}

#[test]
fn every_single_bit_flip_and_truncation_is_rejected_precisely() {
    let (name, bytes) = shipped_weights();
    let mut buf = aligned(&bytes);
    assert!(
        Model::from_bytes(view(&buf, bytes.len())).is_ok(),
        "{name} must load"
    );
    let mut rng = Rng(0x5EED_0001);
    // Every bit of the header, then 10 000 random bits of the whole blob.
    let flips = HEADER_LEN * 8 + 10_000;
    let (mut header, mut payload) = (0, 0);
    for n in 0..flips {
        let bit = if n < HEADER_LEN * 8 {
            n
        } else {
            rng.below(bytes.len() * 8)
        };
        let (byte, mask) = (bit / 8, 1u8 << (bit % 8));
        bytemuck_bytes(&mut buf)[byte] ^= mask;
        let e = match Model::from_bytes(view(&buf, bytes.len())) {
            Ok(_) => panic!("{name}: flipping bit {bit} (byte {byte}) loaded silently"),
            Err(Error::Format(e)) => e,
            Err(e) => panic!("{name}: bit {bit}: not a format error: {e}"),
        };
        bytemuck_bytes(&mut buf)[byte] ^= mask;
        if byte < HEADER_LEN {
            header += 1;
            assert!(
                matches!(
                    e,
                    FormatError::BadMagic { .. }
                        | FormatError::UnsupportedVersion { .. }
                        | FormatError::HeaderCrc { .. }
                ),
                "header byte {byte}: {e}"
            );
        } else {
            payload += 1;
            // CRC-32 detects every single-bit error of the payload.
            assert!(
                matches!(e, FormatError::PayloadCrc { .. }),
                "byte {byte}: {e}"
            );
        }
    }
    assert!(header >= HEADER_LEN * 8 && payload > 0);
    // Truncations: every length below 256, then a sample of the rest.
    let mut lens: Vec<usize> = (0..256.min(bytes.len())).collect();
    lens.extend((0..200).map(|_| rng.below(bytes.len())));
    lens.push(bytes.len() - 1);
    for len in lens {
        match Model::from_bytes(view(&buf, len)) {
            Err(Error::Format(FormatError::TooShort { .. } | FormatError::Truncated { .. })) => {}
            Ok(_) => panic!("{name} truncated to {len}: loaded"),
            Err(e) => panic!("{name} truncated to {len}: {e}"),
        }
    }
    println!("{name}: {flips} single-bit flips ({header} in the header, {payload} in the payload) and 457 truncations rejected");
}

/// The documented output ranges: finite; x in [BEV_X_MIN − 8, BEV_X_MAX + 8],
/// y in [BEV_Y_MIN − 8, BEV_Y_MAX + 8] (metres), heading in [−π, π]; finite scores;
/// selected < 20.
fn assert_in_range(p: &diffrefiner::Plan, what: &str) {
    assert!(
        p.selected < p.candidates.len(),
        "{what}: selected {}",
        p.selected
    );
    for (k, c) in p.candidates.iter().enumerate() {
        for (i, pose) in c.poses.iter().enumerate() {
            let ok = (BEV_X_MIN - 8.0..=BEV_X_MAX + 8.0).contains(&pose.x)
                && (BEV_Y_MIN - 8.0..=BEV_Y_MAX + 8.0).contains(&pose.y)
                && (-core::f32::consts::PI..=core::f32::consts::PI).contains(&pose.heading);
            assert!(ok, "{what}: candidate {k} pose {i} = {pose:?}");
        }
    }
    assert!(
        p.scores.iter().all(|s| s.is_finite()),
        "{what}: scores {:?}",
        p.scores
    );
}

#[test]
fn hostile_plan_inputs_give_a_plan_in_range_or_an_error() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("weights");
    let mut ws = Box::new(Workspace::new());
    let mut ws8 = Box::new(Int8Workspace::new());
    let mut rng = Rng(0x5EED_0002);
    let mut paths = 0;
    for name in [
        "diffrefiner-f32.bin",
        "diffrefiner-f16.bin",
        "diffrefiner-int8.bin",
    ] {
        let bytes = std::fs::read(dir.join(name)).unwrap_or_else(|e| panic!("{name}: {e}"));
        let buf = aligned(&bytes);
        let model = Model::from_bytes(view(&buf, bytes.len()))
            .unwrap_or_else(|e| panic!("{name} does not load: {e}"));
        let (plans, errors) = if model.is_int8() {
            hostile(name, &model, &mut ws8, &mut rng)
        } else {
            hostile(name, &model, &mut ws, &mut rng)
        };
        println!("{name}: {plans} plans in range, {errors} precise errors");
        assert!(plans > 0 && errors > 0);
        paths += 1;
    }
    assert_eq!(paths, 3);
}

/// The hostile cases on one model, in its path's workspace: (plans, errors).
fn hostile<A: ActElem>(
    name: &str,
    model: &Model<'_>,
    ws: &mut WorkspaceOf<A>,
    rng: &mut Rng,
) -> (usize, usize) {
    let commands = [
        Command::Left,
        Command::Straight,
        Command::Right,
        Command::Unknown,
    ];
    let weird = [
        f32::NAN,
        f32::INFINITY,
        f32::NEG_INFINITY,
        -1e30,
        1e30,
        -5.0,
        0.0,
        f32::MIN_POSITIVE,
        3.0,
        40.0,
    ];
    let (mut plans, mut errors) = (0, 0);
    for case in 0..48 {
        // Rasters: random bytes, all 0, all 255, sparse spikes.
        let raster: Vec<u8> = match case % 4 {
            0 => (0..RASTER_LEN).map(|_| rng.next() as u8).collect(),
            1 => vec![0; RASTER_LEN],
            2 => vec![255; RASTER_LEN],
            _ => (0..RASTER_LEN)
                .map(|_| if rng.below(50) == 0 { 255 } else { 0 })
                .collect(),
        };
        let ego = EgoStatus {
            velocity: [weird[rng.below(weird.len())], weird[rng.below(weird.len())]],
            acceleration: [weird[rng.below(weird.len())], weird[rng.below(weird.len())]],
            command: commands[case % 4],
            // Any state; the distance as weird as the rest (ignored when unknown).
            signal: Signal {
                state: SignalState::ALL[case % 4],
                stop_distance_m: weird[rng.below(weird.len())],
            },
        };
        let steps = [0usize, 1, 2, 5, 6, usize::MAX][case % 6];
        match plan(model, ws, &raster, &ego, &PlanOptions { ddim_steps: steps }) {
            Ok(p) => {
                plans += 1;
                assert!((1..=5).contains(&steps));
                assert!(
                    ego.validate().is_ok(),
                    "{name}: planned with invalid ego {ego:?}"
                );
                assert_in_range(&p, &format!("{name} case {case}"));
            }
            Err(Error::Steps { steps: s }) => {
                errors += 1;
                assert_eq!(s, steps);
                assert!(!(1..=5).contains(&steps));
            }
            Err(Error::Ego(_)) => {
                errors += 1;
                assert!(ego.validate().is_err());
            }
            // A valid request whose noise raster sent a candidate out of
            // range: the guard's refusal (see the valid cases below).
            Err(Error::OutputOutOfRange { candidate }) => {
                errors += 1;
                assert!(ego.validate().is_ok() && (1..=5).contains(&steps));
                assert!(candidate < NUM_ANCHORS);
            }
            Err(e) => panic!("{name} case {case}: unexpected {e}"),
        }
        // Wrong raster lengths.
        let short = &raster[..rng.below(RASTER_LEN)];
        assert!(matches!(
            plan(model, ws, short, &ego, &PlanOptions::default()),
            Err(Error::RasterLength { .. } | Error::Ego(_))
        ));
    }
    // Valid ego at the edges of its range. On the shipped demo scenes'
    // rasters (what a sensor pipeline gives) always a plan in range; on
    // random-byte rasters, far from anything the model was trained on, a
    // plan in range or the output guard's refusal (a candidate the
    // unbounded heads sent out of range), nothing else.
    let demo = ["straight", "curve", "left_turn", "right_turn", "stop"].map(demo_raster);
    let mut refused = 0;
    for case in 0..48 {
        let real = case < 24;
        let raster: Vec<u8> = if real {
            demo[case % demo.len()].clone()
        } else {
            (0..RASTER_LEN).map(|_| rng.next() as u8).collect()
        };
        let v = [0.0, 0.1, 15.0, 20.0][case % 4];
        let ego = EgoStatus {
            velocity: [v, [0.0, -2.0, 2.0][case % 3]],
            acceleration: [[-8.0, 0.0, 4.0][case % 3], 0.0],
            command: commands[case % 4],
            signal: Signal {
                state: SignalState::ALL[(case / 4) % 4],
                stop_distance_m: [-10.0, 0.0, 80.0, 1000.0][case % 4],
            },
        };
        assert!(ego.validate().is_ok(), "{ego:?} is meant to be valid");
        let opts = PlanOptions {
            ddim_steps: 1 + case % 5,
        };
        match plan(model, ws, &raster, &ego, &opts) {
            Ok(p) => {
                plans += 1;
                assert_in_range(&p, &format!("{name} valid case {case}"));
            }
            Err(Error::OutputOutOfRange { candidate }) if !real => {
                refused += 1;
                assert!(candidate < NUM_ANCHORS, "{name}: candidate {candidate}");
            }
            Err(e) => panic!("{name} valid case {case} (demo raster: {real}): refused: {e}"),
        }
    }
    println!(
        "{name}: {refused} of 24 valid egos on random-byte rasters refused by the output guard"
    );
    (plans, errors)
}

/// The float blob with the F32 tensor `name` (which must have `len`
/// values) overwritten by `edit`, CRCs recomputed: valid, absurd weights.
fn crafted(bytes: &[u8], name: &str, len: usize, edit: impl Fn(&mut [f32])) -> Vec<u128> {
    aligned(&common::edit_f32(bytes, name, len, edit))
}

#[test]
fn absurd_weights_give_the_output_guard_error_not_a_plan() {
    use diffrefiner::config::{REFINE_OFFSET_BASIS, TRAJ_POSES};
    use diffrefiner::{perception, proposal, refine};
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("weights/diffrefiner-f32.bin");
    let bytes = std::fs::read(path).unwrap();
    let buf = aligned(&bytes);
    let bytes = view(&buf, bytes.len());
    let head = 2 * REFINE_OFFSET_BASIS + TRAJ_POSES;
    // The x coefficients of the trajectory head's output bias: finite but
    // kilometres away; then large enough that the sums overflow to inf;
    // and a confidence head whose score overflows (finite poses, infinite
    // scores; a NaN weight is refused at load, tests/hostile_weights.rs).
    type Edit = fn(&mut [f32]);
    let score_w = Blob::parse(bytes)
        .unwrap()
        .tensor("refiner.score_head.fc2.weight")
        .unwrap()
        .len();
    let cases: [(&str, usize, Edit); 3] = [
        ("refiner.reg_head.fc2.bias", head, |b| b[0] = 1e4),
        ("refiner.reg_head.fc2.bias", head, |b| b[..4].fill(3e38)),
        ("refiner.score_head.fc2.weight", score_w, |w| w.fill(3e38)),
    ];
    let mut rng = Rng(0x5EED_0003);
    let raster: Vec<u8> = (0..RASTER_LEN).map(|_| rng.next() as u8).collect();
    let ego = EgoStatus {
        velocity: [8.0, 0.0],
        acceleration: [0.0, 0.0],
        command: Command::Straight,
        signal: Signal::default(),
    };
    let mut ws = Box::new(Workspace::new());
    for (name, len, edit) in cases {
        let buf = crafted(bytes, name, len, edit);
        let m = Model::from_bytes(view(&buf, bytes.len())).unwrap();
        for steps in 1..=5 {
            let o = PlanOptions { ddim_steps: steps };
            let e = plan(&m, &mut ws, &raster, &ego, &o).unwrap_err();
            assert!(matches!(e, Error::OutputOutOfRange { .. }), "{name}: {e}");
            // The stage API is guarded the same way.
            perception(&m, &mut ws, &raster, &ego).unwrap();
            proposal(&m, &mut ws).unwrap();
            assert_eq!(refine(&m, &mut ws, &o), Err(e));
        }
    }
}
