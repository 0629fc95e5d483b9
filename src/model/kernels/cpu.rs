//! What this CPU can run: the one place the SIMD users (the row kernels, the GEMM choice,
//! the mapper's dot products in `graph/dot.rs`) ask, so a kernel set and the check that
//! guards it cannot drift apart. std caches `is_x86_feature_detected!`, so these are cheap
//! enough to call per operation.

/// AVX-512 F, BW, DQ and VL with FMA: the set the `multiversion!` wide bodies are built for.
pub fn has_avx512() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::is_x86_feature_detected!("avx512f")
            && std::is_x86_feature_detected!("avx512bw")
            && std::is_x86_feature_detected!("avx512dq")
            && std::is_x86_feature_detected!("avx512vl")
            && std::is_x86_feature_detected!("fma")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// AVX-512 Foundation alone (the explicit f32 kernels need nothing more).
pub fn has_avx512f() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::is_x86_feature_detected!("avx512f")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// AVX-512 BW (implies F): the byte and word lanes of the mapper's code dots.
pub fn has_avx512bw() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::is_x86_feature_detected!("avx512bw")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// AVX-512 BW and VNNI: the code dots in one instruction per 64 bytes.
pub fn has_avx512_vnni() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::is_x86_feature_detected!("avx512bw") && std::is_x86_feature_detected!("avx512vnni")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// AVX2 (the integer lanes of the code dots).
pub fn has_avx2() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::is_x86_feature_detected!("avx2")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// AVX2 with FMA: the tier for CPUs without AVX-512.
pub fn has_avx2_fma() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// AVX512-BF16 or AMX-BF16: bf16 products in hardware.
pub fn has_bf16() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        // std has no stable detection for amx-bf16; avx512bf16 ships on every AMX CPU.
        std::fs::read_to_string("/proc/cpuinfo")
            .map(|s| s.contains(" avx512_bf16") || s.contains(" amx_bf16"))
            .unwrap_or(false)
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// An Intel CPU (MKL runs its AVX-512 kernels on Intel CPUs only).
pub fn is_intel() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        // SAFETY: cpuid leaf 0 exists on every x86-64 CPU.
        #[allow(unused_unsafe)]
        let r = unsafe { std::arch::x86_64::__cpuid(0) };
        let mut vendor = [0u8; 12];
        for (i, w) in [r.ebx, r.edx, r.ecx].into_iter().enumerate() {
            vendor[i * 4..i * 4 + 4].copy_from_slice(&w.to_le_bytes());
        }
        &vendor == b"GenuineIntel"
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wider_sets_imply_the_narrower_ones() {
        if has_avx512() {
            assert!(has_avx512f() && has_avx512bw() && has_avx2_fma());
        }
        if has_avx512_vnni() {
            assert!(has_avx512bw());
        }
        if has_avx2_fma() {
            assert!(has_avx2());
        }
        #[cfg(target_arch = "x86_64")]
        assert_eq!(is_intel(), std::fs::read_to_string("/proc/cpuinfo").unwrap().contains("GenuineIntel"));
    }
}
