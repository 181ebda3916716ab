//! Builds examples/c/control_loop.c (C99) and examples/cpp/main.cpp (C++17,
//! through include/diffrefiner.hpp) against the staticlib, runs them over
//! the f32 and the int8 blob, and checks every printed plan against the
//! Rust API bit for bit.
//!
//! The staticlib: this test runs `cargo build -p diffrefiner-ffi --lib
//! --profile test` into the same target directory (cargo has finished
//! compiling the tests when they run, so the lock is free, and the test
//! profile's units are already built, so this only links the archive). It
//! is optimised (opt-level 2) and always current with the source — never a
//! stale archive left by an earlier build.

mod common;
use common::*;
use diffrefiner::fallback::braking_trajectory;
use diffrefiner_capi::{
    DR_ERR_RASTER_LENGTH, DR_FLAG_FALLBACK, DR_FLAG_SAFETY_BRAKE, DR_FLAG_SAFETY_RESELECTED, DR_OK,
};
use std::path::{Path, PathBuf};
use std::process::Command;

/// Libraries a Rust staticlib needs on Linux (`--print native-static-libs`).
const NATIVE_LIBS: [&str; 7] = [
    "-lgcc_s",
    "-lutil",
    "-lrt",
    "-lpthread",
    "-lm",
    "-ldl",
    "-lc",
];

fn staticlib() -> PathBuf {
    let target = Path::new(env!("CARGO_TARGET_TMPDIR"))
        .parent()
        .expect("target dir")
        .to_path_buf();
    let status = Command::new(env!("CARGO"))
        .args([
            "build",
            "-q",
            "-p",
            "diffrefiner-ffi",
            "--lib",
            "--profile",
            "test",
            "--target-dir",
        ])
        .arg(&target)
        .current_dir(repo())
        .status()
        .expect("running cargo");
    assert!(status.success(), "cargo build of the staticlib failed");
    let lib = target.join("debug/libdiffrefiner_ffi.a");
    assert!(lib.exists(), "{} missing", lib.display());
    lib
}

fn compile(compiler: &str, std_flags: &[&str], source: &str, exe: &Path, lib: &Path) {
    let out = Command::new(compiler)
        .args(std_flags)
        .args(["-Wall", "-Wextra", "-Werror", "-O1", "-I"])
        .arg(repo().join("include"))
        .arg(repo().join(source))
        .arg(lib)
        .args(NATIVE_LIBS)
        .arg("-o")
        .arg(exe)
        .output()
        .unwrap_or_else(|e| panic!("running {compiler}: {e} (install it: .ci/install.sh)"));
    assert!(
        out.status.success(),
        "{compiler} {source} failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

fn run(exe: &Path, weights: &str) -> String {
    let out = Command::new(exe)
        .arg(weights_dir().join(weights))
        .arg(weights_dir().join("demo"))
        .current_dir(repo())
        .output()
        .expect("running the example");
    assert!(
        out.status.success(),
        "{} failed: {}",
        exe.display(),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).expect("utf-8 output")
}

fn field<'a>(words: &'a [&'a str], key: &str) -> &'a str {
    let i = words
        .iter()
        .position(|w| *w == key)
        .unwrap_or_else(|| panic!("no {key}"));
    words[i + 1]
}

/// Checks every plan the example printed over `weights/NAME`; returns how many.
fn check_output(text: &str, weights: &str) -> usize {
    let w = weights_named(weights);
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(
        lines[0],
        format!("diffrefiner {}", env!("CARGO_PKG_VERSION"))
    );
    let mut plans = 0;
    for (i, line) in lines
        .iter()
        .enumerate()
        .filter(|(_, l)| l.starts_with("tick "))
    {
        let words: Vec<&str> = line.split_whitespace().collect();
        let tick: usize = field(&words, "tick").parse().unwrap();
        let scene_name = field(&words, "scene");
        let status: i32 = field(&words, "status").parse().unwrap();
        let flags: u32 = field(&words, "flags").parse().unwrap();
        let selected: usize = field(&words, "selected").parse().unwrap();
        let steps: usize = field(&words, "steps").parse().unwrap();
        let hash = u64::from_str_radix(field(&words, "hash"), 16).unwrap();
        let traj: Vec<[u32; 3]> = lines[i + 1]
            .split_whitespace()
            .skip(1)
            .map(|p| {
                let v: Vec<u32> = p
                    .split(',')
                    .map(|h| u32::from_str_radix(h, 16).unwrap())
                    .collect();
                [v[0], v[1], v[2]]
            })
            .collect();
        assert_eq!(traj.len(), 8, "{line}");
        let bits = |t: &diffrefiner::Trajectory| -> Vec<[u32; 3]> {
            t.poses
                .iter()
                .map(|q| [q.x.to_bits(), q.y.to_bits(), q.heading.to_bits()])
                .collect()
        };
        if let Some(base) = scene_name.strip_suffix("/truncated") {
            // The fallback: braking from the scene's forward speed.
            let (_, ego) = scene(base);
            assert_eq!(
                (status, flags, selected, steps),
                (DR_ERR_RASTER_LENGTH, DR_FLAG_FALLBACK, 0, 0)
            );
            let t = braking_trajectory(ego.velocity[0]);
            assert_eq!(traj, bits(&t), "{line}");
            let cands = std::iter::repeat_n(t, 20)
                .flat_map(|t| t.poses)
                .map(|q| [q.x, q.y, q.heading]);
            assert_eq!(hash, output_hash(cands, &[0.0; 20], 0));
        } else {
            // The examples plan with the safety filter on: the core
            // filter's verdict on the Rust API's plan.
            let (raster, ego) = scene(scene_name);
            let want_steps = if (tick / 10) % 2 == 1 { 2 } else { 1 };
            let (mut p, v) = rust_filtered(&w, &raster, &ego, want_steps).expect("a plan");
            let rejected = u32::from_str_radix(field(&words, "rejected"), 16).unwrap();
            assert_eq!((status, rejected), (DR_OK, v.rejected.any()), "{line}");
            match v.choice {
                diffrefiner::safety::Choice::Candidate(i) => {
                    let want = if v.changed(&p) {
                        DR_FLAG_SAFETY_RESELECTED
                    } else {
                        0
                    };
                    p.selected = i;
                    assert_eq!(flags, want, "{line}");
                    assert_eq!((selected, steps), (p.selected, p.steps), "{line}");
                    assert_eq!(traj, bits(&p.trajectory()), "{line}");
                    assert_eq!(hash, plan_hash(&p), "{line}");
                }
                diffrefiner::safety::Choice::Brake => {
                    assert_eq!(flags, DR_FLAG_FALLBACK | DR_FLAG_SAFETY_BRAKE, "{line}");
                    assert_eq!(traj, bits(&braking_trajectory(ego.velocity[0])), "{line}");
                }
            }
        }
        plans += 1;
    }
    plans
}

#[test]
fn c_and_cpp_examples_plan_like_the_rust_api() {
    let lib = staticlib();
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("ffi-examples");
    std::fs::create_dir_all(&dir).unwrap();
    let c_exe = dir.join("control_loop");
    let cpp_exe = dir.join("control_loop_cpp");
    compile(
        "gcc",
        &["-std=c99", "-pedantic"],
        "examples/c/control_loop.c",
        &c_exe,
        &lib,
    );
    compile(
        "g++",
        &["-std=c++17"],
        "examples/cpp/main.cpp",
        &cpp_exe,
        &lib,
    );
    for weights in ["diffrefiner-f32.bin", "diffrefiner-int8.bin"] {
        let c_out = run(&c_exe, weights);
        assert_eq!(check_output(&c_out, weights), 21, "{weights}");
        let cpp_out = run(&cpp_exe, weights);
        assert_eq!(
            cpp_out, c_out,
            "{weights}: the C++ example prints what the C example prints"
        );
    }
}
