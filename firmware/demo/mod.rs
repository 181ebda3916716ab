//! The int8 planner on the demo scenes, as the Cortex-M7 firmware runs it:
//! the int8 weight blob and the five demo inputs embedded (16-byte aligned,
//! in flash on the device), one default plan (1 DDIM step) per scene.
//!
//! Included with `#[path]` by the firmware (`firmware/cortex-m7`), the host
//! test (`tests/firmware_hash.rs`) and `tools/examples/plan.rs`, so every target
//! compiles the very same source against the very same core. `no_std`, no
//! allocation.

// Each includer uses a different part of this module.
#![allow(dead_code)]

use diffrefiner::config::{EGO_STATUS_LEN, RASTER_CHANNELS, RASTER_H, RASTER_W};
use diffrefiner::format::Blob;
use diffrefiner::{
    plan, plan_begin, plan_step_into, EgoStatus, Error, Int8Workspace, Model, Plan, PlanOptions,
    PlanState,
};

/// `weights/diffrefiner-int8.bin`, read in place.
pub fn weights() -> &'static [u8] {
    diffrefiner::aligned_bytes!("../../weights/diffrefiner-int8.bin")
}

/// One demo scene: its name and its input blob (`weights/demo/NAME.bin`).
#[derive(Clone, Copy, Debug)]
pub struct Scene {
    pub name: &'static str,
    pub input: &'static [u8],
}

/// The demo scenes, in the order they are run and printed.
pub fn scenes() -> [Scene; 5] {
    macro_rules! scene {
        ($name:literal) => {
            Scene {
                name: $name,
                input: diffrefiner::aligned_bytes!(concat!("../../weights/demo/", $name, ".bin")),
            }
        };
    }
    [
        scene!("straight"),
        scene!("curve"),
        scene!("left_turn"),
        scene!("right_turn"),
        scene!("stop"),
    ]
}

/// A scene input blob's raster bytes (borrowed) and ego status: tensors
/// `raster` (I8 [2, 128, 128], the raster's u8 bytes) and `ego` (F32
/// [`EGO_STATUS_LEN`] = 12, `EgoStatus::features`), as `diffrefiner-train`
/// writes them.
pub fn scene_input(bytes: &[u8]) -> Result<(&[u8], EgoStatus), Error> {
    let blob = Blob::parse(bytes)?;
    let raster = blob.tensor("raster")?;
    raster.shape_check(&[RASTER_CHANNELS, RASTER_H, RASTER_W])?;
    let ego = blob.tensor("ego")?;
    ego.shape_check(&[EGO_STATUS_LEN])?;
    let mut f = [0.0f32; EGO_STATUS_LEN];
    for (d, v) in f.iter_mut().zip(ego.f32()?.iter()) {
        *d = v;
    }
    Ok((raster.bytes(), EgoStatus::from_features(&f)?))
}

/// The default plan (1 DDIM step) of `scene`.
pub fn plan_scene(model: &Model<'_>, ws: &mut Int8Workspace, scene: &Scene) -> Result<Plan, Error> {
    let (raster, ego) = scene_input(scene.input)?;
    plan(model, ws, raster, &ego, &PlanOptions::default())
}

/// Begins the time-sliced form of [`plan_scene`] (`diffrefiner::plan_begin`).
pub fn begin_scene(
    model: &Model<'_>,
    ws: &mut Int8Workspace,
    scene: &Scene,
) -> Result<PlanState, Error> {
    let (raster, ego) = scene_input(scene.input)?;
    plan_begin(model, ws, raster, &ego, &PlanOptions::default())
}

/// One step of it (`diffrefiner::plan_step_into`, the plan written into
/// `plan`): `true` at the last.
pub fn step_scene(
    model: &Model<'_>,
    ws: &mut Int8Workspace,
    state: &mut PlanState,
    plan: &mut Plan,
) -> Result<bool, Error> {
    plan_step_into(model, ws, state, plan)
}
