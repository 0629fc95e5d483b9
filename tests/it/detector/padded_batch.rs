//! Padded batches against a second reference made by `bench/gdino_padded_ref.py` (issue 29): a
//! landscape and a portrait frame as ONE zero-padded batch and each alone, on a random model
//! whose weights are scaled up so that padding-path differences show. Checks the per-level masks,
//! valid ratios, the encoder's text output, the selected proposals, and the logits and boxes,
//! batched and single, at the same tolerance; a folder made with `--stages` (not `--compact`)
//! adds the backbone and neck maps, the position embeddings and the encoder's vision output.
//!
//! `tests/fixtures/gdino-padded/` (committed, 2 MB, no `../shared` needed) is always checked;
//! `GDINO_PADDED_REF=DIR` checks another output folder of the script first (e.g. the full-size
//! one of the issue, see that folder's README); `GDINO_PADDED_DUMP=DIR` writes our tensors there.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor, D};
use msg_server::model::detector::model::{GroundingDino, ModelOutput};
use msg_server::model::detector::position::sine_position_embedding;
use msg_server::model::detector::preprocess::Rgb8;
use msg_server::model::detector::text::{Prompt, TextBatch};
use msg_server::model::kernels::gemm::GemmPrecision;

use super::common::errors;
use super::end_to_end::load_rgb;

/// (max, mean) abs error of the stage maps, the encoder output, logits and boxes, batched as
/// single: the single images' level. On the committed fixture the logits agree to 4.3e-6 / 1.0e-6
/// (batch and single alike); before the neck's GroupNorm summed in f64 (issue 29) the batch's were
/// 8.0e-5 / 1.0e-5 (the single images' 1.5e-5 / 4.3e-6), and at full size (1066 x 1066) its
/// encoder output 1.8e-4 / 1.5e-5 against the single images' 1.4e-5 / 1.7e-6.
const TOL: (f32, f32) = (4e-5, 4e-6);

fn committed() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/gdino-padded")
}

fn load(path: &Path) -> HashMap<String, Tensor> {
    candle_core::safetensors::load(path, &Device::Cpu).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

struct Report {
    failures: Vec<String>,
}

impl Report {
    fn check(&mut self, what: &str, got: &Tensor, want: &Tensor, (max_tol, mean_tol): (f32, f32)) -> (f32, f32) {
        let (max, mean) = errors(got, want);
        println!("  {what:<44} {:?} max {max:.3e} mean {mean:.3e}", want.dims());
        if max > max_tol || mean > mean_tol {
            self.failures
                .push(format!("{what}: max {max:.3e} mean {mean:.3e} (tolerance {max_tol:.0e} / {mean_tol:.0e})"));
        }
        (max, mean)
    }

    fn exact(&mut self, what: &str, got: &Tensor, want: &Tensor) {
        let g: Vec<u8> = got.to_dtype(DType::U8).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        let w: Vec<u8> = want.to_dtype(DType::U8).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        let off = g.iter().zip(&w).filter(|(a, b)| a != b).count();
        if got.dims() != want.dims() || off > 0 {
            println!("  {what:<44} {:?} vs {:?}: {off} differ", got.dims(), want.dims());
            self.failures.push(format!("{what}: {:?} vs {:?}, {off} entries differ", got.dims(), want.dims()));
        }
    }
}

/// [B, Q, T] of the logits (the prompt's columns; the others are -inf on both sides).
fn prompt_columns(logits: &Tensor, t: usize) -> Tensor {
    logits.narrow(D::Minus1, 0, t).unwrap().contiguous().unwrap()
}

/// Compares one run (batch or single) with its expected file; returns (logit, box) max errors.
fn compare_run(
    model: &GroundingDino,
    prompt: &Prompt,
    images: &[Rgb8],
    exp: &HashMap<String, Tensor>,
    rep: &mut Report,
) -> (f32, f32) {
    let pixels = model.preprocess(images).expect("preprocess");
    // A --compact folder leaves the pixel-sized tensors out (the level masks stay).
    if let Some(want) = exp.get("pixels_u8") {
        let ours: Vec<u8> = pixels.pixels_u8().unwrap().flatten_all().unwrap().to_vec1().unwrap();
        let want: Vec<u8> = want.flatten_all().unwrap().to_vec1().unwrap();
        assert_eq!(ours.len(), want.len(), "pixels_u8 size");
        let max_px = ours.iter().zip(&want).map(|(a, b)| a.abs_diff(*b)).max().unwrap_or(0);
        let off = ours.iter().zip(&want).filter(|(a, b)| a != b).count();
        println!("  pixels_u8: max diff {max_px} level(s), {off} values differ");
        assert!(max_px <= 1, "pixels_u8 differ by {max_px} levels");
    }
    if let Some(want) = exp.get("pixel_mask") {
        rep.exact("pixel_mask", &pixels.pixel_mask, want);
    }

    let ids = &exp["input_ids"];
    let t = ids.dim(1).unwrap();
    let text = TextBatch::new(vec![prompt.clone(); images.len()], &Device::Cpu).expect("text");
    assert_eq!(text.input_ids.to_vec2::<i64>().unwrap(), ids.to_vec2::<i64>().unwrap(), "input_ids");

    let out: ModelOutput = model.forward(&pixels.pixel_values, &pixels.pixel_mask, &text).expect("forward");
    if let Ok(dump) = std::env::var("GDINO_PADDED_DUMP") {
        // Debugging aid: our tensors, under the reference's names.
        let mut t: HashMap<String, Tensor> = HashMap::new();
        t.insert("pixels_u8".into(), pixels.pixels_u8().unwrap());
        for (i, f) in out.encoded.backbone.iter().enumerate() {
            t.insert(format!("backbone_stage{}", i + 2), f.clone());
        }
        for (l, (f, m)) in out.encoded.levels.iter().enumerate() {
            t.insert(format!("input_proj_level{l}"), f.clone());
            t.insert(format!("mask_level{l}"), m.to_dtype(DType::U8).unwrap());
        }
        t.insert("encoder_last_hidden_state_vision".into(), out.encoder_last_hidden_state_vision.clone());
        t.insert("encoder_last_hidden_state_text".into(), out.encoder_last_hidden_state_text.clone());
        t.insert("logits".into(), prompt_columns(&out.detection.logits, ids.dim(1).unwrap()));
        t.insert("pred_boxes".into(), out.detection.pred_boxes.clone());
        t.insert("init_reference_points".into(), out.detection.init_reference_points.clone());
        t.insert("topk_proposals".into(), out.detection.topk_proposals.to_dtype(DType::I64).unwrap());
        let n = images.len();
        let (h, w) = (pixels.pixel_mask.dim(1).unwrap(), pixels.pixel_mask.dim(2).unwrap());
        let path = Path::new(&dump).join(format!("ours_{n}_{h}x{w}.safetensors"));
        candle_core::safetensors::save(&t, &path).expect("dump");
        println!("  dumped {}", path.display());
    }
    let enc = &out.encoded.encoder;
    for (l, (_, m)) in out.encoded.levels.iter().enumerate() {
        rep.exact(&format!("mask_level{l}"), m, &exp[&format!("mask_level{l}")]);
    }
    rep.check("valid_ratios", &enc.valid_ratios, &exp["valid_ratios"], (1e-7, 1e-7));
    // Stage tensors, where the folder was made with --stages.
    for (i, f) in out.encoded.backbone.iter().enumerate() {
        if let Some(w) = exp.get(&format!("backbone_stage{}", i + 2)) {
            rep.check(&format!("backbone_stage{}", i + 2), f, w, TOL);
        }
    }
    for (l, (f, m)) in out.encoded.levels.iter().enumerate() {
        if let Some(w) = exp.get(&format!("input_proj_level{l}")) {
            rep.check(&format!("input_proj_level{l}"), f, w, TOL);
        }
        if let Some(w) = exp.get(&format!("position_embedding_level{l}")) {
            let d = model.config().d_model;
            let temperature = model.config().positional_embedding_temperature;
            let pos = sine_position_embedding(m, d / 2, temperature).unwrap();
            rep.check(&format!("position_embedding_level{l}"), &pos, w, (1e-5, 1e-6));
        }
    }
    if let Some(want) = exp.get("encoder_last_hidden_state_vision") {
        let real = enc.mask_flatten.to_dtype(DType::F32).unwrap().unsqueeze(2).unwrap();
        let vision = |t: &Tensor| t.broadcast_mul(&real).unwrap();
        rep.check("encoder vision (real cells)", &vision(&out.encoder_last_hidden_state_vision), &vision(want), TOL);
    }
    rep.check("encoder text", &out.encoder_last_hidden_state_text, &exp["encoder_last_hidden_state_text"], TOL);
    let (logits, boxes) = aligned_outputs(model, &out, &exp["topk_proposals"], rep);
    let logits = rep.check("logits", &prompt_columns(&logits, t), &exp["logits"], TOL);
    let boxes = rep.check("pred_boxes", &boxes, &exp["pred_boxes"], TOL);
    (logits.0, boxes.0)
}

/// Proposal scores (logits ~10) within this of each other may rank either way: their f32
/// rounding differs by up to ~1e-4 between implementations.
const NEAR_TIE: f32 = 1e-3;

/// The logits and boxes with our queries in the reference's rank order: where near-tied
/// proposals (score gap <= [`NEAR_TIE`]) came out in another order, the decoder reruns from our
/// reference boxes permuted into the reference's order (the content queries belong to ranks, so
/// a swapped pair changes every query through self-attention), as `end_to_end` does. A selected
/// set that differs from the reference's, or a swap that is no near-tie, is a failure.
fn aligned_outputs(model: &GroundingDino, out: &ModelOutput, want: &Tensor, rep: &mut Report) -> (Tensor, Tensor) {
    let got: Vec<Vec<i64>> = out.detection.topk_proposals.to_dtype(DType::I64).unwrap().to_vec2().unwrap();
    let want: Vec<Vec<i64>> = want.to_dtype(DType::I64).unwrap().to_vec2().unwrap();
    let head = model.detection_head();
    let mem = out.encoded.memory();
    let qs = head.query_selection.forward(mem.vision, mem.vision_mask, mem.spatial_shapes, mem.text, mem.text_mask);
    let scores: Vec<Vec<f32>> = qs.unwrap().proposal_scores.to_vec2().unwrap();
    let mut perms = Vec::new();
    let mut any_moved = false;
    for (b, (g, w)) in got.iter().zip(&want).enumerate() {
        let rank: HashMap<i64, usize> = g.iter().enumerate().map(|(r, &p)| (p, r)).collect();
        let missing: Vec<i64> = w.iter().copied().filter(|p| !rank.contains_key(p)).collect();
        if !missing.is_empty() {
            rep.failures.push(format!("row {b}: {} of the reference's proposals not selected", missing.len()));
            println!("  row {b}: {} of {} reference proposals not selected", missing.len(), w.len());
            perms.push(None);
            continue;
        }
        let perm: Vec<u32> = w.iter().map(|p| rank[p] as u32).collect();
        let moved: Vec<usize> = (0..perm.len()).filter(|&r| perm[r] as usize != r).collect();
        let gap =
            moved.iter().map(|&r| (scores[b][g[r] as usize] - scores[b][w[r] as usize]).abs()).fold(0f32, f32::max);
        println!(
            "  row {b}: {} ranks hold near-tied proposals in swapped order (largest score gap {gap:.2e})",
            moved.len()
        );
        if gap > NEAR_TIE {
            rep.failures.push(format!("row {b}: swapped proposals {gap:.2e} apart"));
        }
        any_moved |= !moved.is_empty();
        perms.push(Some(Tensor::from_vec(perm, w.len(), &Device::Cpu).unwrap()));
    }
    if !any_moved || perms.iter().any(Option::is_none) {
        return (out.detection.logits.clone(), out.detection.pred_boxes.clone());
    }
    let rows: Vec<Tensor> = perms
        .iter()
        .enumerate()
        .map(|(b, p)| out.detection.init_reference_points.get(b).unwrap().index_select(p.as_ref().unwrap(), 0).unwrap())
        .collect();
    let init = Tensor::stack(&rows, 0).unwrap();
    let qs = head.query_selection.forward(mem.vision, mem.vision_mask, mem.spatial_shapes, mem.text, mem.text_mask);
    let dec = head.decoder.forward(&qs.unwrap().target, &init, &mem).unwrap();
    head.decoder.predict(&dec, &init, mem.text, mem.text_mask).unwrap()
}

fn check_dir(dir: &Path) {
    let run: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("run.json")).expect("run.json")).expect("run.json");
    let model = GroundingDino::load(&dir.join("model"), &Device::Cpu, GemmPrecision::F32).expect("load");
    let land = load_rgb(&dir.join("inputs/landscape.png"));
    let port = load_rgb(&dir.join("inputs/portrait.png"));
    let prompt = model.prompt(run["prompt"].as_str().expect("prompt")).expect("prompt");
    let mut rep = Report { failures: Vec::new() };
    println!("{}: batch of two", dir.display());
    let batch = compare_run(
        &model,
        &prompt,
        &[land.clone(), port.clone()],
        &load(&dir.join("expected/batch.safetensors")),
        &mut rep,
    );
    println!("{}: landscape alone", dir.display());
    let l = compare_run(&model, &prompt, &[land], &load(&dir.join("expected/landscape.safetensors")), &mut rep);
    println!("{}: portrait alone", dir.display());
    let p = compare_run(&model, &prompt, &[port], &load(&dir.join("expected/portrait.safetensors")), &mut rep);
    println!(
        "  max logit / box error: batch {:.3e} / {:.3e}, single {:.3e} / {:.3e}",
        batch.0,
        batch.1,
        l.0.max(p.0),
        l.1.max(p.1)
    );
    assert!(rep.failures.is_empty(), "{}: {:#?}", dir.display(), rep.failures);
}

#[test]
fn padded_batch_matches_second_reference() {
    if let Ok(dir) = std::env::var("GDINO_PADDED_REF") {
        check_dir(Path::new(&dir));
    }
    check_dir(&committed());
}
