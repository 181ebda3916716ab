//! The Cortex-M7 firmware's stand-in workload (`firmware/workload`), run on
//! the host with the same source and the same core: its outputs are checked
//! here, and `firmware_hashes_match_host` compares them bit for bit with
//! what the firmware printed under QEMU (`scripts/test.sh` runs it with
//! `DIFFREFINER_FIRMWARE_OUT` set, also under qemu-aarch64).

#[path = "../firmware/workload/mod.rs"]
mod workload;

use diffrefiner::hash::fnv1a64;
use workload::{run_scene, Model, Workspace, SCENES};

/// `(scene, hash)` of every scene, on one workspace in `order`.
fn hashes(order: impl Iterator<Item = usize>) -> Vec<(&'static str, u64)> {
    let model = Model::bind(workload::blob()).unwrap();
    let mut ws = Box::new(Workspace::new());
    order
        .map(|i| {
            run_scene(&model, &mut ws, &SCENES[i]).unwrap();
            (SCENES[i].name, ws.output_hash())
        })
        .collect()
}

#[test]
fn embedded_blob_is_aligned_and_binds() {
    let blob = workload::blob();
    assert_eq!(blob.as_ptr() as usize % diffrefiner::format::ALIGN, 0);
    assert!(Model::bind(blob).is_ok());
    // It is a stand-in, not this configuration's network.
    assert!(diffrefiner::format::Blob::parse(blob).is_err());
}

#[test]
fn hashes_are_independent_of_run_order_and_scenes_differ() {
    let forward = hashes(0..SCENES.len());
    let mut backward = hashes((0..SCENES.len()).rev());
    backward.reverse();
    assert_eq!(forward, backward);
    for (i, a) in forward.iter().enumerate() {
        for b in &forward[i + 1..] {
            assert_ne!(a.1, b.1, "{} and {} hash alike", a.0, b.0);
        }
    }
}

#[test]
fn hash_is_fnv1a_of_every_stage_output() {
    let model = Model::bind(workload::blob()).unwrap();
    let mut ws = Box::new(Workspace::new());
    run_scene(&model, &mut ws, &SCENES[1]).unwrap();
    let bytes: Vec<u8> = ws
        .stages()
        .iter()
        .flat_map(|(_, s)| s.iter().map(|&v| v as u8))
        .collect();
    assert_eq!(ws.output_hash(), fnv1a64(&bytes));
}

#[test]
fn every_stage_output_is_informative() {
    // A workload whose activations collapse to a few codes or saturate would
    // compare equal across targets for the wrong reason: every stage must
    // spread over many codes, no code (a ReLU's zero included) may hold
    // most outputs, and few may clip at the top.
    let model = Model::bind(workload::blob()).unwrap();
    let mut ws = Box::new(Workspace::new());
    for scene in SCENES.iter().skip(1) {
        run_scene(&model, &mut ws, scene).unwrap();
        for (stage, out) in ws.stages() {
            let mut count = [0usize; 256];
            for &v in out {
                count[v as u8 as usize] += 1;
            }
            let distinct = count.iter().filter(|&&c| c > 0).count();
            let mode = count.iter().max().copied().unwrap_or(0);
            let top = count[127];
            assert!(distinct >= 16, "{}/{stage}: {distinct} codes", scene.name);
            assert!(
                mode * 4 < out.len() * 3,
                "{}/{stage}: mode {mode}",
                scene.name
            );
            assert!(top * 10 < out.len(), "{}/{stage}: {top} clip", scene.name);
        }
    }
}

/// One parsed `scene=<name> hash=<hex> instructions=<n> stack_bytes=<n>` line.
fn parse_line(line: &str) -> Option<(String, u64)> {
    let fields: Vec<&str> = line.split(' ').collect();
    let [scene, hash, instr, stack] = fields[..] else {
        return None;
    };
    let name = scene.strip_prefix("scene=")?;
    let hex = hash.strip_prefix("hash=")?;
    let lower_hex = |b: u8| b.is_ascii_digit() || (b'a'..=b'f').contains(&b);
    if name.is_empty() || hex.len() != 16 || !hex.bytes().all(lower_hex) {
        return None;
    }
    instr.strip_prefix("instructions=")?.parse::<u64>().ok()?;
    stack.strip_prefix("stack_bytes=")?.parse::<u64>().ok()?;
    Some((name.to_owned(), u64::from_str_radix(hex, 16).ok()?))
}

#[test]
fn firmware_line_format_is_parsed_strictly() {
    let good = "scene=ramp hash=00ff00ff00ff00ff instructions=12 stack_bytes=34";
    assert_eq!(
        parse_line(good),
        Some(("ramp".into(), 0x00ff_00ff_00ff_00ff))
    );
    for bad in [
        "scene=ramp hash=00FF00FF00FF00FF instructions=12 stack_bytes=34",
        "scene=ramp hash=00ff00ff00ff00f instructions=12 stack_bytes=34",
        "scene=ramp hash=00ff00ff00ff00ff instructions=x stack_bytes=34",
        "scene=ramp hash=00ff00ff00ff00ff instructions=12",
    ] {
        assert_eq!(parse_line(bad), None, "{bad}");
    }
}

#[test]
#[ignore = "needs the firmware's output: DIFFREFINER_FIRMWARE_OUT=FILE (scripts/test.sh)"]
fn firmware_hashes_match_host() {
    let path = std::env::var("DIFFREFINER_FIRMWARE_OUT")
        .expect("DIFFREFINER_FIRMWARE_OUT names the output of scripts/qemu-cortex-m7.sh");
    let text = std::fs::read_to_string(&path).unwrap();
    let device: Vec<(String, u64)> = text
        .lines()
        .map(|l| parse_line(l).unwrap_or_else(|| panic!("{path}: bad line {l:?}")))
        .collect();
    let host: Vec<(String, u64)> = hashes(0..SCENES.len())
        .into_iter()
        .map(|(n, h)| (n.to_owned(), h))
        .collect();
    let fmt = |v: &[(String, u64)]| {
        v.iter()
            .map(|(n, h)| format!("{n}={h:016x}"))
            .collect::<Vec<_>>()
            .join(" ")
    };
    assert_eq!(
        device,
        host,
        "firmware and host differ\n  firmware: {}\n  host:     {}",
        fmt(&device),
        fmt(&host)
    );
}
