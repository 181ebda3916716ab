//! Where the int8 path's error comes from, on Val-split scenes: the f32
//! path against (a) the int8 blob itself, (b) the f32 path with only the
//! weights rounded to the int8 blob's grid (`s_c · q`), (c) the f32 path
//! with only the activations rounded to their int8 grid (fake quantisation
//! through [`Observer::rewrite`]), (d) both; and, with `points`, the
//! activation points one at a time, ranked by the score error each alone
//! causes.
//!
//! `cargo run --release -p diffrefiner-train --example quant_diag -- F32_BLOB INT8_BLOB [split|points] [SCENES]`

use anyhow::{anyhow, Context};
use diffrefiner::backend::{
    FloatBackend, Observer, Point, ACT_PREFIX, ACT_SCALE_SUFFIX, ACT_ZP_SUFFIX,
};
use diffrefiner::format::{Blob, DType};
use diffrefiner::{plan, EgoStatus, Int8Workspace, Model, Net, Plan, PlanOptions, Workspace};
use diffrefiner_train::blob::BlobWriter;
use diffrefiner_train::export::test_input;
use diffrefiner_train::quantize::plan_agreement;
use diffrefiner_train::world::Split;
use rayon::prelude::*;

/// Rounds the enabled points to their int8 grid (`s`, `z` per point).
#[derive(Clone)]
struct FakeQuant {
    qp: Vec<(f32, i32)>,
    on: Vec<bool>,
}

impl Observer for FakeQuant {
    fn observe(&mut self, _: Point, _: &[f32]) {}

    fn rewrite(&mut self, p: Point, values: &mut [f32]) {
        if !self.on[p.index()] {
            return;
        }
        let (s, z) = self.qp[p.index()];
        for v in values {
            let q = (libm::roundf(*v / s) + z as f32).clamp(-128.0, 127.0);
            *v = (q - z as f32) * s;
        }
    }
}

/// The points `Backend::linear_add_norm` keeps at accumulator precision.
const RESIDUAL_BRANCH_OUTPUTS: [Point; 12] = [
    Point::L0SaOut,
    Point::L0CaOut,
    Point::L0FfnOut,
    Point::L1SaOut,
    Point::L1CaOut,
    Point::L1FfnOut,
    Point::PropCaOut,
    Point::PropFfnOut,
    Point::AgentAttnOut,
    Point::EgoAttnOut,
    Point::RefFfnOut,
    Point::BevModOut,
];

fn act_qparams(q: &Blob<'_>) -> anyhow::Result<Vec<(f32, i32)>> {
    Point::ALL
        .iter()
        .map(|p| {
            let name = format!("{ACT_PREFIX}{p}");
            let s = q
                .tensor(&format!("{name}{ACT_SCALE_SUFFIX}"))
                .and_then(|t| t.f32())
                .map_err(|e| anyhow!("{name}: {e}"))?
                .get(0)
                .context("empty scale")?;
            let z = q
                .tensor(&format!("{name}{ACT_ZP_SUFFIX}"))
                .and_then(|t| t.i32())
                .map_err(|e| anyhow!("{name}: {e}"))?
                .get(0)
                .context("empty zero point")?;
            Ok((s, z))
        })
        .collect()
}

/// The f32 blob with every weight the int8 blob quantises replaced by its
/// dequantised value.
fn weights_rounded(f: &Blob<'_>, q: &Blob<'_>) -> anyhow::Result<Vec<u8>> {
    let mut w = BlobWriter::new();
    for t in f.tensors() {
        let shape: Vec<usize> = t.shape().dims().iter().map(|&d| d as usize).collect();
        let v: Vec<f32> = match q.tensor(t.name()) {
            Ok(qt) if qt.dtype() == DType::I8 => {
                let qv = q.quantized(t.name()).map_err(|e| anyhow!("{e}"))?;
                let per = qv.weight.len() / shape[0];
                qv.weight
                    .iter()
                    .enumerate()
                    .map(|(i, &c)| qv.scale.get(i / per).unwrap_or(0.0) * f32::from(c))
                    .collect()
            }
            _ => t.f32().map_err(|e| anyhow!("{e}"))?.iter().collect(),
        };
        w.add_f32(t.name(), &shape, &v)?;
    }
    Ok(w.finish())
}

fn inputs(n: u64) -> anyhow::Result<Vec<(Vec<u8>, EgoStatus)>> {
    (0..n)
        .map(|i| {
            let (_, r, e) = test_input(Split::Val, 0, i);
            Ok((
                r,
                EgoStatus::from_features(&e).map_err(|e| anyhow!("{e:?}"))?,
            ))
        })
        .collect()
}

fn float_plans(
    bytes: &[u8],
    ins: &[(Vec<u8>, EgoStatus)],
    fq: &FakeQuant,
) -> anyhow::Result<Vec<Plan>> {
    ins.par_iter()
        .map(|(r, e)| {
            let net =
                Net::<FloatBackend<f32, FakeQuant>>::load(bytes).map_err(|e| anyhow!("{e}"))?;
            let mut b = FloatBackend::<f32, FakeQuant>::new(fq.clone());
            net.plan(
                &mut b,
                &mut Box::new(Workspace::new()),
                r,
                e,
                &PlanOptions { ddim_steps: 1 },
            )
            .map_err(|e| anyhow!("{e}"))
        })
        .collect()
}

fn int8_plans(bytes: &[u8], ins: &[(Vec<u8>, EgoStatus)]) -> anyhow::Result<Vec<Plan>> {
    let m = Model::from_bytes(bytes).map_err(|e| anyhow!("{e}"))?;
    ins.par_iter()
        .map(|(r, e)| {
            plan(
                &m,
                &mut Box::new(Int8Workspace::new()),
                r,
                e,
                &PlanOptions { ddim_steps: 1 },
            )
            .map_err(|e| anyhow!("{e}"))
        })
        .collect()
}

/// (selected displacement, same index, candidates' displacement, mean
/// |Δscore|, mean |Δ(top-1 − top-2 margin)| of the reference's top two).
fn compare(a: &[Plan], b: &[Plan]) -> [f64; 5] {
    let mut m = [0.0; 5];
    for (a, b) in a.iter().zip(b) {
        let mut order: Vec<usize> = (0..a.scores.len()).collect();
        order.sort_by(|&i, &j| a.scores[j].total_cmp(&a.scores[i]));
        let (i, j) = (order[0], order[1]);
        let margin = |p: &Plan| f64::from(p.scores[i] - p.scores[j]);
        let [d, same, c, s] = plan_agreement(a, b);
        let v = [d, same, c, s, (margin(a) - margin(b)).abs()];
        m.iter_mut().zip(v).for_each(|(m, v)| *m += v);
    }
    let n = a.len().max(1) as f64;
    m.map(|v| v / n)
}

fn row(name: &str, m: [f64; 5]) {
    println!(
        "{name:<34} sel {:.4} m  same {:5.1} %  cand {:.4} m  |dscore| {:.4}  |dmargin| {:.4}",
        m[0],
        100.0 * m[1],
        m[2],
        m[3],
        m[4]
    );
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let (fp, qpth) = (
        args.first().context("F32_BLOB")?,
        args.get(1).context("INT8_BLOB")?,
    );
    let mode = args.get(2).map_or("split", String::as_str);
    let n: u64 = args.get(3).map_or(Ok(256), |s| s.parse())?;
    let fb = std::fs::read(fp)?;
    let qb = std::fs::read(qpth)?;
    let (f, q) = (
        Blob::parse(&fb).map_err(|e| anyhow!("{e}"))?,
        Blob::parse(&qb).map_err(|e| anyhow!("{e}"))?,
    );
    let qp = act_qparams(&q)?;
    let off = FakeQuant {
        qp: qp.clone(),
        on: vec![false; Point::COUNT],
    };
    let mut all = off.clone();
    all.on.iter_mut().for_each(|o| *o = true);
    // The raster is exact in int8 (byte − 128); the residual branches'
    // outputs reach their post-norm unrounded.
    all.on[Point::Raster.index()] = false;
    for p in RESIDUAL_BRANCH_OUTPUTS {
        all.on[p.index()] = false;
    }
    let ins = inputs(n)?;
    let base = float_plans(&fb, &ins, &off)?;
    let wq = weights_rounded(&f, &q)?;
    match mode {
        "split" => {
            // `all` as the int8 path rounds: every point but the raster
            // (exact) and the residual branches' outputs (fused into their
            // post-norm at accumulator precision, `Backend::linear_add_norm`).
            let mut unfused = all.clone();
            for p in RESIDUAL_BRANCH_OUTPUTS {
                unfused.on[p.index()] = true;
            }
            let mut stream = all.clone();
            for p in Point::ALL {
                if p.to_string().ends_with(".norm") {
                    stream.on[p.index()] = false;
                }
            }
            let wq_plans = |fq: &FakeQuant| float_plans(&wq, &ins, fq);
            row("int8 blob", compare(&base, &int8_plans(&qb, &ins)?));
            row("weights rounded", compare(&base, &wq_plans(&off)?));
            row(
                "activations rounded",
                compare(&base, &float_plans(&fb, &ins, &all)?),
            );
            row("both rounded", compare(&base, &wq_plans(&all)?));
            row(
                "both, branch outputs rounded too",
                compare(&base, &wq_plans(&unfused)?),
            );
            row(
                "both, norm outputs f32 (what-if)",
                compare(&base, &wq_plans(&stream)?),
            );
        }
        "points" => {
            let mut rows = Vec::new();
            for p in Point::ALL {
                if !all.on[p.index()] {
                    continue;
                }
                let mut one = off.clone();
                one.on[p.index()] = true;
                let m = compare(&base, &float_plans(&fb, &ins, &one)?);
                if m[3] > 0.0 {
                    rows.push((p, m));
                }
            }
            rows.sort_by(|a, b| b.1[3].total_cmp(&a.1[3]));
            for (p, m) in rows {
                row(&p.to_string(), m);
            }
        }
        "stats" => {
            let name = args.get(4).context("stats: POINT name")?;
            let p = Point::ALL
                .into_iter()
                .find(|p| p.to_string() == *name)
                .context("no such point")?;
            point_stats(&fb, &ins, p, diffrefiner::config::D_MODEL)?;
        }
        _ => anyhow::bail!("mode: split | points | stats"),
    }
    Ok(())
}

/// Collects every value of one point, per scene.
#[derive(Clone, Default)]
struct Collect {
    point: Option<Point>,
    values: Vec<Vec<f32>>,
}

impl Observer for Collect {
    fn observe(&mut self, p: Point, v: &[f32]) {
        if Some(p) == self.point {
            self.values.push(v.to_vec());
        }
    }
}

/// Per-row and per-column max |v| of one point over scenes (rows of `width`).
pub fn point_stats(
    bytes: &[u8],
    ins: &[(Vec<u8>, EgoStatus)],
    p: Point,
    width: usize,
) -> anyhow::Result<()> {
    let mut rows_max: Vec<f32> = Vec::new();
    let mut cols_max = vec![0f32; width];
    let (mut lo, mut hi) = (f32::MAX, f32::MIN);
    let mut all = Vec::new();
    for (r, e) in ins {
        let net = Net::<FloatBackend<f32, Collect>>::load(bytes).map_err(|e| anyhow!("{e}"))?;
        let mut b = FloatBackend::<f32, Collect>::new(Collect {
            point: Some(p),
            values: vec![],
        });
        net.plan(
            &mut b,
            &mut Box::new(Workspace::new()),
            r,
            e,
            &PlanOptions { ddim_steps: 1 },
        )
        .map_err(|e| anyhow!("{e}"))?;
        for v in &b.observer.values {
            for (i, row) in v.chunks(width).enumerate() {
                let m = row.iter().fold(0f32, |a, &x| a.max(x.abs()));
                if rows_max.len() <= i {
                    rows_max.resize(i + 1, 0.0);
                }
                rows_max[i] = rows_max[i].max(m);
                for (c, &x) in row.iter().enumerate() {
                    cols_max[c] = cols_max[c].max(x.abs());
                    lo = lo.min(x);
                    hi = hi.max(x);
                    all.push(x.abs());
                }
            }
        }
    }
    all.sort_by(f32::total_cmp);
    let q = |f: f64| all[((all.len() - 1) as f64 * f) as usize];
    println!(
        "{p}: range [{lo:.3}, {hi:.3}], |v| p50 {:.3} p99 {:.3} p99.9 {:.3} p99.99 {:.3}",
        q(0.5),
        q(0.99),
        q(0.999),
        q(0.9999)
    );
    println!(
        "rows max: {:?}",
        rows_max
            .iter()
            .map(|v| (v * 100.0).round() / 100.0)
            .collect::<Vec<_>>()
    );
    println!(
        "cols max: {:?}",
        cols_max
            .iter()
            .map(|v| (v * 100.0).round() / 100.0)
            .collect::<Vec<_>>()
    );
    Ok(())
}
