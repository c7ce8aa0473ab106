//! The float functions the limiter needs, cheap on every target and without `std`.
//!
//! `libm` computes them in software everywhere; its `floor` and `ceil` are calls that
//! dominated the limiter's cost on x86-64, and its `sqrt` on 32-bit ARM is a bit-by-bit
//! integer routine even where the FPU has a square root. Here:
//!
//! - [`floor`] and [`ceil`] round by adding and removing 2^52: a few FPU operations,
//!   exact for every input (beyond 2^52 a double is an integer).
//! - [`sqrt_estimate`] is only ever used to *guess* a step count, which the caller then
//!   checks against the exact predicate and corrects (see [`crate::braking`]): it needs a
//!   relative error far below the reciprocal of any count, not correct rounding.
//!
//! With the feature `fpv5` on 32-bit ARM (a Cortex-M7 with the double-precision FPU,
//! built with `-C target-cpu=cortex-m7`) each of them is the one FPv5 instruction made for
//! it, `VRINTM`, `VRINTP` or `VSQRT.F64`, by inline assembly: `core` has no `floor` and the
//! compiler cannot see one in the integer tricks above. Both ways are exact (the square
//! root is even correctly rounded), so the feature changes the cost, never a result that
//! matters.

/// Largest integer not above `x`; exact (NaN and infinities pass through).
#[cfg(not(all(feature = "fpv5", target_arch = "arm")))]
#[inline(always)]
pub(crate) fn floor(x: f64) -> f64 {
    // Below 2^52, adding and removing 2^52 (with the sign of x) rounds x to an integer:
    // no conversion, no call, a few FPU operations on every target.
    const TWO_52: f64 = 4_503_599_627_370_496.0;
    if x.abs() < TWO_52 {
        let shift = if x < 0.0 { -TWO_52 } else { TWO_52 };
        let r = (x + shift) - shift;
        if r > x { r - 1.0 } else { r }
    } else {
        // From 2^52 on every double is an integer (and NaN or an infinity stays one).
        x
    }
}

/// Smallest integer not below `x`; exact.
#[cfg(not(all(feature = "fpv5", target_arch = "arm")))]
#[inline(always)]
pub(crate) fn ceil(x: f64) -> f64 {
    -floor(-x)
}

/// Largest integer not above `x`: `VRINTM.F64`, rounding toward minus infinity.
#[cfg(all(feature = "fpv5", target_arch = "arm"))]
#[inline(always)]
pub(crate) fn floor(x: f64) -> f64 {
    let r: f64;
    // SAFETY: the feature promises an FPv5 double-precision FPU, which has VRINTM.F64; it
    // reads one register and writes another, touching no memory or stack (it may set the
    // FPSCR's cumulative exception bits, so the flags are not declared preserved).
    unsafe {
        core::arch::asm!(
            "vrintm.f64 {r}, {x}",
            r = lateout(dreg_low16) r,
            x = in(dreg_low16) x,
            options(pure, nomem, nostack)
        );
    }
    r
}

/// Smallest integer not below `x`: `VRINTP.F64`, rounding toward plus infinity.
#[cfg(all(feature = "fpv5", target_arch = "arm"))]
#[inline(always)]
pub(crate) fn ceil(x: f64) -> f64 {
    let r: f64;
    // SAFETY: as in `floor`, with VRINTP.F64.
    unsafe {
        core::arch::asm!(
            "vrintp.f64 {r}, {x}",
            r = lateout(dreg_low16) r,
            x = in(dreg_low16) x,
            options(pure, nomem, nostack)
        );
    }
    r
}

/// The square root of `x >= 0` to a relative error below `1e-12` (negative or NaN: NaN).
/// x86-64 and AArch64 have it as one instruction (`libm` uses it), and so has an FPv5
/// double-precision FPU (feature `fpv5`); elsewhere (32-bit ARM) [`sqrt_newton`].
#[inline(always)]
pub(crate) fn sqrt_estimate(x: f64) -> f64 {
    #[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
    {
        libm::sqrt(x)
    }
    #[cfg(all(feature = "fpv5", target_arch = "arm"))]
    {
        let r: f64;
        // SAFETY: as in `floor`, with VSQRT.F64 (NaN for a negative or NaN input).
        unsafe {
            core::arch::asm!(
                "vsqrt.f64 {r}, {x}",
                r = lateout(dreg_low16) r,
                x = in(dreg_low16) x,
                options(pure, nomem, nostack)
            );
        }
        r
    }
    #[cfg(not(any(
        target_arch = "x86_64",
        target_arch = "aarch64",
        all(feature = "fpv5", target_arch = "arm")
    )))]
    {
        sqrt_newton(x)
    }
}

/// The square root from a first guess that halves the exponent (within 6 %), refined by
/// four Newton steps, each of which squares the relative error: a handful of FPU
/// operations where `libm` would run an integer routine.
#[cfg_attr(
    any(
        target_arch = "x86_64",
        target_arch = "aarch64",
        all(feature = "fpv5", target_arch = "arm")
    ),
    allow(dead_code)
)]
#[inline(always)]
pub(crate) fn sqrt_newton(x: f64) -> f64 {
    if !(x > 0.0 && x < f64::INFINITY) {
        return if x == 0.0 || x == f64::INFINITY {
            x
        } else {
            f64::NAN
        };
    }
    let mut y = f64::from_bits((x.to_bits() >> 1) + 0x1FF8_0000_0000_0000);
    for _ in 0..4 {
        y = 0.5 * (y + x / y);
    }
    y
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn floor_and_ceil_are_exact() {
        let cases = [
            0.0,
            -0.0,
            0.5,
            -0.5,
            1.0,
            -1.0,
            2.999_999_999,
            -2.000_000_001,
            1e9 + 0.5,
            -1e9 - 0.5,
            2_147_483_647.5,
            -2_147_483_648.5,
            3e9 + 0.25,
            -3e15 - 0.5,
            4.5e15,
            1e300,
            -1e300,
            f64::MAX,
            f64::MIN,
            f64::MIN_POSITIVE,
            -f64::MIN_POSITIVE,
        ];
        for x in cases {
            assert_eq!(floor(x), libm::floor(x), "floor {x}");
            assert_eq!(ceil(x), libm::ceil(x), "ceil {x}");
        }
        assert!(floor(f64::NAN).is_nan());
        assert_eq!(floor(f64::INFINITY), f64::INFINITY);
        assert_eq!(ceil(f64::NEG_INFINITY), f64::NEG_INFINITY);
    }

    #[test]
    fn sqrt_estimates_are_close() {
        let mut x = 1e-300;
        while x < 1e300 {
            for m in [1.0, 1.7, 2.3, 3.9, 7.1] {
                let exact = libm::sqrt(x * m);
                for r in [sqrt_estimate(x * m), sqrt_newton(x * m)] {
                    assert!((r - exact).abs() <= 1e-12 * exact, "sqrt {}", x * m);
                }
            }
            x *= 1e7;
        }
        for f in [sqrt_estimate, sqrt_newton] {
            assert_eq!(f(0.0), 0.0);
            assert_eq!(f(f64::INFINITY), f64::INFINITY);
            assert!(f(-1.0).is_nan());
            assert!(f(f64::NAN).is_nan());
        }
    }
}
