//! `diffrefiner-train eval`: scores the float model's stages and the
//! constant-velocity baseline with the NAVSIM-style scorer on the same
//! held-out scenes (`docs/RESULTS.md`, "Evaluation").
//!
//! Variants (each plans on the scene and on its `next_frame`, for EC):
//! - `cv`: [`planners::cv`], constant velocity along the current heading.
//! - `anchor`: the raw anchor of the proposal decoder's highest-scoring query
//!   (argmax of the proposal scores, first on ties), i.e. the anchor *before*
//!   its offset; headings from [`anchor_plan`].
//! - `proposal`: the highest-scoring proposal (anchor + offset, with its
//!   predicted headings), the proposal decoder alone.
//! - `refined_S`: the refiner's selected candidate (argmax of the refined
//!   scores) after S = 1, 2, 5 DDIM steps.
//! - `refined_1_safe`: `refined_1` through the runtime safety filter
//!   ([`diffrefiner::safety`]) with the same forward's semantic map and
//!   detections: the best candidate it does not reject, else braking
//!   (`selected` null).
//! - `int8_refined_1` (with an int8 blob): `refined_1` planned by the core
//!   crate's int8 path on the same rasters; `int8_refined_1_safe` that plan
//!   through the safety filter with the int8 path's own perception.

use crate::export::{FrameInput, LoadedModel, BATCH};
use crate::fmath::DetMath;
use crate::reference::{SceneOutputs, REFERENCE_STEPS};
use crate::scorer::report::{progress_bar, Report, Scored};
use crate::scorer::{planners, score_plan, score_scene, Metrics};
use crate::world::{self, Scene, Split};
use anyhow::ensure;
use diffrefiner::config::{EGO_STATUS_LEN, RASTER_LEN, TRAJ_POSES};
use diffrefiner::{Pose, Trajectory};
use rayon::prelude::*;
use std::path::PathBuf;

/// Variant names, in report order.
pub const VARIANTS: [&str; 7] = [
    "cv",
    "anchor",
    "proposal",
    "refined_1",
    "refined_2",
    "refined_5",
    "refined_1_safe",
];

/// The int8 variants, reported after `VARIANTS` when an int8 blob is given.
pub const INT8_VARIANTS: [&str; 2] = ["int8_refined_1", "int8_refined_1_safe"];

/// Sensor seed of a generated scene's `next_frame` (the dataset renders
/// only the current frame; the next frame gets its own noise,
/// `world::gen::next_frame_seed` of the scene's `world::gen::sensor_seed`).
pub fn next_frame_sensor_seed(split: Split, seed: u64, index: u64) -> u64 {
    world::gen::next_frame_seed(world::gen::sensor_seed(split, seed, index))
}

/// Anchor `k` of `anchors` [20, 8, 2] as a plan. Each pose's heading is the
/// direction of motion from the previous pose (the origin for the first);
/// where the anchor moves less than 1 cm in a step the previous heading is
/// kept (0 at the start), so a standing anchor keeps heading 0.
pub fn anchor_plan(anchors: &[f32], k: usize) -> Trajectory {
    let mut poses = [Pose::default(); TRAJ_POSES];
    let (mut px, mut py, mut heading) = (0f32, 0f32, 0f32);
    for (j, p) in poses.iter_mut().enumerate() {
        let at = (k * TRAJ_POSES + j) * 2;
        let (x, y) = (anchors[at], anchors[at + 1]);
        if crate::geom::dist([px, py], [x, y]) >= 0.01 {
            heading = (y - py).datan2(x - px);
        }
        *p = Pose { x, y, heading };
        (px, py) = (x, y);
    }
    Trajectory { poses }
}

fn argmax(v: &[f32]) -> usize {
    v.iter()
        .enumerate()
        .fold(0, |best, (i, x)| if *x > v[best] { i } else { best })
}

/// A variant's plan and the candidate it selected (`None`: braking).
pub type Selected = (Trajectory, Option<usize>);

/// The plans of the model variants (`VARIANTS[1..]`) from one frame's
/// outputs, each with the index of the candidate it selected; `speed` is
/// the frame's forward ego speed (the safety filter's braking).
pub fn model_plans(anchors: &[f32], o: &SceneOutputs, speed: f32) -> anyhow::Result<Vec<Selected>> {
    let q = argmax(&o.proposal_scores);
    let mut plans = vec![
        (anchor_plan(anchors, q), Some(q)),
        (crate::export::candidate(&o.proposals, q), Some(q)),
    ];
    for s in REFERENCE_STEPS {
        let st = o
            .step(s)
            .ok_or_else(|| anyhow::anyhow!("no outputs for {s} DDIM steps"))?;
        plans.push((
            crate::export::candidate(&st.refined, st.selected),
            Some(st.selected),
        ));
    }
    plans.push(safe_plan(o, speed)?);
    Ok(plans)
}

/// `refined_1` of `o` through the safety filter, with `o`'s semantic map
/// and detections.
fn safe_plan(o: &SceneOutputs, speed: f32) -> anyhow::Result<Selected> {
    use diffrefiner::config::{AGENT_BOX_LEN, NUM_AGENT_CLASSES, NUM_ANCHORS, SEG_H, SEG_W};
    let st = o
        .step(1)
        .ok_or_else(|| anyhow::anyhow!("no outputs for 1 DDIM step"))?;
    let mut plan = diffrefiner::Plan {
        candidates: [Trajectory::default(); NUM_ANCHORS],
        scores: [0.0; NUM_ANCHORS],
        selected: st.selected,
        steps: 1,
    };
    for (i, (c, s)) in plan
        .candidates
        .iter_mut()
        .zip(plan.scores.iter_mut())
        .enumerate()
    {
        *c = crate::export::candidate(&st.refined, i);
        *s = *st
            .refined_scores
            .get(i)
            .ok_or_else(|| anyhow::anyhow!("{} refined scores", st.refined_scores.len()))?;
    }
    let seg: &[u8; SEG_H * SEG_W] = o.seg_argmax.as_slice().try_into()?;
    let mut agents = [diffrefiner::Agent::default(); diffrefiner::config::NUM_AGENT_QUERIES];
    let boxes = o.agent_boxes.chunks_exact(AGENT_BOX_LEN);
    let logits = o.agent_logits.chunks_exact(NUM_AGENT_CLASSES);
    ensure!(
        boxes.len() == agents.len() && logits.len() == agents.len(),
        "agent outputs do not match the agent queries"
    );
    for ((a, b), l) in agents.iter_mut().zip(boxes).zip(logits) {
        let logits: [f32; NUM_AGENT_CLASSES] = l.try_into()?;
        *a = diffrefiner::Agent {
            x: b[0],
            y: b[1],
            heading: b[2],
            length: b[3],
            width: b[4],
            speed: b[5],
            class: diffrefiner::AgentClass::from_index(argmax(&logits))
                .map_err(|e| anyhow::anyhow!("{e:?}"))?,
            logits,
        };
    }
    Ok(filtered(&plan, seg, &agents, speed))
}

/// The safety filter's trajectory for `plan` and its candidate index.
fn filtered(
    plan: &diffrefiner::Plan,
    seg: &[u8; diffrefiner::config::SEG_H * diffrefiner::config::SEG_W],
    agents: &[diffrefiner::Agent; diffrefiner::config::NUM_AGENT_QUERIES],
    speed: f32,
) -> Selected {
    use diffrefiner::safety::{filter, Choice};
    let v = filter(plan, seg, agents);
    let index = match v.choice {
        Choice::Candidate(i) => Some(i),
        Choice::Brake => None,
    };
    (v.trajectory(plan, speed), index)
}

/// Where eval's scenes come from.
#[derive(Debug, Clone)]
pub enum SceneSource {
    /// Scenes `0..count` of a generated split, with the dataset's sensor seeds.
    Generated { split: Split, seed: u64, count: u64 },
    /// JSON scene files, rendered with `sensor_seed` or else each scene's
    /// own (`world::gen::scene_sensor_seed`).
    Files {
        files: Vec<PathBuf>,
        sensor_seed: Option<u64>,
    },
}

impl SceneSource {
    fn len(&self) -> u64 {
        match self {
            SceneSource::Generated { count, .. } => *count,
            SceneSource::Files { files, .. } => files.len() as u64,
        }
    }

    /// Scene `i` with its model inputs (current frame, and next frame if any).
    fn prepare(&self, i: u64) -> anyhow::Result<Prepared> {
        let (scene, seed) = match self {
            SceneSource::Generated { split, seed, .. } => (
                world::generate(*split, *seed, i),
                world::gen::sensor_seed(*split, *seed, i),
            ),
            SceneSource::Files { files, sensor_seed } => {
                let f = files
                    .get(i as usize)
                    .ok_or_else(|| anyhow::anyhow!("no scene file {i}"))?;
                let scene = crate::scene_json::read_scene(f)?;
                let seed = sensor_seed.unwrap_or_else(|| world::gen::scene_sensor_seed(&scene));
                (scene, seed)
            }
        };
        let frames = crate::export::frame_inputs(&scene, seed);
        Ok(Prepared { scene, frames })
    }
}

/// A scene with the variant plans (and selected indices) on it and on its next frame.
type Planned<'a> = (&'a Scene, Vec<Selected>, Option<Vec<Selected>>);

/// One scene with its model inputs (current frame, and next frame if any).
struct Prepared {
    scene: Scene,
    frames: Vec<FrameInput>,
}

/// Per-scene metrics of every variant (outer index = `VARIANTS`), for scenes
/// `0..count` of `split`. The model runs `BATCH` scenes (and their next
/// frames) per forward.
pub fn evaluate(
    model: &LoadedModel,
    split: Split,
    seed: u64,
    count: u64,
    progress: bool,
) -> anyhow::Result<Vec<Vec<Metrics>>> {
    let r = evaluate_scenes(
        model,
        None,
        &SceneSource::Generated { split, seed, count },
        progress,
    )?;
    Ok((0..r.variants.len()).map(|v| r.metrics(v, None)).collect())
}

/// The selected trajectory of the core crate's int8 path (1 DDIM step) and
/// its index, then the same plan through the safety filter.
fn int8_plan(
    m: &diffrefiner::Model<'_>,
    raster: &[u8],
    ego: &[f32; EGO_STATUS_LEN],
) -> anyhow::Result<[Selected; 2]> {
    let ego = diffrefiner::EgoStatus::from_features(ego).map_err(|e| anyhow::anyhow!("{e:?}"))?;
    let mut ws = Box::new(diffrefiner::Int8Workspace::new());
    let p = diffrefiner::plan(
        m,
        &mut ws,
        raster,
        &ego,
        &diffrefiner::PlanOptions { ddim_steps: 1 },
    )
    .map_err(|e| anyhow::anyhow!("int8 plan: {e}"))?;
    let seg = ws
        .seg_argmax()
        .ok_or_else(|| anyhow::anyhow!("int8 plan kept no perception"))?;
    let agents = ws
        .agents()
        .ok_or_else(|| anyhow::anyhow!("int8 plan kept no perception"))?;
    Ok([
        (p.trajectory(), Some(p.selected)),
        filtered(&p, seg, &agents, ego.velocity[0]),
    ])
}

/// Every variant on every scene of `source` ([`INT8_VARIANTS`] last when
/// `int8` holds an int8 blob): the scenes in order, with name, stratum,
/// metrics and selected index.
pub fn evaluate_scenes(
    model: &LoadedModel,
    int8: Option<&[u8]>,
    source: &SceneSource,
    progress: bool,
) -> anyhow::Result<Report> {
    let int8 = int8
        .map(diffrefiner::Model::from_bytes)
        .transpose()
        .map_err(|e| anyhow::anyhow!("int8 blob: {e}"))?;
    ensure!(
        int8.as_ref().is_none_or(|m| m.is_int8()),
        "--int8 is not an int8 blob"
    );
    if let SceneSource::Generated { split, .. } = source {
        ensure!(*split != Split::Train, "eval never scores train scenes");
    }
    let mut names: Vec<String> = VARIANTS.iter().map(|v| v.to_string()).collect();
    if int8.is_some() {
        names.extend(INT8_VARIANTS.iter().map(|v| v.to_string()));
    }
    let mut report = Report::new(names);
    let count = source.len();
    let pb = if progress {
        progress_bar(count, "evaluating")
    } else {
        indicatif::ProgressBar::hidden()
    };
    let mut start = 0u64;
    while start < count {
        let end = (start + BATCH as u64).min(count);
        let prepared: Vec<Prepared> = (start..end)
            .into_par_iter()
            .map(|i| source.prepare(i))
            .collect::<anyhow::Result<_>>()?;
        let frames: Vec<&FrameInput> = prepared.iter().flat_map(|p| p.frames.iter()).collect();
        let mut rasters = Vec::with_capacity(frames.len() * RASTER_LEN);
        for f in &frames {
            rasters.extend_from_slice(&f.0);
        }
        let egos: Vec<[f32; EGO_STATUS_LEN]> = frames.iter().map(|f| f.1).collect();
        let outs = model.infer(&rasters, &egos, &REFERENCE_STEPS)?;
        // Plans per frame, then frames regrouped per scene.
        let mut plans = outs
            .iter()
            .zip(&egos)
            .map(|(o, e)| model_plans(&model.anchors, o, e[0]))
            .collect::<anyhow::Result<Vec<_>>>()?;
        if let Some(m) = &int8 {
            let q: Vec<[Selected; 2]> = frames
                .par_iter()
                .map(|f| int8_plan(m, &f.0, &f.1))
                .collect::<anyhow::Result<_>>()?;
            for (p, t) in plans.iter_mut().zip(q) {
                p.extend(t);
            }
        }
        let mut plans = plans.into_iter();
        let grouped: Vec<Planned> = prepared
            .iter()
            .map(|p| {
                let cur = plans.next().unwrap_or_default();
                let next = if p.frames.len() > 1 {
                    plans.next()
                } else {
                    None
                };
                (&p.scene, cur, next)
            })
            .collect();
        let scored: Vec<Vec<Scored>> = grouped
            .par_iter()
            .map(|(scene, cur, next)| {
                let mut m = vec![Scored {
                    metrics: score_scene(scene, &mut planners::cv),
                    selected: None,
                }];
                for (v, (plan, selected)) in cur.iter().enumerate() {
                    m.push(Scored {
                        metrics: score_plan(scene, plan, next.as_ref().map(|n| &n[v].0)),
                        selected: *selected,
                    });
                }
                m
            })
            .collect();
        for (p, m) in prepared.iter().zip(scored) {
            report.push(&p.scene, m)?;
        }
        pb.inc(end - start);
        start = end;
    }
    pb.finish_and_clear();
    Ok(report)
}

/// `{"variants": {NAME: Summary}, "strata": {STRATUM: {"variants": ...}},
/// "signal_scenes": {"variants": ...}}`.
pub fn to_json(r: &Report) -> anyhow::Result<serde_json::Value> {
    Ok(serde_json::json!({
        "variants": r.variants_json(None)?,
        "strata": r.strata_json(|s| Ok(serde_json::json!({ "variants": r.variants_json(Some(s))? })))?,
        "signal_scenes": { "variants": r.signal_variants_json()? },
    }))
}

#[derive(clap::Args, Debug)]
pub struct EvalArgs {
    /// Float weight blob written by `export`.
    #[arg(long, conflicts_with = "checkpoint")]
    pub weights: Option<PathBuf>,
    /// Safetensors training checkpoint (parameters + `anchors`).
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// Initialisation seed of the random network used when neither
    /// --weights nor --checkpoint is given.
    #[arg(long, default_value_t = 0)]
    pub init_seed: u64,
    /// Split to score on (never train).
    #[arg(long, value_enum, default_value = "test")]
    pub split: Split,
    /// Number of scenes.
    #[arg(long, default_value_t = 100)]
    pub count: u64,
    /// Dataset seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Evaluate these JSON scene files (or every `*.json` in a directory,
    /// in name order) instead of a generated split. Repeatable.
    #[arg(long = "scene", value_name = "FILE_OR_DIR", conflicts_with_all = ["split", "count", "seed"])]
    pub scenes: Vec<PathBuf>,
    /// Sensor seed of the --scene rasters (default: each scene's own,
    /// `world::gen::scene_sensor_seed`, as `input` writes them).
    #[arg(long, requires = "scenes")]
    pub sensor_seed: Option<u64>,
    /// Print one JSON object.
    #[arg(long)]
    pub json: bool,
    /// Write one JSON line per scene here (name, stratum, every variant's
    /// metrics and selected index).
    #[arg(long, value_name = "OUT.jsonl")]
    pub per_scene: Option<PathBuf>,
    /// Int8 blob for the `int8_refined_1` variant (default:
    /// `diffrefiner-int8.bin` next to --weights, when it exists).
    #[arg(long)]
    pub int8: Option<PathBuf>,
}

pub fn run(args: &EvalArgs) -> anyhow::Result<()> {
    let model = match (&args.weights, &args.checkpoint) {
        (Some(w), _) => LoadedModel::from_blob_file(w)?,
        (None, Some(c)) => LoadedModel::from_checkpoint(c)?,
        (None, None) => {
            eprintln!(
                "note: no --weights/--checkpoint, evaluating a random network (init seed {}) with synthetic anchors",
                args.init_seed
            );
            LoadedModel::random(args.init_seed)?
        }
    };
    let int8_path = args.int8.clone().or_else(|| {
        let p = args
            .weights
            .as_ref()?
            .with_file_name("diffrefiner-int8.bin");
        p.exists().then_some(p)
    });
    let int8 = int8_path
        .as_ref()
        .map(|p| std::fs::read(p).map_err(|e| anyhow::anyhow!("reading {}: {e}", p.display())))
        .transpose()?;
    let source = if args.scenes.is_empty() {
        SceneSource::Generated {
            split: args.split,
            seed: args.seed,
            count: args.count,
        }
    } else {
        SceneSource::Files {
            files: crate::scene_json::json_files(&args.scenes)?,
            sensor_seed: args.sensor_seed,
        }
    };
    let report = evaluate_scenes(&model, int8.as_deref(), &source, true)?;
    if let Some(p) = &args.per_scene {
        report.write_per_scene(p)?;
    }
    if args.json {
        println!("{}", serde_json::to_string(&to_json(&report)?)?);
        return Ok(());
    }
    match &source {
        SceneSource::Generated { split, seed, count } => {
            println!("{} split, seed {seed}, {count} scenes", split.as_str())
        }
        SceneSource::Files { files, .. } => println!("{} scene files", files.len()),
    }
    report.print_tables();
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::export::ego_features;
    use crate::scorer::score_planner;

    #[test]
    fn eval_scores_every_variant_on_the_same_scenes() {
        let model = LoadedModel::random(5).unwrap();
        // 18 scenes: more than one batch.
        let report = evaluate_scenes(
            &model,
            None,
            &SceneSource::Generated {
                split: Split::Test,
                seed: 2,
                count: 18,
            },
            false,
        )
        .unwrap();
        let per: Vec<Vec<Metrics>> = (0..6).map(|v| report.metrics(v, None)).collect();
        let s = report.summaries(None);
        let names: Vec<&str> = s.iter().map(|x| x.0).collect();
        assert_eq!(names, VARIANTS);
        for (n, v) in &s {
            assert_eq!(v.scenes, 18, "{n}");
            for x in v.mean.values() {
                assert!((0.0..=1.0).contains(&x), "{n}: {v:?}");
            }
        }
        // cv is exactly the scorer's own baseline on these scenes.
        let scenes: Vec<Scene> = (0..18)
            .map(|i| world::generate(Split::Test, 2, i))
            .collect();
        assert_eq!(s[0].1, score_planner(&scenes, &mut planners::cv));
        // The anchor variant scores the anchor the proposal scores pick:
        // recompute one scene by hand.
        let (scene, raster, ego) = crate::export::test_input(Split::Test, 2, 4);
        let next = scene.next_frame.as_deref().unwrap();
        let nr = crate::sensor::render_raster(next, next_frame_sensor_seed(Split::Test, 2, 4));
        let o = model
            .infer(&[raster, nr].concat(), &[ego, ego_features(next)], &[1])
            .unwrap();
        let pick = |o: &SceneOutputs| anchor_plan(&model.anchors, argmax(&o.proposal_scores));
        let m = score_plan(&scene, &pick(&o[0]), Some(&pick(&o[1])));
        assert_eq!(per[1][4], m);
        assert_eq!(
            report.rows[4].results[1].selected,
            Some(argmax(&o[0].proposal_scores))
        );
        assert_eq!(report.rows[4].name, scene.name);
        let json = to_json(&report).unwrap();
        let obj = json["variants"].as_object().unwrap();
        assert_eq!(obj.len(), VARIANTS.len());
        assert_eq!(obj["refined_5"]["scenes"], 18);
        assert!(evaluate(&model, Split::Train, 0, 1, false).is_err());
    }

    #[test]
    fn anchor_headings_follow_the_motion() {
        // Anchor 0: straight ahead; anchor 1: a quarter circle left; anchor 2: standing.
        let mut a = vec![0f32; 20 * TRAJ_POSES * 2];
        for j in 0..TRAJ_POSES {
            let t = (j + 1) as f32;
            a[j * 2] = 2.0 * t;
            let th = t * core::f32::consts::FRAC_PI_2 / TRAJ_POSES as f32;
            a[(TRAJ_POSES + j) * 2] = 10.0 * th.dsin();
            a[(TRAJ_POSES + j) * 2 + 1] = 10.0 * (1.0 - th.dcos());
        }
        let s = anchor_plan(&a, 0);
        assert!(s.poses.iter().all(|p| p.heading == 0.0 && p.y == 0.0));
        assert_eq!(s.poses[7].x, 16.0);
        let c = anchor_plan(&a, 1);
        // A chord's direction is the tangent at the arc's mid-angle.
        for (j, p) in c.poses.iter().enumerate() {
            let mid = (j as f32 + 0.5) * core::f32::consts::FRAC_PI_2 / TRAJ_POSES as f32;
            assert!(
                (p.heading - mid).abs() < 1e-4,
                "{j}: {} vs {mid}",
                p.heading
            );
        }
        assert!(anchor_plan(&a, 2).poses.iter().all(|p| p.heading == 0.0));
    }
}
