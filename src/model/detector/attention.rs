//! `GroundingDinoMultiheadAttention`: the plain multi-head attention of the text enhancer
//! (encoder) and of the decoder's self- and text cross-attention.

use candle_core::{Module, Result, Tensor, D};
use candle_nn::VarBuilder;

use super::linear::{linear, Linear};
use crate::model::kernels::dense::SelfAttention;
use crate::model::kernels::gemm::GemmPrecision;

/// `GroundingDinoMultiheadAttention` (nn.MultiheadAttention, batch first, additive mask).
#[derive(Clone, Debug)]
pub struct MultiheadAttention {
    query: Linear,
    key: Linear,
    value: Linear,
    out_proj: Linear,
    num_heads: usize,
    head_dim: usize,
}

impl MultiheadAttention {
    pub fn new(vb: VarBuilder, d_model: usize, num_heads: usize, gemm: GemmPrecision) -> Result<Self> {
        if !d_model.is_multiple_of(num_heads) {
            candle_core::bail!("d_model {d_model} not divisible by {num_heads} heads");
        }
        Ok(Self {
            query: linear(d_model, d_model, vb.pp("query"), gemm)?,
            key: linear(d_model, d_model, vb.pp("key"), gemm)?,
            value: linear(d_model, d_model, vb.pp("value"), gemm)?,
            out_proj: linear(d_model, d_model, vb.pp("out_proj"), gemm)?,
            num_heads,
            head_dim: d_model / num_heads,
        })
    }

    fn heads(&self, x: &Tensor) -> Result<Tensor> {
        let (b, l, _) = x.dims3()?;
        x.reshape((b, l, self.num_heads, self.head_dim))?.transpose(1, 2)?.contiguous()
    }

    /// `mask`: additive, broadcastable to [B, H, Lq, Lk].
    pub fn forward(&self, queries: &Tensor, keys: &Tensor, values: &Tensor, mask: Option<&Tensor>) -> Result<Tensor> {
        if mask.is_none() && queries.dims() == keys.dims() && keys.dims() == values.dims() {
            return self.unmasked_square(queries, keys, values);
        }
        let (b, lq, _) = queries.dims3()?;
        let q = self.heads(&self.query.forward(queries)?)?;
        let k = self.heads(&self.key.forward(keys)?)?;
        let v = self.heads(&self.value.forward(values)?)?;
        let scores = (q.matmul(&k.t()?.contiguous()?)? / (self.head_dim as f64).sqrt())?;
        let scores = match mask {
            Some(m) => scores.broadcast_add(m)?,
            None => scores,
        };
        let probs = candle_nn::ops::softmax_last_dim(&scores)?;
        let ctx = probs.matmul(&v)?.transpose(1, 2)?.reshape((b, lq, self.num_heads * self.head_dim))?;
        self.out_proj.forward(&ctx)
    }

    /// As many keys as queries and no mask (the decoder's self-attention over its 900
    /// queries): the projections side by side as one packed q|k|v, attended by the backbone's
    /// per-head SGEMM kernel, which reads the heads in place. Through candle's batched matmul,
    /// head copies and unfused soft-max this was 40% of the decoder's time at 480 x 640. The
    /// products stay f32 with `--precision bf16`, as in [`Self::forward`]'s other path.
    fn unmasked_square(&self, queries: &Tensor, keys: &Tensor, values: &Tensor) -> Result<Tensor> {
        let qkv = Tensor::cat(
            &[self.query.forward(queries)?, self.key.forward(keys)?, self.value.forward(values)?],
            D::Minus1,
        )?;
        let attend = SelfAttention { heads: self.num_heads, head_dim: self.head_dim, precision: GemmPrecision::F32 };
        self.out_proj.forward(&attend.forward(&qkv)?)
    }
}

#[cfg(test)]
mod tests {
    use std::collections::HashMap;

    use super::*;
    use candle_core::{DType, Device};

    /// The packed path (no mask, as many keys as queries) against the general one, which an
    /// all-zero mask selects: same weights, queries and keys that differ from the values as in
    /// the decoder (`hidden + query_pos` against `hidden`), two images, several heads.
    #[test]
    fn unmasked_square_matches_the_general_path() -> Result<()> {
        let dev = Device::Cpu;
        let (b, n, d, heads) = (2, 37, 24, 4);
        let val = |len: usize, seed: usize| -> Result<Tensor> {
            let v: Vec<f32> = (0..len).map(|i| ((i * 7919 + seed * 104_729) % 211) as f32 / 211.0 - 0.5).collect();
            Tensor::from_vec(v, len, &dev)
        };
        let mut tensors = HashMap::new();
        for (i, name) in ["query", "key", "value", "out_proj"].iter().enumerate() {
            tensors.insert(format!("{name}.weight"), val(d * d, i)?.reshape((d, d))?);
            tensors.insert(format!("{name}.bias"), val(d, i + 10)?);
        }
        let attn =
            MultiheadAttention::new(VarBuilder::from_tensors(tensors, DType::F32, &dev), d, heads, GemmPrecision::F32)?;
        let hidden = val(b * n * d, 20)?.reshape((b, n, d))?.affine(3.0, 0.0)?;
        let q = (&hidden + val(b * n * d, 21)?.reshape((b, n, d))?)?;
        let packed = attn.forward(&q, &q, &hidden, None)?;
        let general = attn.forward(&q, &q, &hidden, Some(&Tensor::zeros((b, 1, 1, n), DType::F32, &dev)?))?;
        assert_eq!(packed.dims(), &[b, n, d]);
        let err = (packed - &general)?.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()?;
        let scale = general.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()?;
        assert!(scale > 0.1 && err < 1e-5 * scale, "max error {err} at scale {scale}");
        Ok(())
    }
}
