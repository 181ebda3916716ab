//! Writes the Cortex-M7 stand-in workload's weight blob
//! (`firmware/workload/standin.bin`, see `docs/EMBEDDED.md`) with the
//! trainer's `BlobWriter`, and checks that the committed file is exactly what
//! this generator writes. After changing `firmware/workload/spec.rs` or the
//! generator, rewrite it with
//! `DIFFREFINER_BLESS=1 cargo test -p diffrefiner-train --test standin_blob`.

#[path = "../../firmware/workload/spec.rs"]
#[allow(dead_code)] // the generator needs only part of the spec
mod spec;

use diffrefiner::format::Blob;
use diffrefiner::kernels::quantize_multiplier;
use diffrefiner_train::blob::BlobWriter;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::path::PathBuf;

fn committed_path() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../firmware/workload/standin.bin")
}

/// Random float weights quantised the TFLM way: per output channel
/// symmetric int8 (max |w| ↦ 127), int32 bias at scale `s_in · s_w[c]`,
/// requantisation multiplier `s_in · s_w[c] / s_out`.
fn standin_blob() -> Vec<u8> {
    let mut rng = ChaCha8Rng::seed_from_u64(0x5717_d1b0);
    let mut w = BlobWriter::with_fingerprint(spec::FINGERPRINT);
    for layer in spec::LAYERS {
        let (c, n) = (layer.channels(), layer.fan_in());
        // Uniform with variance 2/fan_in before a ReLU (He), 1/fan_in otherwise.
        let a = ((if layer.relu { 6.0 } else { 3.0 }) / n as f32).sqrt();
        let (mut q, mut scale, mut mult, mut shift, mut bias) =
            (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for _ in 0..c {
            let row: Vec<f32> = (0..n).map(|_| rng.gen_range(-a..a)).collect();
            let s = row.iter().fold(0.0f32, |m, v| m.max(v.abs())) / 127.0;
            q.extend(row.iter().map(|v| (v / s).round() as i8));
            let (m, sh) = quantize_multiplier(
                f64::from(layer.input.scale) * f64::from(s) / f64::from(layer.output.scale),
            )
            .unwrap();
            let b = rng.gen_range(-0.1f32..0.1);
            bias.push((b / (layer.input.scale * s)).round() as i32);
            scale.push(s);
            mult.push(m);
            shift.push(sh);
        }
        w.add_quantized(layer.weight, layer.dims, &q, &scale, &mult, &shift)
            .unwrap()
            .add_i32(layer.bias, &[c], &bias)
            .unwrap();
    }
    let gamma: Vec<f32> = (0..spec::D).map(|_| rng.gen_range(0.75..1.25)).collect();
    let beta: Vec<f32> = (0..spec::D).map(|_| rng.gen_range(-0.1..0.1)).collect();
    w.add_f32(spec::NORM_GAMMA, &[spec::D], &gamma)
        .unwrap()
        .add_f32(spec::NORM_BETA, &[spec::D], &beta)
        .unwrap();
    w.finish()
}

#[test]
fn committed_standin_blob_is_what_the_generator_writes() {
    let bytes = standin_blob();
    let path = committed_path();
    if std::env::var_os("DIFFREFINER_BLESS").is_some() {
        std::fs::write(&path, &bytes).unwrap();
    }
    let committed = std::fs::read(&path).unwrap_or_default();
    assert!(
        committed == bytes,
        "{} is missing or stale: rewrite it with \
         DIFFREFINER_BLESS=1 cargo test -p diffrefiner-train --test standin_blob",
        path.display()
    );
}

#[test]
fn standin_blob_holds_consistent_quantised_layers() {
    let bytes = standin_blob();
    // The real loader refuses it: it is not this configuration's network.
    assert!(Blob::parse(&bytes).is_err());
    let blob = Blob::parse_with_fingerprint(&bytes, spec::FINGERPRINT).unwrap();
    for layer in spec::LAYERS {
        let t = blob.tensor(layer.weight).unwrap();
        t.shape_check(layer.dims).unwrap();
        let qv = blob.quantized(layer.weight).unwrap();
        for (ch, row) in qv.weight.chunks(layer.fan_in()).enumerate() {
            // Symmetric per-channel quantisation uses the full ±127 range.
            assert_eq!(row.iter().map(|v| v.unsigned_abs()).max(), Some(127));
            assert!(!row.contains(&i8::MIN));
            // mult · 2^(shift − 31) is the real rescale s_in · s_w / s_out.
            let real = f64::from(layer.input.scale) * f64::from(qv.scale.get(ch).unwrap())
                / f64::from(layer.output.scale);
            let m = f64::from(qv.mult.get(ch).unwrap());
            let decoded = libm::ldexp(m, qv.shift.get(ch).unwrap() - 31);
            assert!(
                (decoded / real - 1.0).abs() < 1e-8,
                "{} ch {ch}",
                layer.weight
            );
        }
        blob.tensor(layer.bias)
            .unwrap()
            .shape_check(&[layer.channels()])
            .unwrap();
    }
}
