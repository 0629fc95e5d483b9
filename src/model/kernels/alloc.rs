//! glibc malloc tuning for the model's working set. Activations of tens of MB are above
//! glibc's mmap threshold, so every layer maps fresh pages and unmaps them again: the kernel
//! zeroes and faults in ~1 GB per ViT-B batch of 8, about a tenth of the forward time.
//! Raising the thresholds keeps freed blocks in the heap for the next layer to reuse.

/// Applies the tuning once; a no-op outside glibc. Returns whether it was applied.
pub fn keep_large_blocks() -> bool {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        extern "C" {
            fn mallopt(param: i32, value: i32) -> i32;
        }
        const M_TRIM_THRESHOLD: i32 = -1;
        const M_MMAP_THRESHOLD: i32 = -3;
        // 1 GiB: above any single activation; trimming only past 2 GiB of free heap.
        // SAFETY: mallopt takes two ints and only changes allocator parameters.
        unsafe { mallopt(M_MMAP_THRESHOLD, 1 << 30) == 1 && mallopt(M_TRIM_THRESHOLD, i32::MAX) == 1 }
    }
    #[cfg(not(all(target_os = "linux", target_env = "gnu")))]
    {
        false
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn tuning_applies_on_glibc() {
        let applied = super::keep_large_blocks();
        assert_eq!(applied, cfg!(all(target_os = "linux", target_env = "gnu")));
        // Allocation still works after it, large and small.
        let v = vec![1u8; 64 << 20];
        assert_eq!(v.iter().map(|&b| b as usize).sum::<usize>(), 64 << 20);
    }
}
