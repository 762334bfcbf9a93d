//! Thread settings for candle on few cores.
//!
//! candle 0.11.1 runs large element-wise ops on its own spinning "barrier pool" (workers =
//! `CANDLE_NUM_THREADS` - 1), next to rayon's pool that runs gemm and this crate's ops. On
//! 2 cores the two pools' waiting threads take turns stealing the core the other needs:
//! measured on this machine's kind (busy, load 5-6), a default-preset joint training step
//! took 0.70 s with the pool and 0.40 s without it, the batch-1 forward 39-49 ms against
//! 10 ms.

/// Sets `CANDLE_NUM_THREADS=1` (element-wise ops on the calling thread; gemm, convolutions
/// and BatchNorm stay on rayon's pool) unless the caller's environment sets it.
///
/// # Safety
///
/// Writes the process environment: call it first thing in `main`, while no other thread
/// exists (none can be reading the environment concurrently).
pub unsafe fn single_threaded_elementwise() {
    if std::env::var_os("CANDLE_NUM_THREADS").is_none() {
        // SAFETY: the caller guarantees that no other thread is running.
        unsafe { std::env::set_var("CANDLE_NUM_THREADS", "1") };
    }
}
