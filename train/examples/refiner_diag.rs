//! Refiner diagnostics on a batch of scenes: the winner's L1 error of the
//! proposals vs the refined candidates at fixed timesteps, with and without
//! the training noise, and — in sampling mode — the error of the selected
//! plan, how often the selection hits the winner, and the jitter of the
//! selected plan (mean |second difference| of the waypoints, origin
//! included), for 1, 2 and 5 DDIM steps.
//!
//! `cargo run --release -p diffrefiner-train --example refiner_diag -- MODEL [train|test] [COUNT]`
//! (MODEL: a `.safetensors` checkpoint or a float weight blob).

use anyhow::Context;
use candle_core::{Device, Tensor};
use diffrefiner::config::{EGO_STATUS_LEN, NUM_ANCHORS, TRAJ_POSES};
use diffrefiner_train::export::LoadedModel;
use diffrefiner_train::model::loss::winners;
use diffrefiner_train::model::{raster_tensor, Outputs, RefineMode};
use diffrefiner_train::world::gen::{sensor_seed, Sample};
use diffrefiner_train::world::{self, Split};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// Per-scene candidate `sel[b]` of `cands` [B, K, 8, 3] against `gt` [B, 8, 3]:
/// (mean |Δx|,|Δy| in metres, mean |Δheading|).
fn err(cands: &Tensor, sel: &[usize], gt: &[Vec<[f32; 3]>]) -> anyhow::Result<(f32, f32)> {
    let c = cands.to_dtype(candle_core::DType::F32)?;
    let (mut xy, mut h) = (0.0, 0.0);
    for (b, &k) in sel.iter().enumerate() {
        let v = c.get(b)?.get(k)?.to_vec2::<f32>()?;
        for (p, g) in v.iter().zip(&gt[b]) {
            xy += ((p[0] - g[0]).abs() + (p[1] - g[1]).abs()) / 2.0;
            h += (p[2] - g[2]).abs();
        }
    }
    let n = (sel.len() * TRAJ_POSES) as f32;
    Ok((xy / n, h / n))
}

fn jitter(cands: &Tensor, sel: &[usize]) -> anyhow::Result<f32> {
    let (mut s, mut n) = (0.0, 0.0);
    for (b, &k) in sel.iter().enumerate() {
        let v = cands.get(b)?.get(k)?.to_vec2::<f32>()?;
        let mut pts = vec![[0f32, 0.0]];
        pts.extend(v.iter().map(|p| [p[0], p[1]]));
        for w in pts.windows(3) {
            for ((a, b), c) in w[0].iter().zip(&w[1]).zip(&w[2]) {
                s += (c - 2.0 * b + a).abs();
                n += 1.0;
            }
        }
    }
    Ok(s / n)
}

fn argmax_rows(t: &Tensor) -> anyhow::Result<Vec<usize>> {
    Ok(t.to_vec2::<f32>()?
        .iter()
        .map(|r| {
            r.iter()
                .enumerate()
                .fold(0, |b, (i, v)| if *v > r[b] { i } else { b })
        })
        .collect())
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let path = std::path::PathBuf::from(
        args.first()
            .context("usage: refiner_diag MODEL [train|test] [COUNT]")?,
    );
    let split = match args.get(1).map(String::as_str) {
        Some("train") => Split::Train,
        _ => Split::Test,
    };
    let b: usize = args.get(2).map_or(Ok(32), |s| s.parse())?;
    let m = if path.extension().is_some_and(|e| e == "safetensors") {
        LoadedModel::from_checkpoint(&path)?
    } else {
        LoadedModel::from_blob_file(&path)?
    };
    let dev = Device::Cpu;
    let samples: Vec<Sample> = (0..b as u64)
        .map(|i| Sample::from_scene(&world::generate(split, 0, i), sensor_seed(split, 0, i)))
        .collect();
    let raster: Vec<u8> = samples
        .iter()
        .flat_map(|s| s.raster.iter().copied())
        .collect();
    let ego: Vec<f32> = samples.iter().flat_map(|s| s.ego.iter().copied()).collect();
    let gt: Vec<Vec<[f32; 3]>> = samples
        .iter()
        .map(|s| {
            s.expert
                .poses
                .iter()
                .map(|p| [p.x, p.y, p.heading])
                .collect()
        })
        .collect();
    let gt_t = Tensor::from_vec(
        gt.iter().flatten().flatten().copied().collect::<Vec<f32>>(),
        (b, TRAJ_POSES, 3),
        &dev,
    )?;
    let raster = raster_tensor(&raster, &dev)?;
    let ego = Tensor::from_vec(ego, (b, EGO_STATUS_LEN), &dev)?;
    let anchors = Tensor::from_vec(m.anchors.clone(), (NUM_ANCHORS, TRAJ_POSES, 2), &dev)?;
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    println!("{b} {split:?} scenes; errors in metres (x, y mean) / radians");
    for t in [0usize, 10, 25, 49] {
        for noisy in [false, true] {
            let mut n =
                diffrefiner_train::train::normals(&mut rng, b * NUM_ANCHORS * TRAJ_POSES * 2);
            if !noisy {
                n.fill(0.0);
            }
            let mode = RefineMode::Train {
                timesteps: vec![t; b],
                noise: Tensor::from_vec(n, (b, NUM_ANCHORS, TRAJ_POSES, 2), &dev)?,
            };
            let o: Outputs = m.net.forward(&raster, &ego, &anchors, &mode)?;
            let w = winners(&o.proposals, &gt_t)?;
            let (p, ph) = err(&o.proposals, &w, &gt)?;
            let (r, rh) = err(&o.refined, &w, &gt)?;
            println!(
                "t={t:2} noise={}: winner proposal {p:.3} / {ph:.3}, refined {r:.3} / {rh:.3}",
                if noisy { "yes" } else { "no " }
            );
        }
    }
    for steps in [1usize, 2, 5] {
        let o = m
            .net
            .forward(&raster, &ego, &anchors, &RefineMode::Sample { steps })?;
        let w = winners(&o.proposals, &gt_t)?;
        let sp = argmax_rows(&o.proposal_scores)?;
        let sr = argmax_rows(&o.refined_scores)?;
        let hits = |s: &[usize]| s.iter().zip(&w).filter(|(a, b)| a == b).count();
        println!(
            "steps={steps}: selected proposal {:.3} (hits winner {}/{b}, jitter {:.3}) | selected refined {:.3} (hits {}/{b}, jitter {:.3})",
            err(&o.proposals, &sp, &gt)?.0,
            hits(&sp),
            jitter(&o.proposals, &sp)?,
            err(&o.refined, &sr, &gt)?.0,
            hits(&sr),
            jitter(&o.refined, &sr)?,
        );
    }
    Ok(())
}
