//! `GroundingDinoDecoder` (post-LN layers with iterative box refinement) and the detection heads of
//! `GroundingDinoForObjectDetection`, plus [`DetectionHead`]: query selection + decoder + heads,
//! from the encoder's outputs to `logits` / `pred_boxes`.

use candle_core::{DType, Module, Result, Tensor, D};
use candle_nn::VarBuilder;

use super::ffn::FeedForward;
use super::norm::{layer_norm, LayerNorm};
use crate::model::kernels::gemm::{Activation, GemmPrecision};

use crate::model::detector::attention::MultiheadAttention;
use crate::model::detector::config::GroundingDinoConfig;
use crate::model::detector::heads::{contrastive_logits, inverse_sigmoid, BoxHeads, MlpHead};
use crate::model::detector::ms_deform_attn::MultiscaleDeformableAttention;
use crate::model::detector::position::get_sine_pos_embed;
use crate::model::detector::query_selection::{QuerySelection, QuerySelectionOutput};

/// `torch.special.logit` eps used by the box refinement and the heads.
const LOGIT_EPS: f64 = 1e-5;

/// What the decoder attends to.
#[derive(Clone, Copy, Debug)]
pub struct Memory<'a> {
    /// [B, S, D] encoder vision output (all levels flattened, level 0 first).
    pub vision: &'a Tensor,
    /// [B, S] nonzero on real (unpadded) cells.
    pub vision_mask: &'a Tensor,
    /// (h, w) per level.
    pub spatial_shapes: &'a [(usize, usize)],
    /// [B, L, 2] (width ratio, height ratio) per level.
    pub valid_ratios: &'a Tensor,
    /// [B, T, D] encoder text output.
    pub text: &'a Tensor,
    /// [B, T] attention_mask (nonzero = real token).
    pub text_mask: &'a Tensor,
}

/// `GroundingDinoDecoderLayer`.
#[derive(Clone, Debug)]
pub struct DecoderLayer {
    self_attn: MultiheadAttention,
    self_attn_layer_norm: LayerNorm,
    encoder_attn_text: MultiheadAttention,
    encoder_attn_text_layer_norm: LayerNorm,
    encoder_attn: MultiscaleDeformableAttention,
    encoder_attn_layer_norm: LayerNorm,
    ffn: FeedForward,
    final_layer_norm: LayerNorm,
}

impl DecoderLayer {
    pub fn new(vb: VarBuilder, cfg: &GroundingDinoConfig, gemm: GemmPrecision) -> Result<Self> {
        let (d, eps, heads) = (cfg.d_model, cfg.layer_norm_eps, cfg.decoder_attention_heads);
        Ok(Self {
            self_attn: MultiheadAttention::new(vb.pp("self_attn"), d, heads, gemm)?,
            self_attn_layer_norm: layer_norm(d, eps, vb.pp("self_attn_layer_norm"))?,
            encoder_attn_text: MultiheadAttention::new(vb.pp("encoder_attn_text"), d, heads, gemm)?,
            encoder_attn_text_layer_norm: layer_norm(d, eps, vb.pp("encoder_attn_text_layer_norm"))?,
            encoder_attn: MultiscaleDeformableAttention::new(
                vb.pp("encoder_attn"),
                d,
                heads,
                cfg.num_feature_levels,
                cfg.decoder_n_points,
                gemm,
            )?,
            encoder_attn_layer_norm: layer_norm(d, eps, vb.pp("encoder_attn_layer_norm"))?,
            ffn: FeedForward::new(vb.pp("fc1"), vb.pp("fc2"), d, cfg.decoder_ffn_dim, Activation::Relu, gemm)?,
            final_layer_norm: layer_norm(d, eps, vb.pp("final_layer_norm"))?,
        })
    }

    /// `hidden` [B, Q, D], `query_pos` [B, Q, D], `reference_points` [B, Q, L, 4] (already scaled
    /// by the valid ratios), `text_bias` additive [B, 1, 1, T].
    pub fn forward(
        &self,
        hidden: &Tensor,
        query_pos: &Tensor,
        reference_points: &Tensor,
        mem: &Memory,
        text_bias: &Tensor,
    ) -> Result<Tensor> {
        let q = (hidden + query_pos)?;
        let h = (hidden + self.self_attn.forward(&q, &q, hidden, None)?)?;
        let h = self.self_attn_layer_norm.forward(&h)?;

        let q = (&h + query_pos)?;
        let h = (&h + self.encoder_attn_text.forward(&q, mem.text, mem.text, Some(text_bias))?)?;
        let h = self.encoder_attn_text_layer_norm.forward(&h)?;

        let attn = self.encoder_attn.forward(
            &h,
            Some(query_pos),
            reference_points,
            mem.vision,
            Some(mem.vision_mask),
            mem.spatial_shapes,
        )?;
        let h = self.encoder_attn_layer_norm.forward(&(&h + attn)?)?;

        let ff = self.ffn.forward(&h)?;
        self.final_layer_norm.forward(&(&h + ff)?)
    }
}

/// Decoder outputs (fixture names).
#[derive(Clone, Debug)]
pub struct DecoderOutput {
    /// [B, Q, D]: `decoder.layer_norm` of the last layer's output.
    pub last_hidden_state: Tensor,
    /// [B, layers, Q, D]: `decoder.layer_norm` of each layer's output.
    pub intermediate_hidden_states: Tensor,
    /// [B, layers, Q, 4]: the refined reference boxes after each layer.
    pub intermediate_reference_points: Tensor,
}

/// `GroundingDinoDecoder` with its box heads (`bbox_embed`, tied across layers) and the
/// weightless contrastive class head.
#[derive(Clone, Debug)]
pub struct Decoder {
    layers: Vec<DecoderLayer>,
    layer_norm: LayerNorm,
    reference_points_head: MlpHead,
    bbox_heads: BoxHeads,
    d_model: usize,
    max_text_len: usize,
}

impl Decoder {
    /// `root` is the checkpoint root: the decoder lives at `model.decoder.*`, the box heads at
    /// `bbox_embed.*` (resolved by [`BoxHeads`]).
    pub fn new(root: VarBuilder, cfg: &GroundingDinoConfig, gemm: GemmPrecision) -> Result<Self> {
        let vb = root.pp("model").pp("decoder");
        let layers = (0..cfg.decoder_layers)
            .map(|i| DecoderLayer::new(vb.pp("layers").pp(i), cfg, gemm))
            .collect::<Result<_>>()?;
        let d = cfg.d_model;
        Ok(Self {
            layers,
            layer_norm: layer_norm(d, cfg.layer_norm_eps, vb.pp("layer_norm"))?,
            reference_points_head: MlpHead::new(vb.pp("reference_points_head"), cfg.query_dim / 2 * d, d, d, 2, gemm)?,
            bbox_heads: BoxHeads::new(root, cfg, gemm)?,
            d_model: d,
            max_text_len: cfg.max_text_len,
        })
    }

    /// `target` [B, Q, D] content queries, `reference_points` [B, Q, 4] cxcywh in (0, 1).
    pub fn forward(&self, target: &Tensor, reference_points: &Tensor, mem: &Memory) -> Result<DecoderOutput> {
        if reference_points.dim(D::Minus1)? != 4 {
            candle_core::bail!("decoder: only 4-coordinate reference boxes (two-stage) are supported");
        }
        let vr = mem.valid_ratios.to_dtype(DType::F32)?;
        let vr4 = Tensor::cat(&[&vr, &vr], D::Minus1)?.unsqueeze(1)?; // [B, 1, L, 4]
                                                                      // (1 - mask) * finfo(f32).min, added to the text cross-attention scores.
        let text_bias =
            mem.text_mask.eq(0u8)?.to_dtype(DType::F32)?.affine(f32::MIN as f64, 0.0)?.unsqueeze(1)?.unsqueeze(1)?;

        let mut hidden = target.clone();
        let mut reference = reference_points.clone();
        let mut inter_hidden = Vec::with_capacity(self.layers.len());
        let mut inter_ref = Vec::with_capacity(self.layers.len());
        for (i, layer) in self.layers.iter().enumerate() {
            let ref_input = reference.unsqueeze(2)?.broadcast_mul(&vr4)?; // [B, Q, L, 4]
            let level0 = ref_input.narrow(2, 0, 1)?.squeeze(2)?;
            let query_pos = get_sine_pos_embed(&level0, self.d_model / 2, 10000.0, true)?;
            let query_pos = self.reference_points_head.forward(&query_pos)?;
            hidden = layer.forward(&hidden, &query_pos, &ref_input, mem, &text_bias)?;
            // Iterative refinement on the un-normalised hidden state; the reference is detached
            // (no effect at inference).
            let delta = self.bbox_heads.layer(i)?.forward(&hidden)?;
            reference = candle_nn::ops::sigmoid(&(delta + inverse_sigmoid(&reference, LOGIT_EPS)?)?)?;
            inter_hidden.push(self.layer_norm.forward(&hidden)?);
            inter_ref.push(reference.clone());
        }
        let last_hidden_state = self.layer_norm.forward(&hidden)?;
        Ok(DecoderOutput {
            last_hidden_state,
            intermediate_hidden_states: Tensor::stack(&inter_hidden, 1)?,
            intermediate_reference_points: Tensor::stack(&inter_ref, 1)?,
        })
    }

    /// `GroundingDinoForObjectDetection`'s heads for decoder layer `level`: class logits
    /// [B, Q, max_text_len] and boxes [B, Q, 4] = sigmoid(bbox_embed(h) + logit(reference of that
    /// layer's input)). Note `h` here is the layer-normed state, unlike in the refinement.
    pub fn predict_level(
        &self,
        out: &DecoderOutput,
        init_reference_points: &Tensor,
        level: usize,
        text: &Tensor,
        text_mask: &Tensor,
    ) -> Result<(Tensor, Tensor)> {
        let h = out.intermediate_hidden_states.narrow(1, level, 1)?.squeeze(1)?;
        let reference = if level == 0 {
            init_reference_points.clone()
        } else {
            out.intermediate_reference_points.narrow(1, level - 1, 1)?.squeeze(1)?
        };
        let logits = contrastive_logits(&h, text, text_mask, self.max_text_len)?;
        let delta = self.bbox_heads.layer(level)?.forward(&h)?;
        let boxes = candle_nn::ops::sigmoid(&(delta + inverse_sigmoid(&reference, LOGIT_EPS)?)?)?;
        Ok((logits, boxes))
    }

    /// `logits` and `pred_boxes` of the model (the last layer's heads).
    pub fn predict(
        &self,
        out: &DecoderOutput,
        init_reference_points: &Tensor,
        text: &Tensor,
        text_mask: &Tensor,
    ) -> Result<(Tensor, Tensor)> {
        let last =
            self.layers.len().checked_sub(1).ok_or_else(|| candle_core::Error::Msg("no decoder layers".into()))?;
        self.predict_level(out, init_reference_points, last, text, text_mask)
    }

    pub fn num_layers(&self) -> usize {
        self.layers.len()
    }
}

/// Everything after the encoder, as `GroundingDinoForObjectDetection` returns it.
#[derive(Clone, Debug)]
pub struct DetectionOutput {
    /// [B, Q, max_text_len], -inf where no token.
    pub logits: Tensor,
    /// [B, Q, 4] cxcywh in [0, 1].
    pub pred_boxes: Tensor,
    pub last_hidden_state: Tensor,
    pub init_reference_points: Tensor,
    pub intermediate_reference_points: Tensor,
    pub intermediate_hidden_states: Tensor,
    /// [B, Q] u32 selected proposal indices.
    pub topk_proposals: Tensor,
}

/// Query selection + decoder + heads.
#[derive(Clone, Debug)]
pub struct DetectionHead {
    pub query_selection: QuerySelection,
    pub decoder: Decoder,
}

impl DetectionHead {
    /// `root` is the checkpoint root VarBuilder.
    pub fn new(root: VarBuilder, cfg: &GroundingDinoConfig, gemm: GemmPrecision) -> Result<Self> {
        Ok(Self {
            query_selection: QuerySelection::new(root.clone(), cfg, gemm)?,
            decoder: Decoder::new(root, cfg, gemm)?,
        })
    }

    pub fn forward(&self, mem: &Memory) -> Result<DetectionOutput> {
        let QuerySelectionOutput { topk_proposals, reference_points, target, .. } =
            self.query_selection.forward(mem.vision, mem.vision_mask, mem.spatial_shapes, mem.text, mem.text_mask)?;
        let out = self.decoder.forward(&target, &reference_points, mem)?;
        let (logits, pred_boxes) = self.decoder.predict(&out, &reference_points, mem.text, mem.text_mask)?;
        Ok(DetectionOutput {
            logits,
            pred_boxes,
            last_hidden_state: out.last_hidden_state,
            init_reference_points: reference_points,
            intermediate_reference_points: out.intermediate_reference_points,
            intermediate_hidden_states: out.intermediate_hidden_states,
            topk_proposals,
        })
    }
}
