//! `diffrefiner-train export`: the float weight blob
//! (`weights/diffrefiner-f32.bin`), the reference outputs the runtime checks
//! itself against (`weights/reference.bin`, [`crate::reference`]) and a few
//! demo scenes in the JSON scene format (`weights/demo/`). Layouts:
//! `docs/WEIGHT_FORMAT.md`, "Exported float model" and "Reference file".
//!
//! Also the shared model plumbing of `export` and `eval`: loading a model from
//! a checkpoint or a blob, model inputs of a scene, batched inference.

use crate::blob::BlobWriter;
use crate::fmath::DetMath;
use crate::model::{raster_tensor, DiffRefiner, RefineMode};
use crate::reference::{Reference, SceneOutputs, SceneRecord, StepOutputs, REFERENCE_STEPS};
use crate::world::{self, AgentKind, Scene, Split};
use anyhow::{ensure, Context};
use candle_core::{Device, Tensor};
use diffrefiner::config::{
    EGO_STATUS_LEN, NUM_ANCHORS, NUM_SEM_CLASSES, RASTER_CHANNELS, RASTER_H, RASTER_LEN, RASTER_W,
    SEG_H, SEG_W, TRAJ_DT, TRAJ_POSES,
};
use diffrefiner::format::{Blob, DType};
use diffrefiner::{EgoStatus, Pose, Trajectory};
use rayon::prelude::*;
use std::path::{Path, PathBuf};

/// Name of the anchor tensor, in checkpoints and blobs.
pub const ANCHORS_NAME: &str = "anchors";
/// Scenes per model forward.
pub const BATCH: usize = 16;

/// A network with its anchor set ([20, 8, 2] metres, row-major).
#[derive(Clone)]
pub struct LoadedModel {
    pub net: DiffRefiner,
    pub anchors: Vec<f32>,
}

impl LoadedModel {
    /// A randomly initialised network with [`synthetic_anchors`] (for tests
    /// and timing before a trained checkpoint exists).
    pub fn random(init_seed: u64) -> anyhow::Result<Self> {
        Ok(Self {
            net: DiffRefiner::new(init_seed)?,
            anchors: synthetic_anchors(),
        })
    }

    /// A safetensors training checkpoint: every parameter by name plus `anchors`.
    pub fn from_checkpoint(path: &Path) -> anyhow::Result<Self> {
        let mut net = DiffRefiner::new(0)?;
        net.load(path)
            .with_context(|| format!("loading checkpoint {}", path.display()))?;
        let tensors = candle_core::safetensors::load(path, &Device::Cpu)?;
        let a = tensors.get(ANCHORS_NAME).with_context(|| {
            format!(
                "checkpoint {} has no `{ANCHORS_NAME}` tensor",
                path.display()
            )
        })?;
        ensure!(
            a.dims() == [NUM_ANCHORS, TRAJ_POSES, 2],
            "checkpoint anchors have shape {:?}",
            a.dims()
        );
        let anchors = a
            .flatten_all()?
            .to_dtype(candle_core::DType::F32)?
            .to_vec1()?;
        Ok(Self { net, anchors })
    }

    /// The network from a float weight blob ([`LoadedModel::to_blob`]): a
    /// fresh network whose every parameter is overwritten, by name, with the
    /// blob's F32 tensor. The blob must hold exactly the parameters and `anchors`.
    pub fn from_blob(bytes: &[u8]) -> anyhow::Result<Self> {
        let blob = Blob::parse(bytes).map_err(|e| anyhow::anyhow!("weight blob: {e}"))?;
        let net = DiffRefiner::new(0)?;
        let vars = net
            .varmap()
            .data()
            .lock()
            .map_err(|_| anyhow::anyhow!("varmap lock poisoned"))?
            .clone();
        ensure!(
            blob.tensor_count() == vars.len() + 1,
            "weight blob has {} tensors, the network {} parameters + anchors",
            blob.tensor_count(),
            vars.len()
        );
        for (name, var) in &vars {
            let name = name.as_str();
            let t = blob
                .tensor(name)
                .map_err(|e| anyhow::anyhow!("weight blob, {name}: {e}"))?;
            t.shape_check(var.dims())
                .and_then(|_| t.expect_dtype(DType::F32))
                .map_err(|e| anyhow::anyhow!("weight blob, {name}: {e}"))?;
            let v: Vec<f32> = t
                .f32()
                .map_err(|e| anyhow::anyhow!("{name}: {e}"))?
                .iter()
                .collect();
            var.set(&Tensor::from_vec(v, var.dims(), &Device::Cpu)?)?;
        }
        let anchors = crate::reference::f32s(&blob, ANCHORS_NAME, &[NUM_ANCHORS, TRAJ_POSES, 2])?;
        Ok(Self { net, anchors })
    }

    /// Reads a float weight blob file.
    pub fn from_blob_file(path: &Path) -> anyhow::Result<Self> {
        let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
        Self::from_blob(&bytes).with_context(|| format!("loading {}", path.display()))
    }

    /// The float weight blob: every parameter under its name as F32, plus
    /// `anchors` [20, 8, 2]. Canonical: the same model gives the same bytes.
    pub fn to_blob(&self) -> anyhow::Result<Vec<u8>> {
        self.write_blob(false)
    }

    /// The f16-weight blob: every parameter under its name as F16 (rounded
    /// to nearest even), `anchors` kept F32 (coordinates, not weights: an
    /// f16 ulp at 50 m is 3 cm). The runtime runs it on its f16-weight path.
    pub fn to_blob_f16(&self) -> anyhow::Result<Vec<u8>> {
        self.write_blob(true)
    }

    fn write_blob(&self, f16: bool) -> anyhow::Result<Vec<u8>> {
        let vars = self
            .net
            .varmap()
            .data()
            .lock()
            .map_err(|_| anyhow::anyhow!("varmap lock poisoned"))?
            .clone();
        // The writer sorts by name, so the map's order does not matter.
        let mut w = BlobWriter::new();
        for (name, var) in &vars {
            let v: Vec<f32> = var.flatten_all()?.to_vec1()?;
            if f16 {
                w.add_f32_as_f16(name, var.dims(), &v)?;
            } else {
                w.add_f32(name, var.dims(), &v)?;
            }
        }
        w.add_f32(ANCHORS_NAME, &[NUM_ANCHORS, TRAJ_POSES, 2], &self.anchors)?;
        Ok(w.finish())
    }

    fn anchors_tensor(&self) -> anyhow::Result<Tensor> {
        Ok(Tensor::from_vec(
            self.anchors.clone(),
            (NUM_ANCHORS, TRAJ_POSES, 2),
            &Device::Cpu,
        )?)
    }

    /// Runs the network on `rasters.len() / RASTER_LEN` scenes at once, for
    /// each DDIM step count in `steps` (perception and proposals are the same
    /// for every count; they are taken from the first run).
    pub fn infer(
        &self,
        rasters: &[u8],
        egos: &[[f32; EGO_STATUS_LEN]],
        steps: &[usize],
    ) -> anyhow::Result<Vec<SceneOutputs>> {
        let b = egos.len();
        ensure!(
            rasters.len() == b * RASTER_LEN && b > 0 && !steps.is_empty(),
            "infer: {} raster bytes for {b} scenes",
            rasters.len()
        );
        let dev = Device::Cpu;
        let raster = raster_tensor(rasters, &dev)?;
        let ego = Tensor::from_vec(egos.concat(), (b, EGO_STATUS_LEN), &dev)?;
        let anchors = self.anchors_tensor()?;
        let mut out: Vec<SceneOutputs> = Vec::with_capacity(b);
        for (k, &s) in steps.iter().enumerate() {
            let o = self
                .net
                .forward(&raster, &ego, &anchors, &RefineMode::Sample { steps: s })?;
            let sel = o.plan_index()?;
            let refined = rows(&o.refined, b)?;
            let scores = rows(&o.refined_scores, b)?;
            if k == 0 {
                let props = rows(&o.proposals, b)?;
                let pscores = rows(&o.proposal_scores, b)?;
                let f_bev = rows(&o.f_bev, b)?;
                let token = rows(&o.planning_token, b)?;
                let seg = rows(&o.seg_logits, b)?;
                let boxes = rows(&o.agent_boxes, b)?;
                let logits = rows(&o.agent_logits, b)?;
                for i in 0..b {
                    out.push(SceneOutputs {
                        proposals: props[i].clone(),
                        proposal_scores: pscores[i].clone(),
                        steps: Vec::with_capacity(steps.len()),
                        f_bev: f_bev[i].clone(),
                        planning_token: token[i].clone(),
                        seg_argmax: seg_argmax(&seg[i]),
                        agent_boxes: boxes[i].clone(),
                        agent_logits: logits[i].clone(),
                    });
                }
            }
            for (i, o) in out.iter_mut().enumerate() {
                o.steps.push(StepOutputs {
                    steps: s,
                    refined: refined[i].clone(),
                    refined_scores: scores[i].clone(),
                    selected: sel[i],
                });
            }
        }
        Ok(out)
    }
}

/// Per-batch-element flattened values of `t` [B, ...].
fn rows(t: &Tensor, b: usize) -> anyhow::Result<Vec<Vec<f32>>> {
    let v: Vec<f32> = t.flatten_all()?.to_vec1()?;
    ensure!(
        !v.is_empty() && v.len().is_multiple_of(b),
        "tensor of {} values",
        v.len()
    );
    Ok(v.chunks(v.len() / b).map(<[f32]>::to_vec).collect())
}

/// Class index per cell of [7, 64, 64] logits (first class on ties).
fn seg_argmax(logits: &[f32]) -> Vec<u8> {
    let n = SEG_H * SEG_W;
    (0..n)
        .map(|cell| {
            (1..NUM_SEM_CLASSES).fold(0usize, |best, c| {
                if logits[c * n + cell] > logits[best * n + cell] {
                    c
                } else {
                    best
                }
            }) as u8
        })
        .collect()
}

/// A deterministic stand-in anchor set until k-means anchors exist: constant
/// speeds 2..14 m/s (5 levels) × constant yaw rates −0.3..0.3 rad/s (4
/// levels), [20, 8, 2] metres.
pub fn synthetic_anchors() -> Vec<f32> {
    let mut v = Vec::with_capacity(NUM_ANCHORS * TRAJ_POSES * 2);
    for k in 0..NUM_ANCHORS {
        let speed = 2.0 + (k % 5) as f32 * 3.0;
        let yaw_rate = ((k / 5) as f32 - 1.5) * 0.2;
        for i in 1..=TRAJ_POSES {
            let t = i as f32 * TRAJ_DT;
            let r = speed / yaw_rate;
            v.extend([r * (yaw_rate * t).dsin(), r * (1.0 - (yaw_rate * t).dcos())]);
        }
    }
    v
}

/// `EgoStatus::features()` of a scene (velocity, acceleration, command one-hot).
pub fn ego_features(scene: &Scene) -> [f32; EGO_STATUS_LEN] {
    EgoStatus {
        velocity: scene.ego.velocity,
        acceleration: scene.ego.acceleration,
        command: scene.command,
        signal: scene.ego.signal,
    }
    .features()
}

/// Scene `index` of `split` with its model inputs (raster rendered with the
/// dataset's sensor seed `world::gen::sensor_seed`, ego features).
pub fn test_input(split: Split, seed: u64, index: u64) -> (Scene, Vec<u8>, [f32; EGO_STATUS_LEN]) {
    let scene = world::generate(split, seed, index);
    let raster = crate::sensor::render_raster(&scene, world::gen::sensor_seed(split, seed, index));
    let ego = ego_features(&scene);
    (scene, raster, ego)
}

/// Reference outputs of `model` on scenes `0..count` of `split`, run in
/// batches of [`BATCH`] for each of [`REFERENCE_STEPS`].
pub fn reference(
    model: &LoadedModel,
    split: Split,
    seed: u64,
    count: u64,
    weights_crc: u32,
) -> anyhow::Result<Reference> {
    let inputs: Vec<(u64, Vec<u8>, [f32; EGO_STATUS_LEN])> = (0..count)
        .into_par_iter()
        .map(|i| {
            let (_, r, e) = test_input(split, seed, i);
            (i, r, e)
        })
        .collect();
    let mut scenes = Vec::with_capacity(inputs.len());
    for chunk in inputs.chunks(BATCH) {
        let rasters: Vec<u8> = chunk.iter().flat_map(|c| c.1.iter().copied()).collect();
        let egos: Vec<[f32; EGO_STATUS_LEN]> = chunk.iter().map(|c| c.2).collect();
        let outs = model.infer(&rasters, &egos, &REFERENCE_STEPS)?;
        for (c, out) in chunk.iter().zip(outs) {
            scenes.push(SceneRecord {
                index: c.0,
                raster: c.1.clone(),
                ego: c.2,
                out,
            });
        }
    }
    Ok(Reference {
        split,
        seed,
        weights_crc,
        anchors: model.anchors.clone(),
        scenes,
    })
}

/// How far candle's forward pass on another machine may be from a committed
/// reference, per element, as `|a − b| / max(1, |b|)`. candle's f32 matrix
/// kernels are chosen per CPU (AVX-512, AVX2+FMA, ...): each changes the
/// summation order and where products are fused, and an n-term dot product
/// may then move by up to about n·ε·Σ|terms| (ε = 2⁻²³ ≈ 1.2e-7); over the
/// widest contraction (576 taps) and the network's depth that reaches
/// 1e-5..1e-4 of a value's magnitude (measured: 1.8e-5 on an AVX2-only
/// host against a reference written with AVX-512). 1e-4 is the bar for the
/// core's f32 path against candle (docs/ARCHITECTURE.md, Budgets); on one
/// machine the forward pass reproduces its own reference to within
/// [`SAME_MACHINE_TOLERANCE`].
pub const REFERENCE_TOLERANCE: f32 = 1e-4;

/// [`check_reference`] on the machine that wrote the reference.
pub const SAME_MACHINE_TOLERANCE: f32 = 1e-5;

/// Re-runs the model on a reference's inputs (same batching) and returns the
/// largest deviation `|a − b| / max(1, |b|)` over every float output, or an
/// error naming the first integer output that differs (seg class; selected
/// index unless the two candidates' recomputed scores tie within
/// [`REFERENCE_TOLERANCE`]).
pub fn check_reference(model: &LoadedModel, r: &Reference) -> anyhow::Result<f32> {
    ensure!(
        model.anchors == r.anchors,
        "anchors differ between weights and reference"
    );
    let mut worst = 0f32;
    // Deviation relative to the value's magnitude (absolute below 1): the
    // outputs range from O(0.01) logits to O(50 m) poses.
    let diff = |a: &[f32], b: &[f32]| -> anyhow::Result<f32> {
        ensure!(a.len() == b.len(), "length {} vs {}", a.len(), b.len());
        Ok(a.iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs() / y.abs().max(1.0))
            .fold(
                0f32,
                |m, d| if d.is_nan() { f32::INFINITY } else { m.max(d) },
            ))
    };
    for (c, chunk) in r.scenes.chunks(BATCH).enumerate() {
        let rasters: Vec<u8> = chunk
            .iter()
            .flat_map(|s| s.raster.iter().copied())
            .collect();
        let egos: Vec<[f32; EGO_STATUS_LEN]> = chunk.iter().map(|s| s.ego).collect();
        let outs = model.infer(&rasters, &egos, &REFERENCE_STEPS)?;
        for (j, (s, o)) in chunk.iter().zip(outs).enumerate() {
            let e = &s.out;
            let at = c * BATCH + j;
            for (a, b) in [
                (&o.proposals, &e.proposals),
                (&o.proposal_scores, &e.proposal_scores),
                (&o.f_bev, &e.f_bev),
                (&o.planning_token, &e.planning_token),
                (&o.agent_boxes, &e.agent_boxes),
                (&o.agent_logits, &e.agent_logits),
            ] {
                worst = worst.max(diff(a, b)?);
            }
            ensure!(
                o.seg_argmax == e.seg_argmax,
                "scene {at}: seg argmax differs"
            );
            for (a, b) in o.steps.iter().zip(&e.steps) {
                ensure!(a.steps == b.steps, "scene {at}: step counts differ");
                worst = worst.max(diff(&a.refined, &b.refined)?);
                worst = worst.max(diff(&a.refined_scores, &b.refined_scores)?);
                // Another machine may break a near tie the other way.
                let tie = (a.refined_scores[a.selected] - a.refined_scores[b.selected]).abs()
                    <= REFERENCE_TOLERANCE;
                ensure!(
                    a.selected == b.selected || tie,
                    "scene {at}, {} steps: selected {} vs {}",
                    a.steps,
                    a.selected,
                    b.selected
                );
            }
        }
    }
    Ok(worst)
}

/// Kinds of demo scenes, in file order.
pub const DEMO_KINDS: [&str; 5] = ["straight", "curve", "left_turn", "right_turn", "stop"];

/// Which demo kind a scene shows, if any (from its command and expert).
fn demo_kind(scene: &Scene) -> Option<&'static str> {
    use diffrefiner::Command;
    let e = &scene.expert.poses;
    let last = e[TRAJ_POSES - 1];
    let speed = crate::geom::norm(scene.ego.velocity);
    let end_speed =
        crate::geom::dist([last.x, last.y], [e[TRAJ_POSES - 2].x, e[TRAJ_POSES - 2].y]) / TRAJ_DT;
    // Stopping behind a road user: ego was moving, the expert ends (almost)
    // stopped, a road user is just ahead of the stop at 4 s and
    // no light turns red.
    let blocker = scene.agents.iter().any(|a| {
        let Some(s) = a.states.last() else {
            return false;
        };
        matches!(
            a.kind,
            AgentKind::Vehicle | AgentKind::Pedestrian | AgentKind::Bicycle
        ) && s.x > last.x
            && s.x < last.x + 12.0
            && (s.y - last.y).abs() < 1.8
    });
    // A red light would make it a light stop rather than one behind a road user.
    let red = scene
        .traffic_lights
        .iter()
        .any(|l| l.red.iter().any(|&r| r));
    if speed > 3.0 && end_speed < 1.0 && blocker && !red {
        return Some("stop");
    }
    // The driving demos start and end at speed (not a pull-away from rest).
    if speed < 3.0 || end_speed < 3.0 {
        return None;
    }
    match scene.command {
        Command::Left if last.heading > 1.0 => Some("left_turn"),
        Command::Right if last.heading < -1.0 => Some("right_turn"),
        Command::Straight if last.heading.abs() > 0.25 && last.heading.abs() < 0.8 => Some("curve"),
        Command::Straight if last.heading.abs() < 0.02 && last.y.abs() < 0.3 => Some("straight"),
        _ => None,
    }
}

/// The first scene of each [`DEMO_KINDS`] kind among test scenes `0..search`
/// (kinds not found are left out).
pub fn demo_scenes(seed: u64, search: u64) -> Vec<(&'static str, u64, Scene)> {
    let found: Vec<Option<(&'static str, u64, Scene)>> = (0..search)
        .into_par_iter()
        .map(|i| {
            let s = world::generate(Split::Test, seed, i);
            demo_kind(&s).map(|k| (k, i, s))
        })
        .collect();
    DEMO_KINDS
        .iter()
        .filter_map(|kind| found.iter().flatten().find(|(k, _, _)| k == kind).cloned())
        .collect()
}

/// The plan of a candidate set [20, 8, 3] at index `k`.
pub fn candidate(values: &[f32], k: usize) -> Trajectory {
    let mut poses = [Pose::default(); TRAJ_POSES];
    for (j, p) in poses.iter_mut().enumerate() {
        let at = (k * TRAJ_POSES + j) * 3;
        *p = Pose {
            x: values[at],
            y: values[at + 1],
            heading: values[at + 2],
        };
    }
    Trajectory { poses }
}

/// Tensor names of a scene input file (`weights/demo/NAME.bin`): what the
/// runtime needs to plan a scene without the trainer's sensor simulation.
pub const INPUT_RASTER: &str = "raster";
pub const INPUT_EGO: &str = "ego";

/// A scene input file: a blob (the weight format, this config's fingerprint)
/// with `raster` (I8 [2, 128, 128]: the raster's u8 bytes) and `ego` (F32 `[12]`,
/// `EgoStatus::features`: motion, command one-hot, signal one-hot, stop distance).
pub fn input_blob(raster: &[u8], ego: &[f32; EGO_STATUS_LEN]) -> anyhow::Result<Vec<u8>> {
    ensure!(
        raster.len() == RASTER_LEN,
        "raster of {} bytes, want {RASTER_LEN}",
        raster.len()
    );
    let r: Vec<i8> = raster.iter().map(|&b| b as i8).collect();
    let mut w = BlobWriter::new();
    w.add_i8(INPUT_RASTER, &[RASTER_CHANNELS, RASTER_H, RASTER_W], &r)?
        .add_f32(INPUT_EGO, &[EGO_STATUS_LEN], ego)?;
    Ok(w.finish())
}

/// The input file of `scene` with the raster rendered from `sensor_seed`.
pub fn scene_input(scene: &Scene, sensor_seed: u64) -> anyhow::Result<Vec<u8>> {
    input_blob(
        &crate::sensor::render_raster(scene, sensor_seed),
        &ego_features(scene),
    )
}

/// Model inputs (raster, ego features) of one frame.
pub type FrameInput = (Vec<u8>, [f32; EGO_STATUS_LEN]);

/// Model inputs of `scene` (raster from `sensor_seed`) and, when it has one,
/// of its `next_frame` (raster from `world::gen::next_frame_seed`). What
/// `eval` plans on and `input` writes.
pub fn frame_inputs(scene: &Scene, sensor_seed: u64) -> Vec<FrameInput> {
    let mut frames = vec![(
        crate::sensor::render_raster(scene, sensor_seed),
        ego_features(scene),
    )];
    if let Some(next) = &scene.next_frame {
        let seed = world::gen::next_frame_seed(sensor_seed);
        frames.push((crate::sensor::render_raster(next, seed), ego_features(next)));
    }
    frames
}

/// `diffrefiner-train input`: a JSON scene → the runtime's input file (and
/// its next frame's).
#[derive(clap::Args, Debug)]
pub struct InputArgs {
    /// JSON scene (docs/SCENE_FORMAT.md).
    #[arg(long)]
    pub scene: PathBuf,
    /// Output file (e.g. weights/demo/NAME.bin). A scene with a next_frame
    /// also gets OUT_STEM-next.EXT, the next frame's input.
    #[arg(long)]
    pub out: PathBuf,
    /// Seed of the sensor noise (default: the scene's own,
    /// `world::gen::scene_sensor_seed`: the dataset's for a generated
    /// scene's name, else 0; the demo inputs use 0).
    #[arg(long)]
    pub sensor_seed: Option<u64>,
}

/// Where `input` writes the next frame of `out`: `DIR/STEM-next.EXT`.
pub fn next_frame_path(out: &Path) -> PathBuf {
    let stem = out.file_stem().unwrap_or_default().to_string_lossy();
    let mut name = format!("{stem}{}", crate::scorer::plan_file::NEXT_SUFFIX);
    if let Some(ext) = out.extension() {
        name.push('.');
        name.push_str(&ext.to_string_lossy());
    }
    out.with_file_name(name)
}

pub fn input_cmd(args: &InputArgs) -> anyhow::Result<()> {
    let scene = crate::scene_json::read_scene(&args.scene)?;
    let seed = args
        .sensor_seed
        .unwrap_or_else(|| world::gen::scene_sensor_seed(&scene));
    let frames = frame_inputs(&scene, seed);
    let paths = [args.out.clone(), next_frame_path(&args.out)];
    let names = [
        Some(scene.name.as_str()),
        scene.next_frame.as_deref().map(|n| n.name.as_str()),
    ];
    let seeds = [seed, world::gen::next_frame_seed(seed)];
    for (((f, path), name), s) in frames.iter().zip(&paths).zip(names).zip(seeds) {
        let bytes = input_blob(&f.0, &f.1)?;
        std::fs::write(path, &bytes).with_context(|| format!("writing {}", path.display()))?;
        println!(
            "{}: {} ({} bytes, sensor seed {s})",
            path.display(),
            name.unwrap_or_default(),
            bytes.len()
        );
    }
    Ok(())
}

#[derive(clap::Args, Debug)]
pub struct ExportArgs {
    /// Safetensors training checkpoint (parameters + `anchors`); without it a
    /// randomly initialised network with synthetic anchors is exported.
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// Initialisation seed of the random network (without --checkpoint).
    #[arg(long, default_value_t = 0)]
    pub init_seed: u64,
    /// Dataset seed of the reference and demo scenes (test split).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Output directory.
    #[arg(long, default_value = "weights")]
    pub out_dir: PathBuf,
    /// Number of test scenes in reference.bin.
    #[arg(long, default_value_t = 64)]
    pub reference_scenes: u64,
    /// Test scenes searched for the demo scenes.
    #[arg(long, default_value_t = 4000)]
    pub demo_search: u64,
}

/// File names inside the output directory.
pub const WEIGHTS_FILE: &str = "diffrefiner-f32.bin";
pub const WEIGHTS_F16_FILE: &str = "diffrefiner-f16.bin";
pub const REFERENCE_FILE: &str = "reference.bin";
pub const DEMO_DIR: &str = "demo";

pub fn run(args: &ExportArgs) -> anyhow::Result<()> {
    let model = match &args.checkpoint {
        Some(p) => LoadedModel::from_checkpoint(p)?,
        None => {
            eprintln!(
                "note: no --checkpoint, exporting a random network (init seed {}) with synthetic anchors",
                args.init_seed
            );
            LoadedModel::random(args.init_seed)?
        }
    };
    std::fs::create_dir_all(args.out_dir.join(DEMO_DIR))
        .with_context(|| format!("creating {}", args.out_dir.display()))?;
    let weights = model.to_blob()?;
    let crc = Blob::parse(&weights)
        .map_err(|e| anyhow::anyhow!("exported blob does not parse: {e}"))?
        .header()
        .payload_crc;
    let wpath = args.out_dir.join(WEIGHTS_FILE);
    std::fs::write(&wpath, &weights).with_context(|| format!("writing {}", wpath.display()))?;
    println!(
        "{}: {} parameters + anchors, {} bytes",
        wpath.display(),
        model.net.num_params(),
        weights.len()
    );
    let f16 = model.to_blob_f16()?;
    let hpath = args.out_dir.join(WEIGHTS_F16_FILE);
    std::fs::write(&hpath, &f16).with_context(|| format!("writing {}", hpath.display()))?;
    println!("{}: f16 weights, {} bytes", hpath.display(), f16.len());
    let r = reference(&model, Split::Test, args.seed, args.reference_scenes, crc)?;
    let rpath = args.out_dir.join(REFERENCE_FILE);
    let rbytes = r.to_blob()?;
    std::fs::write(&rpath, &rbytes).with_context(|| format!("writing {}", rpath.display()))?;
    println!(
        "{}: {} test scenes (seed {}), {} bytes",
        rpath.display(),
        r.scenes.len(),
        args.seed,
        rbytes.len()
    );
    for (kind, i, scene) in demo_scenes(args.seed, args.demo_search) {
        let p = args.out_dir.join(DEMO_DIR).join(format!("{kind}.json"));
        crate::scene_json::write_scene(&p, &scene)?;
        // Sensor seed 0: the raster `render --scene NAME.json` draws.
        let ip = p.with_extension("bin");
        std::fs::write(&ip, scene_input(&scene, 0)?)
            .with_context(|| format!("writing {}", ip.display()))?;
        println!(
            "{} (+ {}): test scene {i} ({})",
            p.display(),
            ip.display(),
            scene.name
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tmp_dir(tag: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("diffrefiner-{tag}-{}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    #[test]
    fn blob_round_trips_the_model_and_reproduces_the_reference() {
        let dir = tmp_dir("export");
        let args = ExportArgs {
            checkpoint: None,
            init_seed: 7,
            seed: 3,
            out_dir: dir.clone(),
            reference_scenes: 18, // more than one batch, last one partial
            demo_search: 0,
        };
        run(&args).unwrap();
        let bytes = std::fs::read(dir.join(WEIGHTS_FILE)).unwrap();
        let original = LoadedModel::random(7).unwrap();
        // Canonical: exporting the same model again gives the same bytes.
        assert_eq!(original.to_blob().unwrap(), bytes);
        // The core reader sees every parameter (F32, its shape) plus anchors.
        let blob = Blob::parse(&bytes).unwrap();
        let params = original.net.param_names().unwrap();
        let mut expected: Vec<String> = params.to_vec();
        expected.push(ANCHORS_NAME.to_string());
        expected.sort();
        let names: Vec<&str> = blob.tensors().map(|t| t.name()).collect();
        assert_eq!(names, expected);
        let data = original.net.varmap().data().lock().unwrap().clone();
        for t in blob.tensors() {
            assert_eq!(t.dtype(), DType::F32);
        }
        for p in &params {
            let t = blob.tensor(p).unwrap();
            assert!(t.shape().matches(data[p].dims()), "{p}");
        }
        // A fresh network from the blob equals the original parameter for
        // parameter (a different init seed would not).
        let loaded = LoadedModel::from_blob(&bytes).unwrap();
        let fresh = DiffRefiner::new(0).unwrap();
        let ldata = loaded.net.varmap().data().lock().unwrap().clone();
        let fdata = fresh.varmap().data().lock().unwrap().clone();
        let mut moved = 0;
        for (name, v) in &data {
            let a: Vec<f32> = v.flatten_all().unwrap().to_vec1().unwrap();
            let b: Vec<f32> = ldata[name].flatten_all().unwrap().to_vec1().unwrap();
            let f: Vec<f32> = fdata[name].flatten_all().unwrap().to_vec1().unwrap();
            assert_eq!(a, b, "{name}");
            moved += usize::from(a != f);
        }
        // Biases and norms are constants; every randomly drawn tensor differs.
        assert!(moved > 10, "seeds 7 and 0 should differ ({moved})");
        assert_eq!(loaded.anchors, synthetic_anchors());
        // The reference: the documented scenes and inputs, outputs reproduced
        // by the loaded network within SAME_MACHINE_TOLERANCE.
        let r = Reference::from_blob(&std::fs::read(dir.join(REFERENCE_FILE)).unwrap()).unwrap();
        assert_eq!(r.scenes.len(), 18);
        assert_eq!((r.split, r.seed), (Split::Test, 3));
        assert_eq!(r.weights_crc, blob.header().payload_crc);
        for (i, s) in r.scenes.iter().enumerate() {
            assert_eq!(s.index, i as u64);
            let (_, raster, ego) = test_input(Split::Test, 3, i as u64);
            assert!(s.raster == raster && s.ego == ego, "scene {i} inputs");
            for st in &s.out.steps {
                let best = st
                    .refined_scores
                    .iter()
                    .cloned()
                    .fold(f32::NEG_INFINITY, f32::max);
                assert_eq!(st.refined_scores[st.selected], best);
            }
        }
        let worst = check_reference(&loaded, &r).unwrap();
        assert!(worst <= SAME_MACHINE_TOLERANCE, "max deviation {worst}");
        // A different network does not reproduce it.
        let other = LoadedModel::random(8).unwrap();
        assert!(check_reference(&other, &r).map_or(true, |w| w > 1e-3));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn parameter_names_fit_the_blob_format() {
        // Blob names are the checkpoint names, unchanged: every one (plus the
        // int8 variant's longest suffix) must fit the format's limit.
        let names: Vec<String> = DiffRefiner::new(0).unwrap().param_names().unwrap();
        let mut uniq = names.clone();
        uniq.sort();
        uniq.dedup();
        assert_eq!(uniq.len(), names.len());
        let room = diffrefiner::format::MAX_NAME_LEN - ".scale".len();
        let longest = names.iter().map(String::len).max().unwrap();
        assert!(longest <= room, "{longest}");
    }

    #[test]
    fn committed_weights_reproduce_the_committed_reference() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("..")
            .join("weights");
        let (w, r) = (dir.join(WEIGHTS_FILE), dir.join(REFERENCE_FILE));
        assert!(
            w.exists() && r.exists(),
            "the shipped weights are committed"
        );
        let bytes = std::fs::read(&w).unwrap();
        let model = LoadedModel::from_blob(&bytes).unwrap();
        let reference = Reference::from_blob(&std::fs::read(&r).unwrap()).unwrap();
        assert_eq!(
            reference.weights_crc,
            Blob::parse(&bytes).unwrap().header().payload_crc,
            "reference.bin was made from other weights"
        );
        // Written on another machine: candle's kernels may round otherwise.
        let worst = check_reference(&model, &reference).unwrap();
        println!("deviation from the committed reference: {worst:e}");
        assert!(worst <= REFERENCE_TOLERANCE, "max deviation {worst}");
    }

    #[test]
    fn scene_input_file_holds_the_scene_raster_and_ego() {
        let (scene, _, _) = test_input(Split::Test, 0, 3);
        let bytes = scene_input(&scene, 0).unwrap();
        let blob = Blob::parse(&bytes).unwrap();
        let r = blob.tensor(INPUT_RASTER).unwrap();
        r.shape_check(&[RASTER_CHANNELS, RASTER_H, RASTER_W])
            .unwrap();
        assert_eq!(
            r.bytes(),
            crate::sensor::render_raster(&scene, 0).as_slice()
        );
        let e = blob.tensor(INPUT_EGO).unwrap();
        let ego: Vec<f32> = e.f32().unwrap().iter().collect();
        assert_eq!(ego, ego_features(&scene).to_vec());
        assert!(input_blob(&[0; 5], &[0.0; EGO_STATUS_LEN]).is_err());
    }

    #[test]
    fn demo_scenes_show_what_their_names_say() {
        let demos = demo_scenes(0, 400);
        let kinds: Vec<&str> = demos.iter().map(|d| d.0).collect();
        println!("demo kinds found: {kinds:?}");
        assert!(demos.len() >= 4, "{kinds:?}");
        for (kind, _, s) in &demos {
            let last = s.expert.poses[TRAJ_POSES - 1];
            match *kind {
                "left_turn" => assert!(last.heading > 1.0 && last.y > 3.0),
                "right_turn" => assert!(last.heading < -1.0 && last.y < -3.0),
                "straight" => assert!(last.y.abs() < 0.3),
                "curve" => assert!(last.heading.abs() > 0.25),
                "stop" => assert!(crate::geom::norm(s.ego.velocity) > 3.0),
                k => panic!("unknown kind {k}"),
            }
        }
        // The candidate helper reads rows of [20, 8, 3].
        let v: Vec<f32> = (0..NUM_ANCHORS * TRAJ_POSES * 3)
            .map(|i| i as f32)
            .collect();
        let t = candidate(&v, 2);
        assert_eq!((t.poses[0].x, t.poses[7].heading), (48.0, 71.0));
    }
}
