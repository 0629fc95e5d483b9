//! `GroundingDinoMultiheadAttention`: the plain multi-head attention of the text enhancer
//! (encoder) and of the decoder's self- and text cross-attention.

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;

use super::linear::{linear, Linear};
use crate::model::gemm::GemmPrecision;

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
}
