//! The stage API's safety rule (issue 17, defect 1): after any failed stage
//! no later stage returns a plan until a perception succeeds. A control
//! loop that runs perception / proposal / refine separately must never get
//! the previous scene's plan back as a success.

use diffrefiner::backend::ActElem;
use diffrefiner::format::Blob;
use diffrefiner::{
    perception, plan, proposal, refine, EgoStatus, Error, Int8Workspace, Model, Plan, PlanOptions,
    Stage, Workspace, WorkspaceOf,
};
use std::path::Path;

fn weights_dir() -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("weights")
}

fn read(name: &str) -> Vec<u8> {
    let p = weights_dir().join(name);
    std::fs::read(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

/// Raster and ego status of `weights/demo/NAME.bin`.
fn scene(name: &str) -> (Vec<u8>, EgoStatus) {
    let b = read(&format!("demo/{name}.bin"));
    let blob = Blob::parse(&b).unwrap();
    let raster = blob.tensor("raster").unwrap().bytes().to_vec();
    let ego: Vec<f32> = blob.tensor("ego").unwrap().f32().unwrap().iter().collect();
    (
        raster,
        EgoStatus::from_features(&ego.try_into().unwrap()).unwrap(),
    )
}

const ONE: PlanOptions = PlanOptions { ddim_steps: 1 };

fn is_stage_order(r: &Result<impl core::fmt::Debug, Error>) -> bool {
    matches!(r, Err(Error::StageOrder { .. }))
}

/// Runs a good tick on scene A, then `fail` (which must fail), then
/// asserts proposal and refine refuse to plan.
fn after_failure<A: ActElem>(
    m: &Model<'_>,
    ws: &mut WorkspaceOf<A>,
    what: &str,
    fail: impl FnOnce(&Model<'_>, &mut WorkspaceOf<A>) -> Result<(), Error>,
) {
    let (ra, ea) = scene("straight");
    perception(m, ws, &ra, &ea).unwrap();
    proposal(m, ws).unwrap();
    refine(m, ws, &ONE).unwrap();
    assert!(fail(m, ws).is_err(), "{what}: the failing call succeeded");
    let r = refine(m, ws, &ONE);
    assert!(
        is_stage_order(&r),
        "{what}: refine after the failure gave {r:?}"
    );
    let p = proposal(m, ws);
    assert!(
        matches!(
            p,
            Err(Error::StageOrder {
                missing: Stage::Perception
            })
        ),
        "{what}: proposal after the failure gave {p:?}"
    );
    let r = refine(m, ws, &ONE);
    assert!(
        is_stage_order(&r),
        "{what}: refine after proposal gave {r:?}"
    );
}

fn every_failure<A: ActElem>(m: &Model<'_>, ws: &mut WorkspaceOf<A>) {
    let (rb, eb) = scene("left_turn");
    let mut nan = eb;
    nan.velocity[0] = f32::NAN;
    after_failure(m, ws, "perception with a NaN ego", |m, ws| {
        perception(m, ws, &rb, &nan)
    });
    after_failure(m, ws, "perception with a short raster", |m, ws| {
        perception(m, ws, &rb[..100], &eb)
    });
    after_failure(m, ws, "plan with a short raster", |m, ws| {
        plan(m, ws, &rb[..100], &eb, &ONE).map(|_| ())
    });
    after_failure(m, ws, "plan with 0 steps", |m, ws| {
        plan(m, ws, &rb, &eb, &PlanOptions { ddim_steps: 0 }).map(|_| ())
    });
    after_failure(m, ws, "refine with 0 steps", |m, ws| {
        refine(m, ws, &PlanOptions { ddim_steps: 0 }).map(|_| ())
    });
    // After the failures, a successful perception plans the new scene,
    // exactly as a fresh plan does.
    let fresh: Plan = plan(m, ws, &rb, &eb, &ONE).unwrap();
    after_failure(m, ws, "perception with a NaN ego (again)", |m, ws| {
        perception(m, ws, &rb, &nan)
    });
    perception(m, ws, &rb, &eb).unwrap();
    proposal(m, ws).unwrap();
    assert_eq!(refine(m, ws, &ONE).unwrap(), fresh);
}

#[test]
fn no_stage_plans_after_a_failed_stage_f32() {
    let w = read("diffrefiner-f32.bin");
    let m = Model::from_bytes(&w).unwrap();
    every_failure(&m, &mut Box::new(Workspace::new()));
}

#[test]
fn no_stage_plans_after_a_failed_stage_int8() {
    let w = read("diffrefiner-int8.bin");
    let m = Model::from_bytes(&w).unwrap();
    every_failure(&m, &mut Box::new(Int8Workspace::new()));
}

#[test]
fn a_wrong_workspace_call_invalidates_the_workspace_too() {
    // An int8 workspace with scene A's outputs, then a float model's call
    // on it (WrongWorkspace): the int8 model must not plan from it.
    let (wi, wf) = (read("diffrefiner-int8.bin"), read("diffrefiner-f32.bin"));
    let (mi, mf) = (
        Model::from_bytes(&wi).unwrap(),
        Model::from_bytes(&wf).unwrap(),
    );
    let mut ws = Box::new(Int8Workspace::new());
    let (ra, ea) = scene("straight");
    after_failure(
        &mi,
        &mut ws,
        "perception with another model's path",
        |_, ws| perception(&mf, ws, &ra, &ea),
    );
    // Explicit invalidation (for callers with checks of their own).
    perception(&mi, &mut ws, &ra, &ea).unwrap();
    proposal(&mi, &mut ws).unwrap();
    ws.invalidate();
    assert!(is_stage_order(&refine(&mi, &mut ws, &ONE)));
}
