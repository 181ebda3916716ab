//! How both firmware images end: a semihosting exit status for QEMU, the
//! error or the fault on stderr first.

use cortex_m_rt::ExceptionFrame;
use cortex_m_semihosting::{debug, heprintln};

/// Ends the run: success, or the error message and failure.
#[inline(always)] // keeps main's frame as it was (the plan stack is counted from reset)
pub fn exit_with(result: Result<(), &'static str>) -> ! {
    let status = match result {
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

/// Ends the run after a hard fault (the images' `HardFault` handlers).
pub fn hard_fault(ef: &ExceptionFrame) -> ! {
    heprintln!("hard fault at pc={:#010x}", ef.pc());
    debug::exit(debug::EXIT_FAILURE);
    #[allow(clippy::empty_loop)]
    loop {}
}
