//! The AoMSG decoder ("DecoderAssociator"): box queries conditioned on place and RoI
//! features, a post-norm PyTorch `TransformerDecoder` over the projected patch tokens, and
//! linear place/object heads (reference-semantics.md section 4).

use candle_core::{DType, Device, Module, Result, Tensor};
use candle_nn::{LayerNorm, Linear, VarBuilder};

use super::kernels::dense::Dense;
use super::kernels::gemm::GemmPrecision;
use super::preprocess::MODEL_SIZE;

/// Decoder dimensions. Everything but `num_heads` is read off the tensor shapes; the
/// published checkpoint does not store the head count, which its variant name implies.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct AomsgConfig {
    pub hidden_dim: usize,
    pub num_heads: usize,
    pub num_layers: usize,
    pub output_dim: usize,
    /// Width of the backbone tokens the projections take (object_dim = place_dim).
    pub feature_dim: usize,
    /// Rows of `pos_embed` (1 + number of patches the decoder was trained with).
    pub num_positions: usize,
}

/// The tensor names and shapes AoMSG needs, for the given dimensions. Weight loading
/// checks a checkpoint against this list so that every missing or mis-shaped tensor is
/// reported at once.
pub fn expected_tensors(cfg: &AomsgConfig) -> Vec<(String, Vec<usize>)> {
    let h = cfg.hidden_dim;
    let mut v = vec![
        ("whole_box".to_string(), vec![4]),
        ("pos_embed".to_string(), vec![1, cfg.num_positions, h]),
        ("box_emb.weight".to_string(), vec![h, 4]),
        ("object_proj.weight".to_string(), vec![h, cfg.feature_dim]),
        ("place_proj.weight".to_string(), vec![h, cfg.feature_dim]),
        ("object_head.weight".to_string(), vec![cfg.output_dim, h]),
        ("object_head.bias".to_string(), vec![cfg.output_dim]),
        ("place_head.weight".to_string(), vec![cfg.output_dim, h]),
        ("place_head.bias".to_string(), vec![cfg.output_dim]),
        ("decoder.norm.weight".to_string(), vec![h]),
        ("decoder.norm.bias".to_string(), vec![h]),
    ];
    for i in 0..cfg.num_layers {
        let p = format!("decoder.layers.{i}");
        for attn in ["self_attn", "multihead_attn"] {
            v.push((format!("{p}.{attn}.in_proj_weight"), vec![3 * h, h]));
            v.push((format!("{p}.{attn}.in_proj_bias"), vec![3 * h]));
            v.push((format!("{p}.{attn}.out_proj.weight"), vec![h, h]));
            v.push((format!("{p}.{attn}.out_proj.bias"), vec![h]));
        }
        v.push((format!("{p}.linear1.weight"), vec![4 * h, h]));
        v.push((format!("{p}.linear1.bias"), vec![4 * h]));
        v.push((format!("{p}.linear2.weight"), vec![h, 4 * h]));
        v.push((format!("{p}.linear2.bias"), vec![h]));
        for n in 1..=3 {
            v.push((format!("{p}.norm{n}.weight"), vec![h]));
            v.push((format!("{p}.norm{n}.bias"), vec![h]));
        }
    }
    v
}

/// `nn.MultiheadAttention` with packed `in_proj_weight` rows [Wq; Wk; Wv].
struct MultiheadAttention {
    wq: Dense,
    wk: Dense,
    wv: Dense,
    out: Dense,
    heads: usize,
}

impl MultiheadAttention {
    fn new(vb: VarBuilder, h: usize, heads: usize) -> Result<Self> {
        let w = vb.get((3 * h, h), "in_proj_weight")?;
        let b = vb.get(3 * h, "in_proj_bias")?;
        let part = |i: usize| -> Result<Dense> { f32_dense(&w.narrow(0, i * h, h)?, Some(&b.narrow(0, i * h, h)?)) };
        Ok(Self { wq: part(0)?, wk: part(1)?, wv: part(2)?, out: linear(vb.pp("out_proj"), h, h)?, heads })
    }

    fn split_heads(&self, x: &Tensor) -> Result<Tensor> {
        let (b, n, h) = x.dims3()?;
        x.reshape((b, n, self.heads, h / self.heads))?.transpose(1, 2)?.contiguous()
    }

    /// `key_bias`: (B, 1, 1, Lk) additive mask, 0 for keys to use and -inf for padding.
    fn forward(&self, q: &Tensor, kv: &Tensor, key_bias: Option<&Tensor>) -> Result<Tensor> {
        let (b, lq, h) = q.dims3()?;
        let head_dim = h / self.heads;
        let q = self.split_heads(&self.wq.forward(q)?)?;
        let k = self.split_heads(&self.wk.forward(kv)?)?;
        let v = self.split_heads(&self.wv.forward(kv)?)?;
        let mut scores = (q.matmul(&k.t()?)? * (1.0 / (head_dim as f64).sqrt()))?;
        if let Some(bias) = key_bias {
            scores = scores.broadcast_add(bias)?;
        }
        let probs = candle_nn::ops::softmax_last_dim(&scores)?;
        let ctx = probs.matmul(&v)?.transpose(1, 2)?.reshape((b, lq, h))?;
        self.out.forward(&ctx)
    }
}

struct DecoderLayer {
    self_attn: MultiheadAttention,
    cross_attn: MultiheadAttention,
    linear1: Dense,
    linear2: Dense,
    norm1: LayerNorm,
    norm2: LayerNorm,
    norm3: LayerNorm,
}

/// The decoder's projections stay f32 in every precision (`--precision bf16` is the
/// backbone's); [`Dense`] runs them on MKL in an mkl build, else on candle's matmul.
fn f32_dense(weight: &Tensor, bias: Option<&Tensor>) -> Result<Dense> {
    Dense::new(weight, bias, GemmPrecision::F32)
}

/// `nn.Linear(inp, out)` with bias, f32 like every decoder projection.
fn linear(vb: VarBuilder, inp: usize, out: usize) -> Result<Dense> {
    Dense::linear(vb, inp, out, GemmPrecision::F32)
}

fn layer_norm(h: usize, vb: VarBuilder) -> Result<LayerNorm> {
    candle_nn::layer_norm(h, candle_nn::LayerNormConfig { eps: 1e-5, ..Default::default() }, vb)
}

impl DecoderLayer {
    fn new(vb: VarBuilder, cfg: &AomsgConfig) -> Result<Self> {
        let h = cfg.hidden_dim;
        Ok(Self {
            self_attn: MultiheadAttention::new(vb.pp("self_attn"), h, cfg.num_heads)?,
            cross_attn: MultiheadAttention::new(vb.pp("multihead_attn"), h, cfg.num_heads)?,
            linear1: linear(vb.pp("linear1"), h, 4 * h)?,
            linear2: linear(vb.pp("linear2"), 4 * h, h)?,
            norm1: layer_norm(h, vb.pp("norm1"))?,
            norm2: layer_norm(h, vb.pp("norm2"))?,
            norm3: layer_norm(h, vb.pp("norm3"))?,
        })
    }

    /// Post-norm, as `nn.TransformerDecoderLayer(norm_first=False)` at inference.
    fn forward(&self, x: &Tensor, memory: &Tensor, query_bias: &Tensor) -> Result<Tensor> {
        let x = self.norm1.forward(&(x + self.self_attn.forward(x, x, Some(query_bias))?)?)?;
        let x = self.norm2.forward(&(&x + self.cross_attn.forward(&x, memory, None)?)?)?;
        let ff = self.linear2.forward(&super::kernels::ops::gelu_erf(&self.linear1.forward(&x)?)?)?;
        self.norm3.forward(&(x + ff)?)
    }
}

/// One frame's decoder input: the backbone tokens come batched separately.
pub struct FrameObjects<'a> {
    /// Un-enlarged boxes in 224 space.
    pub boxes_224: &'a [[f32; 4]],
    /// RoI features, one `feature_dim` row per box.
    pub roi_features: &'a [Vec<f32>],
}

/// Decoder output of one frame.
#[derive(Clone, Debug, PartialEq)]
pub struct FrameVectors {
    pub place: Vec<f32>,
    pub objects: Vec<Vec<f32>>,
}

pub struct Aomsg {
    cfg: AomsgConfig,
    whole_box: Tensor,
    pos_embed: Tensor,
    box_emb: Linear,
    object_proj: Dense,
    place_proj: Dense,
    object_head: Linear,
    place_head: Linear,
    layers: Vec<DecoderLayer>,
    norm: LayerNorm,
}

impl Aomsg {
    pub fn new(vb: VarBuilder, cfg: &AomsgConfig) -> Result<Self> {
        if cfg.num_heads == 0 || !cfg.hidden_dim.is_multiple_of(cfg.num_heads) {
            candle_core::bail!("AoMSG hidden_dim {} is not divisible by num_heads {}", cfg.hidden_dim, cfg.num_heads);
        }
        let h = cfg.hidden_dim;
        let dec = vb.pp("decoder");
        let layers =
            (0..cfg.num_layers).map(|i| DecoderLayer::new(dec.pp("layers").pp(i), cfg)).collect::<Result<Vec<_>>>()?;
        let no_bias = |name: &str, out: usize, inp: usize| -> Result<Linear> {
            Ok(Linear::new(vb.get((out, inp), &format!("{name}.weight"))?, None))
        };
        Ok(Self {
            cfg: cfg.clone(),
            whole_box: vb.get(4, "whole_box")?,
            pos_embed: vb.get((1, cfg.num_positions, h), "pos_embed")?,
            box_emb: no_bias("box_emb", h, 4)?,
            object_proj: f32_dense(&vb.get((h, cfg.feature_dim), "object_proj.weight")?, None)?,
            place_proj: f32_dense(&vb.get((h, cfg.feature_dim), "place_proj.weight")?, None)?,
            object_head: candle_nn::linear(h, cfg.output_dim, vb.pp("object_head"))?,
            place_head: candle_nn::linear(h, cfg.output_dim, vb.pp("place_head"))?,
            layers,
            norm: layer_norm(h, dec.pp("norm"))?,
        })
    }

    pub fn config(&self) -> &AomsgConfig {
        &self.cfg
    }

    fn device(&self) -> &Device {
        self.whole_box.device()
    }

    /// Runs the decoder on a batch: `tokens` (B, L, feature_dim) last_hidden_state, and per
    /// frame its boxes and RoI features. Frames are padded to the largest K; padded slots,
    /// and (as in the published code) slots whose RoI feature is all zeros, are masked as
    /// self-attention keys.
    pub fn forward(&self, tokens: &Tensor, frames: &[FrameObjects]) -> Result<Vec<FrameVectors>> {
        let (b, l, d) = tokens.dims3()?;
        if b != frames.len() {
            candle_core::bail!("AoMSG: {b} token maps for {} frames", frames.len());
        }
        if d != self.cfg.feature_dim {
            candle_core::bail!("AoMSG expects {}-wide tokens, got {d}", self.cfg.feature_dim);
        }
        if l > self.cfg.num_positions {
            candle_core::bail!("AoMSG pos_embed has {} rows, tokens have {l}", self.cfg.num_positions);
        }
        let k_max = frames.iter().map(|f| f.boxes_224.len()).max().unwrap_or(0);
        let dev = self.device();
        let dtype = self.whole_box.dtype();

        let mut boxes = vec![0f32; b * k_max * 4];
        let mut feats = vec![0f32; b * k_max * d];
        let mut bias = vec![0f32; b * (1 + k_max)];
        for (i, f) in frames.iter().enumerate() {
            if f.roi_features.len() != f.boxes_224.len() {
                candle_core::bail!("frame {i}: {} boxes but {} RoI features", f.boxes_224.len(), f.roi_features.len());
            }
            for (j, (bx, ft)) in f.boxes_224.iter().zip(f.roi_features).enumerate() {
                if ft.len() != d {
                    candle_core::bail!("frame {i} box {j}: RoI feature has {} values, expected {d}", ft.len());
                }
                boxes[(i * k_max + j) * 4..][..4].copy_from_slice(bx);
                feats[(i * k_max + j) * d..][..d].copy_from_slice(ft);
                if ft.iter().all(|&v| v == 0.0) {
                    bias[i * (1 + k_max) + 1 + j] = f32::NEG_INFINITY;
                }
            }
            for j in f.boxes_224.len()..k_max {
                bias[i * (1 + k_max) + 1 + j] = f32::NEG_INFINITY;
            }
        }
        let to = |v: Vec<f32>, shape: &[usize]| -> Result<Tensor> { Tensor::from_vec(v, shape, dev)?.to_dtype(dtype) };
        let query_bias = to(bias, &[b, 1, 1, 1 + k_max])?;

        let place_feat = self.place_proj.forward(&tokens.to_dtype(dtype)?)?; // (B, L, h)
        let whole = self.whole_box.reshape((1, 1, 4))?.broadcast_as((b, 1, 4))?;
        let mut query_boxes = whole.contiguous()?;
        let mut conditioning = place_feat.mean_keepdim(1)?;
        if k_max > 0 {
            query_boxes = Tensor::cat(&[&query_boxes, &to(boxes, &[b, k_max, 4])?], 1)?;
            let obj = self.object_proj.forward(&to(feats, &[b, k_max, d])?)?;
            conditioning = Tensor::cat(&[&conditioning, &obj], 1)?;
        }
        let query = (self.box_emb.forward(&(query_boxes / MODEL_SIZE as f64)?)? + conditioning)?;
        let memory = place_feat.broadcast_add(&self.pos_embed.narrow(1, 0, l)?)?;

        let mut x = query;
        for layer in &self.layers {
            x = layer.forward(&x, &memory, &query_bias)?;
        }
        let x = self.norm.forward(&x)?;
        let place = self.place_head.forward(&x.narrow(1, 0, 1)?)?.squeeze(1)?;
        let place: Vec<Vec<f32>> = place.to_dtype(DType::F32)?.to_vec2()?;
        let objects: Vec<Vec<Vec<f32>>> = if k_max > 0 {
            self.object_head.forward(&x.narrow(1, 1, k_max)?)?.to_dtype(DType::F32)?.to_vec3()?
        } else {
            vec![Vec::new(); b]
        };
        Ok(place
            .into_iter()
            .zip(objects)
            .zip(frames)
            .map(|((place, mut objs), f)| {
                objs.truncate(f.boxes_224.len());
                FrameVectors { place, objects: objs }
            })
            .collect())
    }
}
