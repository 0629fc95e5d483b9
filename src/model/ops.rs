//! Fused CPU kernels for the element-wise hot spots of the ViT: exact (erf) GELU, the
//! scaled softmax of attention and f32 -> bf16 rounding. candle's generic versions evaluate
//! erf in f64 one element at a time on one thread and apply the attention scale as a
//! separate pass; these run in parallel chunks with branch-free f32 math (erf and exp to
//! within a few 1e-7), compiled twice, for AVX-512 (chosen at run time) and for the
//! baseline, so one binary runs everywhere. Other dtypes and devices fall back to candle.

use candle_core::{CpuStorage, CustomOp1, DType, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

/// Elements per parallel task: large enough to amortise scheduling, small enough to split
/// a 257 x 3072 activation across cores.
const CHUNK: usize = 1 << 14;

use std::mem::MaybeUninit;

/// SAFETY: every element of `s` must have been written.
pub(crate) unsafe fn assume_init_mut(s: &mut [MaybeUninit<f32>]) -> &mut [f32] {
    &mut *(s as *mut [MaybeUninit<f32>] as *mut [f32])
}

/// An initialised slice seen as writable-uninitialised: sound, since only f32 values are
/// ever written through it.
#[cfg(feature = "mkl")]
pub(crate) fn as_uninit_mut(s: &mut [f32]) -> &mut [MaybeUninit<f32>] {
    // SAFETY: same layout; MaybeUninit<f32> places no requirement on the contents.
    unsafe { &mut *(s as *mut [f32] as *mut [MaybeUninit<f32>]) }
}

/// A `len`-long Vec whose chunks of `chunk` values are written in parallel by `fill(start,
/// chunk)`, which must write every element of its chunk: the output is never zeroed first.
pub(crate) fn par_fill(len: usize, chunk: usize, fill: impl Fn(usize, &mut [MaybeUninit<f32>]) + Sync + Send) -> Vec<f32> {
    let mut out: Vec<f32> = Vec::with_capacity(len);
    out.spare_capacity_mut()[..len].par_chunks_mut(chunk.max(1)).enumerate().for_each(|(i, c)| fill(i * chunk.max(1), c));
    // SAFETY: the chunks cover 0..len and `fill` writes all of each.
    unsafe { out.set_len(len) };
    out
}

/// Defines `fn $name` twice over: an AVX-512 build of the body, called where the CPU has
/// it, and the baseline x86-64 (or other arch) build. The bodies are plain loops that
/// LLVM vectorises for whichever target it compiles them for.
macro_rules! multiversion {
    ($(#[$meta:meta])* $vis:vis fn $name:ident($($arg:ident: $ty:ty),* $(,)?) $body:block) => {
        $(#[$meta])*
        $vis fn $name($($arg: $ty),*) {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f,avx512bw,avx512dq,avx512vl,avx2,fma")]
                unsafe fn wide($($arg: $ty),*) $body
                if std::is_x86_feature_detected!("avx512f")
                    && std::is_x86_feature_detected!("avx512bw")
                    && std::is_x86_feature_detected!("avx512dq")
                    && std::is_x86_feature_detected!("avx512vl")
                    && std::is_x86_feature_detected!("fma")
                {
                    // SAFETY: the features `wide` was compiled for were detected just above.
                    return unsafe { wide($($arg),*) };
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
    p = p * x2 + -2.954_600_0e-3;
    p = p * x2 + -1.609_603_3e-2;
    let p = x * p;
    let mut q = x2 * -1.456_607_2e-5 + -2.133_740_6e-4;
    q = q * x2 + -1.682_827e-3;
    q = q * x2 + -7.373_329_2e-3;
    q = q * x2 + -1.426_473_9e-2;
    p / q
}

multiversion! {
    fn gelu_erf_slice(x: &[f32], out: &mut [MaybeUninit<f32>]) {
        for (o, &v) in out.iter_mut().zip(x) {
            o.write(0.5 * v * (1.0 + erf_f32(v * std::f32::consts::FRAC_1_SQRT_2)));
        }
    }
}

fn contiguous_f32<'a>(s: &'a CpuStorage, l: &Layout) -> Option<&'a [f32]> {
    match (s, l.contiguous_offsets()) {
        (CpuStorage::F32(v), Some((a, b))) => Some(&v[a..b]),
        _ => None,
    }
}

struct GeluErf;

impl CustomOp1 for GeluErf {
    fn name(&self) -> &'static str {
        "fused-gelu-erf"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = contiguous_f32(s, l).ok_or_else(|| candle_core::Error::Msg("fused gelu: needs contiguous f32".into()))?;
        let out = par_fill(x.len(), CHUNK, |start, o| gelu_erf_slice(&x[start..start + o.len()], o));
        Ok((CpuStorage::F32(out), l.shape().clone()))
    }
}

/// `x * 0.5 * (1 + erf(x / sqrt 2))`, as torch's default GELU.
pub fn gelu_erf(x: &Tensor) -> Result<Tensor> {
    if x.device().is_cpu() && x.dtype() == DType::F32 && x.is_contiguous() {
        x.apply_op1_no_bwd(&GeluErf)
    } else {
        x.gelu_erf()
    }
}

/// Cephes `expf`: range reduction by ln 2, degree-5 polynomial, ~1 ulp on [-87, 88]; written
/// branch-free so the row loop vectorises.
#[inline(always)]
fn exp_f32(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    let x = x.clamp(-87.3, 88.3);
    let n = (x * LOG2E + 0.5).floor();
    let r = x - n * 0.693_359_4 - n * -2.121_944_4e-4;
    let z = r * r;
    let p = ((((1.987_569_1e-4 * r + 1.398_199_9e-3) * r + 8.333_452e-3) * r + 4.166_579_6e-2) * r + 1.666_666_5e-1) * r + 5.000_000_1e-1;
    let y = p * z + r + 1.0;
    // 2^n from n's bits: adding 1.5 * 2^23 leaves the integer n in the low mantissa bits.
    // (`n as i32` would be a saturating cast, which LLVM does not vectorise.)
    let n_bits = (n + 12_582_912.0).to_bits().wrapping_sub(0x4B40_0000);
    y * f32::from_bits(n_bits.wrapping_add(127) << 23)
}

multiversion! {
    /// `out = softmax(row * scale)` for a positive `scale`.
    pub(crate) fn scaled_softmax_row(row: &[f32], out: &mut [MaybeUninit<f32>], scale: f32) {
        // Lane-wise partial maxima and sums so the reductions vectorise too.
        const L: usize = 16;
        let mut lanes = [f32::NEG_INFINITY; L];
        let mut chunks = row.chunks_exact(L);
        for c in &mut chunks {
            for (m, &v) in lanes.iter_mut().zip(c) {
                *m = m.max(v);
            }
        }
        let max = chunks.remainder().iter().fold(lanes.iter().fold(f32::NEG_INFINITY, |a, &b| a.max(b)), |a, &b| a.max(b)) * scale;
        let mut sums = [0f32; L];
        let n = row.len();
        let whole = n - n % L;
        for (oc, rc) in out[..whole].chunks_exact_mut(L).zip(row[..whole].chunks_exact(L)) {
            for ((o, &v), s) in oc.iter_mut().zip(rc).zip(sums.iter_mut()) {
                let e = exp_f32(v * scale - max);
                o.write(e);
                *s += e;
            }
        }
        let mut sum: f32 = sums.iter().sum();
        for (o, &v) in out[whole..n].iter_mut().zip(&row[whole..]) {
            let e = exp_f32(v * scale - max);
            o.write(e);
            sum += e;
        }
        // SAFETY: every element was written by the loops above.
        let out = unsafe { assume_init_mut(&mut out[..n]) };
        let inv = 1.0 / sum;
        for o in out.iter_mut() {
            *o *= inv;
        }
    }
}

struct ScaledSoftmax {
    scale: f32,
}

impl CustomOp1 for ScaledSoftmax {
    fn name(&self) -> &'static str {
        "fused-scaled-softmax"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = contiguous_f32(s, l).ok_or_else(|| candle_core::Error::Msg("fused softmax: needs contiguous f32".into()))?;
        let n = l.shape().dims().last().copied().unwrap_or(1).max(1);
        let scale = self.scale;
        let out = par_fill(x.len(), n, |start, o| scaled_softmax_row(&x[start..start + n], o, scale));
        Ok((CpuStorage::F32(out), l.shape().clone()))
    }
}

/// `softmax(x * scale)` over the last dimension, for a positive `scale`.
pub fn scaled_softmax_last_dim(x: &Tensor, scale: f64) -> Result<Tensor> {
    if x.device().is_cpu() && x.dtype() == DType::F32 && x.is_contiguous() && scale > 0.0 {
        x.apply_op1_no_bwd(&ScaledSoftmax { scale: scale as f32 })
    } else {
        candle_nn::ops::softmax_last_dim(&(x * scale)?)
    }
}

multiversion! {
    /// `out = (row - mean) / sqrt(var + eps) * weight + bias`, mean and variance in two
    /// passes with lane-wise partial sums (as PyTorch: biased variance).
    fn layer_norm_row(row: &[f32], weight: &[f32], bias: &[f32], eps: f32, out: &mut [MaybeUninit<f32>]) {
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
    fn add_scaled_rows(h: &[f32], a: &[f32], scale: &[f32], out: &mut [MaybeUninit<f32>]) {
        for ((o, hr), ar) in out.chunks_mut(scale.len()).zip(h.chunks(scale.len())).zip(a.chunks(scale.len())) {
            for (((o, &h), &a), &s) in o.iter_mut().zip(hr).zip(ar).zip(scale) {
                o.write(h + a * s);
            }
        }
    }
}

multiversion! {
    #[cfg(feature = "mkl")]
    pub(crate) fn gelu_erf_in_place(x: &mut [f32]) {
        for v in x.iter_mut() {
            *v = 0.5 * *v * (1.0 + erf_f32(*v * std::f32::consts::FRAC_1_SQRT_2));
        }
    }
}

multiversion! {
    /// GELU, rounded to bf16 on the way out (the fused MLP's fc2 input).
    #[cfg(feature = "mkl")]
    pub(crate) fn gelu_erf_to_bf16(x: &[f32], out: &mut [u16]) {
        for (o, &v) in out.iter_mut().zip(x) {
            *o = super::gemm::bf16_bits(0.5 * v * (1.0 + erf_f32(v * std::f32::consts::FRAC_1_SQRT_2)));
        }
    }
}

/// LayerNorm over the last dimension, rows in parallel.
pub struct LayerNorm {
    weight: Vec<f32>,
    bias: Vec<f32>,
    eps: f32,
    /// candle's version, for devices and dtypes the kernel does not take.
    fallback: candle_nn::LayerNorm,
}

impl LayerNorm {
    pub fn new(weight: Tensor, bias: Tensor, eps: f64) -> Result<Self> {
        Ok(Self {
            weight: weight.to_dtype(DType::F32)?.to_vec1()?,
            bias: bias.to_dtype(DType::F32)?.to_vec1()?,
            eps: eps as f32,
            fallback: candle_nn::LayerNorm::new(weight, bias, eps),
        })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        if x.device().is_cpu() && x.dtype() == DType::F32 && x.dim(candle_core::D::Minus1)? == self.weight.len() {
            x.contiguous()?.apply_op1_no_bwd(self)
        } else {
            candle_core::Module::forward(&self.fallback, x)
        }
    }
}

impl CustomOp1 for LayerNorm {
    fn name(&self) -> &'static str {
        "fused-layer-norm"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = contiguous_f32(s, l).ok_or_else(|| candle_core::Error::Msg("layer norm: needs contiguous f32".into()))?;
        let d = self.weight.len();
        let rows = (CHUNK / d).max(1) * d;
        let out = par_fill(x.len(), rows, |start, o| {
            let x = &x[start..start + o.len()];
            for (o, x) in o.chunks_mut(d).zip(x.chunks(d)) {
                layer_norm_row(x, &self.weight, &self.bias, self.eps, o);
            }
        });
        Ok((CpuStorage::F32(out), l.shape().clone()))
    }
}

/// `h + a * scale` with `scale` broadcast over the last dimension (DINOv2's layer-scaled
/// residual), one pass instead of two broadcast ops.
pub fn add_scaled(h: &Tensor, a: &Tensor, scale: &Tensor) -> Result<Tensor> {
    let d = scale.dims1()?;
    let fast = h.device().is_cpu() && [h.dtype(), a.dtype(), scale.dtype()].iter().all(|t| *t == DType::F32) && h.dims() == a.dims() && h.dim(candle_core::D::Minus1)? == d;
    if !fast {
        return h + a.broadcast_mul(scale)?;
    }
    h.contiguous()?.apply_op2_no_bwd(&a.contiguous()?, &AddScaled { scale: scale.to_vec1()? })
}

struct AddScaled {
    scale: Vec<f32>,
}

impl candle_core::CustomOp2 for AddScaled {
    fn name(&self) -> &'static str {
        "fused-add-scaled"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let (h, a) = match (contiguous_f32(s1, l1), contiguous_f32(s2, l2)) {
            (Some(h), Some(a)) if h.len() == a.len() => (h, a),
            _ => candle_core::bail!("add_scaled: needs two contiguous f32 inputs of one shape"),
        };
        let d = self.scale.len();
        let rows = (CHUNK / d).max(1) * d;
        let out = par_fill(h.len(), rows, |start, o| {
            let end = start + o.len();
            add_scaled_rows(&h[start..end], &a[start..end], &self.scale, o)
        });
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn exp_is_accurate() {
        let mut worst = 0f64;
        for i in -8700..=8800 {
            let x = i as f32 / 100.0;
            let (got, want) = (exp_f32(x) as f64, (x as f64).exp());
            worst = worst.max(((got - want) / want).abs());
        }
        assert!(worst < 4e-7, "relative error {worst}");
    }

    #[test]
    fn erf_is_accurate() {
        let mut worst = 0f64;
        for i in -60_000..=60_000 {
            let x = i as f32 / 10_000.0;
            worst = worst.max((erf_f32(x) as f64 - libm::erf(x as f64)).abs());
        }
        assert!(worst < 5e-7, "abs error {worst}");
    }

    #[test]
    fn fused_ops_match_candle() {
        let x = Tensor::randn(0f32, 3.0, (7, 300), &Device::Cpu).unwrap();
        let a: Vec<f32> = gelu_erf(&x).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        let b: Vec<f32> = x.gelu_erf().unwrap().flatten_all().unwrap().to_vec1().unwrap();
        assert!(a.iter().zip(&b).all(|(p, q)| (p - q).abs() <= 1e-6 * (1.0 + q.abs())));
        let s: Vec<f32> = scaled_softmax_last_dim(&x, 0.125).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        let r: Vec<f32> = candle_nn::ops::softmax_last_dim(&(&x * 0.125).unwrap()).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        assert!(s.iter().zip(&r).all(|(p, q)| (p - q).abs() <= 1e-6), "softmax differs");
        // Rows sum to one even with large logits.
        let big = (Tensor::randn(0f32, 1.0, (3, 50), &Device::Cpu).unwrap() * 500.0).unwrap();
        let rows: Vec<Vec<f32>> = scaled_softmax_last_dim(&big, 1.0).unwrap().to_vec2().unwrap();
        assert!(rows.iter().all(|r| (r.iter().sum::<f32>() - 1.0).abs() < 1e-5));
    }

    #[test]
    fn layer_norm_and_scaled_residual_match_candle() {
        let d = 77;
        let x = (Tensor::randn(0f32, 2.0, (5, 9, d), &Device::Cpu).unwrap() + 3.0).unwrap();
        let w = Tensor::randn(1f32, 0.1, d, &Device::Cpu).unwrap();
        let b = Tensor::randn(0f32, 0.1, d, &Device::Cpu).unwrap();
        let ours = LayerNorm::new(w.clone(), b.clone(), 1e-6).unwrap().forward(&x).unwrap();
        let theirs = candle_core::Module::forward(&candle_nn::LayerNorm::new(w.clone(), b, 1e-6), &x).unwrap();
        let diff: f32 = (ours - theirs).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar().unwrap();
        assert!(diff < 1e-5, "layer norm differs by {diff}");
        let a = Tensor::randn(0f32, 1.0, (5, 9, d), &Device::Cpu).unwrap();
        let fused = add_scaled(&x, &a, &w).unwrap();
        let plain = (&x + a.broadcast_mul(&w).unwrap()).unwrap();
        let diff: f32 = (fused - plain).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar().unwrap();
        assert!(diff < 1e-6, "scaled residual differs by {diff}");
    }
}
