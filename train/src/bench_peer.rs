//! `diffrefiner-train bench-peer`: the runtime against its peer, candle,
//! timed interleaved on the same input (one reference scene): candle's f32
//! forward pass (batch 1, 1 DDIM step) on one thread and on the default
//! thread count, and the core's f32, f16 and (when its blob loads) int8
//! plans. Medians of `--runs` rounds; each round times every path once, so
//! load changes on a shared machine hit all paths alike.
//!
//! Threads: candle runs its convolutions on rayon (`par_iter`) and its
//! matmuls on `gemm` with `candle_core::utils::get_num_threads()`, which
//! reads `RAYON_NUM_THREADS` on every call. The 1-thread runs therefore
//! execute inside a dedicated 1-thread rayon pool with `RAYON_NUM_THREADS=1`;
//! the default runs inside a pool of `available_parallelism()` threads with
//! the variable set to that count.
//!
//! The text output adds MACs per stage (`model::cost::network_cost`) and the
//! achieved MAC/cycle, cycles = time × the clock from `/proc/cpuinfo`
//! (`cpu MHz`, first core; a nominal figure under a hypervisor).

use crate::export::LoadedModel;
use crate::model::cost::network_cost;
use crate::reference::Reference;
use anyhow::{ensure, Context};
use clap::Args;
use diffrefiner::kernels::opt::isa;
use diffrefiner::{EgoStatus, Model, PlanOptions};
use std::path::{Path, PathBuf};
use std::time::Instant;

// The workspace of the type each model plans in, shared with the benches.
#[path = "../../tools/benches/common/any_ws.rs"]
mod any_ws;
use any_ws::AnyWorkspace;

#[derive(Args, Debug)]
pub struct BenchPeerArgs {
    /// Print one JSON object (keys candle_f32_1t_us, candle_f32_us, core_f32_us,
    /// core_f16_us, core_int8_us, int8_speedup_vs_candle_1t; null where a path is missing).
    #[arg(long)]
    pub json: bool,
    /// Timed rounds (medians are reported).
    #[arg(long, default_value_t = 21)]
    pub runs: usize,
    /// F32 weight blob (candle and the core's f32 path; the f16 blob is derived from it).
    #[arg(long, default_value = "weights/diffrefiner-f32.bin")]
    pub weights: PathBuf,
    /// Int8 weight blob (skipped when absent or when the runtime cannot plan it).
    #[arg(long, default_value = "weights/diffrefiner-int8.bin")]
    pub int8: PathBuf,
    /// Reference file with the input scenes.
    #[arg(long, default_value = "weights/reference.bin")]
    pub reference: PathBuf,
    /// Scene index in the reference file.
    #[arg(long, default_value_t = 0)]
    pub scene: usize,
    /// Only write the f16 blob (`LoadedModel::to_blob_f16`) to this path, for `cargo bench`.
    #[arg(long)]
    pub write_f16: Option<PathBuf>,
}

/// Per-round timings (µs) of one core path.
struct CorePath {
    label: &'static str,
    plan: Vec<f64>,
    stages: [Vec<f64>; 3],
}

fn us(start: Instant) -> f64 {
    start.elapsed().as_secs_f64() * 1e6
}

/// Median of the timings (`None` when empty).
pub fn median(v: &[f64]) -> Option<f64> {
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    s.get(s.len() / 2).copied()
}

/// `cpu MHz` of the first core in `/proc/cpuinfo`.
pub fn cpu_mhz() -> Option<f64> {
    let text = std::fs::read_to_string("/proc/cpuinfo").ok()?;
    text.lines()
        .find(|l| l.starts_with("cpu MHz"))
        .and_then(|l| l.split(':').nth(1)?.trim().parse().ok())
}

fn int8_blob(path: &Path, raster: &[u8], ego: &EgoStatus) -> Option<Vec<u8>> {
    let bytes = std::fs::read(path).ok()?;
    let ok = Model::from_bytes(&bytes)
        .and_then(|m| AnyWorkspace::for_model(&m).plan(&m, raster, ego, &PlanOptions::default()));
    match ok {
        Ok(_) => Some(bytes),
        Err(e) => {
            eprintln!(
                "note: {} does not plan here ({e}); int8 = null",
                path.display()
            );
            None
        }
    }
}

fn pool(threads: usize) -> anyhow::Result<rayon::ThreadPool> {
    Ok(rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()?)
}

pub fn run(args: &BenchPeerArgs) -> anyhow::Result<()> {
    let loaded = LoadedModel::from_blob_file(&args.weights)?;
    if let Some(out) = &args.write_f16 {
        std::fs::write(out, loaded.to_blob_f16()?)
            .with_context(|| format!("writing {}", out.display()))?;
        println!("wrote {}", out.display());
        return Ok(());
    }
    let rbytes = std::fs::read(&args.reference)
        .with_context(|| format!("reading {}", args.reference.display()))?;
    let reference = Reference::from_blob(&rbytes)?;
    let rec = reference
        .scenes
        .get(args.scene)
        .with_context(|| format!("no scene {} in {}", args.scene, args.reference.display()))?;
    let ego = EgoStatus::from_features(&rec.ego).map_err(|e| anyhow::anyhow!("ego: {e:?}"))?;
    let opts = PlanOptions { ddim_steps: 1 };

    let mut blobs = vec![
        ("f32", std::fs::read(&args.weights)?),
        ("f16", loaded.to_blob_f16()?),
    ];
    if let Some(b) = int8_blob(&args.int8, &rec.raster, &ego) {
        blobs.push(("int8", b));
    }
    let models: Vec<Model<'_>> = blobs
        .iter()
        .map(|(_, b)| Model::from_bytes(b))
        .collect::<Result<_, _>>()
        .map_err(|e| anyhow::anyhow!("runtime load: {e}"))?;
    let mut paths: Vec<CorePath> = blobs.iter().map(|(l, _)| CorePath::new(l)).collect();
    let mut wss: Vec<AnyWorkspace> = models.iter().map(AnyWorkspace::for_model).collect();

    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    let (pool1, pooln) = (pool(1)?, pool(threads)?);
    let candle = |p: &rayon::ThreadPool, t: usize| -> anyhow::Result<f64> {
        // Read by candle at each matmul; set while no candle work runs.
        std::env::set_var("RAYON_NUM_THREADS", t.to_string());
        let start = Instant::now();
        let out = p.install(|| loaded.infer(&rec.raster, &[rec.ego], &[1]))?;
        let t = us(start);
        ensure!(out.len() == 1, "candle returned {} scenes", out.len());
        Ok(t)
    };
    // Warm-up: first calls page in weights and build candle's pools.
    candle(&pool1, 1)?;
    candle(&pooln, threads)?;
    let (mut c1, mut cn) = (Vec::new(), Vec::new());
    for _ in 0..args.runs.max(1) {
        c1.push(candle(&pool1, 1)?);
        cn.push(candle(&pooln, threads)?);
        for ((p, m), ws) in paths.iter_mut().zip(&models).zip(&mut wss) {
            let start = Instant::now();
            ws.plan(m, &rec.raster, &ego, &opts)?;
            p.plan.push(us(start));
            let start = Instant::now();
            ws.perception(m, &rec.raster, &ego)?;
            p.stages[0].push(us(start));
            let start = Instant::now();
            ws.proposal(m)?;
            p.stages[1].push(us(start));
            let start = Instant::now();
            ws.refine(m, &opts)?;
            p.stages[2].push(us(start));
        }
    }
    std::env::remove_var("RAYON_NUM_THREADS");

    let core = |label: &str| {
        paths
            .iter()
            .find(|p| p.label == label)
            .and_then(|p| median(&p.plan))
    };
    let (c1m, cnm) = (median(&c1), median(&cn));
    let int8_speedup = match (c1m, core("int8")) {
        (Some(c), Some(i)) if i > 0.0 => Some(c / i),
        _ => None,
    };
    if args.json {
        let out = serde_json::json!({
            "candle_f32_1t_us": c1m,
            "candle_f32_us": cnm,
            "core_f32_us": core("f32"),
            "core_f16_us": core("f16"),
            "core_int8_us": core("int8"),
            "int8_speedup_vs_candle_1t": int8_speedup,
            // The level the core's kernels ran (DIFFREFINER_ISA caps it).
            "isa": isa::detected().name(),
            "isa_machine": isa::machine().name(),
        });
        println!("{out}");
        return Ok(());
    }
    let fmt = |v: Option<f64>| v.map_or("n/a".to_string(), |v| format!("{v:.0}"));
    println!(
        "scene {} of {}, batch 1, 1 DDIM step, median of {} interleaved rounds (µs)",
        args.scene,
        args.reference.display(),
        args.runs.max(1)
    );
    println!(
        "core instruction set {} (machine: {}; DIFFREFINER_ISA caps it)",
        isa::detected(),
        isa::machine()
    );
    println!("candle f32, 1 thread      {:>9}", fmt(c1m));
    println!("candle f32, {threads} threads     {:>9}", fmt(cnm));
    for p in &paths {
        let speed = c1m.zip(median(&p.plan)).map(|(c, t)| c / t);
        println!(
            "core {:<5} plan           {:>9}   ({} × candle 1-thread)",
            p.label,
            fmt(median(&p.plan)),
            speed.map_or("n/a".into(), |s| format!("{s:.2}"))
        );
    }
    print_macs(&paths);
    Ok(())
}

impl CorePath {
    fn new(label: &'static str) -> Self {
        Self {
            label,
            plan: Vec::new(),
            stages: [Vec::new(), Vec::new(), Vec::new()],
        }
    }
}

/// Exact AVX2 widening int8 (pmovsxbw + pmaddwd) on x86-64, MAC/cycle (a Zen 4,
/// docs/ARCHITECTURE.md, Reference figures); the reference the int8 path's
/// MAC/cycle is compared with.
pub const EXACT_INT8_MAC_PER_CYCLE: f64 = 15.0;

/// MACs per stage and the MAC/cycle each path achieves.
fn print_macs(paths: &[CorePath]) {
    let cost = network_cost();
    let macs = [
        ("perception", cost.perception().macs),
        ("proposal", cost.proposal.macs),
        ("refine (1 step)", cost.refiner_step.macs),
    ];
    let mhz = cpu_mhz();
    println!(
        "MACs per stage (model::cost::network_cost) and MAC/cycle at {} (/proc/cpuinfo cpu MHz):",
        mhz.map_or("unknown clock".into(), |m| format!("{m:.0} MHz"))
    );
    print!("{:<16} {:>11}", "stage", "MACs");
    for p in paths {
        print!(" {:>9} {:>8}", format!("{} µs", p.label), "MAC/cyc");
    }
    println!();
    for (i, (name, m)) in macs.iter().enumerate() {
        print!("{name:<16} {m:>11}");
        for p in paths {
            let t = median(&p.stages[i]);
            let per_cycle = t.zip(mhz).map(|(t, mhz)| *m as f64 / (t * mhz));
            print!(
                " {:>9} {:>8}",
                t.map_or("n/a".into(), |t| format!("{t:.0}")),
                per_cycle.map_or("n/a".into(), |v| format!("{v:.2}"))
            );
        }
        println!();
    }
    print!("{:<16} {:>11}", "plan", cost.macs(1));
    for p in paths {
        let t = median(&p.plan);
        let per_cycle = t.zip(mhz).map(|(t, mhz)| cost.macs(1) as f64 / (t * mhz));
        print!(
            " {:>9} {:>8}",
            t.map_or("n/a".into(), |t| format!("{t:.0}")),
            per_cycle.map_or("n/a".into(), |v| format!("{v:.2}"))
        );
    }
    println!();
    let int8 = paths.iter().find(|p| p.label == "int8");
    for (i, (name, m)) in macs.iter().enumerate() {
        let t = int8.and_then(|p| median(&p.stages[i]));
        if let Some(v) = t.zip(mhz).map(|(t, mhz)| *m as f64 / (t * mhz)) {
            println!(
                "int8 {name}: {v:.2} MAC/cycle = {:.0} % of the ~{EXACT_INT8_MAC_PER_CYCLE} MAC/cycle exact AVX2 int8 limit (docs/ARCHITECTURE.md)",
                100.0 * v / EXACT_INT8_MAC_PER_CYCLE
            );
        }
    }
}

#[cfg(test)]
mod tests {
    use super::median;

    #[test]
    fn median_is_the_middle_of_the_sorted_timings() {
        assert_eq!(median(&[5.0, 1.0, 3.0]), Some(3.0));
        // Even count: the upper of the two middle values.
        assert_eq!(median(&[4.0, 1.0, 2.0, 3.0]), Some(3.0));
        assert_eq!(median(&[]), None);
    }
}
