//! Where the CPU backend's parallel work runs.
//!
//! Burn's CPU backend (`flex`) splits its kernels with rayon. Called from a
//! thread outside a rayon pool, each kernel is injected into the pool and the
//! caller sleeps until a worker has run it: two thread hand-offs (futex wake
//! and wait) per tensor operation, which for a model of small tensors cost
//! more than the operations themselves. Called from a pool worker, a kernel
//! starts at once on that worker and the other workers steal parts of it
//! when they are free. So everything that runs a model runs on a worker.
//!
//! Each call from outside a pool gets a pool of its own, not the global one:
//! a worker waiting inside a kernel runs whatever jobs its pool has queued,
//! so a second training queued on the same pool could run nested inside the
//! first one's kernel and wait there for a lock the first one holds (the
//! generator lock of model initialisation). Measured figures (before /
//! after) are in the README's performance section.

/// Runs `f` on a worker of a rayon pool (at once if this thread is one
/// already; on a new pool of the default size otherwise) and returns its
/// result. If no pool can be started, `f` runs on this thread.
pub fn on_pool<R: Send>(f: impl FnOnce() -> R + Send) -> R {
    if rayon::current_thread_index().is_some() {
        return f();
    }
    match rayon::ThreadPoolBuilder::new()
        .thread_name(|i| format!("vitac-worker-{i}"))
        // The main thread's stack size: commands used to run there.
        .stack_size(8 << 20)
        .build()
    {
        Ok(pool) => pool.install(f),
        Err(_) => f(),
    }
}

/// Lowers the calling thread to the lowest CPU priority (nice 19), so it
/// runs only on cycles no other thread of the machine wants. Linux sets
/// priority per thread; elsewhere this does nothing.
pub fn lowest_priority() {
    #[cfg(target_os = "linux")]
    // SAFETY: setpriority with `who = 0` changes only the calling thread's
    // nice value; it reads and writes no memory of ours.
    unsafe {
        libc::setpriority(libc::PRIO_PROCESS, 0, 19);
    }
}
