//! Sets `cfg(diffrefiner_neon)` on aarch64 with NEON, and
//! `cfg(diffrefiner_arm_dsp)` when the target is an Arm core with the
//! DSP extension (SMLAD, SXTB16, ...): every `thumbv7em` target (ARMv7E-M,
//! Cortex-M4 / M7: the extension is part of the architecture), or an Arm
//! target built with the `dsp` target feature (e.g. a Cortex-M33,
//! `thumbv8m.main-none-eabihf` with `-C target-feature=+dsp`) or for a CPU
//! whose LLVM model has it (`-C target-cpu=cortex-m33`, `cortex-m35p`,
//! `cortex-m55`, `cortex-m85`: LLVM then emits DSP instructions anyway).
//!
//! Why not `cfg(target_feature = "dsp")`: Arm's target features are
//! unstable, and a stable rustc sets no `target_feature` cfg for them (not
//! even for `thumbv7em`, whose LLVM target has DSP), so that cfg would be
//! on with nightly only.
use std::env;

fn main() {
    println!("cargo:rustc-check-cfg=cfg(diffrefiner_arm_dsp)");
    println!("cargo:rustc-check-cfg=cfg(diffrefiner_neon)");
    println!("cargo:rerun-if-changed=build.rs");
    let var = |k: &str| env::var(k).unwrap_or_default();
    // aarch64 with Advanced SIMD (every aarch64 target but the -softfloat
    // ones): the NEON level. Its feature is stable, so the cfg is exact; a
    // cfg of our own keeps `target_feature` out of the kernels' dispatch
    // files (scripts/check-kernel-rule.sh).
    if var("CARGO_CFG_TARGET_ARCH") == "aarch64"
        && var("CARGO_CFG_TARGET_FEATURE")
            .split(',')
            .any(|f| f == "neon")
    {
        println!("cargo:rustc-cfg=diffrefiner_neon");
    }
    if var("CARGO_CFG_TARGET_ARCH") != "arm" {
        return;
    }
    let flags = var("CARGO_ENCODED_RUSTFLAGS");
    let feature = var("CARGO_CFG_TARGET_FEATURE")
        .split(',')
        .any(|f| f == "dsp")
        || flags.contains("+dsp")
        || ["cortex-m33", "cortex-m35p", "cortex-m55", "cortex-m85"]
            .iter()
            .any(|cpu| flags.contains(&format!("target-cpu={cpu}")));
    if (var("TARGET").starts_with("thumbv7em") || feature) && !flags.contains("-dsp") {
        println!("cargo:rustc-cfg=diffrefiner_arm_dsp");
    }
}
