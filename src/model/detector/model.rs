//! `GroundingDinoForObjectDetection` end to end: loading a Hugging Face checkpoint folder (with a
//! header check that names every missing or mis-shaped tensor before anything is built), the
//! forward pass with its intermediates, and `detect` / `detect_batch` from RGB frames and a prompt
//! to per-frame detections.

use std::collections::{HashMap, HashSet};
use std::io::Read;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;

use crate::model::detector::bert::{BertModel, TextProjection};
use crate::model::detector::config::GroundingDinoConfig;
use crate::model::detector::decoder::{DetectionHead, DetectionOutput, Memory};
use crate::model::detector::encoder::{Encoder, EncoderOutput};
use crate::model::detector::neck::VisionNeck;
use crate::model::detector::postprocess::{detections_with, wordpiece_decode, Detection, PromptTokens, Thresholds};
use crate::model::detector::preprocess::{preprocess, ImageProcessorConfig, PixelBatch, Rgb8};
use crate::model::detector::swin::SwinBackbone;
use crate::model::detector::text::{Prompt, TextBatch, TextError, TextTokenizer, MAX_TEXT_LEN};
use crate::model::kernels::gemm::GemmPrecision;

/// Header entries (dtypes) that can be loaded as f32 weights.
const FLOAT_DTYPES: [&str; 4] = ["F32", "F16", "BF16", "F64"];
/// A safetensors header larger than this is not a header.
const MAX_HEADER_BYTES: u64 = 100 << 20;

/// One tensor the model needs, with the shape the config implies.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ExpectedTensor {
    pub name: String,
    pub shape: Vec<usize>,
}

/// What is wrong with one needed tensor in a checkpoint.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum TensorProblem {
    Missing {
        name: String,
        expected: Vec<usize>,
    },
    Shape {
        name: String,
        expected: Vec<usize>,
        found: Vec<usize>,
    },
    /// Not a float tensor (e.g. an int64 buffer stored under a weight's name).
    Dtype {
        name: String,
        found: String,
    },
}

impl TensorProblem {
    pub fn name(&self) -> &str {
        match self {
            Self::Missing { name, .. } | Self::Shape { name, .. } | Self::Dtype { name, .. } => name,
        }
    }
}

impl std::fmt::Display for TensorProblem {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Missing { name, expected } => write!(f, "missing {name} {expected:?}"),
            Self::Shape { name, expected, found } => {
                write!(f, "mis-shaped {name}: expected {expected:?}, found {found:?}")
            }
            Self::Dtype { name, found } => write!(f, "wrong dtype {name}: {found}, expected a float type"),
        }
    }
}

fn tensor_report(path: &Path, needed: usize, problems: &[TensorProblem]) -> String {
    let mut s = format!(
        "{}: {} of the {needed} tensors the config needs are missing or mis-shaped:",
        path.display(),
        problems.len()
    );
    for p in problems {
        s.push_str("\n  ");
        s.push_str(&p.to_string());
    }
    s
}

#[derive(Debug, thiserror::Error)]
pub enum LoadError {
    #[error("{}: {source}", path.display())]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{}: {source}", path.display())]
    Json { path: PathBuf, source: serde_json::Error },
    #[error("unsupported config: {0}")]
    Unsupported(String),
    #[error("{}: not a safetensors file: {reason}", path.display())]
    NotSafetensors { path: PathBuf, reason: String },
    #[error("{}", tensor_report(path, *needed, problems))]
    Tensors { path: PathBuf, needed: usize, problems: Vec<TensorProblem> },
    #[error("tokenizer: {0}")]
    Tokenizer(#[from] TextError),
    #[error("building the model: {0}")]
    Build(#[from] candle_core::Error),
}

#[derive(Debug, thiserror::Error)]
pub enum DetectError {
    #[error("empty prompt: it holds no phrase to look for")]
    EmptyPrompt,
    #[error("prompt has {0} tokens, more than the {MAX_TEXT_LEN} the model reads")]
    PromptTooLong(usize),
    #[error("{name} = {value} is outside (0, 1)")]
    Threshold { name: &'static str, value: f32 },
    #[error("no images")]
    NoImages,
    #[error("image {index}: {reason}")]
    BadImage { index: usize, reason: String },
    #[error("the model was built without a tokenizer")]
    NoTokenizer,
    #[error("tokenizer: {0}")]
    Tokenizer(String),
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
}

impl From<TextError> for DetectError {
    fn from(e: TextError) -> Self {
        match e {
            TextError::Empty => Self::EmptyPrompt,
            TextError::TooLong(n) => Self::PromptTooLong(n),
            TextError::Tokenizer(s) => Self::Tokenizer(s),
            TextError::Candle(e) => Self::Candle(e),
        }
    }
}

/// Both thresholds strictly inside (0, 1) (NaN is rejected).
pub fn check_thresholds(th: &Thresholds) -> Result<(), DetectError> {
    for (name, value) in [("box_threshold", th.box_threshold), ("text_threshold", th.text_threshold)] {
        if !(value > 0.0 && value < 1.0) {
            return Err(DetectError::Threshold { name, value });
        }
    }
    Ok(())
}

/// dtype and shape of one header entry.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct HeaderEntry {
    pub dtype: String,
    pub shape: Vec<usize>,
}

/// Reads only the JSON header of a safetensors file (no tensor data).
pub fn read_safetensors_header(path: &Path) -> Result<HashMap<String, HeaderEntry>, LoadError> {
    let io = |source| LoadError::Io { path: path.to_path_buf(), source };
    let bad = |reason: String| LoadError::NotSafetensors { path: path.to_path_buf(), reason };
    let mut file = std::fs::File::open(path).map_err(io)?;
    let file_len = file.metadata().map_err(io)?.len();
    let mut len = [0u8; 8];
    file.read_exact(&mut len).map_err(|e| bad(format!("no header length: {e}")))?;
    let n = u64::from_le_bytes(len);
    if n > MAX_HEADER_BYTES || n + 8 > file_len {
        return Err(bad(format!("header length {n} for a file of {file_len} bytes")));
    }
    let mut buf = vec![0u8; n as usize];
    file.read_exact(&mut buf).map_err(io)?;
    let json: serde_json::Map<String, serde_json::Value> =
        serde_json::from_slice(&buf).map_err(|e| bad(format!("header JSON: {e}")))?;
    let mut out = HashMap::with_capacity(json.len());
    for (name, v) in json {
        if name == "__metadata__" {
            continue;
        }
        let dtype = v.get("dtype").and_then(|d| d.as_str()).ok_or_else(|| bad(format!("{name}: no dtype")))?;
        let shape = v
            .get("shape")
            .and_then(|s| s.as_array())
            .and_then(|s| s.iter().map(|d| d.as_u64().map(|d| d as usize)).collect::<Option<Vec<_>>>())
            .ok_or_else(|| bad(format!("{name}: no shape")))?;
        out.insert(name, HeaderEntry { dtype: dtype.to_string(), shape });
    }
    Ok(out)
}

/// Collects the expected tensors under readable helper names.
struct Spec(Vec<ExpectedTensor>);

impl Spec {
    fn t(&mut self, name: impl Into<String>, shape: &[usize]) {
        self.0.push(ExpectedTensor { name: name.into(), shape: shape.to_vec() });
    }
    fn linear(&mut self, prefix: &str, n_in: usize, n_out: usize, bias: bool) {
        self.t(format!("{prefix}.weight"), &[n_out, n_in]);
        if bias {
            self.t(format!("{prefix}.bias"), &[n_out]);
        }
    }
    fn norm(&mut self, prefix: &str, dim: usize) {
        self.t(format!("{prefix}.weight"), &[dim]);
        self.t(format!("{prefix}.bias"), &[dim]);
    }
    fn box_head(&mut self, prefix: &str, d: usize) {
        self.linear(&format!("{prefix}.layers.0"), d, d, true);
        self.linear(&format!("{prefix}.layers.1"), d, d, true);
        self.linear(&format!("{prefix}.layers.2"), d, 4, true);
    }
    fn mha(&mut self, prefix: &str, d: usize) {
        for p in ["query", "key", "value", "out_proj"] {
            self.linear(&format!("{prefix}.{p}"), d, d, true);
        }
    }
    fn deformable(&mut self, prefix: &str, d: usize, heads: usize, levels: usize, points: usize) {
        self.linear(&format!("{prefix}.sampling_offsets"), d, heads * levels * points * 2, true);
        self.linear(&format!("{prefix}.attention_weights"), d, heads * levels * points, true);
        self.linear(&format!("{prefix}.value_proj"), d, d, true);
        self.linear(&format!("{prefix}.output_proj"), d, d, true);
    }
}

/// Where decoder layer `layer`'s (tied) box head is stored, by the same rule as
/// [`crate::model::detector::heads::resolve_box_head_prefix`]; the canonical name when it is nowhere.
fn box_head_prefix(present: &HashSet<&str>, layer: usize, shared: bool) -> String {
    let mut candidates = vec![format!("bbox_embed.{layer}"), format!("model.decoder.bbox_embed.{layer}")];
    if shared && layer != 0 {
        candidates.push("bbox_embed.0".to_string());
        candidates.push("model.decoder.bbox_embed.0".to_string());
    }
    let found = candidates.iter().find(|c| present.contains(format!("{c}.layers.0.weight").as_str()));
    match found {
        Some(c) => c.clone(),
        None if shared => "bbox_embed.0".to_string(),
        None => format!("bbox_embed.{layer}"),
    }
}

/// Every tensor `GroundingDino::new` reads, with the shape the config implies. `present` (the
/// checkpoint's tensor names) only decides where the tied box heads are looked up.
pub fn expected_tensors(cfg: &GroundingDinoConfig, present: &HashSet<&str>) -> Vec<ExpectedTensor> {
    let mut s = Spec(Vec::new());
    let d = cfg.d_model;

    // Swin backbone.
    let sw = &cfg.backbone_config;
    let p = "model.backbone.conv_encoder.model";
    let e = sw.embed_dim;
    s.t(
        format!("{p}.embeddings.patch_embeddings.projection.weight"),
        &[e, sw.num_channels, sw.patch_size, sw.patch_size],
    );
    s.t(format!("{p}.embeddings.patch_embeddings.projection.bias"), &[e]);
    s.norm(&format!("{p}.embeddings.norm"), e);
    let table = (2 * sw.window_size - 1) * (2 * sw.window_size - 1);
    for (i, (&depth, &heads)) in sw.depths.iter().zip(&sw.num_heads).enumerate() {
        let dim = e << i;
        let hidden = (sw.mlp_ratio * dim as f64) as usize;
        for j in 0..depth {
            let b = format!("{p}.encoder.layers.{i}.blocks.{j}");
            s.norm(&format!("{b}.layernorm_before"), dim);
            for q in ["query", "key", "value"] {
                s.linear(&format!("{b}.attention.self.{q}"), dim, dim, sw.qkv_bias);
            }
            s.t(format!("{b}.attention.self.relative_position_bias_table"), &[table, heads]);
            s.linear(&format!("{b}.attention.output.dense"), dim, dim, true);
            s.norm(&format!("{b}.layernorm_after"), dim);
            s.linear(&format!("{b}.intermediate.dense"), dim, hidden, true);
            s.linear(&format!("{b}.output.dense"), hidden, dim, true);
        }
        if i + 1 < sw.depths.len() {
            s.norm(&format!("{p}.encoder.layers.{i}.downsample.norm"), 4 * dim);
            s.linear(&format!("{p}.encoder.layers.{i}.downsample.reduction"), 4 * dim, 2 * dim, false);
        }
    }
    let out_indices = backbone_out_indices(cfg);
    for &k in &out_indices {
        s.norm(&format!("{p}.hidden_states_norms.stage{k}"), e << (k - 1));
    }

    // input_proj_vision: 1x1 conv + GroupNorm per backbone level, then 3x3 stride-2 convs.
    let mut cin = 0;
    for (l, &k) in out_indices.iter().enumerate() {
        cin = e << (k - 1);
        s.t(format!("model.input_proj_vision.{l}.0.weight"), &[d, cin, 1, 1]);
        s.t(format!("model.input_proj_vision.{l}.0.bias"), &[d]);
        s.norm(&format!("model.input_proj_vision.{l}.1"), d);
    }
    for l in out_indices.len()..cfg.num_feature_levels {
        s.t(format!("model.input_proj_vision.{l}.0.weight"), &[d, cin, 3, 3]);
        s.t(format!("model.input_proj_vision.{l}.0.bias"), &[d]);
        s.norm(&format!("model.input_proj_vision.{l}.1"), d);
        cin = d;
    }

    // BERT + text_projection.
    let tc = &cfg.text_config;
    let (h, tb) = (tc.hidden_size, "model.text_backbone");
    s.t(format!("{tb}.embeddings.word_embeddings.weight"), &[tc.vocab_size, h]);
    s.t(format!("{tb}.embeddings.position_embeddings.weight"), &[tc.max_position_embeddings, h]);
    s.t(format!("{tb}.embeddings.token_type_embeddings.weight"), &[tc.type_vocab_size, h]);
    s.norm(&format!("{tb}.embeddings.LayerNorm"), h);
    for i in 0..tc.num_hidden_layers {
        let b = format!("{tb}.encoder.layer.{i}");
        for q in ["query", "key", "value"] {
            s.linear(&format!("{b}.attention.self.{q}"), h, h, true);
        }
        s.linear(&format!("{b}.attention.output.dense"), h, h, true);
        s.norm(&format!("{b}.attention.output.LayerNorm"), h);
        s.linear(&format!("{b}.intermediate.dense"), h, tc.intermediate_size, true);
        s.linear(&format!("{b}.output.dense"), tc.intermediate_size, h, true);
        s.norm(&format!("{b}.output.LayerNorm"), h);
    }
    s.linear("model.text_projection", h, d, true);

    // Encoder.
    s.t("model.level_embed", &[cfg.num_feature_levels, d]);
    let fusion = cfg.encoder_ffn_dim / 2;
    for i in 0..cfg.encoder_layers {
        let b = format!("model.encoder.layers.{i}");
        let f = format!("{b}.fusion_layer");
        s.norm(&format!("{f}.layer_norm_vision"), d);
        s.norm(&format!("{f}.layer_norm_text"), d);
        for q in ["vision_proj", "text_proj", "values_vision_proj", "values_text_proj"] {
            s.linear(&format!("{f}.attn.{q}"), d, fusion, true);
        }
        s.linear(&format!("{f}.attn.out_vision_proj"), fusion, d, true);
        s.linear(&format!("{f}.attn.out_text_proj"), fusion, d, true);
        s.t(format!("{f}.vision_param"), &[d]);
        s.t(format!("{f}.text_param"), &[d]);
        let t = format!("{b}.text_enhancer_layer");
        s.mha(&format!("{t}.self_attn"), d);
        s.linear(&format!("{t}.fc1"), d, fusion, true);
        s.linear(&format!("{t}.fc2"), fusion, d, true);
        s.norm(&format!("{t}.layer_norm_before"), d);
        s.norm(&format!("{t}.layer_norm_after"), d);
        let g = format!("{b}.deformable_layer");
        let heads = cfg.encoder_attention_heads;
        s.deformable(&format!("{g}.self_attn"), d, heads, cfg.num_feature_levels, cfg.encoder_n_points);
        s.norm(&format!("{g}.self_attn_layer_norm"), d);
        s.linear(&format!("{g}.fc1"), d, cfg.encoder_ffn_dim, true);
        s.linear(&format!("{g}.fc2"), cfg.encoder_ffn_dim, d, true);
        s.norm(&format!("{g}.final_layer_norm"), d);
    }

    // Query selection.
    s.linear("model.enc_output", d, d, true);
    s.norm("model.enc_output_norm", d);
    let own_enc_head = present.contains("model.encoder_output_bbox_embed.layers.0.weight");
    if own_enc_head || !(cfg.two_stage_bbox_embed_share && cfg.decoder_bbox_embed_share) {
        s.box_head("model.encoder_output_bbox_embed", d);
    }
    if cfg.embedding_init_target {
        s.t("model.query_position_embeddings.weight", &[cfg.num_queries, d]);
    }

    // Decoder.
    for i in 0..cfg.decoder_layers {
        let b = format!("model.decoder.layers.{i}");
        s.mha(&format!("{b}.self_attn"), d);
        s.norm(&format!("{b}.self_attn_layer_norm"), d);
        s.mha(&format!("{b}.encoder_attn_text"), d);
        s.norm(&format!("{b}.encoder_attn_text_layer_norm"), d);
        let heads = cfg.decoder_attention_heads;
        s.deformable(&format!("{b}.encoder_attn"), d, heads, cfg.num_feature_levels, cfg.decoder_n_points);
        s.norm(&format!("{b}.encoder_attn_layer_norm"), d);
        s.linear(&format!("{b}.fc1"), d, cfg.decoder_ffn_dim, true);
        s.linear(&format!("{b}.fc2"), cfg.decoder_ffn_dim, d, true);
        s.norm(&format!("{b}.final_layer_norm"), d);
    }
    s.norm("model.decoder.layer_norm", d);
    s.linear("model.decoder.reference_points_head.layers.0", cfg.query_dim / 2 * d, d, true);
    s.linear("model.decoder.reference_points_head.layers.1", d, d, true);
    let mut heads_seen = HashSet::new();
    for layer in 0..cfg.decoder_layers {
        let prefix = box_head_prefix(present, layer, cfg.decoder_bbox_embed_share);
        if heads_seen.insert(prefix.clone()) {
            s.box_head(&prefix, d);
        }
    }
    s.0
}

fn backbone_out_indices(cfg: &GroundingDinoConfig) -> Vec<usize> {
    let sw = &cfg.backbone_config;
    if sw.out_indices.is_empty() {
        vec![sw.depths.len()]
    } else {
        sw.out_indices.clone()
    }
}

/// Compares a checkpoint header with [`expected_tensors`]: every problem, in expected order.
/// Extra tensors (e.g. transformers 4.x's int64 `relative_position_index` buffers, unused norms)
/// are ignored.
pub fn check_tensors(cfg: &GroundingDinoConfig, header: &HashMap<String, HeaderEntry>) -> (usize, Vec<TensorProblem>) {
    let present: HashSet<&str> = header.keys().map(String::as_str).collect();
    let expected = expected_tensors(cfg, &present);
    let mut problems = Vec::new();
    for ExpectedTensor { name, shape } in &expected {
        match header.get(name) {
            None => problems.push(TensorProblem::Missing { name: name.clone(), expected: shape.clone() }),
            Some(h) if !FLOAT_DTYPES.contains(&h.dtype.as_str()) => {
                problems.push(TensorProblem::Dtype { name: name.clone(), found: h.dtype.clone() })
            }
            Some(h) if h.shape != *shape => problems.push(TensorProblem::Shape {
                name: name.clone(),
                expected: shape.clone(),
                found: h.shape.clone(),
            }),
            Some(_) => {}
        }
    }
    (expected.len(), problems)
}

/// What this implementation supports of the config space.
pub fn check_config(cfg: &GroundingDinoConfig) -> Result<(), LoadError> {
    let bad = |s: String| Err(LoadError::Unsupported(s));
    let sw = &cfg.backbone_config;
    if !cfg.two_stage {
        return bad("two_stage = false".into());
    }
    if cfg.query_dim != 4 {
        return bad(format!("query_dim = {} (only 4-coordinate reference boxes)", cfg.query_dim));
    }
    if sw.depths.is_empty() || sw.depths.len() != sw.num_heads.len() {
        return bad(format!("swin depths {:?} vs num_heads {:?}", sw.depths, sw.num_heads));
    }
    let out = backbone_out_indices(cfg);
    if out.iter().any(|&k| k == 0 || k > sw.depths.len()) || out.len() > cfg.num_feature_levels {
        return bad(format!("backbone out_indices {out:?} for {} feature levels", cfg.num_feature_levels));
    }
    if cfg.max_text_len != MAX_TEXT_LEN {
        return bad(format!("max_text_len = {} (the text side is built for {MAX_TEXT_LEN})", cfg.max_text_len));
    }
    if !cfg.d_model.is_multiple_of(32) {
        return bad(format!("d_model = {} is not a multiple of GroupNorm's 32 groups", cfg.d_model));
    }
    Ok(())
}

fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T, LoadError> {
    let text = std::fs::read_to_string(path).map_err(|source| LoadError::Io { path: path.to_path_buf(), source })?;
    serde_json::from_str(&text).map_err(|source| LoadError::Json { path: path.to_path_buf(), source })
}

#[derive(serde::Deserialize)]
struct PreprocessorFile {
    size: Option<HashMap<String, usize>>,
    image_mean: Option<[f64; 3]>,
    image_std: Option<[f64; 3]>,
    rescale_factor: Option<f64>,
}

/// `preprocessor_config.json` when the folder has one, the processor's defaults otherwise.
fn image_processor_config(dir: &Path) -> Result<ImageProcessorConfig, LoadError> {
    let mut cfg = ImageProcessorConfig::default();
    let path = dir.join("preprocessor_config.json");
    if !path.exists() {
        return Ok(cfg);
    }
    let f: PreprocessorFile = read_json(&path)?;
    if let Some(size) = f.size {
        if let Some(&s) = size.get("shortest_edge") {
            cfg.shortest_edge = s;
        }
        if let Some(&l) = size.get("longest_edge") {
            cfg.longest_edge = l;
        }
    }
    cfg.image_mean = f.image_mean.unwrap_or(cfg.image_mean);
    cfg.image_std = f.image_std.unwrap_or(cfg.image_std);
    cfg.rescale_factor = f.rescale_factor.unwrap_or(cfg.rescale_factor);
    Ok(cfg)
}

/// Wall time of each stage of one forward pass.
#[derive(Clone, Copy, Debug, Default)]
pub struct StageTimes {
    pub backbone: Duration,
    /// `input_proj_vision` (+ masks).
    pub neck: Duration,
    /// BERT + `text_projection` (+ phrase masks).
    pub text: Duration,
    pub encoder: Duration,
    /// Query selection + decoder + heads.
    pub decoder: Duration,
}

impl StageTimes {
    pub fn total(&self) -> Duration {
        self.backbone + self.neck + self.text + self.encoder + self.decoder
    }
}

/// Everything up to and including the encoder.
#[derive(Clone, Debug)]
pub struct Encoded {
    /// Swin outputs (after `hidden_states_norms`), NCHW.
    pub backbone: Vec<Tensor>,
    /// Per level: (`input_proj_vision` output [B, d, h, w], mask [B, h, w] u8).
    pub levels: Vec<(Tensor, Tensor)>,
    /// BERT's `last_hidden_state` [B, T, hidden], before `text_projection`.
    pub text_backbone_last_hidden_state: Tensor,
    pub encoder: EncoderOutput,
    /// [B, T] (nonzero = real token).
    pub text_attention_mask: Tensor,
}

impl Encoded {
    /// What query selection and the decoder read.
    pub fn memory(&self) -> Memory<'_> {
        Memory {
            vision: &self.encoder.vision,
            vision_mask: &self.encoder.mask_flatten,
            spatial_shapes: &self.encoder.spatial_shapes,
            valid_ratios: &self.encoder.valid_ratios,
            text: &self.encoder.text,
            text_mask: &self.text_attention_mask,
        }
    }
}

/// `GroundingDinoObjectDetectionOutput` (fixture names) plus the encoder-side intermediates.
#[derive(Clone, Debug)]
pub struct ModelOutput {
    /// The decoder's and heads' outputs (logits, boxes, reference points, hidden states).
    pub detection: DetectionOutput,
    /// [B, S, d].
    pub encoder_last_hidden_state_vision: Tensor,
    /// [B, T, d].
    pub encoder_last_hidden_state_text: Tensor,
    pub encoded: Encoded,
    pub times: StageTimes,
}

/// Detections of one frame, boxes in its original pixels.
#[derive(Clone, Debug)]
pub struct FrameDetections {
    pub width: usize,
    pub height: usize,
    pub detections: Vec<Detection>,
}

/// `GroundingDinoForObjectDetection` with its processor.
pub struct GroundingDino {
    cfg: GroundingDinoConfig,
    image_cfg: ImageProcessorConfig,
    tokenizer: Option<TextTokenizer>,
    backbone: SwinBackbone,
    neck: VisionNeck,
    bert: BertModel,
    text_projection: TextProjection,
    encoder: Encoder,
    head: DetectionHead,
    device: Device,
}

impl GroundingDino {
    /// Loads a Hugging Face folder: `config.json`, `model.safetensors`, `tokenizer.json` and
    /// (optional) `preprocessor_config.json`. The checkpoint header is checked against the config
    /// first: one error lists every missing or mis-shaped tensor. `gemm` is the projections'
    /// arithmetic (callers check [`crate::model::kernels::gemm::unavailable_reason`] for bf16).
    pub fn load(dir: &Path, device: &Device, gemm: GemmPrecision) -> Result<Self, LoadError> {
        let cfg: GroundingDinoConfig = read_json(&dir.join("config.json"))?;
        check_config(&cfg)?;
        let weights = dir.join("model.safetensors");
        let header = read_safetensors_header(&weights)?;
        let (needed, problems) = check_tensors(&cfg, &header);
        if !problems.is_empty() {
            return Err(LoadError::Tensors { path: weights, needed, problems });
        }
        let image_cfg = image_processor_config(dir)?;
        let tokenizer = TextTokenizer::from_file(&dir.join("tokenizer.json"))?;
        // SAFETY: the checkpoint is mapped read-only; it must not be modified while loaded.
        let vb = unsafe { VarBuilder::from_mmaped_safetensors(&[&weights], DType::F32, device)? };
        Ok(Self::new(vb, cfg, image_cfg, Some(tokenizer), gemm)?)
    }

    /// Builds from any `VarBuilder` at the checkpoint root (tensor names as in the hub file). A
    /// model without a tokenizer can run [`Self::forward`] but not [`Self::detect`].
    pub fn new(
        vb: VarBuilder,
        cfg: GroundingDinoConfig,
        image_cfg: ImageProcessorConfig,
        tokenizer: Option<TextTokenizer>,
        gemm: GemmPrecision,
    ) -> candle_core::Result<Self> {
        let m = vb.pp("model");
        let backbone = SwinBackbone::new(m.pp("backbone.conv_encoder.model"), &cfg.backbone_config, gemm)?;
        let neck =
            VisionNeck::new(m.pp("input_proj_vision"), backbone.out_channels(), cfg.d_model, cfg.num_feature_levels)?;
        let bert = BertModel::new(m.pp("text_backbone"), &cfg.text_config, gemm)?;
        let text_projection =
            TextProjection::new(m.pp("text_projection"), cfg.text_config.hidden_size, cfg.d_model, gemm)?;
        let encoder = Encoder::new(m.pp("encoder"), &cfg, gemm)?;
        let head = DetectionHead::new(vb.clone(), &cfg, gemm)?;
        Ok(Self {
            device: vb.device().clone(),
            cfg,
            image_cfg,
            tokenizer,
            backbone,
            neck,
            bert,
            text_projection,
            encoder,
            head,
        })
    }

    pub fn config(&self) -> &GroundingDinoConfig {
        &self.cfg
    }

    pub fn image_processor_config(&self) -> &ImageProcessorConfig {
        &self.image_cfg
    }

    pub fn tokenizer(&self) -> Option<&TextTokenizer> {
        self.tokenizer.as_ref()
    }

    pub fn device(&self) -> &Device {
        &self.device
    }

    /// Query selection + decoder + heads (e.g. to rerun the decoder on chosen reference boxes).
    pub fn detection_head(&self) -> &DetectionHead {
        &self.head
    }

    /// Backbone, neck, BERT and encoder. `pixel_values` [B, 3, H, W] f32, `pixel_mask` [B, H, W]
    /// (nonzero = real pixel), `text` one prompt per image.
    pub fn encode(
        &self,
        pixel_values: &Tensor,
        pixel_mask: &Tensor,
        text: &TextBatch,
        times: &mut StageTimes,
    ) -> candle_core::Result<Encoded> {
        let b = pixel_values.dim(0)?;
        if text.input_ids.dim(0)? != b || pixel_mask.dim(0)? != b {
            candle_core::bail!(
                "batch sizes differ: pixels {b}, mask {}, text {}",
                pixel_mask.dim(0)?,
                text.input_ids.dim(0)?
            );
        }
        let t = Instant::now();
        let backbone = self.backbone.forward(pixel_values)?;
        times.backbone = t.elapsed();

        let t = Instant::now();
        let levels = self.neck.forward(&backbone, pixel_mask)?;
        times.neck = t.elapsed();

        let t = Instant::now();
        let text_hidden = self.bert.forward(
            &text.input_ids,
            &text.token_type_ids,
            &text.position_ids,
            &text.text_self_attention_mask,
        )?;
        let text_features = self.text_projection.forward(&text_hidden)?;
        times.text = t.elapsed();

        let t = Instant::now();
        let features: Vec<Tensor> = levels.iter().map(|(f, _)| f.clone()).collect();
        let masks: Vec<Tensor> = levels.iter().map(|(_, m)| m.clone()).collect();
        let encoder = self.encoder.forward(
            &features,
            &masks,
            &text_features,
            &text.attention_mask,
            &text.text_self_attention_mask,
            &text.position_ids,
        )?;
        times.encoder = t.elapsed();
        Ok(Encoded {
            backbone,
            levels,
            text_backbone_last_hidden_state: text_hidden,
            encoder,
            text_attention_mask: text.attention_mask.clone(),
        })
    }

    /// The whole model, as `GroundingDinoForObjectDetection.forward` (inference).
    pub fn forward(
        &self,
        pixel_values: &Tensor,
        pixel_mask: &Tensor,
        text: &TextBatch,
    ) -> candle_core::Result<ModelOutput> {
        let mut times = StageTimes::default();
        let encoded = self.encode(pixel_values, pixel_mask, text, &mut times)?;
        let t = Instant::now();
        let out = self.head.forward(&encoded.memory())?;
        times.decoder = t.elapsed();
        Ok(ModelOutput {
            detection: out,
            encoder_last_hidden_state_vision: encoded.encoder.vision.clone(),
            encoder_last_hidden_state_text: encoded.encoder.text.clone(),
            encoded,
            times,
        })
    }

    /// Tokenises a prompt (`GroundingDinoProcessor`'s text side).
    pub fn prompt(&self, prompt: &str) -> Result<Prompt, DetectError> {
        let tok = self.tokenizer.as_ref().ok_or(DetectError::NoTokenizer)?;
        Ok(tok.encode(prompt)?)
    }

    /// Resizes, normalises and pads a batch (`GroundingDinoImageProcessor`).
    pub fn preprocess(&self, images: &[Rgb8]) -> Result<PixelBatch, DetectError> {
        if images.is_empty() {
            return Err(DetectError::NoImages);
        }
        for (index, img) in images.iter().enumerate() {
            if img.width == 0 || img.height == 0 || img.data.len() != img.width * img.height * 3 {
                let reason = format!("{}x{} with {} bytes", img.width, img.height, img.data.len());
                return Err(DetectError::BadImage { index, reason });
            }
        }
        Ok(preprocess(images, &self.image_cfg, &self.device)?)
    }

    /// Post-processing of `logits` [B, Q, 256] / `pred_boxes` [B, Q, 4] whose batch row `i` ran
    /// `prompt` on an image of original size `sizes[i]` = (height, width).
    pub fn postprocess(
        &self,
        logits: &Tensor,
        pred_boxes: &Tensor,
        prompt: &Prompt,
        sizes: &[(usize, usize)],
        th: Thresholds,
    ) -> Result<Vec<FrameDetections>, DetectError> {
        check_thresholds(&th)?;
        let b = logits.dim(0)?;
        if sizes.len() != b {
            return Err(candle_core::Error::Msg(format!("{} sizes for a batch of {b}", sizes.len())).into());
        }
        let token_text: Vec<String> = prompt
            .input_ids
            .iter()
            .map(|&id| self.tokenizer.as_ref().and_then(|t| t.id_to_token(id)).unwrap_or_else(|| "[UNK]".into()))
            .collect();
        let tokens = PromptTokens {
            phrases: prompt.phrases.clone(),
            token_phrase: prompt.token_phrase.clone(),
            token_ids: prompt.input_ids.clone(),
            token_text,
        };
        let decode = |pos: &[usize]| -> candle_core::Result<String> {
            match &self.tokenizer {
                Some(tok) => {
                    let ids: Vec<u32> = pos.iter().map(|&p| tokens.token_ids[p]).collect();
                    tok.decode(&ids).map_err(|e| candle_core::Error::Msg(e.to_string()))
                }
                None => Ok(wordpiece_decode(&pos.iter().map(|&p| tokens.token_text[p].as_str()).collect::<Vec<_>>())),
            }
        };
        let mut frames = Vec::with_capacity(b);
        for (i, &(height, width)) in sizes.iter().enumerate() {
            let detections = detections_with(
                &logits.get(i)?,
                &pred_boxes.get(i)?,
                &tokens,
                (width as u32, height as u32),
                th,
                decode,
            )?;
            frames.push(FrameDetections { width, height, detections });
        }
        Ok(frames)
    }

    /// Detections for each image, each run alone (a batch of one, no padding).
    pub fn detect(&self, images: &[Rgb8], prompt: &str, th: Thresholds) -> Result<Vec<FrameDetections>, DetectError> {
        check_thresholds(&th)?;
        let prompt = self.prompt(prompt)?;
        if images.is_empty() {
            return Err(DetectError::NoImages);
        }
        let mut frames = Vec::with_capacity(images.len());
        for img in images {
            frames.extend(self.detect_prompt(std::slice::from_ref(img), &prompt, th)?);
        }
        Ok(frames)
    }

    /// Detections for all images run as one zero-padded batch, as the reference processor does
    /// with a list of images (results can differ slightly from [`Self::detect`]: padding changes
    /// the position embeddings and the encoder's global max).
    pub fn detect_batch(
        &self,
        images: &[Rgb8],
        prompt: &str,
        th: Thresholds,
    ) -> Result<Vec<FrameDetections>, DetectError> {
        check_thresholds(&th)?;
        let prompt = self.prompt(prompt)?;
        self.detect_prompt(images, &prompt, th)
    }

    /// [`Self::detect_batch`] with an already tokenised prompt.
    pub fn detect_prompt(
        &self,
        images: &[Rgb8],
        prompt: &Prompt,
        th: Thresholds,
    ) -> Result<Vec<FrameDetections>, DetectError> {
        check_thresholds(&th)?;
        let pixels = self.preprocess(images)?;
        let text = TextBatch::new(vec![prompt.clone(); images.len()], &self.device)?;
        let out = self.forward(&pixels.pixel_values, &pixels.pixel_mask, &text)?;
        self.postprocess(&out.detection.logits, &out.detection.pred_boxes, prompt, &pixels.original_sizes, th)
    }
}

impl GroundingDino {
    /// The processor's shortest edge (`--detector-size`: speed against accuracy); the longest
    /// edge keeps its cap.
    pub fn set_shortest_edge(&mut self, shortest_edge: usize) {
        self.image_cfg.shortest_edge = shortest_edge;
    }
}
