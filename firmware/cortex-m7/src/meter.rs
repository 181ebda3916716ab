//! Instruction counting with SysTick. Under `qemu -icount shift=0` every
//! guest instruction advances virtual time by exactly 1 ns, and SysTick
//! clocked from the core (`mps2-an500` SYSCLK = 25 MHz) ticks every 40 ns, i.e.
//! once per [`INSTRUCTIONS_PER_TICK`] instructions. [`calibrate`] checks that
//! factor on every boot with a loop of known length.
//!
//! SysTick is a 24-bit down-counter: it runs free with an interrupt on every
//! wrap, and the handler counts wraps, so spans of billions of instructions
//! are measured (one wrap = 2^24 ticks ≈ 671 M instructions).

use core::sync::atomic::{AtomicU32, Ordering};
use cortex_m::peripheral::syst::SystClkSource;
use cortex_m::peripheral::{SCB, SYST};
use cortex_m_rt::exception;

/// Instructions per SysTick tick under `-icount shift=0` on `mps2-an500`.
#[cfg(not(an505))]
pub const INSTRUCTIONS_PER_TICK: u64 = 40;
/// On `mps2-an505` (Cortex-M33) the core clock is QEMU's 20 MHz for that
/// board: a tick every 50 ns.
#[cfg(an505)]
pub const INSTRUCTIONS_PER_TICK: u64 = 50;

/// Full 24-bit reload: the fewest interrupts.
pub const RELOAD_MAX: u32 = 0x00ff_ffff;

/// Wraps of the counter since the last [`Meter::restart`].
static WRAPS: AtomicU32 = AtomicU32::new(0);

#[exception]
fn SysTick() {
    WRAPS.fetch_add(1, Ordering::Relaxed);
}

/// A free-running tick counter.
pub struct Meter {
    syst: SYST,
    reload: u32,
}

impl Meter {
    /// Starts SysTick from the core clock with `reload` (≤ [`RELOAD_MAX`]).
    pub fn new(syst: SYST, reload: u32) -> Self {
        let mut m = Self { syst, reload: 0 };
        m.restart(reload);
        m
    }

    /// Restarts from zero with another reload value.
    pub fn restart(&mut self, reload: u32) {
        let s = &mut self.syst;
        s.disable_counter();
        s.disable_interrupt();
        self.reload = reload.min(RELOAD_MAX);
        s.set_clock_source(SystClkSource::Core);
        s.set_reload(self.reload);
        s.clear_current();
        SCB::clear_pendst();
        WRAPS.store(0, Ordering::Relaxed);
        s.enable_interrupt();
        s.enable_counter();
        // The counter reads 0 until its first reload, one tick after being
        // enabled; wait for it so the first reading is not off by a period.
        for _ in 0..1000 {
            if SYST::get_current() != 0 {
                break;
            }
        }
    }

    /// Ticks since the last restart.
    pub fn ticks(&self) -> u64 {
        cortex_m::interrupt::free(|_| {
            let mut wraps = WRAPS.load(Ordering::Relaxed);
            let mut cvr = SYST::get_current();
            // A wrap whose interrupt is still pending (masked here) is not
            // counted yet; re-read the counter so it is certainly past it.
            if SCB::is_pendst_pending() {
                wraps += 1;
                cvr = SYST::get_current();
            }
            let period = u64::from(self.reload) + 1;
            u64::from(wraps) * period + u64::from(self.reload - cvr.min(self.reload))
        })
    }

    /// Ticks taken by `f`, and its result.
    pub fn measure<R>(&self, f: impl FnOnce() -> R) -> (u64, R) {
        let t0 = self.ticks();
        let r = f();
        let t1 = self.ticks();
        (t1 - t0, r)
    }
}

/// Runs exactly `2 · n` instructions (`n ≥ 1`): `subs` + `bne` per iteration.
#[inline(never)]
fn spin(n: u32) {
    // SAFETY: touches only the one register it is given; no memory, no stack.
    unsafe {
        core::arch::asm!(
            "2:",
            "subs {n}, {n}, #1",
            "bne 2b",
            n = inout(reg) n.max(1) => _,
            options(nomem, nostack),
        );
    }
}

/// One calibration run: reload, loop instructions and the ticks they took.
#[derive(Clone, Copy, Debug)]
pub struct Calibration {
    pub reload: u32,
    pub instructions: u64,
    pub ticks: u64,
}

impl Calibration {
    /// Whether `ticks · INSTRUCTIONS_PER_TICK` matches the loop within the
    /// call overhead and tick granularity (a few ticks).
    pub fn agrees(&self) -> bool {
        let predicted = self.ticks * INSTRUCTIONS_PER_TICK;
        predicted.abs_diff(self.instructions) <= 4 * INSTRUCTIONS_PER_TICK
    }
}

/// Times a loop of 10 M instructions with the full reload (no wrap) and
/// with a 16-bit reload (several wraps, so the wrap counting is checked too),
/// then leaves the meter at the full reload.
pub fn calibrate(meter: &mut Meter) -> [Calibration; 2] {
    const N: u32 = 5_000_000;
    let run = |meter: &mut Meter, reload| {
        meter.restart(reload);
        let (ticks, ()) = meter.measure(|| spin(N));
        Calibration {
            reload,
            instructions: 2 * u64::from(N),
            ticks,
        }
    };
    let out = [run(meter, RELOAD_MAX), run(meter, 0xffff)];
    meter.restart(RELOAD_MAX);
    out
}
