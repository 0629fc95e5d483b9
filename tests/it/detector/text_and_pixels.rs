//! Preprocessing (pixels, masks), tokenisation + phrase masks, and BERT against the fixtures.

use super::common;

use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use msg_server::model::detector::bert::{BertModel, TextProjection};
use msg_server::model::detector::config::GroundingDinoConfig;
use msg_server::model::detector::preprocess::{
    preprocess, resize_bilinear_u8, target_size, ImageProcessorConfig, Rgb8,
};
use msg_server::model::detector::text::{normalize_caption, TextBatch, TextError, TextTokenizer};
use msg_server::model::kernels::gemm::GemmPrecision;
use std::path::PathBuf;

const CASES: [&str; 4] = ["41069025_589.877", "41069025_689.353", "large", "batch"];

fn run_json() -> serde_json::Value {
    let text = std::fs::read_to_string(common::fixtures().join("expected/run.json")).expect("run.json");
    serde_json::from_str(&text).expect("run.json parses")
}

/// `inputs/...` lives in the fixture dir; bare frame names in the dataset's frame folder.
fn image_path(name: &str) -> PathBuf {
    if name.starts_with("inputs/") {
        return common::fixtures().join(name);
    }
    let frames = common::shared().join("data/arkitscenes-minival/41069025/41069025_frames");
    let direct = frames.join("lowres_wide").join(name);
    if direct.exists() {
        return direct;
    }
    for entry in std::fs::read_dir(&frames).expect("frames dir").flatten() {
        let p = entry.path().join(name);
        if p.exists() {
            return p;
        }
    }
    panic!("image {name} not found")
}

fn load_rgb(path: &PathBuf) -> Rgb8 {
    let img = image::open(path).expect("decode").to_rgb8();
    let (w, h) = img.dimensions();
    Rgb8::new(w as usize, h as usize, img.into_raw()).expect("rgb")
}

fn case_images(run: &serde_json::Value, case: &str) -> Vec<Rgb8> {
    run["cases"][case]["images"]
        .as_array()
        .expect("images")
        .iter()
        .map(|v| load_rgb(&image_path(v.as_str().expect("name"))))
        .collect()
}

fn tokenizer() -> TextTokenizer {
    TextTokenizer::from_file(&common::model_dir().join("tokenizer.json")).expect("tokenizer")
}

#[test]
fn target_sizes() {
    if crate::common::shared_dir().is_none() {
        return;
    }
    // 256x192 ARKit frame (w x h) -> 1066x800; portrait -> 800x1066.
    assert_eq!(target_size(192, 256, 800, 1333), (800, 1066));
    assert_eq!(target_size(256, 192, 800, 1333), (1066, 800));
    assert_eq!(target_size(1200, 1600, 800, 1333), (800, 1066));
    // Already at the target short side: unchanged.
    assert_eq!(target_size(800, 1000, 800, 1333), (800, 1000));
    // Long side capped: 1333 * 500 / 1000 = 666.5 -> round-half-even 666, long int(666.5*2).
    assert_eq!(target_size(500, 1000, 800, 1333), (666, 1333));
    assert_eq!(target_size(1000, 500, 800, 1333), (1333, 666));
    // 1333*300/1000 = 399.9 -> 400; long side int(399.9*1000/300) = 1333.
    assert_eq!(target_size(300, 1000, 800, 1333), (400, 1333));
}

#[test]
fn pixels_match_fixtures() {
    if crate::common::shared_dir().is_none() {
        return;
    }
    let run = run_json();
    let cfg = ImageProcessorConfig::default();
    for case in CASES {
        let images = case_images(&run, case);
        let batch = preprocess(&images, &cfg, &Device::Cpu).expect("preprocess");
        let exp = common::expected(case);
        let want_shape: Vec<usize> = run["cases"][case]["pixel_values_shape"]
            .as_array()
            .expect("shape")
            .iter()
            .map(|v| v.as_u64().expect("dim") as usize)
            .collect();
        assert_eq!(batch.pixel_values.dims(), want_shape.as_slice(), "{case} pixel_values shape");

        let mask = batch.pixel_mask.to_dtype(DType::U8).unwrap();
        let mask_diff = mask.ne(&exp["pixel_mask"].to_dtype(DType::U8).unwrap()).unwrap();
        let mask_diff: u32 = mask_diff.to_dtype(DType::U32).unwrap().sum_all().unwrap().to_scalar().unwrap();
        assert_eq!(mask_diff, 0, "{case} pixel_mask");

        let ours: Vec<u8> = batch.pixels_u8().unwrap().flatten_all().unwrap().to_vec1().unwrap();
        let want: Vec<u8> = exp["pixels_u8"].flatten_all().unwrap().to_vec1().unwrap();
        assert_eq!(ours.len(), want.len(), "{case} pixels_u8 size");
        let mut max = 0u8;
        let mut off = 0usize;
        for (a, b) in ours.iter().zip(&want) {
            let d = a.abs_diff(*b);
            max = max.max(d);
            off += (d != 0) as usize;
        }
        let upscale = images.iter().zip(&batch.resized).all(|(i, r)| r.width >= i.width && r.height >= i.height);
        println!(
            "{case}: pixels_u8 max diff {max} levels, {off} of {} values differ ({})",
            want.len(),
            if upscale { "upscale" } else { "downscale" }
        );
        assert!(max <= 1, "{case}: pixels_u8 differ by {max} levels");
        if upscale {
            assert_eq!(off, 0, "{case}: upscaling should be exact");
        }

        // pixel_values are exactly (u8 - 255*mean) / (255*std) of pixels_u8, zero on padding.
        let pv = batch.pixel_values.to_dtype(DType::F32).unwrap();
        let u8s = exp["pixels_u8"].to_dtype(DType::F32).unwrap();
        let mean = Tensor::new(&[0.485f32 * 255.0, 0.456 * 255.0, 0.406 * 255.0], &Device::Cpu)
            .unwrap()
            .reshape((1, 3, 1, 1))
            .unwrap();
        let std = Tensor::new(&[0.229f32 * 255.0, 0.224 * 255.0, 0.225 * 255.0], &Device::Cpu)
            .unwrap()
            .reshape((1, 3, 1, 1))
            .unwrap();
        let m = exp["pixel_mask"].to_dtype(DType::F32).unwrap().unsqueeze(1).unwrap();
        let want_pv = u8s.broadcast_sub(&mean).unwrap().broadcast_div(&std).unwrap().broadcast_mul(&m).unwrap();
        let (pmax, pmean) = common::errors(&pv, &want_pv);
        println!("{case}: pixel_values vs normalised fixture pixels_u8: max {pmax:e} mean {pmean:e}");
        if max == 0 {
            assert!(pmax < 1e-5, "{case}: pixel_values off by {pmax}");
        }
    }
}

#[test]
fn resize_identity_and_constant() {
    if crate::common::shared_dir().is_none() {
        return;
    }
    let img = Rgb8::new(5, 4, (0..60).map(|i| (i * 4) as u8).collect()).unwrap();
    assert_eq!(resize_bilinear_u8(&img, 4, 5), img);
    // A constant image stays constant under any resize (weights are normalised).
    let flat = Rgb8::new(7, 3, vec![200; 63]).unwrap();
    for (h, w) in [(2, 3), (9, 20), (3, 7), (1, 1)] {
        let r = resize_bilinear_u8(&flat, h, w);
        assert!(r.data.iter().all(|&v| v == 200), "{h}x{w}");
    }
}

#[test]
fn caption_normalisation_and_errors() {
    if crate::common::shared_dir().is_none() {
        return;
    }
    assert_eq!(normalize_caption("  Chair . Table "), "chair . table.");
    assert_eq!(normalize_caption("chair . table ."), "chair . table .");
    let tok = tokenizer();
    assert!(matches!(tok.encode("   "), Err(TextError::Empty)));
    assert!(matches!(tok.encode(" . "), Err(TextError::Empty)));
    let long = "chair . ".repeat(200);
    assert!(matches!(tok.encode(&long), Err(TextError::TooLong(n)) if n > 256));
}

#[test]
fn tokens_and_phrase_masks_match_fixtures() {
    if crate::common::shared_dir().is_none() {
        return;
    }
    let run = run_json();
    let prompt = run["prompt"].as_str().expect("prompt");
    let tok = tokenizer();
    let p = tok.encode(prompt).expect("encode");
    assert_eq!(p.phrases.len(), 17);
    assert_eq!(p.phrases[0], "cabinet");
    assert_eq!(p.phrases[15], "tv_monitor");
    // Each phrase owns its tokens, and every non-separator token has a phrase.
    for (k, phrase) in p.phrases.iter().enumerate() {
        assert!(p.token_phrase.contains(&Some(k)), "phrase {phrase} has no token");
    }
    for (id, ph) in p.input_ids.iter().zip(&p.token_phrase) {
        assert_eq!(ph.is_none(), [101, 102, 1012, 1029].contains(id), "token {id}");
    }
    let mut seen: Vec<usize> = p.token_phrase.iter().flatten().copied().collect();
    seen.dedup();
    assert_eq!(seen, (0..17).collect::<Vec<_>>(), "phrases in caption order");

    for case in CASES {
        let exp = common::expected(case);
        let b = exp["input_ids"].dims()[0];
        let batch = TextBatch::new(vec![p.clone(); b], &Device::Cpu).expect("batch");
        for (name, ours) in [
            ("input_ids", &batch.input_ids),
            ("attention_mask", &batch.attention_mask),
            ("token_type_ids", &batch.token_type_ids),
            ("text_self_attention_mask", &batch.text_self_attention_mask),
            ("text_position_ids", &batch.position_ids),
        ] {
            let Some(want) = exp.get(name) else { continue };
            assert_eq!(ours.dims(), want.dims(), "{case} {name} shape");
            let a: Vec<i64> = ours.to_dtype(DType::I64).unwrap().flatten_all().unwrap().to_vec1().unwrap();
            let w: Vec<i64> = want.to_dtype(DType::I64).unwrap().flatten_all().unwrap().to_vec1().unwrap();
            assert_eq!(a, w, "{case} {name}");
            println!("{case}: {name} {:?} exact", want.dims());
        }
    }
}

#[test]
fn bert_matches_fixture() {
    if crate::common::shared_dir().is_none() {
        return;
    }
    let dir = common::model_dir();
    let cfg = GroundingDinoConfig::from_file(&dir.join("config.json")).expect("config");
    let vb = unsafe {
        VarBuilder::from_mmaped_safetensors(&[dir.join("model.safetensors")], DType::F32, &Device::Cpu).expect("vb")
    };
    let bert = BertModel::new(vb.pp("model").pp("text_backbone"), &cfg.text_config, GemmPrecision::F32).expect("bert");
    let proj = TextProjection::new(
        vb.pp("model").pp("text_projection"),
        cfg.text_config.hidden_size,
        cfg.d_model,
        GemmPrecision::F32,
    )
    .expect("proj");

    let run = run_json();
    let p = tokenizer().encode(run["prompt"].as_str().expect("prompt")).expect("encode");
    let batch = TextBatch::new(vec![p], &Device::Cpu).expect("batch");
    let exp = common::expected("41069025_589.877");
    let out = bert
        .forward(&batch.input_ids, &batch.token_type_ids, &batch.position_ids, &batch.text_self_attention_mask)
        .expect("forward");
    let (max, mean) = common::errors(&out, &exp["text_backbone_last_hidden_state"]);
    println!("text_backbone_last_hidden_state {:?}: max {max:e} mean {mean:e}", out.dims());
    assert!(max <= 1e-3 && mean <= 5e-5, "bert max {max} mean {mean}");
    let projected = proj.forward(&out).expect("proj");
    assert_eq!(projected.dims(), &[1, 40, cfg.d_model]);
}
