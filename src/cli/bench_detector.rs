//! `msg-server bench --what detector`: GroundingDINO at the real grounding-dino-tiny shapes
//! (Swin-T, BERT-base, d_model 256, 6 + 6 layers, 900 queries) on random weights, with the
//! 44-token ARKitScenes prompt: seconds per frame per image size, per-stage times, peak RSS.
//! `bench/compare_detector.sh` runs it against PyTorch (HF transformers) in one command.

use std::time::Duration;

use anyhow::{Context, Result};
use candle_core::{DType, Device, Shape, Tensor};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::VarBuilder;

use crate::model::detector::config::GroundingDinoConfig;
use crate::model::detector::model::{GroundingDino, StageTimes};
use crate::model::detector::preprocess::ImageProcessorConfig;
use crate::model::detector::text::{Prompt, TextBatch};
use crate::model::kernels::gemm::GemmPrecision;

/// Random weights of the asked shape: norms' weights 1, biases 0, the rest N(0, 0.02).
struct RandomWeights;

impl SimpleBackend for RandomWeights {
    fn get(&self, s: Shape, name: &str, _: candle_nn::Init, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        let t = if name.ends_with(".bias") {
            Tensor::zeros(&s, DType::F32, dev)?
        } else if s.rank() == 1 {
            Tensor::ones(&s, DType::F32, dev)?
        } else {
            Tensor::randn(0f32, 0.02, &s, dev)?
        };
        t.to_dtype(dtype)
    }
    fn get_unchecked(&self, name: &str, _: DType, _: &Device) -> candle_core::Result<Tensor> {
        candle_core::bail!("unchecked get of {name}")
    }
    fn contains_tensor(&self, _: &str) -> bool {
        true
    }
}

/// The ARKitScenes prompt as bert-base-uncased splits it: [CLS], 17 phrases of 25 word
/// pieces, 17 dots, [SEP] = 44 tokens (placeholder word ids: speed does not depend on them).
pub fn arkit_prompt() -> Prompt {
    let phrases = crate::model::detector::DEFAULT_PROMPT.split(" . ").map(|p| p.trim_end_matches(" .").to_string());
    let phrases: Vec<String> = phrases.collect();
    let pieces = [1, 1, 1, 1, 1, 1, 1, 1, 2, 1, 3, 2, 1, 1, 1, 3, 3];
    let mut input_ids = vec![101u32];
    let mut token_phrase = vec![None];
    let mut next_id = 2000u32;
    for (k, &n) in pieces.iter().enumerate() {
        for _ in 0..n {
            input_ids.push(next_id);
            token_phrase.push(Some(k));
            next_id += 7;
        }
        input_ids.push(1012);
        token_phrase.push(None);
    }
    input_ids.push(102);
    token_phrase.push(None);
    Prompt { caption: crate::model::detector::DEFAULT_PROMPT.to_string(), phrases, input_ids, token_phrase }
}

/// `HxW` image sizes, e.g. `800x1066,480x640`.
pub fn parse_sizes(text: &str) -> Result<Vec<(usize, usize)>> {
    text.split(',')
        .map(|s| {
            let (h, w) = s.split_once('x').with_context(|| format!("size {s:?}: expected HxW"))?;
            Ok((h.trim().parse()?, w.trim().parse()?))
        })
        .collect()
}

fn peak_rss_mib() -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let kb: f64 =
        status.lines().find_map(|l| l.strip_prefix("VmHWM:"))?.trim().trim_end_matches("kB").trim().parse().ok()?;
    Some(kb / 1024.0)
}

fn secs(d: Duration) -> f64 {
    d.as_secs_f64()
}

/// `gemm`: the projections' arithmetic (`--precision`; bf16 only where the CPU has it).
pub fn bench_detector(sizes: &[(usize, usize)], iters: usize, gemm: GemmPrecision) -> Result<serde_json::Value> {
    let dev = Device::Cpu;
    let cfg = GroundingDinoConfig::default();
    let vb = VarBuilder::from_backend(Box::new(RandomWeights), DType::F32, dev.clone());
    let model = GroundingDino::new(vb, cfg, ImageProcessorConfig::default(), None, gemm)?;
    let text = TextBatch::new(vec![arkit_prompt()], &dev)?;
    let mut rows = Vec::new();
    for &(h, w) in sizes {
        let pixels = Tensor::randn(0f32, 1.0, (1, 3, h, w), &dev)?;
        let mask = Tensor::ones((1, h, w), DType::U8, &dev)?;
        let mut runs: Vec<StageTimes> = Vec::new();
        // One untimed warm-up run, then `iters` timed ones.
        for i in 0..=iters.max(1) {
            let out = model.forward(&pixels, &mask, &text)?;
            tracing::info!(height = h, width = w, run = i, seconds = secs(out.times.total()), "detector forward");
            if i > 0 {
                runs.push(out.times);
            }
        }
        let n = runs.len() as f64;
        let mean = |f: fn(&StageTimes) -> Duration| runs.iter().map(|s| secs(f(s))).sum::<f64>() / n;
        let total = mean(|s| s.total());
        rows.push(serde_json::json!({
            "height": h, "width": w, "runs": runs.len(),
            "seconds_per_frame": total, "frames_per_s": 1.0 / total,
            "stages_s": {"swin": mean(|s| s.backbone), "neck": mean(|s| s.neck), "bert": mean(|s| s.text),
                         "encoder": mean(|s| s.encoder), "decoder": mean(|s| s.decoder)},
        }));
    }
    Ok(serde_json::json!({
        "target": "detector", "architecture": "grounding-dino-tiny (random weights)", "prompt_tokens": 44,
        "gemm": format!("{gemm:?}").to_lowercase(),
        "threads": rayon::current_num_threads(), "results": rows, "peak_rss_mib": peak_rss_mib(),
    }))
}
