//! Where the CPU backend's parallel work runs.
//!
//! Burn's CPU backend (`flex`) splits its kernels with rayon. Called from a
//! thread outside a rayon pool, each kernel is injected into the pool and the
//! caller sleeps until a worker has run it: two thread hand-offs (futex wake
//! and wait) per tensor operation, which for a model of small tensors cost
//! more than the operations themselves. Called from a pool worker, a kernel
//! starts at once on that worker and the other workers steal parts of it
//! when they are free. So everything that runs a model runs on a worker.
//! Measured figures (before / after) are in the README's performance section.

/// Runs `f` on a worker of rayon's global pool (at once if this thread is
/// one already) and returns its result.
pub fn on_pool<R: Send>(f: impl FnOnce() -> R + Send) -> R {
    if rayon::current_thread_index().is_some() {
        f()
    } else {
        rayon::scope(|_| f())
    }
}
