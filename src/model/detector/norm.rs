//! The detector's `nn.LayerNorm`: candle_nn's `layer_norm` checkpoint names (`weight`, `bias`)
//! run by the project's row-parallel kernel ([`crate::model::kernels::ops::LayerNorm`]), which the
//! backbone uses too, on f32 CPU tensors; other devices and dtypes keep candle_nn's. And the
//! neck's `nn.GroupNorm`, whose statistics are sums over whole feature maps.

use candle_core::{DType, Device, Result, Tensor};
use candle_nn::VarBuilder;
use rayon::prelude::*;

pub use crate::model::kernels::ops::LayerNorm;

/// `weight` and `bias` (both `dim`) under `vb`.
pub fn layer_norm(dim: usize, eps: f64, vb: VarBuilder) -> Result<LayerNorm> {
    LayerNorm::new(vb.get(dim, "weight")?, vb.get(dim, "bias")?, eps)
}

/// `nn.GroupNorm(groups, channels)` on `[B, C, ...]`, with each group's mean and variance
/// accumulated in f64 (two passes) and the affine map applied in f64, rounded once to f32.
///
/// candle_nn's `GroupNorm` sums a group (C / groups channels x H x W: 36k values for the
/// stride-8 level of a 1066 x 1066 batch) sequentially in f32. The rounding error of such a sum
/// grows with the count, and systematically where many values are alike: the zero-padded part of
/// a padded batch gives the backbone the same input everywhere, so thousands of nearly equal
/// values entered each sum and the level's output drifted by ~5e-4 from torch's (which
/// accumulates blockwise): 20x a single image's error, and the main cause of padded batches
/// disagreeing with the reference (issue 29).
#[derive(Clone, Debug)]
pub struct GroupNorm {
    weight: Vec<f32>,
    bias: Vec<f32>,
    groups: usize,
    eps: f64,
}

impl GroupNorm {
    pub fn new(weight: Tensor, bias: Tensor, groups: usize, eps: f64) -> Result<Self> {
        let weight: Vec<f32> = weight.to_dtype(DType::F32)?.to_vec1()?;
        let bias: Vec<f32> = bias.to_dtype(DType::F32)?.to_vec1()?;
        if groups == 0 || !weight.len().is_multiple_of(groups) || bias.len() != weight.len() {
            candle_core::bail!("group norm: {} channels ({} biases) in {groups} groups", weight.len(), bias.len());
        }
        Ok(Self { weight, bias, groups, eps })
    }

    /// `x`: `[B, C, ...]` (any float dtype, any device: computed on the CPU).
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let dims = x.dims().to_vec();
        let c = self.weight.len();
        if dims.len() < 3 || dims[1] != c {
            candle_core::bail!("group norm over {c} channels: input {dims:?}");
        }
        let hw: usize = dims[2..].iter().product();
        let per_group = c / self.groups * hw;
        let data: Vec<f32> = x.to_dtype(DType::F32)?.to_device(&Device::Cpu)?.flatten_all()?.to_vec1()?;
        let mut out = vec![0f32; data.len()];
        if per_group > 0 {
            out.par_chunks_mut(per_group)
                .zip(data.par_chunks(per_group))
                .enumerate()
                .for_each(|(i, (o, x))| self.normalise_group(i % self.groups, hw, x, o));
        }
        Tensor::from_vec(out, dims, &Device::Cpu)?.to_dtype(x.dtype())?.to_device(x.device())
    }

    /// Group `g` of one image: `x` and `o` are its channels' maps (`hw` values each) in order.
    fn normalise_group(&self, g: usize, hw: usize, x: &[f32], o: &mut [f32]) {
        let n = x.len() as f64;
        let mean = x.iter().map(|&v| v as f64).sum::<f64>() / n;
        let var = x.iter().map(|&v| (v as f64 - mean) * (v as f64 - mean)).sum::<f64>() / n;
        let rstd = 1.0 / (var + self.eps).sqrt();
        let first = g * (self.weight.len() / self.groups);
        for (k, (o, x)) in o.chunks_mut(hw).zip(x.chunks(hw)).enumerate() {
            let scale = rstd * self.weight[first + k] as f64;
            let shift = self.bias[first + k] as f64 - mean * scale;
            for (o, &x) in o.iter_mut().zip(x) {
                *o = (x as f64 * scale + shift) as f32;
            }
        }
    }
}

/// `weight` and `bias` (both `channels`) under `vb`.
pub fn group_norm(groups: usize, channels: usize, eps: f64, vb: VarBuilder) -> Result<GroupNorm> {
    GroupNorm::new(vb.get(channels, "weight")?, vb.get(channels, "bias")?, groups, eps)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Module;

    /// Per-(image, group) f64 statistics of a `[B, C, H, W]` tensor, straight from the formula.
    fn group_norm_f64(x: &Tensor, w: &[f32], b: &[f32], groups: usize, eps: f64) -> Vec<f64> {
        let (bs, c, h, wd) = x.dims4().unwrap();
        let v: Vec<f32> = x.flatten_all().unwrap().to_vec1().unwrap();
        let n = c / groups * h * wd;
        let mut out = vec![0f64; v.len()];
        for i in 0..bs * groups {
            let s = &v[i * n..(i + 1) * n];
            let mean = s.iter().map(|&x| x as f64).sum::<f64>() / n as f64;
            let var = s.iter().map(|&x| (x as f64 - mean).powi(2)).sum::<f64>() / n as f64;
            for (j, &x) in s.iter().enumerate() {
                let ch = (i % groups) * (c / groups) + j / (h * wd);
                out[i * n + j] = (x as f64 - mean) / (var + eps).sqrt() * w[ch] as f64 + b[ch] as f64;
            }
        }
        out
    }

    /// A map that is mostly one repeated value (as a padded batch's backbone output is) plus a
    /// small varying part: candle_nn's f32 sums are off by ~1e-3 of the normalised output there.
    #[test]
    fn group_norm_matches_f64_on_padded_like_maps() -> Result<()> {
        let dev = Device::Cpu;
        let (b, c, h, w, groups) = (2, 8, 96, 96, 4);
        let noise = Tensor::randn(0f32, 1.0, (b, c, h, w), &dev)?;
        let rows: Vec<f32> = (0..h).map(|y| if y < 30 { 1.0 } else { 0.0 }).collect();
        let keep = Tensor::from_vec(rows, (1, 1, h, 1), &dev)?;
        let x = (noise.broadcast_mul(&keep)? + 37.25)?;
        let wt = Tensor::randn(1f32, 0.3, c, &dev)?;
        let bs = Tensor::randn(0f32, 0.3, c, &dev)?;
        let want = group_norm_f64(&x, &wt.to_vec1()?, &bs.to_vec1()?, groups, 1e-5);
        let ours: Vec<f32> =
            GroupNorm::new(wt.clone(), bs.clone(), groups, 1e-5)?.forward(&x)?.flatten_all()?.to_vec1()?;
        let err = ours.iter().zip(&want).map(|(&o, &w)| (o as f64 - w).abs()).fold(0f64, f64::max);
        assert!(err < 2e-6, "error {err}");
        Ok(())
    }

    #[test]
    fn matches_candle_nn_layer_norm() -> Result<()> {
        let dev = Device::Cpu;
        let x = Tensor::randn(0f32, 3.0, (2, 7, 33), &dev)?.affine(1.0, 5.0)?;
        let w = Tensor::randn(1f32, 0.2, 33, &dev)?;
        let b = Tensor::randn(0f32, 0.2, 33, &dev)?;
        let vb = VarBuilder::from_tensors(
            [("weight".to_string(), w.clone()), ("bias".to_string(), b.clone())].into(),
            DType::F32,
            &dev,
        );
        let ours = layer_norm(33, 1e-5, vb)?.forward(&x)?;
        let theirs = candle_nn::LayerNorm::new(w, b, 1e-5).forward(&x)?;
        let err = (ours - theirs)?.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()?;
        assert!(err < 1e-5, "error {err}");
        Ok(())
    }
}
