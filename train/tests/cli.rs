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
        want.extend(["strata", "signal_scenes"]);
        want.sort();
        assert_eq!(got, want);
        // The same summary per non-empty stratum; the strata partition the scenes.
        let strata = obj["strata"].as_object().unwrap();
        let mut total = 0;
        for (name, s) in strata {
            assert_eq!(s.as_object().unwrap().len(), keys.len(), "{name}");
            total += s["scenes"].as_u64().unwrap();
        }
        assert_eq!(total, 60);
        assert_eq!(obj["scenes"].as_u64(), Some(60));
        // The signal scenes' summary: null when none, else the same keys.
        let sig = &obj["signal_scenes"];
        if !sig.is_null() {
            assert_eq!(sig.as_object().unwrap().len(), keys.len());
            let n = sig["scenes"].as_u64().unwrap();
            assert!(n > 0 && n <= 60, "{n}");
        }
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

/// Runs the binary with `args`, killing it (and failing) after `secs`: a
/// hang must fail the test, not stall it.
fn run_bounded(args: &[&str], secs: u64) -> Output {
    let mut child = bin()
        .args(args)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("binary runs");
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(secs);
    while child.try_wait().unwrap().is_none() {
        if std::time::Instant::now() > deadline {
            child.kill().ok();
            child.wait().ok();
            panic!("{args:?} did not finish within {secs} s");
        }
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
    child.wait_with_output().unwrap()
}

#[test]
fn long_polyline_scene_is_rejected_not_hung() {
    // Issue 17.6: a marking from -1e38 to 1e38 passed validation and `input`
    // and `render` never finished.
    let tmp = tempfile::tempdir().unwrap();
    let good = tmp.path().join("good.json");
    run_ok(&[
        "export-json",
        "--index",
        "2",
        "--out",
        good.to_str().unwrap(),
    ]);
    let mut v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&good).unwrap()).unwrap();
    v["map"]["markings"][0]["points"] = serde_json::json!([[-1e38, 1.0], [1e38, 1.0]]);
    let bad = tmp.path().join("bad.json");
    std::fs::write(&bad, v.to_string()).unwrap();
    let (bin_out, png) = (tmp.path().join("x.bin"), tmp.path().join("x.png"));
    for args in [
        vec![
            "input",
            "--scene",
            bad.to_str().unwrap(),
            "--out",
            bin_out.to_str().unwrap(),
        ],
        vec![
            "render",
            "--scene",
            bad.to_str().unwrap(),
            "--out",
            png.to_str().unwrap(),
        ],
        vec!["import-json", bad.to_str().unwrap()],
    ] {
        let out = run_bounded(&args, 60);
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{args:?} accepted the scene");
        assert!(
            err.contains("map.markings[0].points[0][0]") && err.contains("100000"),
            "{args:?}: the error should name the field and the range: {err}"
        );
        assert!(!err.contains("panicked"), "{err}");
    }
}

/// A scene input file's raster and ego status (`export::input_blob`).
fn read_input(path: &Path) -> (Vec<u8>, diffrefiner::EgoStatus) {
    let bytes = std::fs::read(path).unwrap();
    let blob = diffrefiner::format::Blob::parse(&bytes).unwrap();
    let raster = blob.tensor("raster").unwrap().bytes().to_vec();
    let f: Vec<f32> = blob.tensor("ego").unwrap().f32().unwrap().iter().collect();
    let ego = diffrefiner::EgoStatus::from_features(&f.try_into().unwrap()).unwrap();
    (raster, ego)
}

/// What `cargo run --example plan -- --json --weights W --scene S` prints
/// (the fields `score --plan` reads, and the selected trajectory).
fn plan_json(model: &diffrefiner::Model<'_>, input: &Path) -> String {
    let (raster, ego) = read_input(input);
    let mut ws = Box::new(diffrefiner::Int8Workspace::new());
    let p = diffrefiner::plan(model, &mut ws, &raster, &ego, &Default::default()).unwrap();
    let cand: Vec<Vec<[f32; 3]>> = p
        .candidates
        .iter()
        .map(|t| t.poses.iter().map(|q| [q.x, q.y, q.heading]).collect())
        .collect();
    serde_json::json!({
        "scene": input.display().to_string(),
        "steps": p.steps,
        "selected": p.selected,
        "trajectory": cand[p.selected],
        "candidates": cand,
        "scores": p.scores,
    })
    .to_string()
}

fn json_lines(path: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(path)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

#[test]
fn scene_files_and_plan_files_score_as_the_split() {
    // Issue 16.4: `eval --scene` and `score --plan` on scenes exported with
    // `export-json` give the numbers `eval --split` gives on those scenes.
    let weights = Path::new(env!("CARGO_MANIFEST_DIR")).join("../weights");
    let (f32w, int8w) = (
        weights.join("diffrefiner-f32.bin"),
        weights.join("diffrefiner-int8.bin"),
    );
    let tmp = tempfile::tempdir().unwrap();
    let dir = |n: &str| {
        let d = tmp.path().join(n);
        std::fs::create_dir_all(&d).unwrap();
        d
    };
    let (scenes, inputs, plans) = (dir("scenes"), dir("inputs"), dir("plans"));
    let p = |p: &Path| p.to_str().unwrap().to_string();
    let count = 5;
    let model_bytes = std::fs::read(&int8w).unwrap();
    let model = diffrefiner::Model::from_bytes(&model_bytes).unwrap();
    for i in 0..count {
        let name = format!("test-s0-{i:06}");
        let scene = scenes.join(format!("{name}.json"));
        let input = inputs.join(format!("{name}.bin"));
        run_ok(&[
            "export-json",
            "--index",
            &i.to_string(),
            "--out",
            &p(&scene),
        ]);
        // `input` writes the next frame's input beside the frame's.
        run_ok(&["input", "--scene", &p(&scene), "--out", &p(&input)]);
        for (inp, stem) in [
            (input.clone(), name.clone()),
            (
                inputs.join(format!("{name}-next.bin")),
                format!("{name}-next"),
            ),
        ] {
            assert!(inp.exists(), "{} missing", inp.display());
            std::fs::write(plans.join(format!("{stem}.json")), plan_json(&model, &inp)).unwrap();
        }
    }
    let json_of =
        |out: Output| -> serde_json::Value { serde_json::from_slice(&out.stdout).unwrap() };
    let (per_split, per_files, per_plans) = (
        tmp.path().join("split.jsonl"),
        tmp.path().join("files.jsonl"),
        tmp.path().join("plans.jsonl"),
    );
    let split = json_of(run_ok(&[
        "eval",
        "--weights",
        &p(&f32w),
        "--split",
        "test",
        "--seed",
        "0",
        "--count",
        &count.to_string(),
        "--json",
        "--per-scene",
        &p(&per_split),
    ]));
    let files = json_of(run_ok(&[
        "eval",
        "--weights",
        &p(&f32w),
        "--scene",
        &p(&scenes),
        "--json",
        "--per-scene",
        &p(&per_files),
    ]));
    let scored = json_of(run_ok(&[
        "score",
        "--plan",
        &p(&plans),
        "--scene",
        &p(&scenes),
        "--json",
        "--per-scene",
        &p(&per_plans),
    ]));
    // Every variant (int8 included), overall and per stratum.
    assert_eq!(split, files);
    let variants = split["variants"].as_object().unwrap();
    // proposal, refined_{1,2,5}, int8_refined_1, and the two through the
    // runtime safety filter (refined_1_safe, int8_refined_1_safe).
    assert_eq!(variants.len(), 7 + 2, "{variants:?}");
    for v in ["refined_1_safe", "int8_refined_1_safe"] {
        assert_eq!(variants[v]["scenes"], count, "{v}");
    }
    assert_eq!(variants["refined_1"]["scenes"], count);
    assert!(!split["strata"].as_object().unwrap().is_empty());
    let (ls, lf, lp) = (
        json_lines(&per_split),
        json_lines(&per_files),
        json_lines(&per_plans),
    );
    assert_eq!(ls, lf);
    assert_eq!(ls.len(), count as usize);
    // The runtime's int8 plans scored from files = eval's int8 variant.
    let int8 = &split["variants"]["int8_refined_1"];
    let mut flat = scored.clone();
    let strata = flat.as_object_mut().unwrap().remove("strata").unwrap();
    // Signal scenes: score's summary (null without any) = eval's.
    let signal = flat
        .as_object_mut()
        .unwrap()
        .remove("signal_scenes")
        .unwrap();
    let eval_signal = &split["signal_scenes"]["variants"]["int8_refined_1"];
    if eval_signal["scenes"] == 0 {
        assert!(signal.is_null(), "{signal}");
    } else {
        assert_eq!(&signal, eval_signal);
    }
    assert_eq!(&flat, int8);
    for (name, s) in split["strata"].as_object().unwrap() {
        assert_eq!(strata[name], s["variants"]["int8_refined_1"], "{name}");
    }
    for (a, b) in ls.iter().zip(&lp) {
        assert_eq!((&a["name"], &a["stratum"]), (&b["name"], &b["stratum"]));
        assert_eq!(a["variants"]["int8_refined_1"], b["variants"]["plan"]);
        assert!(a["variants"]["refined_1"]["selected"].is_u64());
        assert!(a["variants"]["cv"]["selected"].is_null());
    }
    // A scene with a next frame but no plan for it is an error, naming it.
    std::fs::remove_file(plans.join("test-s0-000003-next.json")).unwrap();
    let out = bin()
        .args(["score", "--plan", &p(&plans), "--scene", &p(&scenes)])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("test-s0-000003-next.json"));
}

#[test]
fn drive_runs_a_short_route_through_the_c_abi() {
    let weights = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../weights/diffrefiner-int8.bin"
    );
    let args = [
        "drive",
        "--planner",
        "model",
        "--weights",
        weights,
        "--routes",
        "1",
        "--seed",
        "5",
        "--max-route-m",
        "60",
        "--json",
        "--quiet",
    ];
    let a = run_ok(&args);
    let v: serde_json::Value = serde_json::from_slice(&a.stdout).expect("one JSON object");
    assert_eq!(v["routes"], 1);
    assert_eq!(v["planner"], "model");
    for k in ["ds", "sr", "rc", "penalty"] {
        let x = v[k].as_f64().expect(k);
        assert!((0.0..=1.0).contains(&x), "{k} = {x}");
    }
    // The model planned at 2 Hz through dr_plan (at least the first tick).
    assert!(v["plans"].as_u64().unwrap() >= 1);
    assert!(v["infractions"]
        .as_object()
        .unwrap()
        .contains_key("red_light"));
    // Deterministic: the same command prints the same bytes.
    assert_eq!(run_ok(&args).stdout, a.stdout);
}

#[test]
fn drive_gif_writes_pictures_and_reports_an_unwritable_directory() {
    let dir = tempfile::tempdir().unwrap();
    let pics = dir.path().join("pics");
    let args = |out: &Path| {
        vec![
            "drive".to_string(),
            "--planner".into(),
            "cv".into(),
            "--routes".into(),
            "2".into(),
            "--max-route-m".into(),
            "40".into(),
            "--gif-px".into(),
            "64".into(),
            "--quiet".into(),
            "--json".into(),
            "--gif".into(),
            out.display().to_string(),
        ]
    };
    let a: Vec<String> = args(&pics);
    let a: Vec<&str> = a.iter().map(|s| s.as_str()).collect();
    let plain = run_ok(&a[..a.len() - 2]);
    let with = run_ok(&a);
    assert_eq!(plain.stdout, with.stdout, "--gif changed the JSON");
    let names: Vec<String> = read_dir_bytes(&pics).into_iter().map(|(n, _)| n).collect();
    assert_eq!(
        names,
        ["route-0.gif", "route-0.png", "route-1.gif", "route-1.png"]
    );
    // Deterministic: another run writes the same bytes.
    let pics2 = dir.path().join("pics2");
    let a: Vec<String> = args(&pics2);
    run_ok(&a.iter().map(|s| s.as_str()).collect::<Vec<_>>());
    assert_eq!(read_dir_bytes(&pics), read_dir_bytes(&pics2));
    // A file where the directory should be: an error naming it, no panic.
    let file = dir.path().join("a-file");
    std::fs::write(&file, b"x").unwrap();
    let a: Vec<String> = args(&file.join("pics"));
    let out = bin().args(&a).output().unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("--gif") && err.contains("a-file"), "{err}");
    assert!(!err.contains("panicked"), "{err}");
}
