//! The `train` subcommand: the DiffRefiner recipe (the paper's two stages,
//! then a short multi-step consistency stage).
//!
//! 1. Generate `scenes` Train-split samples into memory (rayon, index order)
//!    and cluster their expert trajectories into the planning anchors
//!    ([`crate::anchors`]).
//! 2. Stage 1 (perception): seg + agent losses, AdamW over `perception.*` only.
//! 3. Stage 2 (end to end): every loss with the paper's weights
//!    (`LossWeights::default()`), fresh AdamW moments over all parameters,
//!    refiner trained on q(x_t | proposals), t ~ U{0..DDIM_TRUNC_STEPS}.
//! 4. Stage 3 (multi-step consistency, `stage3_steps`): the refiner alone
//!    (fresh AdamW over `refiner.*`, peak lr × [`STAGE3_LR_SCALE`]) on the
//!    inference DDIM chain itself ([`RefineMode::Unrolled`]): per step a
//!    step count n ~ U{1..=DDIM_MAX_STEPS}, each sample started from the
//!    unnoised proposals or (half the time) from q(x_{t_0} | proposals), the
//!    refinement loss averaged over the n passes. Stage 2 only ever shows
//!    the refiner proposals, so at inference its later passes correct
//!    already-refined candidates as if they were proposals and overshoot
//!    (docs/RESULTS.md); this stage trains it on its own outputs.
//!
//! Determinism and resume: all training randomness (sample order, t, noise)
//! is a pure function of (seed, global step) — each step draws from its own
//! ChaCha8 stream and the sample order is a per-epoch seeded permutation —
//! so the only state is the weights, the AdamW moments and the step counter,
//! which the checkpoint holds (`model.safetensors`, `optim.safetensors`,
//! `state.json`). AdamW is implemented here over the named variables in
//! sorted order so its state is serialisable and its arithmetic fixed.

use crate::anchors;
use crate::fmath::DetMath;
use crate::labels::AgentBox;
use crate::model::loss::{losses, LossWeights, Losses, Targets};
use crate::model::{raster_tensor, DiffRefiner, RefineMode};
use crate::world::gen::{sensor_seed, Sample};
use crate::world::{self, splitmix64, Split};
use anyhow::{ensure, Context, Result};
use candle_core::{backprop::GradStore, Device, Tensor, Var};
use diffrefiner::config::{DDIM_MAX_STEPS, DDIM_TRUNC_STEPS, NUM_ANCHORS, TRAJ_POSES};
use indicatif::{ProgressBar, ProgressStyle};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Version of `state.json`.
pub const STATE_VERSION: u32 = 1;
/// Checkpoint tensor holding the k-means anchors [20, 8, 2].
pub const ANCHORS_TENSOR: &str = "anchors";
/// Stage 3's peak learning rate relative to `Recipe::lr` (a fine-tune).
pub const STAGE3_LR_SCALE: f64 = 0.3;
/// Stage 3's length in the full recipe.
pub const STAGE3_STEPS: u64 = 2000;

#[derive(clap::Args, Debug, Clone, Default)]
pub struct TrainArgs {
    /// Output directory: checkpoints, state.json, log.jsonl (keep it git-ignored).
    #[arg(long, default_value = "train/out")]
    pub out: PathBuf,
    /// Seed of the training scenes, the model init and all training randomness.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Number of Train-split scenes generated into memory.
    #[arg(long)]
    pub scenes: Option<u64>,
    /// Perception-only steps.
    #[arg(long)]
    pub stage1_steps: Option<u64>,
    /// End-to-end steps.
    #[arg(long)]
    pub stage2_steps: Option<u64>,
    /// Multi-step consistency steps (refiner only, on the DDIM chain).
    #[arg(long)]
    pub stage3_steps: Option<u64>,
    /// Samples per step.
    #[arg(long)]
    pub batch: Option<usize>,
    /// Peak learning rate (linear warm-up, then cosine decay to 5 %, per stage).
    #[arg(long)]
    pub lr: Option<f64>,
    /// AdamW decoupled weight decay (matrices and kernels only).
    #[arg(long)]
    pub weight_decay: Option<f64>,
    /// Global gradient-norm clip (0 = off).
    #[arg(long)]
    pub clip: Option<f64>,
    /// Checkpoint every this many steps (and at the end of each stage).
    #[arg(long)]
    pub ckpt_every: Option<u64>,
    /// Tiny recipe for tests and a quick check (64 scenes, 10 + 10 steps, batch 4).
    #[arg(long)]
    pub smoke: bool,
    /// Continue from the checkpoint in --out (the recipe must match, except
    /// that a run that has not entered stage 3 may be given more stage-3 steps).
    #[arg(long)]
    pub resume: bool,
    /// Stop (with a checkpoint) once this many steps in total are done.
    #[arg(long)]
    pub stop_after: Option<u64>,
}

/// Every parameter that determines the trained weights.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Recipe {
    pub seed: u64,
    pub scenes: u64,
    pub stage1_steps: u64,
    pub stage2_steps: u64,
    /// Absent in runs made before stage 3 existed (= 0).
    #[serde(default)]
    pub stage3_steps: u64,
    pub batch: usize,
    pub lr: f64,
    pub weight_decay: f64,
    pub clip: f64,
    pub ckpt_every: u64,
}

impl Recipe {
    /// The full recipe (80 000 samples: about 35–40 min at the ~40 samples/s
    /// measured on 2 shared cores, docs/RESULTS.md) or the smoke one, with the
    /// explicit overrides of `a`.
    pub fn from_args(a: &TrainArgs) -> Recipe {
        let base = if a.smoke {
            Recipe {
                seed: a.seed,
                scenes: 64,
                stage1_steps: 10,
                stage2_steps: 10,
                stage3_steps: 6,
                batch: 4,
                lr: 2e-3,
                weight_decay: 1e-4,
                clip: 10.0,
                ckpt_every: 5,
            }
        } else {
            Recipe {
                seed: a.seed,
                scenes: 16000,
                stage1_steps: 3000,
                stage2_steps: 10000,
                stage3_steps: STAGE3_STEPS,
                batch: 8,
                lr: 1e-3,
                weight_decay: 1e-4,
                clip: 10.0,
                ckpt_every: 500,
            }
        };
        Recipe {
            scenes: a.scenes.unwrap_or(base.scenes),
            stage1_steps: a.stage1_steps.unwrap_or(base.stage1_steps),
            stage2_steps: a.stage2_steps.unwrap_or(base.stage2_steps),
            stage3_steps: a.stage3_steps.unwrap_or(base.stage3_steps),
            batch: a.batch.unwrap_or(base.batch),
            lr: a.lr.unwrap_or(base.lr),
            weight_decay: a.weight_decay.unwrap_or(base.weight_decay),
            clip: a.clip.unwrap_or(base.clip),
            ckpt_every: a.ckpt_every.unwrap_or(base.ckpt_every),
            ..base
        }
    }

    fn total_steps(&self) -> u64 {
        self.stage1_steps + self.stage2_steps + self.stage3_steps
    }

    /// (first global step, length) of stage 1, 2, 3.
    fn stages(&self) -> [(u64, u64); 3] {
        let s2 = self.stage1_steps;
        let s3 = s2 + self.stage2_steps;
        [
            (0, self.stage1_steps),
            (s2, self.stage2_steps),
            (s3, self.stage3_steps),
        ]
    }

    fn stage_of(&self, step: u64) -> u8 {
        let [_, (s2, _), (s3, _)] = self.stages();
        if step < s2 {
            1
        } else if step < s3 {
            2
        } else {
            3
        }
    }

    /// Learning rate of global `step`: per stage, linear warm-up over 5 % of
    /// its steps, then cosine decay to 5 % of the peak (stage 3's peak is
    /// scaled by [`STAGE3_LR_SCALE`]).
    pub fn lr_at(&self, step: u64) -> f64 {
        let stage = self.stage_of(step);
        let (first, n) = self.stages()[usize::from(stage - 1)];
        let i = step - first;
        let peak = if stage == 3 {
            self.lr * STAGE3_LR_SCALE
        } else {
            self.lr
        };
        let warm = (n / 20).max(1);
        if i < warm {
            return peak * (i + 1) as f64 / warm as f64;
        }
        let p = (i - warm) as f64 / (n - warm).max(1) as f64;
        let floor = 0.05;
        peak * (floor + (1.0 - floor) * 0.5 * (1.0 + (std::f64::consts::PI * p).dcos()))
    }

    /// Whether a checkpoint of `self` can be continued under `new`: the same
    /// recipe, or only more stage-3 steps while stage 3 has not started.
    fn continues_as(&self, new: &Recipe, step: u64) -> bool {
        self == new
            || (self.stage3_steps == 0
                && step <= self.stage1_steps + self.stage2_steps
                && Recipe {
                    stage3_steps: new.stage3_steps,
                    ..self.clone()
                } == *new)
    }
}

/// `state.json`: where a checkpoint stands.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct State {
    pub version: u32,
    pub recipe: Recipe,
    /// Steps done in total (stage 1 then stage 2).
    pub step: u64,
    /// Stage whose optimiser `optim.safetensors` holds.
    pub opt_stage: u8,
    /// AdamW step count of that optimiser (bias correction).
    pub opt_t: u64,
    /// Training randomness is stateless: step `s` uses ChaCha8 stream `s` of
    /// seed `rng_seed`, and the sample order of epoch `e` is the permutation
    /// from stream `e` of `order_seed`.
    pub rng_seed: u64,
    pub order_seed: u64,
    pub finished: bool,
}

fn rng_seed(seed: u64) -> u64 {
    splitmix64(seed ^ 0x7A41_4E00_57E9_0001)
}

fn order_seed(seed: u64) -> u64 {
    splitmix64(seed ^ 0x7A41_4E00_0DE5_0002)
}

/// The Train-split samples 0..n of `seed` (parallel, in index order).
pub fn training_samples(seed: u64, n: u64, pb: &ProgressBar) -> Vec<Sample> {
    (0..n)
        .into_par_iter()
        .map(|i| {
            let scene = world::generate(Split::Train, seed, i);
            let s = Sample::from_scene(&scene, sensor_seed(Split::Train, seed, i));
            pb.inc(1);
            s
        })
        .collect()
}

/// Sample indices of global `step`: consecutive slices of per-epoch permutations.
struct Order {
    seed: u64,
    n: usize,
    cache: Option<(u64, Vec<usize>)>,
}

impl Order {
    fn epoch(&mut self, e: u64) -> &[usize] {
        if self.cache.as_ref().map(|c| c.0) != Some(e) {
            let mut rng = ChaCha8Rng::seed_from_u64(self.seed);
            rng.set_stream(e);
            let mut p: Vec<usize> = (0..self.n).collect();
            p.shuffle(&mut rng);
            self.cache = Some((e, p));
        }
        self.cache.as_ref().map(|c| c.1.as_slice()).unwrap_or(&[])
    }

    fn batch(&mut self, step: u64, batch: usize) -> Vec<usize> {
        (0..batch as u64)
            .map(|j| {
                let pos = step * batch as u64 + j;
                let n = self.n as u64;
                self.epoch(pos / n)[(pos % n) as usize]
            })
            .collect()
    }
}

/// Standard normals by Box–Muller from the seeded stream.
pub fn normals(rng: &mut ChaCha8Rng, n: usize) -> Vec<f32> {
    (0..n)
        .map(|_| {
            let u1: f32 = rng.gen_range(1e-7..1.0);
            let u2: f32 = rng.gen();
            (-2.0 * u1.dln()).sqrt() * (std::f32::consts::TAU * u2).dcos()
        })
        .collect()
}

/// A batch as model inputs and targets.
struct Batch {
    raster: Tensor,
    ego: Tensor,
    traj: Tensor,
    seg: Vec<Vec<u8>>,
    boxes: Vec<Vec<AgentBox>>,
}

fn make_batch(samples: &[Sample], idx: &[usize], dev: &Device) -> Result<Batch> {
    let b = idx.len();
    let mut raster = Vec::with_capacity(b * samples[0].raster.len());
    let mut ego = Vec::with_capacity(b * 8);
    let mut traj = Vec::with_capacity(b * TRAJ_POSES * 3);
    for &i in idx {
        let s = &samples[i];
        raster.extend_from_slice(&s.raster);
        ego.extend_from_slice(&s.ego);
        traj.extend(s.expert.poses.iter().flat_map(|p| [p.x, p.y, p.heading]));
    }
    Ok(Batch {
        raster: raster_tensor(&raster, dev)?,
        ego: Tensor::from_vec(ego, (b, samples[0].ego.len()), dev)?,
        traj: Tensor::from_vec(traj, (b, TRAJ_POSES, 3), dev)?,
        seg: idx.iter().map(|&i| samples[i].semantic.clone()).collect(),
        boxes: idx.iter().map(|&i| samples[i].agents.clone()).collect(),
    })
}

/// AdamW (β 0.9 / 0.999, ε 1e-8, decoupled decay on rank ≥ 2 tensors) over
/// named variables, visited in sorted-name order.
pub struct AdamW {
    vars: Vec<(String, Var)>,
    m: Vec<Tensor>,
    v: Vec<Tensor>,
    pub t: u64,
    pub weight_decay: f64,
}

const BETA1: f64 = 0.9;
const BETA2: f64 = 0.999;
const EPS: f64 = 1e-8;

impl AdamW {
    /// Over the parameters of `net` whose name starts with `prefix` ("" = all).
    pub fn new(net: &DiffRefiner, prefix: &str, weight_decay: f64) -> Result<AdamW> {
        let data = net
            .varmap()
            .data()
            .lock()
            .map_err(|_| anyhow::anyhow!("varmap lock"))?;
        let mut vars: Vec<(String, Var)> = data
            .iter()
            .filter(|(n, _)| n.starts_with(prefix))
            .map(|(n, v)| (n.clone(), v.clone()))
            .collect();
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        let m = vars
            .iter()
            .map(|(_, v)| v.zeros_like())
            .collect::<candle_core::Result<Vec<_>>>()?;
        let v = m.clone();
        Ok(AdamW {
            vars,
            m,
            v,
            t: 0,
            weight_decay,
        })
    }

    /// One update; returns the global gradient norm before clipping.
    pub fn step(&mut self, grads: &GradStore, lr: f64, clip: f64) -> Result<f64> {
        let mut sq = 0f64;
        for (_, var) in &self.vars {
            if let Some(g) = grads.get(var.as_tensor()) {
                sq += g.sqr()?.sum_all()?.to_scalar::<f32>()? as f64;
            }
        }
        let norm = sq.sqrt();
        let scale = if clip > 0.0 && norm > clip {
            clip / norm
        } else {
            1.0
        };
        self.t += 1;
        let bc1 = 1.0 - BETA1.dpowi(self.t.min(i32::MAX as u64) as i32);
        let bc2 = 1.0 - BETA2.dpowi(self.t.min(i32::MAX as u64) as i32);
        for (i, (_, var)) in self.vars.iter().enumerate() {
            let Some(g) = grads.get(var.as_tensor()) else {
                continue;
            };
            let g = g.affine(scale, 0.0)?;
            let m = (self.m[i].affine(BETA1, 0.0)? + g.affine(1.0 - BETA1, 0.0)?)?;
            let v = (self.v[i].affine(BETA2, 0.0)? + g.sqr()?.affine(1.0 - BETA2, 0.0)?)?;
            let upd = (m.affine(1.0 / bc1, 0.0)? / (v.affine(1.0 / bc2, 0.0)?.sqrt()? + EPS)?)?;
            let decay = if var.rank() >= 2 {
                1.0 - lr * self.weight_decay
            } else {
                1.0
            };
            let theta = (var.as_tensor().affine(decay, 0.0)? - upd.affine(lr, 0.0)?)?;
            var.set(&theta)?;
            self.m[i] = m;
            self.v[i] = v;
        }
        Ok(norm)
    }

    fn save(&self, path: &Path) -> Result<()> {
        let mut map = HashMap::new();
        for (i, (n, _)) in self.vars.iter().enumerate() {
            map.insert(format!("m.{n}"), self.m[i].clone());
            map.insert(format!("v.{n}"), self.v[i].clone());
        }
        candle_core::safetensors::save(&map, path)?;
        Ok(())
    }

    fn load(&mut self, path: &Path, t: u64) -> Result<()> {
        let map = candle_core::safetensors::load(path, &Device::Cpu)?;
        ensure!(
            map.len() == 2 * self.vars.len(),
            "optimiser state has {} tensors, expected {}",
            map.len(),
            2 * self.vars.len()
        );
        for (i, (n, var)) in self.vars.iter().enumerate() {
            for (k, dst) in [("m", &mut self.m[i]), ("v", &mut self.v[i])] {
                let t = map
                    .get(&format!("{k}.{n}"))
                    .with_context(|| format!("optimiser state lacks {k}.{n}"))?;
                ensure!(t.dims() == var.dims(), "{k}.{n} has shape {:?}", t.dims());
                *dst = t.clone();
            }
        }
        self.t = t;
        Ok(())
    }
}

/// Writes `bytes` to `path` via a temporary file and a rename (a crash never
/// leaves a half-written checkpoint under the real name).
fn write_atomic(path: &Path, write: impl FnOnce(&Path) -> Result<()>) -> Result<()> {
    let tmp = path.with_extension("tmp");
    write(&tmp)?;
    std::fs::rename(&tmp, path).with_context(|| format!("renaming to {}", path.display()))?;
    Ok(())
}

/// Saves the weights plus the anchors as one safetensors file.
pub fn save_model(net: &DiffRefiner, anchors: &Tensor, path: &Path) -> Result<()> {
    let data = net
        .varmap()
        .data()
        .lock()
        .map_err(|_| anyhow::anyhow!("varmap lock"))?;
    let mut map: HashMap<String, Tensor> = data
        .iter()
        .map(|(n, v)| (n.clone(), v.as_tensor().clone()))
        .collect();
    ensure!(
        !map.contains_key(ANCHORS_TENSOR),
        "parameter named {ANCHORS_TENSOR}"
    );
    map.insert(ANCHORS_TENSOR.into(), anchors.clone());
    // safetensors orders tensors by dtype then name: the bytes do not
    // depend on the HashMap's order.
    write_atomic(path, |p| Ok(candle_core::safetensors::save(&map, p)?))
}

fn checkpoint(
    out: &Path,
    net: &DiffRefiner,
    anchors: &Tensor,
    opt: &AdamW,
    state: &State,
) -> Result<()> {
    save_model(net, anchors, &out.join("model.safetensors"))?;
    write_atomic(&out.join("optim.safetensors"), |p| opt.save(p))?;
    // state.json last: it names a complete checkpoint.
    write_atomic(&out.join("state.json"), |p| {
        Ok(std::fs::write(p, serde_json::to_vec_pretty(state)?)?)
    })
}

/// The `train` subcommand: prepare (resume state, data, model), then one
/// `train_step` per global step with its log line and checkpoints.
pub fn run(args: &TrainArgs) -> Result<()> {
    let recipe = Recipe::from_args(args);
    ensure!(
        recipe.scenes as usize >= NUM_ANCHORS,
        "need at least {NUM_ANCHORS} scenes"
    );
    ensure!(recipe.batch > 0 && recipe.total_steps() > 0, "empty recipe");
    let out = &args.out;
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let dev = Device::Cpu;

    let resume_state = read_resume_state(args, &recipe)?;
    if resume_state.as_ref().is_some_and(|s| s.finished) {
        eprintln!("{}: training already finished", out.display());
        return Ok(());
    }

    let t0 = Instant::now();
    let (samples, anchors) = training_data(&recipe, &dev, t0)?;
    let (net, mut opt, mut state) = init_training(&recipe, out, resume_state)?;

    let mut log = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(out.join("log.jsonl"))?;
    let mut order = Order {
        seed: state.order_seed,
        n: samples.len(),
        cache: None,
    };
    let end = args
        .stop_after
        .map_or(recipe.total_steps(), |s| s.min(recipe.total_steps()));
    let style = ProgressStyle::with_template("{prefix} {bar:30} {pos}/{len} {msg}")
        .unwrap_or_else(|_| ProgressStyle::default_bar());
    let mut bar: Option<(u8, ProgressBar)> = None;
    let mut window = (Instant::now(), 0usize);
    while state.step < end {
        let step = state.step;
        let stage = recipe.stage_of(step);
        if stage != state.opt_stage {
            // Stage 2: fresh moments over every parameter.
            opt = AdamW::new(&net, optimised_prefix(stage), recipe.weight_decay)?;
            state.opt_stage = stage;
        }
        update_stage_bar(&mut bar, &style, &recipe, stage, step);

        let data = StepData {
            samples: &samples,
            anchors: &anchors,
            dev: &dev,
        };
        let (l, lr, gnorm) = train_step(&net, &mut opt, &recipe, &state, &mut order, &data)?;
        state.step += 1;
        state.opt_t = opt.t;

        window.1 += recipe.batch;
        log_step(
            &mut log, &bar, &l, &state, stage, step, end, lr, gnorm, window,
        )?;
        if window.0.elapsed().as_secs_f64() > 30.0 {
            window = (Instant::now(), 0);
        }
        checkpoint_if_due(out, &net, &anchors, &opt, &mut state, &recipe, end)?;
    }
    if let Some((_, b)) = bar {
        b.finish();
    }
    eprintln!(
        "{} at step {}/{} in {:.1} s: {}",
        if state.finished {
            "finished"
        } else {
            "stopped"
        },
        state.step,
        recipe.total_steps(),
        t0.elapsed().as_secs_f64(),
        out.join("model.safetensors").display()
    );
    Ok(())
}

/// With `--resume`: the checkpoint's `state.json`, checked against `recipe`
/// (and carried over to it when the run is only extended by stage 3).
fn read_resume_state(args: &TrainArgs, recipe: &Recipe) -> Result<Option<State>> {
    if !args.resume {
        return Ok(None);
    }
    let path = args.out.join("state.json");
    let s: State = serde_json::from_slice(
        &std::fs::read(&path).with_context(|| format!("reading {}", path.display()))?,
    )?;
    ensure!(
        s.version == STATE_VERSION,
        "state.json version {}",
        s.version
    );
    ensure!(
        s.recipe.continues_as(recipe, s.step),
        "--resume with a different recipe: checkpoint {:?}, now {:?}",
        s.recipe,
        recipe
    );
    // An extension by stage 3 (same stages 1-2, so the same weights so
    // far) continues where the shorter run ended.
    Ok(Some(State {
        finished: s.step == recipe.total_steps(),
        recipe: recipe.clone(),
        ..s
    }))
}

/// The training samples (generated into memory) and their k-means anchors.
fn training_data(recipe: &Recipe, dev: &Device, t0: Instant) -> Result<(Vec<Sample>, Tensor)> {
    let pb = ProgressBar::new(recipe.scenes).with_style(
        ProgressStyle::with_template("generate {bar:30} {pos}/{len} scenes {per_sec} eta {eta}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let samples = training_samples(recipe.seed, recipe.scenes, &pb);
    pb.finish_and_clear();
    let trajs: Vec<_> = samples.iter().map(|s| s.expert).collect();
    let anchors = anchors::to_tensor(
        &anchors::from_trajectories(&trajs, rng_seed(recipe.seed)),
        dev,
    )?;
    eprintln!(
        "{} training scenes and anchors in {:.1} s",
        samples.len(),
        t0.elapsed().as_secs_f64()
    );
    Ok((samples, anchors))
}

/// The parameters stage `stage` optimises (by name prefix; "" = all).
fn optimised_prefix(stage: u8) -> &'static str {
    match stage {
        1 => "perception.",
        2 => "",
        _ => "refiner.",
    }
}

/// The loss weights of stage `stage`.
fn stage_loss_weights(stage: u8) -> LossWeights {
    match stage {
        1 => LossWeights {
            proposal: 0.0,
            refine: 0.0,
            ..LossWeights::default()
        },
        2 => LossWeights::default(),
        _ => LossWeights {
            proposal: 0.0,
            seg: 0.0,
            agent_cls: 0.0,
            agent_box: 0.0,
            ..LossWeights::default()
        },
    }
}

/// The model, its optimiser and the training state: fresh from the seed, or
/// the checkpoint in `out` when resuming.
fn init_training(
    recipe: &Recipe,
    out: &Path,
    resume_state: Option<State>,
) -> Result<(DiffRefiner, AdamW, State)> {
    let mut net = DiffRefiner::new(recipe.seed)?;
    let mut state = State {
        version: STATE_VERSION,
        recipe: recipe.clone(),
        step: 0,
        opt_stage: 1,
        opt_t: 0,
        rng_seed: rng_seed(recipe.seed),
        order_seed: order_seed(recipe.seed),
        finished: false,
    };
    let mut opt = AdamW::new(&net, optimised_prefix(1), recipe.weight_decay)?;
    if let Some(s) = resume_state {
        net.load(&out.join("model.safetensors"))?;
        opt = AdamW::new(&net, optimised_prefix(s.opt_stage), recipe.weight_decay)?;
        opt.load(&out.join("optim.safetensors"), s.opt_t)?;
        eprintln!("resuming {} at step {}", out.display(), s.step);
        state = s;
    }
    Ok((net, opt, state))
}

/// Starts a new progress bar when `stage` begins (or on resume).
fn update_stage_bar(
    bar: &mut Option<(u8, ProgressBar)>,
    style: &ProgressStyle,
    recipe: &Recipe,
    stage: u8,
    step: u64,
) {
    if bar.as_ref().map(|b| b.0) == Some(stage) {
        return;
    }
    if let Some((_, b)) = bar.take() {
        b.finish();
    }
    let (first, len) = recipe.stages()[usize::from(stage - 1)];
    let b = ProgressBar::new(len)
        .with_style(style.clone())
        .with_prefix(match stage {
            1 => "stage 1 perception",
            2 => "stage 2 end-to-end",
            _ => "stage 3 multi-step",
        });
    b.set_position(step - first);
    *bar = Some((stage, b));
}

/// What every step reads: the samples, the anchors and the device.
struct StepData<'a> {
    samples: &'a [Sample],
    anchors: &'a Tensor,
    dev: &'a Device,
}

/// One optimiser step at global step `state.step`: its batch, its noise and
/// timesteps (ChaCha8 stream `step` of `state.rng_seed`), forward, losses,
/// backward, AdamW. Returns the losses, the learning rate and the gradient
/// norm before clipping.
fn train_step(
    net: &DiffRefiner,
    opt: &mut AdamW,
    recipe: &Recipe,
    state: &State,
    order: &mut Order,
    data: &StepData<'_>,
) -> Result<(Losses, f64, f64)> {
    let step = state.step;
    let stage = recipe.stage_of(step);
    let mut rng = ChaCha8Rng::seed_from_u64(state.rng_seed);
    rng.set_stream(step);
    let idx = order.batch(step, recipe.batch);
    let b = make_batch(data.samples, &idx, data.dev)?;
    let noise = normals(&mut rng, recipe.batch * NUM_ANCHORS * TRAJ_POSES * 2);
    let noise = Tensor::from_vec(noise, (recipe.batch, NUM_ANCHORS, TRAJ_POSES, 2), data.dev)?;
    let mode = if stage == 3 {
        RefineMode::Unrolled {
            steps: rng.gen_range(1..=DDIM_MAX_STEPS),
            noise,
            noised: (0..recipe.batch).map(|_| rng.gen_bool(0.5)).collect(),
        }
    } else {
        RefineMode::Train {
            timesteps: (0..recipe.batch)
                .map(|_| rng.gen_range(0..DDIM_TRUNC_STEPS))
                .collect(),
            noise,
        }
    };
    let o = net.forward(&b.raster, &b.ego, data.anchors, &mode)?;
    let l = losses(
        &o,
        data.anchors,
        &Targets {
            traj: &b.traj,
            seg: &b.seg,
            boxes: &b.boxes,
        },
        &stage_loss_weights(stage),
    )?;
    let grads = l.total.backward()?;
    let lr = recipe.lr_at(step);
    let gnorm = opt.step(&grads, lr, recipe.clip)?;
    Ok((l, lr, gnorm))
}

/// The step's `log.jsonl` record and progress message; fails on a
/// non-finite loss. `window` = (start, samples since) for the throughput.
#[allow(clippy::too_many_arguments)]
fn log_step(
    log: &mut std::fs::File,
    bar: &Option<(u8, ProgressBar)>,
    l: &Losses,
    state: &State,
    stage: u8,
    step: u64,
    end: u64,
    lr: f64,
    gnorm: f64,
    window: (Instant, usize),
) -> Result<()> {
    let sc = |t: &Tensor| t.to_scalar::<f32>().unwrap_or(f32::NAN);
    let total = sc(&l.total);
    ensure!(total.is_finite(), "loss is {total} at step {step}");
    let sps = window.1 as f64 / window.0.elapsed().as_secs_f64().max(1e-9);
    let rec = serde_json::json!({
        "step": state.step, "stage": stage, "lr": lr, "total": total,
        "seg": sc(&l.seg), "agent_cls": sc(&l.agent_cls), "agent_box": sc(&l.agent_box),
        "proposal_reg": sc(&l.proposal_reg), "proposal_cls": sc(&l.proposal_cls),
        "refine_reg": sc(&l.refine_reg), "refine_cls": sc(&l.refine_cls),
        "grad_norm": gnorm, "samples_per_s": sps,
    });
    writeln!(log, "{rec}")?;
    if let Some((_, pb)) = bar {
        pb.inc(1);
        pb.set_message(format!(
            "loss {total:.3} seg {:.3} ag {:.3}/{:.3} prop {:.3}/{:.3} ref {:.3}/{:.3} | {sps:.1} samples/s",
            sc(&l.seg),
            sc(&l.agent_cls),
            sc(&l.agent_box),
            sc(&l.proposal_reg),
            sc(&l.proposal_cls),
            sc(&l.refine_reg),
            sc(&l.refine_cls),
        ));
        if pb.is_hidden() && (state.step.is_multiple_of(25) || state.step == end) {
            eprintln!("step {} stage {stage} {}", state.step, pb.message());
        }
    }
    Ok(())
}

/// After a step: marks the run finished at the last step, and checkpoints
/// every `ckpt_every` steps, at each stage's end and at `end`, keeping the
/// model of each of the first two stages' ends (stage2 = the paper's recipe).
fn checkpoint_if_due(
    out: &Path,
    net: &DiffRefiner,
    anchors: &Tensor,
    opt: &AdamW,
    state: &mut State,
    recipe: &Recipe,
    end: u64,
) -> Result<()> {
    let stage_end = state.step == recipe.stage1_steps
        || state.step == recipe.stage1_steps + recipe.stage2_steps
        || state.step == recipe.total_steps();
    state.finished = state.step == recipe.total_steps();
    if state.step.is_multiple_of(recipe.ckpt_every.max(1)) || stage_end || state.step == end {
        checkpoint(out, net, anchors, opt, state)?;
        for (k, (first, len)) in recipe.stages().into_iter().enumerate().take(2) {
            if state.step == first + len {
                std::fs::copy(
                    out.join("model.safetensors"),
                    out.join(format!("stage{}.safetensors", k + 1)),
                )?;
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tmp(name: &str) -> PathBuf {
        let d =
            std::env::temp_dir().join(format!("diffrefiner-train-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        d
    }

    fn smoke(out: &Path) -> TrainArgs {
        TrainArgs {
            out: out.to_path_buf(),
            seed: 3,
            smoke: true,
            ..TrainArgs::default()
        }
    }

    fn read(p: PathBuf) -> Vec<u8> {
        std::fs::read(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
    }

    /// An interrupted + resumed smoke run reaches the same bytes as an
    /// uninterrupted one (so the run is also reproducible), so does a run
    /// without stage 3 extended by it, and the stages train what they should.
    #[test]
    fn resume_reproduces_uninterrupted_run() {
        let (a, b, c) = (tmp("full"), tmp("split"), tmp("extended"));
        run(&smoke(&a)).unwrap();
        let half = TrainArgs {
            stop_after: Some(7),
            ..smoke(&b)
        };
        run(&half).unwrap();
        let st: State = serde_json::from_slice(&read(b.join("state.json"))).unwrap();
        assert_eq!((st.step, st.finished), (7, false));
        run(&TrainArgs {
            resume: true,
            ..smoke(&b)
        })
        .unwrap();
        // Stages 1-2 only, then the same run given its stage 3.
        run(&TrainArgs {
            stage3_steps: Some(0),
            ..smoke(&c)
        })
        .unwrap();
        let st: State = serde_json::from_slice(&read(c.join("state.json"))).unwrap();
        assert_eq!((st.step, st.finished), (20, true));
        run(&TrainArgs {
            resume: true,
            ..smoke(&c)
        })
        .unwrap();
        for f in [
            "model.safetensors",
            "optim.safetensors",
            "stage1.safetensors",
            "stage2.safetensors",
            "state.json",
        ] {
            assert!(read(a.join(f)) == read(b.join(f)), "{f} differs");
            assert!(read(a.join(f)) == read(c.join(f)), "{f} differs (extended)");
        }
        let st: State = serde_json::from_slice(&read(a.join("state.json"))).unwrap();
        assert!(st.finished && st.step == 26 && st.opt_stage == 3);

        // Stage 1 moved perception only; stage 2 moved the planner too.
        let init_net = DiffRefiner::new(3).unwrap();
        let init: HashMap<String, Tensor> = init_net
            .varmap()
            .data()
            .lock()
            .unwrap()
            .iter()
            .map(|(n, v)| (n.clone(), v.as_tensor().clone()))
            .collect();
        let s1 =
            candle_core::safetensors::load(a.join("stage1.safetensors"), &Device::Cpu).unwrap();
        let s2 =
            candle_core::safetensors::load(a.join("stage2.safetensors"), &Device::Cpu).unwrap();
        let fin =
            candle_core::safetensors::load(a.join("model.safetensors"), &Device::Cpu).unwrap();
        let same = |x: &Tensor, y: &Tensor| {
            x.flatten_all().unwrap().to_vec1::<f32>().unwrap()
                == y.flatten_all().unwrap().to_vec1::<f32>().unwrap()
        };
        for (n, t0) in init.iter().filter(|(n, _)| !n.starts_with("perception.")) {
            assert!(same(t0, &s1[n]), "{n} changed in stage 1");
        }
        assert!(!same(
            &init["perception.encoder.conv1.weight"],
            &s1["perception.encoder.conv1.weight"]
        ));
        let planner_moved = init
            .iter()
            .filter(|(n, _)| n.starts_with("refiner.") || n.starts_with("proposal."))
            .filter(|(n, t0)| !same(t0, &s2[n.as_str()]))
            .count();
        assert!(planner_moved > 0, "stage 2 did not train the planner");
        // Stage 3 moved the refiner only.
        let mut refiner_moved = 0;
        for (n, t2) in &s2 {
            if n.starts_with("refiner.") {
                refiner_moved += usize::from(!same(t2, &fin[n]));
            } else {
                assert!(same(t2, &fin[n]), "{n} changed in stage 3");
            }
        }
        assert!(refiner_moved > 0, "stage 3 did not train the refiner");
        // The stored anchors are the k-means of the training experts.
        let pb = ProgressBar::hidden();
        let trajs: Vec<_> = training_samples(3, 64, &pb)
            .iter()
            .map(|s| s.expert)
            .collect();
        let want = anchors::from_trajectories(&trajs, rng_seed(3));
        let got = fin[ANCHORS_TENSOR]
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        assert_eq!(got, want.as_flattened().as_flattened());
        for d in [a, b, c] {
            let _ = std::fs::remove_dir_all(&d);
        }
    }

    #[test]
    fn resume_refuses_another_recipe() {
        let d = tmp("recipe");
        run(&TrainArgs {
            stop_after: Some(1),
            scenes: Some(24),
            ..smoke(&d)
        })
        .unwrap();
        let err = run(&TrainArgs {
            resume: true,
            scenes: Some(24),
            lr: Some(1e-2),
            ..smoke(&d)
        })
        .unwrap_err();
        assert!(err.to_string().contains("different recipe"), "{err}");
        let _ = std::fs::remove_dir_all(&d);
    }

    #[test]
    fn order_visits_every_sample_once_per_epoch() {
        let mut o = Order {
            seed: 5,
            n: 10,
            cache: None,
        };
        // Batch 4 over 10 samples: steps 0..5 cover two epochs exactly.
        let all: Vec<usize> = (0..5).flat_map(|s| o.batch(s, 4)).collect();
        for e in all.chunks(10) {
            let mut e = e.to_vec();
            e.sort();
            assert_eq!(e, (0..10).collect::<Vec<_>>());
        }
        assert_ne!(all[..10], all[10..]);
    }

    #[test]
    fn lr_schedule_warms_up_and_decays_per_stage() {
        let r = Recipe::from_args(&TrainArgs::default());
        assert!(r.lr_at(0) < 0.1 * r.lr);
        let warm = r.stage1_steps / 20;
        assert!((r.lr_at(warm) - r.lr).abs() < 1e-12);
        assert!((r.lr_at(r.stage1_steps - 1) - 0.05 * r.lr).abs() < 1e-3 * r.lr);
        assert!(r.lr_at(r.stage1_steps) < 0.1 * r.lr);
        let s3 = r.stage1_steps + r.stage2_steps;
        assert!((r.lr_at(s3 - 1) - 0.05 * r.lr).abs() < 1e-3 * r.lr);
        // Stage 3 warms up again to its scaled peak and decays.
        assert!(r.lr_at(s3) < 0.1 * r.lr);
        let peak3 = r.lr * STAGE3_LR_SCALE;
        assert!((r.lr_at(s3 + r.stage3_steps / 20) - peak3).abs() < 1e-12);
        assert!((r.lr_at(r.total_steps() - 1) - 0.05 * peak3).abs() < 1e-3 * peak3);
    }

    #[test]
    fn resume_may_add_stage3_only_before_it_starts() {
        let r = Recipe::from_args(&TrainArgs::default());
        let old = Recipe {
            stage3_steps: 0,
            ..r.clone()
        };
        let two = r.stage1_steps + r.stage2_steps;
        assert!(old.continues_as(&r, two) && old.continues_as(&r, 5));
        assert!(r.continues_as(&r, two + 3));
        let other = Recipe {
            lr: 0.5,
            ..r.clone()
        };
        assert!(!old.continues_as(&other, two));
        let started = Recipe {
            stage3_steps: 4,
            ..r.clone()
        };
        assert!(!started.continues_as(&r, two + 2));
    }
}
