//! `quantize`: deterministic bytes, an int8 blob the core loads and plans
//! with, weights within half a step of the float weights, and activation
//! parameters that cover their range with an exact zero.

use diffrefiner::format::{Blob, DType};
use diffrefiner::{EgoStatus, Int8Workspace, Model, PlanOptions};
use diffrefiner::{Plan, Workspace};
use diffrefiner_train::export::{test_input, LoadedModel};
use diffrefiner_train::quantize::{
    act_qparams, quantize, quantize_weights, search_cost, QuantizeArgs, RangeMethod, WeightScale,
    RANGE_SEARCH_FIRST_SCENE,
};
use diffrefiner_train::world::Split;

fn args(n: u64) -> QuantizeArgs {
    QuantizeArgs {
        weights: "unused".into(),
        out: "unused".into(),
        calib_scenes: n,
        seed: 1,
        range: RangeMethod::Mse,
        percentile: 99.99,
        weight_scale: WeightScale::OutputMse,
        bias_correction: true,
        range_search_scenes: 0,
        val_scenes: 0,
        f16_out: None,
    }
}

#[test]
fn quantize_is_deterministic_and_the_core_plans_with_it() {
    let f32b = LoadedModel::random(3).unwrap().to_blob().unwrap();
    let a = quantize(&f32b, &args(3)).unwrap();
    let b = quantize(&f32b, &args(3)).unwrap();
    assert_eq!(a, b, "same inputs, same bytes");
    assert!(a.len() <= 1 << 20, "{} bytes", a.len());
    let m = Model::from_bytes(&a).unwrap();
    assert!(m.is_int8());
    let (_, raster, ego) = test_input(Split::Test, 0, 0);
    let ego = EgoStatus::from_features(&ego).unwrap();
    let mut ws = Box::new(Int8Workspace::new());
    let p = diffrefiner::plan(&m, &mut ws, &raster, &ego, &PlanOptions::default()).unwrap();
    assert!(p.scores.iter().all(|s| s.is_finite()));

    // Every int8 weight dequantises to within half a step of the float
    // one, or is clipped at ±127 (the scale search may clip outliers).
    let fb = Blob::parse(&f32b).unwrap();
    let qb = Blob::parse(&a).unwrap();
    let mut checked = 0;
    for t in qb.tensors().filter(|t| t.dtype() == DType::I8) {
        let q = qb.quantized(t.name()).unwrap();
        let w: Vec<f32> = fb.tensor(t.name()).unwrap().f32().unwrap().iter().collect();
        let per = w.len() / q.scale.len();
        for (i, (&qi, &wi)) in q.weight.iter().zip(&w).enumerate() {
            let s = q.scale.get(i / per).unwrap();
            let clipped = qi.unsigned_abs() == 127 && wi.abs() > 127.0 * s;
            assert!(
                clipped || (f32::from(qi) * s - wi).abs() <= 0.5 * s * 1.0001,
                "{}",
                t.name()
            );
        }
        checked += 1;
    }
    assert!(checked > 10, "{checked} quantised weights");
}

#[test]
fn quantisation_parameters() {
    // Range [-1, 3]: 255 steps over 4, zero exactly a code.
    let (s, z) = act_qparams(-1.0, 3.0);
    assert!((s - 4.0 / 255.0).abs() < 1e-7);
    assert!(((-1.0f32) / s + f32::from(z)).round() >= -128.0);
    assert!((3.0f32 / s + f32::from(z)).round() <= 127.0);
    // A non-negative range (after ReLU) puts zero at the lowest code.
    assert_eq!(act_qparams(0.0, 6.0).1, -128);
    // Ranges that exclude zero are widened to include it.
    assert_eq!(act_qparams(2.0, 5.0).1, -128);
    let (q, s) = quantize_weights(&[0.5, -1.0, 0.0, 0.0, 2.0, 1.0], 2);
    assert_eq!(s, [1.0 / 127.0, 2.0 / 127.0]);
    assert_eq!(q, [64, -127, 0, 0, 127, 64]);
}

/// Mean [`search_cost`] of `q`'s int8 plans against `f`'s f32 plans on the
/// range search's Val-split scenes.
fn mean_search_cost(f: &[u8], q: &[u8], n: u64) -> f64 {
    let (fm, qm) = (Model::from_bytes(f).unwrap(), Model::from_bytes(q).unwrap());
    let o = PlanOptions::default();
    let mut total = 0.0;
    for i in RANGE_SEARCH_FIRST_SCENE..RANGE_SEARCH_FIRST_SCENE + n {
        let (_, raster, ego) = test_input(Split::Val, 1, i);
        let ego = EgoStatus::from_features(&ego).unwrap();
        let a: Plan =
            diffrefiner::plan(&fm, &mut Box::new(Workspace::new()), &raster, &ego, &o).unwrap();
        let b: Plan =
            diffrefiner::plan(&qm, &mut Box::new(Int8Workspace::new()), &raster, &ego, &o).unwrap();
        total += search_cost(&a, &b);
    }
    total / n as f64
}

#[test]
fn range_search_keeps_the_weights_is_deterministic_and_never_costs_more() {
    let f32b = LoadedModel::random(3).unwrap().to_blob().unwrap();
    let plain = QuantizeArgs {
        range: RangeMethod::Minmax,
        bias_correction: false,
        ..args(3)
    };
    let searched = QuantizeArgs {
        range_search_scenes: 3,
        ..plain.clone()
    };
    let p = quantize(&f32b, &plain).unwrap();
    let a = quantize(&f32b, &searched).unwrap();
    assert_eq!(
        a,
        quantize(&f32b, &searched).unwrap(),
        "same inputs, same bytes"
    );
    // Only activation parameters (and the requantisation folded from them)
    // may move; the weight codes and scales stay.
    let (pb, ab) = (Blob::parse(&p).unwrap(), Blob::parse(&a).unwrap());
    for t in pb.tensors().filter(|t| t.dtype() == DType::I8) {
        let (x, y) = (
            pb.quantized(t.name()).unwrap(),
            ab.quantized(t.name()).unwrap(),
        );
        assert_eq!(x.weight, y.weight, "{}", t.name());
        assert!(x.scale.iter().eq(y.scale.iter()), "{}", t.name());
    }
    // Coordinate descent that starts at the calibrated ranges and keeps a
    // change only when it lowers the cost ends no higher on its scenes.
    let (before, after) = (
        mean_search_cost(&f32b, &p, 3),
        mean_search_cost(&f32b, &a, 3),
    );
    assert!(after <= before, "{after} > {before}");
}
