//! Load time of the committed weight blobs, split into its parts: `Blob::parse`
//! (header, CRC-32 over the payload, the table), `Blob::check_finite` (the
//! NaN / infinity scan of every float tensor) and the whole
//! `Model::from_bytes` (parse, scan, every tensor resolved and checked).
//! Median of `--runs` (default 50) per part, in microseconds.
//!
//! `cargo run --release --example load_time [-- --runs N]`

use diffrefiner::format::Blob;
use diffrefiner::Model;
use std::hint::black_box;
use std::path::Path;
use std::time::Instant;

fn median_us(runs: usize, mut f: impl FnMut()) -> f64 {
    let mut t: Vec<f64> = (0..runs)
        .map(|_| {
            let s = Instant::now();
            f();
            s.elapsed().as_secs_f64() * 1e6
        })
        .collect();
    t.sort_by(f64::total_cmp);
    t[t.len() / 2]
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let runs = args
        .iter()
        .position(|a| a == "--runs")
        .and_then(|i| args.get(i + 1))
        .and_then(|v| v.parse().ok())
        .unwrap_or(50usize)
        .max(1);
    let dir = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("..")
        .join("weights");
    println!("blob                   bytes   parse µs  finite µs  load µs   (median of {runs})");
    for name in [
        "diffrefiner-f32.bin",
        "diffrefiner-f16.bin",
        "diffrefiner-int8.bin",
    ] {
        let bytes = std::fs::read(dir.join(name)).unwrap_or_else(|e| panic!("{name}: {e}"));
        // 16-byte aligned, as an embedded blob is.
        let mut buf = vec![0u128; bytes.len().div_ceil(16)];
        let b: &mut [u8] = bytemuck_cast(&mut buf);
        b[..bytes.len()].copy_from_slice(&bytes);
        let b = &b[..bytes.len()];
        let blob = Blob::parse(b).expect("parses");
        let parse = median_us(runs, || {
            black_box(Blob::parse(black_box(b)).is_ok());
        });
        let finite = median_us(runs, || {
            black_box(black_box(&blob).check_finite().is_ok());
        });
        let load = median_us(runs, || {
            black_box(Model::from_bytes(black_box(b)).is_ok());
        });
        println!(
            "{name:<22} {:>7} {parse:>9.0} {finite:>10.0} {load:>8.0}",
            bytes.len()
        );
    }
}

fn bytemuck_cast(v: &mut [u128]) -> &mut [u8] {
    // SAFETY: u128 has no padding and every byte pattern is a valid u8; the
    // slice covers exactly the vector's memory, borrowed mutably.
    #[allow(unsafe_code)]
    unsafe {
        std::slice::from_raw_parts_mut(v.as_mut_ptr().cast::<u8>(), v.len() * 16)
    }
}
