//! How the process keeps memory it has freed.
//!
//! A training step allocates and frees tensors of the same few sizes, many
//! of them above glibc's mmap threshold (128 KiB, raised dynamically up to
//! 32 MiB): each such allocation maps fresh pages, which the kernel faults
//! in and zeroes, and each free unmaps them again. Keeping freed memory in
//! the heap (mmap threshold 256 MiB, trim threshold 1 GiB) lets the next
//! step reuse it; the process holds on to its peak footprint instead.

/// Raises glibc's mmap and trim thresholds for this process (other C
/// libraries: nothing to do). Call once, before the first model runs.
pub fn keep_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only sets allocator parameters; it is called before
    // any other thread allocates.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 256 << 20);
        libc::mallopt(libc::M_TRIM_THRESHOLD, 1 << 30);
        libc::mallopt(libc::M_TOP_PAD, 64 << 20);
    }
}
