//! The detector's `nn.Linear`: candle_nn's `linear` / `linear_no_bias` / `Linear::new` with the
//! same checkpoint names and shapes, run by [`Dense`], so an MKL build's CPU projections
//! use the packed-weight GEMMs (as the backbone does) instead of candle's matmul, in f32 or
//! with bf16 operands (`--precision bf16`, as PyTorch's bf16 autocast runs `nn.Linear`), and
//! other devices keep candle's f32.
//!
//! The detector's GEMMs are almost all projections (Swin's q|k|v and MLPs, the deformable
//! layers' value, offset and weight projections, the fusion and FFN layers), and candle's
//! kernels ran them at about 70% of MKL's rate on the development machine.

use std::sync::Arc;

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;

use crate::model::kernels::dense::Dense;
use crate::model::kernels::gemm::GemmPrecision;

/// Shared, so the layers that hold one stay `Clone` as with candle_nn's (whose tensors are
/// shared too).
#[derive(Clone)]
pub struct Linear(Arc<Dense>);

impl Linear {
    /// `weight` (out, in) as PyTorch stores it, optional bias (out), its products in `gemm`.
    pub fn new(weight: Tensor, bias: Option<Tensor>, gemm: GemmPrecision) -> Result<Self> {
        Ok(Self(Arc::new(Dense::new(&weight, bias.as_ref(), gemm)?)))
    }
}

impl std::fmt::Debug for Linear {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Linear").finish_non_exhaustive()
    }
}

impl Module for Linear {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.0.forward(x)
    }
}

/// `weight` (out, in) and `bias` (out) under `vb`.
pub fn linear(in_dim: usize, out_dim: usize, vb: VarBuilder, gemm: GemmPrecision) -> Result<Linear> {
    Ok(Linear(Arc::new(Dense::linear(vb, in_dim, out_dim, gemm)?)))
}

/// `weight` (out, in) under `vb`, no bias.
pub fn linear_no_bias(in_dim: usize, out_dim: usize, vb: VarBuilder, gemm: GemmPrecision) -> Result<Linear> {
    Linear::new(vb.get((out_dim, in_dim), "weight")?, None, gemm)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};

    #[test]
    fn matches_candle_nn_linear_on_any_leading_shape() -> Result<()> {
        let dev = Device::Cpu;
        let w = Tensor::arange(0f32, 35.0, &dev)?.reshape((7, 5))?.affine(0.01, -0.1)?;
        let b = Tensor::arange(0f32, 7.0, &dev)?.affine(0.5, -1.0)?;
        let x = Tensor::arange(0f32, 2.0 * 3.0 * 5.0, &dev)?.reshape((2, 3, 5))?.affine(0.1, -1.0)?;
        for bias in [Some(b.clone()), None] {
            let ours = Linear::new(w.clone(), bias.clone(), GemmPrecision::F32)?.forward(&x)?;
            let theirs = candle_nn::Linear::new(w.clone(), bias).forward(&x)?;
            assert_eq!(ours.dims(), &[2, 3, 7]);
            let err = (ours - theirs)?.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()?;
            assert!(err < 1e-5, "error {err}");
        }
        let vb = VarBuilder::zeros(DType::F32, &dev);
        assert_eq!(linear(5, 7, vb.clone(), GemmPrecision::F32)?.forward(&x)?.dims(), &[2, 3, 7]);
        assert_eq!(linear_no_bias(5, 7, vb, GemmPrecision::F32)?.forward(&x)?.dims(), &[2, 3, 7]);
        Ok(())
    }
}
