//! Which vector instructions this CPU runs, checked once: the one place every kernel of
//! `nn::cpu` (and training's host step) asks before it picks its AVX-512, AVX2 or portable path.

#[cfg(target_arch = "x86_64")]
use std::sync::OnceLock;

/// Whether this CPU runs the AVX-512F kernels (checked once).
#[cfg(target_arch = "x86_64")]
pub fn avx512() -> bool {
    static HAS: OnceLock<bool> = OnceLock::new();
    *HAS.get_or_init(|| std::arch::is_x86_feature_detected!("avx512f"))
}

/// Whether this CPU runs the AVX-512F kernels (never, off x86-64).
#[cfg(not(target_arch = "x86_64"))]
pub fn avx512() -> bool {
    false
}

/// Whether this CPU runs the AVX2 + FMA kernels (checked once): x86-64 CPUs
/// without AVX-512, such as AMD Zen 2/3 and Intel before Skylake-SP.
#[cfg(target_arch = "x86_64")]
pub fn avx2() -> bool {
    static HAS: OnceLock<bool> = OnceLock::new();
    *HAS.get_or_init(|| std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma"))
}

/// Whether this CPU runs the AVX2 kernels (never, off x86-64).
#[cfg(not(target_arch = "x86_64"))]
pub fn avx2() -> bool {
    false
}

/// MXCSR's flush-to-zero (denormal results become zero) and denormals-are-zero (denormal
/// operands are read as zero) bits.
#[cfg(target_arch = "x86_64")]
const FTZ_DAZ: u32 = 0x8040;

/// Runs `f` on this thread with denormal `f32`/`f64` values flushed to zero (MXCSR's FTZ and
/// DAZ), then restores the thread's mode (also when `f` unwinds).
///
/// For training's tiled kernels (`super::thin`): the gradients of saturated SiLU units are
/// often below `f32::MIN_POSITIVE` (2⁻¹²⁶ ≈ 1.2e-38), and the operations whose results
/// underflow there take the core's slow path (on a Zen 3, zeroing the values already denormal
/// gained nothing; the mode did). What flushing changes is bounded: a
/// sum loses terms below 1.2e-38, and an Adam update built from a gradient or moment that small
/// is below ~1e-33 (`lr · 1.2e-38 / eps` times the bias correction; docs/TRAINING.md,
/// "Training speed and memory"). Off x86-64, and on x86-64 CPUs without AVX2 (the oldest may
/// lack DAZ, and writing a bit a CPU lacks faults), `f` runs as it is.
#[cfg(target_arch = "x86_64")]
pub fn denormals_flushed<R>(f: impl FnOnce() -> R) -> R {
    if !avx2() {
        return f();
    }
    /// Puts the saved mode back on drop.
    struct Restore(u32);
    impl Drop for Restore {
        fn drop(&mut self) {
            // SAFETY: writes back the value read from this thread's MXCSR below.
            unsafe { write_mxcsr(self.0) }
        }
    }
    let saved = read_mxcsr();
    // SAFETY: only the FTZ and DAZ bits change (every CPU with AVX2 has both); rounding and
    // exception masks stay as they were. The mode is this thread's and lasts until `Restore`
    // drops, at the end of `f`. The compiler assumes the default mode for the float code it
    // folds or moves; in the kernels run under this (arithmetic on run-time data) the only
    // difference that can make is whether a denormal value is flushed.
    unsafe { write_mxcsr(saved | FTZ_DAZ) };
    let _restore = Restore(saved);
    f()
}

/// Runs `f` (off x86-64 there is no flush mode to set).
#[cfg(not(target_arch = "x86_64"))]
pub fn denormals_flushed<R>(f: impl FnOnce() -> R) -> R {
    f()
}

/// This thread's MXCSR.
#[cfg(target_arch = "x86_64")]
fn read_mxcsr() -> u32 {
    let mut v = 0u32;
    // SAFETY: stores the 4-byte register into `v`.
    unsafe { std::arch::asm!("stmxcsr [{}]", in(reg) &mut v, options(nostack, preserves_flags)) };
    v
}

/// Sets this thread's MXCSR.
///
/// # Safety
/// `v` must be a valid MXCSR value (reserved bits zero).
#[cfg(target_arch = "x86_64")]
unsafe fn write_mxcsr(v: u32) {
    // SAFETY: the caller's contract.
    unsafe { std::arch::asm!("ldmxcsr [{}]", in(reg) &v, options(nostack, preserves_flags, readonly)) };
}

#[cfg(all(test, target_arch = "x86_64"))]
mod tests {
    use std::hint::black_box;

    /// `f32::MIN_POSITIVE / 2`, computed at run time (a denormal, or zero when flushed).
    fn half_of_the_smallest_normal() -> f32 {
        black_box(f32::MIN_POSITIVE) * black_box(0.5f32)
    }

    #[test]
    fn denormals_flush_inside_only() {
        assert!(half_of_the_smallest_normal().is_subnormal());
        if !super::avx2() {
            assert!(super::denormals_flushed(half_of_the_smallest_normal).is_subnormal(), "without AVX2 nothing is flushed");
            return;
        }
        assert_eq!(super::denormals_flushed(half_of_the_smallest_normal), 0.0);
        let denormal = black_box(f32::from_bits(1));
        assert_eq!(super::denormals_flushed(|| black_box(denormal) * black_box(4.0f32)), 0.0, "a denormal operand reads as zero");
        assert!(half_of_the_smallest_normal().is_subnormal(), "the mode is restored after");
        let unwound = std::panic::catch_unwind(|| super::denormals_flushed(|| panic!("inside")));
        assert!(unwound.is_err());
        assert!(half_of_the_smallest_normal().is_subnormal(), "the mode is restored after a panic");
    }
}
