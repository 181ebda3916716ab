//! Plans one scene with the runtime and prints the selected trajectory,
//! the candidates' scores and the timing (median of several runs).
//!
//! ```text
//! cargo run --release --example plan -- [--weights F] [--scene F] [--json] [--steps N]
//! cargo run --release --example plan -- --hash [--weights F] [--scene F] [--steps N]
//! ```
//!
//! `--weights`: a weight blob (default `weights/diffrefiner-int8.bin` when
//! it exists, else `weights/diffrefiner-f32.bin`). `--scene`: a scene input
//! blob with tensors `raster` (I8 [2, 128, 128], the raster's u8 bytes) and
//! `ego` (F32 [12], `EgoStatus::features`: motion, command, traffic signal),
//! default `weights/demo/straight.bin`. A file of another configuration (the
//! 8-value ego of before the signal features) is refused with a hint to
//! rewrite it with `diffrefiner-train input`.
//! `--hash`: only `scene=<name> hash=<hex>` (`Plan::output_hash`) per scene,
//! for `--scene` or else every demo scene in the firmware's order
//! (`firmware/demo`): with the default int8 weights and 1 step, the lines
//! the Cortex-M7 firmware prints (`scripts/qemu-cortex-m7.sh`) minus the
//! instruction and stack counts.

#[path = "../../firmware/demo/mod.rs"]
mod demo;

use clap::Parser;
use diffrefiner::{
    EgoStatus, Int8Workspace, Model, PlanOptions, Planner, PlannerWorkspace, Workspace,
};
use std::path::PathBuf;
use std::time::Instant;

#[derive(Parser)]
#[command(about = "Plan one scene with the diffrefiner runtime")]
struct Args {
    /// Weight blob (default: weights/diffrefiner-int8.bin if present, else weights/diffrefiner-f32.bin).
    #[arg(long)]
    weights: Option<PathBuf>,
    /// Scene input blob (`raster` I8 [2,128,128], `ego` F32 [12]; default:
    /// weights/demo/straight.bin, with --hash every demo scene).
    #[arg(long)]
    scene: Option<PathBuf>,
    /// Print one JSON object instead of text.
    #[arg(long)]
    json: bool,
    /// DDIM refinement steps (1..=5).
    #[arg(long, default_value_t = 1)]
    steps: usize,
    /// Print only `scene=<name> hash=<hex>` per scene (no timing).
    #[arg(long, conflicts_with = "json")]
    hash: bool,
    /// Timed runs (the median is reported).
    #[arg(long, default_value_t = 11)]
    runs: usize,
}

fn default_weights() -> PathBuf {
    let int8 = PathBuf::from("weights/diffrefiner-int8.bin");
    if int8.exists() {
        int8
    } else {
        PathBuf::from("weights/diffrefiner-f32.bin")
    }
}

fn read(path: &PathBuf) -> Result<Vec<u8>, String> {
    std::fs::read(path).map_err(|e| format!("reading {}: {e}", path.display()))
}

/// The scene's raster bytes and ego status.
fn scene(bytes: &[u8]) -> Result<(&[u8], EgoStatus), String> {
    use diffrefiner::format::FormatError;
    use diffrefiner::Error;
    demo::scene_input(bytes).map_err(|e| match e {
        // Input files carry the config fingerprint and the ego length: an
        // old file fails on either, which alone would read as a weights problem.
        Error::Format(
            FormatError::FingerprintMismatch { .. } | FormatError::ShapeMismatch { .. },
        ) => {
            format!(
                "scene blob: {e}: an input file of another configuration (before the \
                 traffic-signal features its ego had 8 values, now {}); rewrite it with \
                 `diffrefiner-train input`",
                diffrefiner::config::EGO_STATUS_LEN
            )
        }
        e => format!("scene blob: {e}"),
    })
}

/// `--hash`: one `scene=<name> hash=<hex>` line per scene.
fn print_hashes(args: &Args, planner: &mut Planner<'_, '_, '_>) -> Result<(), String> {
    let inputs: Vec<(String, Vec<u8>)> = match &args.scene {
        Some(path) => {
            let name = path.file_stem().unwrap_or_default().to_string_lossy();
            vec![(name.into_owned(), read(path)?)]
        }
        None => demo::scenes()
            .iter()
            .map(|s| (s.name.to_owned(), s.input.to_vec()))
            .collect(),
    };
    let opts = PlanOptions {
        ddim_steps: args.steps,
    };
    for (name, bytes) in &inputs {
        let (raster, ego) = scene(bytes)?;
        let p = planner
            .plan(raster, &ego, &opts)
            .map_err(|e| format!("{name}: {e}"))?;
        println!("scene={name} hash={:016x}", p.output_hash());
    }
    Ok(())
}

/// Median of `runs` timings of `f`, in microseconds.
fn median_us(
    runs: usize,
    mut f: impl FnMut() -> Result<(), diffrefiner::Error>,
) -> Result<f64, String> {
    let mut t = Vec::with_capacity(runs);
    for _ in 0..runs.max(1) {
        let start = Instant::now();
        f().map_err(|e| e.to_string())?;
        t.push(start.elapsed().as_secs_f64() * 1e6);
    }
    t.sort_by(f64::total_cmp);
    Ok(t[t.len() / 2])
}

fn run(args: &Args) -> Result<(), String> {
    diffrefiner_tools::isa_from_env()?;
    let wpath = args.weights.clone().unwrap_or_else(default_weights);
    let weights = read(&wpath)?;
    let load = Instant::now();
    let model = Model::from_bytes(&weights).map_err(|e| format!("{}: {e}", wpath.display()))?;
    let load_us = load.elapsed().as_secs_f64() * 1e6;
    // The int8 path plans in an int8 workspace.
    let (mut float_ws, mut int8_ws);
    let ws = if model.is_int8() {
        int8_ws = Box::new(Int8Workspace::new());
        PlannerWorkspace::Int8(&mut int8_ws)
    } else {
        float_ws = Box::new(Workspace::new());
        PlannerWorkspace::Float(&mut float_ws)
    };
    let mut planner = Planner::new(&model, ws).map_err(|e| e.to_string())?;
    go(args, &wpath, &mut planner, load_us)
}

fn go(
    args: &Args,
    wpath: &std::path::Path,
    planner: &mut Planner<'_, '_, '_>,
    load_us: f64,
) -> Result<(), String> {
    if args.hash {
        return print_hashes(args, planner);
    }
    let model = planner.model();
    let scene_path = args
        .scene
        .clone()
        .unwrap_or_else(|| PathBuf::from("weights/demo/straight.bin"));
    let scene_bytes = read(&scene_path)?;
    let (raster, ego) = scene(&scene_bytes)?;
    let opts = PlanOptions {
        ddim_steps: args.steps,
    };
    let p = planner
        .plan(raster, &ego, &opts)
        .map_err(|e| e.to_string())?;

    let runs = args.runs;
    let plan_us = median_us(runs, || planner.plan(raster, &ego, &opts).map(|_| ()))?;
    let perc_us = median_us(runs, || planner.perception(raster, &ego))?;
    let prop_us = median_us(runs, || planner.proposal())?;
    let refine_us = median_us(runs, || planner.refine(&opts).map(|_| ()))?;

    let best = p.trajectory();
    // The runtime safety filter's verdict on this plan (docs/RUNTIME.md).
    let verdict = match (planner.seg_argmax(), planner.agents()) {
        (Some(seg), Some(agents)) => Some(diffrefiner::safety::filter(&p, seg, &agents)),
        _ => None,
    };
    if args.json {
        let safety = verdict.map(|v| {
            serde_json::json!({
                "choice": match v.choice {
                    diffrefiner::safety::Choice::Candidate(i) => serde_json::json!(i),
                    diffrefiner::safety::Choice::Brake => serde_json::json!("brake"),
                },
                "off_road": v.rejected.off_road,
                "collision": v.rejected.collision,
            })
        });
        let cand: Vec<Vec<[f32; 3]>> = p
            .candidates
            .iter()
            .map(|t| t.poses.iter().map(|q| [q.x, q.y, q.heading]).collect())
            .collect();
        let agents: Vec<serde_json::Value> = planner
            .agents()
            .unwrap_or_default()
            .iter()
            .map(|a| {
                serde_json::json!({
                    "x": a.x, "y": a.y, "heading": a.heading, "length": a.length,
                    "width": a.width, "speed": a.speed, "class": format!("{:?}", a.class),
                    "confidence": a.confidence(),
                })
            })
            .collect();
        let out = serde_json::json!({
            "weights": wpath.display().to_string(),
            "scene": scene_path.display().to_string(),
            "dtype": format!("{:?}", model.dtype()),
            "steps": p.steps,
            "selected": p.selected,
            "trajectory": cand[p.selected],
            "candidates": cand,
            "scores": p.scores,
            "agents": agents,
            "safety_filter": safety,
            "workspace_bytes": model.workspace_bytes(),
            "weights_bytes": model.weights_bytes(),
            "timing_us": {
                "load": load_us,
                "plan": plan_us,
                "perception": perc_us,
                "proposal": prop_us,
                "refine": refine_us,
                "runs": runs,
            },
        });
        println!("{out}");
        return Ok(());
    }
    println!(
        "weights {} ({:?}, {} bytes), scene {}, {} DDIM step(s)",
        wpath.display(),
        model.dtype(),
        model.weights_bytes(),
        scene_path.display(),
        p.steps
    );
    println!(
        "ego: v = ({:.2}, {:.2}) m/s, a = ({:.2}, {:.2}) m/s², command {:?}, signal {:?} (stop line {:.1} m)",
        ego.velocity[0],
        ego.velocity[1],
        ego.acceleration[0],
        ego.acceleration[1],
        ego.command,
        ego.signal.state,
        ego.signal.stop_distance_m
    );
    println!(
        "selected candidate {} (score {:.4}):",
        p.selected, p.scores[p.selected]
    );
    for (i, q) in best.poses.iter().enumerate() {
        println!(
            "  t = {:.1} s: x {:7.2} m, y {:6.2} m, heading {:6.3} rad",
            (i + 1) as f32 * diffrefiner::config::TRAJ_DT,
            q.x,
            q.y,
            q.heading
        );
    }
    if let Some(v) = verdict {
        let rejected = v.rejected.any().count_ones();
        match v.choice {
            diffrefiner::safety::Choice::Candidate(i) if i == p.selected => println!(
                "safety filter: keeps candidate {i} ({rejected} of 20 rejected: off the predicted road {:#07x}, into a detection {:#07x})",
                v.rejected.off_road, v.rejected.collision
            ),
            diffrefiner::safety::Choice::Candidate(i) => println!(
                "safety filter: would follow candidate {i} instead ({rejected} of 20 rejected: off the predicted road {:#07x}, into a detection {:#07x})",
                v.rejected.off_road, v.rejected.collision
            ),
            diffrefiner::safety::Choice::Brake => {
                println!("safety filter: every candidate rejected, would brake")
            }
        }
    }
    let scores: Vec<String> = p.scores.iter().map(|s| format!("{s:.3}")).collect();
    println!("scores: [{}]", scores.join(", "));
    println!("workspace {} bytes", model.workspace_bytes());
    println!(
        "timing (median of {runs}): plan {plan_us:.0} µs = perception {perc_us:.0} + proposal {prop_us:.0} + refine {refine_us:.0}; load {load_us:.0} µs"
    );
    Ok(())
}

fn main() {
    let args = Args::parse();
    if let Err(e) = run(&args) {
        eprintln!("error: {e}");
        std::process::exit(1);
    }
}
