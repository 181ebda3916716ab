//! The core's hand-written detection (`kernels::opt::isa`, no_std: cpuid,
//! ID_AA64ISAR0_EL1) agrees
//! with std's feature detection on this machine.

#[cfg(all(target_arch = "x86_64", not(miri)))]
#[test]
fn detection_agrees_with_std() {
    use diffrefiner::kernels::opt::isa::{machine, Isa};
    let want = if !std::is_x86_feature_detected!("avx2") {
        Isa::Sse2
    } else if std::is_x86_feature_detected!("avxvnni") {
        Isa::AvxVnni
    } else {
        Isa::Avx2
    };
    assert_eq!(machine(), want);
}

/// On aarch64 the core reads `ID_AA64ISAR0_EL1` itself; std asks the OS
/// (HWCAP). scripts/test.sh runs this under QEMU's default CPU (dot
/// product: `sdot`) and as a Cortex-A53 (none: `neon`).
#[cfg(all(target_arch = "aarch64", not(miri)))]
#[test]
fn detection_agrees_with_std() {
    use diffrefiner::kernels::opt::isa::{machine, Isa};
    let want = if std::arch::is_aarch64_feature_detected!("dotprod") {
        Isa::Sdot
    } else {
        Isa::Neon
    };
    assert_eq!(machine(), want);
    eprintln!("instruction set of this CPU: {want}");
}
