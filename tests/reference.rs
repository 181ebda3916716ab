//! The runtime against the committed float reference (`weights/reference.bin`,
//! written by `diffrefiner-train export` from `weights/diffrefiner-f32.bin`,
//! layout in docs/WEIGHT_FORMAT.md): every scene's proposals, refined
//! candidates and scores for each recorded DDIM step count, selected index,
//! F_bev, planning token, detections and seg argmax.

use diffrefiner::config::{
    AGENT_BOX_LEN, D_MODEL, EGO_STATUS_LEN, NUM_AGENT_CLASSES, NUM_AGENT_QUERIES, NUM_ANCHORS,
    RASTER_LEN, SEG_H, SEG_W, TRAJ_POSES,
};
use diffrefiner::format::{Blob, DType};
use diffrefiner::{perception, proposal, refine, EgoStatus, Model, PlanOptions, Workspace};
use std::path::Path;

/// `|a − b| ≤ REL · max(|b|, 1)` on every float output but poses.
const REL: f32 = 1e-4;
/// Poses: absolute (metres, radians).
const POSE_ABS: f32 = 1e-3;
/// Seg cells allowed to differ per scene: the reference has no logits to
/// tell a near-tie, and candle sums in another order than the runtime.
const SEG_TIES_PER_SCENE: usize = 2;

fn f32s(b: &Blob<'_>, name: &str, shape: &[usize]) -> Vec<f32> {
    let t = b.tensor(name).unwrap_or_else(|e| panic!("{name}: {e}"));
    t.shape_check(shape).unwrap();
    t.f32().unwrap().iter().collect()
}

fn i32s(b: &Blob<'_>, name: &str) -> Vec<i32> {
    b.tensor(name).unwrap().i32().unwrap().iter().collect()
}

fn close(what: &str, got: &[f32], want: &[f32], abs: Option<f32>, worst: &mut f32) {
    assert_eq!(got.len(), want.len(), "{what}");
    for (i, (&a, &b)) in got.iter().zip(want).enumerate() {
        let d = (a - b).abs();
        let ok = match abs {
            Some(t) => d <= t,
            None => d <= REL * b.abs().max(1.0),
        };
        assert!(ok, "{what}[{i}]: runtime {a} vs reference {b}");
        *worst = worst.max(d);
    }
}

#[test]
fn runtime_reproduces_the_committed_reference() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("weights");
    let (wpath, rpath) = (dir.join("diffrefiner-f32.bin"), dir.join("reference.bin"));
    assert!(
        wpath.exists() && rpath.exists(),
        "{} and {} are committed: both must exist",
        wpath.display(),
        rpath.display()
    );
    let wbytes = std::fs::read(&wpath).unwrap();
    let rbytes = std::fs::read(&rpath).unwrap();
    let model = Model::from_bytes(&wbytes).unwrap();
    assert_eq!(model.dtype(), DType::F32);
    let r = Blob::parse(&rbytes).unwrap();
    assert_eq!(i32s(&r, "meta.version"), [1]);
    assert_eq!(
        i32s(&r, "meta.weights_crc")[0] as u32,
        model.payload_crc(),
        "reference.bin was made from other weights"
    );
    let steps = i32s(&r, "meta.steps");
    let scenes = i32s(&r, "meta.scenes")[0] as usize;
    assert!(scenes > 0);
    let mut ws = Box::new(Workspace::new());
    let mut worst = 0f32;
    let mut seg_diff = 0;
    let mut ties = 0;
    for s in 0..scenes {
        let n = |field: &str| format!("scene{s:03}.{field}");
        let raster = r.tensor(&n("raster")).unwrap();
        raster.shape_check(&[2, 128, 128]).unwrap();
        assert_eq!(raster.bytes().len(), RASTER_LEN);
        let ego: [f32; EGO_STATUS_LEN] = f32s(&r, &n("ego"), &[EGO_STATUS_LEN]).try_into().unwrap();
        let ego = EgoStatus::from_features(&ego).unwrap();
        perception(&model, &mut ws, raster.bytes(), &ego).unwrap();
        proposal(&model, &mut ws).unwrap();

        close(
            &n("f_bev"),
            ws.f_bev().unwrap(),
            &f32s(&r, &n("f_bev"), &[D_MODEL, 16, 16]),
            None,
            &mut worst,
        );
        close(
            &n("planning_token"),
            ws.planning_token().unwrap(),
            &f32s(&r, &n("planning_token"), &[D_MODEL]),
            None,
            &mut worst,
        );
        let agents = ws.agents().unwrap();
        let boxes: Vec<f32> = agents.iter().flat_map(|a| a.box_values()).collect();
        let logits: Vec<f32> = agents.iter().flat_map(|a| a.logits).collect();
        let shape = [NUM_AGENT_QUERIES, AGENT_BOX_LEN];
        close(
            &n("agent_boxes"),
            &boxes,
            &f32s(&r, &n("agent_boxes"), &shape),
            None,
            &mut worst,
        );
        let shape = [NUM_AGENT_QUERIES, NUM_AGENT_CLASSES];
        close(
            &n("agent_logits"),
            &logits,
            &f32s(&r, &n("agent_logits"), &shape),
            None,
            &mut worst,
        );
        let seg = r.tensor(&n("seg_argmax")).unwrap();
        seg.shape_check(&[SEG_H, SEG_W]).unwrap();
        let differ = seg
            .bytes()
            .iter()
            .zip(ws.seg_argmax().unwrap())
            .filter(|(a, b)| a != b)
            .count();
        assert!(
            differ <= SEG_TIES_PER_SCENE,
            "scene {s}: {differ} seg cells differ"
        );
        seg_diff += differ;

        let (props, pscores) = ws.proposals().unwrap();
        let flat = |t: &[diffrefiner::Trajectory]| -> Vec<f32> {
            t.iter()
                .flat_map(|t| t.poses.iter().flat_map(|p| [p.x, p.y, p.heading]))
                .collect()
        };
        let cand_shape = [NUM_ANCHORS, TRAJ_POSES, 3];
        close(
            &n("proposals"),
            &flat(&props),
            &f32s(&r, &n("proposals"), &cand_shape),
            Some(POSE_ABS),
            &mut worst,
        );
        close(
            &n("proposal_scores"),
            &pscores,
            &f32s(&r, &n("proposal_scores"), &[NUM_ANCHORS]),
            None,
            &mut worst,
        );
        for &st in &steps {
            let p = refine(
                &model,
                &mut ws,
                &PlanOptions {
                    ddim_steps: st as usize,
                },
            )
            .unwrap();
            let want = f32s(&r, &n(&format!("refined_{st}")), &cand_shape);
            close(
                &n(&format!("refined_{st}")),
                &flat(&p.candidates),
                &want,
                Some(POSE_ABS),
                &mut worst,
            );
            let want = f32s(&r, &n(&format!("refined_scores_{st}")), &[NUM_ANCHORS]);
            close(
                &n(&format!("refined_scores_{st}")),
                &p.scores,
                &want,
                None,
                &mut worst,
            );
            let sel = i32s(&r, &n(&format!("selected_{st}")))[0] as usize;
            if p.selected != sel {
                // Only a tie within the tolerance may break the other way.
                let gap = (p.scores[p.selected] - p.scores[sel]).abs();
                assert!(
                    gap <= REL * p.scores[sel].abs().max(1.0),
                    "scene {s}, {st} steps: selected {} vs {sel}",
                    p.selected
                );
                ties += 1;
            }
        }
    }
    println!(
        "reference: {scenes} scenes, steps {steps:?}: max |Δ| {worst:.3e} (poses ≤ {POSE_ABS}, \
         else ≤ {REL} relative); seg cells differing {seg_diff}; selected flipped on ties {ties}"
    );
}
