//! The detector under `--precision bf16` (needs ../shared): its projections with bf16 operands
//! and f32 accumulation (MKL's bf16 GEMM) against the f32 detector on the fixture frames.
//! Measured as PyTorch's own bf16 autocast drift is by `bench/torch_gdino_bf16_drift.py`:
//! the relative error of the encoder's last vision and text states. The decoder's per-query
//! outputs are not compared: on this tiny random model bf16 already changes which 900
//! proposals are selected, in PyTorch too. MKL computes bf16 on any x86-64 CPU (slowly without
//! AVX512-BF16 or AMX, which is why the commands refuse it there), so the numerics are checked
//! wherever the build has MKL. In a portable build the bf16 detector must not load.
//!
//!   cargo test --test it detector::bf16_agreement -- --nocapture

use candle_core::{Device, Tensor};
use msg_server::model::detector::model::GroundingDino;
use msg_server::model::detector::text::TextBatch;
use msg_server::model::kernels::gemm::{GemmPrecision, HAS_MKL};

use super::common;
use super::end_to_end::{image_path, load_rgb, run_json};

/// PyTorch 2.16 bf16 autocast on the same three frames (`bench/torch_gdino_bf16_drift.py`):
/// vision 0.022-0.036, text 0.009-0.011. msg-server may drift at most twice as far.
const MAX_VISION_REL: f64 = 0.072;
const MAX_TEXT_REL: f64 = 0.022;

fn rel_err(a: &Tensor, b: &Tensor) -> f64 {
    let a: Vec<f32> = a.flatten_all().unwrap().to_vec1().unwrap();
    let b: Vec<f32> = b.flatten_all().unwrap().to_vec1().unwrap();
    assert_eq!(a.len(), b.len(), "shape");
    let diff: f64 = a.iter().zip(&b).map(|(x, y)| (*x as f64 - *y as f64).powi(2)).sum();
    let norm: f64 = a.iter().map(|x| (*x as f64).powi(2)).sum();
    (diff / norm).sqrt()
}

#[test]
fn bf16_encoder_states_stay_within_twice_pytorchs_drift() {
    if crate::common::shared_dir().is_none() {
        return;
    }
    let dir = common::model_dir();
    if !HAS_MKL {
        let err = match GroundingDino::load(&dir, &Device::Cpu, GemmPrecision::Bf16) {
            Ok(_) => panic!("a portable build loaded a bf16 detector"),
            Err(e) => e.to_string(),
        };
        assert!(err.contains("mkl build"), "{err}");
        return;
    }
    let f32_model = GroundingDino::load(&dir, &Device::Cpu, GemmPrecision::F32).expect("f32 detector");
    let bf16_model = GroundingDino::load(&dir, &Device::Cpu, GemmPrecision::Bf16).expect("bf16 detector");
    let run = run_json();
    let prompt = f32_model.prompt(run["prompt"].as_str().expect("prompt")).expect("prompt");
    let text = TextBatch::new(vec![prompt], &Device::Cpu).expect("text batch");
    let mut cases = 0;
    for (case, spec) in run["cases"].as_object().expect("cases") {
        let images = spec["images"].as_array().expect("images");
        if images.len() != 1 {
            continue;
        }
        let pixels =
            f32_model.preprocess(&[load_rgb(&image_path(images[0].as_str().expect("name")))]).expect("preprocess");
        let f = f32_model.forward(&pixels.pixel_values, &pixels.pixel_mask, &text).expect("f32 forward");
        let b = bf16_model.forward(&pixels.pixel_values, &pixels.pixel_mask, &text).expect("bf16 forward");
        let vision = rel_err(&f.encoder_last_hidden_state_vision, &b.encoder_last_hidden_state_vision);
        let text_rel = rel_err(&f.encoder_last_hidden_state_text, &b.encoder_last_hidden_state_text);
        println!("{case}: bf16 vs f32 encoder state relative error: vision {vision:.4}, text {text_rel:.4}");
        // Zero would mean the bf16 path never ran.
        assert!(vision > 0.0 && text_rel > 0.0, "{case}: bf16 gave f32's exact output");
        assert!(vision < MAX_VISION_REL, "{case}: vision state drifts {vision:.4} under bf16");
        assert!(text_rel < MAX_TEXT_REL, "{case}: text state drifts {text_rel:.4} under bf16");
        cases += 1;
    }
    assert_eq!(cases, 3, "the fixture's single-image cases");
}
