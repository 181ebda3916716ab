//! The Cortex-M7 firmware's plans (`firmware/demo`: the int8 planner, 1
//! DDIM step, on the five demo scenes), run on the host with the same
//! source and the same core. `firmware_hashes_match_host` compares the
//! hashes the firmware printed under QEMU with the host's, computed here at
//! test time (`scripts/test.sh` runs it with `DIFFREFINER_FIRMWARE_OUT` set,
//! on x86-64 and under qemu-aarch64).

#[path = "../firmware/demo/mod.rs"]
mod demo;

use diffrefiner::{Int8Workspace, Model};
use std::path::Path;

/// Stack the firmware may use per plan, counted from reset (docs/EMBEDDED.md).
const STACK_BUDGET: u64 = 16 * 1024;

/// `(scene, Plan::output_hash)` of every demo scene, on one workspace, in `order`.
fn hashes(order: impl Iterator<Item = usize>) -> Vec<(&'static str, u64)> {
    let model = Model::from_bytes(demo::weights()).unwrap();
    let mut ws = Box::new(Int8Workspace::new());
    let scenes = demo::scenes();
    order
        .map(|i| {
            let p = demo::plan_scene(&model, &mut ws, &scenes[i]).unwrap();
            (scenes[i].name, p.output_hash())
        })
        .collect()
}

#[test]
fn embedded_files_are_the_shipped_ones_aligned_and_int8() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let w = demo::weights();
    assert_eq!(
        w,
        std::fs::read(root.join("weights/diffrefiner-int8.bin")).unwrap()
    );
    assert!(Model::from_bytes(w).unwrap().is_int8());
    for s in demo::scenes() {
        let file = root.join(format!("weights/demo/{}.bin", s.name));
        assert_eq!(s.input, std::fs::read(file).unwrap(), "{}", s.name);
        for bytes in [w, s.input] {
            assert_eq!(bytes.as_ptr() as usize % diffrefiner::format::ALIGN, 0);
        }
    }
}

#[test]
fn hashes_are_independent_of_run_order_and_scenes_differ() {
    let n = demo::scenes().len();
    let forward = hashes(0..n);
    let mut backward = hashes((0..n).rev());
    backward.reverse();
    assert_eq!(forward, backward);
    for (i, a) in forward.iter().enumerate() {
        for b in &forward[i + 1..] {
            assert_ne!(a.1, b.1, "{} and {} hash alike", a.0, b.0);
        }
    }
}

/// One parsed `scene=<name> hash=<hex> instructions=<n> stack_bytes=<n>
/// max_slice_instructions=<n>` line: `(name, hash, instructions,
/// stack_bytes)` (the largest slice must be > 0 and below the plan's
/// instructions).
fn parse_line(line: &str) -> Option<(String, u64, u64, u64)> {
    let fields: Vec<&str> = line.split(' ').collect();
    let [scene, hash, instr, stack, slice] = fields[..] else {
        return None;
    };
    let slice: u64 = slice
        .strip_prefix("max_slice_instructions=")?
        .parse()
        .ok()?;
    let name = scene.strip_prefix("scene=")?;
    let hex = hash.strip_prefix("hash=")?;
    let lower_hex = |b: u8| b.is_ascii_digit() || (b'a'..=b'f').contains(&b);
    if name.is_empty() || hex.len() != 16 || !hex.bytes().all(lower_hex) {
        return None;
    }
    let instructions: u64 = instr.strip_prefix("instructions=")?.parse().ok()?;
    if slice == 0 || slice >= instructions {
        return None;
    }
    Some((
        name.to_owned(),
        u64::from_str_radix(hex, 16).ok()?,
        instructions,
        stack.strip_prefix("stack_bytes=")?.parse().ok()?,
    ))
}

#[test]
fn firmware_line_format_is_parsed_strictly() {
    let good = "scene=curve hash=00ff00ff00ff00ff instructions=12 stack_bytes=34 \
                max_slice_instructions=5";
    assert_eq!(
        parse_line(good),
        Some(("curve".into(), 0x00ff_00ff_00ff_00ff, 12, 34))
    );
    for bad in [
        "scene=curve hash=00FF00FF00FF00FF instructions=12 stack_bytes=34 max_slice_instructions=5",
        "scene=curve hash=00ff00ff00ff00f instructions=12 stack_bytes=34 max_slice_instructions=5",
        "scene=curve hash=00ff00ff00ff00ff instructions=x stack_bytes=34 max_slice_instructions=5",
        "scene=curve hash=00ff00ff00ff00ff instructions=12 stack_bytes=34",
        "scene=curve hash=00ff00ff00ff00ff instructions=12 stack_bytes=34 max_slice_instructions=12",
        "scene=curve hash=00ff00ff00ff00ff instructions=12",
    ] {
        assert_eq!(parse_line(bad), None, "{bad}");
    }
}

#[test]
#[ignore = "needs the firmware's output: DIFFREFINER_FIRMWARE_OUT=FILE (scripts/test.sh)"]
fn firmware_hashes_match_host() {
    let path = std::env::var("DIFFREFINER_FIRMWARE_OUT")
        .expect("DIFFREFINER_FIRMWARE_OUT names the output of scripts/qemu-cortex-m.sh");
    let text = std::fs::read_to_string(&path).unwrap();
    let lines: Vec<_> = text
        .lines()
        .map(|l| parse_line(l).unwrap_or_else(|| panic!("{path}: bad line {l:?}")))
        .collect();
    for (name, _, instructions, stack) in &lines {
        assert!(*instructions > 0, "{name}: no instructions counted");
        assert!(*stack <= STACK_BUDGET, "{name}: stack {stack} bytes");
    }
    let device: Vec<(String, u64)> = lines.into_iter().map(|(n, h, _, _)| (n, h)).collect();
    let host: Vec<(String, u64)> = hashes(0..demo::scenes().len())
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
