//! HF `BertModel` (no pooler) as GroundingDINO's `text_backbone` calls it: explicit position ids
//! (restarting per phrase) and a 3-D `[B, T, T]` self-attention mask; then `text_projection`.

use crate::model::detector::config::BertConfig;
use candle_core::{DType, Module, Result, Tensor};
use candle_nn::{embedding, layer_norm, Embedding, LayerNorm, VarBuilder};

use super::linear::{linear, Linear};
use crate::model::kernels::gemm::GemmPrecision;

struct BertEmbeddings {
    word: Embedding,
    position: Embedding,
    token_type: Embedding,
    norm: LayerNorm,
}

impl BertEmbeddings {
    fn new(vb: VarBuilder, cfg: &BertConfig) -> Result<Self> {
        Ok(Self {
            word: embedding(cfg.vocab_size, cfg.hidden_size, vb.pp("word_embeddings"))?,
            position: embedding(cfg.max_position_embeddings, cfg.hidden_size, vb.pp("position_embeddings"))?,
            token_type: embedding(cfg.type_vocab_size, cfg.hidden_size, vb.pp("token_type_embeddings"))?,
            norm: layer_norm(cfg.hidden_size, cfg.layer_norm_eps, vb.pp("LayerNorm"))?,
        })
    }

    fn forward(&self, input_ids: &Tensor, token_type_ids: &Tensor, position_ids: &Tensor) -> Result<Tensor> {
        let x = self.word.forward(input_ids)?;
        let x = (x + self.token_type.forward(token_type_ids)?)?;
        let x = (x + self.position.forward(position_ids)?)?;
        self.norm.forward(&x)
    }
}

struct BertLayer {
    query: Linear,
    key: Linear,
    value: Linear,
    attn_out: Linear,
    attn_norm: LayerNorm,
    intermediate: Linear,
    output: Linear,
    out_norm: LayerNorm,
    num_heads: usize,
    head_dim: usize,
}

impl BertLayer {
    fn new(vb: VarBuilder, cfg: &BertConfig, gemm: GemmPrecision) -> Result<Self> {
        let h = cfg.hidden_size;
        let att = vb.pp("attention");
        Ok(Self {
            query: linear(h, h, att.pp("self.query"), gemm)?,
            key: linear(h, h, att.pp("self.key"), gemm)?,
            value: linear(h, h, att.pp("self.value"), gemm)?,
            attn_out: linear(h, h, att.pp("output.dense"), gemm)?,
            attn_norm: layer_norm(h, cfg.layer_norm_eps, att.pp("output.LayerNorm"))?,
            intermediate: linear(h, cfg.intermediate_size, vb.pp("intermediate.dense"), gemm)?,
            output: linear(cfg.intermediate_size, h, vb.pp("output.dense"), gemm)?,
            out_norm: layer_norm(h, cfg.layer_norm_eps, vb.pp("output.LayerNorm"))?,
            num_heads: cfg.num_attention_heads,
            head_dim: h / cfg.num_attention_heads,
        })
    }

    /// `additive_mask`: `[B, 1, T, T]`, 0 where attention is allowed.
    fn forward(&self, x: &Tensor, additive_mask: &Tensor) -> Result<Tensor> {
        let (b, t, h) = x.dims3()?;
        let heads = |l: &Linear| -> Result<Tensor> {
            l.forward(x)?.reshape((b, t, self.num_heads, self.head_dim))?.transpose(1, 2)?.contiguous()
        };
        let (q, k, v) = (heads(&self.query)?, heads(&self.key)?, heads(&self.value)?);
        let scale = 1.0 / (self.head_dim as f64).sqrt();
        let scores = (q.matmul(&k.t()?)? * scale)?.broadcast_add(additive_mask)?;
        let probs = candle_nn::ops::softmax_last_dim(&scores)?;
        let ctx = probs.matmul(&v)?.transpose(1, 2)?.reshape((b, t, h))?;
        let x = self.attn_norm.forward(&(self.attn_out.forward(&ctx)? + x)?)?;
        let y = self.intermediate.forward(&x)?.gelu_erf()?;
        self.out_norm.forward(&(self.output.forward(&y)? + x)?)
    }
}

/// `model.text_backbone`.
pub struct BertModel {
    embeddings: BertEmbeddings,
    layers: Vec<BertLayer>,
}

impl BertModel {
    /// `vb` at the backbone's prefix (`vb.pp("model").pp("text_backbone")`).
    pub fn new(vb: VarBuilder, cfg: &BertConfig, gemm: GemmPrecision) -> Result<Self> {
        let embeddings = BertEmbeddings::new(vb.pp("embeddings"), cfg)?;
        let layers = (0..cfg.num_hidden_layers)
            .map(|i| BertLayer::new(vb.pp(format!("encoder.layer.{i}")), cfg, gemm))
            .collect::<Result<Vec<_>>>()?;
        Ok(Self { embeddings, layers })
    }

    /// `input_ids`, `token_type_ids`, `position_ids`: `[B, T]` integer tensors;
    /// `self_attention_mask`: `[B, T, T]` (any dtype, nonzero = may attend).
    /// Returns `last_hidden_state` `[B, T, hidden]`.
    pub fn forward(
        &self,
        input_ids: &Tensor,
        token_type_ids: &Tensor,
        position_ids: &Tensor,
        self_attention_mask: &Tensor,
    ) -> Result<Tensor> {
        let mut x = self.embeddings.forward(input_ids, token_type_ids, position_ids)?;
        // HF get_extended_attention_mask: (1 - mask) * finfo(float32).min, broadcast over heads.
        let allowed = self_attention_mask.to_dtype(DType::F32)?.ne(0f64)?.to_dtype(DType::F32)?;
        let additive = ((1.0 - allowed)? * f32::MIN as f64)?.unsqueeze(1)?;
        for layer in &self.layers {
            x = layer.forward(&x, &additive)?;
        }
        Ok(x)
    }
}

/// `model.text_projection`: Linear text hidden -> d_model.
pub struct TextProjection {
    proj: Linear,
}

impl TextProjection {
    /// `vb` at `model.text_projection`.
    pub fn new(vb: VarBuilder, text_hidden: usize, d_model: usize, gemm: GemmPrecision) -> Result<Self> {
        Ok(Self { proj: linear(text_hidden, d_model, vb, gemm)? })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.proj.forward(x)
    }
}
