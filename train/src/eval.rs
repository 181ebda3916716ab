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
//! - `int8_refined_1` (with an int8 blob): `refined_1` planned by the core
//!   crate's int8 path on the same rasters.

use crate::export::{ego_features, LoadedModel, BATCH};
use crate::fmath::DetMath;
use crate::reference::{SceneOutputs, REFERENCE_STEPS};
use crate::scorer::{planners, score_plan, score_scene, Metrics, Summary, METRIC_NAMES};
use crate::world::{self, Scene, Split};
use anyhow::ensure;
use diffrefiner::config::{EGO_STATUS_LEN, RASTER_LEN, TRAJ_POSES};
use diffrefiner::{Pose, Trajectory};
use indicatif::{ProgressBar, ProgressStyle};
use rayon::prelude::*;
use std::path::PathBuf;

/// Variant names, in report order.
pub const VARIANTS: [&str; 6] = [
    "cv",
    "anchor",
    "proposal",
    "refined_1",
    "refined_2",
    "refined_5",
];

/// The int8 variant, reported after `VARIANTS` when an int8 blob is given.
pub const INT8_VARIANT: &str = "int8_refined_1";

/// Sensor seed of a scene's `next_frame` (the dataset renders only the
/// current frame; the next frame gets its own noise, derived from the
/// scene's `world::gen::sensor_seed`).
pub fn next_frame_sensor_seed(split: Split, seed: u64, index: u64) -> u64 {
    world::splitmix64(world::gen::sensor_seed(split, seed, index) ^ 0x4E58_7446_7261_6D65)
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

/// The plans of the model variants (`VARIANTS[1..]`) from one frame's outputs.
pub fn model_plans(anchors: &[f32], o: &SceneOutputs) -> anyhow::Result<Vec<Trajectory>> {
    let q = argmax(&o.proposal_scores);
    let mut plans = vec![
        anchor_plan(anchors, q),
        crate::export::candidate(&o.proposals, q),
    ];
    for s in REFERENCE_STEPS {
        let st = o
            .step(s)
            .ok_or_else(|| anyhow::anyhow!("no outputs for {s} DDIM steps"))?;
        plans.push(crate::export::candidate(&st.refined, st.selected));
    }
    Ok(plans)
}

/// A scene with the variant plans on it and on its next frame.
type Planned<'a> = (&'a Scene, Vec<Trajectory>, Option<Vec<Trajectory>>);

/// One scene with its model inputs (current frame, and next frame if any).
struct Prepared {
    scene: Scene,
    frames: Vec<(Vec<u8>, [f32; EGO_STATUS_LEN])>,
}

fn prepare(split: Split, seed: u64, index: u64) -> Prepared {
    let (scene, raster, ego) = crate::export::test_input(split, seed, index);
    let mut frames = vec![(raster, ego)];
    if let Some(next) = &scene.next_frame {
        let r = crate::sensor::render_raster(next, next_frame_sensor_seed(split, seed, index));
        frames.push((r, ego_features(next)));
    }
    Prepared { scene, frames }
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
    evaluate_with(model, None, split, seed, count, progress)
}

/// The selected trajectory of the core crate's int8 path (1 DDIM step).
fn int8_plan(
    m: &diffrefiner::Model<'_>,
    raster: &[u8],
    ego: &[f32; EGO_STATUS_LEN],
) -> anyhow::Result<Trajectory> {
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
    Ok(p.trajectory())
}

/// [`evaluate`], plus [`INT8_VARIANT`] (last) when `int8` holds an int8 blob.
pub fn evaluate_with(
    model: &LoadedModel,
    int8: Option<&[u8]>,
    split: Split,
    seed: u64,
    count: u64,
    progress: bool,
) -> anyhow::Result<Vec<Vec<Metrics>>> {
    let int8 = int8
        .map(diffrefiner::Model::from_bytes)
        .transpose()
        .map_err(|e| anyhow::anyhow!("int8 blob: {e}"))?;
    ensure!(
        int8.as_ref().is_none_or(|m| m.is_int8()),
        "--int8 is not an int8 blob"
    );
    let variants = VARIANTS.len() + usize::from(int8.is_some());
    ensure!(split != Split::Train, "eval never scores train scenes");
    let pb = if progress {
        let pb =
            ProgressBar::with_draw_target(Some(count), indicatif::ProgressDrawTarget::stderr());
        if let Ok(style) =
            ProgressStyle::with_template("{msg} [{bar:40}] {pos}/{len} {elapsed_precise} eta {eta}")
        {
            pb.set_style(style.progress_chars("=> "));
        }
        pb.set_message("evaluating");
        pb
    } else {
        ProgressBar::hidden()
    };
    let mut per_variant: Vec<Vec<Metrics>> = vec![Vec::with_capacity(count as usize); variants];
    let mut start = 0u64;
    while start < count {
        let end = (start + BATCH as u64).min(count);
        let prepared: Vec<Prepared> = (start..end)
            .into_par_iter()
            .map(|i| prepare(split, seed, i))
            .collect();
        let frames: Vec<&(Vec<u8>, [f32; EGO_STATUS_LEN])> =
            prepared.iter().flat_map(|p| p.frames.iter()).collect();
        let mut rasters = Vec::with_capacity(frames.len() * RASTER_LEN);
        for f in &frames {
            rasters.extend_from_slice(&f.0);
        }
        let egos: Vec<[f32; EGO_STATUS_LEN]> = frames.iter().map(|f| f.1).collect();
        let outs = model.infer(&rasters, &egos, &REFERENCE_STEPS)?;
        // Plans per frame, then frames regrouped per scene.
        let mut plans = outs
            .iter()
            .map(|o| model_plans(&model.anchors, o))
            .collect::<anyhow::Result<Vec<_>>>()?;
        if let Some(m) = &int8 {
            let q: Vec<Trajectory> = frames
                .par_iter()
                .map(|f| int8_plan(m, &f.0, &f.1))
                .collect::<anyhow::Result<_>>()?;
            for (p, t) in plans.iter_mut().zip(q) {
                p.push(t);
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
        let scored: Vec<Vec<Metrics>> = grouped
            .par_iter()
            .map(|(scene, cur, next)| {
                let mut m = vec![score_scene(scene, &mut planners::cv)];
                for (v, plan) in cur.iter().enumerate() {
                    m.push(score_plan(scene, plan, next.as_ref().map(|n| &n[v])));
                }
                m
            })
            .collect();
        for m in scored {
            ensure!(m.len() == variants, "variant count");
            for (v, x) in m.into_iter().enumerate() {
                per_variant[v].push(x);
            }
        }
        pb.inc(end - start);
        start = end;
    }
    pb.finish_and_clear();
    Ok(per_variant)
}

/// Mean metrics per variant, in `VARIANTS` order.
pub fn summaries(per_variant: &[Vec<Metrics>]) -> Vec<(&'static str, Summary)> {
    VARIANTS
        .iter()
        .chain(std::iter::once(&INT8_VARIANT))
        .zip(per_variant)
        .map(|(n, m)| (*n, Summary::of(m)))
        .collect()
}

/// `{"variants": {NAME: Summary}}`.
pub fn to_json(s: &[(&'static str, Summary)]) -> anyhow::Result<serde_json::Value> {
    let mut variants = serde_json::Map::new();
    for (n, v) in s {
        variants.insert((*n).to_string(), serde_json::to_value(v)?);
    }
    Ok(serde_json::json!({ "variants": variants }))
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
    /// Print one JSON object.
    #[arg(long)]
    pub json: bool,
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
    let per = evaluate_with(
        &model,
        int8.as_deref(),
        args.split,
        args.seed,
        args.count,
        true,
    )?;
    let s = summaries(&per);
    if args.json {
        println!("{}", serde_json::to_string(&to_json(&s)?)?);
        return Ok(());
    }
    println!(
        "{} split, seed {}, {} scenes",
        args.split.as_str(),
        args.seed,
        args.count
    );
    print!("{:<14}", "variant");
    for name in METRIC_NAMES {
        print!(" {name:>6}");
    }
    println!();
    for (n, v) in &s {
        print!("{n:<14}");
        for x in v.mean.values() {
            print!(" {x:>6.4}");
        }
        println!();
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scorer::score_planner;

    #[test]
    fn eval_scores_every_variant_on_the_same_scenes() {
        let model = LoadedModel::random(5).unwrap();
        // 18 scenes: more than one batch.
        let per = evaluate(&model, Split::Test, 2, 18, false).unwrap();
        let s = summaries(&per);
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
        let json = to_json(&s).unwrap();
        let obj = json["variants"].as_object().unwrap();
        assert_eq!(obj.len(), 6);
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
