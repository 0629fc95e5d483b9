//! Prediction heads: the 3-layer box MLP (`GroundingDinoMLPPredictionHead`) and the contrastive
//! class head (`GroundingDinoContrastiveEmbedding`), plus the resolver that finds the tied box
//! head under whichever name a checkpoint stores it.

use crate::model::kernels::gemm::GemmPrecision;
use candle_core::{Module, Result, Tensor, D};
use candle_nn::VarBuilder;

use super::linear::{linear, Linear};

use crate::model::detector::config::GroundingDinoConfig;

/// `GroundingDinoMLPPredictionHead`: `num_layers` linears, ReLU between them (not after the last).
#[derive(Clone, Debug)]
pub struct MlpHead {
    layers: Vec<Linear>,
}

impl MlpHead {
    /// `vb` points at the head (its tensors are `layers.{i}.weight/bias`).
    pub fn new(
        vb: VarBuilder,
        input_dim: usize,
        hidden_dim: usize,
        output_dim: usize,
        num_layers: usize,
        gemm: GemmPrecision,
    ) -> Result<Self> {
        let mut layers = Vec::with_capacity(num_layers);
        for i in 0..num_layers {
            let n_in = if i == 0 { input_dim } else { hidden_dim };
            let n_out = if i + 1 == num_layers { output_dim } else { hidden_dim };
            layers.push(linear(n_in, n_out, vb.pp("layers").pp(i), gemm)?);
        }
        Ok(Self { layers })
    }

    /// The d_model -> d_model -> d_model -> 4 box head.
    pub fn new_box_head(vb: VarBuilder, d_model: usize, gemm: GemmPrecision) -> Result<Self> {
        Self::new(vb, d_model, d_model, 4, 3, gemm)
    }
}

impl Module for MlpHead {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        let last = self.layers.len().saturating_sub(1);
        let mut xs = xs.clone();
        for (i, layer) in self.layers.iter().enumerate() {
            xs = layer.forward(&xs)?;
            if i < last {
                xs = xs.relu()?;
            }
        }
        Ok(xs)
    }
}

/// Contrastive class logits: `h @ text^T` (no scale, no bias), `-inf` at padded tokens, then padded
/// with `-inf` to `max_text_len` columns.
///
/// `h` [B, Q, D], `text` [B, T, D], `text_mask` [B, T] (nonzero = real token, any dtype).
/// Returns [B, Q, max_text_len].
pub fn contrastive_logits(h: &Tensor, text: &Tensor, text_mask: &Tensor, max_text_len: usize) -> Result<Tensor> {
    let (b, q, _) = h.dims3()?;
    let t = text.dim(1)?;
    if t > max_text_len {
        candle_core::bail!("text length {t} exceeds max_text_len {max_text_len}");
    }
    let logits = h.contiguous()?.matmul(&text.t()?.contiguous()?)?;
    let keep = text_mask.ne(0u8)?.unsqueeze(1)?.broadcast_as((b, q, t))?;
    let neg_inf = Tensor::full(f32::NEG_INFINITY, (b, q, t), h.device())?.to_dtype(logits.dtype())?;
    let logits = keep.where_cond(&logits, &neg_inf)?;
    if t == max_text_len {
        return Ok(logits);
    }
    let pad = Tensor::full(f32::NEG_INFINITY, (b, q, max_text_len - t), h.device())?.to_dtype(logits.dtype())?;
    Tensor::cat(&[&logits, &pad], D::Minus1)
}

const PROBE: &str = "layers.0.weight";

/// Finds the prefix (relative to the checkpoint root) holding decoder layer `layer`'s box head.
///
/// transformers ties `bbox_embed.N` (N > 0) to `bbox_embed.0` and `model.decoder.bbox_embed` to
/// `bbox_embed`, so a checkpoint may store the head once (`bbox_embed.0.*`, as transformers 5
/// saves it), under each layer's name (`bbox_embed.N.*`), under the decoder's alias
/// (`model.decoder.bbox_embed.N.*`, transformers 4.x hub files), or several of these. The layer's
/// own name wins; the shared copy at index 0 is used only when the heads are tied.
pub fn resolve_box_head_prefix(root: &VarBuilder, layer: usize, shared: bool) -> Result<String> {
    let mut candidates = vec![format!("bbox_embed.{layer}"), format!("model.decoder.bbox_embed.{layer}")];
    if shared && layer != 0 {
        candidates.push("bbox_embed.0".to_string());
        candidates.push("model.decoder.bbox_embed.0".to_string());
    }
    for c in &candidates {
        if root.pp(c).contains_tensor(PROBE) {
            return Ok(c.clone());
        }
    }
    candle_core::bail!("no box head for decoder layer {layer}: tried {}", candidates.join(", "))
}

/// The decoder's box heads, one per layer (identical copies when tied).
#[derive(Clone, Debug)]
pub struct BoxHeads {
    heads: Vec<MlpHead>,
}

impl BoxHeads {
    /// `root` is the checkpoint root (not `vb.pp("model")`): the heads live outside `model.`.
    pub fn new(root: VarBuilder, cfg: &GroundingDinoConfig, gemm: GemmPrecision) -> Result<Self> {
        let mut heads = Vec::with_capacity(cfg.decoder_layers);
        let mut first: Option<(String, MlpHead)> = None;
        for layer in 0..cfg.decoder_layers {
            let prefix = resolve_box_head_prefix(&root, layer, cfg.decoder_bbox_embed_share)?;
            // Reuse the already-loaded tensors when a tied head resolves to the same storage.
            let head = match &first {
                Some((p, h)) if *p == prefix => h.clone(),
                _ => MlpHead::new_box_head(root.pp(&prefix), cfg.d_model, gemm)?,
            };
            if first.is_none() {
                first = Some((prefix, head.clone()));
            }
            heads.push(head);
        }
        Ok(Self { heads })
    }

    pub fn len(&self) -> usize {
        self.heads.len()
    }

    pub fn is_empty(&self) -> bool {
        self.heads.is_empty()
    }

    pub fn layer(&self, i: usize) -> Result<&MlpHead> {
        self.heads.get(i).ok_or_else(|| candle_core::Error::Msg(format!("no box head {i}")))
    }
}

/// `model.encoder_output_bbox_embed` (two-stage box head). When `two_stage_bbox_embed_share` ties it
/// to the decoder's head and the checkpoint omits it, falls back to the decoder's layer-0 head.
pub fn encoder_box_head(root: VarBuilder, cfg: &GroundingDinoConfig, gemm: GemmPrecision) -> Result<MlpHead> {
    let own = root.pp("model.encoder_output_bbox_embed");
    if own.contains_tensor(PROBE) || !(cfg.two_stage_bbox_embed_share && cfg.decoder_bbox_embed_share) {
        return MlpHead::new_box_head(own, cfg.d_model, gemm);
    }
    let prefix = resolve_box_head_prefix(&root, 0, true)?;
    MlpHead::new_box_head(root.pp(prefix), cfg.d_model, gemm)
}

/// `torch.special.logit(x, eps)`: log(x / (1 - x)) with x clamped to [eps, 1 - eps].
pub fn inverse_sigmoid(x: &Tensor, eps: f64) -> Result<Tensor> {
    let x = x.clamp(eps, 1.0 - eps)?;
    let one_minus = x.affine(-1.0, 1.0)?;
    (x / one_minus)?.log()
}
