//! Swin Transformer backbone with HF `SwinBackbone` semantics as GroundingDINO calls it
//! (`always_partition=True`, `output_hidden_states_before_downsampling=True`).
//!
//! Tensor prefix: `model.backbone.conv_encoder.model.` (pass that `VarBuilder`).
//! Hidden states are kept channels-last `[B, H, W, C]` between blocks so that LayerNorms and
//! linears run on contiguous rows; only the returned feature maps are NCHW.

use candle_core::{DType, Device, Module, Result, Tensor};
use candle_nn::VarBuilder;

use super::ffn::FeedForward;
use super::linear::{linear, linear_no_bias, Linear};
use super::ms_deform_attn::with_f32_slice;
use super::norm::{layer_norm, LayerNorm};
use super::window_attention::window_attention;
use super::windows::{gather, scatter_add, WindowGrid};
use crate::model::kernels::gemm::Activation;
use crate::model::kernels::gemm::GemmPrecision;

use crate::model::detector::config::SwinConfig;

/// HF builds `embeddings.norm`, `downsample.norm` and `hidden_states_norms.*` with
/// `nn.LayerNorm(dim)`, i.e. torch's default eps, not `config.layer_norm_eps`.
const TORCH_LN_EPS: f64 = 1e-5;
/// Value HF adds to attention scores between tokens of different shifted-window regions.
const SHIFT_MASK_VALUE: f32 = -100.0;

/// Nearest-neighbour downsampling of a `[B, H, W]` pixel mask to `[B, h, w]` (u8, 1 = valid),
/// as `F.interpolate(mask[None].float(), size=(h, w)).to(bool)[0]` does.
pub fn mask_for(pixel_mask: &Tensor, h: usize, w: usize) -> Result<Tensor> {
    let (_, in_h, in_w) = pixel_mask.dims3()?;
    let dev = pixel_mask.device();
    let rows = Tensor::from_vec(nearest_indices(in_h, h), h, dev)?;
    let cols = Tensor::from_vec(nearest_indices(in_w, w), w, dev)?;
    pixel_mask.index_select(&rows, 1)?.index_select(&cols, 2)?.ne(0f64)
}

/// torch's legacy `nearest` source index: `min(floor(dst * (in / out)), in - 1)` in f32.
fn nearest_indices(input: usize, output: usize) -> Vec<u32> {
    if input == output {
        return (0..output as u32).collect();
    }
    let scale = input as f32 / output as f32;
    (0..output).map(|i| ((i as f32 * scale).floor() as usize).min(input - 1) as u32).collect()
}

/// `relative_position_index` of a `ws x ws` window, flattened (row-major over (query, key)).
fn relative_position_index(ws: usize) -> Vec<u32> {
    let n = ws * ws;
    let mut idx = Vec::with_capacity(n * n);
    for i in 0..n {
        let (yi, xi) = (i / ws, i % ws);
        for j in 0..n {
            let (yj, xj) = (j / ws, j % ws);
            let dy = yi + ws - 1 - yj;
            let dx = xi + ws - 1 - xj;
            idx.push((dy * (2 * ws - 1) + dx) as u32);
        }
    }
    idx
}

/// A stage's SW-MSA mask, `[nW, ws*ws, ws*ws]`: as a tensor for other devices and as rows
/// for the CPU kernel, each made once per stage.
struct ShiftMask {
    tensor: Tensor,
    rows: Vec<f32>,
    windows: usize,
}

/// SW-MSA mask `[nW, ws*ws, ws*ws]` for a padded `hp x wp` map: 0 within a region, -100
/// across regions (regions as HF's `get_attn_mask` slices them).
fn shift_attention_mask(hp: usize, wp: usize, ws: usize, shift: usize, dev: &Device) -> Result<ShiftMask> {
    // slice(0, -ws), slice(-ws, -shift), slice(-shift, None)
    let region = |i: usize, len: usize| -> usize {
        if i < len - ws {
            0
        } else if i < len - shift {
            1
        } else {
            2
        }
    };
    let (nh, nw, n) = (hp / ws, wp / ws, ws * ws);
    let mut data = Vec::with_capacity(nh * nw * n * n);
    let mut labels = vec![0usize; n];
    for wy in 0..nh {
        for wx in 0..nw {
            for (t, label) in labels.iter_mut().enumerate() {
                let (y, x) = (wy * ws + t / ws, wx * ws + t % ws);
                *label = region(y, hp) * 3 + region(x, wp);
            }
            for &a in &labels {
                data.extend(labels.iter().map(|&b| if a == b { 0.0 } else { SHIFT_MASK_VALUE }));
            }
        }
    }
    Ok(ShiftMask { tensor: Tensor::from_slice(&data, (nh * nw, n, n), dev)?, rows: data, windows: nh * nw })
}

struct WindowAttention {
    /// query/key/value fused into one projection; the query part is pre-scaled by 1/sqrt(d).
    qkv: Linear,
    proj: Linear,
    /// `[heads, ws*ws, ws*ws]`, gathered once from `relative_position_bias_table`.
    rel_bias: Tensor,
    /// The same values for the CPU kernel.
    rel_bias_rows: Vec<f32>,
    heads: usize,
}

impl WindowAttention {
    fn new(vb: VarBuilder, dim: usize, heads: usize, ws: usize, qkv_bias: bool, gemm: GemmPrecision) -> Result<Self> {
        let head_dim = dim / heads;
        if head_dim * heads != dim {
            candle_core::bail!("swin: dim {dim} not divisible by {heads} heads");
        }
        let sv = vb.pp("self");
        let scale = 1.0 / (head_dim as f64).sqrt();
        let load = |name: &str| -> Result<(Tensor, Option<Tensor>)> {
            let w = sv.get((dim, dim), &format!("{name}.weight"))?;
            let b = if qkv_bias { Some(sv.get(dim, &format!("{name}.bias"))?) } else { None };
            Ok((w, b))
        };
        let (qw, qb) = load("query")?;
        let (kw, kb) = load("key")?;
        let (vw, vb_) = load("value")?;
        let weight = Tensor::cat(&[&(qw * scale)?, &kw, &vw], 0)?;
        let bias = match (qb, kb, vb_) {
            (Some(q), Some(k), Some(v)) => Some(Tensor::cat(&[&(q * scale)?, &k, &v], 0)?),
            _ => None,
        };
        let qkv = Linear::new(weight, bias, gemm)?;
        let proj = linear(dim, dim, vb.pp("output").pp("dense"), gemm)?;

        let n = ws * ws;
        let table = sv.get(((2 * ws - 1) * (2 * ws - 1), heads), "relative_position_bias_table")?;
        let index = Tensor::from_vec(relative_position_index(ws), n * n, table.device())?;
        let rel_bias = table.index_select(&index, 0)?.reshape((n, n, heads))?.permute((2, 0, 1))?.contiguous()?;
        let rel_bias_rows = rel_bias.flatten_all()?.to_dtype(DType::F32)?.to_vec1()?;
        Ok(Self { qkv, proj, rel_bias, rel_bias_rows, heads })
    }

    /// `windows`: `[B*nW, n, C]`; `mask` for shifted blocks.
    fn forward(&self, windows: &Tensor, mask: Option<&ShiftMask>) -> Result<Tensor> {
        let (bw, n, c) = windows.dims3()?;
        let hd = c / self.heads;
        let qkv = self.qkv.forward(windows)?;
        if qkv.device().is_cpu() && qkv.dtype() == DType::F32 {
            let ctx = with_f32_slice(&qkv, |rows| {
                Ok(window_attention(
                    rows,
                    bw,
                    n,
                    self.heads,
                    hd,
                    &self.rel_bias_rows,
                    mask.map(|m| (&m.rows[..], m.windows)),
                ))
            })?;
            return self.proj.forward(&Tensor::from_vec(ctx, (bw, n, c), qkv.device())?);
        }
        let qkv = qkv.reshape((bw, n, 3, self.heads, hd))?.permute((2, 0, 3, 1, 4))?;
        let q = qkv.get(0)?.contiguous()?;
        let k = qkv.get(1)?.contiguous()?;
        let v = qkv.get(2)?.contiguous()?;
        let scores = q.matmul(&k.t()?)?;
        let scores = match mask {
            None => scores.broadcast_add(&self.rel_bias)?,
            Some(mask) => {
                let (mask, nw) = (&mask.tensor, mask.windows);
                // One [nW, heads, n, n] bias so the big score tensor is touched once.
                let bias = mask.unsqueeze(1)?.broadcast_add(&self.rel_bias.unsqueeze(0)?)?;
                scores
                    .reshape((bw / nw, nw, self.heads, n, n))?
                    .broadcast_add(&bias)?
                    .reshape((bw, self.heads, n, n))?
            }
        };
        let probs = candle_nn::ops::softmax_last_dim(&scores)?;
        let ctx = probs.matmul(&v)?.transpose(1, 2)?.reshape((bw, n, c))?;
        self.proj.forward(&ctx)
    }
}

struct SwinBlock {
    norm_before: LayerNorm,
    attention: WindowAttention,
    norm_after: LayerNorm,
    mlp: FeedForward,
    window: usize,
    shift: usize,
}

impl SwinBlock {
    fn new(
        vb: VarBuilder,
        cfg: &SwinConfig,
        dim: usize,
        heads: usize,
        shift: usize,
        gemm: GemmPrecision,
    ) -> Result<Self> {
        let eps = cfg.layer_norm_eps;
        let hidden = (cfg.mlp_ratio * dim as f64) as usize;
        Ok(Self {
            norm_before: layer_norm(dim, eps, vb.pp("layernorm_before"))?,
            attention: WindowAttention::new(vb.pp("attention"), dim, heads, cfg.window_size, cfg.qkv_bias, gemm)?,
            norm_after: layer_norm(dim, eps, vb.pp("layernorm_after"))?,
            mlp: FeedForward::new(
                vb.pp("intermediate").pp("dense"),
                vb.pp("output").pp("dense"),
                dim,
                hidden,
                Activation::GeluErf,
                gemm,
            )?,
            window: cfg.window_size,
            shift,
        })
    }

    /// `x`: `[B, H, W, C]`; `mask`: the stage's SW-MSA mask (used only when shifted).
    fn forward(&self, x: &Tensor, mask: Option<&ShiftMask>) -> Result<Tensor> {
        let (b, h, w, c) = x.dims4()?;
        let ws = self.window;
        let x = if x.device().is_cpu() && x.dtype() == DType::F32 {
            let g = WindowGrid { b, h, w, c, ws, shift: self.shift };
            let windows = with_f32_slice(x, |rows| Ok(gather(rows, g, &self.norm_before)))?;
            let windows = Tensor::from_vec(windows, (g.windows(), ws * ws, c), x.device())?;
            let attn = self.attention.forward(&windows, if self.shift > 0 { mask } else { None })?;
            let x = with_f32_slice(x, |rows| with_f32_slice(&attn, |attn| Ok(scatter_add(rows, attn, g))))?;
            Tensor::from_vec(x, (b, h, w, c), attn.device())?
        } else {
            self.attend_with_tensor_ops(x, mask)?
        };
        crate::model::kernels::ops::add(&x, &self.mlp.forward(&self.norm_after.forward(&x)?)?)
    }

    /// The same as the CPU path's gather, attention and scatter, for other devices.
    fn attend_with_tensor_ops(&self, x: &Tensor, mask: Option<&ShiftMask>) -> Result<Tensor> {
        let (b, h, w, c) = x.dims4()?;
        let ws = self.window;
        let (hp, wp) = (h.div_ceil(ws) * ws, w.div_ceil(ws) * ws);
        let (nh, nw) = (hp / ws, wp / ws);
        let shift = self.shift as i32;

        // always_partition: pad after the norm (zeros take part in attention, as in HF).
        let xs = self.norm_before.forward(x)?.pad_with_zeros(1, 0, hp - h)?.pad_with_zeros(2, 0, wp - w)?;
        let xs = if shift > 0 { xs.roll(-shift, 1)?.roll(-shift, 2)? } else { xs };
        let windows = xs.reshape((b, nh, ws, nw, ws, c))?.permute((0, 1, 3, 2, 4, 5))?.contiguous()?.reshape((
            b * nh * nw,
            ws * ws,
            c,
        ))?;
        let attn = self.attention.forward(&windows, if shift > 0 { mask } else { None })?;
        let xs =
            attn.reshape((b, nh, nw, ws, ws, c))?.permute((0, 1, 3, 2, 4, 5))?.contiguous()?.reshape((b, hp, wp, c))?;
        let xs = if shift > 0 { xs.roll(shift, 1)?.roll(shift, 2)? } else { xs };
        let xs = if hp != h || wp != w { xs.narrow(1, 0, h)?.narrow(2, 0, w)?.contiguous()? } else { xs };

        x + xs
    }
}

struct PatchMerging {
    norm: LayerNorm,
    reduction: Linear,
}

impl PatchMerging {
    fn new(vb: VarBuilder, dim: usize, gemm: GemmPrecision) -> Result<Self> {
        Ok(Self {
            norm: layer_norm(4 * dim, TORCH_LN_EPS, vb.pp("norm"))?,
            reduction: linear_no_bias(4 * dim, 2 * dim, vb.pp("reduction"), gemm)?,
        })
    }

    /// `[B, H, W, C]` -> `[B, ceil(H/2), ceil(W/2), 2C]`.
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (b, h, w, c) = x.dims4()?;
        let x = x.pad_with_zeros(1, 0, h % 2)?.pad_with_zeros(2, 0, w % 2)?;
        let (h2, w2) = (h.div_ceil(2), w.div_ceil(2));
        // [b, h2, hi, w2, wi, c] -> [b, h2, w2, wi, hi, c]: channel blocks come out as
        // (hi,wi) = (0,0), (1,0), (0,1), (1,1), HF's x0, x1, x2, x3 order.
        let x =
            x.reshape((b, h2, 2, w2, 2, c))?.permute((0, 1, 3, 4, 2, 5))?.contiguous()?.reshape((b, h2, w2, 4 * c))?;
        self.reduction.forward(&self.norm.forward(&x)?)
    }
}

struct SwinStage {
    blocks: Vec<SwinBlock>,
    downsample: Option<PatchMerging>,
    window: usize,
    shift: usize,
}

impl SwinStage {
    /// Returns (hidden state before downsampling, input of the next stage), both `[B, H, W, C]`.
    fn forward(&self, x: &Tensor) -> Result<(Tensor, Option<Tensor>)> {
        let (_, h, w, _) = x.dims4()?;
        let ws = self.window;
        let mask = if self.blocks.iter().any(|b| b.shift > 0) {
            let (hp, wp) = (h.div_ceil(ws) * ws, w.div_ceil(ws) * ws);
            Some(shift_attention_mask(hp, wp, ws, self.shift, x.device())?)
        } else {
            None
        };
        let mut x = x.clone();
        for block in &self.blocks {
            x = block.forward(&x, mask.as_ref())?;
        }
        let next = match &self.downsample {
            Some(ds) => Some(ds.forward(&x)?),
            None => None,
        };
        Ok((x, next))
    }
}

/// HF `SwinBackbone` (as loaded under `model.backbone.conv_encoder.model`).
pub struct SwinBackbone {
    /// Patch-embedding conv as a `[embed, C*p*p]` linear over non-overlapping patches.
    patch_embed: Linear,
    embed_norm: LayerNorm,
    stages: Vec<SwinStage>,
    /// (stage number 1..=num_layers, its `hidden_states_norms.stageN`).
    out_norms: Vec<(usize, LayerNorm)>,
    patch_size: usize,
    num_channels: usize,
    out_channels: Vec<usize>,
}

impl SwinBackbone {
    /// `gemm`: the arithmetic of every projection (the patch embedding, q|k|v, MLPs, merges).
    pub fn new(vb: VarBuilder, cfg: &SwinConfig, gemm: GemmPrecision) -> Result<Self> {
        let (p, cin, embed) = (cfg.patch_size, cfg.num_channels, cfg.embed_dim);
        let num_layers = cfg.depths.len();
        if cfg.num_heads.len() != num_layers {
            candle_core::bail!("swin: depths and num_heads differ in length");
        }
        if cfg.window_size < 2 {
            candle_core::bail!("swin: window_size must be >= 2");
        }
        let ev = vb.pp("embeddings");
        let pv = ev.pp("patch_embeddings").pp("projection");
        let w = pv.get((embed, cin, p, p), "weight")?.reshape((embed, cin * p * p))?;
        let patch_embed = Linear::new(w, Some(pv.get(embed, "bias")?), gemm)?;
        let embed_norm = layer_norm(embed, TORCH_LN_EPS, ev.pp("norm"))?;

        let shift = cfg.window_size / 2;
        let mut stages = Vec::with_capacity(num_layers);
        for (i, (&depth, &heads)) in cfg.depths.iter().zip(&cfg.num_heads).enumerate() {
            let dim = embed << i;
            let lv = vb.pp("encoder").pp("layers").pp(i);
            let blocks = (0..depth)
                .map(|j| {
                    SwinBlock::new(lv.pp("blocks").pp(j), cfg, dim, heads, if j % 2 == 0 { 0 } else { shift }, gemm)
                })
                .collect::<Result<Vec<_>>>()?;
            let downsample =
                if i + 1 < num_layers { Some(PatchMerging::new(lv.pp("downsample"), dim, gemm)?) } else { None };
            stages.push(SwinStage { blocks, downsample, window: cfg.window_size, shift });
        }

        // out_indices index stage_names = ["stem", "stage1", ...]; HF's default is the last stage.
        let out_indices = if cfg.out_indices.is_empty() { vec![num_layers] } else { cfg.out_indices.clone() };
        let mut out_norms = Vec::with_capacity(out_indices.len());
        let mut out_channels = Vec::with_capacity(out_indices.len());
        for &k in &out_indices {
            if k == 0 || k > num_layers {
                candle_core::bail!("swin: out index {k} unsupported (stem output or out of range)");
            }
            let dim = embed << (k - 1);
            out_norms.push((k, layer_norm(dim, TORCH_LN_EPS, vb.pp("hidden_states_norms").pp(format!("stage{k}")))?));
            out_channels.push(dim);
        }
        Ok(Self { patch_embed, embed_norm, stages, out_norms, patch_size: p, num_channels: cin, out_channels })
    }

    /// Channels of each returned feature map (e.g. `[192, 384, 768]` for Swin-T stages 2-4).
    pub fn out_channels(&self) -> &[usize] {
        &self.out_channels
    }

    /// `pixel_values` `[B, 3, H, W]` f32 -> one NCHW map per out stage (strides 8, 16, 32 for
    /// stages 2, 3, 4), each after its `hidden_states_norms` LayerNorm.
    pub fn forward(&self, pixel_values: &Tensor) -> Result<Vec<Tensor>> {
        let (b, c, h, w) = pixel_values.dims4()?;
        if c != self.num_channels {
            candle_core::bail!("swin: expected {} channels, got {c}", self.num_channels);
        }
        let p = self.patch_size;
        let (hp, wp) = (h.div_ceil(p) * p, w.div_ceil(p) * p);
        let (gh, gw) = (hp / p, wp / p);
        let x = pixel_values.pad_with_zeros(3, 0, wp - w)?.pad_with_zeros(2, 0, hp - h)?;
        let patches = x
            .reshape((b, c, gh, p, gw, p))?
            .permute((0, 2, 4, 1, 3, 5))?
            .contiguous()?
            .reshape((b * gh * gw, c * p * p))?;
        let x = self.patch_embed.forward(&patches)?.reshape((b, gh, gw, ()))?;
        let mut x = self.embed_norm.forward(&x)?;

        let mut outs = Vec::with_capacity(self.out_norms.len());
        for (i, stage) in self.stages.iter().enumerate() {
            let (before, next) = stage.forward(&x)?;
            if let Some((_, norm)) = self.out_norms.iter().find(|(k, _)| *k == i + 1) {
                outs.push(norm.forward(&before)?.permute((0, 3, 1, 2))?.contiguous()?);
            }
            match next {
                Some(n) => x = n,
                None => break,
            }
        }
        Ok(outs)
    }

    /// `GroundingDinoConvEncoder.forward`: each feature map with the pixel mask (`[B, H, W]`,
    /// any dtype, nonzero = valid) resized to it (`[B, h, w]` u8).
    pub fn forward_with_masks(&self, pixel_values: &Tensor, pixel_mask: &Tensor) -> Result<Vec<(Tensor, Tensor)>> {
        self.forward(pixel_values)?
            .into_iter()
            .map(|f| {
                let (_, _, h, w) = f.dims4()?;
                let m = mask_for(pixel_mask, h, w)?;
                Ok((f, m))
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::DType;

    #[test]
    fn nearest_matches_torch_rule() {
        assert_eq!(nearest_indices(5, 5), vec![0, 1, 2, 3, 4]);
        assert_eq!(nearest_indices(800, 100)[..3], [0, 8, 16]);
        assert_eq!(nearest_indices(3, 2), vec![0, 1]);
    }

    #[test]
    fn relative_index_corners() {
        let idx = relative_position_index(7);
        assert_eq!(idx[0], 84); // (0,0)-(0,0) -> centre of the 13x13 table
        assert_eq!(idx[48], 0); // query (0,0), key (6,6)
        assert_eq!(idx[48 * 49], 168);
    }

    #[test]
    fn shift_mask_small_map() -> Result<()> {
        // A 7x7 padded map is one window: regions split at 4 (= 7 - 3) on each axis.
        let m = shift_attention_mask(7, 7, 7, 3, &Device::Cpu)?;
        assert_eq!((m.tensor.dims(), m.windows), (&[1, 49, 49][..], 1));
        let v: Vec<f32> = m.tensor.flatten_all()?.to_vec1()?;
        assert_eq!(v, m.rows);
        assert_eq!(v[1], 0.0); // (0,0) vs (0,1)
        assert_eq!(v[4], SHIFT_MASK_VALUE); // (0,0) vs (0,4)
        Ok(())
    }

    #[test]
    fn mask_dtype_and_values() -> Result<()> {
        let m = Tensor::new(&[[[1u8, 1, 0, 0], [1, 1, 0, 0]]], &Device::Cpu)?;
        let r = mask_for(&m, 1, 2)?;
        assert_eq!(r.dtype(), DType::U8);
        assert_eq!(r.flatten_all()?.to_vec1::<u8>()?, vec![1, 0]);
        Ok(())
    }
}
