//! Shared by the ffi tests: aligned context memory, the shipped weights and
//! demo scenes, the output hash.
#![allow(dead_code)]

use diffrefiner_capi::*;
use std::alloc::{alloc_zeroed, dealloc, Layout};
use std::path::PathBuf;
use std::sync::OnceLock;

pub fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// `weights/`, or `$DIFFREFINER_WEIGHTS_DIR` (blobs + `demo/` of another
/// export, e.g. a scratch model of a changed configuration).
pub fn weights_dir() -> PathBuf {
    std::env::var_os("DIFFREFINER_WEIGHTS_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| repo().join("weights"))
}

pub fn weights() -> Vec<u8> {
    weights_named("diffrefiner-f32.bin")
}

/// `weights/NAME` (e.g. `diffrefiner-int8.bin`).
pub fn weights_named(name: &str) -> Vec<u8> {
    std::fs::read(weights_dir().join(name)).unwrap_or_else(|e| panic!("weights/{name}: {e}"))
}

pub const SCENES: [&str; 5] = ["straight", "left_turn", "right_turn", "curve", "stop"];

/// (raster bytes, ego status) of `weights/demo/NAME.bin`, read through the
/// core's blob reader (not through the ffi under test).
pub fn scene(name: &str) -> (Vec<u8>, dr_ego_status) {
    use diffrefiner::format::Blob;
    let bytes = std::fs::read(weights_dir().join(format!("demo/{name}.bin"))).expect("demo scene");
    let blob = Blob::parse(&bytes).expect("scene blob");
    let raster = blob.tensor("raster").expect("raster").bytes().to_vec();
    let f: Vec<f32> = blob
        .tensor("ego")
        .expect("ego")
        .f32()
        .expect("f32")
        .iter()
        .collect();
    let e = diffrefiner::EgoStatus::from_features(&f.try_into().expect("12 ego values"))
        .expect("ego features");
    (
        raster,
        dr_ego_status {
            velocity: e.velocity,
            acceleration: e.acceleration,
            command: e.command.index() as u32,
            signal_state: e.signal.state as u32,
            stop_distance_m: e.signal.stop_distance_m,
        },
    )
}

/// Zeroed memory with the context's size and alignment (plus `extra` bytes).
pub struct Mem {
    ptr: *mut u8,
    layout: Layout,
}

// The tests move contexts to other threads; the memory is plain bytes.
unsafe impl Send for Mem {}

impl Mem {
    pub fn new(extra: usize) -> Self {
        Self::sized(dr_context_size() + extra)
    }
    /// Exactly `len` bytes, aligned to `dr_context_align()`.
    pub fn sized(len: usize) -> Self {
        let layout = Layout::from_size_align(len, dr_context_align()).unwrap();
        let ptr = unsafe { alloc_zeroed(layout) };
        assert!(!ptr.is_null());
        Mem { ptr, layout }
    }
    pub fn ptr(&self) -> *mut std::ffi::c_void {
        self.ptr.cast()
    }
    pub fn len(&self) -> usize {
        self.layout.size()
    }
}

impl Drop for Mem {
    fn drop(&mut self) {
        unsafe { dealloc(self.ptr, self.layout) }
    }
}

/// A context over `weights` (leaked for the test's duration).
pub fn init(mem: &Mem, weights: &'static [u8]) -> *mut dr_context {
    let mut ctx = std::ptr::null_mut();
    let s = unsafe {
        dr_init(
            mem.ptr(),
            mem.len(),
            weights.as_ptr(),
            weights.len(),
            &mut ctx,
        )
    };
    assert_eq!(s, DR_OK);
    assert!(!ctx.is_null());
    ctx
}

pub fn zero_output() -> dr_plan_output {
    dr_plan_output {
        candidates: [[dr_pose::default(); DR_TRAJ_POSES]; DR_NUM_CANDIDATES],
        scores: [0.0; DR_NUM_CANDIDATES],
        selected: 0,
        steps: 0,
        flags: 0,
        safety_rejected: 0,
        status: -1,
    }
}

/// 64-bit FNV-1a over every candidate's 8 × (x, y, heading) f32 LE, the 20
/// scores f32 LE and `selected` u32 LE.
pub fn output_hash(
    candidates: impl IntoIterator<Item = [f32; 3]>,
    scores: &[f32],
    selected: u32,
) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    let mut eat = |bytes: [u8; 4]| {
        for b in bytes {
            h ^= u64::from(b);
            h = h.wrapping_mul(0x0000_0100_0000_01b3);
        }
    };
    for p in candidates {
        for v in p {
            eat(v.to_le_bytes());
        }
    }
    for s in scores {
        eat(s.to_le_bytes());
    }
    eat(selected.to_le_bytes());
    h
}

pub fn plan_hash(p: &diffrefiner::Plan) -> u64 {
    output_hash(
        p.candidates
            .iter()
            .flat_map(|t| t.poses.iter().map(|q| [q.x, q.y, q.heading])),
        &p.scores,
        p.selected as u32,
    )
}

pub fn out_hash(o: &dr_plan_output) -> u64 {
    output_hash(
        o.candidates
            .iter()
            .flat_map(|t| t.iter().map(|q| [q.x, q.y, q.heading])),
        &o.scores,
        o.selected,
    )
}

/// The Rust API's plan of a scene.
pub fn rust_plan(
    weights: &[u8],
    raster: &[u8],
    ego: &dr_ego_status,
    steps: usize,
) -> diffrefiner::Plan {
    let model = diffrefiner::Model::from_bytes(weights).unwrap();
    let ego = diffrefiner::EgoStatus {
        velocity: ego.velocity,
        acceleration: ego.acceleration,
        command: diffrefiner::Command::from_index(ego.command as usize).unwrap(),
        signal: diffrefiner::Signal {
            state: diffrefiner::SignalState::from_index(ego.signal_state as usize).unwrap(),
            stop_distance_m: ego.stop_distance_m,
        },
    };
    let opts = diffrefiner::PlanOptions { ddim_steps: steps };
    // Each path plans in its own workspace type.
    if model.is_int8() {
        let mut ws = Box::new(diffrefiner::Int8Workspace::new());
        diffrefiner::plan(&model, &mut ws, raster, &ego, &opts).unwrap()
    } else {
        let mut ws = Box::new(diffrefiner::Workspace::new());
        diffrefiner::plan(&model, &mut ws, raster, &ego, &opts).unwrap()
    }
}

/// The shipped f32 blob, read once per test binary.
pub fn shipped() -> &'static [u8] {
    static W: OnceLock<Vec<u8>> = OnceLock::new();
    W.get_or_init(weights)
}

/// The shipped int8 blob (`weights/diffrefiner-int8.bin`), read once.
pub fn shipped_int8() -> &'static [u8] {
    static W: OnceLock<Vec<u8>> = OnceLock::new();
    W.get_or_init(|| weights_named("diffrefiner-int8.bin"))
}

/// `dr_plan` with `steps` DDIM steps: (status, output).
pub fn plan(
    ctx: *mut dr_context,
    raster: &[u8],
    ego: &dr_ego_status,
    steps: u32,
) -> (dr_status, dr_plan_output) {
    let mut out = zero_output();
    let opts = dr_plan_options {
        ddim_steps: steps,
        safety_filter: DR_SAFETY_FILTER_OFF,
    };
    let s = unsafe { dr_plan(ctx, raster.as_ptr(), raster.len(), ego, &opts, &mut out) };
    (s, out)
}

/// The Rust API's plan of `raster` and the safety filter's verdict on it
/// with the same perception; `None` when the planner refuses the input.
pub fn rust_filtered(
    weights: &[u8],
    raster: &[u8],
    ego: &dr_ego_status,
    steps: usize,
) -> Option<(diffrefiner::Plan, diffrefiner::safety::Verdict)> {
    use diffrefiner::{Planner, PlannerWorkspace};
    let model = diffrefiner::Model::from_bytes(weights).unwrap();
    let ego = diffrefiner::EgoStatus {
        velocity: ego.velocity,
        acceleration: ego.acceleration,
        command: diffrefiner::Command::from_index(ego.command as usize).unwrap(),
        signal: diffrefiner::Signal {
            state: diffrefiner::SignalState::from_index(ego.signal_state as usize).unwrap(),
            stop_distance_m: ego.stop_distance_m,
        },
    };
    let (mut f, mut q) = (
        Box::new(diffrefiner::Workspace::new()),
        Box::new(diffrefiner::Int8Workspace::new()),
    );
    let ws = if model.is_int8() {
        PlannerWorkspace::Int8(&mut q)
    } else {
        PlannerWorkspace::Float(&mut f)
    };
    let mut planner = Planner::new(&model, ws).unwrap();
    let p = planner
        .plan(
            raster,
            &ego,
            &diffrefiner::PlanOptions { ddim_steps: steps },
        )
        .ok()?;
    let v = diffrefiner::safety::filter(&p, planner.seg_argmax()?, &planner.agents()?);
    Some((p, v))
}
