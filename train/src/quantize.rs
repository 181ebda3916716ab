//! `diffrefiner-train quantize`: the int8 weight blob from the float blob.
//!
//! Calibration runs the core crate's own f32 path (`Net<FloatBackend<f32,
//! Calib>>`) on Train-split scenes; the [`Observer`] records, per activation
//! point, the value range, and per linear layer / convolution its input and
//! output points (so the layer's requantisation can fold both scales). Then:
//!
//! - activations: asymmetric int8 per tensor over `[min(lo, 0), max(hi, 0)]`,
//!   `lo`/`hi` the range (`--range`): min / max over all scenes (the
//!   default), or the clipping range of least expected squared
//!   quantisation error over a histogram of every value the scenes produced
//!   (the post-training practice of TensorRT / PyTorch's histogram
//!   observer), or a pooled percentile;
//! - weights: symmetric int8 per output channel, stored as `W` I8 +
//!   `W.scale` / `W.mult` / `W.shift` with `mult/shift` =
//!   `quantize_multiplier(s_in · s_w[c] / s_out)`; the scale `s_w[c]`
//!   (`--weight-scale`) max-abs, or searched among clipping scales for the
//!   least squared weight error, or (the default) the least expected
//!   squared output error, each weight's error weighted by its input's
//!   mean square on the calibration scenes;
//! - biases: I32 at `s_in · s_w[c]`, optionally bias-corrected
//!   (`--bias-correction`: minus the quantised weights' error on the mean
//!   calibration input);
//! - every other tensor (LayerNorm gains, tables, anchors) copied as F32;
//! - every point: `act.<name>.scale` (F32 `[1]`) and `.zero_point` (I32 `[1]`).

use crate::blob::BlobWriter;
use crate::export::test_input;
use crate::fmath::DetMath;
use crate::world::Split;
use anyhow::{bail, ensure, Context};
use diffrefiner::backend::{
    FloatBackend, Observer, Point, ACT_PREFIX, ACT_SCALE_RANGE, ACT_SCALE_SUFFIX, ACT_ZP_SUFFIX,
    WEIGHT_SCALE_RANGE,
};
use diffrefiner::format::{Blob, DType};
use diffrefiner::kernels::quantize_multiplier;
use diffrefiner::{
    plan, EgoStatus, Int8Workspace, Model, Net, Plan, PlanOptions, Trajectory, Workspace,
};
use rayon::prelude::*;
use std::collections::BTreeMap;
use std::path::PathBuf;

#[derive(clap::Args, Clone, Debug)]
pub struct QuantizeArgs {
    /// The float weight blob.
    #[arg(long, default_value = "weights/diffrefiner-f32.bin")]
    pub weights: PathBuf,
    /// The int8 blob to write.
    #[arg(long, default_value = "weights/diffrefiner-int8.bin")]
    pub out: PathBuf,
    /// Train-split scenes to calibrate on (default: best on Val-split
    /// scenes with the default methods, docs/RESULTS.md).
    #[arg(long, default_value_t = 512)]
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
    /// How each output channel's weight scale is chosen (default: best on
    /// Val-split scenes, docs/RESULTS.md).
    #[arg(long, value_enum, default_value_t = WeightScale::OutputMse)]
    pub weight_scale: WeightScale,
    /// Empirical bias correction (Nagel et al. 2019): subtract each
    /// layer's expected output error from its quantised weights, on the
    /// calibration scenes' mean input, from its bias (off by default: no
    /// gain on Val-split scenes, docs/RESULTS.md).
    #[arg(long, default_value_t = false, action = clap::ArgAction::Set)]
    pub bias_correction: bool,
    /// Per-point range search: Val-split scenes (disjoint from the
    /// reported ones) on which each point's range is chosen among clipped
    /// versions of the calibrated one by the int8 plans' agreement with
    /// the f32 plans (0: off). See `search_ranges`.
    #[arg(long, default_value_t = 0)]
    pub range_search_scenes: u64,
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

/// How the per-output-channel weight scale `s` is chosen (codes
/// `clamp(round(w / s), ±127)`).
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum WeightScale {
    /// `max|w| / 127`: no weight clipped.
    Maxabs,
    /// Least squared weight error `Σ (w − s·q)²` over clipping scales
    /// (the per-channel MSE observer of PyTorch / AIMET).
    Mse,
    /// Least expected squared output error: the weight errors weighted by
    /// their input's mean square on the calibration scenes,
    /// `Σ_j E[x_j²] (w_j − s·q_j)²` (the diagonal of the layer's output
    /// error `E[(Δw·x)²]`).
    OutputMse,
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

/// How a layer reads its input point's values: rows of `n` features, or
/// a channel-major map of `n` channels (the encoder maps, below).
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
enum Layout {
    Rows(usize),
    Chw(usize),
}

impl Layout {
    /// Of the input point `x` of a layer with weight shape `shape`.
    fn of(x: Point, shape: &[usize]) -> Layout {
        // The raster and the encoder maps are CHW (perception.rs): their
        // convolutions and 1×1 seg heads read channel planes.
        let chw = matches!(
            x,
            Point::Raster | Point::Enc1 | Point::Enc2 | Point::Enc3 | Point::Enc4
        );
        match (chw, shape.get(1)) {
            (true, Some(&c)) => Layout::Chw(c),
            _ => Layout::Rows(shape.iter().skip(1).product()),
        }
    }

    fn channels(self) -> usize {
        match self {
            Layout::Rows(n) | Layout::Chw(n) => n,
        }
    }
}

/// Per channel: the sum, the sum of squares and the count of the values.
#[derive(Clone, Debug, Default)]
pub struct Moments {
    sum: Vec<f64>,
    sq: Vec<f64>,
    n: Vec<u64>,
    /// Rows: the feature of the next value (a point may be observed in
    /// pieces of a row, e.g. FGSIM's `[Q_c; Q_d]` one half at a time).
    next: usize,
}

impl Moments {
    fn new(channels: usize) -> Self {
        Moments {
            sum: vec![0.0; channels],
            sq: vec![0.0; channels],
            n: vec![0; channels],
            next: 0,
        }
    }

    /// Adds the values of one observation laid out as `l` (rows: the next
    /// values of the row-major stream; a map: whole); false if their count
    /// does not fit the layout.
    fn add(&mut self, l: Layout, values: &[f32]) -> bool {
        let c = l.channels();
        let whole = matches!(l, Layout::Chw(_));
        if c == 0 || (whole && !values.len().is_multiple_of(c)) {
            return false;
        }
        let (block, first) = (values.len() / c, self.next);
        self.next = (first + values.len()) % c;
        for (i, &v) in values.iter().enumerate() {
            let j = if whole { i / block } else { (first + i) % c };
            let v = f64::from(v);
            self.sum[j] += v;
            self.sq[j] += v * v;
            self.n[j] += 1;
        }
        true
    }

    fn merge(&mut self, o: &Moments) {
        self.sum.iter_mut().zip(&o.sum).for_each(|(a, b)| *a += b);
        self.sq.iter_mut().zip(&o.sq).for_each(|(a, b)| *a += b);
        self.n.iter_mut().zip(&o.n).for_each(|(a, b)| *a += b);
    }

    /// Per channel (mean, mean square); 0 for a channel never seen.
    fn means(&self) -> (Vec<f64>, Vec<f64>) {
        let div = |s: &[f64]| -> Vec<f64> {
            s.iter()
                .zip(&self.n)
                .map(|(&s, &n)| if n > 0 { s / n as f64 } else { 0.0 })
                .collect()
        };
        (div(&self.sum), div(&self.sq))
    }
}

/// Per-channel values `v` expanded to a weight row of `per_out` entries
/// (weight `j` reads input channel `j / (per_out / channels)`).
fn per_weight(v: &[f64], per_out: usize) -> Vec<f64> {
    let group = (per_out / v.len().max(1)).max(1);
    (0..per_out)
        .map(|j| v.get(j / group).copied().unwrap_or(0.0))
        .collect()
}

/// Calibration observer of one scene. Pass 1 (`second` false): min / max
/// per point and the layers' points. Pass 2: histograms over `bins` and
/// the per-channel moments of the layer inputs in `layouts`.
#[derive(Default)]
struct Calib {
    ranges: BTreeMap<Point, Range>,
    second: bool,
    /// Pass 2: each point's histogram range, and its counts.
    bins: BTreeMap<Point, Range>,
    hist: BTreeMap<Point, Vec<u64>>,
    /// Pass 2: the layouts in which layers read each point, and the
    /// point's moments in each.
    layouts: BTreeMap<Point, Vec<Layout>>,
    moments: BTreeMap<(Point, Layout), Moments>,
    /// A point observed with a length its layout does not divide.
    misfit: Option<(Point, usize)>,
    /// Layer prefix → (input point, output point), every use.
    layers: BTreeMap<String, Vec<(Point, Point)>>,
}

impl Observer for Calib {
    fn observe(&mut self, point: Point, values: &[f32]) {
        if self.second {
            if let Some(r) = self.bins.get(&point) {
                let h = self.hist.entry(point).or_insert_with(|| vec![0; HIST_BINS]);
                for &v in values {
                    h[r.bin(v)] += 1;
                }
            }
            for &l in self.layouts.get(&point).map_or(&[][..], |v| &v[..]) {
                let m = self
                    .moments
                    .entry((point, l))
                    .or_insert_with(|| Moments::new(l.channels()));
                if !m.add(l, values) {
                    self.misfit = Some((point, values.len()));
                }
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

/// Codes of `row` at scale `s`: `clamp(round(w / s), ±127)`.
fn weight_codes(row: &[f32], s: f32) -> impl Iterator<Item = i8> + '_ {
    row.iter()
        .map(move |&v| (v / s).round().clamp(-127.0, 127.0) as i8)
}

/// `Σ_j imp_j (w_j − s·q_j)²` of `row` quantised at scale `s`, the error
/// of the dequantised weights as the runtime's f32 products see them.
fn weight_error(row: &[f32], s: f32, imp: &[f64]) -> f64 {
    row.iter()
        .zip(weight_codes(row, s))
        .zip(imp)
        .map(|((&w, q), &i)| {
            let d = f64::from(w) - f64::from(s) * f64::from(q);
            i * d * d
        })
        .sum()
}

/// Clipping scales tried per channel by [`quantize_weights_search`]:
/// `α · max|w| / 127` for `α = 1 − k / (2·CLIP_GRID)`, `k = 0..=CLIP_GRID`
/// (down to half the max-abs scale, in steps of 0.5 %).
pub const CLIP_GRID: usize = 100;

/// Per-output-channel symmetric int8 weights at `max|w| / 127`: `(q, scale)`.
pub fn quantize_weights(w: &[f32], channels: usize) -> (Vec<i8>, Vec<f32>) {
    quantize_weights_by(w, channels, |_, m| m / 127.0)
}

/// Per-output-channel symmetric int8 weights at the scale of least
/// `weight_error` with per-weight importance `imp` (one per weight of a
/// row: all 1 for the weights' own MSE) among the [`CLIP_GRID`] clipping
/// scales; ties keep the larger scale, so a channel without outliers keeps
/// max-abs.
pub fn quantize_weights_search(w: &[f32], channels: usize, imp: &[f64]) -> (Vec<i8>, Vec<f32>) {
    quantize_weights_by(w, channels, |row, m| {
        let base = m / 127.0;
        let mut best = (weight_error(row, base, imp), base);
        for k in 1..=CLIP_GRID {
            let s = base * (1.0 - k as f32 / (2 * CLIP_GRID) as f32);
            let e = weight_error(row, s, imp);
            if e < best.0 {
                best = (e, s);
            }
        }
        best.1
    })
}

/// Per channel `scale(row, max|w|)` (1 for an all-zero row) and the codes.
fn quantize_weights_by(
    w: &[f32],
    channels: usize,
    scale: impl Fn(&[f32], f32) -> f32,
) -> (Vec<i8>, Vec<f32>) {
    let per = w.len() / channels.max(1);
    let mut q = Vec::with_capacity(w.len());
    let mut scales = Vec::with_capacity(channels);
    for row in w.chunks_exact(per.max(1)) {
        let m = row.iter().fold(0.0f32, |a, &v| a.max(v.abs()));
        let s = if m > 0.0 { scale(row, m) } else { 1.0 };
        scales.push(s);
        q.extend(weight_codes(row, s));
    }
    (q, scales)
}

/// Bias correction (Nagel et al. 2019, §4.2): per output channel `c`, the
/// float bias minus the expected error the quantised weights add to the
/// layer's output, `b_c − Σ_j (s_c·q_cj − w_cj) · E[x_j]`, with `mean`
/// the input's mean per weight of a row (so the int8 layer's output has
/// the float layer's mean on the calibration inputs).
pub fn corrected_bias(w: &[f32], q: &[i8], scales: &[f32], b: &[f32], mean: &[f64]) -> Vec<f64> {
    let per = mean.len().max(1);
    w.chunks_exact(per)
        .zip(q.chunks_exact(per))
        .zip(scales.iter().zip(b))
        .map(|((wr, qr), (&s, &b))| {
            let err: f64 = wr
                .iter()
                .zip(qr)
                .zip(mean)
                .map(|((&w, &q), &m)| (f64::from(s) * f64::from(q) - f64::from(w)) * m)
                .sum();
            f64::from(b) - err
        })
        .collect()
}

/// What calibration measured.
struct Calibration {
    /// Per point (lo, hi).
    ranges: BTreeMap<Point, Range>,
    /// Each layer's (input, output) points.
    layers: BTreeMap<String, (Point, Point)>,
    /// Pass 2 (when needed): per (input point, layout) of every layer, the
    /// input's per-channel moments.
    moments: BTreeMap<(Point, Layout), Moments>,
}

impl QuantizeArgs {
    /// Whether calibration needs its second pass.
    fn second_pass(&self) -> bool {
        self.range != RangeMethod::Minmax
            || self.bias_correction
            || self.weight_scale == WeightScale::OutputMse
    }
}

/// The shape of F32 tensor `name` of `blob`, and its values.
fn f32_tensor(blob: &Blob<'_>, name: &str) -> anyhow::Result<(Vec<f32>, Vec<usize>)> {
    let t = blob
        .tensor(name)
        .map_err(|e| anyhow::anyhow!("weight blob: {e}"))?;
    ensure!(t.dtype() == DType::F32, "{name}: not F32");
    let v: Vec<f32> = t
        .f32()
        .map_err(|e| anyhow::anyhow!("{name}: {e}"))?
        .iter()
        .collect();
    finite(name, &v)?;
    Ok((v, t.shape().dims().iter().map(|&d| d as usize).collect()))
}

/// Refuses a non-finite float parameter: quantised, a NaN would become
/// the zero point (or an arbitrary code) and the int8 blob would hide it.
pub fn finite(name: &str, v: &[f32]) -> anyhow::Result<()> {
    match v.iter().position(|x| !x.is_finite()) {
        None => Ok(()),
        Some(i) => bail!(
            "weight {name}: element {i} is {}: quantisation needs finite float weights",
            v[i]
        ),
    }
}

/// Every F32 tensor of the float blob is finite ([`finite`]).
fn finite_weights(blob: &Blob<'_>) -> anyhow::Result<()> {
    for t in blob.tensors() {
        if t.dtype() == DType::F32 {
            let v: Vec<f32> = t
                .f32()
                .map_err(|e| anyhow::anyhow!("{e}"))?
                .iter()
                .collect();
            finite(t.name(), &v)?;
        }
    }
    Ok(())
}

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

/// Runs the calibration: min / max per point (pass 1), then if
/// [`QuantizeArgs::second_pass`] a histogram per point over that range
/// and the layer inputs' moments (pass 2).
fn calibrate(bytes: &[u8], args: &QuantizeArgs) -> anyhow::Result<Calibration> {
    // Check the blob once up front for a readable error.
    Net::<FloatBackend<f32>>::load(bytes).map_err(|e| anyhow::anyhow!("{e}"))?;
    let blob = Blob::parse(bytes).map_err(|e| anyhow::anyhow!("weight blob: {e}"))?;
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
    if !args.second_pass() {
        return Ok(Calibration {
            ranges,
            layers,
            moments: BTreeMap::new(),
        });
    }
    let bins: BTreeMap<Point, Range> = if args.range == RangeMethod::Minmax {
        BTreeMap::new()
    } else {
        ranges.iter().map(|(&p, &r)| (p, r.with_zero())).collect()
    };
    let mut layouts: BTreeMap<Point, Vec<Layout>> = BTreeMap::new();
    for (name, &(xp, _)) in &layers {
        let (_, shape) = f32_tensor(&blob, &format!("{name}.weight"))?;
        let l = layouts.entry(xp).or_default();
        let lay = Layout::of(xp, &shape);
        if !l.contains(&lay) {
            l.push(lay);
        }
    }
    let mut hist: BTreeMap<Point, Vec<u64>> = BTreeMap::new();
    let mut moments: BTreeMap<(Point, Layout), Moments> = BTreeMap::new();
    let pass = run_pass(bytes, &inputs, || Calib {
        second: true,
        bins: bins.clone(),
        layouts: layouts.clone(),
        ..Calib::default()
    })?;
    for c in pass {
        if let Some((p, n)) = c.misfit {
            bail!("point {p} observed with {n} values, not a multiple of its layer's input width");
        }
        if let Some(((p, l), _)) = c.moments.iter().find(|(_, m)| m.next != 0) {
            bail!("point {p} observed in a partial row of its layer's input width {l:?}");
        }
        for (p, h) in c.hist {
            let acc = hist.entry(p).or_insert_with(|| vec![0; HIST_BINS]);
            acc.iter_mut().zip(&h).for_each(|(a, b)| *a += b);
        }
        for (k, m) in c.moments {
            moments
                .entry(k)
                .or_insert_with(|| Moments::new(k.1.channels()))
                .merge(&m);
        }
    }
    if args.range != RangeMethod::Minmax {
        for (&p, &r) in &bins {
            let h = hist.get(&p).map_or(&[][..], |h| &h[..]);
            let c = match args.range {
                RangeMethod::Percentile => percentile_range(h, r, args.percentile),
                _ => mse_range(h, r),
            };
            ranges.insert(p, c);
        }
    }
    Ok(Calibration {
        ranges,
        layers,
        moments,
    })
}

/// One layer's quantised weights (independent of the activation ranges).
struct QuantLayer {
    name: String,
    shape: Vec<usize>,
    q: Vec<i8>,
    scales: Vec<f32>,
    /// Float biases (bias-corrected when asked).
    bias: Vec<f64>,
    x: Point,
    y: Point,
}

/// Every layer's weights quantised by `args.weight_scale`.
fn quantize_layers(
    blob: &Blob<'_>,
    cal: &Calibration,
    args: &QuantizeArgs,
) -> anyhow::Result<Vec<QuantLayer>> {
    let mut out = Vec::new();
    for (name, &(xp, yp)) in &cal.layers {
        let (wv, shape) = f32_tensor(blob, &format!("{name}.weight"))?;
        let (bv, _) = f32_tensor(blob, &format!("{name}.bias"))?;
        let ch = shape.first().copied().unwrap_or(1);
        let per_out = wv.len() / ch.max(1);
        // The input's per-weight (mean, mean square), when measured.
        let stats = cal.moments.get(&(xp, Layout::of(xp, &shape))).map(|m| {
            let (mean, sq) = m.means();
            (per_weight(&mean, per_out), per_weight(&sq, per_out))
        });
        let need = |what: &str| {
            stats
                .as_ref()
                .with_context(|| format!("{name}: no input moments for {what}"))
        };
        let (q, scales) = match args.weight_scale {
            WeightScale::Maxabs => quantize_weights(&wv, ch),
            WeightScale::Mse => quantize_weights_search(&wv, ch, &vec![1.0; per_out]),
            WeightScale::OutputMse => quantize_weights_search(&wv, ch, &need("output-mse")?.1),
        };
        let bias: Vec<f64> = if args.bias_correction {
            corrected_bias(&wv, &q, &scales, &bv, &need("bias correction")?.0)
        } else {
            bv.iter().map(|&b| f64::from(b)).collect()
        };
        out.push(QuantLayer {
            name: name.clone(),
            shape,
            q,
            scales,
            bias,
            x: xp,
            y: yp,
        });
    }
    Ok(out)
}

/// The int8 blob: `layers` with their requantisation for the activation
/// `ranges` (a point without one gets ±1), every other tensor of `blob`
/// copied as F32.
fn assemble(
    blob: &Blob<'_>,
    layers: &[QuantLayer],
    ranges: &BTreeMap<Point, Range>,
) -> anyhow::Result<Vec<u8>> {
    let mut qp: BTreeMap<Point, (f32, i8)> = BTreeMap::new();
    let mut w = BlobWriter::new();
    for p in Point::ALL {
        // The raster is byte/255 exactly: its codes are byte − 128.
        let (s, z) = match (p, ranges.get(&p)) {
            (Point::Raster, _) => (1.0 / 255.0, -128),
            (_, Some(r)) => act_qparams(r.lo, r.hi),
            (_, None) => act_qparams(-1.0, 1.0),
        };
        // The runtime refuses a scale outside this range at load.
        ensure!(
            ACT_SCALE_RANGE.contains(&s),
            "point {p}: activation scale {s:e} outside the supported {ACT_SCALE_RANGE:?}"
        );
        qp.insert(p, (s, z));
        let name = format!("{ACT_PREFIX}{p}");
        w.add_f32(&format!("{name}{ACT_SCALE_SUFFIX}"), &[1], &[s])?;
        w.add_i32(&format!("{name}{ACT_ZP_SUFFIX}"), &[1], &[i32::from(z)])?;
    }
    let mut done = std::collections::BTreeSet::new();
    for l in layers {
        let (s_in, s_out) = (qp[&l.x].0, qp[&l.y].0);
        let ch = l.scales.len();
        if let Some(s) = l.scales.iter().find(|s| !WEIGHT_SCALE_RANGE.contains(s)) {
            bail!(
                "{}: weight scale {s:e} outside the supported {WEIGHT_SCALE_RANGE:?}",
                l.name
            );
        }
        let mut mult = Vec::with_capacity(ch);
        let mut shift = Vec::with_capacity(ch);
        let mut bias = Vec::with_capacity(ch);
        for (&s, &b) in l.scales.iter().zip(&l.bias) {
            let (m, sh) = quantize_multiplier(f64::from(s_in) * f64::from(s) / f64::from(s_out))
                .map_err(|e| anyhow::anyhow!("{}: {e:?}", l.name))?;
            mult.push(m);
            shift.push(sh);
            // The runtime dequantises with the f32 product s_in·s_w.
            let bq = (b / f64::from(s_in * s)).round();
            bias.push(bq.clamp(f64::from(i32::MIN), f64::from(i32::MAX)) as i32);
        }
        let name = &l.name;
        w.add_quantized(
            &format!("{name}.weight"),
            &l.shape,
            &l.q,
            &l.scales,
            &mult,
            &shift,
        )?;
        w.add_i32(&format!("{name}.bias"), &[ch], &bias)?;
        done.insert(format!("{name}.weight"));
        done.insert(format!("{name}.bias"));
    }
    for t in blob.tensors() {
        if done.contains(t.name()) {
            continue;
        }
        let (v, shape) = f32_tensor(blob, t.name())?;
        w.add_f32(t.name(), &shape, &v)?;
    }
    Ok(w.finish())
}

/// The int8 blob of the float blob `bytes`.
pub fn quantize(bytes: &[u8], args: &QuantizeArgs) -> anyhow::Result<Vec<u8>> {
    ensure!(args.calib_scenes > 0, "--calib-scenes must be positive");
    let blob = Blob::parse(bytes).map_err(|e| anyhow::anyhow!("weight blob: {e}"))?;
    finite_weights(&blob)?;
    let cal = calibrate(bytes, args)?;
    let layers = quantize_layers(&blob, &cal, args)?;
    let mut ranges = cal.ranges.clone();
    if args.range_search_scenes > 0 {
        ranges = search_ranges(bytes, &blob, &layers, ranges, args)?;
    }
    assemble(&blob, &layers, &ranges)
}

/// Clipping factors `search_ranges` tries per point: both ends of the
/// calibrated range times `α` (1 = the calibrated range itself, first, so
/// ties keep it).
pub const RANGE_SEARCH_ALPHAS: [f32; 5] = [1.0, 0.85, 0.7, 0.55, 0.4];

/// Metres of expected selected-plan displacement per unit of error in the
/// f32 plan's top-two score margin, for [`search_cost`]: on 2048 Val-split
/// scenes the min/max blob flipped the selection in 2.2 % of scenes at a
/// mean top-two margin error of 0.10, each flip ≈ 2.9 m (docs/RESULTS.md),
/// so 0.022 · 2.9 / 0.10.
pub const FLIP_METRES_PER_MARGIN: f64 = 0.64;

/// First Val-split scene index of the range search's scenes: disjoint from
/// the `0..` scenes the agreement is reported on.
pub const RANGE_SEARCH_FIRST_SCENE: u64 = 1 << 20;

/// The search's cost of int8 plan `b` against f32 plan `a`: the xy
/// displacement (mean over poses) of the candidate the f32 plan selects
/// plus [`FLIP_METRES_PER_MARGIN`] × the error of its top-two score
/// margin. Both are smooth in the quantisation error, unlike the
/// selection itself (a flip costs metres on a near tie, so a few flips on
/// a few hundred scenes are noise), and together estimate the expected
/// selected-plan displacement.
pub fn search_cost(a: &Plan, b: &Plan) -> f64 {
    let (i, j) = top_two(&a.scores);
    let margin = |p: &Plan| f64::from(p.scores[i]) - f64::from(p.scores[j]);
    mean_xy_distance(&a.candidates[i], &b.candidates[i])
        + FLIP_METRES_PER_MARGIN * (margin(a) - margin(b)).abs()
}

/// Indices of the largest and the second largest score (first on ties).
fn top_two(s: &[f32]) -> (usize, usize) {
    let mut best = (0, usize::MAX);
    for (k, &v) in s.iter().enumerate().skip(1) {
        if v > s[best.0] {
            best = (k, best.0);
        } else if best.1 == usize::MAX || v > s[best.1] {
            best.1 = k;
        }
    }
    (best.0, if best.1 == usize::MAX { 0 } else { best.1 })
}

/// Mean over poses of the xy distance between two trajectories.
pub fn mean_xy_distance(ta: &Trajectory, tb: &Trajectory) -> f64 {
    ta.poses
        .iter()
        .zip(&tb.poses)
        .map(|(p, q)| f64::from(p.x - q.x).dhypot(f64::from(p.y - q.y)))
        .sum::<f64>()
        / ta.poses.len() as f64
}

/// Per-point range search (`--range-search-scenes`): one pass of
/// coordinate descent over the points in network order, each point's
/// range among [`RANGE_SEARCH_ALPHAS`] × its calibrated range, keeping the
/// one of least mean [`search_cost`] of the int8 plans against the f32
/// plans on Val-split scenes from [`RANGE_SEARCH_FIRST_SCENE`]. Clipping
/// trades a point's rare large values for a finer step on the rest; which
/// side wins depends on what the network downstream does with them, which
/// only the end result shows.
fn search_ranges(
    bytes: &[u8],
    blob: &Blob<'_>,
    layers: &[QuantLayer],
    mut ranges: BTreeMap<Point, Range>,
    args: &QuantizeArgs,
) -> anyhow::Result<BTreeMap<Point, Range>> {
    let inputs = val_inputs(
        args.seed,
        RANGE_SEARCH_FIRST_SCENE,
        args.range_search_scenes,
    )?;
    let fm = Model::from_bytes(bytes).map_err(|e| anyhow::anyhow!("{e}"))?;
    let reference = plans(&fm, &inputs, false)?;
    let cost = |ranges: &BTreeMap<Point, Range>| -> anyhow::Result<f64> {
        let q = assemble(blob, layers, ranges)?;
        let qm = Model::from_bytes(&q).map_err(|e| anyhow::anyhow!("{e}"))?;
        let got = plans(&qm, &inputs, true)?;
        Ok(reference
            .iter()
            .zip(&got)
            .map(|(a, b)| search_cost(a, b))
            .sum::<f64>()
            / reference.len().max(1) as f64)
    };
    let mut best = cost(&ranges)?;
    println!(
        "range search on {} val scenes: start cost {best:.5}",
        inputs.len()
    );
    for p in Point::ALL {
        let Some(&base) = ranges.get(&p) else {
            continue;
        };
        if p == Point::Raster {
            continue;
        }
        let mut keep = (best, base);
        for &a in &RANGE_SEARCH_ALPHAS[1..] {
            let r = Range {
                lo: base.lo * a,
                hi: base.hi * a,
            };
            ranges.insert(p, r);
            let c = cost(&ranges)?;
            if c == best && a == RANGE_SEARCH_ALPHAS[1] {
                // Nothing quantised reads this point's grid: skip it.
                break;
            }
            if c < keep.0 {
                keep = (c, r);
            }
        }
        ranges.insert(p, keep.1);
        if keep.0 < best {
            println!(
                "  {p}: × {:.2} → cost {:.5}",
                keep.1.hi.max(keep.1.lo.abs()) / base.hi.max(base.lo.abs()),
                keep.0
            );
        }
        best = keep.0;
    }
    Ok(ranges)
}

/// Val-split inputs `first..first + n`.
fn val_inputs(seed: u64, first: u64, n: u64) -> anyhow::Result<Vec<(Vec<u8>, EgoStatus)>> {
    (first..first + n)
        .into_par_iter()
        .map(|i| {
            let (_, raster, ego) = test_input(Split::Val, seed, i);
            let ego = EgoStatus::from_features(&ego).map_err(|e| anyhow::anyhow!("{e:?}"))?;
            Ok((raster, ego))
        })
        .collect()
}

/// 1-step plans of `m` (int8 workspace when `int8`) on `inputs`.
fn plans(m: &Model<'_>, inputs: &[(Vec<u8>, EgoStatus)], int8: bool) -> anyhow::Result<Vec<Plan>> {
    let o = PlanOptions { ddim_steps: 1 };
    inputs
        .par_iter()
        .map(|(raster, ego)| {
            if int8 {
                plan(m, &mut Box::new(Int8Workspace::new()), raster, ego, &o)
            } else {
                plan(m, &mut Box::new(Workspace::new()), raster, ego, &o)
            }
            .map_err(|e| anyhow::anyhow!("{e}"))
        })
        .collect()
}

/// One scene's int8 (`b`) vs f32 (`a`) figures: the selected trajectories'
/// mean xy distance, the same selected index (0 or 1), the 20 candidates'
/// mean xy distance and mean |Δscore|.
pub fn plan_agreement(a: &Plan, b: &Plan) -> [f64; 4] {
    let k = a.candidates.len() as f64;
    [
        mean_xy_distance(&a.trajectory(), &b.trajectory()),
        f64::from(u8::from(a.selected == b.selected)),
        a.candidates
            .iter()
            .zip(&b.candidates)
            .map(|(x, y)| mean_xy_distance(x, y))
            .sum::<f64>()
            / k,
        a.scores
            .iter()
            .zip(&b.scores)
            .map(|(x, y)| f64::from((x - y).abs()))
            .sum::<f64>()
            / k,
    ]
}

/// Int8 (`q`) vs f32 (`f`) plans (1 DDIM step) on Val scenes `0..n`,
/// means over scenes of: the selected trajectories' mean xy distance, the
/// same selected index (a share), the 20 candidates' mean xy distance and
/// mean |Δscore|.
pub fn val_agreement(f: &[u8], q: &[u8], seed: u64, n: u64) -> anyhow::Result<[f64; 4]> {
    let fm = Model::from_bytes(f).map_err(|e| anyhow::anyhow!("{e}"))?;
    let qm = Model::from_bytes(q).map_err(|e| anyhow::anyhow!("{e}"))?;
    let inputs = val_inputs(seed, 0, n)?;
    let (fa, qa) = (plans(&fm, &inputs, false)?, plans(&qm, &inputs, true)?);
    let per: Vec<[f64; 4]> = fa
        .iter()
        .zip(&qa)
        .map(|(a, b)| plan_agreement(a, b))
        .collect();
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
        "{}: {} bytes ({} train scenes, seed {}, range {:?}, weight scale {:?}, bias correction {})",
        args.out.display(),
        out.len(),
        args.calib_scenes,
        args.seed,
        args.range,
        args.weight_scale,
        args.bias_correction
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

#[cfg(test)]
mod tests {
    use super::*;

    /// Issue 17.5: a NaN or infinite float weight is refused by name
    /// before any calibration (before, `quantize` turned it into codes
    /// and the int8 blob hid it).
    #[test]
    fn quantize_refuses_non_finite_weights_by_name() {
        let path =
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../weights/diffrefiner-f32.bin");
        let bytes = std::fs::read(path).unwrap();
        let blob = Blob::parse(&bytes).unwrap();
        let victim = "perception.seg.out.weight";
        let names: Vec<String> = blob.tensors().map(|t| t.name().to_string()).collect();
        let victim = names
            .iter()
            .find(|n| n.starts_with("perception.seg") && n.ends_with(".weight"))
            .map_or(victim, |n| n.as_str());
        let args = QuantizeArgs {
            weights: PathBuf::new(),
            out: PathBuf::new(),
            calib_scenes: 1,
            seed: 0,
            range: RangeMethod::Minmax,
            percentile: 99.99,
            weight_scale: WeightScale::Maxabs,
            bias_correction: false,
            range_search_scenes: 0,
            val_scenes: 0,
            f16_out: None,
        };
        for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
            let mut w = BlobWriter::new();
            for t in blob.tensors() {
                let dims: Vec<usize> = t.shape().dims().iter().map(|&d| d as usize).collect();
                let mut v: Vec<f32> = t.f32().unwrap().iter().collect();
                if t.name() == victim {
                    v[3] = bad;
                }
                w.add_f32(t.name(), &dims, &v).unwrap();
            }
            let e = quantize(&w.finish(), &args).unwrap_err().to_string();
            assert!(
                e.contains(victim) && e.contains("element 3") && e.contains("finite"),
                "{bad}: {e}"
            );
        }
        assert!(finite("x", &[0.0, f32::MAX, f32::MIN_POSITIVE]).is_ok());
        assert!(finite("x", &[0.0, f32::NAN]).is_err());
    }

    /// Error of `row` at scale `s`, written out independently.
    fn err(row: &[f32], s: f32) -> f64 {
        row.iter()
            .map(|&w| {
                let q = (f64::from(w) / f64::from(s)).round().clamp(-127.0, 127.0);
                let e = f64::from(w) - q * f64::from(s);
                e * e
            })
            .sum()
    }

    #[test]
    fn clip_search_finds_the_known_optimum() {
        // Values on a grid of step d, n = −126..=126, and one outlier M at
        // 127·d / 0.975: near s = d (α = 0.975 on the grid) every grid value
        // is almost exact and only the outlier clips, (M − 127 d)²; scales
        // further off misalign the 253 grid values.
        let d = 0.01f32;
        let m = 127.0 * d / 0.975;
        let mut row: Vec<f32> = (-126..=126).map(|n| n as f32 * d).collect();
        row.push(m);
        let n = row.len();
        let (q, s) = quantize_weights_search(&row, 1, &vec![1.0; n]);
        assert!((s[0] - d).abs() <= 1e-6 * d, "scale {} vs {d}", s[0]);
        assert_eq!(q[0], -126);
        assert_eq!(q[n - 1], 127);
        let best = err(&row, s[0]);
        let clip = f64::from(m - 127.0 * d);
        assert!((best / (clip * clip) - 1.0).abs() < 1e-3);
        // A fine brute force over the whole searched span finds the same
        // optimum (to 2 %: the grid's 0.5 % steps straddle it).
        let fine = (0..=20_000)
            .map(|k| err(&row, m / 127.0 * (0.5 + 0.5 * k as f32 / 20_000.0)))
            .fold(f64::MAX, f64::min);
        assert!(fine <= best && best <= 1.02 * fine, "{best} vs {fine}");
        // …and max-abs is much worse.
        assert!(err(&row, m / 127.0) > 1.5 * best);
        // An outlier that matters most is not clipped.
        let mut imp = vec![1.0; n];
        imp[n - 1] = 1e6;
        assert_eq!(quantize_weights_search(&row, 1, &imp).1[0], m / 127.0);
        // A row without outliers keeps max-abs, exactly.
        let row: Vec<f32> = (-127..=127).map(|n| n as f32 * d).collect();
        let (_, s) = quantize_weights_search(&row, 1, &vec![1.0; row.len()]);
        assert_eq!(s[0], quantize_weights(&row, 1).1[0]);
    }

    #[test]
    fn bias_correction_removes_the_weight_error_on_the_mean_input() {
        // 2 outputs × 3 inputs, weights off the int8 grid; inputs with a
        // non-zero mean: the quantised layer's mean output is off by
        // (ŵ − w)·E[x] until corrected.
        let w = [1.0f32, 0.3, -0.77, -0.05, 0.499, 0.0123];
        let b = [0.1f32, -0.2];
        let xs = [[1.0f64, 2.0, 0.5], [3.0, -1.0, 2.5], [0.5, 4.0, 1.0]];
        let (q, s) = quantize_weights(&w, 2);
        let mean: Vec<f64> = (0..3)
            .map(|j| xs.iter().map(|x| x[j]).sum::<f64>() / 3.0)
            .collect();
        let out = |wd: &dyn Fn(usize) -> f64, bias: &dyn Fn(usize) -> f64, c: usize| -> f64 {
            xs.iter()
                .map(|x| (0..3).map(|j| wd(c * 3 + j) * x[j]).sum::<f64>() + bias(c))
                .sum::<f64>()
                / 3.0
        };
        let deq = |i: usize| f64::from(s[i / 3]) * f64::from(q[i]);
        let bc = corrected_bias(&w, &q, &s, &b, &mean);
        for c in 0..2 {
            let want = out(&|i| f64::from(w[i]), &|c| f64::from(b[c]), c);
            let plain = out(&deq, &|c| f64::from(b[c]), c);
            let fixed = out(&deq, &|c| bc[c], c);
            assert!(
                (plain - want).abs() > 1e-4,
                "channel {c}: no error to correct"
            );
            assert!(
                (fixed - want).abs() < 1e-9,
                "channel {c}: {fixed} vs {want}"
            );
        }
    }

    #[test]
    fn moments_follow_the_layout_and_expand_per_weight() {
        // Rows of 2 features: columns; a 2-channel 1×2 map: planes.
        let v = [1.0f32, 10.0, 3.0, 20.0];
        let mut r = Moments::new(2);
        assert!(r.add(Layout::Rows(2), &v));
        assert_eq!(r.means(), (vec![2.0, 15.0], vec![5.0, 250.0]));
        let mut c = Moments::new(2);
        assert!(c.add(Layout::Chw(2), &v));
        assert_eq!(c.means().0, vec![5.5, 11.5]);
        assert!(!c.add(Layout::Chw(3), &v), "4 values are not 3 planes");
        // Rows observed in pieces continue the row.
        let mut p = Moments::new(2);
        for piece in [&v[..1], &v[1..3], &v[3..]] {
            assert!(p.add(Layout::Rows(2), piece));
        }
        assert_eq!((p.means(), p.next), (r.means(), 0));
        // A conv row (2 channels × 2 taps) reads channel j / 2.
        assert_eq!(per_weight(&[1.0, 2.0], 4), vec![1.0, 1.0, 2.0, 2.0]);
        assert_eq!(
            Layout::of(Point::Enc1, &[32, 16, 3, 3]),
            Layout::Chw(16),
            "encoder maps are channel-major"
        );
        assert_eq!(Layout::of(Point::RefQuery, &[64, 64]), Layout::Rows(64));
    }
}
