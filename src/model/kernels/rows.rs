//! Slice-level CPU kernels shared by the tensor ops (`ops.rs`) and the MKL paths
//! (`gemm.rs`, `fused_layer.rs`): erf GELU, the softmax row, layer-norm rows, bf16
//! rounding. A leaf module: it imports nothing from the rest of the model, so the two
//! modules above it no longer import each other.

use rayon::prelude::*;
use std::mem::MaybeUninit;

/// SAFETY: every element of `s` must have been written.
pub(crate) unsafe fn assume_init_mut(s: &mut [MaybeUninit<f32>]) -> &mut [f32] {
    &mut *(s as *mut [MaybeUninit<f32>] as *mut [f32])
}

/// An initialised slice seen as writable-uninitialised: sound, since only f32 values are
/// ever written through it.
#[cfg(msg_mkl)]
pub(crate) fn as_uninit_mut(s: &mut [f32]) -> &mut [MaybeUninit<f32>] {
    // SAFETY: same layout; MaybeUninit<f32> places no requirement on the contents.
    unsafe { &mut *(s as *mut [f32] as *mut [MaybeUninit<f32>]) }
}

/// A `len`-long Vec whose chunks of `chunk` values are written in parallel by `fill(start,
/// chunk)`, which must write every element of its chunk: the output is never zeroed first.
pub(crate) fn par_fill(
    len: usize,
    chunk: usize,
    fill: impl Fn(usize, &mut [MaybeUninit<f32>]) + Sync + Send,
) -> Vec<f32> {
    let mut out: Vec<f32> = Vec::with_capacity(len);
    out.spare_capacity_mut()[..len]
        .par_chunks_mut(chunk.max(1))
        .enumerate()
        .for_each(|(i, c)| fill(i * chunk.max(1), c));
    // SAFETY: the chunks cover 0..len and `fill` writes all of each.
    unsafe { out.set_len(len) };
    out
}

/// Defines `fn $name` three times over: an AVX-512 build of the body, an AVX2 build for
/// the CPUs without AVX-512 (most AMD before Zen 4, Intel client parts), and the baseline
/// x86-64 (or other arch) build. The bodies are plain loops that LLVM vectorises for
/// whichever target it compiles them for; Rust never contracts `a * b + c` into an FMA nor
/// reorders float sums, so the three builds give the same bits.
macro_rules! multiversion {
    ($(#[$meta:meta])* $vis:vis fn $name:ident($($arg:ident: $ty:ty),* $(,)?) $body:block) => {
        $(#[$meta])*
        $vis fn $name($($arg: $ty),*) {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f,avx512bw,avx512dq,avx512vl,avx2,fma")]
                unsafe fn wide($($arg: $ty),*) $body
                if $crate::model::kernels::cpu::has_avx512() {
                    // SAFETY: the features `wide` was compiled for were detected just above.
                    return unsafe { wide($($arg),*) };
                }
                #[target_feature(enable = "avx2,fma")]
                unsafe fn avx2($($arg: $ty),*) $body
                if $crate::model::kernels::cpu::has_avx2_fma() {
                    // SAFETY: the features `avx2` was compiled for were detected just above.
                    return unsafe { avx2($($arg),*) };
                }
            }
            $body
        }
    };
}
pub(crate) use multiversion;

/// erf(x) as a rational function of x (odd degree-13 over even degree-8 polynomials on
/// [-4, 4], saturating beyond); max error ~2e-7 against f64 erf, and branch-free so it
/// vectorises. Coefficients are Eigen's `generic_fast_erf_float`.
#[inline(always)]
pub(crate) fn erf_f32(x: f32) -> f32 {
    let x = x.clamp(-4.0, 4.0);
    let x2 = x * x;
    let mut p = x2 * -2.726_142_3e-10 + 2.770_681_4e-8;
    p = p * x2 + -2.101_024_1e-6;
    p = p * x2 + -5.692_506_4e-5;
    p = p * x2 + -7.349_906_3e-4;
    p = p * x2 + -2.954_6e-3;
    p = p * x2 + -1.609_603_3e-2;
    let p = x * p;
    let mut q = x2 * -1.456_607_2e-5 + -2.133_740_6e-4;
    q = q * x2 + -1.682_827e-3;
    q = q * x2 + -7.373_329_2e-3;
    q = q * x2 + -1.426_473_9e-2;
    p / q
}

multiversion! {
    pub(crate) fn gelu_erf_slice(x: &[f32], out: &mut [MaybeUninit<f32>]) {
        for (o, &v) in out.iter_mut().zip(x) {
            o.write(0.5 * v * (1.0 + erf_f32(v * std::f32::consts::FRAC_1_SQRT_2)));
        }
    }
}

/// Cephes `expf`: range reduction by ln 2, degree-5 polynomial, ~1 ulp on [-87, 88]; written
/// branch-free so the row loop vectorises.
#[inline(always)]
pub(crate) fn exp_f32(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    let x = x.clamp(-87.3, 88.3);
    let n = (x * LOG2E + 0.5).floor();
    let r = x - n * EXP_LN2_HI - n * EXP_LN2_LO;
    let z = r * r;
    let p =
        ((((EXP_POLY[0] * r + EXP_POLY[1]) * r + EXP_POLY[2]) * r + EXP_POLY[3]) * r + EXP_POLY[4]) * r + EXP_POLY[5];
    let y = p * z + r + 1.0;
    // 2^n from n's bits: adding 1.5 * 2^23 leaves the integer n in the low mantissa bits.
    // (`n as i32` would be a saturating cast, which LLVM does not vectorise.)
    let n_bits = (n + 12_582_912.0).to_bits().wrapping_sub(0x4B40_0000);
    y * f32::from_bits(n_bits.wrapping_add(127) << 23)
}

/// ln 2 split so that `n * EXP_LN2_HI` is exact for the n of f32's range (Cephes).
const EXP_LN2_HI: f32 = 0.693_359_4;
const EXP_LN2_LO: f32 = -2.121_944_4e-4;
/// Cephes' minimax polynomial for (e^r - 1 - r) / r^2 on |r| <= ln2 / 2, highest degree first.
const EXP_POLY: [f32; 6] = [1.987_569_1e-4, 1.398_199_9e-3, 8.333_452e-3, 4.166_579_6e-2, 1.666_666_5e-1, 5e-1];

/// `row = softmax(row * scale)` in place, for a positive `scale`: explicit AVX-512 (FMA,
/// masked tail) where the CPU has it, else a portable loop with the same polynomial.
pub(crate) fn scaled_softmax_row_in_place(row: &mut [f32], scale: f32) {
    #[cfg(target_arch = "x86_64")]
    if super::cpu::has_avx512f() {
        // SAFETY: avx512f was detected just above.
        return unsafe { avx512::scaled_softmax_in_place(row, scale) };
    }
    #[cfg(target_arch = "x86_64")]
    if super::cpu::has_avx2_fma() {
        // SAFETY: avx2 and fma were detected just above.
        return unsafe { avx2::scaled_softmax_in_place(row, scale) };
    }
    scaled_softmax_portable(row, scale)
}

pub(crate) fn scaled_softmax_portable(row: &mut [f32], scale: f32) {
    let max = row.iter().fold(f32::NEG_INFINITY, |a, &b| a.max(b)) * scale;
    let mut sum = 0f32;
    for v in row.iter_mut() {
        *v = exp_f32(*v * scale - max);
        sum += *v;
    }
    let inv = 1.0 / sum;
    row.iter_mut().for_each(|v| *v *= inv);
}

#[cfg(target_arch = "x86_64")]
mod avx512 {
    //! The softmax row in AVX-512 intrinsics: LLVM's auto-vectorised loop could not use FMA
    //! (Rust never contracts a * b + c) and ran the 257-long rows' tail scalar.
    use super::{EXP_LN2_HI, EXP_LN2_LO, EXP_POLY};
    use std::arch::x86_64::*;

    /// Cephes expf on 16 lanes, 2^n applied by `scalef` (exact, no bit tricks).
    #[inline(always)]
    unsafe fn exp(x: __m512) -> __m512 {
        let x = _mm512_min_ps(_mm512_max_ps(x, _mm512_set1_ps(-87.3)), _mm512_set1_ps(88.3));
        let n = _mm512_roundscale_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(_mm512_mul_ps(
            x,
            _mm512_set1_ps(std::f32::consts::LOG2_E),
        ));
        let r = _mm512_fnmadd_ps(n, _mm512_set1_ps(EXP_LN2_HI), x);
        let r = _mm512_fnmadd_ps(n, _mm512_set1_ps(EXP_LN2_LO), r);
        let mut p = _mm512_set1_ps(EXP_POLY[0]);
        for c in &EXP_POLY[1..] {
            p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(*c));
        }
        let y = _mm512_add_ps(_mm512_fmadd_ps(p, _mm512_mul_ps(r, r), r), _mm512_set1_ps(1.0));
        _mm512_scalef_ps(y, n)
    }

    /// SAFETY: the CPU must have avx512f.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn scaled_softmax_in_place(row: &mut [f32], scale: f32) {
        const L: usize = 16;
        let (full, tail) = (row.len() / L, row.len() % L);
        let mask: __mmask16 = ((1u32 << tail) - 1) as __mmask16;
        let p = row.as_mut_ptr();
        // SAFETY (all loads and stores): lanes i * 16 .. i * 16 + 16 for i < full are in
        // the row, and the masked tail touches only the `tail` lanes after them.
        let mut vmax = _mm512_set1_ps(f32::NEG_INFINITY);
        for i in 0..full {
            vmax = _mm512_max_ps(vmax, _mm512_loadu_ps(p.add(i * L)));
        }
        if tail > 0 {
            vmax = _mm512_mask_max_ps(vmax, mask, vmax, _mm512_maskz_loadu_ps(mask, p.add(full * L)));
        }
        let neg_max = _mm512_set1_ps(-_mm512_reduce_max_ps(vmax) * scale);
        let vscale = _mm512_set1_ps(scale);
        let mut vsum = _mm512_setzero_ps();
        for i in 0..full {
            let e = exp(_mm512_fmadd_ps(_mm512_loadu_ps(p.add(i * L)), vscale, neg_max));
            _mm512_storeu_ps(p.add(i * L), e);
            vsum = _mm512_add_ps(vsum, e);
        }
        if tail > 0 {
            let e = exp(_mm512_fmadd_ps(_mm512_maskz_loadu_ps(mask, p.add(full * L)), vscale, neg_max));
            _mm512_mask_storeu_ps(p.add(full * L), mask, e);
            vsum = _mm512_mask_add_ps(vsum, mask, vsum, e);
        }
        let inv = _mm512_set1_ps(1.0 / _mm512_reduce_add_ps(vsum));
        for i in 0..full {
            _mm512_storeu_ps(p.add(i * L), _mm512_mul_ps(_mm512_loadu_ps(p.add(i * L)), inv));
        }
        if tail > 0 {
            _mm512_mask_storeu_ps(
                p.add(full * L),
                mask,
                _mm512_mul_ps(_mm512_maskz_loadu_ps(mask, p.add(full * L)), inv),
            );
        }
    }
}

#[cfg(target_arch = "x86_64")]
pub(crate) mod avx2 {
    //! The softmax row in AVX2 + FMA intrinsics for CPUs without AVX-512: the portable
    //! loop's running sum keeps LLVM from vectorising it.
    use super::{EXP_LN2_HI, EXP_LN2_LO, EXP_POLY};
    use std::arch::x86_64::*;

    /// Cephes expf on 8 lanes; 2^n built from n's bits (n is within [-126, 127] after the
    /// clamp, so the exponent field never wraps).
    #[inline(always)]
    unsafe fn exp(x: __m256) -> __m256 {
        let x = _mm256_min_ps(_mm256_max_ps(x, _mm256_set1_ps(-87.3)), _mm256_set1_ps(88.3));
        let n = _mm256_round_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(_mm256_mul_ps(
            x,
            _mm256_set1_ps(std::f32::consts::LOG2_E),
        ));
        let r = _mm256_fnmadd_ps(n, _mm256_set1_ps(EXP_LN2_HI), x);
        let r = _mm256_fnmadd_ps(n, _mm256_set1_ps(EXP_LN2_LO), r);
        let mut p = _mm256_set1_ps(EXP_POLY[0]);
        for c in &EXP_POLY[1..] {
            p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(*c));
        }
        let y = _mm256_add_ps(_mm256_fmadd_ps(p, _mm256_mul_ps(r, r), r), _mm256_set1_ps(1.0));
        let pow2 = _mm256_slli_epi32::<23>(_mm256_add_epi32(_mm256_cvtps_epi32(n), _mm256_set1_epi32(127)));
        _mm256_mul_ps(y, _mm256_castsi256_ps(pow2))
    }

    fn horizontal(v: __m256, f: impl Fn(f32, f32) -> f32) -> f32 {
        let mut lanes = [0f32; 8];
        // SAFETY: `lanes` is 8 f32 long.
        unsafe { _mm256_storeu_ps(lanes.as_mut_ptr(), v) };
        lanes.into_iter().reduce(f).unwrap_or(0.0)
    }

    /// SAFETY: the CPU must have avx2 and fma.
    #[target_feature(enable = "avx2,fma")]
    pub(crate) unsafe fn scaled_softmax_in_place(row: &mut [f32], scale: f32) {
        const L: usize = 8;
        let (full, tail) = (row.len() / L, row.len() % L);
        // Lane i of the tail mask is set (sign bit) where i < tail.
        let mask = _mm256_cmpgt_epi32(_mm256_set1_epi32(tail as i32), _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7));
        let p = row.as_mut_ptr();
        // SAFETY (all loads and stores): lanes i * 8 .. i * 8 + 8 for i < full are in the
        // row, and the masked tail touches only the `tail` lanes after them.
        let neg_inf = _mm256_set1_ps(f32::NEG_INFINITY);
        let mut vmax = neg_inf;
        for i in 0..full {
            vmax = _mm256_max_ps(vmax, _mm256_loadu_ps(p.add(i * L)));
        }
        if tail > 0 {
            let t = _mm256_maskload_ps(p.add(full * L), mask);
            vmax = _mm256_max_ps(vmax, _mm256_blendv_ps(neg_inf, t, _mm256_castsi256_ps(mask)));
        }
        let neg_max = _mm256_set1_ps(-horizontal(vmax, f32::max) * scale);
        let vscale = _mm256_set1_ps(scale);
        let mut vsum = _mm256_setzero_ps();
        for i in 0..full {
            let e = exp(_mm256_fmadd_ps(_mm256_loadu_ps(p.add(i * L)), vscale, neg_max));
            _mm256_storeu_ps(p.add(i * L), e);
            vsum = _mm256_add_ps(vsum, e);
        }
        if tail > 0 {
            let e = exp(_mm256_fmadd_ps(_mm256_maskload_ps(p.add(full * L), mask), vscale, neg_max));
            _mm256_maskstore_ps(p.add(full * L), mask, e);
            vsum = _mm256_add_ps(vsum, _mm256_and_ps(e, _mm256_castsi256_ps(mask)));
        }
        let inv = _mm256_set1_ps(1.0 / horizontal(vsum, |a, b| a + b));
        for i in 0..full {
            _mm256_storeu_ps(p.add(i * L), _mm256_mul_ps(_mm256_loadu_ps(p.add(i * L)), inv));
        }
        if tail > 0 {
            let t = _mm256_maskload_ps(p.add(full * L), mask);
            _mm256_maskstore_ps(p.add(full * L), mask, _mm256_mul_ps(t, inv));
        }
    }
}

multiversion! {
    /// `out = (row - mean) / sqrt(var + eps) * weight + bias`, mean and variance in two
    /// passes with lane-wise partial sums (as PyTorch: biased variance).
    pub(crate) fn layer_norm_row(row: &[f32], weight: &[f32], bias: &[f32], eps: f32, out: &mut [MaybeUninit<f32>]) {
        const L: usize = 16;
        let n = row.len() as f32;
        let lane_sum = |f: &dyn Fn(f32) -> f32| -> f32 {
            let mut acc = [0f32; L];
            let mut chunks = row.chunks_exact(L);
            for c in &mut chunks {
                for (a, &v) in acc.iter_mut().zip(c) {
                    *a += f(v);
                }
            }
            acc.iter().sum::<f32>() + chunks.remainder().iter().map(|&v| f(v)).sum::<f32>()
        };
        let mean = lane_sum(&|v| v) / n;
        let var = lane_sum(&|v| (v - mean) * (v - mean)) / n;
        let inv = 1.0 / (var + eps).sqrt();
        for (((o, &v), &w), &b) in out.iter_mut().zip(row).zip(weight).zip(bias) {
            o.write((v - mean) * inv * w + b);
        }
    }
}

multiversion! {
    /// `out = h + a * scale` row by row (`scale` is one row long).
    pub(crate) fn add_scaled_rows(h: &[f32], a: &[f32], scale: &[f32], out: &mut [MaybeUninit<f32>]) {
        for ((o, hr), ar) in out.chunks_mut(scale.len()).zip(h.chunks(scale.len())).zip(a.chunks(scale.len())) {
            for (((o, &h), &a), &s) in o.iter_mut().zip(hr).zip(ar).zip(scale) {
                o.write(h + a * s);
            }
        }
    }
}

multiversion! {
    /// `max(x, 0)`, NaN kept (as torch's relu).
    #[cfg(msg_mkl)]
    pub(crate) fn relu_in_place(x: &mut [f32]) {
        for v in x.iter_mut() {
            // `<` rather than `max`: NaN stays NaN, as in torch.
            if *v < 0.0 {
                *v = 0.0;
            }
        }
    }
}

multiversion! {
    #[cfg(msg_mkl)]
    pub(crate) fn gelu_erf_in_place(x: &mut [f32]) {
        for v in x.iter_mut() {
            *v = 0.5 * *v * (1.0 + erf_f32(*v * std::f32::consts::FRAC_1_SQRT_2));
        }
    }
}

multiversion! {
    /// GELU, rounded to bf16 on the way out (the fused MLP's fc2 input).
    #[cfg(msg_mkl)]
    pub(crate) fn gelu_erf_to_bf16(x: &[f32], out: &mut [u16]) {
        for (o, &v) in out.iter_mut().zip(x) {
            *o = bf16_bits(0.5 * v * (1.0 + erf_f32(v * std::f32::consts::FRAC_1_SQRT_2)));
        }
    }
}

multiversion! {
    /// `out = bf16(x + bias)` row by row (`bias` is one row long): a bf16 projection's bias
    /// added on its way to bf16, rather than written into the GEMM's output first.
    #[cfg(msg_mkl)]
    pub(crate) fn bias_to_bf16_rows(x: &[f32], bias: &[f32], out: &mut [u16]) {
        for (o, x) in out.chunks_mut(bias.len()).zip(x.chunks(bias.len())) {
            for ((o, &v), &b) in o.iter_mut().zip(x).zip(bias) {
                *o = bf16_bits(v + b);
            }
        }
    }
}

multiversion! {
    /// GELU of `x + bias` row by row, rounded to bf16 (fc1's bias, GELU and fc2's input).
    #[cfg(msg_mkl)]
    pub(crate) fn gelu_erf_bias_to_bf16_rows(x: &[f32], bias: &[f32], out: &mut [u16]) {
        for (o, x) in out.chunks_mut(bias.len()).zip(x.chunks(bias.len())) {
            for ((o, &v), &b) in o.iter_mut().zip(x).zip(bias) {
                let v = v + b;
                *o = bf16_bits(0.5 * v * (1.0 + erf_f32(v * std::f32::consts::FRAC_1_SQRT_2)));
            }
        }
    }
}

multiversion! {
    /// `out = h + (a + bias) * scale` row by row: a projection's bias and the layer-scaled
    /// residual in one pass.
    #[cfg(msg_mkl)]
    pub(crate) fn add_biased_scaled_rows(h: &[f32], a: &[f32], bias: &[f32], scale: &[f32], out: &mut [MaybeUninit<f32>]) {
        let n = scale.len();
        for ((o, hr), ar) in out.chunks_mut(n).zip(h.chunks(n)).zip(a.chunks(n)) {
            for ((((o, &h), &a), &b), &s) in o.iter_mut().zip(hr).zip(ar).zip(bias).zip(scale) {
                o.write(h + (a + b) * s);
            }
        }
    }
}

multiversion! {
    /// `x += bias` row by row.
    #[cfg(msg_mkl)]
    pub(crate) fn add_bias_rows_in_place(x: &mut [f32], bias: &[f32]) {
        for r in x.chunks_mut(bias.len()) {
            for (v, &b) in r.iter_mut().zip(bias) {
                *v += b;
            }
        }
    }
}

/// f32 -> bf16 bits, round to nearest even; NaN stays NaN.
#[inline(always)]
pub fn bf16_bits(x: f32) -> u16 {
    let b = x.to_bits();
    let round = 0x7fff + ((b >> 16) & 1);
    let rounded = (b.wrapping_add(round) >> 16) as u16;
    // A select, not a branch, so the conversion loops vectorise.
    if x.is_nan() {
        ((b >> 16) | 0x40) as u16
    } else {
        rounded
    }
}

multiversion! {
    pub fn to_bf16(src: &[f32], dst: &mut [u16]) {
        for (d, &s) in dst.iter_mut().zip(src) {
            *d = bf16_bits(s);
        }
    }
}
