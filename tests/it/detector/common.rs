//! Shared test helpers: fixture paths, safetensors loading, error statistics.

use candle_core::{Device, Tensor};
use std::collections::HashMap;
use std::path::PathBuf;

/// `../shared` (callers have checked that it exists).
pub fn shared() -> PathBuf {
    crate::common::shared_dir().expect("../shared")
}

/// `../shared/fixtures/grounding-dino/41069025`.
pub fn fixtures() -> PathBuf {
    shared().join("fixtures/grounding-dino/41069025")
}

pub fn model_dir() -> PathBuf {
    fixtures().join("gdino-tiny")
}

pub fn expected(case: &str) -> HashMap<String, Tensor> {
    candle_core::safetensors::load(fixtures().join("expected").join(format!("{case}.safetensors")), &Device::Cpu)
        .expect("fixture")
}

/// (max abs error, mean abs error) over entries finite in `b`.
pub fn errors(a: &Tensor, b: &Tensor) -> (f32, f32) {
    assert_eq!(a.dims(), b.dims(), "shape");
    let a: Vec<f32> = a.flatten_all().unwrap().to_dtype(candle_core::DType::F32).unwrap().to_vec1().unwrap();
    let b: Vec<f32> = b.flatten_all().unwrap().to_dtype(candle_core::DType::F32).unwrap().to_vec1().unwrap();
    let mut max = 0f32;
    let mut sum = 0f64;
    let mut n = 0usize;
    for (x, y) in a.iter().zip(&b) {
        if !y.is_finite() {
            assert_eq!(x, y, "non-finite entry differs");
            continue;
        }
        let d = (x - y).abs();
        max = max.max(d);
        sum += d as f64;
        n += 1;
    }
    (max, (sum / n.max(1) as f64) as f32)
}
