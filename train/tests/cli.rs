//! End-to-end tests of the `diffrefiner-train` binary: what a user types, and
//! what they must get back.

use std::path::Path;
use std::process::{Command, Output};

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_diffrefiner-train"))
}

fn run_ok(args: &[&str]) -> Output {
    let out = bin().args(args).output().expect("binary runs");
    assert!(
        out.status.success(),
        "{args:?} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

fn read_dir_bytes(dir: &Path) -> Vec<(String, Vec<u8>)> {
    let mut files: Vec<_> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    files.sort();
    files
        .into_iter()
        .map(|p| {
            (
                p.file_name().unwrap().to_string_lossy().into_owned(),
                std::fs::read(&p).unwrap(),
            )
        })
        .collect()
}

#[test]
fn gen_is_deterministic_and_splits_differ() {
    let tmp = tempfile::tempdir().unwrap();
    let (a, b, c) = (
        tmp.path().join("a"),
        tmp.path().join("b"),
        tmp.path().join("c"),
    );
    for (dir, split) in [(&a, "train"), (&b, "train"), (&c, "val")] {
        run_ok(&[
            "gen",
            "--split",
            split,
            "--count",
            "6",
            "--seed",
            "3",
            "--out",
            dir.to_str().unwrap(),
        ]);
    }
    let (fa, fb, fc) = (read_dir_bytes(&a), read_dir_bytes(&b), read_dir_bytes(&c));
    let names: Vec<_> = fa.iter().map(|(n, _)| n.as_str()).collect();
    for needed in ["manifest.json", "samples.bin", "scenes.jsonl"] {
        assert!(names.contains(&needed), "missing {needed} in {names:?}");
    }
    assert_eq!(fa, fb, "same arguments must give the same bytes");
    let samples = |f: &[(String, Vec<u8>)]| {
        f.iter()
            .find(|(n, _)| n == "samples.bin")
            .unwrap()
            .1
            .clone()
    };
    assert_ne!(
        samples(&fa),
        samples(&fc),
        "train and val must not share scenes"
    );
    // The raster is rendered, not empty: both channels carry returns.
    let s = samples(&fa);
    assert!(s.iter().filter(|&&v| v > 0).count() > 1000);
}

fn score_json(planner: &str, count: &str) -> serde_json::Value {
    let out = run_ok(&[
        "score",
        "--planner",
        planner,
        "--split",
        "test",
        "--count",
        count,
        "--json",
    ]);
    let text = String::from_utf8(out.stdout).unwrap();
    serde_json::from_str(text.trim())
        .unwrap_or_else(|e| panic!("stdout is one JSON object: {e}: {text}"))
}

#[test]
fn score_json_has_the_documented_keys_and_the_expert_wins() {
    let keys = [
        "scenes", "nc", "dac", "ddc", "tlc", "ep", "ttc", "lk", "hc", "ec", "epdms",
    ];
    let mut epdms = Vec::new();
    for planner in ["expert", "cv", "cv-stop"] {
        let v = score_json(planner, "60");
        let obj = v.as_object().unwrap();
        let mut got: Vec<_> = obj.keys().map(String::as_str).collect();
        got.sort();
        let mut want = keys.to_vec();
        want.sort();
        assert_eq!(got, want);
        assert_eq!(obj["scenes"].as_u64(), Some(60));
        for k in &keys[1..] {
            let x = obj[*k].as_f64().unwrap();
            assert!((0.0..=1.0).contains(&x), "{planner} {k} = {x}");
        }
        epdms.push(obj["epdms"].as_f64().unwrap());
    }
    assert!(epdms[0] > 0.9, "expert EPDMS {}", epdms[0]);
    assert!(
        epdms[0] > epdms[1] + 0.15 && epdms[0] > epdms[2] + 0.15,
        "{epdms:?}"
    );
}

#[test]
fn json_round_trip_render_and_errors() {
    let tmp = tempfile::tempdir().unwrap();
    let a = tmp.path().join("a.json");
    let b = tmp.path().join("b.json");
    run_ok(&[
        "export-json",
        "--split",
        "test",
        "--index",
        "5",
        "--out",
        a.to_str().unwrap(),
    ]);
    run_ok(&[
        "import-json",
        a.to_str().unwrap(),
        "--out",
        b.to_str().unwrap(),
    ]);
    assert_eq!(std::fs::read(&a).unwrap(), std::fs::read(&b).unwrap());

    // An imported scene is scorable and renderable.
    let out = run_ok(&[
        "score",
        "--planner",
        "cv",
        "--scene",
        a.to_str().unwrap(),
        "--json",
    ]);
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["scenes"].as_u64(), Some(1));
    let png = tmp.path().join("s.png");
    run_ok(&[
        "render",
        "--scene",
        a.to_str().unwrap(),
        "--out",
        png.to_str().unwrap(),
    ]);
    let bytes = std::fs::read(&png).unwrap();
    assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n");

    // A malformed file: an error naming the field, a non-zero exit, no panic.
    let text = std::fs::read_to_string(&a).unwrap();
    let broken = text.replacen("\"heading\":", "\"heading\": \"north\", \"x_\":", 1);
    assert_ne!(broken, text);
    let bad = tmp.path().join("bad.json");
    std::fs::write(&bad, broken).unwrap();
    let out = bin()
        .args(["import-json", bad.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("heading"),
        "error should name the field: {err}"
    );
    assert!(!err.contains("panicked"), "{err}");
}
