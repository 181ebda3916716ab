//! The core runtime against the trainer (the independent expectation): a
//! random candle model is exported as a weight blob, the candle forward pass
//! (`LoadedModel::infer`) and the no_std runtime run on the same blob and
//! test scenes, and every output must agree — proposals, refined candidates
//! for 1, 2 and 5 DDIM steps, scores, selected index, F_bev, planning token,
//! detections, seg argmax. The same for the f16-weight path against a candle
//! model holding the f16-rounded weights. Plus determinism and every error
//! path of loading and planning.
//!
//! Agreement figures are printed (`--nocapture`).

use candle_core::{Device, Tensor};
use diffrefiner::config::{
    EGO_STATUS_LEN, NUM_ANCHORS, NUM_SEM_CLASSES, RASTER_LEN, SEG_H, SEG_W, TRAJ_POSES,
};
use diffrefiner::format::{f16, Blob, DType, FormatError};
use diffrefiner::{
    perception, plan, proposal, refine, Command, EgoStatus, Error, Model, Plan, PlanOptions, Stage,
    Workspace,
};
use diffrefiner_train::blob::BlobWriter;
use diffrefiner_train::export::{test_input, LoadedModel, ANCHORS_NAME};
use diffrefiner_train::model::{raster_tensor, RefineMode};
use diffrefiner_train::reference::SceneOutputs;
use diffrefiner_train::world::Split;
use std::collections::BTreeMap;

/// Test scenes (dataset seed 0, test split).
const SCENES: [u64; 6] = [0, 1, 2, 3, 7, 11];
const STEPS: [usize; 3] = [1, 2, 5];
/// Relative tolerance (absolute below 1): `|a − b| ≤ REL · max(|b|, 1)`.
const REL: f32 = 1e-4;
/// Absolute tolerance on poses (metres, radians).
const POSE_ABS: f32 = 1e-3;

fn workspace() -> Box<Workspace> {
    Box::new(Workspace::new())
}

/// Largest |a − b| and largest |a − b| / max(|b|, 1) per output name.
#[derive(Default)]
struct Agreement(BTreeMap<String, (f32, f32)>);

impl Agreement {
    fn check(&mut self, what: &str, got: &[f32], want: &[f32], abs_tol: Option<f32>) {
        assert_eq!(got.len(), want.len(), "{what}: lengths");
        let e = self.0.entry(what.to_string()).or_default();
        for (i, (&a, &b)) in got.iter().zip(want).enumerate() {
            let d = (a - b).abs();
            let rel = d / b.abs().max(1.0);
            assert!(d.is_finite(), "{what}[{i}]: {a} vs {b}");
            match abs_tol {
                Some(t) => assert!(d <= t, "{what}[{i}]: {a} vs {b} (|Δ| {d} > {t})"),
                None => assert!(rel <= REL, "{what}[{i}]: {a} vs {b} (rel {rel})"),
            }
            e.0 = e.0.max(d);
            e.1 = e.1.max(rel);
        }
    }

    fn print(&self, title: &str) {
        println!("{title}");
        println!("  {:<24} {:>12} {:>12}", "output", "max |Δ|", "max rel");
        for (k, (a, r)) in &self.0 {
            println!("  {k:<24} {a:>12.3e} {r:>12.3e}");
        }
    }
}

fn flat_plan(p: &Plan) -> (Vec<f32>, Vec<f32>) {
    let c = p
        .candidates
        .iter()
        .flat_map(|t| t.poses.iter().flat_map(|q| [q.x, q.y, q.heading]))
        .collect();
    (c, p.scores.to_vec())
}

/// Runtime outputs of one scene: per step count the plan, plus the stage outputs.
struct RuntimeOut {
    plans: Vec<Plan>,
    proposals: Vec<f32>,
    proposal_scores: Vec<f32>,
    f_bev: Vec<f32>,
    planning_token: Vec<f32>,
    seg: Vec<u8>,
    boxes: Vec<f32>,
    logits: Vec<f32>,
}

/// Perception and proposals once, then the refiner for each step count
/// (the staged API).
fn run_runtime(
    model: &Model,
    ws: &mut Workspace,
    raster: &[u8],
    ego: &[f32; EGO_STATUS_LEN],
) -> RuntimeOut {
    let ego = EgoStatus::from_features(ego).unwrap();
    perception(model, ws, raster, &ego).unwrap();
    proposal(model, ws).unwrap();
    let plans = STEPS
        .iter()
        .map(|&s| refine(model, ws, &PlanOptions { ddim_steps: s }).unwrap())
        .collect();
    let (props, pscores) = ws.proposals().unwrap();
    let agents = ws.agents().unwrap();
    RuntimeOut {
        plans,
        proposals: props
            .iter()
            .flat_map(|t| t.poses.iter().flat_map(|q| [q.x, q.y, q.heading]))
            .collect(),
        proposal_scores: pscores.to_vec(),
        f_bev: ws.f_bev().unwrap().to_vec(),
        planning_token: ws.planning_token().unwrap().to_vec(),
        seg: ws.seg_argmax().unwrap().to_vec(),
        boxes: agents.iter().flat_map(|a| a.box_values()).collect(),
        logits: agents.iter().flat_map(|a| a.logits).collect(),
    }
}

struct Inputs {
    rasters: Vec<Vec<u8>>,
    egos: Vec<[f32; EGO_STATUS_LEN]>,
}

fn inputs() -> Inputs {
    let mut rasters = Vec::new();
    let mut egos = Vec::new();
    for (k, &i) in SCENES.iter().enumerate() {
        let (_, r, mut e) = test_input(Split::Test, 0, i);
        // Set signal features on some scenes (replacing the scene's own):
        // red 25 m ahead, amber on the line, green at the 80 m clamp.
        let signal = [None, Some((8, 25.0)), Some((9, 0.0)), Some((10, 80.0))];
        if let Some(Some((slot, d))) = signal.get(k % 4) {
            e[8..11].fill(0.0);
            e[*slot] = 1.0;
            e[11] = *d;
        }
        rasters.push(r);
        egos.push(e);
    }
    Inputs { rasters, egos }
}

/// Candle seg logits [B][7·64·64] (for judging argmax near-ties).
fn seg_logits(m: &LoadedModel, inp: &Inputs) -> Vec<Vec<f32>> {
    let dev = Device::Cpu;
    let raster = raster_tensor(&inp.rasters.concat(), &dev).unwrap();
    let ego = Tensor::from_vec(inp.egos.concat(), (inp.egos.len(), EGO_STATUS_LEN), &dev).unwrap();
    let anchors = Tensor::from_vec(m.anchors.clone(), (NUM_ANCHORS, TRAJ_POSES, 2), &dev).unwrap();
    let o = m
        .net
        .forward(&raster, &ego, &anchors, &RefineMode::Sample { steps: 1 })
        .unwrap();
    let v: Vec<f32> = o.seg_logits.flatten_all().unwrap().to_vec1().unwrap();
    v.chunks(v.len() / inp.egos.len())
        .map(<[f32]>::to_vec)
        .collect()
}

/// Compares the runtime with candle on every scene; returns the runtime outputs.
fn compare(
    title: &str,
    candle: &LoadedModel,
    blob: &[u8],
    inp: &Inputs,
    dtype: DType,
) -> Vec<RuntimeOut> {
    let model = Model::from_bytes(blob).unwrap();
    assert_eq!(model.dtype(), dtype);
    assert_eq!(model.weights_bytes(), blob.len());
    let want: Vec<SceneOutputs> = candle
        .infer(&inp.rasters.concat(), &inp.egos, &STEPS)
        .unwrap();
    let seg = seg_logits(candle, inp);
    let mut ws = workspace();
    let mut agree = Agreement::default();
    let mut seg_ties = 0;
    let mut outs = Vec::new();
    for (s, ((raster, ego), w)) in inp.rasters.iter().zip(&inp.egos).zip(&want).enumerate() {
        let o = run_runtime(&model, &mut ws, raster, ego);
        agree.check("f_bev", &o.f_bev, &w.f_bev, None);
        agree.check("planning_token", &o.planning_token, &w.planning_token, None);
        agree.check("agent_boxes", &o.boxes, &w.agent_boxes, None);
        agree.check("agent_logits", &o.logits, &w.agent_logits, None);
        agree.check("proposals", &o.proposals, &w.proposals, Some(POSE_ABS));
        agree.check(
            "proposal_scores",
            &o.proposal_scores,
            &w.proposal_scores,
            None,
        );
        for (p, st) in o.plans.iter().zip(&w.steps) {
            assert_eq!(p.steps, st.steps);
            let (c, sc) = flat_plan(p);
            agree.check(
                &format!("refined_{}", st.steps),
                &c,
                &st.refined,
                Some(POSE_ABS),
            );
            agree.check(
                &format!("refined_scores_{}", st.steps),
                &sc,
                &st.refined_scores,
                None,
            );
            assert_eq!(
                p.selected, st.selected,
                "scene {s}, {} steps: selected (scores {:?} vs {:?})",
                st.steps, p.scores, st.refined_scores
            );
        }
        // Seg argmax: identical, except where candle's two best logits tie
        // within the tolerance (then either class is a correct argmax).
        let n = SEG_H * SEG_W;
        for (cell, (&a, &b)) in o.seg.iter().zip(&w.seg_argmax).enumerate() {
            if a != b {
                let l = |c: u8| seg[s][usize::from(c) * n + cell];
                let gap = (l(a) - l(b)).abs();
                assert!(
                    gap <= REL * l(b).abs().max(1.0),
                    "scene {s} cell {cell}: class {a} vs {b}, logit gap {gap}"
                );
                seg_ties += 1;
            }
        }
        assert!(o.seg.iter().all(|&c| usize::from(c) < NUM_SEM_CLASSES));
        outs.push(o);
    }
    agree.print(&format!(
        "{title}: {} scenes, steps {STEPS:?}; seg argmax cells differing on a logit tie: {seg_ties}",
        SCENES.len()
    ));
    outs
}

/// A fresh copy of `LoadedModel::random(seed)` with every weight rounded to f16.
fn rounded_to_f16(seed: u64) -> LoadedModel {
    let m = LoadedModel::random(seed).unwrap();
    for var in m.net.varmap().all_vars() {
        let v: Vec<f32> = var.flatten_all().unwrap().to_vec1().unwrap();
        let r: Vec<f32> = v.iter().map(|&x| f16::from_f32(x).to_f32()).collect();
        var.set(&Tensor::from_vec(r, var.dims(), &Device::Cpu).unwrap())
            .unwrap();
    }
    m
}

#[test]
fn f32_and_f16_paths_match_candle() {
    let inp = inputs();
    for seed in [3u64, 11] {
        let m = LoadedModel::random(seed).unwrap();
        let blob = m.to_blob().unwrap();
        let f32_out = compare(
            &format!("f32 weights, model seed {seed}"),
            &m,
            &blob,
            &inp,
            DType::F32,
        );

        let blob16 = m.to_blob_f16().unwrap();
        assert!(
            blob16.len() < blob.len() * 6 / 10,
            "f16 blob is about half the size"
        );
        let m16 = rounded_to_f16(seed);
        let f16_out = compare(
            &format!("f16 weights (candle on f16-rounded weights), model seed {seed}"),
            &m16,
            &blob16,
            &inp,
            DType::F16,
        );

        // How far the f16 path is from the f32 path (reported, not a bar).
        let mut d = Agreement::default();
        let mut same_sel = 0;
        let mut total = 0;
        let mut diff = |name: &str, a: &[f32], b: &[f32]| {
            let e = d.0.entry(name.to_string()).or_default();
            for (&x, &y) in a.iter().zip(b) {
                e.0 = e.0.max((x - y).abs());
                e.1 = e.1.max((x - y).abs() / y.abs().max(1.0));
            }
        };
        for (a, b) in f16_out.iter().zip(&f32_out) {
            diff("f_bev", &a.f_bev, &b.f_bev);
            diff("proposals", &a.proposals, &b.proposals);
            diff("proposal_scores", &a.proposal_scores, &b.proposal_scores);
            for (pa, pb) in a.plans.iter().zip(&b.plans) {
                let ((ca, sa), (cb, sb)) = (flat_plan(pa), flat_plan(pb));
                diff(&format!("refined_{}", pa.steps), &ca, &cb);
                diff(&format!("refined_scores_{}", pa.steps), &sa, &sb);
                same_sel += usize::from(pa.selected == pb.selected);
                total += 1;
            }
        }
        d.print(&format!(
            "f16 path vs f32 path, model seed {seed}: same selected index in {same_sel}/{total} plans"
        ));
    }
}

#[test]
fn plans_are_deterministic_and_stateless_across_scenes() {
    let m = LoadedModel::random(5).unwrap();
    let blob = m.to_blob().unwrap();
    let model = Model::from_bytes(&blob).unwrap();
    let inp = inputs();
    let ego = |i: usize| EgoStatus::from_features(&inp.egos[i]).unwrap();
    let opts = PlanOptions { ddim_steps: 2 };
    let mut ws = workspace();
    let a = plan(&model, &mut ws, &inp.rasters[0], &ego(0), &opts).unwrap();
    let b = plan(&model, &mut ws, &inp.rasters[1], &ego(1), &opts).unwrap();
    let again = plan(&model, &mut ws, &inp.rasters[0], &ego(0), &opts).unwrap();
    let fresh = plan(&model, &mut workspace(), &inp.rasters[0], &ego(0), &opts).unwrap();
    let bits = |p: &Plan| -> Vec<u32> {
        let (c, s) = flat_plan(p);
        c.iter().chain(&s).map(|v| v.to_bits()).collect()
    };
    assert_eq!(bits(&a), bits(&again));
    assert_eq!(bits(&a), bits(&fresh));
    assert_eq!(a.selected, again.selected);
    assert_ne!(bits(&a), bits(&b), "another scene gives another plan");
    assert_eq!(a.trajectory(), a.candidates[a.selected]);
    // The one-call plan equals the staged calls.
    perception(&model, &mut ws, &inp.rasters[0], &ego(0)).unwrap();
    proposal(&model, &mut ws).unwrap();
    assert_eq!(bits(&refine(&model, &mut ws, &opts).unwrap()), bits(&a));
}

/// Re-writes an F32 blob's tensors, editing some.
enum Edit {
    Keep,
    Drop,
    Shape(Vec<usize>),
    AsF16,
    AsI8,
}

fn rebuild(bytes: &[u8], fingerprint: Option<u64>, edit: impl Fn(&str) -> Edit) -> Vec<u8> {
    let blob = Blob::parse(bytes).unwrap();
    let mut w = match fingerprint {
        Some(f) => BlobWriter::with_fingerprint(f),
        None => BlobWriter::new(),
    };
    for t in blob.tensors() {
        let shape: Vec<usize> = t.shape().dims().iter().map(|&d| d as usize).collect();
        let v: Vec<f32> = t.f32().unwrap().iter().collect();
        match edit(t.name()) {
            Edit::Keep => w.add_f32(t.name(), &shape, &v).map(|_| ()),
            Edit::Drop => Ok(()),
            Edit::Shape(s) => {
                let n: usize = s.iter().product();
                w.add_f32(t.name(), &s, &vec![0.0; n]).map(|_| ())
            }
            Edit::AsF16 => w.add_f32_as_f16(t.name(), &shape, &v).map(|_| ()),
            Edit::AsI8 => w.add_i8(t.name(), &shape, &vec![0; v.len()]).map(|_| ()),
        }
        .unwrap();
    }
    w.finish()
}

#[test]
fn loading_errors_name_the_problem() {
    let m = LoadedModel::random(1).unwrap();
    let blob = m.to_blob().unwrap();
    assert!(Model::from_bytes(&blob).is_ok());

    // A corrupted payload byte: the CRC catches it.
    let mut bad = blob.clone();
    let at = bad.len() - 100;
    bad[at] ^= 0x40;
    assert!(matches!(
        Model::from_bytes(&bad),
        Err(Error::Format(FormatError::PayloadCrc { .. }))
    ));
    // Truncated.
    assert!(matches!(
        Model::from_bytes(&blob[..blob.len() - 16]),
        Err(Error::Format(FormatError::Truncated { .. }))
    ));
    // Another configuration's blob (same tensors, other fingerprint).
    let other = rebuild(&blob, Some(diffrefiner::config::FINGERPRINT ^ 1), |_| {
        Edit::Keep
    });
    assert!(matches!(
        Model::from_bytes(&other),
        Err(Error::Format(FormatError::FingerprintMismatch { .. }))
    ));
    // A missing tensor, deep in the refiner: named in the error.
    let name = "refiner.fgsim_agents.deform.weights.bias";
    let missing = rebuild(
        &blob,
        None,
        |n| if n == name { Edit::Drop } else { Edit::Keep },
    );
    match Model::from_bytes(&missing) {
        Err(Error::Format(FormatError::NotFound { name: n })) => assert_eq!(n.as_str(), name),
        r => panic!("expected NotFound, got {:?}", r.err()),
    }
    let missing = rebuild(&blob, None, |n| {
        if n == ANCHORS_NAME {
            Edit::Drop
        } else {
            Edit::Keep
        }
    });
    assert!(matches!(
        Model::from_bytes(&missing),
        Err(Error::Format(FormatError::NotFound { .. }))
    ));
    // A wrong shape: named, with both shapes.
    let name = "perception.decoder.layer1.cross_attn.attn.k.weight";
    let reshaped = rebuild(&blob, None, |n| {
        if n == name {
            Edit::Shape(vec![64, 63])
        } else {
            Edit::Keep
        }
    });
    match Model::from_bytes(&reshaped) {
        Err(Error::Format(FormatError::ShapeMismatch {
            name: n,
            expected,
            actual,
        })) => {
            assert_eq!(n.as_str(), name);
            assert_eq!(
                (expected.dims(), actual.dims()),
                (&[64u32, 64][..], &[64u32, 63][..])
            );
        }
        r => panic!("expected ShapeMismatch, got {:?}", r.err()),
    }
    // One F16 tensor in an F32 blob: the path is F32, so that tensor is wrong.
    let name = "proposal.ffn.norm.weight";
    let mixed = rebuild(&blob, None, |n| {
        if n == name {
            Edit::AsF16
        } else {
            Edit::Keep
        }
    });
    match Model::from_bytes(&mixed) {
        Err(Error::Format(FormatError::WrongDType {
            name: n,
            expected,
            actual,
        })) => {
            assert_eq!(
                (n.as_str(), expected, actual),
                (name, DType::F32, DType::F16)
            );
        }
        r => panic!("expected WrongDType, got {:?}", r.err()),
    }
    // An I8 first weight selects the int8 path, which then names the first
    // int8 tensor this float blob lacks (its activation scales).
    let i8_blob = rebuild(&blob, None, |n| {
        if n == "perception.encoder.conv1.weight" {
            Edit::AsI8
        } else {
            Edit::Keep
        }
    });
    match Model::from_bytes(&i8_blob).err() {
        Some(Error::Format(diffrefiner::format::FormatError::NotFound { name })) => {
            assert!(name.as_str().starts_with("act."), "{name}")
        }
        r => panic!("expected a missing activation scale, got {r:?}"),
    }
    // F16 weights with F16 anchors also load (anchors may be either).
    let all16 = rebuild(&blob, None, |_| Edit::AsF16);
    assert_eq!(Model::from_bytes(&all16).unwrap().dtype(), DType::F16);
    assert!(Model::from_bytes(&[]).is_err());
}

#[test]
fn bad_inputs_are_errors() {
    let m = LoadedModel::random(2).unwrap();
    let blob = m.to_blob().unwrap();
    let model = Model::from_bytes(&blob).unwrap();
    let (_, raster, ego) = test_input(Split::Test, 0, 0);
    let ego = EgoStatus::from_features(&ego).unwrap();
    let mut ws = workspace();
    let opts = PlanOptions::default();
    assert_eq!(opts.ddim_steps, 1);

    // Stages out of order.
    assert_eq!(
        proposal(&model, &mut ws).err(),
        Some(Error::StageOrder {
            missing: Stage::Perception
        })
    );
    assert_eq!(
        refine(&model, &mut ws, &opts).err(),
        Some(Error::StageOrder {
            missing: Stage::Proposal
        })
    );
    assert!(ws.seg_argmax().is_none() && ws.agents().is_none() && ws.proposals().is_none());

    assert_eq!(
        plan(&model, &mut ws, &raster[1..], &ego, &opts).err(),
        Some(Error::RasterLength {
            len: RASTER_LEN - 1,
            expected: RASTER_LEN
        })
    );
    assert!(plan(&model, &mut ws, &[], &ego, &opts).is_err());
    for steps in [0, 6, usize::MAX] {
        assert_eq!(
            plan(
                &model,
                &mut ws,
                &raster,
                &ego,
                &PlanOptions { ddim_steps: steps }
            )
            .err(),
            Some(Error::Steps { steps })
        );
    }
    let nan = EgoStatus {
        velocity: [f32::NAN, 0.0],
        ..ego
    };
    assert_eq!(
        plan(&model, &mut ws, &raster, &nan, &opts).err(),
        Some(Error::Ego(diffrefiner::TypeError::NonFinite))
    );
    let fast = EgoStatus {
        velocity: [100.0, 0.0],
        command: Command::Left,
        ..ego
    };
    assert_eq!(
        plan(&model, &mut ws, &raster, &fast, &opts).err(),
        Some(Error::Ego(diffrefiner::TypeError::OutOfRange))
    );
    // Nothing ran, so nothing is reported.
    assert!(!ws.has_perception());

    // Perception of one model is not refined by another.
    let p = plan(&model, &mut ws, &raster, &ego, &opts).unwrap();
    assert!(p.scores.iter().all(|s| s.is_finite()));
    let other_blob = LoadedModel::random(4).unwrap().to_blob().unwrap();
    let other = Model::from_bytes(&other_blob).unwrap();
    assert_eq!(
        refine(&other, &mut ws, &opts).err(),
        Some(Error::StageOrder {
            missing: Stage::Proposal
        })
    );
    assert_eq!(
        proposal(&other, &mut ws).err(),
        Some(Error::StageOrder {
            missing: Stage::Perception
        })
    );
    // Any failed stage, a refinement with steps out of range included,
    // forgets the stage outputs: no stale plan after an error.
    assert!(refine(&model, &mut ws, &PlanOptions { ddim_steps: 0 }).is_err());
    assert!(!ws.has_perception());
    assert!(refine(&model, &mut ws, &opts).is_err());
    assert!(plan(&model, &mut ws, &raster, &ego, &opts).is_ok());
    assert!(perception(&model, &mut ws, &raster[..10], &ego).is_err());
    assert!(!ws.has_perception(), "a failed perception keeps nothing");
    assert!(refine(&model, &mut ws, &opts).is_err());
    assert!(plan(&model, &mut ws, &raster, &ego, &opts).is_ok());
    ws.clear();
    assert!(refine(&model, &mut ws, &opts).is_err());
}

/// Writes a random-model f32 and f16 blob and a scene input blob for
/// `tools/examples/plan.rs` into `$DIFFREFINER_EXAMPLE_DIR` (default: a temp dir),
/// until main commits trained weights and demo inputs:
/// `cargo test -p diffrefiner-train --test runtime write_example_inputs -- --ignored --nocapture`.
#[test]
#[ignore]
fn write_example_inputs() {
    let dir = std::env::var_os("DIFFREFINER_EXAMPLE_DIR")
        .map(std::path::PathBuf::from)
        .unwrap_or_else(|| std::env::temp_dir().join("diffrefiner-example"));
    std::fs::create_dir_all(&dir).unwrap();
    let m = LoadedModel::random(0).unwrap();
    std::fs::write(dir.join("random-f32.bin"), m.to_blob().unwrap()).unwrap();
    std::fs::write(dir.join("random-f16.bin"), m.to_blob_f16().unwrap()).unwrap();
    // Scene 2 of the test split is the `straight` demo scene.
    let (_, raster, ego) = test_input(Split::Test, 0, 2);
    let mut w = BlobWriter::new();
    let bytes: Vec<i8> = raster.iter().map(|&b| b as i8).collect();
    w.add_i8("raster", &[2, 128, 128], &bytes).unwrap();
    w.add_f32("ego", &[EGO_STATUS_LEN], &ego).unwrap();
    std::fs::write(dir.join("straight.bin"), w.finish()).unwrap();
    println!("wrote {}", dir.display());
}

/// The whole plan (all 5 DDIM steps) runs on a small thread stack: no large
/// arrays live on the stack, everything is in the workspace. The size can be
/// overridden (`DIFFREFINER_STACK=bytes`) to measure the smallest that works.
#[test]
fn plan_runs_on_a_small_stack() {
    let stack: usize = std::env::var("DIFFREFINER_STACK")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(64 * 1024);
    let blob = LoadedModel::random(6).unwrap().to_blob().unwrap();
    let (_, raster, ego) = test_input(Split::Test, 0, 1);
    let ego = EgoStatus::from_features(&ego).unwrap();
    // Built on this thread; the small thread only borrows them.
    let mut ws = workspace();
    let model = Model::from_bytes(&blob).unwrap();
    let opts = PlanOptions { ddim_steps: 5 };
    let p = std::thread::scope(|s| {
        std::thread::Builder::new()
            .stack_size(stack)
            .spawn_scoped(s, || plan(&model, &mut ws, &raster, &ego, &opts))
            .unwrap()
            .join()
            .unwrap()
    })
    .unwrap();
    assert!(p.scores.iter().all(|v| v.is_finite()));
    println!("plan with 5 DDIM steps ran on a {stack}-byte thread stack");
}
