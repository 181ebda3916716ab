//! Cortex-M7 firmware example for QEMU `mps2-an500`: runs the stand-in
//! workload (`firmware/workload`) on every scene and prints, over
//! semihosting, one line per scene on stdout:
//!
//! `scene=<name> hash=<16 hex> instructions=<n> stack_bytes=<n>`
//!
//! Diagnostics go to stderr. Exits QEMU with status 0 on success, 1 on any
//! error (bad calibration, weight blob, kernel error, fault or panic).
//! Run: `bash scripts/qemu-cortex-m7.sh` (see `docs/EMBEDDED.md`).
#![no_std]
#![no_main]

mod meter;
mod stack;
#[path = "../../workload/mod.rs"]
mod workload;

use cortex_m_rt::{entry, exception, ExceptionFrame};
use cortex_m_semihosting::{debug, heprintln, hprintln};
use panic_semihosting as _;
use static_cell::{ConstStaticCell, StaticCell};
use workload::{Model, Workspace, SCENES};

/// The workload's buffers: zero-initialised `.bss`, handed out once as
/// `&'static mut` (no `static mut`, no copy through the stack).
static WORKSPACE: ConstStaticCell<Workspace> = ConstStaticCell::new(Workspace::new());

#[entry]
fn main() -> ! {
    let status = match run() {
        Ok(()) => debug::EXIT_SUCCESS,
        Err(msg) => {
            heprintln!("error: {}", msg);
            debug::EXIT_FAILURE
        }
    };
    debug::exit(status);
    #[allow(clippy::empty_loop)]
    loop {}
}

fn run() -> Result<(), &'static str> {
    let cp = cortex_m::Peripherals::take().ok_or("peripherals taken twice")?;
    let mut meter = meter::Meter::new(cp.SYST, meter::RELOAD_MAX);
    calibrate(&mut meter)?;
    let ws = WORKSPACE.try_take().ok_or("workspace taken twice")?;
    let model = bind_model()?;
    heprintln!(
        "workspace: {} bytes at {:#010x}; stack: {} bytes, {} in use when a scene starts",
        core::mem::size_of::<Workspace>(),
        &raw const *ws as usize,
        stack::capacity(),
        stack::in_use()
    );
    for scene in &SCENES {
        stack::paint();
        let (ticks, result) = meter.measure(|| workload::run_scene(model, ws, scene));
        let stack_bytes = stack::used_bytes();
        if let Err(e) = result {
            heprintln!("scene {}: {}", scene.name, e);
            return Err("a scene failed");
        }
        hprintln!(
            "scene={} hash={:016x} instructions={} stack_bytes={}",
            scene.name,
            ws.output_hash(),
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

/// The bound model: weights stay in flash, per-channel parameters go to a
/// `static` (the real runtime's `Model` takes the same place).
static MODEL: StaticCell<Model<'static>> = StaticCell::new();

#[inline(never)] // binding's temporaries leave the stack before the scenes run
fn bind_model() -> Result<&'static Model<'static>, &'static str> {
    let blob = workload::blob();
    heprintln!(
        "weights: {} bytes at {:#010x} (flash, read in place)",
        blob.len(),
        blob.as_ptr() as usize
    );
    match Model::bind(blob) {
        Ok(m) => MODEL.try_init(m).map(|m| &*m).ok_or("model bound twice"),
        Err(e) => {
            heprintln!("{}", e);
            Err("binding the weight blob failed")
        }
    }
}

#[exception]
unsafe fn HardFault(ef: &ExceptionFrame) -> ! {
    heprintln!("hard fault at pc={:#010x}", ef.pc());
    debug::exit(debug::EXIT_FAILURE);
    #[allow(clippy::empty_loop)]
    loop {}
}
