//! Swin backbone + `input_proj_vision` against the staged fixture tensors.

use super::common;

use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use msg_server::model::detector::config::GroundingDinoConfig;
use msg_server::model::detector::neck::VisionNeck;
use msg_server::model::detector::swin::SwinBackbone;
use msg_server::model::kernels::gemm::GemmPrecision;
use std::collections::HashMap;

const MEAN: [f32; 3] = [0.485, 0.456, 0.406];
const STD: [f32; 3] = [0.229, 0.224, 0.225];
const MAX_TOL: f32 = 1e-3;
const MEAN_TOL: f32 = 5e-5;

/// Stand-in for the real preprocessing: the processor's fused rescale+normalise,
/// `(x - 255*mean) / (255*std)` in f32, then zero padding (the reference pads after
/// normalising, so padded pixels are 0.0, not the normalised value of a 0 byte).
fn normalise(pixels_u8: &Tensor, pixel_mask: &Tensor) -> Tensor {
    let dev = pixels_u8.device();
    let mean: Vec<f32> = MEAN.iter().map(|m| m * 255.0).collect();
    let std: Vec<f32> = STD.iter().map(|s| s * 255.0).collect();
    let mean = Tensor::from_vec(mean, (1, 3, 1, 1), dev).unwrap();
    let std = Tensor::from_vec(std, (1, 3, 1, 1), dev).unwrap();
    let x = pixels_u8.to_dtype(DType::F32).unwrap().broadcast_sub(&mean).unwrap().broadcast_div(&std).unwrap();
    let valid = pixel_mask.to_dtype(DType::F32).unwrap().unsqueeze(1).unwrap();
    x.broadcast_mul(&valid).unwrap()
}

struct Model {
    swin: SwinBackbone,
    neck: VisionNeck,
}

fn load() -> Model {
    let dir = common::model_dir();
    let cfg = GroundingDinoConfig::from_file(&dir.join("config.json")).expect("config");
    let vb = unsafe {
        VarBuilder::from_mmaped_safetensors(&[dir.join("model.safetensors")], DType::F32, &Device::Cpu)
            .expect("weights")
    };
    let swin = SwinBackbone::new(vb.pp("model.backbone.conv_encoder.model"), &cfg.backbone_config, GemmPrecision::F32)
        .expect("swin");
    let neck =
        VisionNeck::new(vb.pp("model.input_proj_vision"), swin.out_channels(), cfg.d_model, cfg.num_feature_levels)
            .expect("neck");
    Model { swin, neck }
}

fn check(name: &str, got: &Tensor, exp: &HashMap<String, Tensor>, failures: &mut Vec<String>) {
    let want = &exp[name];
    assert_eq!(got.dims(), want.dims(), "{name} shape");
    if want.dtype() == DType::U8 {
        let got: Vec<u8> = got.flatten_all().unwrap().to_vec1().unwrap();
        let want: Vec<u8> = want.flatten_all().unwrap().to_vec1().unwrap();
        let diff = got.iter().zip(&want).filter(|(a, b)| a != b).count();
        println!("{name:<20} {:?} mismatches {diff}", exp[name].dims());
        if diff != 0 {
            failures.push(format!("{name}: {diff} mask entries differ"));
        }
        return;
    }
    let (max, mean) = common::errors(got, want);
    println!("{name:<20} {:?} max {max:.3e} mean {mean:.3e}", want.dims());
    if max > MAX_TOL || mean > MEAN_TOL {
        failures.push(format!("{name}: max {max:.3e} mean {mean:.3e}"));
    }
}

#[test]
fn backbone_and_input_proj_match_fixture() {
    if crate::common::shared_dir().is_none() {
        return;
    }
    let exp = common::expected("41069025_589.877");
    let model = load();
    let mask = &exp["pixel_mask"];
    let pixels = normalise(&exp["pixels_u8"], mask);

    let t = std::time::Instant::now();
    let feats = model.swin.forward_with_masks(&pixels, mask).expect("swin forward");
    let t_swin = t.elapsed();
    let maps: Vec<Tensor> = feats.iter().map(|(f, _)| f.clone()).collect();
    let levels = model.neck.forward(&maps, mask).expect("neck forward");
    println!("swin {:?}, neck {:?}", t_swin, t.elapsed() - t_swin);

    let mut failures = Vec::new();
    for (i, (f, m)) in feats.iter().enumerate() {
        check(&format!("backbone_stage{}", i + 2), f, &exp, &mut failures);
        check(&format!("backbone_mask{}", i + 2), m, &exp, &mut failures);
    }
    assert_eq!(levels.len(), 4);
    for (l, (f, m)) in levels.iter().enumerate() {
        check(&format!("input_proj_level{l}"), f, &exp, &mut failures);
        // Backbone levels share the backbone masks; level 3 has no staged mask, check its shape.
        if l < 3 {
            check(&format!("backbone_mask{}", l + 2), m, &exp, &mut failures);
        } else {
            assert_eq!(m.dims(), &[1, 13, 17]);
            assert_eq!(m.dtype(), DType::U8);
        }
    }
    assert!(failures.is_empty(), "{failures:#?}");
}

/// The padded batch of two has no staged backbone tensors: check shapes and masks, and that
/// each batch row equals the same image run alone (no cross-batch leakage in the windowing).
#[test]
fn padded_batch_runs_and_rows_are_independent() {
    if crate::common::shared_dir().is_none() {
        return;
    }
    let exp = common::expected("batch");
    let model = load();
    let mask = &exp["pixel_mask"];
    assert_eq!(mask.dims(), &[2, 1066, 1066]);
    let pixels = normalise(&exp["pixels_u8"], mask);

    let t = std::time::Instant::now();
    let feats = model.swin.forward(&pixels).expect("swin forward");
    println!("swin B=2 1066x1066: {:?}", t.elapsed());
    let levels = model.neck.forward(&feats, mask).expect("neck forward");

    let sizes = [134usize, 67, 34, 17];
    let chans = [32usize, 64, 128];
    for (i, f) in feats.iter().enumerate() {
        assert_eq!(f.dims(), &[2, chans[i], sizes[i], sizes[i]]);
    }
    for (l, (f, m)) in levels.iter().enumerate() {
        assert_eq!(f.dims(), &[2, 64, sizes[l], sizes[l]]);
        assert_eq!(m.dims(), &[2, sizes[l], sizes[l]]);
        // A mask row/column is valid iff its nearest source pixel is.
        let m: Vec<Vec<Vec<u8>>> = m.to_vec3().unwrap();
        let src: Vec<Vec<Vec<u8>>> = mask.to_vec3().unwrap();
        let n = sizes[l];
        let near = |i: usize| ((i as f32 * (1066.0 / n as f32)).floor() as usize).min(1065);
        for (b, (mb, sb)) in m.iter().zip(&src).enumerate() {
            for (y, row) in mb.iter().enumerate() {
                for (x, &v) in row.iter().enumerate() {
                    assert_eq!(v, (sb[near(y)][near(x)] != 0) as u8, "mask level {l} b {b} ({y},{x})");
                }
            }
        }
    }
    for b in 0..2 {
        let single = model.swin.forward(&pixels.narrow(0, b, 1).unwrap()).expect("single");
        for (i, s) in single.iter().enumerate() {
            let (max, _) = common::errors(&feats[i].narrow(0, b, 1).unwrap(), s);
            println!("batch row {b} stage{} vs single: max {max:.3e}", i + 2);
            assert!(max < 1e-4, "row {b} stage {} differs from single run: {max}", i + 2);
        }
    }
}

/// Maps smaller than the window (always_partition: padded to one 7x7 window, still shifted)
/// and odd sizes at every merge must run and give ceil-halved shapes.
#[test]
fn tiny_input_shapes() {
    if crate::common::shared_dir().is_none() {
        return;
    }
    let model = load();
    let x = Tensor::randn(0f32, 1f32, (1, 3, 61, 50), &Device::Cpu).unwrap();
    let mask = Tensor::ones((1, 61, 50), DType::U8, &Device::Cpu).unwrap();
    let feats = model.swin.forward(&x).expect("swin forward");
    let dims: Vec<Vec<usize>> = feats.iter().map(|f| f.dims().to_vec()).collect();
    assert_eq!(dims, vec![vec![1, 32, 8, 7], vec![1, 64, 4, 4], vec![1, 128, 2, 2]]);
    let levels = model.neck.forward(&feats, &mask).expect("neck forward");
    assert_eq!(levels[3].0.dims(), &[1, 64, 1, 1]);
    assert!(levels.iter().all(|(f, _)| f
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap()
        .iter()
        .all(|v| v.is_finite())));
}
