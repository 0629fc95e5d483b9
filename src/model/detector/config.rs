//! `config.json` of a Hugging Face `GroundingDinoForObjectDetection` checkpoint.

use serde::Deserialize;

/// Missing fields take `transformers.SwinConfig`'s defaults (Swin-T): hub configs written with
/// `use_diff` omit every value equal to the default.
#[derive(Clone, Debug, Deserialize)]
#[serde(default)]
pub struct SwinConfig {
    pub embed_dim: usize,
    pub depths: Vec<usize>,
    pub num_heads: Vec<usize>,
    pub window_size: usize,
    pub patch_size: usize,
    pub num_channels: usize,
    pub mlp_ratio: f64,
    pub qkv_bias: bool,
    pub layer_norm_eps: f64,
    #[serde(default)]
    pub out_indices: Vec<usize>,
}

/// Missing fields take `transformers.BertConfig`'s defaults (bert-base-uncased).
#[derive(Clone, Debug, Deserialize)]
#[serde(default)]
pub struct BertConfig {
    pub hidden_size: usize,
    pub num_attention_heads: usize,
    pub num_hidden_layers: usize,
    pub intermediate_size: usize,
    pub layer_norm_eps: f64,
    pub max_position_embeddings: usize,
    pub type_vocab_size: usize,
    pub vocab_size: usize,
}

/// Missing fields take `transformers.GroundingDinoConfig`'s defaults (grounding-dino-tiny).
#[derive(Clone, Debug, Deserialize)]
#[serde(default)]
pub struct GroundingDinoConfig {
    pub backbone_config: SwinConfig,
    pub text_config: BertConfig,
    pub d_model: usize,
    pub encoder_layers: usize,
    pub encoder_attention_heads: usize,
    pub encoder_ffn_dim: usize,
    pub encoder_n_points: usize,
    pub decoder_layers: usize,
    pub decoder_attention_heads: usize,
    pub decoder_ffn_dim: usize,
    pub decoder_n_points: usize,
    pub num_feature_levels: usize,
    pub num_queries: usize,
    pub max_text_len: usize,
    pub layer_norm_eps: f64,
    pub positional_embedding_temperature: f64,
    #[serde(default = "yes")]
    pub two_stage: bool,
    #[serde(default = "yes")]
    pub decoder_bbox_embed_share: bool,
    #[serde(default)]
    pub two_stage_bbox_embed_share: bool,
    #[serde(default = "yes")]
    pub embedding_init_target: bool,
    #[serde(default = "four")]
    pub query_dim: usize,
}

impl Default for SwinConfig {
    fn default() -> Self {
        Self {
            embed_dim: 96,
            depths: vec![2, 2, 6, 2],
            num_heads: vec![3, 6, 12, 24],
            window_size: 7,
            patch_size: 4,
            num_channels: 3,
            mlp_ratio: 4.0,
            qkv_bias: true,
            layer_norm_eps: 1e-5,
            out_indices: Vec::new(),
        }
    }
}

impl Default for BertConfig {
    fn default() -> Self {
        Self {
            hidden_size: 768,
            num_attention_heads: 12,
            num_hidden_layers: 12,
            intermediate_size: 3072,
            layer_norm_eps: 1e-12,
            max_position_embeddings: 512,
            type_vocab_size: 2,
            vocab_size: 30522,
        }
    }
}

impl Default for GroundingDinoConfig {
    fn default() -> Self {
        Self {
            backbone_config: SwinConfig { out_indices: vec![2, 3, 4], ..SwinConfig::default() },
            text_config: BertConfig::default(),
            d_model: 256,
            encoder_layers: 6,
            encoder_attention_heads: 8,
            encoder_ffn_dim: 2048,
            encoder_n_points: 4,
            decoder_layers: 6,
            decoder_attention_heads: 8,
            decoder_ffn_dim: 2048,
            decoder_n_points: 4,
            num_feature_levels: 4,
            num_queries: 900,
            max_text_len: 256,
            layer_norm_eps: 1e-5,
            positional_embedding_temperature: 20.0,
            two_stage: true,
            decoder_bbox_embed_share: true,
            two_stage_bbox_embed_share: false,
            embedding_init_target: true,
            query_dim: 4,
        }
    }
}

fn yes() -> bool {
    true
}
fn four() -> usize {
    4
}

impl GroundingDinoConfig {
    pub fn from_file(path: &std::path::Path) -> anyhow::Result<Self> {
        let text = std::fs::read_to_string(path)?;
        Ok(serde_json::from_str(&text)?)
    }
}
