//! The CPU's f32 peak, measured: every rayon thread runs independent fused multiply-adds on the
//! widest vectors this CPU has. `bench --what gemm` prints it beside the GEMM rates so that each
//! rate has its physical limit next to it. A table of FMA units per core would be wrong on the
//! CPUs these machines rotate through (Zen 4 splits a 512-bit FMA in two, Zen 5 does not, and a
//! hypervisor hides the boost clock), so the peak is timed and then split into threads x lanes
//! x 2 flops x FMAs a cycle x clock, with the nominal clock from /proc/cpuinfo: the FMAs a
//! cycle it implies say how many FMA units run at that clock.

use std::time::Instant;

/// The widest f32 FMA this CPU runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FmaIsa {
    Avx512,
    Avx2,
    /// No vector FMA: `f32::mul_add`, one lane.
    Scalar,
}

impl FmaIsa {
    pub fn detect() -> Self {
        if super::cpu::has_avx512f() {
            FmaIsa::Avx512
        } else if super::cpu::has_avx2_fma() {
            FmaIsa::Avx2
        } else {
            FmaIsa::Scalar
        }
    }

    pub fn lanes(self) -> usize {
        match self {
            FmaIsa::Avx512 => 16,
            FmaIsa::Avx2 => 8,
            FmaIsa::Scalar => 1,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            FmaIsa::Avx512 => "avx512",
            FmaIsa::Avx2 => "avx2",
            FmaIsa::Scalar => "scalar",
        }
    }
}

/// What [`measure`] found.
#[derive(Clone, Debug)]
pub struct FmaPeak {
    pub isa: FmaIsa,
    pub threads: usize,
    pub gflop_per_s: f64,
    /// The clock /proc/cpuinfo reports (the TSC rate under most hypervisors).
    pub nominal_ghz: Option<f64>,
}

impl FmaPeak {
    /// FMAs a cycle per thread implied by the measured rate at the nominal clock.
    pub fn fma_per_cycle(&self) -> Option<f64> {
        let lanes_flops = (self.threads * self.isa.lanes() * 2) as f64;
        self.nominal_ghz.map(|ghz| self.gflop_per_s / (lanes_flops * ghz))
    }

    pub fn to_json(&self) -> serde_json::Value {
        serde_json::json!({
            "isa": self.isa.name(),
            "threads": self.threads,
            "lanes": self.isa.lanes(),
            "nominal_ghz": self.nominal_ghz,
            "fma_per_cycle_at_nominal": self.fma_per_cycle(),
            "gflop_per_s": self.gflop_per_s,
        })
    }
}

/// Independent accumulators per thread: enough to cover an FMA's latency (4-5 cycles) times
/// two FMA units, so the loop is bound by throughput, not by its dependency chains.
const CHAINS: usize = 16;
const MUL: f32 = 0.999_999;
const ADD: f32 = 1e-7;

/// Rounds of a measurement: the best one is the peak, since a shared machine's other tenants
/// can only take cycles away.
const ROUNDS: u32 = 5;

/// Times `seconds` (about) of FMAs on every thread of the current rayon pool at once, in
/// [`ROUNDS`] rounds, and keeps the fastest.
pub fn measure(seconds: f64) -> FmaPeak {
    let isa = FmaIsa::detect();
    let threads = rayon::current_num_threads();
    // Size the rounds from a short single-thread probe, then time all threads together.
    let probe = 200_000u64;
    let t = Instant::now();
    std::hint::black_box(fma_chains(isa, probe));
    let per_iter = t.elapsed().as_secs_f64() / probe as f64;
    let round = seconds / f64::from(ROUNDS);
    let iters = ((round / per_iter.max(1e-12)) as u64).clamp(probe, 1 << 34);
    let flops = (threads * CHAINS * isa.lanes() * 2) as f64 * iters as f64;
    let best = (0..ROUNDS)
        .map(|_| {
            let t = Instant::now();
            rayon::broadcast(|_| std::hint::black_box(fma_chains(isa, iters)));
            t.elapsed().as_secs_f64()
        })
        .fold(f64::INFINITY, f64::min);
    FmaPeak { isa, threads, gflop_per_s: flops / best / 1e9, nominal_ghz: nominal_ghz() }
}

/// `iters` rounds of acc = acc * MUL + ADD on each of the chains' lanes; returns their sum
/// (so the work is not optimised away, and so the vector bodies can be checked).
fn fma_chains(isa: FmaIsa, iters: u64) -> f32 {
    match isa {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: detect() saw AVX-512 F on this CPU.
        FmaIsa::Avx512 => unsafe { x86::avx512(iters) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: detect() saw AVX2 and FMA on this CPU.
        FmaIsa::Avx2 => unsafe { x86::avx2(iters) },
        _ => {
            let mut acc = [1.0f32; CHAINS];
            for _ in 0..iters {
                for a in acc.iter_mut() {
                    *a = a.mul_add(MUL, ADD);
                }
            }
            acc.iter().sum::<f32>() * isa.lanes() as f32
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::{CHAINS, MUL};
    use std::arch::x86_64::*;

    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn avx512(iters: u64) -> f32 {
        let (m, a) = (_mm512_set1_ps(MUL), _mm512_set1_ps(super::ADD));
        let mut acc = [_mm512_set1_ps(1.0); CHAINS];
        for _ in 0..iters {
            for x in acc.iter_mut() {
                *x = _mm512_fmadd_ps(*x, m, a);
            }
        }
        let mut s = _mm512_setzero_ps();
        for x in acc {
            s = _mm512_add_ps(s, x);
        }
        _mm512_reduce_add_ps(s)
    }

    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn avx2(iters: u64) -> f32 {
        let (m, a) = (_mm256_set1_ps(MUL), _mm256_set1_ps(super::ADD));
        let mut acc = [_mm256_set1_ps(1.0); CHAINS];
        for _ in 0..iters {
            for x in acc.iter_mut() {
                *x = _mm256_fmadd_ps(*x, m, a);
            }
        }
        let mut lanes = [0f32; 8];
        let mut s = _mm256_setzero_ps();
        for x in acc {
            s = _mm256_add_ps(s, x);
        }
        _mm256_storeu_ps(lanes.as_mut_ptr(), s);
        lanes.iter().sum()
    }
}

fn nominal_ghz() -> Option<f64> {
    let text = std::fs::read_to_string("/proc/cpuinfo").ok()?;
    parse_mhz(&text).map(|mhz| mhz / 1e3)
}

/// The first `cpu MHz` of /proc/cpuinfo.
fn parse_mhz(cpuinfo: &str) -> Option<f64> {
    cpuinfo
        .lines()
        .find(|l| l.starts_with("cpu MHz"))
        .and_then(|l| l.split(':').nth(1))
        .and_then(|v| v.trim().parse::<f64>().ok())
        .filter(|mhz| *mhz > 0.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every vector body computes what the scalar recurrence does, lane for lane, so the
    /// timed loop is the FMAs it claims to be.
    #[test]
    fn vector_bodies_match_the_scalar_recurrence() {
        let iters = 1_000u64;
        let mut one = 1.0f32;
        for _ in 0..iters {
            one = one.mul_add(MUL, ADD);
        }
        for isa in [FmaIsa::detect(), FmaIsa::Scalar] {
            let want = one * (CHAINS * isa.lanes()) as f32;
            let got = fma_chains(isa, iters);
            assert!((got - want).abs() <= 1e-4 * want, "{}: {got} vs {want}", isa.name());
        }
    }

    #[test]
    fn measured_peak_is_physical() {
        let peak = measure(0.05);
        assert!(peak.gflop_per_s > 0.1, "{peak:?}");
        // No CPU does more than 4 vector FMAs a cycle per thread; far past that, the timing
        // or the flop count is wrong (a throttled shared machine can only be lower).
        if let Some(per_cycle) = peak.fma_per_cycle() {
            assert!(per_cycle < 4.0 * 1.6, "{peak:?}: {per_cycle} FMAs a cycle");
        }
    }

    #[test]
    fn cpu_mhz_is_read_from_cpuinfo() {
        let text = "processor\t: 0\nmodel name\t: AMD EPYC\ncpu MHz\t\t: 2596.098\ncache size\t: 1024 KB\n";
        assert_eq!(parse_mhz(text), Some(2596.098));
        assert_eq!(parse_mhz("processor\t: 0\n"), None);
        assert_eq!(parse_mhz("cpu MHz\t: 0.000\n"), None);
    }
}
