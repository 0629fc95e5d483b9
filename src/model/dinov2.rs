//! DINOv2 (ViT-S/B/L/G, patch 14) with Hugging Face `Dinov2Model` tensor names, matching
//! transformers 4.32 numerics: LayerNorm eps from the config (1e-6), exact erf GELU,
//! layer scale, SwiGLU FFN for giant, and the bicubic position-embedding interpolation
//! with the `(n + 0.1) / 37` scale-factor rule the published checkpoint was trained with.

use candle_core::{DType, Device, Result, Tensor, D};
use candle_nn::VarBuilder;

use super::kernels::dense::{Dense, Mlp, SelfAttention};
use super::kernels::gemm::GemmPrecision;
use super::kernels::ops::{add_scaled, LayerNorm};
use std::collections::HashMap;
use std::sync::Mutex;

use super::bicubic::interpolate_bicubic_scale_factor;

/// The fields of a Hugging Face DINOv2 `config.json` this implementation reads.
#[derive(Clone, Debug, PartialEq, serde::Deserialize, serde::Serialize)]
pub struct Dinov2Config {
    pub hidden_size: usize,
    pub num_hidden_layers: usize,
    pub num_attention_heads: usize,
    #[serde(default = "default_patch")]
    pub patch_size: usize,
    #[serde(default = "default_image_size")]
    pub image_size: usize,
    #[serde(default = "default_channels")]
    pub num_channels: usize,
    #[serde(default = "default_eps")]
    pub layer_norm_eps: f64,
    #[serde(default = "default_mlp_ratio")]
    pub mlp_ratio: f64,
    #[serde(default = "default_true")]
    pub qkv_bias: bool,
    #[serde(default)]
    pub use_swiglu_ffn: bool,
    #[serde(default = "default_act")]
    pub hidden_act: String,
}

fn default_patch() -> usize {
    14
}
fn default_image_size() -> usize {
    518
}
fn default_channels() -> usize {
    3
}
fn default_eps() -> f64 {
    1e-6
}
fn default_mlp_ratio() -> f64 {
    4.0
}
fn default_true() -> bool {
    true
}
fn default_act() -> String {
    "gelu".into()
}

impl Dinov2Config {
    /// A DINOv2 ViT as published (patch 14, RGB, GELU MLP of ratio 4, q/k/v bias, eps 1e-6)
    /// of the given size; `image_size` fixes the learned position grid (518 for the hub's).
    pub fn standard(
        hidden_size: usize,
        num_hidden_layers: usize,
        num_attention_heads: usize,
        image_size: usize,
    ) -> Self {
        Self {
            hidden_size,
            num_hidden_layers,
            num_attention_heads,
            patch_size: 14,
            image_size,
            num_channels: 3,
            layer_norm_eps: 1e-6,
            mlp_ratio: 4.0,
            qkv_bias: true,
            use_swiglu_ffn: false,
            hidden_act: "gelu".into(),
        }
    }

    pub fn head_dim(&self) -> usize {
        self.hidden_size / self.num_attention_heads
    }

    /// Side of the square grid of learned position embeddings (37 for image_size 518).
    pub fn position_grid(&self) -> usize {
        self.image_size / self.patch_size
    }

    /// Checks the combinations the forward pass relies on, so a bad config fails at load.
    pub fn validate(&self) -> std::result::Result<(), String> {
        if self.hidden_size == 0 || self.num_attention_heads == 0 || self.num_hidden_layers == 0 {
            return Err("hidden_size, num_attention_heads and num_hidden_layers must be > 0".into());
        }
        if !self.hidden_size.is_multiple_of(self.num_attention_heads) {
            return Err(format!(
                "hidden_size {} is not divisible by num_attention_heads {}",
                self.hidden_size, self.num_attention_heads
            ));
        }
        if self.patch_size == 0 || self.image_size < self.patch_size {
            return Err(format!("bad patch_size {} / image_size {}", self.patch_size, self.image_size));
        }
        if !self.use_swiglu_ffn && self.hidden_act != "gelu" {
            return Err(format!("hidden_act {:?} is not supported (only \"gelu\")", self.hidden_act));
        }
        Ok(())
    }

    fn mlp_hidden(&self) -> usize {
        (self.hidden_size as f64 * self.mlp_ratio) as usize
    }

    /// HF `Dinov2SwiGLUFFN`: `round_up_8(int(mlp_hidden * 2/3))`.
    fn swiglu_hidden(&self) -> usize {
        ((self.mlp_hidden() as f64 * 2.0 / 3.0) as usize).div_ceil(8) * 8
    }
}

/// Every tensor name and shape the model reads, for complete error reports at load.
pub fn expected_tensors(cfg: &Dinov2Config) -> Vec<(String, Vec<usize>)> {
    let d = cfg.hidden_size;
    let p = cfg.patch_size;
    let g = cfg.position_grid();
    let mut v = vec![
        ("embeddings.cls_token".to_string(), vec![1, 1, d]),
        ("embeddings.position_embeddings".to_string(), vec![1, 1 + g * g, d]),
        ("embeddings.patch_embeddings.projection.weight".to_string(), vec![d, cfg.num_channels, p, p]),
        ("embeddings.patch_embeddings.projection.bias".to_string(), vec![d]),
        ("layernorm.weight".to_string(), vec![d]),
        ("layernorm.bias".to_string(), vec![d]),
    ];
    for i in 0..cfg.num_hidden_layers {
        let l = format!("encoder.layer.{i}");
        for n in ["norm1", "norm2"] {
            v.push((format!("{l}.{n}.weight"), vec![d]));
            v.push((format!("{l}.{n}.bias"), vec![d]));
        }
        for n in ["query", "key", "value"] {
            v.push((format!("{l}.attention.attention.{n}.weight"), vec![d, d]));
            if cfg.qkv_bias {
                v.push((format!("{l}.attention.attention.{n}.bias"), vec![d]));
            }
        }
        v.push((format!("{l}.attention.output.dense.weight"), vec![d, d]));
        v.push((format!("{l}.attention.output.dense.bias"), vec![d]));
        v.push((format!("{l}.layer_scale1.lambda1"), vec![d]));
        v.push((format!("{l}.layer_scale2.lambda1"), vec![d]));
        if cfg.use_swiglu_ffn {
            let h = cfg.swiglu_hidden();
            v.push((format!("{l}.mlp.weights_in.weight"), vec![2 * h, d]));
            v.push((format!("{l}.mlp.weights_in.bias"), vec![2 * h]));
            v.push((format!("{l}.mlp.weights_out.weight"), vec![d, h]));
            v.push((format!("{l}.mlp.weights_out.bias"), vec![d]));
        } else {
            let h = cfg.mlp_hidden();
            v.push((format!("{l}.mlp.fc1.weight"), vec![h, d]));
            v.push((format!("{l}.mlp.fc1.bias"), vec![h]));
            v.push((format!("{l}.mlp.fc2.weight"), vec![d, h]));
            v.push((format!("{l}.mlp.fc2.bias"), vec![d]));
        }
    }
    v
}

struct PatchEmbeddings {
    /// The stride-P convolution as one (hidden x C*P*P) projection over unfolded patches.
    proj: Dense,
    patch: usize,
    channels: usize,
}

impl PatchEmbeddings {
    fn new(vb: VarBuilder, cfg: &Dinov2Config, gemm: GemmPrecision) -> Result<Self> {
        let p = cfg.patch_size;
        let w = vb.get((cfg.hidden_size, cfg.num_channels, p, p), "projection.weight")?;
        let bias = vb.get(cfg.hidden_size, "projection.bias")?;
        let proj = Dense::new(&w.reshape((cfg.hidden_size, cfg.num_channels * p * p))?, Some(&bias), gemm)?;
        Ok(Self { proj, patch: p, channels: cfg.num_channels })
    }

    /// (B, C, H, W) -> (B, hp*wp, D); like a stride-P conv, trailing pixels are dropped.
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (b, c, h, w) = x.dims4()?;
        let p = self.patch;
        let (hp, wp) = (h / p, w / p);
        let x = if hp * p != h || wp * p != w { x.narrow(2, 0, hp * p)?.narrow(3, 0, wp * p)? } else { x.clone() };
        let patches = x
            .reshape((b, c, hp, p, wp, p))?
            .permute((0, 2, 4, 1, 3, 5))?
            .contiguous()?
            .reshape((b * hp * wp, self.channels * p * p))?;
        self.proj.forward(&patches)?.reshape((b, hp * wp, ()))
    }
}

struct Attention {
    /// q, k, v packed as one (3D x D) projection: one GEMM instead of three.
    qkv: Dense,
    core: SelfAttention,
    out: Dense,
}

impl Attention {
    fn new(vb: VarBuilder, cfg: &Dinov2Config, gemm: GemmPrecision) -> Result<Self> {
        let d = cfg.hidden_size;
        let a = vb.pp("attention");
        let (mut ws, mut bs) = (Vec::new(), Vec::new());
        for name in ["query", "key", "value"] {
            ws.push(a.get((d, d), &format!("{name}.weight"))?);
            if cfg.qkv_bias {
                bs.push(a.get(d, &format!("{name}.bias"))?);
            }
        }
        let qkv_bias = if cfg.qkv_bias { Some(Tensor::cat(&bs, 0)?) } else { None };
        let qkv = Dense::new(&Tensor::cat(&ws, 0)?, qkv_bias.as_ref(), gemm)?;
        let o = vb.pp("output").pp("dense");
        let out = Dense::new(&o.get((d, d), "weight")?, Some(&o.get(d, "bias")?), gemm)?;
        let core = SelfAttention { heads: cfg.num_attention_heads, head_dim: cfg.head_dim(), precision: gemm };
        Ok(Self { qkv, core, out })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.out.forward(&self.core.forward(&self.qkv.forward(x)?)?)
    }
}

enum Ffn {
    Mlp(Mlp),
    SwiGlu { weights_in: Dense, weights_out: Dense },
}

impl Ffn {
    fn new(vb: VarBuilder, cfg: &Dinov2Config, gemm: GemmPrecision) -> Result<Self> {
        let d = cfg.hidden_size;
        if cfg.use_swiglu_ffn {
            let h = cfg.swiglu_hidden();
            let vb = vb.pp("mlp");
            Ok(Ffn::SwiGlu {
                weights_in: Dense::linear(vb.pp("weights_in"), d, 2 * h, gemm)?,
                weights_out: Dense::linear(vb.pp("weights_out"), h, d, gemm)?,
            })
        } else {
            let vb = vb.pp("mlp");
            let hidden = cfg.mlp_hidden();
            Ok(Ffn::Mlp(Mlp {
                fc1: Dense::linear(vb.pp("fc1"), d, hidden, gemm)?,
                act: super::kernels::gemm::Activation::GeluErf,
                fc2: Dense::linear(vb.pp("fc2"), hidden, d, gemm)?,
            }))
        }
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        match self {
            Ffn::Mlp(mlp) => mlp.forward(x),
            Ffn::SwiGlu { weights_in, weights_out } => {
                let h = weights_in.forward(x)?;
                let half = h.dim(D::Minus1)? / 2;
                let x1 = h.narrow(D::Minus1, 0, half)?;
                let x2 = h.narrow(D::Minus1, half, half)?;
                weights_out.forward(&(candle_nn::ops::silu(&x1)? * x2)?)
            }
        }
    }
}

struct Layer {
    norm1: LayerNorm,
    attention: Attention,
    scale1: Tensor,
    norm2: LayerNorm,
    ffn: Ffn,
    scale2: Tensor,
    /// The layer scales as f32 values, for the fused layer (mkl builds).
    #[cfg(msg_mkl)]
    scales_f32: Option<(Vec<f32>, Vec<f32>)>,
}

fn layer_norm(d: usize, eps: f64, vb: VarBuilder) -> Result<LayerNorm> {
    LayerNorm::new(vb.get(d, "weight")?, vb.get(d, "bias")?, eps)
}

impl Layer {
    fn new(vb: VarBuilder, cfg: &Dinov2Config, gemm: GemmPrecision) -> Result<Self> {
        let d = cfg.hidden_size;
        let scale1 = vb.get(d, "layer_scale1.lambda1")?;
        let scale2 = vb.get(d, "layer_scale2.lambda1")?;
        #[cfg(msg_mkl)]
        let scales_f32 = if scale1.dtype() == DType::F32 && scale1.device().is_cpu() {
            Some((scale1.to_vec1()?, scale2.to_vec1()?))
        } else {
            None
        };
        Ok(Self {
            norm1: layer_norm(d, cfg.layer_norm_eps, vb.pp("norm1"))?,
            attention: Attention::new(vb.pp("attention"), cfg, gemm)?,
            scale1,
            norm2: layer_norm(d, cfg.layer_norm_eps, vb.pp("norm2"))?,
            ffn: Ffn::new(vb.clone(), cfg, gemm)?,
            scale2,
            #[cfg(msg_mkl)]
            scales_f32,
        })
    }

    /// This layer's parameters for the fused slice kernel, when every part runs on MKL.
    #[cfg(msg_mkl)]
    fn fused(&self) -> Option<super::kernels::fused_layer::LayerParts<'_>> {
        let Ffn::Mlp(mlp) = &self.ffn else { return None };
        let (scale1, scale2) = self.scales_f32.as_ref()?;
        let core = &self.attention.core;
        Some(super::kernels::fused_layer::LayerParts {
            norm1: &self.norm1,
            qkv: self.attention.qkv.mkl_projection()?,
            heads: core.heads,
            head_dim: core.head_dim,
            out: self.attention.out.mkl_projection()?,
            scale1,
            norm2: &self.norm2,
            fc1: mlp.fc1.mkl_projection()?,
            fc2: mlp.fc2.mkl_projection()?,
            scale2,
            precision: core.precision,
        })
    }

    fn forward(&self, h: &Tensor) -> Result<Tensor> {
        let a = self.attention.forward(&self.norm1.forward(h)?)?;
        let h = add_scaled(h, &a, &self.scale1)?;
        let m = self.ffn.forward(&self.norm2.forward(&h)?)?;
        add_scaled(&h, &m, &self.scale2)
    }
}

pub struct Dinov2 {
    cfg: Dinov2Config,
    patch: PatchEmbeddings,
    cls_token: Tensor,
    /// (1, 1 + G*G, D) as stored; interpolated per patch grid on demand.
    position_embeddings: Tensor,
    layers: Vec<Layer>,
    layernorm: LayerNorm,
    /// Interpolated position embeddings per (rows, cols) patch grid: computing them is a
    /// bicubic pass over the whole table, so it is done once per input size.
    pos_cache: Mutex<HashMap<(usize, usize), Tensor>>,
}

impl Dinov2 {
    /// f32 throughout: the published numerics.
    pub fn new(vb: VarBuilder, cfg: &Dinov2Config) -> Result<Self> {
        Self::with_gemm(vb, cfg, GemmPrecision::F32)
    }

    /// With the large GEMMs in `gemm` arithmetic (bf16 needs an mkl build on the CPU).
    pub fn with_gemm(vb: VarBuilder, cfg: &Dinov2Config, gemm: GemmPrecision) -> Result<Self> {
        cfg.validate().map_err(candle_core::Error::msg)?;
        let d = cfg.hidden_size;
        let g = cfg.position_grid();
        let emb = vb.pp("embeddings");
        let patch = PatchEmbeddings::new(emb.pp("patch_embeddings"), cfg, gemm)?;
        let cls_token = emb.get((1, 1, d), "cls_token")?;
        let position_embeddings = emb.get((1, 1 + g * g, d), "position_embeddings")?;
        let enc = vb.pp("encoder").pp("layer");
        let layers =
            (0..cfg.num_hidden_layers).map(|i| Layer::new(enc.pp(i), cfg, gemm)).collect::<Result<Vec<_>>>()?;
        let layernorm = layer_norm(d, cfg.layer_norm_eps, vb.pp("layernorm"))?;
        Ok(Self {
            cfg: cfg.clone(),
            patch,
            cls_token,
            position_embeddings,
            layers,
            layernorm,
            pos_cache: Mutex::new(HashMap::new()),
        })
    }

    pub fn config(&self) -> &Dinov2Config {
        &self.cfg
    }

    pub fn dtype(&self) -> DType {
        self.cls_token.dtype()
    }

    pub fn device(&self) -> &Device {
        self.cls_token.device()
    }

    /// Position embeddings for an input of `height` x `width` pixels, (1, 1 + hp*wp, D).
    fn position_embeddings_for(&self, height: usize, width: usize) -> Result<Tensor> {
        let p = self.cfg.patch_size;
        let (hp, wp) = (height / p, width / p);
        let g = self.cfg.position_grid();
        if hp == g && wp == g {
            return Ok(self.position_embeddings.clone());
        }
        let mut cache = self.pos_cache.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(t) = cache.get(&(hp, wp)) {
            return Ok(t.clone());
        }
        let d = self.cfg.hidden_size;
        let table = self.position_embeddings.to_dtype(DType::F32)?.squeeze(0)?;
        let cls = table.narrow(0, 0, 1)?;
        let grid: Vec<f32> = table.narrow(0, 1, g * g)?.flatten_all()?.to_vec1()?;
        // transformers 4.32: scale_factor = (hp + 0.1) / sqrt(N) per axis, computed in f64.
        let sh = (hp as f64 + 0.1) / g as f64;
        let sw = (wp as f64 + 0.1) / g as f64;
        let (rows, cols, data) = interpolate_bicubic_scale_factor(&grid, g, g, d, sh, sw);
        if rows != hp || cols != wp {
            candle_core::bail!("position embedding interpolation gave {rows}x{cols}, expected {hp}x{wp}");
        }
        let patch = Tensor::from_vec(data, (rows * cols, d), &Device::Cpu)?;
        let full = Tensor::cat(&[cls, patch], 0)?.unsqueeze(0)?.to_dtype(self.dtype())?.to_device(self.device())?;
        cache.insert((hp, wp), full.clone());
        Ok(full)
    }

    /// `last_hidden_state` after the final layernorm: (B, 1 + hp*wp, D), CLS first, then
    /// patches row-major.
    pub fn forward(&self, pixel_values: &Tensor) -> Result<Tensor> {
        let (b, _c, h, w) = pixel_values.dims4()?;
        let x = pixel_values.to_dtype(self.dtype())?;
        let patches = self.patch.forward(&x)?;
        let cls = self.cls_token.broadcast_as((b, 1, self.cfg.hidden_size))?;
        let tokens = Tensor::cat(&[&cls, &patches], 1)?;
        let hidden = tokens.broadcast_add(&self.position_embeddings_for(h, w)?)?;
        self.layernorm.forward(&self.encode(hidden, true)?)
    }

    /// The encoder layers; with `fuse`, fused per layer where this build and the weights
    /// allow (same arithmetic, fewer passes over memory: `kernels/fused_layer.rs`).
    fn encode(&self, mut hidden: Tensor, fuse: bool) -> Result<Tensor> {
        #[cfg(msg_mkl)]
        if fuse && hidden.device().is_cpu() && hidden.dtype() == DType::F32 {
            if let Some(parts) = self.layers.iter().map(Layer::fused).collect::<Option<Vec<_>>>() {
                let (b, n, d) = hidden.dims3()?;
                let mut h: Vec<f32> = hidden.flatten_all()?.to_vec1()?;
                for p in &parts {
                    h = super::kernels::fused_layer::forward(&h, b, n, p);
                }
                return Tensor::from_vec(h, (b, n, d), hidden.device());
            }
        }
        let _ = fuse;
        for layer in &self.layers {
            hidden = layer.forward(&hidden)?;
        }
        Ok(hidden)
    }
}

#[cfg(all(test, msg_mkl))]
mod tests {
    use super::*;

    fn random_model(gemm: GemmPrecision) -> Dinov2 {
        let cfg = Dinov2Config::standard(64, 2, 4, 56);
        let tensors: HashMap<String, Tensor> = expected_tensors(&cfg)
            .into_iter()
            .map(|(name, shape)| {
                // Non-trivial scales and norms, so a residual or norm mix-up shows.
                let t = Tensor::randn(0f32, 0.3, shape.as_slice(), &Device::Cpu).unwrap();
                let t = if name.contains("norm") || name.ends_with("lambda1") { (t + 1.0).unwrap() } else { t };
                (name, t)
            })
            .collect();
        Dinov2::with_gemm(VarBuilder::from_tensors(tensors, DType::F32, &Device::Cpu), &cfg, gemm).unwrap()
    }

    /// The fused layer does the op-by-op path's arithmetic in the same order on the same row
    /// blocks: identical in f32, and within bf16 rounding of it in bf16.
    #[test]
    fn fused_layers_equal_the_op_by_op_path() {
        // 3 images of 1 + 8 x 8 tokens: 195 rows, one block per thread, the last one short.
        let hidden = Tensor::randn(0f32, 1.0, (3, 65, 64), &Device::Cpu).unwrap();
        for (gemm, tol) in [(GemmPrecision::F32, 0.0f32), (GemmPrecision::Bf16, 1e-6)] {
            if super::super::kernels::gemm::unavailable_reason(gemm).is_some() {
                continue;
            }
            let model = random_model(gemm);
            assert!(
                model.layers.iter().all(|l| l.fused().is_some()),
                "{gemm:?}: every layer should take the fused path"
            );
            let fused: Vec<f32> = model.encode(hidden.clone(), true).unwrap().flatten_all().unwrap().to_vec1().unwrap();
            let plain: Vec<f32> =
                model.encode(hidden.clone(), false).unwrap().flatten_all().unwrap().to_vec1().unwrap();
            let worst = fused.iter().zip(&plain).map(|(a, b)| (a - b).abs() / (1.0 + b.abs())).fold(0f32, f32::max);
            assert!(worst <= tol, "{gemm:?}: fused differs from op-by-op by {worst}");
            let moved = fused
                .iter()
                .zip(hidden.flatten_all().unwrap().to_vec1::<f32>().unwrap())
                .any(|(a, b)| (a - b).abs() > 1e-3);
            assert!(moved, "{gemm:?}: the layers changed nothing");
        }
    }
}
