//! Plans the firmware's demo scenes (`firmware/demo`: the int8 weights, 1
//! DDIM step, as the Cortex-M firmware does) `--plans N` times in turn and
//! prints each plan's `scene=<name> hash=<hex>`. Nothing else: run under an
//! instruction counter, the difference between `--plans N` and `--plans 0`
//! is the cost of N plans (scripts/aarch64-instructions.sh: qemu-aarch64
//! with a counting plugin). Honours `DIFFREFINER_ISA` (stderr names the
//! level).
//!
//! ```text
//! cargo run --release --example plan_count -- --plans 5
//! ```

#[path = "../../firmware/demo/mod.rs"]
mod demo;

use diffrefiner::{Int8Workspace, Model};
use std::hint::black_box;

fn main() -> Result<(), String> {
    let mut args = std::env::args().skip(1);
    let plans = match (args.next().as_deref(), args.next()) {
        (Some("--plans"), Some(n)) => n
            .parse::<usize>()
            .map_err(|e| format!("--plans {n}: {e}"))?,
        _ => return Err("usage: plan_count --plans N".into()),
    };
    let isa = diffrefiner_tools::isa_from_env()?;
    eprintln!("instruction set: {isa}");
    let model = Model::from_bytes(demo::weights()).map_err(|e| format!("weights: {e}"))?;
    let mut ws = Box::new(Int8Workspace::new());
    let scenes = demo::scenes();
    for k in 0..plans {
        let scene = &scenes[k % scenes.len()];
        let plan = demo::plan_scene(&model, &mut ws, black_box(scene))
            .map_err(|e| format!("{}: {e}", scene.name))?;
        println!("scene={} hash={:016x}", scene.name, plan.output_hash());
    }
    Ok(())
}
