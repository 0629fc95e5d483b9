//! `GroundingDinoEncoder` plus the flattening that `GroundingDinoModel.forward` does before it (level embeddings,
//! valid ratios, flattened masks): per layer, image-text fusion, text self-attention ("text enhancer") and
//! multi-scale deformable self-attention over the image tokens.

use crate::model::detector::attention::MultiheadAttention;
use crate::model::detector::config::GroundingDinoConfig;
use crate::model::detector::ms_deform_attn::MultiscaleDeformableAttention;
use crate::model::detector::position::{get_sine_pos_embed, sine_position_embedding};
use candle_core::{DType, Device, Module, Result, Tensor, D};
use candle_nn::VarBuilder;

use super::ffn::FeedForward;
use super::norm::{layer_norm, LayerNorm};
use crate::model::kernels::gemm::{Activation, GemmPrecision};
use crate::model::kernels::ops::{add, add_scaled};

use super::linear::{linear, Linear};

/// Everything the query selection and the decoder need from the encoder.
#[derive(Debug, Clone)]
pub struct EncoderOutput {
    /// [B, S, d]: all levels flattened row-major, level 0 first.
    pub vision: Tensor,
    /// [B, T, d].
    pub text: Tensor,
    /// (h, w) per level.
    pub spatial_shapes: Vec<(usize, usize)>,
    /// First row of each level in `vision`.
    pub level_start_index: Vec<usize>,
    /// [B, L, 2] f32, (valid width / w, valid height / h) per level.
    pub valid_ratios: Tensor,
    /// [B, S] u8, 1 on real pixels, 0 on padding (HF's `mask_flatten`).
    pub mask_flatten: Tensor,
}

/// `-inf` where `pad` is nonzero, 0 elsewhere: adding it is `masked_fill(pad, -inf)` for finite logits.
fn neg_inf_bias(pad: &Tensor) -> Result<Tensor> {
    let zeros = Tensor::zeros(pad.shape(), DType::F32, pad.device())?;
    let neg = Tensor::full(f32::NEG_INFINITY, pad.shape(), pad.device())?;
    pad.ne(0u8)?.where_cond(&neg, &zeros)
}

/// `GroundingDinoBiMultiHeadAttention`: image tokens attend to text tokens and text tokens to image tokens,
/// through one shared logit matrix.
#[derive(Debug, Clone)]
struct BiMultiHeadAttention {
    vision_proj: Linear,
    text_proj: Linear,
    values_vision_proj: Linear,
    values_text_proj: Linear,
    out_vision_proj: Linear,
    out_text_proj: Linear,
    num_heads: usize,
}

impl BiMultiHeadAttention {
    fn new(vb: VarBuilder, cfg: &GroundingDinoConfig, gemm: GemmPrecision) -> Result<Self> {
        let d = cfg.d_model;
        let embed = cfg.encoder_ffn_dim / 2;
        let num_heads = cfg.encoder_attention_heads / 2;
        if num_heads == 0 || !embed.is_multiple_of(num_heads) {
            candle_core::bail!("fusion embed_dim {embed} not divisible by {num_heads} heads");
        }
        // The reference scales the projected queries; scaling the projection instead saves a
        // pass over [S, embed] (73 MB at 800x1066) per layer.
        let scale = ((embed / num_heads) as f64).powf(-0.5);
        let vp = vb.pp("vision_proj");
        let vision_proj =
            Linear::new((vp.get((embed, d), "weight")? * scale)?, Some((vp.get(embed, "bias")? * scale)?), gemm)?;
        Ok(Self {
            vision_proj,
            text_proj: linear(d, embed, vb.pp("text_proj"), gemm)?,
            values_vision_proj: linear(d, embed, vb.pp("values_vision_proj"), gemm)?,
            values_text_proj: linear(d, embed, vb.pp("values_text_proj"), gemm)?,
            out_vision_proj: linear(embed, d, vb.pp("out_vision_proj"), gemm)?,
            out_text_proj: linear(embed, d, vb.pp("out_text_proj"), gemm)?,
            num_heads,
        })
    }

    /// vision_pad_bias: [B, 1, 1, N], text_pad_bias: [B, 1, 1, T] (0 or -inf). Returns (delta vision, delta text).
    fn forward(
        &self,
        vision: &Tensor,
        text: &Tensor,
        vision_pad_bias: &Tensor,
        text_pad_bias: &Tensor,
    ) -> Result<(Tensor, Tensor)> {
        let q = self.vision_proj.forward(vision)?;
        let k = self.text_proj.forward(text)?;
        let v_vision = self.values_vision_proj.forward(vision)?;
        let v_text = self.values_text_proj.forward(text)?;
        #[cfg(msg_mkl)]
        if q.device().is_cpu() && q.dtype() == DType::F32 {
            let (vision_out, text_out) = super::fusion_attention::bi_attention_tensors(
                (&q, &k, &v_vision, &v_text),
                vision_pad_bias,
                text_pad_bias,
                self.num_heads,
            )?;
            return Ok((self.out_vision_proj.forward(&vision_out)?, self.out_text_proj.forward(&text_out)?));
        }
        let (vision_out, text_out) =
            bi_attention_tensor_ops((&q, &k, &v_vision, &v_text), vision_pad_bias, text_pad_bias, self.num_heads)?;
        Ok((self.out_vision_proj.forward(&vision_out)?, self.out_text_proj.forward(&text_out)?))
    }
}

/// [B, N, e] -> [B, heads, N, e / heads]
fn split_heads(x: &Tensor, heads: usize) -> Result<Tensor> {
    let (b, n, e) = x.dims3()?;
    x.reshape((b, n, heads, e / heads))?.transpose(1, 2)?.contiguous()
}

/// [B, heads, N, head_dim] -> [B, N, heads * head_dim]
fn merge_heads(x: &Tensor) -> Result<Tensor> {
    let (b, heads, n, hd) = x.dims4()?;
    x.transpose(1, 2)?.reshape((b, n, heads * hd))
}

/// The fusion's attention core after the input projections as tensor ops (every device;
/// an MKL build's CPU path is `fusion_attention.rs`). Returns the vision and text contexts.
fn bi_attention_tensor_ops(
    (q, k, v_vision, v_text): (&Tensor, &Tensor, &Tensor, &Tensor),
    vision_pad_bias: &Tensor,
    text_pad_bias: &Tensor,
    heads: usize,
) -> Result<(Tensor, Tensor)> {
    let (q, k) = (split_heads(q, heads)?, split_heads(k, heads)?);
    let (v_vision, v_text) = (split_heads(v_vision, heads)?, split_heads(v_text, heads)?);
    // [B, heads, N, T]; the max is over the whole batch, as in the reference.
    let logits = q.matmul(&k.t()?)?;
    let logits = logits.broadcast_sub(&logits.max_all()?)?.clamp(-50000f32, 50000f32)?;

    let text_logits = logits.transpose(2, 3)?.contiguous()?;
    let text_logits = text_logits.broadcast_sub(&text_logits.max_keepdim(D::Minus1)?)?;
    let text_logits = text_logits.clamp(-50000f32, 50000f32)?.broadcast_add(vision_pad_bias)?;
    let text_probs = candle_nn::ops::softmax_last_dim(&text_logits)?;

    let vision_probs = candle_nn::ops::softmax_last_dim(&logits.broadcast_add(text_pad_bias)?)?;
    Ok((merge_heads(&vision_probs.matmul(&v_text)?)?, merge_heads(&text_probs.matmul(&v_vision)?)?))
}

/// `GroundingDinoFusionLayer`: pre-LN on both streams, residual from the normalised inputs, layer scales.
#[derive(Debug, Clone)]
struct FusionLayer {
    layer_norm_vision: LayerNorm,
    layer_norm_text: LayerNorm,
    attn: BiMultiHeadAttention,
    vision_param: Tensor,
    text_param: Tensor,
}

impl FusionLayer {
    fn new(vb: VarBuilder, cfg: &GroundingDinoConfig, gemm: GemmPrecision) -> Result<Self> {
        let d = cfg.d_model;
        Ok(Self {
            layer_norm_vision: layer_norm(d, cfg.layer_norm_eps, vb.pp("layer_norm_vision"))?,
            layer_norm_text: layer_norm(d, cfg.layer_norm_eps, vb.pp("layer_norm_text"))?,
            attn: BiMultiHeadAttention::new(vb.pp("attn"), cfg, gemm)?,
            vision_param: vb.get(d, "vision_param")?,
            text_param: vb.get(d, "text_param")?,
        })
    }

    fn forward(
        &self,
        vision: &Tensor,
        text: &Tensor,
        vision_bias: &Tensor,
        text_bias: &Tensor,
    ) -> Result<(Tensor, Tensor)> {
        let vision = self.layer_norm_vision.forward(vision)?;
        let text = self.layer_norm_text.forward(text)?;
        let (dv, dt) = self.attn.forward(&vision, &text, vision_bias, text_bias)?;
        let vision = add_scaled(&vision, &dv, &self.vision_param)?;
        let text = add_scaled(&text, &dt, &self.text_param)?;
        Ok((vision, text))
    }
}

/// `GroundingDinoTextEnhancerLayer`: post-LN self-attention over the text with q = k = text + position embedding.
#[derive(Debug, Clone)]
struct TextEnhancerLayer {
    self_attn: MultiheadAttention,
    ffn: FeedForward,
    layer_norm_before: LayerNorm,
    layer_norm_after: LayerNorm,
}

impl TextEnhancerLayer {
    fn new(vb: VarBuilder, cfg: &GroundingDinoConfig, gemm: GemmPrecision) -> Result<Self> {
        let d = cfg.d_model;
        let ffn = cfg.encoder_ffn_dim / 2;
        Ok(Self {
            self_attn: MultiheadAttention::new(vb.pp("self_attn"), d, cfg.encoder_attention_heads / 2, gemm)?,
            ffn: FeedForward::new(vb.pp("fc1"), vb.pp("fc2"), d, ffn, Activation::Relu, gemm)?,
            layer_norm_before: layer_norm(d, cfg.layer_norm_eps, vb.pp("layer_norm_before"))?,
            layer_norm_after: layer_norm(d, cfg.layer_norm_eps, vb.pp("layer_norm_after"))?,
        })
    }

    fn forward(&self, hidden: &Tensor, mask: &Tensor, pos: &Tensor) -> Result<Tensor> {
        let qk = (hidden + pos)?;
        let attn = self.self_attn.forward(&qk, &qk, hidden, Some(mask))?;
        let hidden = self.layer_norm_before.forward(&(hidden + attn)?)?;
        let ffn = self.ffn.forward(&hidden)?;
        self.layer_norm_after.forward(&(hidden + ffn)?)
    }
}

/// `GroundingDinoDeformableLayer`: post-LN deformable self-attention over the image tokens, then the FFN.
#[derive(Debug, Clone)]
struct DeformableLayer {
    self_attn: MultiscaleDeformableAttention,
    self_attn_layer_norm: LayerNorm,
    ffn: FeedForward,
    final_layer_norm: LayerNorm,
}

impl DeformableLayer {
    fn new(vb: VarBuilder, cfg: &GroundingDinoConfig, gemm: GemmPrecision) -> Result<Self> {
        let d = cfg.d_model;
        Ok(Self {
            self_attn: MultiscaleDeformableAttention::new(
                vb.pp("self_attn"),
                d,
                cfg.encoder_attention_heads,
                cfg.num_feature_levels,
                cfg.encoder_n_points,
                gemm,
            )?,
            self_attn_layer_norm: layer_norm(d, cfg.layer_norm_eps, vb.pp("self_attn_layer_norm"))?,
            ffn: FeedForward::new(vb.pp("fc1"), vb.pp("fc2"), d, cfg.encoder_ffn_dim, Activation::Relu, gemm)?,
            final_layer_norm: layer_norm(d, cfg.layer_norm_eps, vb.pp("final_layer_norm"))?,
        })
    }

    fn forward(
        &self,
        hidden: &Tensor,
        pos: &Tensor,
        reference_points: &Tensor,
        valid_mask: &Tensor,
        spatial_shapes: &[(usize, usize)],
    ) -> Result<Tensor> {
        let attn =
            self.self_attn.forward(hidden, Some(pos), reference_points, hidden, Some(valid_mask), spatial_shapes)?;
        let hidden = self.self_attn_layer_norm.forward(&add(hidden, &attn)?)?;
        let ffn = self.ffn.forward(&hidden)?;
        self.final_layer_norm.forward(&add(&hidden, &ffn)?)
    }
}

#[derive(Debug, Clone)]
struct EncoderLayer {
    fusion_layer: FusionLayer,
    text_enhancer_layer: TextEnhancerLayer,
    deformable_layer: DeformableLayer,
}

/// Per-forward tensors shared by all layers.
struct LayerInputs<'a> {
    vision_pos: &'a Tensor,
    reference_points: &'a Tensor,
    valid_mask: &'a Tensor,
    vision_pad_bias: &'a Tensor,
    text_pad_bias: &'a Tensor,
    text_self_mask: &'a Tensor,
    text_pos: &'a Tensor,
    spatial_shapes: &'a [(usize, usize)],
}

impl EncoderLayer {
    fn new(vb: VarBuilder, cfg: &GroundingDinoConfig, gemm: GemmPrecision) -> Result<Self> {
        Ok(Self {
            fusion_layer: FusionLayer::new(vb.pp("fusion_layer"), cfg, gemm)?,
            text_enhancer_layer: TextEnhancerLayer::new(vb.pp("text_enhancer_layer"), cfg, gemm)?,
            deformable_layer: DeformableLayer::new(vb.pp("deformable_layer"), cfg, gemm)?,
        })
    }

    fn forward(&self, vision: &Tensor, text: &Tensor, x: &LayerInputs) -> Result<(Tensor, Tensor)> {
        let (vision, text) = self.fusion_layer.forward(vision, text, x.vision_pad_bias, x.text_pad_bias)?;
        let text = self.text_enhancer_layer.forward(&text, x.text_self_mask, x.text_pos)?;
        let vision =
            self.deformable_layer.forward(&vision, x.vision_pos, x.reference_points, x.valid_mask, x.spatial_shapes)?;
        Ok((vision, text))
    }
}

/// `GroundingDinoEncoder` with `model.level_embed`.
#[derive(Debug, Clone)]
pub struct Encoder {
    layers: Vec<EncoderLayer>,
    level_embed: Tensor,
    d_model: usize,
    num_levels: usize,
    temperature: f64,
}

impl Encoder {
    /// `vb` at `model.encoder`. `level_embed` lives beside it (`model.level_embed`), so it is read from the parent
    /// of `vb`'s prefix.
    pub fn new(vb: VarBuilder, cfg: &GroundingDinoConfig, gemm: GemmPrecision) -> Result<Self> {
        let layers = (0..cfg.encoder_layers)
            .map(|i| EncoderLayer::new(vb.pp("layers").pp(i), cfg, gemm))
            .collect::<Result<Vec<_>>>()?;
        let prefix = vb.prefix();
        let parent = match prefix.rsplit_once('.') {
            Some((parent, _)) => vb.root().pp(parent),
            None => vb.root(),
        };
        let level_embed = parent.get((cfg.num_feature_levels, cfg.d_model), "level_embed")?;
        Ok(Self {
            layers,
            level_embed,
            d_model: cfg.d_model,
            num_levels: cfg.num_feature_levels,
            temperature: cfg.positional_embedding_temperature,
        })
    }

    /// features: per level [B, d, h, w] (the input projections, level 0 = highest resolution first);
    /// masks: per level [B, h, w], nonzero on real pixels; text: [B, T, d] after `text_projection`;
    /// text_attention_mask: [B, T], nonzero on real tokens; text_self_attention_mask: [B, T, T], nonzero where
    /// token i may attend to token j; text_position_ids: [B, T] (per-phrase positions).
    pub fn forward(
        &self,
        features: &[Tensor],
        masks: &[Tensor],
        text: &Tensor,
        text_attention_mask: &Tensor,
        text_self_attention_mask: &Tensor,
        text_position_ids: &Tensor,
    ) -> Result<EncoderOutput> {
        if features.len() != self.num_levels || masks.len() != self.num_levels {
            candle_core::bail!(
                "encoder expects {} levels, got {} features and {} masks",
                self.num_levels,
                features.len(),
                masks.len()
            );
        }
        let device = text.device().clone();
        let b = features[0].dim(0)?;
        let mut sources = Vec::with_capacity(self.num_levels);
        let mut flat_masks = Vec::with_capacity(self.num_levels);
        let mut pos = Vec::with_capacity(self.num_levels);
        let mut spatial_shapes = Vec::with_capacity(self.num_levels);
        let mut level_start_index = Vec::with_capacity(self.num_levels);
        let mut ratios: Vec<[f32; 2]> = Vec::with_capacity(b * self.num_levels);
        let mut per_level_ratios = Vec::with_capacity(self.num_levels);
        let mut start = 0;
        for (level, (feature, mask)) in features.iter().zip(masks).enumerate() {
            let (_, c, h, w) = feature.dims4()?;
            if c != self.d_model || mask.dims() != [b, h, w] {
                candle_core::bail!("level {level}: feature {:?} and mask {:?} disagree", feature.dims(), mask.dims());
            }
            let mask = mask.ne(0u8)?;
            let p = sine_position_embedding(&mask, self.d_model / 2, self.temperature)?;
            let p = p.flatten_from(2)?.transpose(1, 2)?;
            pos.push(p.broadcast_add(&self.level_embed.get(level)?.reshape((1, 1, self.d_model))?)?);
            sources.push(feature.flatten_from(2)?.transpose(1, 2)?);
            flat_masks.push(mask.flatten_from(1)?);
            per_level_ratios.push(valid_ratio(&mask)?);
            spatial_shapes.push((h, w));
            level_start_index.push(start);
            start += h * w;
        }
        for bi in 0..b {
            for r in &per_level_ratios {
                ratios.push(r[bi]);
            }
        }
        let vision = Tensor::cat(&sources, 1)?.contiguous()?;
        let vision_pos = Tensor::cat(&pos, 1)?.contiguous()?;
        let mask_flatten = Tensor::cat(&flat_masks, 1)?;
        let flat: Vec<f32> = ratios.iter().flatten().copied().collect();
        let valid_ratios = Tensor::from_vec(flat, (b, self.num_levels, 2), &device)?;
        let reference_points = reference_points(&spatial_shapes, &ratios, b, &device)?;

        // Padding -> -inf biases for the fusion; the text self-attention mask becomes (1 - m) * f32::MIN.
        let vision_pad_bias = neg_inf_bias(&mask_flatten.eq(0u8)?)?.unsqueeze(1)?.unsqueeze(1)?;
        let text_pad_bias = neg_inf_bias(&text_attention_mask.eq(0u8)?)?.unsqueeze(1)?.unsqueeze(1)?;
        let allowed = text_self_attention_mask.ne(0u8)?.to_dtype(DType::F32)?;
        let text_self_mask = (allowed.affine(-1.0, 1.0)? * f32::MIN as f64)?.unsqueeze(1)?;
        let text_pos = get_sine_pos_embed(&text_position_ids.unsqueeze(D::Minus1)?, self.d_model, 10000.0, false)?;

        let inputs = LayerInputs {
            vision_pos: &vision_pos,
            reference_points: &reference_points,
            valid_mask: &mask_flatten,
            vision_pad_bias: &vision_pad_bias,
            text_pad_bias: &text_pad_bias,
            text_self_mask: &text_self_mask,
            text_pos: &text_pos,
            spatial_shapes: &spatial_shapes,
        };
        let mut vision = vision;
        let mut text = text.clone();
        for layer in &self.layers {
            (vision, text) = layer.forward(&vision, &text, &inputs)?;
        }
        Ok(EncoderOutput { vision, text, spatial_shapes, level_start_index, valid_ratios, mask_flatten })
    }
}

/// `get_valid_ratio` of a bool-like mask [B, h, w]: per batch (valid width / w, valid height / h), counting the
/// first column and the first row.
fn valid_ratio(mask: &Tensor) -> Result<Vec<[f32; 2]>> {
    let (_, h, w) = mask.dims3()?;
    let m = mask.to_dtype(DType::F32)?;
    let vh: Vec<f32> = m.narrow(2, 0, 1)?.sum((1, 2))?.to_vec1()?;
    let vw: Vec<f32> = m.narrow(1, 0, 1)?.sum((1, 2))?.to_vec1()?;
    Ok(vw.iter().zip(&vh).map(|(&vw, &vh)| [vw / w as f32, vh / h as f32]).collect())
}

/// `GroundingDinoEncoder.get_reference_points`: cell centres over the valid area of their own level, then scaled
/// by every level's valid ratio: [B, S, L, 2] (x, y). `ratios` is [B][L] of (w, h) ratios.
fn reference_points(shapes: &[(usize, usize)], ratios: &[[f32; 2]], b: usize, device: &Device) -> Result<Tensor> {
    let l = shapes.len();
    let s: usize = shapes.iter().map(|(h, w)| h * w).sum();
    let mut out = Vec::with_capacity(b * s * l * 2);
    for bi in 0..b {
        let r = &ratios[bi * l..(bi + 1) * l];
        for (level, &(h, w)) in shapes.iter().enumerate() {
            let den_y = r[level][1] * h as f32;
            let den_x = r[level][0] * w as f32;
            for y in 0..h {
                for x in 0..w {
                    let ry = (y as f32 + 0.5) / den_y;
                    let rx = (x as f32 + 0.5) / den_x;
                    for rl in r {
                        out.push(rx * rl[0]);
                        out.push(ry * rl[1]);
                    }
                }
            }
        }
    }
    Tensor::from_vec(out, (b, s, l, 2), device)
}

#[cfg(all(test, msg_mkl))]
mod tests {
    use super::*;

    /// The MKL kernel against the tensor formulation: two images, padding on both sides,
    /// rows across several product blocks.
    #[test]
    fn fused_bi_attention_matches_tensor_ops() -> Result<()> {
        let dev = Device::Cpu;
        let (b, n, t, heads, hd) = (2, 600, 7, 2, 8);
        let e = heads * hd;
        let q = (Tensor::randn(0f32, 1.0, (b, n, e), &dev)? * 0.5)?;
        let k = Tensor::randn(0f32, 1.0, (b, t, e), &dev)?;
        let v_vision = Tensor::randn(0f32, 1.0, (b, n, e), &dev)?;
        let v_text = Tensor::randn(0f32, 1.0, (b, t, e), &dev)?;
        let vision_pad: Vec<u8> = (0..b * n).map(|i| u8::from(i >= n && i % n >= 450)).collect();
        let text_pad: Vec<u8> = (0..b * t).map(|i| u8::from(i % t >= 5 && i >= t)).collect();
        let vision_bias = neg_inf_bias(&Tensor::from_vec(vision_pad, (b, n), &dev)?)?.unsqueeze(1)?.unsqueeze(1)?;
        let text_bias = neg_inf_bias(&Tensor::from_vec(text_pad, (b, t), &dev)?)?.unsqueeze(1)?.unsqueeze(1)?;
        let inputs = (&q, &k, &v_vision, &v_text);
        let (gv, gt) = super::super::fusion_attention::bi_attention_tensors(inputs, &vision_bias, &text_bias, heads)?;
        let (wv, wt) = bi_attention_tensor_ops(inputs, &vision_bias, &text_bias, heads)?;
        for (got, want, what) in [(gv, wv, "vision"), (gt, wt, "text")] {
            assert_eq!(got.dims(), want.dims(), "{what}");
            let err = (got - want)?.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()?;
            assert!(err < 1e-5, "{what}: max error {err}");
        }
        Ok(())
    }
}
