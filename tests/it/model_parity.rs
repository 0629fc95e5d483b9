//! Parity of preprocessing, DINOv2 and AoMSG with the published implementation, on the
//! fixture frames and tiny weights in ../shared/fixtures/reference (needs ../shared).

use crate::common;

use candle_core::{DType, Device, Tensor};
use msg_server::model::embedder::{Embedder, Head, PreparedFrame};
use msg_server::model::preprocess::{decode_image, pixel_values, resize_antialias};
use msg_server::model::weights::{load_aomsg, load_dinov2, load_safetensors};
use std::path::{Path, PathBuf};

const VIDEOS: [&str; 2] = ["41069021", "41069025"];

struct Fixture {
    video: String,
    dir: PathBuf,
    frames: Vec<String>,
    data: PathBuf,
}

fn fixture(shared: &Path, kind: &str, video: &str) -> Fixture {
    let dir = shared.join("fixtures").join(kind).join(video);
    let run: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("expected/run.json")).unwrap()).unwrap();
    let frames = run["frames"].as_array().unwrap().iter().map(|f| f.as_str().unwrap().to_string()).collect();
    Fixture { video: video.into(), dir, frames, data: shared.join("data/arkitscenes-minival").join(video) }
}

impl Fixture {
    fn frame_path(&self, id: &str) -> PathBuf {
        self.data.join(format!("{v}_frames/lowres_wide/{v}_{id}.png", v = self.video))
    }
    fn pixels(&self, id: &str) -> Vec<f32> {
        let bytes = std::fs::read(self.frame_path(id)).unwrap();
        pixel_values(&decode_image(&bytes, 1 << 24).unwrap())
    }
    fn expected(&self, file: &str) -> std::collections::HashMap<String, Tensor> {
        load_safetensors(&self.dir.join("expected").join(file), &Device::Cpu).unwrap()
    }
}

fn errors(a: &[f32], b: &[f32]) -> (f32, f32) {
    assert_eq!(a.len(), b.len());
    let mut max = 0f32;
    let mut sum = 0f64;
    for (x, y) in a.iter().zip(b) {
        let e = (x - y).abs();
        max = max.max(e);
        sum += e as f64;
    }
    (max, (sum / a.len() as f64) as f32)
}

fn flat(t: &Tensor) -> Vec<f32> {
    t.to_dtype(DType::F32).unwrap().flatten_all().unwrap().to_vec1().unwrap()
}

#[test]
fn pixels_match_the_published_preprocessing_exactly() {
    let shared = require_shared!();
    for v in VIDEOS {
        let fx = fixture(&shared, "reference", v);
        let expected = flat(&fx.expected("pixels.safetensors")["pixel_values"]);
        let per = 3 * 224 * 224;
        for (i, id) in fx.frames.iter().take(8).enumerate() {
            let bytes = std::fs::read(fx.frame_path(id)).unwrap();
            let frame = decode_image(&bytes, 1 << 24).unwrap();
            let resized = resize_antialias(&frame, 224, 224);
            let exp = &expected[i * per..(i + 1) * per];
            // Compare uint8 levels recovered from the normalised reference.
            let mean = [0.485f32, 0.456, 0.406];
            let std = [0.229f32, 0.224, 0.225];
            let mut wrong = 0;
            for p in 0..224 * 224 {
                for c in 0..3 {
                    let level = ((exp[c * 224 * 224 + p] * std[c] + mean[c]) * 255.0).round() as i32;
                    if level != resized.data[p * 3 + c] as i32 {
                        wrong += 1;
                    }
                }
            }
            assert_eq!(wrong, 0, "video {v} frame {id}: {wrong} levels differ");
            let (max, _) = errors(&pixel_values(&frame), exp);
            assert!(max <= 1e-6, "video {v} frame {id}: normalised max error {max}");
        }
    }
}

#[test]
fn dinov2_tokens_match_reference() {
    let shared = require_shared!();
    let device = common::test_device();
    for kind in ["reference", "reference-direct"] {
        for v in VIDEOS {
            if !shared.join("fixtures").join(kind).join(v).is_dir() {
                continue; // the direct-mode fixture covers one video
            }
            let fx = fixture(&shared, kind, v);
            let model = load_dinov2(&fx.dir.join("dinov2-tiny"), &device, DType::F32).unwrap();
            let expected = flat(&fx.expected("dinov2.safetensors")["last_hidden_state"]);
            let px: Vec<f32> = fx.frames.iter().take(8).flat_map(|id| fx.pixels(id)).collect();
            let input = Tensor::from_vec(px, (8, 3, 224, 224), &device).unwrap();
            let tokens = flat(&model.forward(&input).unwrap());
            let (max, mean) = errors(&tokens, &expected);
            eprintln!("{kind}/{v} dinov2: max abs {max:.3e}, mean abs {mean:.3e}");
            assert!(max <= 1e-3 && mean <= 5e-5, "{kind}/{v}: max {max} mean {mean}");
            // Batch of one gives the same tokens as inside a batch of eight.
            let one = flat(&model.forward(&input.narrow(0, 3, 1).unwrap()).unwrap());
            let (m1, _) = errors(&one, &tokens[3 * 257 * 64..4 * 257 * 64]);
            assert!(m1 <= 1e-4, "batch 1 vs 8: {m1}");
        }
    }
}

fn boxes_of(expected: &std::collections::HashMap<String, Tensor>) -> (Vec<i64>, Vec<[f32; 4]>) {
    let offsets: Vec<i64> = expected["object_offsets"].to_vec1().unwrap();
    let b: Vec<Vec<f32>> = expected["boxes_224"].to_vec2().unwrap();
    (offsets, b.into_iter().map(|r| [r[0], r[1], r[2], r[3]]).collect())
}

fn check_vectors(kind: &str, v: &str, embedder: &Embedder, fx: &Fixture, batch: usize) {
    let expected = fx.expected("aomsg.safetensors");
    let (offsets, boxes) = boxes_of(&expected);
    let exp_place = flat(&expected["place_embeddings"]);
    let exp_obj = flat(&expected["object_embeddings"]);
    let out_dim = embedder.output_dim();
    let (mut got_place, mut got_obj) = (Vec::new(), Vec::new());
    let frames: Vec<PreparedFrame> = fx
        .frames
        .iter()
        .enumerate()
        .map(|(i, id)| PreparedFrame {
            pixels: fx.pixels(id),
            boxes_224: boxes[offsets[i] as usize..offsets[i + 1] as usize].to_vec(),
        })
        .collect();
    for chunk in frames.chunks(batch) {
        for fv in embedder.embed(chunk).unwrap() {
            got_place.extend(fv.place);
            for o in fv.objects {
                assert_eq!(o.len(), out_dim);
                got_obj.extend(o);
            }
        }
    }
    let (pm, pa) = errors(&got_place, &exp_place);
    let (om, oa) = errors(&got_obj, &exp_obj);
    eprintln!("{kind}/{v} batch {batch}: place max {pm:.3e} mean {pa:.3e}; objects max {om:.3e} mean {oa:.3e}");
    assert!(pm <= 1e-3 && pa <= 5e-5, "{kind}/{v}: place max {pm} mean {pa}");
    assert!(om <= 1e-3 && oa <= 5e-5, "{kind}/{v}: objects max {om} mean {oa}");
}

#[test]
fn aomsg_vectors_match_reference_for_every_frame() {
    let shared = require_shared!();
    let device = common::test_device();
    for v in VIDEOS {
        let fx = fixture(&shared, "reference", v);
        let backbone = load_dinov2(&fx.dir.join("dinov2-tiny"), &device, DType::F32).unwrap();
        let decoder = load_aomsg(&fx.dir.join("aomsg-tiny/aomsg-tiny.pth"), &device, DType::F32).unwrap();
        let embedder = Embedder::assemble(backbone, Head::Aomsg(decoder)).unwrap();
        check_vectors("reference", v, &embedder, &fx, 8);
    }
}

#[test]
fn direct_mode_vectors_match_reference() {
    let shared = require_shared!();
    let fx = fixture(&shared, "reference-direct", "41069025");
    let backbone = load_dinov2(&fx.dir.join("dinov2-tiny"), &common::test_device(), DType::F32).unwrap();
    let embedder = Embedder::assemble(backbone, Head::Direct).unwrap();
    check_vectors("reference-direct", "41069025", &embedder, &fx, 8);
}

#[test]
fn pth_and_safetensors_forms_give_identical_vectors() {
    let shared = require_shared!();
    let fx = fixture(&shared, "reference", "41069025");
    let a = load_aomsg(&fx.dir.join("aomsg-tiny/aomsg-tiny.pth"), &Device::Cpu, DType::F32).unwrap();
    let b = load_aomsg(&fx.dir.join("aomsg-tiny/aomsg-tiny.safetensors"), &Device::Cpu, DType::F32).unwrap();
    let backbone = || load_dinov2(&fx.dir.join("dinov2-tiny"), &Device::Cpu, DType::F32).unwrap();
    let ea = Embedder::assemble(backbone(), Head::Aomsg(a)).unwrap();
    let eb = Embedder::assemble(backbone(), Head::Aomsg(b)).unwrap();
    let expected = fx.expected("aomsg.safetensors");
    let (offsets, boxes) = boxes_of(&expected);
    let frames: Vec<PreparedFrame> = fx
        .frames
        .iter()
        .take(6)
        .enumerate()
        .map(|(i, id)| PreparedFrame {
            pixels: fx.pixels(id),
            boxes_224: boxes[offsets[i] as usize..offsets[i + 1] as usize].to_vec(),
        })
        .collect();
    assert_eq!(ea.embed(&frames).unwrap(), eb.embed(&frames).unwrap());
}
