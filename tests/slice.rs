//! The time-sliced plan (`plan_begin` / `plan_step`, issue 19 item 5):
//! bit for bit `plan`'s output on the reference and demo scenes for f32,
//! f16 and int8 weights and several DDIM step counts, a constant number of
//! steps, and misuse refused with errors (never a panic).

mod common;

use common::{aligned, view, weights};
use diffrefiner::config::RASTER_LEN;
use diffrefiner::format::Blob;
use diffrefiner::{
    perception, plan, plan_begin, plan_step, plan_units, proposal, refine, EgoStatus, Error,
    Int8Workspace, Model, Plan, PlanOptions, SliceError, Workspace, WorkspaceOf,
};

/// The documented unit counts (docs/RUNTIME.md, "The time-sliced plan").
const UNITS: [usize; 5] = [88, 101, 114, 127, 140];

/// The first `n` reference scenes' inputs.
fn reference_inputs(n: usize) -> Vec<(Vec<u8>, EgoStatus)> {
    let mut v = common::reference_inputs(&weights("reference.bin"));
    v.truncate(n);
    v
}

/// The sliced plan, counting its steps.
fn sliced<A: diffrefiner::backend::ActElem>(
    model: &Model<'_>,
    ws: &mut WorkspaceOf<A>,
    raster: &[u8],
    ego: &EgoStatus,
    opts: &PlanOptions,
) -> (Plan, usize) {
    let mut st = plan_begin(model, ws, raster, ego, opts).unwrap();
    assert_eq!(st.steps_total(), plan_units(opts.ddim_steps));
    let mut n = 0;
    loop {
        n += 1;
        if let Some(p) = plan_step(model, ws, &mut st).unwrap() {
            assert!(st.is_done());
            assert_eq!(st.steps_done(), n);
            return (p, n);
        }
        assert!(!st.is_done());
    }
}

fn check_equal<A: diffrefiner::backend::ActElem>(
    file: &str,
    ws: &mut WorkspaceOf<A>,
    inputs: &[(Vec<u8>, EgoStatus)],
    steps: &[usize],
) {
    let bytes = aligned(&weights(file));
    let model = Model::from_bytes(view(&bytes, weights(file).len())).unwrap();
    for (raster, ego) in inputs {
        for &s in steps {
            let opts = PlanOptions { ddim_steps: s };
            let want = plan(&model, ws, raster, ego, &opts).unwrap();
            let (got, n) = sliced(&model, ws, raster, ego, &opts);
            assert_eq!(n, UNITS[s - 1], "{file}: {s} steps");
            assert_eq!(got, want, "{file}: {s} steps");
            assert_eq!(got.output_hash(), want.output_hash());
            // The stage outputs are there as after `plan`: refine again.
            let again = refine(&model, ws, &opts).unwrap();
            assert_eq!(again.output_hash(), want.output_hash(), "{file}");
        }
    }
}

#[test]
fn unit_counts_are_the_documented_constants() {
    for (s, &n) in UNITS.iter().enumerate() {
        assert_eq!(plan_units(s + 1), n);
    }
    assert_eq!(plan_units(0), 0);
    assert_eq!(plan_units(6), 0);
    assert_eq!(
        diffrefiner::PERCEPTION_UNITS + diffrefiner::PROPOSAL_UNITS,
        73
    );
    // Plain data, small enough to keep anywhere (docs/RUNTIME.md).
    assert_eq!(std::mem::size_of::<diffrefiner::PlanState>(), 24);
    eprintln!(
        "workspaces: {} B (float), {} B (int8)",
        Workspace::BYTES,
        Int8Workspace::BYTES
    );
}

#[test]
fn step_count_does_not_depend_on_the_input() {
    // Random-byte rasters (unlike any training input; the output guard may
    // refuse the plan, at the last step only) and extreme ego states take
    // the same number of steps as the demo scenes.
    let bytes = aligned(&weights("diffrefiner-int8.bin"));
    let model = Model::from_bytes(view(&bytes, weights("diffrefiner-int8.bin").len())).unwrap();
    let mut ws = Box::new(Int8Workspace::new());
    let mut rng = common::Rng(0x5eed);
    for k in 0..3u8 {
        let raster: Vec<u8> = (0..RASTER_LEN).map(|_| rng.next() as u8).collect();
        let mut ego = reference_inputs(1)[0].1;
        ego.velocity = [f32::from(k) * 7.0, 0.0];
        let mut st = plan_begin(&model, &mut *ws, &raster, &ego, &PlanOptions::default()).unwrap();
        let mut n = 0;
        loop {
            n += 1;
            match plan_step(&model, &mut *ws, &mut st) {
                Ok(None) => continue,
                Ok(Some(_)) | Err(Error::OutputOutOfRange { .. }) => break,
                Err(e) => panic!("{e}"),
            }
        }
        assert_eq!(n, UNITS[0]);
    }
}

#[test]
fn sliced_int8_plans_equal_plan_on_reference_and_demo_scenes() {
    let mut ws = Box::new(Int8Workspace::new());
    let mut inputs = reference_inputs(3);
    for name in ["straight", "left_turn", "stop"] {
        let b = weights(&format!("demo/{name}.bin"));
        let blob = Blob::parse(&b).unwrap();
        let ego: Vec<f32> = blob.tensor("ego").unwrap().f32().unwrap().iter().collect();
        let ego = EgoStatus::from_features(&ego.try_into().unwrap()).unwrap();
        inputs.push((common::demo_raster(name), ego));
    }
    check_equal("diffrefiner-int8.bin", &mut *ws, &inputs, &[1, 2, 5]);
}

#[test]
fn sliced_float_plans_equal_plan_on_reference_scenes() {
    let mut ws = Box::new(Workspace::new());
    let inputs = reference_inputs(2);
    check_equal("diffrefiner-f32.bin", &mut *ws, &inputs, &[1, 3]);
    check_equal("diffrefiner-f16.bin", &mut *ws, &inputs[..1], &[1, 2]);
}

#[test]
fn misuse_is_refused_with_errors() {
    let i8_bytes = aligned(&weights("diffrefiner-int8.bin"));
    let model = Model::from_bytes(view(&i8_bytes, weights("diffrefiner-int8.bin").len())).unwrap();
    let f32_bytes = aligned(&weights("diffrefiner-f32.bin"));
    let fmodel = Model::from_bytes(view(&f32_bytes, weights("diffrefiner-f32.bin").len())).unwrap();
    let inputs = reference_inputs(2);
    let (raster, ego) = &inputs[0];
    let opts = PlanOptions::default();
    let mut ws = Box::new(Int8Workspace::new());
    let mut other = Box::new(Int8Workspace::new());
    let slice = |e: SliceError| Err(Error::Slice(e));

    // Bad inputs are refused by the begin.
    assert!(matches!(
        plan_begin(&model, &mut *ws, &raster[..10], ego, &opts),
        Err(Error::RasterLength { .. })
    ));
    assert!(matches!(
        plan_begin(
            &model,
            &mut *ws,
            raster,
            ego,
            &PlanOptions { ddim_steps: 0 }
        ),
        Err(Error::Steps { .. })
    ));
    let mut fws = Box::new(Workspace::new());
    assert!(matches!(
        plan_begin(&model, &mut *fws, raster, ego, &opts),
        Err(Error::WrongWorkspace { int8: true })
    ));

    // A different workspace (never begun, or begun with another plan).
    let mut st = plan_begin(&model, &mut *ws, raster, ego, &opts).unwrap();
    assert_eq!(
        plan_step(&model, &mut *other, &mut st),
        slice(SliceError::NotInWorkspace)
    );
    let _ = plan_begin(&model, &mut *other, &inputs[1].0, &inputs[1].1, &opts).unwrap();
    assert_eq!(
        plan_step(&model, &mut *other, &mut st),
        slice(SliceError::NotInWorkspace)
    );
    // Other weights: of the other path, and of the same path.
    assert_eq!(
        plan_step(&fmodel, &mut *ws, &mut st),
        Err(Error::WrongWorkspace { int8: false })
    );
    let h_bytes = aligned(&weights("diffrefiner-f16.bin"));
    let hmodel = Model::from_bytes(view(&h_bytes, weights("diffrefiner-f16.bin").len())).unwrap();
    let mut fst = plan_begin(&fmodel, &mut *fws, raster, ego, &opts).unwrap();
    assert_eq!(
        plan_step(&hmodel, &mut *fws, &mut fst),
        slice(SliceError::OtherModel)
    );
    assert_eq!(plan_step(&fmodel, &mut *fws, &mut fst), Ok(None));
    // A copy of the state replayed after the plan moved on.
    assert_eq!(plan_step(&model, &mut *ws, &mut st), Ok(None));
    let mut stale = st;
    assert_eq!(plan_step(&model, &mut *ws, &mut st), Ok(None));
    assert_eq!(
        plan_step(&model, &mut *ws, &mut stale),
        slice(SliceError::NotInWorkspace)
    );
    // Options changed: a new begin (other steps) makes the old state stale.
    let old = st;
    let mut st = plan_begin(
        &model,
        &mut *ws,
        raster,
        ego,
        &PlanOptions { ddim_steps: 2 },
    )
    .unwrap();
    let mut old2 = old;
    assert_eq!(
        plan_step(&model, &mut *ws, &mut old2),
        slice(SliceError::NotInWorkspace)
    );
    // Another stage call in between ends the sliced plan.
    assert_eq!(plan_step(&model, &mut *ws, &mut st), Ok(None));
    perception(&model, &mut *ws, raster, ego).unwrap();
    assert_eq!(
        plan_step(&model, &mut *ws, &mut st),
        slice(SliceError::NotInWorkspace)
    );
    proposal(&model, &mut *ws).unwrap();

    // Run one to its end; a step after done is refused, the outputs stay.
    let mut st = plan_begin(&model, &mut *ws, raster, ego, &opts).unwrap();
    let want = plan(&model, &mut *other, raster, ego, &opts).unwrap();
    let got = loop {
        if let Some(p) = plan_step(&model, &mut *ws, &mut st).unwrap() {
            break p;
        }
    };
    assert_eq!(got, want);
    assert_eq!(
        plan_step(&model, &mut *ws, &mut st),
        slice(SliceError::Done)
    );
    assert!(ws.has_perception());

    // A failed step ends the plan: an f32 blob whose head sends every
    // candidate out of range fails at the last step.
    let bad = common::edit_f32(
        &weights("diffrefiner-f32.bin"),
        "refiner.reg_head.fc2.bias",
        diffrefiner::config::REFINE_HEAD_OUT,
        |b| b.iter_mut().for_each(|v| *v = 1e4),
    );
    let bad_a = aligned(&bad);
    let bad_model = Model::from_bytes(view(&bad_a, bad.len())).unwrap();
    let mut st = plan_begin(&bad_model, &mut *fws, raster, ego, &opts).unwrap();
    let err = loop {
        match plan_step(&bad_model, &mut *fws, &mut st) {
            Ok(None) => {}
            Ok(Some(_)) => panic!("an out-of-range plan"),
            Err(e) => break e,
        }
    };
    assert!(matches!(err, Error::OutputOutOfRange { .. }), "{err:?}");
    assert!(!fws.has_perception());
    assert_eq!(
        plan_step(&bad_model, &mut *fws, &mut st),
        slice(SliceError::NotInWorkspace)
    );
}
