//! # diffrefiner-ffi
//!
//! The C ABI of the diffrefiner runtime (`include/diffrefiner.h` is
//! generated from this file by cbindgen; see `docs/FFI.md`).
//!
//! A context (the loaded model's views into the caller's weight bytes plus
//! the workspace) lives in caller memory of [`dr_context_size`] bytes (any
//! blob; [`dr_context_size_for`] gives one blob's smaller need: the int8
//! path's workspace is a third of the float one's), aligned to
//! [`dr_context_align`]. Nothing is global and nothing is
//! allocated, so contexts on different threads plan concurrently. Every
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
use diffrefiner::config::{
    NUM_ANCHORS, RASTER_CHANNELS, RASTER_H, RASTER_LEN, RASTER_W, TRAJ_POSES,
};
use diffrefiner::fallback::braking_trajectory;
use diffrefiner::format::{Blob, FormatError};
use diffrefiner::{
    Command, EgoStatus, Error, Int8Workspace, Model, Plan, PlanOptions, Trajectory, TypeError,
    Workspace,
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
/// 20 m/s², or a command outside `DR_COMMAND_*`).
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
/// output guard, `Plan::check`; only possible with pathological weights);
/// the output holds the fallback.
pub const DR_ERR_NON_FINITE_OUTPUT: dr_status = 14;
/// A scene input blob (`dr_scene_from_blob`) is invalid.
pub const DR_ERR_SCENE_INVALID: dr_status = 15;
/// An internal shape error (unreachable; reported instead of panicking).
pub const DR_ERR_INTERNAL: dr_status = 16;

// ------------------------------------------------------------------ constants

/// Output flag: the output holds the braking fallback, not a network plan.
pub const DR_FLAG_FALLBACK: u32 = 1;
/// Output flag (with `DR_FLAG_FALLBACK`): the fallback's speed is assumed,
/// not a valid ego status's (see `docs/FFI.md`).
pub const DR_FLAG_SPEED_ASSUMED: u32 = 2;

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

// The header's literals (cbindgen cannot evaluate paths) must equal the core's.
const _: () = assert!(DR_NUM_CANDIDATES == NUM_ANCHORS);
const _: () = assert!(DR_TRAJ_POSES == TRAJ_POSES);
const _: () = assert!(DR_RASTER_LEN == RASTER_LEN);
const _: () = assert!(DR_MAX_STEPS as usize == PlanOptions::MAX_STEPS);
const _: () = assert!(DR_COMMAND_LEFT as usize == Command::Left as usize);
const _: () = assert!(DR_COMMAND_STRAIGHT as usize == Command::Straight as usize);
const _: () = assert!(DR_COMMAND_RIGHT as usize == Command::Right as usize);
const _: () = assert!(DR_COMMAND_UNKNOWN as usize == Command::Unknown as usize);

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
}

/// Plan options.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct dr_plan_options {
    /// DDIM refinement steps, 1..=DR_MAX_STEPS (a NULL options pointer means 1).
    pub ddim_steps: u32,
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
    /// The call's status (also its return value).
    pub status: dr_status,
}

/// Opaque planning context, placed by `dr_init` in caller memory of
/// `dr_context_size()` bytes (or `dr_context_size_for(weights)`) aligned to
/// `dr_context_align()`.
pub struct dr_context {
    magic: u64,
    init_status: dr_status,
    /// Forward speed of the last valid ego status (the fallback's speed for
    /// `dr_refine`), NaN before one was seen.
    last_speed: f32,
    engine: Engine,
}

/// The runtime behind a context: the model's views, and the workspace of
/// its path (`Workspace` for F32 / F16 weights, `Int8Workspace` for I8),
/// which lies in the caller's memory right after the context, at
/// [`WS_OFFSET`]. Plain fields, so that `dr_init` writes each in place (a
/// workspace value would be built on the stack first: 600 KB).
struct Engine {
    model: Model<'static>,
    /// The workspace, derived from the caller's whole memory block (not
    /// from a reference to the context, which covers only its own bytes).
    ws: *mut u8,
}

/// Alignment of either workspace.
const WS_ALIGN: usize = max(align_of::<Workspace>(), align_of::<Int8Workspace>());
/// Offset of the workspace from the start of the context memory.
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

/// Runs `$body` with `$m` = the model and `$w` = its workspace, typed by
/// the model's path.
macro_rules! with_ws {
    ($engine:expr, |$m:ident, $w:ident| $body:expr) => {{
        let e: &mut Engine = $engine;
        let $m = &e.model;
        if $m.is_int8() {
            // SAFETY: `dr_init` checked the memory holds an `Int8Workspace`
            // at `ws` (aligned, initialised) for an int8 model; the context
            // is borrowed mutably, so nothing else uses the workspace.
            let $w = unsafe { &mut *e.ws.cast::<Int8Workspace>() };
            $body
        } else {
            // SAFETY: as above, a `Workspace` for a float model.
            let $w = unsafe { &mut *e.ws.cast::<Workspace>() };
            $body
        }
    }};
}

impl Engine {
    /// The safety rule: after any failed stage (the core's or this
    /// crate's argument checks) no stage returns a plan until a perception
    /// succeeds.
    fn invalidate(&mut self) {
        with_ws!(self, |_m, w| w.invalidate())
    }

    fn perception(&mut self, raster: &[u8], ego: &EgoStatus) -> Result<(), Error> {
        with_ws!(self, |m, w| diffrefiner::perception(m, w, raster, ego))
    }

    fn proposal(&mut self) -> Result<(), Error> {
        with_ws!(self, |m, w| diffrefiner::proposal(m, w))
    }

    fn refine(&mut self, opts: &PlanOptions) -> Result<Plan, Error> {
        with_ws!(self, |m, w| diffrefiner::refine(m, w, opts))
    }

    fn plan(&mut self, raster: &[u8], ego: &EgoStatus, opts: &PlanOptions) -> Result<Plan, Error> {
        with_ws!(self, |m, w| diffrefiner::plan(m, w, raster, ego, opts))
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
        Error::Kernel(_) => DR_ERR_INTERNAL,
    }
}

fn ego_status_of(e: TypeError) -> dr_status {
    match e {
        TypeError::NonFinite => DR_ERR_EGO_NON_FINITE,
        TypeError::OutOfRange | TypeError::CommandOutOfRange | TypeError::ClassOutOfRange => {
            DR_ERR_EGO_OUT_OF_RANGE
        }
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

/// Bytes of memory `dr_init` needs for a context over this weight blob
/// (smaller than `dr_context_size()` for int8 weights). Validates the blob
/// as `dr_init` does and returns its status; `*size` (required) receives
/// the size on `DR_OK`.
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
    if weights.is_null() || size.is_null() {
        return DR_ERR_NULL_POINTER;
    }
    if !size.is_aligned() {
        return DR_ERR_MISALIGNED;
    }
    // SAFETY: non-NULL and valid for `weights_len` reads per the contract.
    let bytes = unsafe { core::slice::from_raw_parts(weights, weights_len) };
    match Model::from_bytes(bytes) {
        Ok(model) => {
            // SAFETY: non-NULL, aligned, writable per the contract.
            unsafe { size.write(context_bytes(model.is_int8())) };
            DR_OK
        }
        Err(e) => status_of(&e),
    }
}

/// Alignment (bytes) that memory for a context needs.
#[no_mangle]
pub extern "C" fn dr_context_align() -> usize {
    CONTEXT_ALIGN
}

/// Initialises a context in `mem` (`mem_len` ≥ `dr_context_size()` bytes
/// or `dr_context_size_for(weights)`, aligned to `dr_context_align()`) for
/// the weight blob `weights` (F32, F16 or I8), which is read in place: it
/// must stay valid and unchanged while the context is used. On success `*out` = the context (at `mem`); on failure `*out` =
/// NULL, and if `mem` itself was usable the memory is marked so that later
/// calls on it return `DR_ERR_INIT_FAILED`. Initialising a context again is
/// allowed (it forgets the previous model).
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
    if out.is_null() {
        return DR_ERR_NULL_POINTER;
    }
    if !out.is_aligned() {
        return DR_ERR_MISALIGNED;
    }
    // SAFETY: `out` is non-NULL, aligned, and valid per the contract.
    unsafe { out.write(ptr::null_mut()) };
    if mem.is_null() {
        return DR_ERR_NULL_POINTER;
    }
    let ctx = mem.cast::<dr_context>();
    if mem_len < size_of::<dr_context>() {
        return DR_ERR_MEMORY_TOO_SMALL;
    }
    if !mem.addr().is_multiple_of(CONTEXT_ALIGN) {
        return DR_ERR_MISALIGNED;
    }
    // From here on `mem` holds a context: mark it poisoned until the end.
    // SAFETY: `ctx` is aligned and valid for size_of::<dr_context>() bytes.
    unsafe {
        ptr::addr_of_mut!((*ctx).magic).write_volatile(MAGIC_POISONED);
    }
    let loaded = if weights.is_null() {
        Err(DR_ERR_NULL_POINTER)
    } else {
        // SAFETY: `weights` is non-NULL and valid for `weights_len` reads for
        // the context's lifetime (the caller's contract, documented above);
        // the model field lies inside the checked memory.
        unsafe {
            load_into(
                ptr::addr_of_mut!((*ctx).engine.model),
                core::slice::from_raw_parts(weights, weights_len),
            )
        }
    };
    let status = match loaded {
        Ok(int8) if mem_len >= context_bytes(int8) => {
            // SAFETY: `mem` is valid for `context_bytes(int8)` ≥ WS_OFFSET +
            // the workspace's size (checked above), aligned to CONTEXT_ALIGN,
            // so `ws` is aligned for either workspace.
            let ws = unsafe { mem.cast::<u8>().add(WS_OFFSET) };
            // SAFETY: every field lies inside the checked memory; each is
            // written in place (the workspaces' all-zero constants compile
            // to a memset: no stack temporary of their size).
            unsafe {
                if int8 {
                    ws.cast::<Int8Workspace>().write(EMPTY_WS_INT8);
                } else {
                    ws.cast::<Workspace>().write(EMPTY_WS);
                }
                ptr::addr_of_mut!((*ctx).engine.ws).write(ws);
                ptr::addr_of_mut!((*ctx).last_speed).write(f32::NAN);
            }
            DR_OK
        }
        Ok(_) => DR_ERR_MEMORY_TOO_SMALL,
        Err(status) => status,
    };
    // SAFETY: as above. On failure the engine is never read (the magic
    // stays MAGIC_POISONED).
    unsafe {
        ptr::addr_of_mut!((*ctx).init_status).write(status);
        if status == DR_OK {
            ptr::addr_of_mut!((*ctx).magic).write_volatile(MAGIC_READY);
            out.write(ctx);
        }
    }
    status
}

/// Loads `weights` straight into `*dst` and returns whether the model is
/// on the int8 path.
///
/// # Safety
/// `dst` is valid for writing a `Model` (the old value is not dropped).
unsafe fn load_into(dst: *mut Model<'static>, weights: &'static [u8]) -> Result<bool, dr_status> {
    // Called through an opaque pointer: inlined here, `from_bytes` brings
    // its model-sized stack slots (one per dtype) into this frame, and
    // `dr_init` must run on a 64 KiB thread (ffi/tests/api.rs).
    let from_bytes: fn(&'static [u8]) -> Result<Model<'static>, Error> = Model::from_bytes;
    // Matched, not mapped: `map_err` would make a second model-sized slot.
    match core::hint::black_box(from_bytes)(weights) {
        Ok(model) => {
            let int8 = model.is_int8();
            // SAFETY: per the contract.
            unsafe { dst.write(model) };
            Ok(int8)
        }
        Err(e) => Err(status_of(&e)),
    }
}

/// Marks a context released: later calls on it return
/// `DR_ERR_NOT_INITIALISED` until `dr_init` runs again. The memory (and the
/// weights) may be freed afterwards. NULL is ignored.
///
/// # Safety
/// `ctx` is NULL or a pointer `dr_init` produced, not used concurrently.
#[no_mangle]
pub unsafe extern "C" fn dr_release(ctx: *mut dr_context) -> dr_status {
    if ctx.is_null() {
        return DR_OK;
    }
    if !ctx.is_aligned() {
        return DR_ERR_MISALIGNED;
    }
    // SAFETY: a context pointer per the contract.
    unsafe { ptr::addr_of_mut!((*ctx).magic).write_volatile(0) };
    DR_OK
}

/// The initialised context behind `ctx`, or why it is not one.
///
/// # Safety
/// `ctx` is NULL or valid for `dr_context_size()` bytes, not used concurrently.
unsafe fn context<'a>(ctx: *mut dr_context) -> Result<&'a mut dr_context, dr_status> {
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
        // SAFETY: MAGIC_READY is only written after the whole context was.
        MAGIC_READY => Ok(unsafe { &mut *ctx }),
        MAGIC_POISONED => Err(DR_ERR_INIT_FAILED),
        _ => Err(DR_ERR_NOT_INITIALISED),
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
    // SAFETY: non-NULL, `raster_len` readable bytes per the contract.
    Ok(unsafe { core::slice::from_raw_parts(raster, raster_len) })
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
    let ego = EgoStatus {
        velocity: e.velocity,
        acceleration: e.acceleration,
        command,
    };
    ego.validate().map_err(ego_status_of)?;
    Ok(ego)
}

/// Plan options (NULL = defaults: one DDIM step).
///
/// # Safety
/// `opts` is NULL or valid for reading a `dr_plan_options`.
unsafe fn read_opts(opts: *const dr_plan_options) -> Result<PlanOptions, dr_status> {
    if opts.is_null() {
        return Ok(PlanOptions::default());
    }
    if !opts.is_aligned() {
        return Err(DR_ERR_MISALIGNED);
    }
    // SAFETY: non-NULL, aligned, readable per the contract.
    let o = unsafe { opts.read() };
    Ok(PlanOptions {
        ddim_steps: o.ddim_steps as usize,
    })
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

/// The output of a successful plan, or `DR_ERR_NON_FINITE_OUTPUT` when the
/// selected trajectory or any score is not finite.
fn output_of(p: &Plan) -> Result<dr_plan_output, dr_status> {
    if !p.trajectory().is_finite() || !p.scores.iter().all(|s| s.is_finite()) {
        return Err(DR_ERR_NON_FINITE_OUTPUT);
    }
    let mut out = dr_plan_output {
        candidates: [[dr_pose::default(); DR_TRAJ_POSES]; DR_NUM_CANDIDATES],
        scores: p.scores,
        selected: p.selected as u32,
        steps: p.steps as u32,
        flags: 0,
        status: DR_OK,
    };
    for (o, t) in out.candidates.iter_mut().zip(p.candidates.iter()) {
        *o = poses_of(t);
    }
    Ok(out)
}

/// The fallback output: every candidate brakes to a stop along +x from
/// `speed` (`diffrefiner::fallback::braking_trajectory`).
fn fallback_output(status: dr_status, speed: f32, extra_flags: u32) -> dr_plan_output {
    let poses = poses_of(&braking_trajectory(speed));
    dr_plan_output {
        candidates: [poses; DR_NUM_CANDIDATES],
        scores: [0.0; DR_NUM_CANDIDATES],
        selected: 0,
        steps: 0,
        flags: DR_FLAG_FALLBACK | extra_flags,
        status,
    }
}

/// Writes the plan or, on an error, the fallback into `out` (when usable)
/// and returns the status.
///
/// # Safety
/// `out` is NULL or valid for writing a `dr_plan_output`.
unsafe fn finish(
    out: *mut dr_plan_output,
    result: Result<Plan, dr_status>,
    speed: (f32, u32),
) -> dr_status {
    let o = match result.and_then(|p| output_of(&p)) {
        Ok(o) => o,
        Err(status) => fallback_output(status, speed.0, speed.1),
    };
    if out.is_null() {
        return if o.status == DR_OK {
            DR_ERR_NULL_POINTER
        } else {
            o.status
        };
    }
    if !out.is_aligned() {
        return DR_ERR_MISALIGNED;
    }
    // SAFETY: non-NULL, aligned, writable per the contract.
    unsafe { out.write(o) };
    o.status
}

// ------------------------------------------------------------------ planning

/// Plans one scene: perception → proposals → `opts->ddim_steps` refiner
/// steps (`opts` NULL = 1 step). `raster`: `DR_RASTER_LEN` bytes
/// (channel-major `[2][128][128]`); `ego`: the ego status. Returns the status;
/// `*out` (required) receives the plan, or on any error the braking
/// fallback with `DR_FLAG_FALLBACK` (then the returned status is the error;
/// a NULL `out` is `DR_ERR_NULL_POINTER` unless another error came first).
///
/// # Safety
/// `ctx` is NULL or a context (not used concurrently by another thread);
/// each other pointer is NULL or valid for its type (`raster` for
/// `raster_len` bytes).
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
    let result = unsafe { context(ctx) }.and_then(|c| {
        let r = (|| {
            let raster = unsafe { raster_slice(raster, raster_len) }?;
            let ego = ego_of(&ego_c?)?;
            let opts = unsafe { read_opts(opts) }?;
            c.last_speed = ego.velocity[0];
            c.engine
                .plan(raster, &ego, &opts)
                .map_err(|e| status_of(&e))
        })();
        if r.is_err() {
            c.engine.invalidate();
        }
        r
    });
    // SAFETY: `out` per the contract.
    unsafe { finish(out, result, speed) }
}

/// Stage 1: perception of `raster` and `ego` (outputs kept in the context).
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
    let result = unsafe { context(ctx) }.and_then(|c| {
        let r = (|| {
            let raster = unsafe { raster_slice(raster, raster_len) }?;
            let ego = ego_of(&unsafe { read_ego(ego) }?)?;
            c.last_speed = ego.velocity[0];
            c.engine.perception(raster, &ego).map_err(|e| status_of(&e))
        })();
        if r.is_err() {
            c.engine.invalidate();
        }
        r
    });
    match result {
        Ok(()) => DR_OK,
        Err(s) => s,
    }
}

/// Stage 2: the proposal decoder on the context's perception outputs
/// (`DR_ERR_STAGE_ORDER` before a successful `dr_perception`).
///
/// # Safety
/// `ctx` is NULL or a context, not used concurrently.
#[no_mangle]
pub unsafe extern "C" fn dr_proposal(ctx: *mut dr_context) -> dr_status {
    // SAFETY: the contract is this function's.
    match unsafe { context(ctx) }.and_then(|c| c.engine.proposal().map_err(|e| status_of(&e))) {
        Ok(()) => DR_OK,
        Err(s) => s,
    }
}

/// Stage 3: the refiner from the context's proposals (may run repeatedly);
/// output and fallback as `dr_plan`, the fallback's speed being the last
/// ego status given to this context (0 and `DR_FLAG_SPEED_ASSUMED` if none).
///
/// # Safety
/// As `dr_plan`.
#[no_mangle]
pub unsafe extern "C" fn dr_refine(
    ctx: *mut dr_context,
    opts: *const dr_plan_options,
    out: *mut dr_plan_output,
) -> dr_status {
    // SAFETY: each helper's contract is this function's.
    let c = unsafe { context(ctx) };
    let speed = match &c {
        Ok(c) if c.last_speed.is_finite() => (c.last_speed, 0),
        _ => (0.0, DR_FLAG_SPEED_ASSUMED),
    };
    let result = c.and_then(|c| {
        let r = unsafe { read_opts(opts) }
            .and_then(|opts| c.engine.refine(&opts).map_err(|e| status_of(&e)));
        if r.is_err() {
            c.engine.invalidate();
        }
        r
    });
    // SAFETY: `out` per the contract.
    unsafe { finish(out, result, speed) }
}

// ------------------------------------------------------------------ scene files

/// Reads a scene input blob (the weight format with tensors `raster` I8
/// `[2,128,128]` and `ego` F32 `[8]` = vx, vy, ax, ay, command one-hot, as in
/// `weights/demo/*.bin`): `*raster` points into `blob` (`*raster_len` =
/// `DR_RASTER_LEN`), `*ego` receives the ego status. Every output is
/// required; `DR_ERR_SCENE_INVALID` for any problem with the blob.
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
    if blob.is_null() || raster.is_null() || raster_len.is_null() || ego.is_null() {
        return DR_ERR_NULL_POINTER;
    }
    if !raster.is_aligned() || !raster_len.is_aligned() || !ego.is_aligned() {
        return DR_ERR_MISALIGNED;
    }
    // SAFETY: non-NULL, `blob_len` readable bytes per the contract.
    let bytes = unsafe { core::slice::from_raw_parts(blob, blob_len) };
    match scene(bytes) {
        Ok((r, e)) => {
            // SAFETY: non-NULL, aligned, writable per the contract.
            unsafe {
                raster.write(r.as_ptr());
                raster_len.write(r.len());
                ego.write(e);
            }
            DR_OK
        }
        Err(()) => DR_ERR_SCENE_INVALID,
    }
}

fn scene(bytes: &[u8]) -> Result<(&[u8], dr_ego_status), ()> {
    let blob = Blob::parse(bytes).map_err(|_| ())?;
    let raster = blob.tensor("raster").map_err(|_| ())?;
    raster
        .shape_check(&[RASTER_CHANNELS, RASTER_H, RASTER_W])
        .map_err(|_| ())?;
    let ego = blob.tensor("ego").map_err(|_| ())?;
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
        },
    ))
}
