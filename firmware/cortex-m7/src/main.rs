//! Cortex-M7 firmware example for QEMU `mps2-an500`: runs the int8
//! planner (`diffrefiner::plan`, 1 DDIM step) on the five demo scenes
//! (`firmware/demo`: weights and inputs embedded in flash) and prints, over
//! semihosting, one line per scene on stdout:
//!
//! `scene=<name> hash=<16 hex> instructions=<n> stack_bytes=<n>`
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
use diffrefiner::{Int8Workspace, Model};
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
        if stack_bytes > STACK_BUDGET {
            heprintln!("scene {}: stack {} bytes", scene.name, stack_bytes);
            return Err("the stack exceeds STACK_BUDGET");
        }
        hprintln!(
            "scene={} hash={:016x} instructions={} stack_bytes={}",
            scene.name,
            plan.output_hash(),
            ticks * meter::INSTRUCTIONS_PER_TICK,
            stack_bytes
        );
    }
    Ok(())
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
