//! Stack high-water mark: paint the unused stack with a pattern, run, then
//! find the deepest word that changed. The stack grows down from
//! `_stack_start` (end of RAM) towards `_stack_end` (end of `.bss`/`.uninit`),
//! both symbols of cortex-m-rt's `link.x`.

use core::ptr::{addr_of, read_volatile, write_volatile};

extern "C" {
    static _stack_start: u32;
    static _stack_end: u32;
}

const PATTERN: u32 = 0x5aa5_c33c;
/// Bytes kept unpainted just below the current stack pointer, for the
/// painting loop's own use (it is a leaf, so this is only a safety margin).
const MARGIN: usize = 64;

// Only the symbols' addresses are taken (safe since Rust 1.82).
fn top() -> usize {
    addr_of!(_stack_start) as usize
}

fn bottom() -> usize {
    addr_of!(_stack_end) as usize
}

/// Paints every word from the stack bottom up to just below the current SP.
#[inline(never)]
pub fn paint() {
    let sp = cortex_m::register::msp::read() as usize;
    let limit = sp.saturating_sub(MARGIN) & !3;
    let mut p = bottom();
    while p < limit {
        // SAFETY: [bottom, sp) is the free part of the stack region, owned
        // by no live object (nothing on ARM lives below SP), word aligned.
        unsafe { write_volatile(p as *mut u32, PATTERN) };
        p += 4;
    }
}

/// Bytes between the top of the stack and the deepest word changed since
/// [`paint`]: the peak stack depth, counted from reset (so it includes the
/// frames of `main` and everything above the measured call).
pub fn used_bytes() -> usize {
    let (top, mut p) = (top(), bottom());
    // SAFETY: reads words of the stack region [bottom, top), word aligned.
    while p < top && unsafe { read_volatile(p as *const u32) } == PATTERN {
        p += 4;
    }
    top - p
}

/// Bytes between the top of the stack and the current stack pointer.
pub fn in_use() -> usize {
    top().saturating_sub(cortex_m::register::msp::read() as usize)
}

/// Size of the stack region.
pub fn capacity() -> usize {
    top() - bottom()
}
