//! Tiny random DINOv2 + AoMSG weights written in the published layouts (a Hugging Face
//! DINOv2 folder; a flat AoMSG `.safetensors` with a `config.json` giving the head count),
//! so tests without `../shared` exercise the same loading code as real weights.
//! Values are ~N(0, 0.02) from a seeded generator (reproducible), LayerNorm weights and
//! layer scales 1.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use msg_server::model::aomsg::{self, AomsgConfig};
use msg_server::model::dinov2::{self, Dinov2Config};
use msg_server::model::weights::save_safetensors;

/// SplitMix64 + Box-Muller: reproducible normals without a rand dependency.
pub struct Normal {
    state: u64,
}

impl Normal {
    pub fn new(seed: u64) -> Normal {
        Normal { state: seed ^ 0x9E37_79B9_7F4A_7C15 }
    }

    fn next_u64(&mut self) -> u64 {
        self.state = self.state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in (0, 1].
    pub fn uniform(&mut self) -> f64 {
        ((self.next_u64() >> 11) as f64 + 1.0) / (1u64 << 53) as f64
    }

    pub fn sample(&mut self, std: f64) -> f32 {
        let (u1, u2) = (self.uniform(), self.uniform());
        ((-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos() * std) as f32
    }
}

fn is_unit_scale(name: &str) -> bool {
    let layer_norm = name.ends_with(".weight") && (name.contains("norm") || name.starts_with("layernorm"));
    layer_norm || name.ends_with("lambda1")
}

fn random_tensors(expected: &[(String, Vec<usize>)], rng: &mut Normal) -> HashMap<String, Tensor> {
    expected
        .iter()
        .map(|(name, shape)| {
            let n: usize = shape.iter().product();
            let data: Vec<f32> =
                if is_unit_scale(name) { vec![1.0; n] } else { (0..n).map(|_| rng.sample(0.02)).collect() };
            (name.clone(), Tensor::from_vec(data, shape.as_slice(), &Device::Cpu).expect("tensor shape"))
        })
        .collect()
}

pub fn tiny_dinov2_config() -> Dinov2Config {
    // A 4x4 learned grid (image size 56), interpolated to the 16x16 grid of a 224 input like the real 37x37.
    Dinov2Config::standard(32, 2, 2, 56)
}

pub fn tiny_aomsg_config(feature_dim: usize) -> AomsgConfig {
    AomsgConfig { hidden_dim: 32, num_heads: 4, num_layers: 2, output_dim: 24, feature_dim, num_positions: 1 + 16 * 16 }
}

/// Paths of written tiny weights.
#[derive(Clone, Debug)]
pub struct TinyWeights {
    /// Folder with `config.json` + `model.safetensors`.
    pub dinov2_dir: PathBuf,
    /// `aomsg.safetensors`, with a `config.json` beside it.
    pub aomsg_file: PathBuf,
}

/// Writes tiny weights under `dir`.
pub fn write_tiny_weights(dir: &Path, seed: u64) -> TinyWeights {
    let mut rng = Normal::new(seed);
    let dcfg = tiny_dinov2_config();
    let dinov2_dir = dir.join("dinov2-tiny");
    std::fs::create_dir_all(&dinov2_dir).expect("create dinov2 dir");
    let mut config = serde_json::to_value(&dcfg).expect("config json");
    config["model_type"] = "dinov2".into();
    std::fs::write(dinov2_dir.join("config.json"), serde_json::to_string_pretty(&config).expect("json"))
        .expect("write config");
    save_safetensors(
        &dinov2_dir.join("model.safetensors"),
        &random_tensors(&dinov2::expected_tensors(&dcfg), &mut rng),
    )
    .expect("write dinov2");

    let acfg = tiny_aomsg_config(dcfg.hidden_size);
    let aomsg_dir = dir.join("aomsg-tiny");
    std::fs::create_dir_all(&aomsg_dir).expect("create aomsg dir");
    // The head count is not stored in the tensors; loading reads it from here.
    std::fs::write(aomsg_dir.join("config.json"), format!("{{\"num_heads\": {}}}", acfg.num_heads))
        .expect("write aomsg config");
    let aomsg_file = aomsg_dir.join("aomsg.safetensors");
    save_safetensors(&aomsg_file, &random_tensors(&aomsg::expected_tensors(&acfg), &mut rng)).expect("write aomsg");
    TinyWeights { dinov2_dir, aomsg_file }
}
