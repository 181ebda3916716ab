//! Inputs shared by the benches and `tools/examples/instructions.rs`: the weight
//! paths that exist and load, and the reference scenes of
//! `weights/reference.bin` (read with `format::Blob`, as the runtime test
//! does).

#![allow(dead_code)] // each user takes a different subset

use diffrefiner::config::{EGO_STATUS_LEN, RASTER_CHANNELS, RASTER_H, RASTER_W};
use diffrefiner::format::Blob;
use diffrefiner::{EgoStatus, Model, PlanOptions};
use std::path::{Path, PathBuf};

#[path = "any_ws.rs"]
mod any_ws;
pub use any_ws::AnyWorkspace;

/// The repository root (this package is `tools/` in it).
pub fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// One weight path: label, file, bytes.
pub struct Weights {
    pub label: &'static str,
    pub path: PathBuf,
    pub bytes: Vec<u8>,
}

/// Where each path's blob may be. F16: `DIFFREFINER_F16_WEIGHTS`, the
/// committed file once it exists, else the one `diffrefiner-train bench-peer
/// --write-f16 target/diffrefiner-f16.bin` writes from the f32 weights.
fn candidates() -> Vec<(&'static str, Vec<PathBuf>)> {
    let w = root().join("weights");
    let mut f16 = Vec::new();
    if let Some(p) = std::env::var_os("DIFFREFINER_F16_WEIGHTS") {
        f16.push(PathBuf::from(p));
    }
    f16.push(w.join("diffrefiner-f16.bin"));
    f16.push(root().join("target").join("diffrefiner-f16.bin"));
    vec![
        ("f32", vec![w.join("diffrefiner-f32.bin")]),
        ("f16", f16),
        ("int8", vec![w.join("diffrefiner-int8.bin")]),
    ]
}

/// The workspace `model` plans in (`Int8Workspace` for int8 weights).
pub fn workspace(model: &Model<'_>) -> AnyWorkspace {
    AnyWorkspace::for_model(model)
}

/// Every path whose blob exists, loads and plans scene 0; the others are
/// named on stderr (so a missing int8 or f16 blob is visible, not silent).
pub fn weights(scene: &Scene) -> Vec<Weights> {
    let mut out = Vec::new();
    for (label, paths) in candidates() {
        let Some(path) = paths.into_iter().find(|p| p.exists()) else {
            eprintln!("note: no {label} weights found, skipping the {label} cases");
            continue;
        };
        let Ok(bytes) = std::fs::read(&path) else {
            eprintln!("note: cannot read {}, skipping", path.display());
            continue;
        };
        let ok = Model::from_bytes(&bytes).and_then(|m| {
            workspace(&m)
                .plan(&m, &scene.raster, &scene.ego, &PlanOptions::default())
                .map(|_| ())
        });
        match ok {
            Ok(()) => out.push(Weights { label, path, bytes }),
            Err(e) => eprintln!(
                "note: {} does not plan here ({e}), skipping",
                path.display()
            ),
        }
    }
    out
}

/// One model input.
pub struct Scene {
    pub raster: Vec<u8>,
    pub ego: EgoStatus,
}

/// The first `n` scenes of a reference blob (all of them if it holds fewer).
pub fn scenes(path: &Path, n: usize) -> Result<Vec<Scene>, String> {
    let bytes = std::fs::read(path).map_err(|e| format!("reading {}: {e}", path.display()))?;
    let r = Blob::parse(&bytes).map_err(|e| format!("{}: {e}", path.display()))?;
    let count = r
        .tensor("meta.scenes")
        .and_then(|t| t.i32())
        .map_err(|e| e.to_string())?
        .iter()
        .next()
        .unwrap_or(0)
        .max(0) as usize;
    (0..count.min(n))
        .map(|s| {
            let raster = r
                .tensor(&format!("scene{s:03}.raster"))
                .map_err(|e| e.to_string())?;
            raster
                .shape_check(&[RASTER_CHANNELS, RASTER_H, RASTER_W])
                .map_err(|e| e.to_string())?;
            let ego = r
                .tensor(&format!("scene{s:03}.ego"))
                .map_err(|e| e.to_string())?;
            ego.shape_check(&[EGO_STATUS_LEN])
                .map_err(|e| e.to_string())?;
            let f: Vec<f32> = ego.f32().map_err(|e| e.to_string())?.iter().collect();
            let f: [f32; EGO_STATUS_LEN] = f.try_into().map_err(|_| "ego length".to_string())?;
            let ego = EgoStatus::from_features(&f).map_err(|e| format!("scene {s} ego: {e:?}"))?;
            Ok(Scene {
                raster: raster.bytes().to_vec(),
                ego,
            })
        })
        .collect()
}

/// The reference scenes shipped with the weights.
pub fn reference_scenes(n: usize) -> Result<Vec<Scene>, String> {
    scenes(&root().join("weights").join("reference.bin"), n)
}
