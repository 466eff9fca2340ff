//! Run-time instruction-set dispatch for memseg's own loops (the GEMMs dispatch themselves): the
//! training kernels here and the inference runtime (`memseg-runtime`) use it.
//!
//! Rust's default x86-64 target allows only SSE2, so a plain loop is compiled 4 floats wide.
//! [`multiversion!`] compiles one body three times (AVX-512, AVX2+FMA, the default) and picks
//! the widest the CPU has at each call; other architectures get the default build only. The
//! bodies do the same operations in the same order in every version, so the results do not
//! depend on the path taken.

/// Defines `fn $name(args)` whose body is compiled for AVX-512, AVX2+FMA and the baseline, and
/// dispatched on the running CPU's features.
#[macro_export]
macro_rules! multiversion {
    ($(#[$meta:meta])* $vis:vis fn $name:ident($($arg:ident: $ty:ty),* $(,)?) $body:block) => {
        $(#[$meta])*
        $vis fn $name($($arg: $ty),*) {
            #[inline(always)]
            #[allow(clippy::too_many_arguments)]
            fn body($($arg: $ty),*) $body
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f")]
                #[allow(clippy::too_many_arguments)]
                unsafe fn avx512($($arg: $ty),*) {
                    body($($arg),*)
                }
                #[target_feature(enable = "avx2,fma")]
                #[allow(clippy::too_many_arguments)]
                unsafe fn avx2($($arg: $ty),*) {
                    body($($arg),*)
                }
                if std::arch::is_x86_feature_detected!("avx512f") {
                    // SAFETY: the CPU has AVX-512F (checked just above).
                    return unsafe { avx512($($arg),*) };
                }
                if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
                    // SAFETY: the CPU has AVX2 and FMA (checked just above).
                    return unsafe { avx2($($arg),*) };
                }
            }
            body($($arg),*)
        }
    };
}
