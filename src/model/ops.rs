//! Fused CPU kernels for the two element-wise hot spots of the ViT: exact (erf) GELU and
//! the scaled softmax of attention. candle's generic versions evaluate erf in f64 one
//! element at a time on one thread and apply the attention scale as a separate pass; these
//! run in parallel chunks with f32 math of ~1 ulp accuracy, which keeps every parity test
//! within its tolerance. Other dtypes and devices fall back to candle's ops.

use candle_core::{CpuStorage, CustomOp1, DType, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

/// Elements per parallel task: large enough to amortise scheduling, small enough to split
/// a 257 x 3072 activation across cores.
const CHUNK: usize = 1 << 14;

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
        let mut out = vec![0f32; x.len()];
        out.par_chunks_mut(CHUNK).zip(x.par_chunks(CHUNK)).for_each(|(o, x)| {
            for (o, &v) in o.iter_mut().zip(x) {
                *o = 0.5 * v * (1.0 + libm::erff(v * std::f32::consts::FRAC_1_SQRT_2));
            }
        });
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
    y * f32::from_bits(((n as i32 + 127) as u32) << 23)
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
        let mut out = vec![0f32; x.len()];
        out.par_chunks_mut(n).zip(x.par_chunks(n)).for_each(|(o, row)| {
            let max = row.iter().fold(f32::NEG_INFINITY, |m, &v| m.max(v)) * scale;
            let mut sum = 0f32;
            for (o, &v) in o.iter_mut().zip(row) {
                let e = exp_f32(v * scale - max);
                *o = e;
                sum += e;
            }
            let inv = 1.0 / sum;
            for o in o.iter_mut() {
                *o *= inv;
            }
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
}
