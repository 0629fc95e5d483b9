//! The detector's `nn.LayerNorm`: candle_nn's `layer_norm` checkpoint names (`weight`, `bias`)
//! run by the project's row-parallel kernel ([`crate::model::kernels::ops::LayerNorm`]), which the
//! backbone uses too, on f32 CPU tensors; other devices and dtypes keep candle_nn's.

use candle_core::Result;
use candle_nn::VarBuilder;

pub use crate::model::kernels::ops::LayerNorm;

/// `weight` and `bias` (both `dim`) under `vb`.
pub fn layer_norm(dim: usize, eps: f64, vb: VarBuilder) -> Result<LayerNorm> {
    LayerNorm::new(vb.get(dim, "weight")?, vb.get(dim, "bias")?, eps)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device, Module, Tensor};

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
