//! The C ABI's stack on Cortex-M7 (docs/FFI.md "Stack"): calls every
//! `extern "C"` entry point (`diffrefiner-capi`, the code `diffrefiner-ffi`'s
//! staticlib exports) as a C caller on the device would (the int8 and the
//! f32 weight blob in flash, the context in `.bss`),
//! each on a freshly painted stack (the firmware's `stack` module), and
//! prints one line per call on stdout:
//!
//! `ffi_stack entry=<dr_name> weights=<int8|f32|-> bytes=<n> documented=<n>`
//!
//! `bytes` is the peak stack the call used below its caller's stack pointer
//! (the entry point's frames and its callees'; no interrupt is enabled
//! here). Exits QEMU with status 1 if a call does not return `DR_OK` or
//! needs more than its figure in [`CASES`] (= include/diffrefiner.h) or, for
//! figures of 8 KiB and more, at most half of it (a stale figure), else 0.
//! Run by `scripts/qemu-cortex-m7.sh` after the scenes. The panic handler is
//! the C ABI crate's bare-metal one (a spin: the script's timeout reports
//! it), not panic-semihosting's: a binary has one, and the ffi staticlib
//! needs the C ABI crate's own.
#![no_std]
#![no_main]

#[path = "../../../demo/mod.rs"]
mod demo;
#[path = "../exit.rs"]
mod exit;
#[path = "../stack.rs"]
mod stack;

use core::ffi::c_void;
use core::ptr::{null, null_mut};
use cortex_m_rt::{entry, exception, ExceptionFrame};
use cortex_m_semihosting::{heprintln, hprintln};
use diffrefiner_capi::{
    dr_context, dr_context_align, dr_context_size, dr_context_size_for, dr_ego_status, dr_init,
    dr_perception, dr_plan, dr_plan_begin, dr_plan_options, dr_plan_output, dr_plan_step, dr_pose,
    dr_proposal, dr_refine, dr_release, dr_scene_from_blob, dr_status, dr_status_str, dr_version,
    DR_ERR_INTERNAL, DR_NUM_CANDIDATES, DR_OK, DR_PLAN_PENDING, DR_TRAJ_POSES,
};
use static_cell::ConstStaticCell;

/// The entry points measured (as ffi/tests/c/misuse.c's `--stack` cases).
#[derive(Clone, Copy, PartialEq)]
enum Entry {
    Init,
    SizeFor,
    Plan,
    Perception,
    Proposal,
    Refine,
    PlanBegin,
    /// Every `dr_plan_step` of a plan (5 DDIM steps), the peak of them.
    PlanStep,
    Scene,
    /// `dr_version`, `dr_status_str`, `dr_context_size`,
    /// `dr_context_align`, `dr_release`, one after the other.
    Others,
}

#[derive(Clone, Copy, PartialEq)]
enum Weights {
    Int8,
    F32,
    None,
}

/// One measured call and its documented figure (bytes below the caller's
/// stack pointer, release; include/diffrefiner.h, docs/FFI.md).
struct Case {
    entry: Entry,
    weights: Weights,
    documented: usize,
}

const fn case(entry: Entry, weights: Weights, documented: usize) -> Case {
    Case {
        entry,
        weights,
        documented,
    }
}

/// Measured (2026-12-17, `bash scripts/qemu-cortex-m7.sh`) + at least
/// 1 KiB, rounded up to 1 KiB; `dr_plan` and `dr_refine` run 5 DDIM steps.
const CASES: [Case; 18] = [
    case(Entry::Init, Weights::F32, 34 * KIB),
    case(Entry::Init, Weights::Int8, 37 * KIB),
    case(Entry::SizeFor, Weights::F32, 29 * KIB),
    case(Entry::SizeFor, Weights::Int8, 32 * KIB),
    case(Entry::Plan, Weights::F32, 16 * KIB),
    case(Entry::Plan, Weights::Int8, 22 * KIB),
    case(Entry::Perception, Weights::F32, 5 * KIB),
    case(Entry::Perception, Weights::Int8, 11 * KIB),
    case(Entry::Proposal, Weights::F32, 3 * KIB),
    case(Entry::Proposal, Weights::Int8, 10 * KIB),
    case(Entry::Refine, Weights::F32, 11 * KIB),
    case(Entry::Refine, Weights::Int8, 16 * KIB),
    case(Entry::PlanBegin, Weights::F32, 7 * KIB),
    case(Entry::PlanBegin, Weights::Int8, 7 * KIB),
    case(Entry::PlanStep, Weights::F32, 16 * KIB),
    case(Entry::PlanStep, Weights::Int8, 22 * KIB),
    case(Entry::Scene, Weights::None, 8 * KIB),
    case(Entry::Others, Weights::Int8, 2 * KIB),
];

const KIB: usize = 1024;

/// Figures from here up must also be tight: the call needs more than half
/// of its figure (as the Linux checks' "half of it overflows").
const TIGHT_FROM: usize = 8 * KIB;

/// `weights/diffrefiner-f32.bin`, read in place from flash.
fn weights_f32() -> &'static [u8] {
    diffrefiner::aligned_bytes!("../../../../weights/diffrefiner-f32.bin")
}

/// Context memory: enough for any blob (`dr_context_size()`, checked at run
/// time), aligned beyond `dr_context_align()`.
const MEM_BYTES: usize = diffrefiner::Workspace::BYTES + 32 * 1024;
#[repr(C, align(16))]
struct Mem([u8; MEM_BYTES]);
static MEM: ConstStaticCell<Mem> = ConstStaticCell::new(Mem([0; MEM_BYTES]));

#[entry]
fn main() -> ! {
    exit::exit_with(run())
}

fn run() -> Result<(), &'static str> {
    let mem = MEM.try_take().ok_or("context memory taken twice")?;
    if dr_context_size() > MEM_BYTES || dr_context_align() > 16 {
        return Err("MEM is too small or too little aligned for a context");
    }
    heprintln!(
        "ffi_stack: context {} bytes at {:#010x}; stack: {} bytes, {} in use",
        dr_context_size(),
        mem.0.as_ptr() as usize,
        stack::capacity(),
        stack::in_use()
    );
    let mut failed = false;
    for c in &CASES {
        let (status, bytes) = run_case(c, &mut mem.0)?;
        hprintln!(
            "ffi_stack entry={} weights={} bytes={} documented={}",
            name(c.entry),
            match c.weights {
                Weights::Int8 => "int8",
                Weights::F32 => "f32",
                Weights::None => "-",
            },
            bytes,
            c.documented
        );
        if status != DR_OK {
            heprintln!("{}: status {}", name(c.entry), status);
            failed = true;
        } else if bytes > c.documented {
            heprintln!("{}: needs more stack than documented", name(c.entry));
            failed = true;
        } else if c.documented >= TIGHT_FROM && 2 * bytes <= c.documented {
            heprintln!("{}: needs at most half its documented stack", name(c.entry));
            failed = true;
        }
    }
    if failed {
        return Err("a C entry point failed or exceeds its documented stack");
    }
    Ok(())
}

fn name(e: Entry) -> &'static str {
    match e {
        Entry::Init => "dr_init",
        Entry::SizeFor => "dr_context_size_for",
        Entry::Plan => "dr_plan",
        Entry::Perception => "dr_perception",
        Entry::Proposal => "dr_proposal",
        Entry::Refine => "dr_refine",
        Entry::PlanBegin => "dr_plan_begin",
        Entry::PlanStep => "dr_plan_step",
        Entry::Scene => "dr_scene_from_blob",
        Entry::Others => "dr_version+dr_status_str+dr_context_size+dr_context_align+dr_release",
    }
}

/// Runs `call` on a freshly painted stack: its status and the peak stack
/// it used below this function's stack pointer. `black_box` hides the
/// closure from the optimiser, so none of the call is inlined into (and
/// allocated in) this frame before the baseline is read.
#[inline(never)]
fn measured(call: &mut dyn FnMut() -> dr_status) -> (dr_status, usize) {
    let call = core::hint::black_box(call);
    stack::paint();
    let base = stack::in_use();
    let status = call();
    (status, stack::used_bytes().saturating_sub(base))
}

/// Prepares case `c` (context, earlier stages: not measured), then measures
/// its call.
#[inline(never)]
fn run_case(c: &Case, mem: &mut [u8]) -> Result<(dr_status, usize), &'static str> {
    let weights = match c.weights {
        Weights::F32 => weights_f32(),
        _ => demo::weights(),
    };
    let scene = demo::scenes()[2].input; // left_turn, as misuse.c
    let mut raster = null();
    let mut raster_len = 0usize;
    let mut ego = dr_ego_status::default();
    // SAFETY: `scene` is valid for its length; the outputs are locals.
    let s = unsafe {
        dr_scene_from_blob(
            scene.as_ptr(),
            scene.len(),
            &mut raster,
            &mut raster_len,
            &mut ego,
        )
    };
    if s != DR_OK {
        return Err("dr_scene_from_blob failed");
    }
    let (mem_at, mem_len) = (mem.as_mut_ptr().cast::<c_void>(), mem.len());
    let mut ctx: *mut dr_context = null_mut();
    if !matches!(c.entry, Entry::Init | Entry::SizeFor | Entry::Scene) {
        // SAFETY: `mem` is writable for `mem_len` bytes and aligned (checked
        // in `run`); the weights are 'static flash; `ctx` is a local.
        let mut s = unsafe { dr_init(mem_at, mem_len, weights.as_ptr(), weights.len(), &mut ctx) };
        if s == DR_OK && matches!(c.entry, Entry::Proposal | Entry::Refine) {
            // SAFETY: `ctx` is an initialised context; the raster (flash)
            // and `ego` are valid.
            s = unsafe { dr_perception(ctx, raster, raster_len, &ego) };
        }
        if s == DR_OK && c.entry == Entry::Refine {
            // SAFETY: as above.
            s = unsafe { dr_proposal(ctx) };
        }
        if s != DR_OK {
            return Err("preparing a case failed");
        }
    }
    let opts = dr_plan_options {
        ddim_steps: 5,
        // The filter's path too: the stack figures cover it.
        safety_filter: 1,
    };
    if c.entry == Entry::PlanStep {
        // SAFETY: as above.
        if unsafe { dr_plan_begin(ctx, raster, raster_len, &ego, &opts) } != DR_OK {
            return Err("preparing a case failed");
        }
    }
    let mut out = dr_plan_output {
        candidates: [[dr_pose::default(); DR_TRAJ_POSES]; DR_NUM_CANDIDATES],
        scores: [0.0; DR_NUM_CANDIDATES],
        selected: 0,
        steps: 0,
        flags: 0,
        safety_rejected: 0,
        status: DR_OK,
    };
    let mut size = 0usize;
    let (mut r, mut rl, mut e) = (null(), 0usize, dr_ego_status::default());
    // The pointers below are to locals, to `mem` (writable for `mem_len`
    // bytes, aligned, overlapping neither the weights, the raster nor
    // `out`), to 'static flash (weights, scene) or to `ctx` as initialised
    // above; one call at a time.
    let mut call = || -> dr_status {
        match c.entry {
            Entry::Init => {
                let mut new = null_mut();
                // SAFETY: see above.
                unsafe { dr_init(mem_at, mem_len, weights.as_ptr(), weights.len(), &mut new) }
            }
            // SAFETY: see above.
            Entry::SizeFor => unsafe {
                dr_context_size_for(weights.as_ptr(), weights.len(), &mut size)
            },
            // SAFETY: see above.
            Entry::Plan => unsafe { dr_plan(ctx, raster, raster_len, &ego, &opts, &mut out) },
            // SAFETY: see above.
            Entry::Perception => unsafe { dr_perception(ctx, raster, raster_len, &ego) },
            // SAFETY: see above.
            Entry::Proposal => unsafe { dr_proposal(ctx) },
            // SAFETY: see above.
            Entry::Refine => unsafe { dr_refine(ctx, &opts, &mut out) },
            // SAFETY: see above.
            Entry::PlanBegin => unsafe { dr_plan_begin(ctx, raster, raster_len, &ego, &opts) },
            Entry::PlanStep => loop {
                // SAFETY: see above.
                let s = unsafe { dr_plan_step(ctx, &mut out) };
                if s != DR_PLAN_PENDING {
                    break s;
                }
            },
            // SAFETY: see above.
            Entry::Scene => unsafe {
                dr_scene_from_blob(scene.as_ptr(), scene.len(), &mut r, &mut rl, &mut e)
            },
            Entry::Others => {
                let (mut a, mut b, mut d) = (0, 0, 0);
                // SAFETY: see above.
                let ok = unsafe { !dr_version(&mut a, &mut b, &mut d).is_null() }
                    && dr_context_size() > 0
                    && dr_context_align() > 0
                    && !dr_status_str(DR_OK).is_null();
                if ok {
                    // SAFETY: see above.
                    unsafe { dr_release(ctx) }
                } else {
                    DR_ERR_INTERNAL
                }
            }
        }
    };
    Ok(measured(&mut call))
}

#[exception]
unsafe fn HardFault(ef: &ExceptionFrame) -> ! {
    exit::hard_fault(ef)
}
