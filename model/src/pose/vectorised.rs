//! Runs the hot loops with AVX2 and FMA where the CPU has them. The loops are written to
//! auto-vectorise, but a default x86-64 build may only use SSE2; detecting the features at
//! run time keeps one portable binary.

/// Calls `f`, compiled for AVX2 + FMA when the running CPU supports them.
#[inline(always)]
pub(crate) fn run<R>(f: impl FnOnce() -> R) -> R {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
        {
            // SAFETY: the features the function is compiled for were detected just above.
            return unsafe { with_avx2_fma(f) };
        }
    }
    f()
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn with_avx2_fma<R>(f: impl FnOnce() -> R) -> R {
    f()
}
