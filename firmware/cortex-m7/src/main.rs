//! Cortex-M7 firmware example for QEMU `mps2-an500`: runs the int8
//! planner (`diffrefiner::plan`, 1 DDIM step) on the five demo scenes
//! (`firmware/demo`: weights and inputs embedded in flash) and prints, over
//! semihosting, one line per scene on stdout:
//!
//! `scene=<name> hash=<16 hex> instructions=<n> stack_bytes=<n> max_slice_instructions=<n>`
//!
//! After the one-shot plan each scene is planned again time-sliced
//! (`diffrefiner::plan_begin`, then `plan_step` until done), each slice
//! metered on its own: `max_slice_instructions` is the largest (the begin
//! included); the sliced plan's hash must equal the one-shot plan's, and
//! its stack (painted likewise) is in `stack_bytes` too (the larger of the
//! two). The first scene's slices are listed on stderr
//! (`slice unit=<i> instructions=<n>`; `unit=begin` for the begin), and
//! every scene's worst slice per stage (`slice_max scene=… stage=…`).
//!
//! Diagnostics go to stderr. Exits QEMU with status 0 on success, 1 on any
//! error (bad calibration, weight blob, scene input, plan error, fault or
//! panic).
//! Run: `bash scripts/qemu-cortex-m7.sh` (see `docs/EMBEDDED.md`).
#![no_std]
#![no_main]

#[path = "../../demo/mod.rs"]
mod demo;
mod exit;
mod meter;
mod stack;

use cortex_m_rt::{entry, exception, ExceptionFrame};
use cortex_m_semihosting::{heprintln, hprintln};
use diffrefiner::{Int8Workspace, Model, Plan};
use panic_semihosting as _;
use static_cell::{ConstStaticCell, StaticCell};

/// Stack a plan may use, counted from reset (docs/EMBEDDED.md): the
/// firmware fails beyond it, so a deeper stack cannot pass unnoticed.
const STACK_BUDGET: usize = 16 * 1024;

/// The int8 plan's workspace: zero-initialised `.bss`, handed out once as
/// `&'static mut` (no `static mut`, no copy through the stack).
static WORKSPACE: ConstStaticCell<Int8Workspace> = ConstStaticCell::new(Int8Workspace::new());

#[entry]
fn main() -> ! {
    exit::exit_with(run())
}

fn run() -> Result<(), &'static str> {
    let cp = cortex_m::Peripherals::take().ok_or("peripherals taken twice")?;
    let mut meter = meter::Meter::new(cp.SYST, meter::RELOAD_MAX);
    calibrate(&mut meter)?;
    let ws = WORKSPACE.try_take().ok_or("workspace taken twice")?;
    let model = load_model()?;
    heprintln!(
        "workspace: {} bytes at {:#010x}; stack: {} bytes, {} in use when a scene starts",
        Int8Workspace::BYTES,
        &raw const *ws as usize,
        stack::capacity(),
        stack::in_use()
    );
    for scene in &demo::scenes() {
        stack::paint();
        let (ticks, result) = meter.measure(|| demo::plan_scene(model, ws, scene));
        let stack_bytes = stack::used_bytes();
        let plan = match result {
            Ok(p) => p,
            Err(e) => {
                heprintln!("scene {}: {}", scene.name, e);
                return Err("a scene failed");
            }
        };
        stack::paint();
        let sliced = sliced_plan(&mut meter, model, ws, scene, scene.name == "straight")?;
        let sliced_stack = stack::used_bytes();
        heprintln!(
            "stack scene={} one_shot={} sliced={}",
            scene.name,
            stack_bytes,
            sliced_stack
        );
        let stack_bytes = stack_bytes.max(sliced_stack);
        if sliced.hash != plan.output_hash() {
            heprintln!(
                "scene {}: sliced plan hash {:016x}, one-shot {:016x}",
                scene.name,
                sliced.hash,
                plan.output_hash()
            );
            return Err("the sliced plan differs from the one-shot plan");
        }
        if stack_bytes > STACK_BUDGET {
            heprintln!("scene {}: stack {} bytes", scene.name, stack_bytes);
            return Err("the stack exceeds STACK_BUDGET");
        }
        for (stage, max) in STAGES.iter().zip(sliced.stage_max) {
            heprintln!(
                "slice_max scene={} stage={} instructions={}",
                scene.name,
                stage,
                max
            );
        }
        hprintln!(
            "scene={} hash={:016x} instructions={} stack_bytes={} max_slice_instructions={}",
            scene.name,
            plan.output_hash(),
            ticks * meter::INSTRUCTIONS_PER_TICK,
            stack_bytes,
            sliced.max
        );
    }
    Ok(())
}

/// The stages of the sliced plan's per-stage maxima: the begin, then the
/// units of each stage (`diffrefiner::PERCEPTION_UNITS`, `PROPOSAL_UNITS`,
/// then the refiner's).
const STAGES: [&str; 4] = ["begin", "perception", "proposal", "refiner"];
/// The first unit of the proposal and of the refiner.
const PROPOSAL_UNIT: usize = diffrefiner::PERCEPTION_UNITS;
const REFINER_UNIT: usize = PROPOSAL_UNIT + diffrefiner::PROPOSAL_UNITS;

/// What the sliced plan of a scene measured.
struct Sliced {
    hash: u64,
    /// Instructions of the largest slice.
    max: u64,
    /// … per stage ([`STAGES`]).
    stage_max: [u64; 4],
}

/// The time-sliced plan of `scene`, every slice metered (`list`: each
/// slice's count on stderr).
#[inline(never)]
fn sliced_plan(
    meter: &mut meter::Meter,
    model: &Model<'static>,
    ws: &mut Int8Workspace,
    scene: &demo::Scene,
    list: bool,
) -> Result<Sliced, &'static str> {
    let mut out = Sliced {
        hash: 0,
        max: 0,
        stage_max: [0; 4],
    };
    let (ticks, begun) = meter.measure(|| demo::begin_scene(model, ws, scene));
    let mut state = begun.map_err(|e| {
        heprintln!("scene {}: plan_begin: {}", scene.name, e);
        "plan_begin failed"
    })?;
    let n = ticks * meter::INSTRUCTIONS_PER_TICK;
    if list {
        heprintln!("slice unit=begin instructions={}", n);
    }
    out.max = n;
    out.stage_max[0] = n;
    let mut plan = Plan::empty(0);
    loop {
        let unit = state.steps_done();
        let (ticks, r) = meter.measure(|| demo::step_scene(model, ws, &mut state, &mut plan));
        let n = ticks * meter::INSTRUCTIONS_PER_TICK;
        if list {
            heprintln!("slice unit={} instructions={}", unit, n);
        }
        let stage = if unit >= REFINER_UNIT {
            3
        } else if unit >= PROPOSAL_UNIT {
            2
        } else {
            1
        };
        out.max = out.max.max(n);
        if let Some(m) = out.stage_max.get_mut(stage) {
            *m = (*m).max(n);
        }
        match r {
            Ok(true) => {
                out.hash = plan.output_hash();
                return Ok(out);
            }
            Ok(false) => {}
            Err(e) => {
                heprintln!("scene {}: plan_step {}: {}", scene.name, unit, e);
                return Err("plan_step failed");
            }
        }
    }
}

/// Checks [`meter::INSTRUCTIONS_PER_TICK`] on this run.
#[inline(never)] // keeps its formatting temporaries out of the scenes' stack
fn calibrate(meter: &mut meter::Meter) -> Result<(), &'static str> {
    for c in meter::calibrate(meter) {
        heprintln!(
            "calibration: reload={:#x} loop_instructions={} ticks={} -> {}.{:03} instructions/tick",
            c.reload,
            c.instructions,
            c.ticks,
            c.instructions / c.ticks.max(1),
            c.instructions % c.ticks.max(1) * 1000 / c.ticks.max(1)
        );
        if !c.agrees() {
            return Err("SysTick calibration disagrees with INSTRUCTIONS_PER_TICK");
        }
    }
    Ok(())
}

/// The loaded model: views into the weights in flash, kept in a `static`.
static MODEL: StaticCell<Model<'static>> = StaticCell::new();

#[inline(never)] // loading's temporaries leave the stack before the scenes run
fn load_model() -> Result<&'static Model<'static>, &'static str> {
    let blob = demo::weights();
    heprintln!(
        "weights: {} bytes at {:#010x} (flash, read in place)",
        blob.len(),
        blob.as_ptr() as usize
    );
    match Model::from_bytes(blob) {
        Ok(m) => MODEL.try_init(m).map(|m| &*m).ok_or("model loaded twice"),
        Err(e) => {
            heprintln!("{}", e);
            Err("loading the weight blob failed")
        }
    }
}

#[exception]
unsafe fn HardFault(ef: &ExceptionFrame) -> ! {
    exit::hard_fault(ef)
}
