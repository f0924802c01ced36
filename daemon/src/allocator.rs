//! Allocator settings for the model's working set.
//!
//! A forward pass of the learned model allocates and frees tensors of a few hundred KiB
//! to a few MiB per operation. glibc's malloc serves blocks that large with a fresh
//! `mmap` each time and unmaps them on free, so every operation pays page faults and the
//! kernel's zeroing of the pages again (about 2,900 faults per scene of 32 targets,
//! 12,600 at 128, measured with `perf stat -e page-faults` on `lampd bench infer`).
//! Raising the mmap and trim thresholds keeps those blocks in the heap for reuse: the
//! process's memory settles at its peak working set instead of being returned and
//! faulted in again on every scene.

/// Blocks below this size come from the heap, not from their own `mmap` (32 MiB is the
/// largest value glibc accepts on 64-bit).
pub const MMAP_THRESHOLD_BYTES: i32 = 32 << 20;
/// Free memory at the top of the heap is returned to the system only above this.
pub const TRIM_THRESHOLD_BYTES: i32 = 1 << 30;
/// Extra bytes asked for each time the heap grows.
pub const TOP_PAD_BYTES: i32 = 64 << 20;

/// Applies the settings above to glibc's malloc; call it first in `main`, before any
/// thread starts. Returns whether every setting was accepted (always `false` on
/// platforms other than Linux with glibc, where it does nothing).
pub fn tune_for_tensors() -> bool {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        // SAFETY: mallopt only changes malloc's tuning parameters; it takes plain
        // integers and is called before other threads allocate.
        unsafe {
            libc::mallopt(libc::M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES) == 1
                && libc::mallopt(libc::M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES) == 1
                && libc::mallopt(libc::M_TOP_PAD, TOP_PAD_BYTES) == 1
        }
    }
    #[cfg(not(all(target_os = "linux", target_env = "gnu")))]
    {
        false
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    #[test]
    fn glibc_accepts_the_settings() {
        assert!(tune_for_tensors());
    }
}
