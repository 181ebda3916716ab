//! # diffrefiner-capi
//!
//! The C ABI of the diffrefiner runtime (`include/diffrefiner.h` is
//! generated from this file by cbindgen; see `docs/FFI.md`). This rlib is
//! the implementation; `diffrefiner-ffi` (`ffi/`) links it into
//! `libdiffrefiner_ffi.a` / `.so` for C callers. Rust code (the trainer, the
//! Cortex-M7 firmware, the fuzz target, the ffi tests) calls the same `dr_*`
//! functions through this crate.
//!
//! A context (the loaded model's views into the caller's weight bytes plus
//! the workspace) lives in caller memory of [`dr_context_size`] bytes (any
//! blob; [`dr_context_size_for`] gives one blob's smaller need: the int8
//! path's workspace is a third of the float one's), aligned to
//! [`dr_context_align`]. Nothing is global and nothing is
//! allocated, so contexts on different threads plan concurrently; one
//! context serves one call at a time (an atomic busy flag turns a second,
//! concurrent call into [`DR_ERR_BUSY`]). A context holds no pointer into
//! its own memory (each call derives its workspace from `ctx`), so it may be
//! moved with `memcpy` between calls. Every
//! misuse is a status code ([`DR_OK`] = 0, errors > 0); a failed plan with a
//! valid output pointer still fills the output with the braking fallback of
//! [`diffrefiner::fallback`] and sets [`DR_FLAG_FALLBACK`].
//!
//! The logic is `no_std`; hosts link std for its panic runtime (nothing here
//! panics: the core's public path returns errors), bare-metal targets
//! (`target_os = "none"`) get a minimal panic handler.
#![no_std]
#![allow(non_camel_case_types)]
#![deny(unsafe_op_in_unsafe_fn)]
#![deny(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

#[cfg(any(feature = "std", not(target_os = "none")))]
extern crate std;

#[cfg(all(target_os = "none", not(test), not(feature = "std")))]
#[panic_handler]
fn panic(_: &core::panic::PanicInfo) -> ! {
    // Unreachable through the API (the core returns errors); a bare-metal
    // build needs a handler all the same.
    loop {
        core::hint::spin_loop();
    }
}

use core::ffi::c_char;
use core::mem::{align_of, size_of};
use core::ptr;
use core::sync::atomic::{AtomicU32, Ordering};
use diffrefiner::config::{
    NUM_ANCHORS, RASTER_CHANNELS, RASTER_H, RASTER_LEN, RASTER_W, TRAJ_POSES,
};
use diffrefiner::fallback::braking_trajectory;
use diffrefiner::format::{Blob, DType, FormatError};
use diffrefiner::safety::{Choice, Verdict};
use diffrefiner::{
    Command, EgoStatus, Error, Int8Workspace, Model, Plan, PlanOptions, PlanState, Planner,
    PlannerWorkspace, Signal, SignalState, Trajectory, TypeError, Workspace,
};

// ------------------------------------------------------------------ status codes

/// Result of every `dr_*` call: `DR_OK` (0) or one of the `DR_ERR_*` codes.
pub type dr_status = i32;

/// Success.
pub const DR_OK: dr_status = 0;
/// A required pointer argument is NULL.
pub const DR_ERR_NULL_POINTER: dr_status = 1;
/// The memory given to `dr_init` is smaller than the blob needs
/// (`dr_context_size_for`; `dr_context_size()` is enough for any blob).
pub const DR_ERR_MEMORY_TOO_SMALL: dr_status = 2;
/// A pointer is not aligned for its type (context: `dr_context_align()`).
pub const DR_ERR_MISALIGNED: dr_status = 3;
/// The weight blob is corrupt or incomplete (magic, CRC, table, a missing
/// tensor or one of the wrong dtype or shape).
pub const DR_ERR_WEIGHTS_INVALID: dr_status = 4;
/// The weight blob was made for another network configuration (fingerprint).
pub const DR_ERR_WEIGHTS_OTHER_CONFIG: dr_status = 5;
/// The weights are valid but this build cannot run them (format version or
/// weight dtype without a backend: F32, F16 and I8 are supported).
pub const DR_ERR_WEIGHTS_UNSUPPORTED: dr_status = 6;
/// The raster is not `DR_RASTER_LEN` bytes.
pub const DR_ERR_RASTER_LENGTH: dr_status = 7;
/// The ego status holds NaN or infinity.
pub const DR_ERR_EGO_NON_FINITE: dr_status = 8;
/// The ego status is out of range (|velocity| > 40 m/s, |acceleration| >
/// 20 m/s², a command outside `DR_COMMAND_*`, a signal state outside
/// `DR_SIGNAL_*`, or a known signal's stop distance outside [-10, 1000] m).
pub const DR_ERR_EGO_OUT_OF_RANGE: dr_status = 9;
/// `ddim_steps` outside `1..=DR_MAX_STEPS`.
pub const DR_ERR_STEPS: dr_status = 10;
/// The context was never initialised (or was released): no valid magic.
pub const DR_ERR_NOT_INITIALISED: dr_status = 11;
/// The context's `dr_init` failed; call `dr_init` again.
pub const DR_ERR_INIT_FAILED: dr_status = 12;
/// A stage ran before the stage whose outputs it reads
/// (`dr_proposal` before `dr_perception`, `dr_refine` before `dr_proposal`).
pub const DR_ERR_STAGE_ORDER: dr_status = 13;
/// The network produced a non-finite or out-of-range plan (the core's
/// output guard, `Plan::check`: pathological weights, or rarely a raster
/// unlike any the model was trained on);
/// the output holds the fallback.
pub const DR_ERR_NON_FINITE_OUTPUT: dr_status = 14;
/// A scene input blob (`dr_scene_from_blob`) is invalid.
pub const DR_ERR_SCENE_INVALID: dr_status = 15;
/// An internal shape error (unreachable; reported instead of panicking).
pub const DR_ERR_INTERNAL: dr_status = 16;
/// Memory ranges overlap that must not: the weights and the context memory
/// (`dr_init`), or the raster or `out` and the context memory (`dr_plan`,
/// `dr_perception`, `dr_refine`).
pub const DR_ERR_OVERLAP: dr_status = 17;
/// Another call is running on this context (another thread, or an
/// interrupt handler): one context serves one call at a time. Nothing was
/// done; the output (if usable) holds the fallback.
pub const DR_ERR_BUSY: dr_status = 18;
/// `safety_filter` is neither `DR_SAFETY_FILTER_OFF` nor `DR_SAFETY_FILTER_ON`.
pub const DR_ERR_SAFETY_FILTER: dr_status = 19;
/// `dr_plan_step` without a time-sliced plan in progress: no
/// `dr_plan_begin` on this context, its plan already done, or ended by an
/// error or another call on the context since.
pub const DR_ERR_PLAN_STATE: dr_status = 20;
/// Not an error: `dr_plan_step` did one step of the time-sliced plan and
/// more remain (call it again; `*out` is not written).
pub const DR_PLAN_PENDING: dr_status = 21;

// ------------------------------------------------------------------ constants

/// Output flag: the output holds the braking fallback, not a network plan.
pub const DR_FLAG_FALLBACK: u32 = 1;
/// Output flag (with `DR_FLAG_FALLBACK`): the fallback's speed is assumed,
/// not a valid ego status's (see `docs/FFI.md`).
pub const DR_FLAG_SPEED_ASSUMED: u32 = 2;
/// Output flag: the safety filter rejected the network's selection;
/// `selected` is the best-scoring candidate it did not reject.
pub const DR_FLAG_SAFETY_RESELECTED: u32 = 4;
/// Output flag (status `DR_OK`, with `DR_FLAG_FALLBACK`): the safety filter
/// rejected every candidate, so the output is the braking fallback.
pub const DR_FLAG_SAFETY_BRAKE: u32 = 8;

/// `dr_plan_options.safety_filter`: select as the network does (highest score).
pub const DR_SAFETY_FILTER_OFF: u32 = 0;
/// `dr_plan_options.safety_filter`: select through the runtime safety filter
/// (docs/RUNTIME.md "Safety filter").
pub const DR_SAFETY_FILTER_ON: u32 = 1;

/// Candidate trajectories per plan.
pub const DR_NUM_CANDIDATES: usize = 20;
/// Poses per trajectory (0.5 s apart, 0.5 s .. 4.0 s).
pub const DR_TRAJ_POSES: usize = 8;
/// Raster bytes: 2 channels × 128 rows × 128 columns, channel-major.
pub const DR_RASTER_LEN: usize = 32768;
/// Largest `ddim_steps`.
pub const DR_MAX_STEPS: u32 = 5;

/// Driving command: turn left at the next junction.
pub const DR_COMMAND_LEFT: u32 = 0;
/// Driving command: straight / follow the road.
pub const DR_COMMAND_STRAIGHT: u32 = 1;
/// Driving command: turn right at the next junction.
pub const DR_COMMAND_RIGHT: u32 = 2;
/// Driving command: unknown.
pub const DR_COMMAND_UNKNOWN: u32 = 3;

/// Traffic signal: none on the route ahead, or its state is unknown (the
/// planner then gets no signal features; `stop_distance_m` is ignored).
pub const DR_SIGNAL_UNKNOWN: u32 = 0;
/// Traffic signal: red.
pub const DR_SIGNAL_RED: u32 = 1;
/// Traffic signal: amber.
pub const DR_SIGNAL_AMBER: u32 = 2;
/// Traffic signal: green.
pub const DR_SIGNAL_GREEN: u32 = 3;

// The header's literals (cbindgen cannot evaluate paths) must equal the core's.
const _: () = assert!(DR_NUM_CANDIDATES == NUM_ANCHORS);
const _: () = assert!(DR_TRAJ_POSES == TRAJ_POSES);
const _: () = assert!(DR_RASTER_LEN == RASTER_LEN);
const _: () = assert!(DR_MAX_STEPS as usize == PlanOptions::MAX_STEPS);
const _: () = assert!(DR_COMMAND_LEFT as usize == Command::Left as usize);
const _: () = assert!(DR_COMMAND_STRAIGHT as usize == Command::Straight as usize);
const _: () = assert!(DR_COMMAND_RIGHT as usize == Command::Right as usize);
const _: () = assert!(DR_COMMAND_UNKNOWN as usize == Command::Unknown as usize);
const _: () = assert!(DR_SIGNAL_UNKNOWN as usize == SignalState::Unknown as usize);
const _: () = assert!(DR_SIGNAL_RED as usize == SignalState::Red as usize);
const _: () = assert!(DR_SIGNAL_AMBER as usize == SignalState::Amber as usize);
const _: () = assert!(DR_SIGNAL_GREEN as usize == SignalState::Green as usize);

// ------------------------------------------------------------------ data types

/// Ego status at t = 0 in the ego frame (x forward, y left).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct dr_ego_status {
    /// Velocity (m/s), |v| ≤ 40.
    pub velocity: [f32; 2],
    /// Acceleration (m/s²), |a| ≤ 20.
    pub acceleration: [f32; 2],
    /// One of `DR_COMMAND_*`.
    pub command: u32,
    /// One of `DR_SIGNAL_*`: the signal governing the route ahead.
    pub signal_state: u32,
    /// Distance along the route from the ego origin to the signal's stop
    /// line (m), in [-10, 1000] and finite unless `signal_state` is
    /// `DR_SIGNAL_UNKNOWN` (then ignored, any value).
    pub stop_distance_m: f32,
}

/// Plan options.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct dr_plan_options {
    /// DDIM refinement steps, 1..=DR_MAX_STEPS (a NULL options pointer means 1).
    pub ddim_steps: u32,
    /// `DR_SAFETY_FILTER_OFF` (0, and for a NULL options pointer) or
    /// `DR_SAFETY_FILTER_ON`: reject candidates that leave the network's own
    /// predicted drivable area or run into its own detected agents, follow
    /// the best one left, brake when none is.
    pub safety_filter: u32,
}

/// One pose in the ego frame: metres, radians counter-clockwise from +x.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct dr_pose {
    /// Forward (m).
    pub x: f32,
    /// Left (m).
    pub y: f32,
    /// Heading (rad).
    pub heading: f32,
}

/// A plan: every refined candidate, their scores and the selection. On an
/// error `status` is that error, `flags` has `DR_FLAG_FALLBACK`, every
/// candidate is the braking fallback, scores are 0, `selected` 0, `steps` 0.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct dr_plan_output {
    /// Candidate trajectories, poses at 0.5 s .. 4.0 s.
    pub candidates: [[dr_pose; DR_TRAJ_POSES]; DR_NUM_CANDIDATES],
    /// Confidence logits (higher is better).
    pub scores: [f32; DR_NUM_CANDIDATES],
    /// Index of the selected candidate (highest score, first on ties).
    pub selected: u32,
    /// DDIM steps run (0 for the fallback).
    pub steps: u32,
    /// `DR_FLAG_*` bits.
    pub flags: u32,
    /// With the safety filter on: bit i set = candidate i rejected (0 with
    /// the filter off, and on an error).
    pub safety_rejected: u32,
    /// The call's status (also its return value).
    pub status: dr_status,
}

/// Opaque planning context, placed by `dr_init` in caller memory of
/// `dr_context_size()` bytes (or `dr_context_size_for(weights)`) aligned to
/// `dr_context_align()`. Relocatable: it holds no pointer into its own
/// memory (every call derives the workspace from the `ctx` it is given), so
/// an initialised context copied byte for byte (`memcpy`) to other memory of
/// the same size and alignment, while no call runs on it, is a context
/// there; the old memory is then never touched and may be freed.
pub struct dr_context {
    magic: u64,
    /// 1 while a call runs on this context: a second call at the same time
    /// (another thread, an interrupt) gets `DR_ERR_BUSY` instead of
    /// sharing the workspace.
    busy: AtomicU32,
    /// Forward speed of the last valid ego status (the fallback's speed for
    /// `dr_refine`), NaN before one was seen.
    last_speed: f32,
    /// The model's views into the caller's weights (not into this memory);
    /// `Ok` in a ready context. A `Result`, as `Model::from_bytes` returns
    /// it: `dr_init` has it written in place, not through the stack.
    model: Result<Model<'static>, Error>,
    /// The time-sliced plan in progress (`dr_plan_begin`): the core's
    /// state and whether the safety filter applies to its plan.
    slice: Option<(PlanState, bool)>,
}

/// Alignment of either workspace.
const WS_ALIGN: usize = max(align_of::<Workspace>(), align_of::<Int8Workspace>());
/// Offset of the workspace from the start of the context memory: the
/// workspace of the model's path (`Workspace` for F32 / F16 weights,
/// `Int8Workspace` for I8) lies there, in the caller's memory.
const WS_OFFSET: usize = size_of::<dr_context>().next_multiple_of(WS_ALIGN);
/// Alignment of the context memory: the context's and the workspaces'.
const CONTEXT_ALIGN: usize = max(align_of::<dr_context>(), WS_ALIGN);

const fn max(a: usize, b: usize) -> usize {
    if a > b {
        a
    } else {
        b
    }
}

/// Context memory for a model on the int8 (`true`) or a float path.
const fn context_bytes(int8: bool) -> usize {
    WS_OFFSET
        + if int8 {
            Int8Workspace::BYTES
        } else {
            Workspace::BYTES
        }
}

/// The busy flag of the context at `ctx`.
///
/// # Safety
/// `ctx` is aligned and valid for a `dr_context` whose `busy` field was
/// written (its magic is `MAGIC_READY`), for `'a`.
unsafe fn busy<'a>(ctx: *mut dr_context) -> &'a AtomicU32 {
    // SAFETY: per the contract; only ever accessed atomically, through
    // shared references (no `&mut dr_context` is ever made).
    unsafe { &*ptr::addr_of!((*ctx).busy) }
}

/// Sets the busy flag of a ready context (`DR_ERR_BUSY` if it is set).
///
/// # Safety
/// As [`busy`].
unsafe fn acquire(ctx: *mut dr_context) -> Result<(), dr_status> {
    // SAFETY: per the contract.
    let flag = unsafe { busy(ctx) };
    // Acquire: this call sees every write of the call that released it.
    match flag.compare_exchange(0, 1, Ordering::Acquire, Ordering::Relaxed) {
        Ok(_) => Ok(()),
        Err(_) => Err(DR_ERR_BUSY),
    }
}

/// A ready context held by one call: the busy flag is set until it drops.
/// Everything is derived from the caller's `ctx` pointer on each call
/// (provenance of the caller's whole block, which covers the workspace;
/// a `&mut dr_context` would cover the header only), never stored.
struct Held {
    ctx: *mut dr_context,
}

impl Drop for Held {
    fn drop(&mut self) {
        // SAFETY: `Held` is only made by `hold` for a ready context.
        // Release: the next call sees this call's writes.
        unsafe { busy(self.ctx) }.store(0, Ordering::Release);
    }
}

impl Held {
    /// The core's planner over this context: the model and the workspace
    /// of its path (the one place that picks the workspace type is the
    /// core's `Planner`).
    fn planner(&mut self) -> Result<Planner<'static, 'static, '_>, Error> {
        // SAFETY: a ready context's model was written by `dr_init`; no
        // reference to it is mutable (calls only read the model).
        let m = match unsafe { &*ptr::addr_of!((*self.ctx).model) } {
            Ok(m) => m,
            // Unreachable: a context is ready only with a loaded model.
            Err(e) => return Err(*e),
        };
        // The workspace from the caller's pointer: stays valid for a
        // context moved by `memcpy`.
        let ws = self.ctx.cast::<u8>().wrapping_add(WS_OFFSET);
        let ws = if m.is_int8() {
            // SAFETY: `dr_init` checked the memory holds an `Int8Workspace`
            // at WS_OFFSET (aligned, initialised) for an int8 model, and
            // the busy flag is held, so no other call uses the workspace;
            // it lies after the header, disjoint from every other reference.
            PlannerWorkspace::Int8(unsafe { &mut *ws.cast::<Int8Workspace>() })
        } else {
            // SAFETY: as above, a `Workspace` for a float model.
            PlannerWorkspace::Float(unsafe { &mut *ws.cast::<Workspace>() })
        };
        Planner::new(m, ws)
    }

    fn last_speed(&self) -> f32 {
        // SAFETY: a ready context's field, written by `dr_init`; the busy
        // flag makes this call its only user.
        unsafe { ptr::addr_of!((*self.ctx).last_speed).read() }
    }

    fn set_last_speed(&mut self, v: f32) {
        // SAFETY: as `last_speed`.
        unsafe { ptr::addr_of_mut!((*self.ctx).last_speed).write(v) }
    }

    /// The safety rule: after any failed stage (the core's or this
    /// crate's argument checks) no stage returns a plan until a perception
    /// succeeds. It also ends a time-sliced plan in progress.
    fn invalidate(&mut self) -> Result<(), Error> {
        self.set_slice(None);
        self.planner()?.clear();
        Ok(())
    }

    fn slice(&self) -> Option<(PlanState, bool)> {
        // SAFETY: a ready context's field, written by `dr_init`; the busy
        // flag makes this call its only user.
        unsafe { ptr::addr_of!((*self.ctx).slice).read() }
    }

    fn set_slice(&mut self, v: Option<(PlanState, bool)>) {
        // SAFETY: as `slice`.
        unsafe { ptr::addr_of_mut!((*self.ctx).slice).write(v) }
    }

    fn plan_begin(
        &mut self,
        raster: &[u8],
        ego: &EgoStatus,
        opts: &PlanOptions,
    ) -> Result<PlanState, Error> {
        self.planner()?.plan_begin(raster, ego, opts)
    }

    fn plan_step(&mut self, state: &mut PlanState, plan: &mut Plan) -> Result<bool, Error> {
        self.planner()?.plan_step_into(state, plan)
    }

    fn perception(&mut self, raster: &[u8], ego: &EgoStatus) -> Result<(), Error> {
        self.set_slice(None);
        self.planner()?.perception(raster, ego)
    }

    fn proposal(&mut self) -> Result<(), Error> {
        self.set_slice(None);
        self.planner()?.proposal()
    }

    fn refine(&mut self, opts: &PlanOptions) -> Result<Plan, Error> {
        self.set_slice(None);
        self.planner()?.refine(opts)
    }

    fn plan(&mut self, raster: &[u8], ego: &EgoStatus, opts: &PlanOptions) -> Result<Plan, Error> {
        self.set_slice(None);
        self.planner()?.plan(raster, ego, opts)
    }

    /// The safety filter's verdict on `plan` from the perception that made
    /// it (the context's). Called after the plan returned, never inlined,
    /// and the plan by reference: its frame (the detections, the filter's
    /// boxes) never sits on top of the plan's deep stack (the Cortex-M7
    /// stack figures of docs/FFI.md).
    #[inline(never)]
    fn verdict(&mut self, plan: &Plan) -> Result<Verdict, dr_status> {
        let missing = status_of(&Error::StageOrder {
            missing: diffrefiner::Stage::Perception,
        });
        let planner = self.planner().map_err(|e| status_of(&e))?;
        let seg = planner.seg_argmax().ok_or(missing)?;
        let agents = planner.agents().ok_or(missing)?;
        Ok(diffrefiner::safety::filter(plan, seg, &agents))
    }
}

/// The empty workspaces, written in place by `dr_init` (all zero bytes, so
/// the copy compiles to a memset in optimised builds).
const EMPTY_WS: Workspace = Workspace::new();
const EMPTY_WS_INT8: Int8Workspace = Int8Workspace::new();

/// "DRCTXRDY": a context `dr_init` completed.
const MAGIC_READY: u64 = u64::from_le_bytes(*b"DRCTXRDY");
/// "DRCTXBAD": a context whose `dr_init` failed.
const MAGIC_POISONED: u64 = u64::from_le_bytes(*b"DRCTXBAD");

// ------------------------------------------------------------------ errors

fn status_of(e: &Error) -> dr_status {
    match e {
        Error::Format(FormatError::FingerprintMismatch { .. }) => DR_ERR_WEIGHTS_OTHER_CONFIG,
        Error::Format(FormatError::UnsupportedVersion { .. }) => DR_ERR_WEIGHTS_UNSUPPORTED,
        Error::Format(_) => DR_ERR_WEIGHTS_INVALID,
        Error::UnsupportedWeights { .. } => DR_ERR_WEIGHTS_UNSUPPORTED,
        Error::RasterLength { .. } => DR_ERR_RASTER_LENGTH,
        Error::Ego(e) => ego_status_of(*e),
        Error::Steps { .. } => DR_ERR_STEPS,
        Error::StageOrder { .. } => DR_ERR_STAGE_ORDER,
        Error::WrongWorkspace { .. } => DR_ERR_WEIGHTS_UNSUPPORTED,
        Error::OutputOutOfRange { .. } => DR_ERR_NON_FINITE_OUTPUT,
        Error::Slice(_) => DR_ERR_PLAN_STATE,
        Error::Kernel(_) => DR_ERR_INTERNAL,
    }
}

fn ego_status_of(e: TypeError) -> dr_status {
    match e {
        TypeError::NonFinite => DR_ERR_EGO_NON_FINITE,
        TypeError::OutOfRange
        | TypeError::CommandOutOfRange
        | TypeError::ClassOutOfRange
        | TypeError::SignalOutOfRange => DR_ERR_EGO_OUT_OF_RANGE,
    }
}

/// Static NUL-terminated description of a status code ("unknown status"
/// for a code this library does not define). Never NULL.
#[no_mangle]
pub extern "C" fn dr_status_str(status: dr_status) -> *const c_char {
    let s: &'static [u8] = match status {
        DR_OK => b"ok\0",
        DR_ERR_NULL_POINTER => b"a required pointer is NULL\0",
        DR_ERR_MEMORY_TOO_SMALL => b"context memory smaller than dr_context_size()\0",
        DR_ERR_MISALIGNED => b"pointer not aligned for its type\0",
        DR_ERR_WEIGHTS_INVALID => b"weight blob corrupt or incomplete\0",
        DR_ERR_WEIGHTS_OTHER_CONFIG => {
            b"weight blob made for another network configuration (fingerprint)\0"
        }
        DR_ERR_WEIGHTS_UNSUPPORTED => {
            b"weight format version or dtype not supported by this build\0"
        }
        DR_ERR_RASTER_LENGTH => b"raster is not DR_RASTER_LEN bytes\0",
        DR_ERR_EGO_NON_FINITE => b"ego status not finite\0",
        DR_ERR_EGO_OUT_OF_RANGE => b"ego status or command out of range\0",
        DR_ERR_STEPS => b"ddim_steps outside 1..=DR_MAX_STEPS\0",
        DR_ERR_NOT_INITIALISED => b"context not initialised\0",
        DR_ERR_INIT_FAILED => b"context initialisation failed\0",
        DR_ERR_STAGE_ORDER => b"stage called before the stage it reads\0",
        DR_ERR_NON_FINITE_OUTPUT => b"network output not finite or out of range\0",
        DR_ERR_SCENE_INVALID => b"scene blob invalid\0",
        DR_ERR_INTERNAL => b"internal error\0",
        DR_ERR_OVERLAP => b"weights, raster or output overlap the context memory\0",
        DR_ERR_BUSY => b"context in use by another call\0",
        DR_ERR_SAFETY_FILTER => b"safety_filter is neither DR_SAFETY_FILTER_OFF nor _ON\0",
        DR_ERR_PLAN_STATE => b"no time-sliced plan in progress: call dr_plan_begin\0",
        DR_PLAN_PENDING => b"time-sliced plan in progress: call dr_plan_step again\0",
        _ => b"unknown status\0",
    };
    s.as_ptr().cast()
}

// ------------------------------------------------------------------ version

/// Decimal digits of a version component (compile time).
const fn parse_u32(s: &str) -> u32 {
    let b = s.as_bytes();
    let mut v = 0u32;
    let mut i = 0;
    while i < b.len() {
        v = v * 10 + (b[i] - b'0') as u32;
        i += 1;
    }
    v
}

const VERSION: &str = concat!(env!("CARGO_PKG_VERSION"), "\0");
const VERSION_NUM: [u32; 3] = [
    parse_u32(env!("CARGO_PKG_VERSION_MAJOR")),
    parse_u32(env!("CARGO_PKG_VERSION_MINOR")),
    parse_u32(env!("CARGO_PKG_VERSION_PATCH")),
];

/// The library version as a static string ("0.1.0"); each non-NULL pointer
/// receives the numeric major, minor, patch.
///
/// # Safety
/// Each pointer is NULL or valid for writing a `uint32_t`.
#[no_mangle]
pub unsafe extern "C" fn dr_version(
    major: *mut u32,
    minor: *mut u32,
    patch: *mut u32,
) -> *const c_char {
    for (p, v) in [major, minor, patch].into_iter().zip(VERSION_NUM) {
        if !p.is_null() && p.is_aligned() {
            // SAFETY: non-NULL and aligned; the caller promises validity.
            unsafe { p.write(v) };
        }
    }
    VERSION.as_ptr().cast()
}

// ------------------------------------------------------------------ context

/// Bytes of memory `dr_init` needs for one context, whatever the blob
/// (F32, F16 or I8 weights).
#[no_mangle]
pub extern "C" fn dr_context_size() -> usize {
    max(context_bytes(false), context_bytes(true))
}

/// The `len` bytes at `p` as a slice, or `None` when no object can be that
/// long: above `isize::MAX` (`PTRDIFF_MAX`) bytes or wrapping the address
/// space (the precondition of `slice::from_raw_parts`, checked before any
/// slice is made).
///
/// # Safety
/// `p` is non-NULL and, if the length passes, valid for `len` reads for `'a`.
unsafe fn bytes_at<'a>(p: *const u8, len: usize) -> Option<&'a [u8]> {
    if len > isize::MAX as usize || p.addr().checked_add(len).is_none() {
        return None;
    }
    // SAFETY: non-NULL, a possible object size, readable per the contract.
    Some(unsafe { core::slice::from_raw_parts(p, len) })
}

/// Whether the byte ranges `[a, a + a_len)` and `[b, b + b_len)` share a byte.
fn overlaps(a: usize, a_len: usize, b: usize, b_len: usize) -> bool {
    a_len != 0 && b_len != 0 && a < b.saturating_add(b_len) && b < a.saturating_add(a_len)
}

/// Loads `weights` into `*dst` and returns whether the model is on the
/// int8 path.
///
/// # Safety
/// `dst` is valid and aligned for writing a `Result<Model, Error>` (any
/// old bytes: neither type has drop glue, the assignment drops nothing).
#[inline(never)]
unsafe fn load_into(
    dst: *mut Result<Model<'static>, Error>,
    weights: &'static [u8],
) -> Result<bool, dr_status> {
    // `from_bytes` is not inlined (its model-sized slots, one per dtype,
    // stay in its own frame), and its result is assigned to the place
    // `*dst`: the call's return slot is the context memory itself, no
    // model-sized temporary in this frame (`ptr::write` would pass the
    // value through one).
    // SAFETY: per the contract.
    unsafe { *dst = Model::from_bytes(weights) };
    // SAFETY: just written.
    match unsafe { &*dst } {
        Ok(model) => Ok(model.is_int8()),
        Err(e) => Err(status_of(e)),
    }
}

const _: () = assert!(!core::mem::needs_drop::<Result<Model<'static>, Error>>());

/// Bytes of memory `dr_init` needs for a context over this weight blob
/// (smaller than `dr_context_size()` for int8 weights). Validates the blob
/// as `dr_init` does and returns its status; `*size` (required) receives
/// the size on `DR_OK`. Errors in this order: `weights` (NULL; a length
/// above `PTRDIFF_MAX` is `DR_ERR_WEIGHTS_INVALID`), the blob, then `size`
/// (NULL, misaligned).
///
/// Stack (docs/FFI.md "Stack"; as `dr_init`): the thread stack size on
/// Linux, for any blob: x86_64 60 KiB in the release build, 56 KiB (F32,
/// F16) / 64 KiB (I8) in the test profile; aarch64 (release) 64 KiB.
/// Cortex-M7 (thumbv7em, release; bytes below the caller's stack pointer):
/// 29 KiB F32 / 32 KiB I8.
///
/// # Safety
/// `weights` is NULL or valid for `weights_len` bytes of reads; `size` is
/// NULL or valid for writing a `size_t`.
#[no_mangle]
pub unsafe extern "C" fn dr_context_size_for(
    weights: *const u8,
    weights_len: usize,
    size: *mut usize,
) -> dr_status {
    if weights.is_null() {
        return DR_ERR_NULL_POINTER;
    }
    // SAFETY: non-NULL and valid for `weights_len` reads per the contract.
    let Some(bytes) = (unsafe { bytes_at(weights, weights_len) }) else {
        return DR_ERR_WEIGHTS_INVALID;
    };
    let int8 = match Model::from_bytes(bytes) {
        Ok(model) => model.is_int8(),
        Err(e) => return status_of(&e),
    };
    if size.is_null() {
        return DR_ERR_NULL_POINTER;
    }
    if !size.is_aligned() {
        return DR_ERR_MISALIGNED;
    }
    // SAFETY: non-NULL, aligned, writable per the contract.
    unsafe { size.write(context_bytes(int8)) };
    DR_OK
}

/// Alignment (bytes) that memory for a context needs.
#[no_mangle]
pub extern "C" fn dr_context_align() -> usize {
    CONTEXT_ALIGN
}

/// Initialises a context in `mem` (`mem_len` ≥ `dr_context_size()` bytes
/// or `dr_context_size_for(weights)`, aligned to `dr_context_align()`) for
/// the weight blob `weights` (F32, F16 or I8), which is read in place: it
/// must stay valid and unchanged while the context is used, and must not
/// overlap the `mem_len` bytes at `mem` (`DR_ERR_OVERLAP`). On success
/// `*out` = the context (at `mem`); on failure `*out` = NULL, and if `mem`
/// itself was usable the memory is marked so that later calls on it return
/// `DR_ERR_INIT_FAILED`. Initialising a context again is allowed (it
/// forgets the previous model; `DR_ERR_BUSY` while a call runs on it).
///
/// Errors in this order: `mem` (NULL, misaligned, `mem_len` below the
/// context header: `DR_ERR_MEMORY_TOO_SMALL`), `weights` (NULL; a length
/// above `PTRDIFF_MAX` is `DR_ERR_WEIGHTS_INVALID`), `DR_ERR_OVERLAP`,
/// `DR_ERR_BUSY`, the blob (`DR_ERR_WEIGHTS_*`), `mem_len` below the blob's
/// need, then `out` (NULL, misaligned; `*out` is set to NULL first whenever
/// `out` is usable).
///
/// Stack (docs/FFI.md "Stack"): on Linux the thread stack size
/// (`pthread_attr_setstacksize`) it runs on, for any blob: x86_64 60 KiB in
/// the release build, 56 KiB (F32, F16) / 60 KiB (I8) in the test profile
/// (checked by ffi/tests/hostile.rs and scripts/test-ffi-misuse.sh);
/// aarch64 (release) 64 KiB (scripts/test-ffi-misuse.sh, under
/// qemu-aarch64). Cortex-M7 (thumbv7em, release): 34 KiB F32 / 37 KiB I8
/// below the caller's stack pointer (painted in the firmware's ffi_stack
/// image, scripts/qemu-cortex-m7.sh).
///
/// # Safety
/// `mem` is NULL or valid for `mem_len` bytes of writes; `weights` is NULL
/// or valid for `weights_len` bytes of reads for the context's lifetime;
/// `out` is NULL or valid for writing a pointer.
#[no_mangle]
pub unsafe extern "C" fn dr_init(
    mem: *mut core::ffi::c_void,
    mem_len: usize,
    weights: *const u8,
    weights_len: usize,
    out: *mut *mut dr_context,
) -> dr_status {
    let out_status = if out.is_null() {
        DR_ERR_NULL_POINTER
    } else if !out.is_aligned() {
        DR_ERR_MISALIGNED
    } else {
        // SAFETY: `out` is non-NULL, aligned, and valid per the contract.
        unsafe { out.write(ptr::null_mut()) };
        DR_OK
    };
    // SAFETY: the contract is this function's.
    let status = unsafe { init_in(mem, mem_len, weights, weights_len, out_status) };
    if status == DR_OK {
        // SAFETY: usable (`out_status` is DR_OK).
        unsafe { out.write(mem.cast()) };
    }
    status
}

/// `dr_init` but the output pointer; `out_status` is its check's result.
///
/// # Safety
/// As `dr_init`.
unsafe fn init_in(
    mem: *mut core::ffi::c_void,
    mem_len: usize,
    weights: *const u8,
    weights_len: usize,
    out_status: dr_status,
) -> dr_status {
    if mem.is_null() {
        return DR_ERR_NULL_POINTER;
    }
    if !mem.addr().is_multiple_of(CONTEXT_ALIGN) {
        return DR_ERR_MISALIGNED;
    }
    if mem_len < size_of::<dr_context>() {
        return DR_ERR_MEMORY_TOO_SMALL;
    }
    let ctx = mem.cast::<dr_context>();
    let weights_status = if weights.is_null() {
        DR_ERR_NULL_POINTER
    } else if weights_len > isize::MAX as usize || weights.addr().checked_add(weights_len).is_none()
    {
        DR_ERR_WEIGHTS_INVALID
    } else {
        DR_OK
    };
    // Weights inside the context memory would be overwritten by the
    // workspace (and the model's views with them): refuse before writing.
    if weights_status == DR_OK && overlaps(weights.addr(), weights_len, mem.addr(), mem_len) {
        return DR_ERR_OVERLAP;
    }
    // SAFETY: aligned and valid for size_of::<dr_context>() bytes; a
    // volatile read because the memory may never have been written by Rust.
    let magic = unsafe { ptr::addr_of!((*ctx).magic).read_volatile() };
    if magic == MAGIC_READY {
        // Re-initialising: not while a call runs on the context. The flag
        // stays set until the end (rewritten below).
        // SAFETY: a ready context.
        if let Err(s) = unsafe { acquire(ctx) } {
            return s;
        }
    }
    // From here on `mem` holds a context: mark it poisoned until the end.
    // SAFETY: `ctx` is aligned and valid for size_of::<dr_context>() bytes.
    unsafe { ptr::addr_of_mut!((*ctx).magic).write_volatile(MAGIC_POISONED) };
    if weights_status != DR_OK {
        return weights_status;
    }
    // SAFETY: `weights` is non-NULL, of a possible length (checked) and
    // valid for `weights_len` reads for the context's lifetime (the caller's
    // contract, documented above).
    let Some(bytes) = (unsafe { bytes_at(weights, weights_len) }) else {
        return DR_ERR_WEIGHTS_INVALID;
    };
    // SAFETY: the model field lies inside the checked memory, aligned.
    let int8 = match unsafe { load_into(ptr::addr_of_mut!((*ctx).model), bytes) } {
        Ok(int8) => int8,
        Err(s) => return s,
    };
    if mem_len < context_bytes(int8) {
        return DR_ERR_MEMORY_TOO_SMALL;
    }
    if out_status != DR_OK {
        return out_status;
    }
    // SAFETY: `mem` is valid for `context_bytes(int8)` ≥ WS_OFFSET + the
    // workspace's size (checked above), aligned to CONTEXT_ALIGN, so `ws`
    // is aligned for either workspace. Each field is written in place (the
    // workspaces' all-zero constants compile to a memset: no stack
    // temporary of their size).
    unsafe {
        let ws = mem.cast::<u8>().add(WS_OFFSET);
        if int8 {
            ws.cast::<Int8Workspace>().write(EMPTY_WS_INT8);
        } else {
            ws.cast::<Workspace>().write(EMPTY_WS);
        }
        ptr::addr_of_mut!((*ctx).last_speed).write(f32::NAN);
        ptr::addr_of_mut!((*ctx).slice).write(None);
        ptr::addr_of_mut!((*ctx).busy).write(AtomicU32::new(0));
        ptr::addr_of_mut!((*ctx).magic).write_volatile(MAGIC_READY);
    }
    DR_OK
}

/// Marks a context released: later calls on it return
/// `DR_ERR_NOT_INITIALISED` until `dr_init` runs again. The memory (and the
/// weights) may be freed afterwards. NULL is ignored; `DR_ERR_BUSY` (and
/// nothing done) while a call runs on the context.
///
/// # Safety
/// `ctx` is NULL or a pointer `dr_init` produced.
#[no_mangle]
pub unsafe extern "C" fn dr_release(ctx: *mut dr_context) -> dr_status {
    if ctx.is_null() {
        return DR_OK;
    }
    if !ctx.is_aligned() {
        return DR_ERR_MISALIGNED;
    }
    // SAFETY: a context pointer per the contract.
    let magic = unsafe { ptr::addr_of!((*ctx).magic).read_volatile() };
    if magic == MAGIC_READY {
        // SAFETY: a ready context.
        if let Err(s) = unsafe { acquire(ctx) } {
            return s;
        }
    }
    // SAFETY: a context pointer per the contract. The flag stays set: no
    // call reads it on a released context, `dr_init` rewrites it.
    unsafe { ptr::addr_of_mut!((*ctx).magic).write_volatile(0) };
    DR_OK
}

/// The initialised context behind `ctx`, held for this call, or why it is
/// not one (NULL, misaligned, not initialised, init failed, busy).
///
/// # Safety
/// `ctx` is NULL or valid for `dr_context_size_for` its blob bytes (a ready
/// context) or for a `dr_context` (otherwise).
unsafe fn hold(ctx: *mut dr_context) -> Result<Held, dr_status> {
    if ctx.is_null() {
        return Err(DR_ERR_NULL_POINTER);
    }
    if !ctx.is_aligned() {
        return Err(DR_ERR_MISALIGNED);
    }
    // SAFETY: valid per the contract; a volatile read because the memory may
    // never have been written by Rust (a never-initialised context).
    let magic = unsafe { ptr::addr_of!((*ctx).magic).read_volatile() };
    match magic {
        MAGIC_READY => {
            // SAFETY: MAGIC_READY is only written after the whole context was.
            unsafe { acquire(ctx) }?;
            Ok(Held { ctx })
        }
        MAGIC_POISONED => Err(DR_ERR_INIT_FAILED),
        _ => Err(DR_ERR_NOT_INITIALISED),
    }
}

/// Test hook (Rust only, not in the C header): runs `f` while `ctx` is held
/// as by a running call, so that a test can call the API from inside and see
/// `DR_ERR_BUSY` deterministically.
///
/// # Safety
/// As any call on `ctx`.
#[doc(hidden)]
pub unsafe fn hold_for_test<R>(
    ctx: *mut dr_context,
    f: impl FnOnce() -> R,
) -> Result<R, dr_status> {
    // SAFETY: per the contract.
    let _held = unsafe { hold(ctx) }?;
    Ok(f())
}

impl Held {
    /// Bytes of this context's memory (header + its path's workspace).
    fn bytes(&self) -> usize {
        // SAFETY: as `with_ws!`.
        match unsafe { &*ptr::addr_of!((*self.ctx).model) } {
            Ok(m) => context_bytes(m.is_int8()),
            Err(_) => dr_context_size(),
        }
    }

    /// `DR_ERR_OVERLAP` if `len` bytes at `p` share a byte with this
    /// context's memory.
    fn disjoint(&self, p: usize, len: usize) -> Result<(), dr_status> {
        if overlaps(p, len, self.ctx.addr(), self.bytes()) {
            Err(DR_ERR_OVERLAP)
        } else {
            Ok(())
        }
    }
}

// ------------------------------------------------------------------ inputs

/// The raster slice, checking the pointer and the length first.
///
/// # Safety
/// `raster` is NULL or valid for `raster_len` bytes of reads.
unsafe fn raster_slice<'a>(raster: *const u8, raster_len: usize) -> Result<&'a [u8], dr_status> {
    if raster.is_null() {
        return Err(DR_ERR_NULL_POINTER);
    }
    if raster_len != RASTER_LEN {
        return Err(DR_ERR_RASTER_LENGTH);
    }
    // SAFETY: non-NULL, `raster_len` (a possible length) readable bytes per
    // the contract.
    unsafe { bytes_at(raster, raster_len) }.ok_or(DR_ERR_RASTER_LENGTH)
}

/// Reads the C ego status (NULL and alignment checked).
///
/// # Safety
/// `ego` is NULL or valid for reading a `dr_ego_status`.
unsafe fn read_ego(ego: *const dr_ego_status) -> Result<dr_ego_status, dr_status> {
    if ego.is_null() {
        return Err(DR_ERR_NULL_POINTER);
    }
    if !ego.is_aligned() {
        return Err(DR_ERR_MISALIGNED);
    }
    // SAFETY: non-NULL, aligned, readable per the contract; every bit
    // pattern is a valid dr_ego_status.
    Ok(unsafe { ego.read() })
}

fn ego_of(e: &dr_ego_status) -> Result<EgoStatus, dr_status> {
    let command = Command::from_index(e.command as usize).map_err(ego_status_of)?;
    let state = SignalState::from_index(e.signal_state as usize).map_err(ego_status_of)?;
    let ego = EgoStatus {
        velocity: e.velocity,
        acceleration: e.acceleration,
        command,
        signal: Signal {
            state,
            stop_distance_m: e.stop_distance_m,
        },
    };
    ego.validate().map_err(ego_status_of)?;
    Ok(ego)
}

/// Plan options and whether the safety filter is on (NULL = defaults: one
/// DDIM step, no filter), `ddim_steps` and `safety_filter` checked.
///
/// # Safety
/// `opts` is NULL or valid for reading a `dr_plan_options`.
unsafe fn read_opts(opts: *const dr_plan_options) -> Result<(PlanOptions, bool), dr_status> {
    if opts.is_null() {
        return Ok((PlanOptions::default(), false));
    }
    if !opts.is_aligned() {
        return Err(DR_ERR_MISALIGNED);
    }
    // SAFETY: non-NULL, aligned, readable per the contract.
    let o = unsafe { opts.read() };
    if !(1..=DR_MAX_STEPS).contains(&o.ddim_steps) {
        return Err(DR_ERR_STEPS);
    }
    let filter = match o.safety_filter {
        DR_SAFETY_FILTER_OFF => false,
        DR_SAFETY_FILTER_ON => true,
        _ => return Err(DR_ERR_SAFETY_FILTER),
    };
    let opts = PlanOptions {
        ddim_steps: o.ddim_steps as usize,
    };
    Ok((opts, filter))
}

/// With `filter` on and a plan in `r`: the safety filter's verdict into
/// `verdict` (its error, unreachable after a plan, into `r`).
fn filtered(
    h: &mut Held,
    r: &mut Result<Plan, dr_status>,
    filter: bool,
    verdict: &mut Option<Verdict>,
) {
    if let (true, Ok(p)) = (filter, &*r) {
        match h.verdict(p) {
            Ok(v) => *verdict = Some(v),
            Err(s) => *r = Err(s),
        }
    }
}

/// `out`'s own check: NULL, misaligned.
fn out_status(out: *mut dr_plan_output) -> Result<(), dr_status> {
    if out.is_null() {
        Err(DR_ERR_NULL_POINTER)
    } else if !out.is_aligned() {
        Err(DR_ERR_MISALIGNED)
    } else {
        Ok(())
    }
}

/// The fallback's speed and flags for an ego status that may be invalid:
/// a valid status gives its forward speed; otherwise a finite forward
/// velocity is used as is (the fallback clamps it to [0, 40] m/s), else 0 —
/// both flagged `DR_FLAG_SPEED_ASSUMED`.
fn fallback_speed(ego: Option<&dr_ego_status>) -> (f32, u32) {
    match ego {
        Some(e) if ego_of(e).is_ok() => (e.velocity[0], 0),
        Some(e) if e.velocity[0].is_finite() => (e.velocity[0], DR_FLAG_SPEED_ASSUMED),
        _ => (0.0, DR_FLAG_SPEED_ASSUMED),
    }
}

// ------------------------------------------------------------------ outputs

fn poses_of(t: &Trajectory) -> [dr_pose; DR_TRAJ_POSES] {
    let mut out = [dr_pose::default(); DR_TRAJ_POSES];
    for (o, p) in out.iter_mut().zip(t.poses.iter()) {
        *o = dr_pose {
            x: p.x,
            y: p.y,
            heading: p.heading,
        };
    }
    out
}

/// Writes a successful plan into `out` field by field (no output-sized
/// temporary on the stack), or returns `DR_ERR_NON_FINITE_OUTPUT` without
/// writing when the selected trajectory or any score is not finite.
///
/// # Safety
/// `out` is non-NULL, aligned and valid for writing a `dr_plan_output`.
unsafe fn write_plan(
    out: *mut dr_plan_output,
    p: &Plan,
    verdict: Option<&Verdict>,
    speed: (f32, u32),
) -> Result<(), dr_status> {
    if !p.trajectory().is_finite() || !p.scores.iter().all(|s| s.is_finite()) {
        return Err(DR_ERR_NON_FINITE_OUTPUT);
    }
    // The candidate to follow: no copy of the plan (its 2 KiB count on a
    // microcontroller's stack).
    let (mut flags, mut rejected, mut selected) = (0, 0, p.selected);
    if let Some(v) = verdict {
        rejected = v.rejected.any();
        match v.choice {
            Choice::Candidate(i) => {
                if v.changed(p) {
                    flags |= DR_FLAG_SAFETY_RESELECTED;
                }
                selected = i;
            }
            Choice::Brake => {
                // SAFETY: per the contract.
                unsafe {
                    write_fallback(out, DR_OK, speed);
                    ptr::addr_of_mut!((*out).flags).write(DR_FLAG_FALLBACK | DR_FLAG_SAFETY_BRAKE);
                    ptr::addr_of_mut!((*out).safety_rejected).write(rejected);
                }
                return Ok(());
            }
        }
    }
    if !p.candidates.get(selected).is_some_and(|t| t.is_finite()) {
        return Err(DR_ERR_NON_FINITE_OUTPUT);
    }
    // SAFETY: per the contract; each field in place.
    unsafe {
        let c = ptr::addr_of_mut!((*out).candidates).cast::<[dr_pose; DR_TRAJ_POSES]>();
        for (i, t) in p.candidates.iter().enumerate().take(DR_NUM_CANDIDATES) {
            c.add(i).write(poses_of(t));
        }
        ptr::addr_of_mut!((*out).scores).write(p.scores);
        ptr::addr_of_mut!((*out).selected).write(selected as u32);
        ptr::addr_of_mut!((*out).steps).write(p.steps as u32);
        ptr::addr_of_mut!((*out).flags).write(flags);
        ptr::addr_of_mut!((*out).safety_rejected).write(rejected);
        ptr::addr_of_mut!((*out).status).write(DR_OK);
    }
    Ok(())
}

/// Writes the fallback into `out`: every candidate brakes to a stop along
/// +x from `speed` (`diffrefiner::fallback::braking_trajectory`).
///
/// # Safety
/// As [`write_plan`].
unsafe fn write_fallback(out: *mut dr_plan_output, status: dr_status, speed: (f32, u32)) {
    let poses = poses_of(&braking_trajectory(speed.0));
    // SAFETY: per the contract; each field in place.
    unsafe {
        let c = ptr::addr_of_mut!((*out).candidates).cast::<[dr_pose; DR_TRAJ_POSES]>();
        for i in 0..DR_NUM_CANDIDATES {
            c.add(i).write(poses);
        }
        ptr::addr_of_mut!((*out).scores).write([0.0; DR_NUM_CANDIDATES]);
        ptr::addr_of_mut!((*out).selected).write(0);
        ptr::addr_of_mut!((*out).steps).write(0);
        ptr::addr_of_mut!((*out).flags).write(DR_FLAG_FALLBACK | speed.1);
        ptr::addr_of_mut!((*out).safety_rejected).write(0);
        ptr::addr_of_mut!((*out).status).write(status);
    }
}

/// Writes the plan or, on an error, the fallback into `out` when it is
/// usable (`out_ok`), and returns the status: the first error (the
/// context's, an input's, `out`'s own), else the plan's output guard's.
///
/// # Safety
/// `out` is NULL or valid for writing a `dr_plan_output`; `out_ok` is
/// `Ok` only if it is non-NULL, aligned and disjoint from the context.
unsafe fn finish(
    out: *mut dr_plan_output,
    out_ok: Result<(), dr_status>,
    result: Result<Plan, dr_status>,
    verdict: Option<Verdict>,
    speed: (f32, u32),
) -> dr_status {
    let status = match (&result, out_ok) {
        (&Err(s), _) | (Ok(_), Err(s)) => s,
        (Ok(p), Ok(())) => {
            // SAFETY: usable per the contract.
            match unsafe { write_plan(out, p, verdict.as_ref(), speed) } {
                Ok(()) => return DR_OK,
                Err(s) => s,
            }
        }
    };
    if out_ok.is_ok() {
        // SAFETY: usable per the contract.
        unsafe { write_fallback(out, status, speed) };
    }
    status
}

// ------------------------------------------------------------------ planning

/// Plans one scene: perception → proposals → `opts->ddim_steps` refiner
/// steps (`opts` NULL = 1 step). `raster`: `DR_RASTER_LEN` bytes
/// (channel-major `[2][128][128]`); `ego`: the ego status. Returns the status;
/// `*out` (required) receives the plan, or on any error the braking
/// fallback with `DR_FLAG_FALLBACK` (then the returned status is the error).
///
/// Errors in this order (the first one found is returned, and written to
/// `*out` with the fallback whenever `out` is usable): the context (NULL,
/// misaligned, not initialised, init failed, `DR_ERR_BUSY`), `raster`
/// (NULL, length, `DR_ERR_OVERLAP` with the context memory), `ego` (NULL,
/// misaligned, non-finite, out of range), `opts` (misaligned, steps), `out`
/// (NULL, misaligned, overlapping the context memory), then the network's
/// (`DR_ERR_NON_FINITE_OUTPUT`). Any error invalidates the context's stage
/// outputs (`dr_refine` then fails until a `dr_perception` succeeds).
///
/// Stack (docs/FFI.md "Stack"; 5 steps): the thread stack size on Linux:
/// x86_64 F32 / F16 20 KiB, I8 40 KiB in the release build, 28 / 44 KiB in
/// the test profile (the int8 path's x86_64 SIMD kernels keep work arrays on
/// the stack); aarch64 (release) F32 / F16 24 KiB, I8 32 KiB. Cortex-M7
/// (thumbv7em, release; bytes below the caller's stack pointer): F32 16 KiB,
/// I8 22 KiB.
///
/// # Safety
/// `ctx` is NULL or a context; each other pointer is NULL or valid for its
/// type (`raster` for `raster_len` bytes). One call at a time per context
/// (a concurrent one gets `DR_ERR_BUSY`).
#[no_mangle]
pub unsafe extern "C" fn dr_plan(
    ctx: *mut dr_context,
    raster: *const u8,
    raster_len: usize,
    ego: *const dr_ego_status,
    opts: *const dr_plan_options,
    out: *mut dr_plan_output,
) -> dr_status {
    // SAFETY: each helper's contract is this function's.
    let ego_c = unsafe { read_ego(ego) };
    let speed = fallback_speed(ego_c.as_ref().ok());
    let mut out_ok = out_status(out);
    let mut verdict = None;
    let result = unsafe { hold(ctx) }.and_then(|mut h| {
        out_ok = out_ok.and_then(|()| h.disjoint(out.addr(), size_of::<dr_plan_output>()));
        let mut filter = false;
        let mut r = (|| {
            let raster = unsafe { raster_slice(raster, raster_len) }?;
            h.disjoint(raster.as_ptr().addr(), raster.len())?;
            let ego = ego_of(&ego_c?)?;
            h.set_last_speed(ego.velocity[0]);
            let (opts, on) = unsafe { read_opts(opts) }?;
            filter = on;
            out_ok?;
            h.plan(raster, &ego, &opts).map_err(|e| status_of(&e))
        })();
        // The plan borrowed where it lies: each move of a plan is 2 KiB
        // more on a microcontroller's stack.
        filtered(&mut h, &mut r, filter, &mut verdict);
        if r.is_err() {
            let _ = h.invalidate();
        }
        r
    });
    // SAFETY: `out` per the contract, `out_ok` checked.
    unsafe { finish(out, out_ok, result, verdict, speed) }
}

/// Stage 1: perception of `raster` and `ego` (outputs kept in the context).
/// Errors in this order: the context, `raster`, `ego` (as `dr_plan`); any
/// error invalidates the context's stage outputs.
///
/// Stack (docs/FFI.md "Stack"): the thread stack size on Linux: x86_64
/// F32 / F16 16 KiB, I8 32 KiB (release and test profile); aarch64
/// (release) F32 / F16 16 KiB, I8 28 KiB. Cortex-M7 (thumbv7em, release;
/// bytes below the caller's stack pointer): F32 5 KiB, I8 11 KiB.
///
/// # Safety
/// As `dr_plan`.
#[no_mangle]
pub unsafe extern "C" fn dr_perception(
    ctx: *mut dr_context,
    raster: *const u8,
    raster_len: usize,
    ego: *const dr_ego_status,
) -> dr_status {
    // SAFETY: each helper's contract is this function's.
    let result = unsafe { hold(ctx) }.and_then(|mut h| {
        let r = (|| {
            let raster = unsafe { raster_slice(raster, raster_len) }?;
            h.disjoint(raster.as_ptr().addr(), raster.len())?;
            let ego = ego_of(&unsafe { read_ego(ego) }?)?;
            h.set_last_speed(ego.velocity[0]);
            h.perception(raster, &ego).map_err(|e| status_of(&e))
        })();
        if r.is_err() {
            let _ = h.invalidate();
        }
        r
    });
    match result {
        Ok(()) => DR_OK,
        Err(s) => s,
    }
}

/// Stage 2: the proposal decoder on the context's perception outputs
/// (`DR_ERR_STAGE_ORDER` before a successful `dr_perception`, or after any
/// failed call since). Errors: the context, then the stage's.
///
/// Stack (docs/FFI.md "Stack"): the thread stack size on Linux: x86_64
/// F32 / F16 16 KiB, I8 28 KiB (release and test profile); aarch64
/// (release) F32 / F16 16 KiB, I8 20 KiB. Cortex-M7 (thumbv7em, release;
/// bytes below the caller's stack pointer): F32 3 KiB, I8 10 KiB.
///
/// # Safety
/// `ctx` is NULL or a context; one call at a time (else `DR_ERR_BUSY`).
#[no_mangle]
pub unsafe extern "C" fn dr_proposal(ctx: *mut dr_context) -> dr_status {
    // SAFETY: the contract is this function's.
    match unsafe { hold(ctx) }.and_then(|mut h| h.proposal().map_err(|e| status_of(&e))) {
        Ok(()) => DR_OK,
        Err(s) => s,
    }
}

/// Stage 3: the refiner from the context's proposals (may run repeatedly);
/// output and fallback as `dr_plan`, the fallback's speed being the last
/// ego status given to this context (0 and `DR_FLAG_SPEED_ASSUMED` if none).
/// Errors in this order: the context, `opts`, `out`, then the stage's
/// (`DR_ERR_STAGE_ORDER`) and the network's; the fallback is written
/// whenever `out` is usable.
///
/// Stack (docs/FFI.md "Stack"; 5 steps): the thread stack size on Linux:
/// x86_64 F32 / F16 20 KiB, I8 40 KiB in the release build, 24 / 44 KiB in
/// the test profile; aarch64 (release) F32 / F16 24 KiB, I8 28 KiB.
/// Cortex-M7 (thumbv7em, release; bytes below the caller's stack pointer):
/// F32 11 KiB, I8 16 KiB.
///
/// # Safety
/// As `dr_plan`.
#[no_mangle]
pub unsafe extern "C" fn dr_refine(
    ctx: *mut dr_context,
    opts: *const dr_plan_options,
    out: *mut dr_plan_output,
) -> dr_status {
    let mut speed = (0.0, DR_FLAG_SPEED_ASSUMED);
    let mut out_ok = out_status(out);
    let mut verdict = None;
    // SAFETY: each helper's contract is this function's.
    let result = unsafe { hold(ctx) }.and_then(|mut h| {
        if h.last_speed().is_finite() {
            speed = (h.last_speed(), 0);
        }
        out_ok = out_ok.and_then(|()| h.disjoint(out.addr(), size_of::<dr_plan_output>()));
        let mut filter = false;
        let mut r = unsafe { read_opts(opts) }.and_then(|(opts, on)| {
            filter = on;
            out_ok?;
            h.refine(&opts).map_err(|e| status_of(&e))
        });
        filtered(&mut h, &mut r, filter, &mut verdict);
        if r.is_err() {
            let _ = h.invalidate();
        }
        r
    });
    // SAFETY: `out` per the contract, `out_ok` checked.
    unsafe { finish(out, out_ok, result, verdict, speed) }
}

/// Begins a time-sliced plan of one scene (docs/FFI.md "Time-sliced
/// plan"): the arguments and their errors as `dr_plan`'s (without `out`),
/// checked now; the raster is copied into the context (the caller's may
/// change afterwards). Then call `dr_plan_step` until it stops returning
/// `DR_PLAN_PENDING`; its last step gives `dr_plan`'s output bit for bit
/// (the safety filter of `opts` applied). Any error, and any other
/// planning call on the context before the plan is done, ends it (and, as
/// every error, invalidates the context's stage outputs).
///
/// Stack (docs/FFI.md "Stack"): the thread stack size on Linux: x86_64
/// F32 / F16 16 KiB, I8 16 KiB (release and test profile); aarch64
/// (release) F32 / F16 16 KiB, I8 16 KiB. Cortex-M7 (thumbv7em, release;
/// bytes below the caller's stack pointer): F32 7 KiB, I8 7 KiB.
///
/// # Safety
/// As `dr_plan`.
#[no_mangle]
pub unsafe extern "C" fn dr_plan_begin(
    ctx: *mut dr_context,
    raster: *const u8,
    raster_len: usize,
    ego: *const dr_ego_status,
    opts: *const dr_plan_options,
) -> dr_status {
    // SAFETY: each helper's contract is this function's.
    let result = unsafe { hold(ctx) }.and_then(|mut h| {
        let r = (|| {
            let raster = unsafe { raster_slice(raster, raster_len) }?;
            h.disjoint(raster.as_ptr().addr(), raster.len())?;
            let ego = ego_of(&unsafe { read_ego(ego) }?)?;
            h.set_last_speed(ego.velocity[0]);
            let (opts, on) = unsafe { read_opts(opts) }?;
            let state = h
                .plan_begin(raster, &ego, &opts)
                .map_err(|e| status_of(&e))?;
            h.set_slice(Some((state, on)));
            Ok(())
        })();
        if r.is_err() {
            let _ = h.invalidate();
        }
        r
    });
    match result {
        Ok(()) => DR_OK,
        Err(s) => s,
    }
}

/// One step of the context's time-sliced plan (`dr_plan_begin`): a bounded
/// unit of work (docs/RUNTIME.md "The time-sliced plan": 88 steps with 1
/// DDIM step, + 13 per further DDIM step; on a Cortex-M7 each ≤ 2 M
/// instructions). Returns `DR_PLAN_PENDING` (and leaves `*out` alone)
/// while steps remain; the last returns `DR_OK` with the plan in `*out`
/// (as `dr_plan`, the safety filter of the begin's options applied), or an
/// error with the braking fallback (speed: the begin's ego status).
/// `DR_ERR_PLAN_STATE` without a plan in progress (no begin, the plan
/// done, or ended by an error or another planning call). Errors in this
/// order: the context, `out` (NULL, misaligned, overlapping), the plan
/// state, the network's. Any error ends the plan and invalidates the
/// context's stage outputs.
///
/// Stack (docs/FFI.md "Stack"): the thread stack size on Linux: x86_64
/// F32 / F16 20 KiB, I8 40 KiB in the release build, 28 / 44 KiB in the
/// test profile; aarch64 (release) F32 / F16 24 KiB, I8 32 KiB. Cortex-M7
/// (thumbv7em, release; bytes below the caller's stack pointer): F32 16 KiB,
/// I8 22 KiB.
///
/// # Safety
/// `ctx` is NULL or a context; `out` is NULL or valid for writing a
/// `dr_plan_output`. One call at a time per context (else `DR_ERR_BUSY`).
#[no_mangle]
pub unsafe extern "C" fn dr_plan_step(ctx: *mut dr_context, out: *mut dr_plan_output) -> dr_status {
    let mut speed = (0.0, DR_FLAG_SPEED_ASSUMED);
    let mut out_ok = out_status(out);
    let mut verdict = None;
    let mut pending = false;
    // SAFETY: each helper's contract is this function's.
    let result = unsafe { hold(ctx) }.and_then(|mut h| {
        if h.last_speed().is_finite() {
            speed = (h.last_speed(), 0);
        }
        out_ok = out_ok.and_then(|()| h.disjoint(out.addr(), size_of::<dr_plan_output>()));
        let mut filter = false;
        let mut r = (|| {
            out_ok?;
            let (mut state, on) = h.slice().ok_or(DR_ERR_PLAN_STATE)?;
            filter = on;
            // The refiner's DDIM steps keep their candidates in the
            // workspace between steps; the plan is complete at the last.
            let mut plan = Plan::empty(0);
            let done = h
                .plan_step(&mut state, &mut plan)
                .map_err(|e| status_of(&e))?;
            if done {
                h.set_slice(None);
                Ok(plan)
            } else {
                h.set_slice(Some((state, on)));
                pending = true;
                Err(DR_PLAN_PENDING)
            }
        })();
        if pending {
            return r;
        }
        filtered(&mut h, &mut r, filter, &mut verdict);
        if r.is_err() {
            let _ = h.invalidate();
        }
        r
    });
    if pending {
        return DR_PLAN_PENDING;
    }
    // SAFETY: `out` per the contract, `out_ok` checked.
    unsafe { finish(out, out_ok, result, verdict, speed) }
}

// ------------------------------------------------------------------ scene files

/// Reads a scene input blob (the weight format with tensors `raster` I8
/// `[2,128,128]` and `ego` F32 `[12]` = vx, vy, ax, ay, command one-hot,
/// signal one-hot (red, amber, green), stop distance, as in
/// `weights/demo/*.bin`): `*raster` points into `blob` (`*raster_len` =
/// `DR_RASTER_LEN`), `*ego` receives the ego status. Every output is
/// required; `DR_ERR_SCENE_INVALID` for any problem with the blob (another
/// dtype or shape of either tensor included). Errors in this order: `blob`
/// (NULL; a length above `PTRDIFF_MAX` is `DR_ERR_SCENE_INVALID`), the
/// blob's content, then `raster`, `raster_len`, `ego` (NULL, misaligned).
/// Nothing is written on an error.
///
/// Stack (docs/FFI.md "Stack"): 16 KiB of thread stack on x86_64 and
/// aarch64 Linux (as `dr_version`, `dr_status_str`, `dr_context_size`,
/// `dr_context_align`, `dr_release`); Cortex-M7 8 KiB below the caller's
/// stack pointer (those others: 2 KiB).
///
/// # Safety
/// `blob` is NULL or valid for `blob_len` reads (and stays valid while
/// `*raster` is used); each output is NULL or valid for writing its type.
#[no_mangle]
pub unsafe extern "C" fn dr_scene_from_blob(
    blob: *const u8,
    blob_len: usize,
    raster: *mut *const u8,
    raster_len: *mut usize,
    ego: *mut dr_ego_status,
) -> dr_status {
    if blob.is_null() {
        return DR_ERR_NULL_POINTER;
    }
    // SAFETY: non-NULL, `blob_len` readable bytes per the contract.
    let Some(bytes) = (unsafe { bytes_at(blob, blob_len) }) else {
        return DR_ERR_SCENE_INVALID;
    };
    let Ok((r, e)) = scene(bytes) else {
        return DR_ERR_SCENE_INVALID;
    };
    if raster.is_null() || raster_len.is_null() || ego.is_null() {
        return DR_ERR_NULL_POINTER;
    }
    if !raster.is_aligned() || !raster_len.is_aligned() || !ego.is_aligned() {
        return DR_ERR_MISALIGNED;
    }
    // SAFETY: non-NULL, aligned, writable per the contract.
    unsafe {
        raster.write(r.as_ptr());
        raster_len.write(r.len());
        ego.write(e);
    }
    DR_OK
}

fn scene(bytes: &[u8]) -> Result<(&[u8], dr_ego_status), ()> {
    let blob = Blob::parse(bytes).map_err(|_| ())?;
    let raster = blob.tensor("raster").map_err(|_| ())?;
    // The raster is I8 (the planner's bytes): another dtype of the same
    // shape would give another byte length.
    raster.expect_dtype(DType::I8).map_err(|_| ())?;
    raster
        .shape_check(&[RASTER_CHANNELS, RASTER_H, RASTER_W])
        .map_err(|_| ())?;
    if raster.bytes().len() != RASTER_LEN {
        return Err(());
    }
    let ego = blob.tensor("ego").map_err(|_| ())?;
    ego.expect_dtype(DType::F32).map_err(|_| ())?;
    ego.shape_check(&[diffrefiner::config::EGO_STATUS_LEN])
        .map_err(|_| ())?;
    let mut f = [0.0f32; diffrefiner::config::EGO_STATUS_LEN];
    for (d, v) in f.iter_mut().zip(ego.f32().map_err(|_| ())?.iter()) {
        *d = v;
    }
    let e = EgoStatus::from_features(&f).map_err(|_| ())?;
    Ok((
        raster.bytes(),
        dr_ego_status {
            velocity: e.velocity,
            acceleration: e.acceleration,
            command: e.command.index() as u32,
            signal_state: e.signal.state as u32,
            stop_distance_m: e.signal.stop_distance_m,
        },
    ))
}
