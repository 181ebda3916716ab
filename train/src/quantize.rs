//! `diffrefiner-train quantize`: the int8 weight blob from the float blob.
//!
//! Calibration runs the core crate's own f32 path (`Net<FloatBackend<f32,
//! Calib>>`) on Train-split scenes; the [`Observer`] records, per activation
//! point, the value range, and per linear layer / convolution its input and
//! output points (so the layer's requantisation can fold both scales). Then:
//!
//! - activations: asymmetric int8 per tensor over `[min(lo, 0), max(hi, 0)]`,
//!   `lo`/`hi` the range (`--range`): min / max over all scenes, or (the
//!   default, `mse`) the clipping range of least expected squared
//!   quantisation error over a histogram of every value the scenes produced
//!   (the post-training practice of TensorRT / PyTorch's histogram
//!   observer: a rare outlier no longer coarsens every other value's step),
//!   or a pooled percentile;
//! - weights: symmetric int8 per output channel (`max|w| / 127`), stored as
//!   `W` I8 + `W.scale` / `W.mult` / `W.shift` with `mult/shift` =
//!   `quantize_multiplier(s_in · s_w[c] / s_out)`;
//! - biases: I32 at `s_in · s_w[c]`;
//! - every other tensor (LayerNorm gains, tables, anchors) copied as F32;
//! - every point: `act.<name>.scale` (F32 [1]) and `.zero_point` (I32 [1]).

use crate::blob::BlobWriter;
use crate::export::test_input;
use crate::fmath::DetMath;
use crate::world::Split;
use anyhow::{bail, ensure, Context};
use diffrefiner::backend::{
    FloatBackend, Observer, Point, ACT_PREFIX, ACT_SCALE_SUFFIX, ACT_ZP_SUFFIX,
};
use diffrefiner::format::{Blob, DType};
use diffrefiner::kernels::quantize_multiplier;
use diffrefiner::{plan, EgoStatus, Int8Workspace, Model, Net, PlanOptions, Trajectory, Workspace};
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
    /// How each point's range is chosen from its calibration values
    /// (default: what measured best on Val-split scenes for the shipped
    /// weights, docs/RESULTS.md).
    #[arg(long, value_enum, default_value_t = RangeMethod::Minmax)]
    pub range: RangeMethod,
    /// For `--range percentile`: the lower / upper percentile of all the
    /// point's values pooled over the scenes.
    #[arg(long, default_value_t = 99.99)]
    pub percentile: f64,
    /// Val-split scenes on which to report int8 vs f32 agreement (0: none).
    #[arg(long, default_value_t = 64)]
    pub val_scenes: u64,
    /// Also write the f16-weight blob of the same float weights here
    /// (`LoadedModel::to_blob_f16`, as `export` does).
    #[arg(long)]
    pub f16_out: Option<PathBuf>,
}

/// Activation range per point.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum RangeMethod {
    /// Min / max over all calibration values.
    Minmax,
    /// `--percentile` of the pooled values (a histogram of [`HIST_BINS`]).
    Percentile,
    /// The clipping range that minimises the expected squared quantisation
    /// error of the pooled values (rounding inside, clipping outside).
    Mse,
}

/// Histogram bins per point over its min..max (about 8 per int8 step).
pub const HIST_BINS: usize = 2048;

/// A value range.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Range {
    pub lo: f32,
    pub hi: f32,
}

impl Range {
    /// The range quantised: always contains 0 (an exact code for padding
    /// and ReLU), as [`act_qparams`] widens it.
    fn with_zero(self) -> Range {
        Range {
            lo: self.lo.min(0.0),
            hi: self.hi.max(0.0),
        }
    }

    /// Bin of `v` among [`HIST_BINS`] equal bins over the range.
    fn bin(&self, v: f32) -> usize {
        let span = f64::from(self.hi) - f64::from(self.lo);
        if span.is_nan() || span <= 0.0 {
            return 0;
        }
        let t = (f64::from(v) - f64::from(self.lo)) / span * HIST_BINS as f64;
        (t.max(0.0) as usize).min(HIST_BINS - 1)
    }
}

/// Calibration observer of one scene. Pass 1 (`bins` empty): min / max
/// per point and the layers' points. Pass 2: histograms over `bins`.
#[derive(Default)]
struct Calib {
    ranges: BTreeMap<Point, Range>,
    /// Pass 2: each point's histogram range, and its counts.
    bins: BTreeMap<Point, Range>,
    hist: BTreeMap<Point, Vec<u64>>,
    /// Layer prefix → (input point, output point), every use.
    layers: BTreeMap<String, Vec<(Point, Point)>>,
}

impl Observer for Calib {
    fn observe(&mut self, point: Point, values: &[f32]) {
        if let Some(r) = self.bins.get(&point) {
            let h = self.hist.entry(point).or_insert_with(|| vec![0; HIST_BINS]);
            for &v in values {
                h[r.bin(v)] += 1;
            }
            return;
        }
        let r = self.ranges.entry(point).or_insert(Range {
            lo: f32::MAX,
            hi: f32::MIN,
        });
        for &v in values {
            r.lo = r.lo.min(v);
            r.hi = r.hi.max(v);
        }
    }

    fn layer(&mut self, name: &str, x: Point, y: Point) {
        let uses = self.layers.entry(name.to_string()).or_default();
        if !uses.contains(&(x, y)) {
            uses.push((x, y));
        }
    }
}

/// Value at the left edge of bin `i` of a histogram over `r`.
fn bin_edge(r: Range, i: usize) -> f64 {
    f64::from(r.lo) + (f64::from(r.hi) - f64::from(r.lo)) * i as f64 / HIST_BINS as f64
}

/// The `pct` percentile range of histogram `h` over `r` (at bin edges).
fn percentile_range(h: &[u64], r: Range, pct: f64) -> Range {
    let n: u64 = h.iter().sum();
    let k = ((100.0 - pct.clamp(0.0, 100.0)) / 100.0 * n as f64) as u64;
    let (mut lo, mut acc) = (0, 0);
    while lo + 1 < h.len() && acc + h[lo] <= k {
        acc += h[lo];
        lo += 1;
    }
    let (mut hi, mut acc) = (h.len(), 0);
    while hi > lo + 1 && acc + h[hi - 1] <= k {
        acc += h[hi - 1];
        hi -= 1;
    }
    Range {
        lo: bin_edge(r, lo) as f32,
        hi: bin_edge(r, hi) as f32,
    }
}

/// Expected squared error of int8-quantising the values of histogram `h`
/// (bins over `r`, values at bin centres) with the range `c`: step²/12 per
/// value inside, the squared distance to the nearer end outside.
fn quant_mse(h: &[u64], r: Range, c: Range) -> f64 {
    let c = c.with_zero();
    let (lo, hi) = (f64::from(c.lo), f64::from(c.hi));
    let step = (hi - lo) / 255.0;
    let inside = step * step / 12.0;
    h.iter()
        .enumerate()
        .filter(|(_, &n)| n > 0)
        .map(|(i, &n)| {
            let x = 0.5 * (bin_edge(r, i) + bin_edge(r, i + 1));
            let d = (lo - x).max(x - hi).max(0.0);
            n as f64 * if d > 0.0 { d * d } else { inside }
        })
        .sum()
}

/// Shrink steps per end tried by [`mse_range`].
const MSE_GRID: usize = 64;

/// The range of least [`quant_mse`] among `r` with each end shrunk towards
/// 0 by k/[`MSE_GRID`] of itself, k < [`MSE_GRID`]; ties keep the wider
/// range, so a point without outliers keeps its min / max.
fn mse_range(h: &[u64], r: Range) -> Range {
    let r = r.with_zero();
    let shrink = |end: f32, k: usize| end * (1.0 - k as f32 / MSE_GRID as f32);
    let mut best = (quant_mse(h, r, r), r);
    for i in 0..MSE_GRID {
        for j in 0..MSE_GRID {
            let c = Range {
                lo: shrink(r.lo, i),
                hi: shrink(r.hi, j),
            };
            let e = quant_mse(h, r, c);
            if e < best.0 {
                best = (e, c);
            }
        }
    }
    best.1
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

/// One calibration pass over `inputs`, observers made by `calib`; the
/// scenes' observers in scene order.
fn run_pass(
    bytes: &[u8],
    inputs: &[(Vec<u8>, EgoStatus)],
    calib: impl Fn() -> Calib + Sync,
) -> anyhow::Result<Vec<Calib>> {
    inputs
        .par_iter()
        .enumerate()
        .map(|(i, (raster, ego))| {
            let net =
                Net::<FloatBackend<f32, Calib>>::load(bytes).map_err(|e| anyhow::anyhow!("{e}"))?;
            let mut ws = Box::new(Workspace::new());
            let mut b = FloatBackend::<f32, Calib>::new(calib());
            net.plan(&mut b, &mut ws, raster, ego, &PlanOptions { ddim_steps: 1 })
                .map_err(|e| anyhow::anyhow!("calibration scene {i}: {e}"))?;
            Ok(b.observer)
        })
        .collect()
}

/// Runs the calibration: min / max per point (pass 1), then for `--range
/// mse|percentile` a histogram per point over that range (pass 2).
fn calibrate(bytes: &[u8], args: &QuantizeArgs) -> anyhow::Result<Calibration> {
    // Check the blob once up front for a readable error.
    Net::<FloatBackend<f32>>::load(bytes).map_err(|e| anyhow::anyhow!("{e}"))?;
    let inputs = (0..args.calib_scenes)
        .into_par_iter()
        .map(|i| {
            let (_, raster, ego) = test_input(Split::Train, args.seed, i);
            let ego = EgoStatus::from_features(&ego).map_err(|e| anyhow::anyhow!("{e:?}"))?;
            Ok((raster, ego))
        })
        .collect::<anyhow::Result<Vec<_>>>()?;
    let mut ranges: BTreeMap<Point, Range> = BTreeMap::new();
    let mut layers: BTreeMap<String, (Point, Point)> = BTreeMap::new();
    // Merged in scene order; min / max and counts do not depend on threads.
    for c in run_pass(bytes, &inputs, Calib::default)? {
        for (p, r) in c.ranges {
            let e = ranges.entry(p).or_insert(r);
            e.lo = e.lo.min(r.lo);
            e.hi = e.hi.max(r.hi);
        }
        for (name, uses) in c.layers {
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
    if args.range == RangeMethod::Minmax {
        return Ok((ranges, layers));
    }
    let bins: BTreeMap<Point, Range> = ranges.iter().map(|(&p, &r)| (p, r.with_zero())).collect();
    let mut hist: BTreeMap<Point, Vec<u64>> = BTreeMap::new();
    let pass = run_pass(bytes, &inputs, || Calib {
        bins: bins.clone(),
        ..Calib::default()
    })?;
    for c in pass {
        for (p, h) in c.hist {
            let acc = hist.entry(p).or_insert_with(|| vec![0; HIST_BINS]);
            acc.iter_mut().zip(&h).for_each(|(a, b)| *a += b);
        }
    }
    let ranges = bins
        .iter()
        .map(|(&p, &r)| {
            let h = hist.get(&p).map_or(&[][..], |h| &h[..]);
            let c = match args.range {
                RangeMethod::Percentile => percentile_range(h, r, args.percentile),
                _ => mse_range(h, r),
            };
            (p, c)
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

/// Int8 (`q`) vs f32 (`f`) plans (1 DDIM step) on Val scenes `0..n`,
/// means over scenes of: the selected trajectories' mean xy distance, the
/// same selected index (a share), the 20 candidates' mean xy distance and
/// mean |Δscore|.
pub fn val_agreement(f: &[u8], q: &[u8], seed: u64, n: u64) -> anyhow::Result<[f64; 4]> {
    let fm = Model::from_bytes(f).map_err(|e| anyhow::anyhow!("{e}"))?;
    let qm = Model::from_bytes(q).map_err(|e| anyhow::anyhow!("{e}"))?;
    let per: Vec<[f64; 4]> = (0..n)
        .into_par_iter()
        .map(|i| {
            let (_, raster, ego) = test_input(Split::Val, seed, i);
            let ego = EgoStatus::from_features(&ego).map_err(|e| anyhow::anyhow!("{e:?}"))?;
            let o = PlanOptions { ddim_steps: 1 };
            let a = plan(&fm, &mut Box::new(Workspace::new()), &raster, &ego, &o);
            let b = plan(&qm, &mut Box::new(Int8Workspace::new()), &raster, &ego, &o);
            let (a, b) = (
                a.map_err(|e| anyhow::anyhow!("{e}"))?,
                b.map_err(|e| anyhow::anyhow!("{e}"))?,
            );
            let dist = |ta: &Trajectory, tb: &Trajectory| {
                ta.poses
                    .iter()
                    .zip(&tb.poses)
                    .map(|(p, q)| f64::from(p.x - q.x).dhypot(f64::from(p.y - q.y)))
                    .sum::<f64>()
                    / ta.poses.len() as f64
            };
            let k = a.candidates.len() as f64;
            Ok([
                dist(&a.trajectory(), &b.trajectory()),
                f64::from(u8::from(a.selected == b.selected)),
                a.candidates
                    .iter()
                    .zip(&b.candidates)
                    .map(|(x, y)| dist(x, y))
                    .sum::<f64>()
                    / k,
                a.scores
                    .iter()
                    .zip(&b.scores)
                    .map(|(x, y)| f64::from((x - y).abs()))
                    .sum::<f64>()
                    / k,
            ])
        })
        .collect::<anyhow::Result<_>>()?;
    let k = per.len().max(1) as f64;
    let mut m = [0.0; 4];
    for p in &per {
        m.iter_mut().zip(p).for_each(|(m, v)| *m += v / k);
    }
    Ok(m)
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
        "{}: {} bytes ({} train scenes, seed {}, range {:?})",
        args.out.display(),
        out.len(),
        args.calib_scenes,
        args.seed,
        args.range
    );
    if args.val_scenes > 0 {
        let [d, same, dc, ds] = val_agreement(&bytes, &out, args.seed, args.val_scenes)?;
        println!(
            "int8 vs f32 on {} val scenes: mean selected displacement {d:.4} m, same index {:.1} %, candidates {dc:.4} m, mean |Δscore| {ds:.4}",
            args.val_scenes,
            100.0 * same
        );
    }
    Ok(())
}
