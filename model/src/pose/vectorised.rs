//! The hot loops are written to auto-vectorise, but a default x86-64 build may only use
//! SSE2. Each hot function therefore has a twin compiled with AVX2 + FMA, chosen at run time
//! when the CPU has them, so one portable binary runs at full width.
//!
//! The twin must be a named function that inlines the portable body (`#[inline(always)]`):
//! a closure passed to a `#[target_feature]` function is compiled without the features
//! unless the optimiser happens to inline it.

/// Whether the AVX2 + FMA twins may run on this CPU (detected once, then cached).
#[inline]
pub(crate) fn available() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}
