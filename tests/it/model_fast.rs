//! The model code paths on generated tiny weights, without ../shared: loading through the
//! real loaders, batching and padding, odd input sizes, SwiGLU, and clean failures on
//! incomplete, mis-shaped, corrupt and truncated weight files.

use crate::common;

use candle_core::{DType, Device, Tensor};
use common::tiny_weights::{write_tiny_weights, Normal};
use msg_server::model::dinov2::{self, Dinov2, Dinov2Config};
use msg_server::model::embedder::{Embedder, Mode, PreparedFrame};
use msg_server::model::weights::{load_aomsg, load_dinov2, load_safetensors, save_safetensors, WeightsError};
use std::collections::HashMap;

fn frame(seed: u64, boxes: Vec<[f32; 4]>) -> PreparedFrame {
    let mut rng = Normal::new(seed);
    PreparedFrame { pixels: (0..3 * 224 * 224).map(|_| rng.sample(1.0)).collect(), boxes_224: boxes }
}

fn max_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max)
}

#[test]
fn padded_batches_give_the_same_vectors_as_single_frames() {
    let dir = tempfile::tempdir().unwrap();
    let w = write_tiny_weights(dir.path(), 7);
    let e = Embedder::load(Mode::Aomsg, &w.dinov2_dir, Some(&w.aomsg_file), &Device::Cpu, DType::F32).unwrap();
    let frames = vec![
        frame(1, vec![[10.0, 20.0, 100.0, 150.0], [0.0, 0.0, 224.0, 224.0], [50.0, 60.0, 70.0, 61.0]]),
        frame(2, vec![]),
        frame(3, vec![[5.5, 6.5, 30.25, 200.0]]),
    ];
    let batch = e.embed(&frames).unwrap();
    assert_eq!(batch.iter().map(|v| v.objects.len()).collect::<Vec<_>>(), vec![3, 0, 1]);
    for (f, b) in frames.iter().zip(&batch) {
        let alone = e.embed(std::slice::from_ref(f)).unwrap().remove(0);
        assert_eq!(alone.place.len(), 24);
        assert!(max_diff(&alone.place, &b.place) < 1e-5);
        for (x, y) in alone.objects.iter().zip(&b.objects) {
            assert!(max_diff(x, y) < 1e-5);
        }
    }
    // Different frames give different vectors (the model is not ignoring its input).
    assert!(max_diff(&batch[0].place, &batch[2].place) > 1e-4);
}

#[test]
fn direct_mode_runs_on_generated_weights() {
    let dir = tempfile::tempdir().unwrap();
    let w = write_tiny_weights(dir.path(), 8);
    let e = Embedder::load(Mode::Direct, &w.dinov2_dir, None, &Device::Cpu, DType::F32).unwrap();
    let out = e.embed(&[frame(4, vec![[10.0, 10.0, 60.0, 90.0], [100.0, 0.0, 224.0, 40.0]])]).unwrap();
    assert_eq!(out[0].place.len(), 32);
    assert_eq!(out[0].objects.len(), 2);
    assert!(max_diff(&out[0].objects[0], &out[0].objects[1]) > 1e-5);
}

#[test]
fn any_input_size_and_swiglu() {
    let mut cfg = common::tiny_weights::tiny_dinov2_config();
    cfg.use_swiglu_ffn = true;
    let mut rng = Normal::new(11);
    let tensors: HashMap<String, Tensor> = dinov2::expected_tensors(&cfg)
        .into_iter()
        .map(|(n, s)| {
            let len: usize = s.iter().product();
            let v: Vec<f32> = (0..len).map(|_| rng.sample(0.05)).collect();
            (n, Tensor::from_vec(v, s.as_slice(), &Device::Cpu).unwrap())
        })
        .collect();
    let vb = candle_nn::VarBuilder::from_tensors(tensors, DType::F32, &Device::Cpu);
    let model = Dinov2::new(vb, &cfg).unwrap();
    // 2 frames of 280 x 196: a 20 x 14 patch grid (position embeddings interpolated per axis).
    let x = Tensor::randn(0f32, 1.0, (2, 3, 196, 280), &Device::Cpu).unwrap();
    let out = model.forward(&x).unwrap();
    assert_eq!(out.dims(), &[2, 1 + 14 * 20, 32]);
    let v: Vec<f32> = out.flatten_all().unwrap().to_vec1().unwrap();
    assert!(v.iter().all(|x| x.is_finite()));
}

#[test]
fn config_errors_are_reported() {
    let bad = Dinov2Config { num_attention_heads: 5, ..common::tiny_weights::tiny_dinov2_config() };
    assert!(bad.validate().unwrap_err().contains("divisible"));
}

#[test]
fn a_checkpoint_missing_or_misshaping_tensors_names_every_one() {
    let dir = tempfile::tempdir().unwrap();
    let w = write_tiny_weights(dir.path(), 9);
    let mut t = load_safetensors(&w.aomsg_file, &Device::Cpu).unwrap();
    t.remove("decoder.layers.1.linear2.bias");
    t.remove("place_head.weight");
    t.insert("decoder.norm.weight".into(), Tensor::zeros(7, DType::F32, &Device::Cpu).unwrap());
    let broken = w.aomsg_file.with_file_name("broken.safetensors");
    save_safetensors(&broken, &t).unwrap();
    let err = load_aomsg(&broken, &Device::Cpu, DType::F32).err().expect("must fail");
    let msg = err.to_string();
    assert!(matches!(err, WeightsError::Mismatch { .. }), "{msg}");
    for name in ["decoder.layers.1.linear2.bias", "place_head.weight", "decoder.norm.weight"] {
        assert!(msg.contains(name), "{name} not named in: {msg}");
    }
    assert!(msg.contains("[7]") && msg.contains("[32]"), "{msg}");

    let mut d = load_safetensors(&w.dinov2_dir.join("model.safetensors"), &Device::Cpu).unwrap();
    d.remove("encoder.layer.1.mlp.fc1.weight");
    save_safetensors(&w.dinov2_dir.join("model.safetensors"), &d).unwrap();
    let msg = load_dinov2(&w.dinov2_dir, &Device::Cpu, DType::F32).err().expect("must fail").to_string();
    assert!(msg.contains("encoder.layer.1.mlp.fc1.weight"), "{msg}");
}

#[test]
fn truncated_or_corrupt_weight_files_fail_cleanly() {
    let dir = tempfile::tempdir().unwrap();
    let w = write_tiny_weights(dir.path(), 10);
    let bytes = std::fs::read(&w.aomsg_file).unwrap();
    let target = w.aomsg_file.with_file_name("cut.safetensors");
    let mut rng = Normal::new(3);
    let mut cuts: Vec<usize> = vec![0, 1, 7, 8, 9, 20, 100, bytes.len() / 2, bytes.len() - 1];
    cuts.extend((0..20).map(|_| (rng.uniform() * bytes.len() as f64) as usize));
    for cut in cuts {
        std::fs::write(&target, &bytes[..cut]).unwrap();
        assert!(load_aomsg(&target, &Device::Cpu, DType::F32).is_err(), "cut at {cut} loaded");
    }
    // Garbage in the header.
    let mut garbled = bytes.clone();
    for b in garbled.iter_mut().skip(8).take(40) {
        *b = b'#';
    }
    std::fs::write(&target, &garbled).unwrap();
    assert!(load_aomsg(&target, &Device::Cpu, DType::F32).is_err());
    // A .pth that is not a zip, and an unknown extension.
    let pth = dir.path().join("x.pth");
    std::fs::write(&pth, b"definitely not a checkpoint").unwrap();
    assert!(matches!(load_aomsg(&pth, &Device::Cpu, DType::F32), Err(WeightsError::Pth { .. })));
    let other = dir.path().join("x.onnx");
    std::fs::write(&other, b"x").unwrap();
    assert!(matches!(load_aomsg(&other, &Device::Cpu, DType::F32), Err(WeightsError::UnknownFormat { .. })));
}

#[test]
fn a_published_file_name_with_wrong_content_fails_the_checksum() {
    // A file named like the published checkpoint, with its exact size, must match its sha256.
    let dir = tempfile::tempdir().unwrap();
    let fake = dir.path().join("aomsg-s-4.pth");
    let f = std::fs::File::create(&fake).unwrap();
    f.set_len(130_662_822).unwrap();
    let err = load_aomsg(&fake, &Device::Cpu, DType::F32).err().expect("must fail");
    assert!(matches!(err, WeightsError::Checksum { .. }), "{err}");
}
