//! `diffrefiner-train quantize`: the int8 weight blob from the float blob.
//!
//! Calibration runs the core crate's own f32 path (`Net<FloatBackend<f32,
//! Calib>>`) on Train-split scenes; the [`Observer`] records, per activation
//! point, the value range, and per linear layer / convolution its input and
//! output points (so the layer's requantisation can fold both scales). Then:
//!
//! - activations: asymmetric int8 per tensor over `[min(lo, 0), max(hi, 0)]`,
//!   `lo`/`hi` the range (`--percentile 100`: min / max; below 100 the
//!   per-scene percentile averaged over scenes, which ignores rare outliers);
//! - weights: symmetric int8 per output channel (`max|w| / 127`), stored as
//!   `W` I8 + `W.scale` / `W.mult` / `W.shift` with `mult/shift` =
//!   `quantize_multiplier(s_in · s_w[c] / s_out)`;
//! - biases: I32 at `s_in · s_w[c]`;
//! - every other tensor (LayerNorm gains, tables, anchors) copied as F32;
//! - every point: `act.<name>.scale` (F32 [1]) and `.zero_point` (I32 [1]).

use crate::blob::BlobWriter;
use crate::export::test_input;
use crate::world::Split;
use anyhow::{bail, ensure, Context};
use diffrefiner::backend::{
    FloatBackend, Observer, Point, ACT_PREFIX, ACT_SCALE_SUFFIX, ACT_ZP_SUFFIX,
};
use diffrefiner::format::{Blob, DType};
use diffrefiner::kernels::quantize_multiplier;
use diffrefiner::{EgoStatus, Net, PlanOptions, Workspace};
use rayon::prelude::*;
use std::collections::BTreeMap;
use std::path::PathBuf;

#[derive(clap::Args, Debug)]
pub struct QuantizeArgs {
    /// The float weight blob.
    #[arg(long, default_value = "weights/diffrefiner-f32.bin")]
    pub weights: PathBuf,
    /// The int8 blob to write.
    #[arg(long, default_value = "weights/diffrefiner-int8.bin")]
    pub out: PathBuf,
    /// Train-split scenes to calibrate on.
    #[arg(long, default_value_t = 256)]
    pub calib_scenes: u64,
    /// Dataset seed of the calibration scenes.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Range per point: 100 = min/max over all scenes; below 100 the
    /// per-scene lower/upper percentile, averaged over scenes.
    #[arg(long, default_value_t = 100.0)]
    pub percentile: f64,
    /// Also write the f16-weight blob of the same float weights here
    /// (`LoadedModel::to_blob_f16`, as `export` does).
    #[arg(long)]
    pub f16_out: Option<PathBuf>,
}

/// Per-scene statistics of one point.
#[derive(Clone, Copy, Debug)]
struct Range {
    lo: f32,
    hi: f32,
}

/// The calibration observer of one scene.
#[derive(Default)]
struct Calib {
    /// Every value seen per point (one scene: a few hundred thousand).
    values: BTreeMap<Point, Vec<f32>>,
    /// Layer prefix → (input point, output point), every use.
    layers: BTreeMap<String, Vec<(Point, Point)>>,
}

impl Observer for Calib {
    fn observe(&mut self, point: Point, values: &[f32]) {
        self.values
            .entry(point)
            .or_default()
            .extend_from_slice(values);
    }

    fn layer(&mut self, name: &str, x: Point, y: Point) {
        let uses = self.layers.entry(name.to_string()).or_default();
        if !uses.contains(&(x, y)) {
            uses.push((x, y));
        }
    }
}

/// `(lo, hi)` of `v` at percentile `pct` (100: min / max). `v` is sorted.
fn range_of(v: &mut [f32], pct: f64) -> Range {
    let n = v.len();
    if pct >= 100.0 {
        let lo = v.iter().copied().fold(f32::MAX, f32::min);
        let hi = v.iter().copied().fold(f32::MIN, f32::max);
        return Range { lo, hi };
    }
    v.sort_by(f32::total_cmp);
    if n == 0 {
        return Range { lo: 0.0, hi: 0.0 };
    }
    let k = (((100.0 - pct) / 100.0) * (n - 1) as f64).round() as usize;
    Range {
        lo: v[k.min(n - 1)],
        hi: v[(n - 1).saturating_sub(k)],
    }
}

/// Per-tensor asymmetric int8 parameters covering `[min(lo,0), max(hi,0)]`.
pub fn act_qparams(lo: f32, hi: f32) -> (f32, i8) {
    let (lo, hi) = (f64::from(lo.min(0.0)), f64::from(hi.max(0.0)));
    let span = hi - lo;
    if !(span.is_finite() && span > 0.0) {
        return (1.0 / 127.0, 0);
    }
    let scale = span / 255.0;
    let zp = (-128.0 - lo / scale).round().clamp(-128.0, 127.0);
    (scale as f32, zp as i8)
}

/// Per-output-channel symmetric int8 weights: `(q, scale)`.
pub fn quantize_weights(w: &[f32], channels: usize) -> (Vec<i8>, Vec<f32>) {
    let per = w.len() / channels.max(1);
    let mut q = Vec::with_capacity(w.len());
    let mut scales = Vec::with_capacity(channels);
    for row in w.chunks_exact(per.max(1)) {
        let m = row.iter().fold(0.0f32, |a, &v| a.max(v.abs()));
        let s = if m > 0.0 { m / 127.0 } else { 1.0 };
        scales.push(s);
        q.extend(
            row.iter()
                .map(|&v| (v / s).round().clamp(-127.0, 127.0) as i8),
        );
    }
    (q, scales)
}

/// Per point (lo, hi), and each layer's (input, output) points.
type Calibration = (BTreeMap<Point, Range>, BTreeMap<String, (Point, Point)>);

/// Runs the calibration.
fn calibrate(bytes: &[u8], args: &QuantizeArgs) -> anyhow::Result<Calibration> {
    // Check the blob once up front for a readable error.
    Net::<FloatBackend<f32>>::load(bytes).map_err(|e| anyhow::anyhow!("{e}"))?;
    type Scene = (
        BTreeMap<Point, Range>,
        BTreeMap<String, Vec<(Point, Point)>>,
    );
    let per_scene: Vec<anyhow::Result<Scene>> = (0..args.calib_scenes)
        .into_par_iter()
        .map(|i| {
            let net =
                Net::<FloatBackend<f32, Calib>>::load(bytes).map_err(|e| anyhow::anyhow!("{e}"))?;
            let (_, raster, ego) = test_input(Split::Train, args.seed, i);
            let ego = EgoStatus::from_features(&ego).map_err(|e| anyhow::anyhow!("{e:?}"))?;
            let mut ws = Box::new(Workspace::new());
            let mut b = FloatBackend::<f32, Calib>::new(Calib::default());
            net.plan(
                &mut b,
                &mut ws,
                &raster,
                &ego,
                &PlanOptions { ddim_steps: 1 },
            )
            .map_err(|e| anyhow::anyhow!("calibration scene {i}: {e}"))?;
            let mut c = b.observer;
            let ranges = c
                .values
                .iter_mut()
                .map(|(p, v)| (*p, range_of(v, args.percentile)))
                .collect();
            Ok((ranges, c.layers))
        })
        .collect();
    let mut acc: BTreeMap<Point, (f64, f64, f32, f32)> = BTreeMap::new();
    let mut layers: BTreeMap<String, (Point, Point)> = BTreeMap::new();
    // Scene order: the merge (sums, min, max) is independent of threads.
    for c in per_scene {
        let (rs, ls) = c?;
        for (p, r) in rs {
            let e = acc.entry(p).or_insert((0.0, 0.0, f32::MAX, f32::MIN));
            e.0 += f64::from(r.lo);
            e.1 += f64::from(r.hi);
            e.2 = e.2.min(r.lo);
            e.3 = e.3.max(r.hi);
        }
        for (name, uses) in ls {
            for u in uses {
                match layers.get(&name) {
                    Some(&prev) if prev != u => bail!(
                        "layer {name} runs with two point pairs ({prev:?}, {u:?}): one requantisation cannot serve both"
                    ),
                    _ => {
                        layers.insert(name.clone(), u);
                    }
                }
            }
        }
    }
    let n = args.calib_scenes.max(1) as f64;
    let ranges = acc
        .into_iter()
        .map(|(p, (slo, shi, lo, hi))| {
            let r = if args.percentile >= 100.0 {
                Range { lo, hi }
            } else {
                Range {
                    lo: (slo / n) as f32,
                    hi: (shi / n) as f32,
                }
            };
            (p, r)
        })
        .collect();
    Ok((ranges, layers))
}

/// The int8 blob of the float blob `bytes`.
pub fn quantize(bytes: &[u8], args: &QuantizeArgs) -> anyhow::Result<Vec<u8>> {
    ensure!(args.calib_scenes > 0, "--calib-scenes must be positive");
    let (ranges, layers) = calibrate(bytes, args)?;
    let blob = Blob::parse(bytes).map_err(|e| anyhow::anyhow!("weight blob: {e}"))?;
    let mut qp: BTreeMap<Point, (f32, i8)> = BTreeMap::new();
    let mut w = BlobWriter::new();
    for p in Point::ALL {
        // The raster is byte/255 exactly: its codes are byte − 128.
        let (s, z) = match (p, ranges.get(&p)) {
            (Point::Raster, _) => (1.0 / 255.0, -128),
            (_, Some(r)) => act_qparams(r.lo, r.hi),
            (_, None) => act_qparams(-1.0, 1.0),
        };
        qp.insert(p, (s, z));
        let name = format!("{ACT_PREFIX}{p}");
        w.add_f32(&format!("{name}{ACT_SCALE_SUFFIX}"), &[1], &[s])?;
        w.add_i32(&format!("{name}{ACT_ZP_SUFFIX}"), &[1], &[i32::from(z)])?;
    }
    let f32s = |name: &str| -> anyhow::Result<(Vec<f32>, Vec<usize>)> {
        let t = blob
            .tensor(name)
            .map_err(|e| anyhow::anyhow!("weight blob: {e}"))?;
        ensure!(t.dtype() == DType::F32, "{name}: not F32");
        let v = t.f32().map_err(|e| anyhow::anyhow!("{name}: {e}"))?;
        Ok((
            v.iter().collect(),
            t.shape().dims().iter().map(|&d| d as usize).collect(),
        ))
    };
    let mut done = std::collections::BTreeSet::new();
    for (name, &(xp, yp)) in &layers {
        let (wv, shape) = f32s(&format!("{name}.weight"))?;
        let (bv, _) = f32s(&format!("{name}.bias"))?;
        let ch = shape.first().copied().unwrap_or(1);
        let (q, sw) = quantize_weights(&wv, ch);
        let (s_in, s_out) = (qp[&xp].0, qp[&yp].0);
        let mut mult = Vec::with_capacity(ch);
        let mut shift = Vec::with_capacity(ch);
        let mut bias = Vec::with_capacity(ch);
        for (&s, &b) in sw.iter().zip(&bv) {
            let (m, sh) = quantize_multiplier(f64::from(s_in) * f64::from(s) / f64::from(s_out))
                .map_err(|e| anyhow::anyhow!("{name}: {e:?}"))?;
            mult.push(m);
            shift.push(sh);
            // The runtime dequantises with the f32 product s_in·s_w.
            let bq = (f64::from(b) / f64::from(s_in * s)).round();
            bias.push(bq.clamp(f64::from(i32::MIN), f64::from(i32::MAX)) as i32);
        }
        w.add_quantized(&format!("{name}.weight"), &shape, &q, &sw, &mult, &shift)?;
        w.add_i32(&format!("{name}.bias"), &[ch], &bias)?;
        done.insert(format!("{name}.weight"));
        done.insert(format!("{name}.bias"));
    }
    for t in blob.tensors() {
        if done.contains(t.name()) {
            continue;
        }
        let (v, shape) = f32s(t.name())?;
        w.add_f32(t.name(), &shape, &v)?;
    }
    Ok(w.finish())
}

pub fn run(args: &QuantizeArgs) -> anyhow::Result<()> {
    let bytes = std::fs::read(&args.weights)
        .with_context(|| format!("reading {}", args.weights.display()))?;
    if let Some(p) = &args.f16_out {
        let f16 = crate::export::LoadedModel::from_blob(&bytes)?.to_blob_f16()?;
        std::fs::write(p, &f16).with_context(|| format!("writing {}", p.display()))?;
        println!("{}: {} bytes (f16 weights)", p.display(), f16.len());
    }
    let out = quantize(&bytes, args)?;
    std::fs::write(&args.out, &out).with_context(|| format!("writing {}", args.out.display()))?;
    println!(
        "{}: {} bytes ({} train scenes, seed {}, percentile {})",
        args.out.display(),
        out.len(),
        args.calib_scenes,
        args.seed,
        args.percentile
    );
    Ok(())
}
