//! Which SIMD instruction set the optimised int8 kernels may use, chosen at
//! run time (x86_64 only).
//!
//! Why at run time: the default x86_64 build may only assume SSE2, while
//! every machine we plan on has AVX2, and a library cannot ask its users to
//! rebuild with `-C target-cpu`. `cpuid` is read once and cached. The
//! choice changes speed only: every kernel's integer sums are exact, so all
//! instruction sets give the same bytes (the tests run each available one
//! against the portable code).

/// An instruction set level of the micro-kernels, in increasing order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Isa {
    /// Plain Rust (every target that is not x86_64).
    Portable,
    /// x86_64 baseline: `pmaddwd` on 8 int16 lanes.
    Sse2,
    /// AVX2: `vpmaddwd` on 16 int16 lanes.
    Avx2,
    /// AVX2 + AVX-VNNI: `vpdpwssd`, the multiply and the add fused.
    AvxVnni,
}

impl Isa {
    /// Every level this machine can run, lowest first (tests run each).
    pub fn available() -> impl Iterator<Item = Isa> {
        let best = detected();
        [Isa::Portable, Isa::Sse2, Isa::Avx2, Isa::AvxVnni]
            .into_iter()
            .filter(move |&i| i <= best)
    }
}

/// The best level this machine supports (cached after the first call).
#[inline]
pub fn detected() -> Isa {
    imp::detected()
}

/// `f()` compiled with AVX2 where the machine has it, else for the build's
/// baseline: for plain element loops, which LLVM then vectorises 8 f32
/// lanes wide instead of SSE2's 4. The same IEEE operations in the same
/// order either way (Rust never contracts or reassociates floats), so the
/// same bits.
#[inline(always)]
pub(crate) fn vectorised<R>(f: impl FnOnce() -> R) -> R {
    #[cfg(target_arch = "x86_64")]
    if detected() >= Isa::Avx2 {
        // SAFETY: `detected()` saw AVX2 in cpuid (and the OS saving YMM
        // state).
        #[allow(unsafe_code)]
        return unsafe { with_avx2(f) };
    }
    f()
}

/// [`vectorised`]'s AVX2 instance: `f` inlines into it.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn with_avx2<R>(f: impl FnOnce() -> R) -> R {
    f()
}

#[cfg(target_arch = "x86_64")]
mod imp {
    use super::Isa;
    use core::sync::atomic::{AtomicU8, Ordering};

    /// 0: not yet detected; else `1 + level`.
    static CACHE: AtomicU8 = AtomicU8::new(0);

    #[inline]
    pub(super) fn detected() -> Isa {
        let c = CACHE.load(Ordering::Relaxed);
        if c != 0 {
            return from_code(c);
        }
        let isa = probe();
        // Racing threads store the same value.
        CACHE.store(code(isa), Ordering::Relaxed);
        isa
    }

    fn code(i: Isa) -> u8 {
        match i {
            Isa::Portable => 1,
            Isa::Sse2 => 2,
            Isa::Avx2 => 3,
            Isa::AvxVnni => 4,
        }
    }

    fn from_code(c: u8) -> Isa {
        match c {
            4 => Isa::AvxVnni,
            3 => Isa::Avx2,
            2 => Isa::Sse2,
            _ => Isa::Portable,
        }
    }

    /// `std_detect`'s rule for AVX2: the CPU has AVX and AVX2 (cpuid 1
    /// ecx[28], 7.0 ebx[5]), and the OS saves the YMM state (cpuid 1
    /// ecx[27] OSXSAVE, then XCR0 bits 1 and 2); AVX-VNNI is cpuid 7.1
    /// eax[4] on top of that (leaf 7.0 eax = the highest subleaf).
    #[cfg(not(miri))]
    fn probe() -> Isa {
        use core::arch::x86_64::{__cpuid, __cpuid_count};
        let l0 = __cpuid(0);
        let l1 = __cpuid(1);
        let osxsave = l1.ecx & (1 << 27) != 0;
        let avx = l1.ecx & (1 << 28) != 0;
        let l7 = (l0.eax >= 7).then(|| __cpuid_count(7, 0));
        let avx2 = l7.is_some_and(|l| l.ebx & (1 << 5) != 0);
        let vnni = l7.is_some_and(|l| l.eax >= 1 && __cpuid_count(7, 1).eax & (1 << 4) != 0);
        if !(osxsave && avx && avx2 && ymm_saved()) {
            Isa::Sse2
        } else if vnni {
            Isa::AvxVnni
        } else {
            Isa::Avx2
        }
    }

    /// Miri runs no `cpuid`: the baseline.
    #[cfg(miri)]
    fn probe() -> Isa {
        Isa::Sse2
    }

    #[cfg(not(miri))]
    fn ymm_saved() -> bool {
        #[allow(unsafe_code)]
        // SAFETY: `xgetbv` needs XSAVE enabled by the OS, which cpuid's
        // OSXSAVE bit (checked first in `probe`) reports.
        let x = unsafe { core::arch::x86_64::_xgetbv(0) };
        x & 0b110 == 0b110
    }
}

#[cfg(not(target_arch = "x86_64"))]
mod imp {
    use super::Isa;

    #[inline]
    pub(super) fn detected() -> Isa {
        Isa::Portable
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// On x86_64 SSE2 is always there; detection is stable across calls.
    #[test]
    fn detection_is_stable_and_sane() {
        let a = detected();
        assert_eq!(a, detected());
        assert!(Isa::available().any(|i| i == Isa::Portable));
        assert_eq!(Isa::available().last(), Some(a));
        #[cfg(target_arch = "x86_64")]
        assert!(a >= Isa::Sse2);
    }

    // The agreement with std's `is_x86_feature_detected!` is checked in
    // tests/isa.rs (std is not available here).
}
