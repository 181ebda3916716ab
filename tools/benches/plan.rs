//! Wall-clock benches of the runtime, batch 1, on the first reference
//! scene: perception, proposal, one refiner step and the whole plan, for
//! every weight path that loads (f32, f16, int8), each in the workspace
//! type its model plans in (`common::workspace`).
//!
//! ```text
//! nice -n 10 cargo bench --bench plan            # all cases
//! nice -n 10 cargo bench --bench plan -- plan/   # the whole plan only
//! ```

mod common;

use criterion::{criterion_group, criterion_main, Criterion};
use diffrefiner::{Model, PlanOptions};
use std::hint::black_box;
use std::time::Duration;

fn benches(c: &mut Criterion) {
    match diffrefiner_tools::isa_from_env() {
        Ok(i) => eprintln!(
            "instruction set: {i} (machine: {})",
            diffrefiner::kernels::opt::isa::machine()
        ),
        Err(e) => {
            eprintln!("error: {e}");
            std::process::exit(2);
        }
    }
    let scenes = match common::reference_scenes(1) {
        Ok(s) if !s.is_empty() => s,
        Ok(_) | Err(_) => {
            eprintln!("note: weights/reference.bin missing or empty, nothing to bench");
            return;
        }
    };
    let scene = &scenes[0];
    let opts = PlanOptions { ddim_steps: 1 };
    for w in common::weights(scene) {
        let Ok(model) = Model::from_bytes(&w.bytes) else {
            continue; // `weights` only returns loadable blobs
        };
        let mut ws = common::workspace(&model);
        let label = w.label;
        // Each stage reads the previous stage's outputs, which persist in `ws`
        // (common::weights checked that a plan succeeds).
        c.bench_function(&format!("perception/{label}"), |b| {
            b.iter(|| ws.perception(&model, black_box(&scene.raster), &scene.ego))
        });
        c.bench_function(&format!("proposal/{label}"), |b| {
            b.iter(|| ws.proposal(&model))
        });
        c.bench_function(&format!("refine1/{label}"), |b| {
            b.iter(|| ws.refine(&model, black_box(&opts)))
        });
        c.bench_function(&format!("plan/{label}"), |b| {
            b.iter(|| ws.plan(&model, black_box(&scene.raster), &scene.ego, &opts))
        });
    }
}

criterion_group! {
    name = plan_benches;
    // Short runs: the dev machine is shared; re-measure on a quiet machine
    // with `--measurement-time 10` for final figures.
    config = Criterion::default()
        .sample_size(20)
        .warm_up_time(Duration::from_secs(1))
        .measurement_time(Duration::from_secs(3));
    targets = benches
}
criterion_main!(plan_benches);
