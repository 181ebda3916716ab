//! Which SIMD instruction set the optimised int8 kernels may use, chosen at
//! run time on x86_64; on an Arm core with the DSP extension (Cortex-M4 /
//! M7 / M33 with DSP: `cfg(diffrefiner_arm_dsp)`, set by `build.rs`) the
//! build's level is [`Isa::Dsp`], on aarch64 with NEON [`Isa::Neon`].
//!
//! Why at run time: the default x86_64 build may only assume SSE2, while
//! every machine we plan on has AVX2, and a library cannot ask its users to
//! rebuild with `-C target-cpu`. `cpuid` is read once and cached. The
//! choice changes speed only: every kernel's integer sums are exact, so all
//! instruction sets give the same bytes (the tests run each available one
//! against the portable code).
//!
//! **The cap.** [`set_cap`] lowers the level every kernel uses (never
//! above what the machine has), so each level can be tested and
//! benchmarked on any host: no_std callers call it directly; the std tools
//! (tests, benches, `diffrefiner-train bench-peer`, the example) read the
//! environment variable `DIFFREFINER_ISA` = `vnni` | `avx2` | `sse2` |
//! `portable` (`dsp` | `portable` on Arm with DSP, `sdot` | `neon` | `portable` on
//! aarch64) through
//! [`cap_from_env_value`]. On the firmware, `set_cap(Some(Isa::Portable))`
//! runs the portable kernels for comparison.

/// An instruction set level of the micro-kernels, in increasing order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Isa {
    /// Plain Rust (every target that is not x86_64).
    Portable,
    /// Arm DSP extension (ARMv7E-M, ARMv8-M with DSP): `smlad` on pairs of
    /// int16, `sxtb16`. A build-time level: on every `thumbv7em` target
    /// and Arm targets built with the `dsp` feature (`build.rs`).
    Dsp,
    /// aarch64 Advanced SIMD (NEON): `smlal` / `smlal2` on 8 int16 lanes.
    /// A build-time level: every aarch64 target with `neon` (all but the
    /// `-softfloat` ones).
    Neon,
    /// aarch64 NEON with the dot product extension (Armv8.2-A DotProd,
    /// optional there, mandatory from Armv8.4-A): `sdot` on 16 int8 pairs.
    /// Chosen at run time from `ID_AA64ISAR0_EL1`.
    Sdot,
    /// x86_64 baseline: `pmaddwd` on 8 int16 lanes.
    Sse2,
    /// AVX2: `vpmaddwd` on 16 int16 lanes.
    Avx2,
    /// AVX2 + AVX-VNNI: `vpdpwssd`, the multiply and the add fused.
    AvxVnni,
}

/// The environment variable the std tools read the cap from.
pub const ENV_VAR: &str = "DIFFREFINER_ISA";

impl Isa {
    /// Every level this build has kernels for, lowest first.
    #[cfg(target_arch = "x86_64")]
    pub const ALL: &'static [Isa] = &[Isa::Portable, Isa::Sse2, Isa::Avx2, Isa::AvxVnni];
    /// Every level this build has kernels for, lowest first.
    #[cfg(diffrefiner_arm_dsp)]
    pub const ALL: &'static [Isa] = &[Isa::Portable, Isa::Dsp];
    /// Every level this build has kernels for, lowest first.
    #[cfg(diffrefiner_neon)]
    pub const ALL: &'static [Isa] = &[Isa::Portable, Isa::Neon, Isa::Sdot];
    /// Every level this build has kernels for, lowest first.
    #[cfg(not(any(target_arch = "x86_64", diffrefiner_arm_dsp, diffrefiner_neon)))]
    pub const ALL: &'static [Isa] = &[Isa::Portable];

    /// Every level this machine can run, lowest first (tests run each),
    /// whatever the cap.
    pub fn available() -> impl Iterator<Item = Isa> {
        let best = machine();
        Isa::ALL.iter().copied().filter(move |&i| i <= best)
    }

    /// The levels of this build this machine cannot run (tests name them).
    pub fn unavailable() -> impl Iterator<Item = Isa> {
        let best = machine();
        Isa::ALL.iter().copied().filter(move |&i| i > best)
    }

    /// The level's `DIFFREFINER_ISA` name.
    pub const fn name(self) -> &'static str {
        match self {
            Isa::Portable => "portable",
            Isa::Dsp => "dsp",
            Isa::Neon => "neon",
            Isa::Sdot => "sdot",
            Isa::Sse2 => "sse2",
            Isa::Avx2 => "avx2",
            Isa::AvxVnni => "vnni",
        }
    }

    /// The level of this build named `name` (see [`Isa::name`]).
    pub fn from_name(name: &str) -> Option<Isa> {
        Isa::ALL.iter().copied().find(|i| i.name() == name)
    }
}

impl core::fmt::Display for Isa {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str(self.name())
    }
}

/// Why a `DIFFREFINER_ISA` value was refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CapError {
    /// Not the name of a level of this build (`Isa::ALL`).
    Unknown,
    /// A level of this build the machine cannot run (its best is given):
    /// running below it would test or time a level other than the one asked.
    NotOnThisMachine(Isa),
}

impl core::fmt::Display for CapError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            CapError::Unknown => {
                f.write_str("unknown instruction-set level; this build has:")?;
                for i in Isa::ALL {
                    write!(f, " {i}")?;
                }
                Ok(())
            }
            CapError::NotOnThisMachine(best) => {
                write!(f, "this machine cannot run it (its best level is {best})")
            }
        }
    }
}

/// The level every kernel uses: the machine's best ([`machine`]), lowered
/// by the cap ([`set_cap`]) when one is set.
#[inline]
pub fn detected() -> Isa {
    let m = imp::detected();
    match cap() {
        Some(c) if c < m => c,
        _ => m,
    }
}

/// The best level this machine supports (cached after the first call),
/// whatever the cap.
#[inline]
pub fn machine() -> Isa {
    imp::detected()
}

/// 0: no cap; else `1 + position in Isa::ALL`.
static CAP: core::sync::atomic::AtomicU8 = core::sync::atomic::AtomicU8::new(0);

/// Caps the level the kernels use at `cap` (`None`: the machine's best) and
/// returns the level now in use. Outputs are the same bytes at every level:
/// only speed changes, so changing it while other threads plan is harmless.
pub fn set_cap(cap: Option<Isa>) -> Isa {
    let code = cap
        .and_then(|c| Isa::ALL.iter().position(|&i| i == c))
        .map_or(0, |p| p as u8 + 1);
    CAP.store(code, core::sync::atomic::Ordering::Relaxed);
    detected()
}

/// The cap set by [`set_cap`], if any.
pub fn cap() -> Option<Isa> {
    let c = CAP.load(core::sync::atomic::Ordering::Relaxed);
    (c as usize)
        .checked_sub(1)
        .and_then(|p| Isa::ALL.get(p).copied())
}

/// Applies a `DIFFREFINER_ISA` value (`None` or empty: unset, no cap) and
/// returns the level now in use; an unknown level, or one this machine
/// cannot run, is refused and leaves the cap as it was.
pub fn cap_from_env_value(value: Option<&str>) -> Result<Isa, CapError> {
    let Some(v) = value.map(str::trim).filter(|v| !v.is_empty()) else {
        return Ok(set_cap(None));
    };
    let want = Isa::from_name(v).ok_or(CapError::Unknown)?;
    if want > machine() {
        return Err(CapError::NotOnThisMachine(machine()));
    }
    Ok(set_cap(Some(want)))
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
        // SAFETY: `detected()` is at most `machine()`, which saw AVX2 in
        // cpuid (and the OS saving YMM state).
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
            // Not a level of x86_64 builds (never probed).
            Isa::Portable | Isa::Dsp | Isa::Neon | Isa::Sdot => 1,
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

/// Arm with the DSP extension: a build-time level (M-profile cores have
/// no feature registers a library could read portably).
#[cfg(diffrefiner_arm_dsp)]
mod imp {
    use super::Isa;

    #[inline]
    pub(super) fn detected() -> Isa {
        Isa::Dsp
    }
}

/// aarch64 with NEON (the baseline of these targets), and `sdot` where
/// `ID_AA64ISAR0_EL1.DP` says the CPU has it: read once and cached. Linux
/// (since 4.11) emulates the register read for user space, QEMU's user
/// mode does too; bare-metal code at EL1 or above reads it directly. A
/// bare-metal planner at EL0 without such emulation would trap on the
/// read: it must run at EL1.
#[cfg(diffrefiner_neon)]
mod imp {
    use super::Isa;
    use core::sync::atomic::{AtomicU8, Ordering};

    /// 0: not yet detected; 1: NEON; 2: NEON + dot product.
    static CACHE: AtomicU8 = AtomicU8::new(0);

    #[inline]
    pub(super) fn detected() -> Isa {
        let mut c = CACHE.load(Ordering::Relaxed);
        if c == 0 {
            c = if probe() { 2 } else { 1 };
            CACHE.store(c, Ordering::Relaxed);
        }
        if c == 2 {
            Isa::Sdot
        } else {
            Isa::Neon
        }
    }

    /// `ID_AA64ISAR0_EL1` bits 47:44 (DP) ≥ 1: `sdot` / `udot`.
    #[cfg(not(miri))]
    fn probe() -> bool {
        let isar0: u64;
        // SAFETY: reads a system register, no memory; readable at EL1 and,
        // emulated by Linux and QEMU user mode, at EL0 (see above).
        #[allow(unsafe_code)]
        unsafe {
            core::arch::asm!("mrs {0}, ID_AA64ISAR0_EL1", out(reg) isar0,
                options(nomem, nostack, preserves_flags));
        }
        (isar0 >> 44) & 0xf >= 1
    }

    #[cfg(miri)]
    fn probe() -> bool {
        false
    }
}

#[cfg(not(any(target_arch = "x86_64", diffrefiner_arm_dsp, diffrefiner_neon)))]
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
        let a = machine();
        assert_eq!(a, machine());
        assert!(Isa::available().any(|i| i == Isa::Portable));
        assert_eq!(Isa::available().last(), Some(a));
        assert_eq!(
            Isa::available().count() + Isa::unavailable().count(),
            Isa::ALL.len()
        );
        #[cfg(target_arch = "x86_64")]
        assert!(a >= Isa::Sse2);
    }

    /// The cap lowers the level in use, never raises it, and names parse
    /// back. (The only test of this binary that sets the cap: other tests
    /// read `detected()` for speed only.)
    #[test]
    fn the_cap_lowers_the_level_and_names_round_trip() {
        for &i in Isa::ALL {
            assert_eq!(Isa::from_name(i.name()), Some(i));
        }
        assert_eq!(Isa::from_name("AVX2"), None);
        let before = cap();
        for i in Isa::available() {
            assert_eq!(set_cap(Some(i)), i);
            assert_eq!(detected(), i);
            assert_eq!(cap(), Some(i));
        }
        for i in Isa::unavailable() {
            // Capped above the machine: the machine's best.
            assert_eq!(set_cap(Some(i)), machine());
            assert_eq!(
                cap_from_env_value(Some(i.name())),
                Err(CapError::NotOnThisMachine(machine()))
            );
        }
        assert_eq!(cap_from_env_value(Some("portable")), Ok(Isa::Portable));
        assert_eq!(cap_from_env_value(Some("fast")), Err(CapError::Unknown));
        assert_eq!(detected(), Isa::Portable, "a refused value keeps the cap");
        assert_eq!(cap_from_env_value(Some("")), Ok(machine()));
        assert_eq!(cap_from_env_value(None), Ok(machine()));
        assert_eq!(cap(), None);
        set_cap(before);
    }

    // The agreement with std's `is_x86_feature_detected!` is checked in
    // tests/isa.rs (std is not available here).
}
