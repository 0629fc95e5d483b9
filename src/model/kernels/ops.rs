//! Fused CPU kernels for the element-wise hot spots of the ViT: exact (erf) GELU, the
//! scaled softmax of attention and f32 -> bf16 rounding. candle's generic versions evaluate
//! erf in f64 one element at a time on one thread and apply the attention scale as a
//! separate pass; these run in parallel chunks with branch-free f32 math (erf and exp to
//! within a few 1e-7), compiled twice, for AVX-512 (chosen at run time) and for the
//! baseline, so one binary runs everywhere. Other dtypes and devices fall back to candle.

use candle_core::{CpuStorage, CustomOp1, DType, Layout, Result, Shape, Tensor};

/// Elements per parallel task: large enough to amortise scheduling, small enough to split
/// a 257 x 3072 activation across cores.
const CHUNK: usize = 1 << 14;

use std::mem::MaybeUninit;

use super::rows::{
    add_scaled_rows, assume_init_mut, gelu_erf_slice, layer_norm_row, par_fill, scaled_softmax_row_in_place,
};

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
        let x =
            contiguous_f32(s, l).ok_or_else(|| candle_core::Error::Msg("fused gelu: needs contiguous f32".into()))?;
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

struct ScaledSoftmax {
    scale: f32,
}

impl CustomOp1 for ScaledSoftmax {
    fn name(&self) -> &'static str {
        "fused-scaled-softmax"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = contiguous_f32(s, l)
            .ok_or_else(|| candle_core::Error::Msg("fused softmax: needs contiguous f32".into()))?;
        let n = l.shape().dims().last().copied().unwrap_or(1).max(1);
        let scale = self.scale;
        let out = par_fill(x.len(), n, |start, o| {
            let src = &x[start..start + n];
            for (o, &v) in o.iter_mut().zip(src) {
                o.write(v);
            }
            // SAFETY: every element was written just above.
            scaled_softmax_row_in_place(unsafe { assume_init_mut(o) }, scale)
        });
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

/// LayerNorm over the last dimension, rows in parallel.
#[derive(Clone)]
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

    /// Normalises each row of `x` (rows of the normalised width) into `out`, on this thread.
    pub(crate) fn rows(&self, x: &[f32], out: &mut [MaybeUninit<f32>]) {
        let d = self.weight.len();
        assert!(
            x.len().is_multiple_of(d) && out.len() == x.len(),
            "layer norm rows: {} values into {} for width {d}",
            x.len(),
            out.len()
        );
        for (o, x) in out.chunks_mut(d).zip(x.chunks(d)) {
            layer_norm_row(x, &self.weight, &self.bias, self.eps, o);
        }
    }

    /// As [`LayerNorm::rows`], rounded to bf16 (the input of a bf16 GEMM): each row is
    /// normalised into `row` (one row long, in L1) and rounded from there.
    #[cfg(msg_mkl)]
    pub(crate) fn rows_bf16(&self, x: &[f32], row: &mut Vec<f32>, out: &mut [u16]) {
        let d = self.weight.len();
        assert!(
            x.len().is_multiple_of(d) && out.len() == x.len(),
            "layer norm rows: {} values into {} for width {d}",
            x.len(),
            out.len()
        );
        row.resize(d, 0.0);
        for (o, x) in out.chunks_mut(d).zip(x.chunks(d)) {
            layer_norm_row(x, &self.weight, &self.bias, self.eps, super::rows::as_uninit_mut(row));
            super::rows::to_bf16(row, o);
        }
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        if x.device().is_cpu() && x.dtype() == DType::F32 && x.dim(candle_core::D::Minus1)? == self.weight.len() {
            x.contiguous()?.apply_op1_no_bwd(self)
        } else {
            candle_core::Module::forward(&self.fallback, x)
        }
    }
}

impl std::fmt::Debug for LayerNorm {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LayerNorm").field("width", &self.weight.len()).field("eps", &self.eps).finish()
    }
}

impl CustomOp1 for LayerNorm {
    fn name(&self) -> &'static str {
        "fused-layer-norm"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x =
            contiguous_f32(s, l).ok_or_else(|| candle_core::Error::Msg("layer norm: needs contiguous f32".into()))?;
        let d = self.weight.len();
        let rows = (CHUNK / d).max(1) * d;
        let out = par_fill(x.len(), rows, |start, o| self.rows(&x[start..start + o.len()], o));
        Ok((CpuStorage::F32(out), l.shape().clone()))
    }
}

/// `h + a * scale` with `scale` broadcast over the last dimension (DINOv2's layer-scaled
/// residual), one pass instead of two broadcast ops.
pub fn add_scaled(h: &Tensor, a: &Tensor, scale: &Tensor) -> Result<Tensor> {
    let d = scale.dims1()?;
    let fast = h.device().is_cpu()
        && [h.dtype(), a.dtype(), scale.dtype()].iter().all(|t| *t == DType::F32)
        && h.dims() == a.dims()
        && h.dim(candle_core::D::Minus1)? == d;
    if !fast {
        return h + a.broadcast_mul(scale)?;
    }
    h.contiguous()?.apply_op2_no_bwd(&a.contiguous()?, &AddScaled { scale: scale.to_vec1()? })
}

/// `h + a` for tensors of one shape: rows in parallel for f32 CPU tensors (candle's binary
/// ops run on one thread). Multiplying `a` by 1 is exact, so this is the plain sum.
pub fn add(h: &Tensor, a: &Tensor) -> Result<Tensor> {
    match h.dims().last() {
        Some(&d)
            if d > 0 && h.device().is_cpu() && h.dims() == a.dims() && [h.dtype(), a.dtype()] == [DType::F32; 2] =>
        {
            h.contiguous()?.apply_op2_no_bwd(&a.contiguous()?, &AddScaled { scale: vec![1.0; d] })
        }
        _ => h + a,
    }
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
    use crate::model::kernels::rows::{erf_f32, exp_f32, scaled_softmax_portable};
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
    fn softmax_rows_match_f64_at_every_tail_length() {
        for n in [1usize, 2, 15, 16, 17, 31, 257, 1370] {
            let row: Vec<f32> = (0..n).map(|i| ((i * 7919) % 211) as f32 / 7.0 - 15.0).collect();
            for scale in [0.125f32, 1.0, 40.0] {
                let max = row.iter().fold(f64::NEG_INFINITY, |a, &b| a.max(b as f64 * scale as f64));
                let e: Vec<f64> = row.iter().map(|&v| (v as f64 * scale as f64 - max).exp()).collect();
                let sum: f64 = e.iter().sum();
                let mut fast = row.clone();
                scaled_softmax_row_in_place(&mut fast, scale);
                let mut portable = row.clone();
                scaled_softmax_portable(&mut portable, scale);
                let mut avx2 = row.clone();
                #[cfg(target_arch = "x86_64")]
                if crate::model::kernels::cpu::has_avx2_fma() {
                    // SAFETY: avx2 and fma were detected just above.
                    unsafe { crate::model::kernels::rows::avx2::scaled_softmax_in_place(&mut avx2, scale) };
                } else {
                    avx2.clone_from(&portable);
                }
                for (i, want) in e.iter().map(|v| v / sum).enumerate() {
                    // f32 rounds the logit x * scale - max, so relative error grows with its
                    // size; below e^-87.3 exp saturates at f32's smallest normal instead of 0.
                    let tol = 2e-7 * (4.0 + (row[i] * scale).abs() as f64 + max.abs()) * want + 2e-38;
                    for (which, got) in [("dispatched", fast[i]), ("portable", portable[i]), ("avx2", avx2[i])] {
                        assert!((got as f64 - want).abs() <= tol, "{which} n {n} scale {scale} [{i}]: {got} vs {want}");
                    }
                }
            }
        }
    }

    #[test]
    fn add_is_the_plain_sum() {
        let h = Tensor::randn(0f32, 1.0, (3, 5, 7), &Device::Cpu).unwrap();
        let a = Tensor::randn(0f32, 1.0, (3, 5, 7), &Device::Cpu).unwrap();
        let got: Vec<f32> = add(&h, &a).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        let want: Vec<f32> = (&h + &a).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        assert_eq!(got, want);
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
        let r: Vec<f32> =
            candle_nn::ops::softmax_last_dim(&(&x * 0.125).unwrap()).unwrap().flatten_all().unwrap().to_vec1().unwrap();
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
        let diff: f32 =
            (ours - theirs).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar().unwrap();
        assert!(diff < 1e-5, "layer norm differs by {diff}");
        let a = Tensor::randn(0f32, 1.0, (5, 9, d), &Device::Cpu).unwrap();
        let fused = add_scaled(&x, &a, &w).unwrap();
        let plain = (&x + a.broadcast_mul(&w).unwrap()).unwrap();
        let diff: f32 =
            (fused - plain).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar().unwrap();
        assert!(diff < 1e-6, "scaled residual differs by {diff}");
    }
}
