//! Deterministic instruction counts (callgrind `Ir`) of the runtime, and the
//! constant-time check: every reference scene is planned and the spread of
//! instructions per plan is reported (goal: max / min ≤ 1.01).
//!
//! ```text
//! cargo build --release --example instructions
//! target/release/examples/instructions [--scenes N] [--explain] [--only f32]
//! ```
//!
//! How it counts: the example re-runs itself under
//! `valgrind --tool=callgrind --collect-atstart=no --toggle-collect=*measured_* --dump-after=*::measured_*`.
//! The child calls one `#[inline(never)]` wrapper per measurement
//! (`measured_plan`, `measured_perception`, ...); collection is on only
//! inside them and a profile part is dumped when each returns, so part `i`
//! holds exactly the instructions of call `i` (loading the blob, reading
//! files and valgrind's own start-up are never counted). One process per
//! weight path, one dump per call: no client-request crate, no guessing at
//! mangled names beyond the `measured_` prefix. `--explain` runs
//! `callgrind_annotate` on the cheapest and the dearest plan and prints the
//! functions whose instruction counts differ most (the input-dependent work).

#[path = "../benches/common/mod.rs"]
mod common;

use common::{AnyWorkspace, Scene, Weights};
use diffrefiner::{Model, PlanOptions};
use std::collections::BTreeMap;
use std::hint::black_box;
use std::path::{Path, PathBuf};
use std::process::Command;

/// Collection is toggled on entry/exit of these functions...
const TOGGLE: &str = "*measured_*";
/// ...and a part dumped after each returns. Valgrind 3.19 keeps one setting
/// per pattern string: the same string for both options loses the dump, so
/// the two patterns differ (and match the same four functions).
const DUMP: &str = "*::measured_*";

#[inline(never)]
fn measured_plan(m: &Model<'_>, ws: &mut AnyWorkspace, s: &Scene, o: &PlanOptions) -> bool {
    black_box(ws.plan(m, black_box(&s.raster), &s.ego, o)).is_ok()
}

#[inline(never)]
fn measured_perception(m: &Model<'_>, ws: &mut AnyWorkspace, s: &Scene) -> bool {
    black_box(ws.perception(m, black_box(&s.raster), &s.ego)).is_ok()
}

#[inline(never)]
fn measured_proposal(m: &Model<'_>, ws: &mut AnyWorkspace) -> bool {
    black_box(ws.proposal(m)).is_ok()
}

#[inline(never)]
fn measured_refine(m: &Model<'_>, ws: &mut AnyWorkspace, o: &PlanOptions) -> bool {
    black_box(ws.refine(m, o)).is_ok()
}

/// The child: `n` plans (one per scene), then perception, proposal and one
/// refiner step on scene 0, in that order (the parent maps dump parts to
/// calls by this order).
fn child(weights: &Path, n: usize) -> Result<(), String> {
    let bytes = std::fs::read(weights).map_err(|e| e.to_string())?;
    let model = Model::from_bytes(&bytes).map_err(|e| e.to_string())?;
    let scenes = common::reference_scenes(n)?;
    let opts = PlanOptions { ddim_steps: 1 };
    let mut ws = common::workspace(&model);
    let mut ok = true;
    for s in &scenes {
        ok &= measured_plan(&model, &mut ws, s, &opts);
    }
    ok &= measured_perception(&model, &mut ws, &scenes[0]);
    ok &= measured_proposal(&model, &mut ws);
    ok &= measured_refine(&model, &mut ws, &opts);
    if ok {
        Ok(())
    } else {
        Err("a measured call failed".into())
    }
}

/// Instructions of one callgrind dump file (its `totals:`/`summary:` line).
fn dump_ir(path: &Path) -> Result<u64, String> {
    let text = std::fs::read_to_string(path).map_err(|e| e.to_string())?;
    text.lines()
        .find_map(|l| {
            l.strip_prefix("totals:")
                .or_else(|| l.strip_prefix("summary:"))
        })
        .and_then(|v| v.split_whitespace().next()?.parse().ok())
        .ok_or_else(|| format!("{}: no totals line", path.display()))
}

/// Runs the child under callgrind; returns the dump files in call order.
fn callgrind(w: &Weights, n: usize, dir: &Path) -> Result<Vec<PathBuf>, String> {
    let exe = std::env::current_exe().map_err(|e| e.to_string())?;
    let out = dir.join(format!("cg.{}", w.label));
    let status = Command::new("valgrind")
        .args([
            "--tool=callgrind",
            "--collect-atstart=no",
            &format!("--toggle-collect={TOGGLE}"),
            &format!("--dump-after={DUMP}"),
            &format!("--callgrind-out-file={}", out.display()),
            "--quiet",
        ])
        .arg(&exe)
        .args([
            "--child",
            &w.path.display().to_string(),
            "--scenes",
            &n.to_string(),
        ])
        .status()
        .map_err(|e| format!("running valgrind (apt-get install valgrind): {e}"))?;
    if !status.success() {
        return Err(format!("callgrind child for {} failed: {status}", w.label));
    }
    // Parts are `<file>.<k>`, k = 1.. in dump order; the exit dump has
    // the highest k and no measured work.
    let mut parts: BTreeMap<u32, PathBuf> = BTreeMap::new();
    let prefix = format!("cg.{}.", w.label);
    for e in std::fs::read_dir(dir).map_err(|e| e.to_string())?.flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        if let Some(k) = name.strip_prefix(&prefix).and_then(|k| k.parse().ok()) {
            parts.insert(k, e.path());
        }
    }
    let files: Vec<PathBuf> = parts.into_values().collect();
    if files.len() < n + 3 {
        return Err(format!("{} dumps, expected {}", files.len(), n + 3));
    }
    Ok(files.into_iter().take(n + 3).collect())
}

/// Inclusive-free (self) instructions per function from `callgrind_annotate`.
fn per_function(path: &Path) -> BTreeMap<String, i64> {
    let mut m = BTreeMap::new();
    let Ok(out) = Command::new("callgrind_annotate")
        .args(["--threshold=100", "--auto=no"])
        .arg(path)
        .output()
    else {
        return m;
    };
    // Self-cost lines: `Ir (p%) file:function [object]`; keyed by function
    // (summing the inlined source files), lines without a share skipped.
    for line in String::from_utf8_lossy(&out.stdout).lines() {
        let line = line.trim_start();
        let Some((ir, rest)) = line.split_once(' ') else {
            continue;
        };
        // Lines without a `(p%)` share are zero-cost entries. The frames
        // above the measured wrapper (main, `(below main)`, …) are charged the
        // whole difference and show up first: read them as the total.
        let (Ok(ir), Some((share, rest))) =
            (ir.replace(',', "").parse::<i64>(), rest.split_once(')'))
        else {
            continue;
        };
        if !(share.trim_start().starts_with('(') && share.ends_with('%')) {
            continue;
        }
        let rest = rest.trim();
        let rest = rest.rsplit_once(" [").map_or(rest, |(f, _)| f);
        let func = rest.split_once(':').map_or(rest, |(_, f)| f);
        if func != "PROGRAM TOTALS" && !rest.ends_with("TOTALS") {
            *m.entry(func.to_string()).or_insert(0) += ir;
        }
    }
    m
}

fn explain(min: &Path, max: &Path) {
    let (a, b) = (per_function(min), per_function(max));
    let mut d: Vec<(i64, &String)> = b
        .iter()
        .map(|(f, &v)| (v - a.get(f).copied().unwrap_or(0), f))
        .chain(
            a.iter()
                .filter(|(f, _)| !b.contains_key(*f))
                .map(|(f, &v)| (-v, f)),
        )
        .filter(|(d, _)| *d != 0)
        .collect();
    d.sort_by_key(|(d, _)| std::cmp::Reverse(d.abs()));
    println!("  functions whose instructions differ most (dearest − cheapest plan):");
    for (diff, f) in d.iter().take(12) {
        println!("    {diff:>+12}  {f}");
    }
}

fn parent(n: usize, only: Option<&str>, explain_spread: bool) -> Result<(), String> {
    let scenes = common::reference_scenes(n)?;
    let scene0 = scenes.first().ok_or("no reference scenes")?;
    let n = scenes.len();
    let dir = std::env::temp_dir().join(format!("diffrefiner-instructions-{}", std::process::id()));
    std::fs::create_dir_all(&dir).map_err(|e| e.to_string())?;
    println!("instructions (callgrind Ir), batch 1, 1 DDIM step, {n} reference scenes");
    println!(
        "{:<5} {:>13} {:>11} {:>11} | {:>13} {:>13} {:>13} {:>8}",
        "path",
        "perception",
        "proposal",
        "refine1",
        "plan min",
        "plan median",
        "plan max",
        "max/min"
    );
    for w in common::weights(scene0) {
        if only.is_some_and(|o| o != w.label) {
            continue;
        }
        let files = callgrind(&w, n, &dir)?;
        let ir: Vec<u64> = files.iter().map(|f| dump_ir(f)).collect::<Result<_, _>>()?;
        let (plans, stages) = ir.split_at(n);
        let mut sorted: Vec<(u64, usize)> = plans.iter().copied().zip(0..).collect();
        sorted.sort();
        let (lo, hi) = (sorted[0], sorted[n - 1]);
        let med = sorted[n / 2].0;
        println!(
            "{:<5} {:>13} {:>11} {:>11} | {:>13} {:>13} {:>13} {:>8.5}",
            w.label,
            stages[0],
            stages[1],
            stages[2],
            lo.0,
            med,
            hi.0,
            hi.0 as f64 / lo.0 as f64
        );
        println!(
            "      cheapest scene {}, dearest scene {}; plan(scene 0) − stages = {}",
            lo.1,
            hi.1,
            plans[0] as i64 - stages.iter().sum::<u64>() as i64
        );
        if explain_spread {
            explain(&files[lo.1], &files[hi.1]);
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
    Ok(())
}

fn main() {
    if let Err(e) = diffrefiner_tools::isa_from_env() {
        eprintln!("error: {e}");
        std::process::exit(2);
    }
    let args: Vec<String> = std::env::args().skip(1).collect();
    let value = |flag: &str| {
        args.iter()
            .position(|a| a == flag)
            .and_then(|i| args.get(i + 1))
            .cloned()
    };
    let n = value("--scenes").and_then(|v| v.parse().ok()).unwrap_or(64);
    let r = match value("--child") {
        Some(w) => child(Path::new(&w), n),
        None => parent(
            n,
            value("--only").as_deref(),
            args.iter().any(|a| a == "--explain"),
        ),
    };
    if let Err(e) = r {
        eprintln!("error: {e}");
        std::process::exit(1);
    }
}
