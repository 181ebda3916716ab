//! Puts the target's memory map where cortex-m-rt's `link.x` finds it as
//! `memory.x`: `memory-an500.x` (QEMU mps2-an500, Cortex-M7) for thumbv7em,
//! `memory-an505.x` (QEMU mps2-an505, Cortex-M33) for thumbv8m.main. Sets
//! `cfg(an505)` for the latter (its SysTick clock, src/meter.rs). No file
//! of the package is named `memory.x`: the linker would find it in the
//! package directory (its working directory) before OUT_DIR.
use std::{env, fs, path::PathBuf};

fn main() {
    let out = PathBuf::from(env::var_os("OUT_DIR").expect("cargo sets OUT_DIR"));
    let an505 = env::var("TARGET").is_ok_and(|t| t.starts_with("thumbv8m.main"));
    let map: &[u8] = if an505 {
        include_bytes!("memory-an505.x")
    } else {
        include_bytes!("memory-an500.x")
    };
    fs::write(out.join("memory.x"), map).expect("OUT_DIR is writable");
    println!("cargo:rustc-link-search={}", out.display());
    println!("cargo:rustc-check-cfg=cfg(an505)");
    if an505 {
        println!("cargo:rustc-cfg=an505");
    }
    println!("cargo:rerun-if-changed=memory-an500.x");
    println!("cargo:rerun-if-changed=memory-an505.x");
}
