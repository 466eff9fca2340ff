//! The process's allocator settings for tensor work.

/// Keeps freed memory in the heap instead of handing it back to the kernel.
///
/// Training steps and inference forwards allocate and free the same large tensors over and
/// over (tens to hundreds of MB each). By default glibc serves blocks above its mmap threshold
/// with fresh mappings and unmaps them on free, and trims the heap's top, so the next step
/// page-faults (and the kernel zeroes) every 4 KB it writes again. With the thresholds raised,
/// freed blocks are reused: on a 2-core AMD EPYC (AVX2) a MobileNetV2-Upsampling training step
/// (batch 8, 256x256) took 12% less time and a ResNet18-DeepLabv3 one (512x512) 7% less, with
/// system time down from 3.4 to 0.9 s and 8.4 to 1.8 s and peak memory within 2%. One arena
/// keeps the rayon threads' frees available to each other.
///
/// Called once per process, before large buffers exist (later calls do nothing); a no-op outside
/// glibc.
pub fn keep_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        static ONCE: std::sync::Once = std::sync::Once::new();
        ONCE.call_once(|| {
            // SAFETY: mallopt only changes allocator thresholds; it takes the allocator's lock.
            unsafe {
                libc::mallopt(libc::M_MMAP_THRESHOLD, 1 << 30);
                libc::mallopt(libc::M_TRIM_THRESHOLD, 1 << 30);
                libc::mallopt(libc::M_ARENA_MAX, 1);
            }
        });
    }
}

/// Hands the heap's free memory back to the system (glibc's `malloc_trim`), for the end of a
/// job after which the process goes on with other work; a no-op outside glibc.
pub fn release_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: malloc_trim only returns free pages of the heap to the kernel.
    unsafe {
        libc::malloc_trim(0);
    }
}
