//! The core's hand-written cpuid rule (`kernels::opt::isa`, no_std) agrees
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
