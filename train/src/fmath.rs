//! Deterministic float math for the trainer's world, sensor and scorer.
//!
//! `f32::sin` and friends call the platform's C math library, whose results
//! may differ in the last bit between machines; generated scenes must be the
//! same bytes everywhere. So every transcendental goes through the pure-Rust
//! `libm` crate (the same one the core uses). `clippy.toml` disallows the
//! std methods so a new call cannot slip in. `sqrt`, `+ − × ÷` are exactly
//! rounded by IEEE 754 and need no replacement.

/// Deterministic transcendental functions (see the module docs).
pub trait DetMath: Copy {
    fn dsin(self) -> Self;
    fn dcos(self) -> Self;
    fn dsin_cos(self) -> (Self, Self);
    fn dtan(self) -> Self;
    fn dasin(self) -> Self;
    fn dacos(self) -> Self;
    fn datan(self) -> Self;
    fn datan2(self, x: Self) -> Self;
    fn dexp(self) -> Self;
    fn dln(self) -> Self;
    fn dlog10(self) -> Self;
    fn dpowf(self, e: Self) -> Self;
    fn dpowi(self, e: i32) -> Self;
    fn dhypot(self, o: Self) -> Self;
    fn dtanh(self) -> Self;
    fn dcbrt(self) -> Self;
}

macro_rules! impl_det {
    ($t:ty, $sin:ident, $cos:ident, $tan:ident, $asin:ident, $acos:ident, $atan:ident, $atan2:ident,
     $exp:ident, $ln:ident, $log10:ident, $pow:ident, $hypot:ident, $tanh:ident, $cbrt:ident) => {
        impl DetMath for $t {
            fn dsin(self) -> Self {
                libm::$sin(self)
            }
            fn dcos(self) -> Self {
                libm::$cos(self)
            }
            fn dsin_cos(self) -> (Self, Self) {
                (libm::$sin(self), libm::$cos(self))
            }
            fn dtan(self) -> Self {
                libm::$tan(self)
            }
            fn dasin(self) -> Self {
                libm::$asin(self)
            }
            fn dacos(self) -> Self {
                libm::$acos(self)
            }
            fn datan(self) -> Self {
                libm::$atan(self)
            }
            fn datan2(self, x: Self) -> Self {
                libm::$atan2(self, x)
            }
            fn dexp(self) -> Self {
                libm::$exp(self)
            }
            fn dln(self) -> Self {
                libm::$ln(self)
            }
            fn dlog10(self) -> Self {
                libm::$log10(self)
            }
            fn dpowf(self, e: Self) -> Self {
                libm::$pow(self, e)
            }
            fn dpowi(self, e: i32) -> Self {
                // Repeated multiplication in a fixed order: exact same result everywhere.
                let mut r: Self = 1.0;
                for _ in 0..e.unsigned_abs() {
                    r *= self;
                }
                if e < 0 {
                    1.0 / r
                } else {
                    r
                }
            }
            fn dhypot(self, o: Self) -> Self {
                libm::$hypot(self, o)
            }
            fn dtanh(self) -> Self {
                libm::$tanh(self)
            }
            fn dcbrt(self) -> Self {
                libm::$cbrt(self)
            }
        }
    };
}

impl_det!(
    f32, sinf, cosf, tanf, asinf, acosf, atanf, atan2f, expf, logf, log10f, powf, hypotf, tanhf,
    cbrtf
);
impl_det!(f64, sin, cos, tan, asin, acos, atan, atan2, exp, log, log10, pow, hypot, tanh, cbrt);

#[cfg(test)]
#[allow(clippy::disallowed_methods)] // compares against std on purpose
mod tests {
    use super::DetMath;

    #[test]
    fn agrees_with_std_within_an_ulp_or_two() {
        for i in -200..200 {
            let x = i as f32 * 0.037;
            assert!((x.dsin() - x.sin()).abs() <= 2.0 * f32::EPSILON);
            assert!((x.datan2(1.3) - x.atan2(1.3)).abs() <= 4.0 * f32::EPSILON);
            assert!((x.dexp() - x.exp()).abs() <= 4.0 * f32::EPSILON * x.exp());
        }
        assert_eq!(2.0f32.dpowi(10), 1024.0);
        assert_eq!(2.0f64.dpowi(-2), 0.25);
    }
}
