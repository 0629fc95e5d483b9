//! The whole pipeline (image decode -> preprocessing -> model -> post-processing) against every
//! fixture case, plus checkpoint layouts and the loader's error report.

use super::common;

use std::collections::{HashMap, HashSet};
use std::path::{Path, PathBuf};
use std::sync::Mutex;

use candle_core::{DType, Device, Shape, Tensor};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::VarBuilder;
use msg_server::model::detector::model::{
    check_tensors, expected_tensors, read_safetensors_header, DetectError, FrameDetections, GroundingDino, LoadError,
    ModelOutput, TensorProblem,
};
use msg_server::model::detector::postprocess::Thresholds;
use msg_server::model::detector::preprocess::{ImageProcessorConfig, Rgb8};
use msg_server::model::detector::text::TextBatch;
use msg_server::model::kernels::gemm::GemmPrecision;

const MAX_TOL: f32 = 1e-3;
const MEAN_TOL: f32 = 5e-5;
/// Proposals whose scores (logits ~20) differ by less than the logit tolerance may rank either
/// way: f32 matmul rounding alone moves them by ~1e-5, the encoder's error (up to 2.3e-4 on the
/// padded batch) by more.
const NEAR_TIE: f32 = MAX_TOL;
/// The padded batch's logits and boxes (max, mean abs error), held to the single images' level:
/// those agree to <= 7e-5 / 2e-6, the batch to 3.5e-5 / 1.2e-6. When the neck's GroupNorm summed
/// each group in f32 (issue 29), the batch's many alike padded values took its logits to
/// 7.9e-4 / 3.7e-5 (and ~150 ranks to swapped near-ties), still inside the fixture tolerance.
const PADDED_TOL: (f32, f32) = (2e-4, 1e-5);

pub(super) fn run_json() -> serde_json::Value {
    let text = std::fs::read_to_string(common::fixtures().join("expected/run.json")).expect("run.json");
    serde_json::from_str(&text).expect("run.json parses")
}

fn thresholds(run: &serde_json::Value) -> Thresholds {
    Thresholds {
        box_threshold: run["box_threshold"].as_f64().expect("box_threshold") as f32,
        text_threshold: run["text_threshold"].as_f64().expect("text_threshold") as f32,
    }
}

/// `inputs/...` lives in the fixture dir; bare frame names somewhere under the video's folder.
pub(super) fn image_path(name: &str) -> PathBuf {
    if name.starts_with("inputs/") {
        return common::fixtures().join(name);
    }
    let root = common::shared().join("data/arkitscenes-minival/41069025");
    fn find(dir: &Path, name: &str) -> Option<PathBuf> {
        let direct = dir.join(name);
        if direct.is_file() {
            return Some(direct);
        }
        let mut subdirs: Vec<PathBuf> =
            std::fs::read_dir(dir).ok()?.flatten().map(|e| e.path()).filter(|p| p.is_dir()).collect();
        subdirs.sort();
        subdirs.iter().find_map(|d| find(d, name))
    }
    find(&root, name).unwrap_or_else(|| panic!("image {name} not found under {}", root.display()))
}

pub(super) fn load_rgb(path: &Path) -> Rgb8 {
    let img = image::open(path).expect("decode").to_rgb8();
    let (w, h) = img.dimensions();
    Rgb8::new(w as usize, h as usize, img.into_raw()).expect("rgb")
}

fn model() -> GroundingDino {
    GroundingDino::load(&common::model_dir(), &crate::common::test_device(), GemmPrecision::F32).expect("load")
}

fn check(name: &str, got: &Tensor, want: &Tensor, failures: &mut Vec<String>) {
    let (max, mean) = common::errors(got, want);
    println!("  {name:<38} {:?} max {max:.3e} mean {mean:.3e}", want.dims());
    if max > MAX_TOL || mean > MEAN_TOL {
        failures.push(format!("{name}: max {max:.3e} mean {mean:.3e}"));
    }
}

fn u32_rows(t: &Tensor) -> Vec<Vec<u32>> {
    t.to_dtype(DType::I64)
        .unwrap()
        .to_vec2::<i64>()
        .unwrap()
        .iter()
        .map(|r| r.iter().map(|&v| v as u32).collect())
        .collect()
}

/// Decoder outputs in the reference's query order.
struct Aligned {
    logits: Tensor,
    pred_boxes: Tensor,
    last_hidden_state: Tensor,
    init_reference_points: Tensor,
    intermediate_reference_points: Tensor,
    /// Per batch row, the ranks whose query differs from the reference's.
    moved: Vec<Vec<usize>>,
}

/// Our rank holding the reference's rank-r query, matched by `init_reference_points` (one box per
/// proposal, in every case; only the first case stores `topk_proposals`).
fn rank_permutation(ours: &[Vec<f32>], want: &[Vec<f32>]) -> Vec<u32> {
    let dist = |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0f32, f32::max);
    let mut used = vec![false; ours.len()];
    let mut perm = Vec::with_capacity(want.len());
    for (r, w) in want.iter().enumerate() {
        let j = if !used[r] && dist(&ours[r], w) <= MAX_TOL {
            r
        } else {
            (0..ours.len())
                .filter(|&j| !used[j])
                .min_by(|&a, &b| dist(&ours[a], w).total_cmp(&dist(&ours[b], w)))
                .expect("a free rank")
        };
        assert!(
            dist(&ours[j], w) <= MAX_TOL,
            "reference rank {r}: no query with its reference box {w:?} (nearest {:?})",
            ours[j]
        );
        used[j] = true;
        perm.push(j as u32);
    }
    perm
}

/// When our top-900 is the reference's set in another order (near-ties), reruns the decoder from
/// our reference boxes permuted into the reference's order, as tests/decoder.rs does: the content
/// queries belong to ranks, so a swapped pair changes every query through self-attention.
fn align_queries(model: &GroundingDino, out: &ModelOutput, exp: &HashMap<String, Tensor>) -> Aligned {
    let head = model.detection_head();
    let mem = out.encoded.memory();
    let got_topk = u32_rows(&out.detection.topk_proposals);
    let want_init = &exp["init_reference_points"];
    let mut moved = Vec::new();
    let mut perms = Vec::new();
    let mut scores: Option<Vec<Vec<f32>>> = None;
    for (b, g) in got_topk.iter().enumerate() {
        let ours: Vec<Vec<f32>> = out.detection.init_reference_points.get(b).unwrap().to_vec2().unwrap();
        let want: Vec<Vec<f32>> = want_init.get(b).unwrap().to_vec2().unwrap();
        let perm = rank_permutation(&ours, &want);
        if let Some(t) = exp.get("topk_proposals") {
            let w = &u32_rows(t)[b];
            let aligned: Vec<u32> = perm.iter().map(|&j| g[j as usize]).collect();
            assert_eq!(&aligned, w, "row {b}: topk_proposals after alignment");
            let (mut gs, mut ws) = (g.clone(), w.clone());
            gs.sort_unstable();
            ws.sort_unstable();
            assert_eq!(gs, ws, "row {b}: selected proposal set differs from the reference");
        }
        let m: Vec<usize> = (0..perm.len()).filter(|&r| perm[r] as usize != r).collect();
        if !m.is_empty() {
            let scores = scores.get_or_insert_with(|| {
                let qs = head
                    .query_selection
                    .forward(mem.vision, mem.vision_mask, mem.spatial_shapes, mem.text, mem.text_mask)
                    .unwrap();
                qs.proposal_scores.to_vec2().unwrap()
            });
            let mut gap = 0f32;
            for &r in &m {
                let (a, c) = (scores[b][g[r] as usize], scores[b][g[perm[r] as usize] as usize]);
                assert!((a - c).abs() <= NEAR_TIE, "row {b} rank {r}: moved query is no near-tie ({a} vs {c})");
                gap = gap.max((a - c).abs());
            }
            println!("  row {b}: largest proposal-score gap between swapped queries {gap:.2e}");
        }
        perms.push(Tensor::from_vec(perm, want.len(), &Device::Cpu).unwrap());
        moved.push(m);
    }
    if moved.iter().all(|m| m.is_empty()) {
        return Aligned {
            logits: out.detection.logits.clone(),
            pred_boxes: out.detection.pred_boxes.clone(),
            last_hidden_state: out.detection.last_hidden_state.clone(),
            init_reference_points: out.detection.init_reference_points.clone(),
            intermediate_reference_points: out.detection.intermediate_reference_points.clone(),
            moved,
        };
    }
    let rows: Vec<Tensor> = perms
        .iter()
        .enumerate()
        .map(|(b, p)| out.detection.init_reference_points.get(b).unwrap().index_select(p, 0).unwrap())
        .collect();
    let init = Tensor::stack(&rows, 0).unwrap();
    let qs =
        head.query_selection.forward(mem.vision, mem.vision_mask, mem.spatial_shapes, mem.text, mem.text_mask).unwrap();
    let dec = head.decoder.forward(&qs.target, &init, &mem).unwrap();
    let (logits, pred_boxes) = head.decoder.predict(&dec, &init, mem.text, mem.text_mask).unwrap();
    Aligned {
        logits,
        pred_boxes,
        last_hidden_state: dec.last_hidden_state,
        init_reference_points: init,
        intermediate_reference_points: dec.intermediate_reference_points,
        moved,
    }
}

#[derive(serde::Deserialize)]
struct RefDet {
    bbox: [f32; 4],
    score: f32,
    label_id: usize,
    text: String,
    label_margin: f32,
}

#[derive(serde::Deserialize)]
struct RefFrame {
    case: String,
    batch_index: usize,
    width: usize,
    height: usize,
    detections: Vec<RefDet>,
}

#[derive(serde::Deserialize)]
struct RefDetections {
    frames: HashMap<String, RefFrame>,
}

fn ref_detections() -> RefDetections {
    let text = std::fs::read_to_string(common::fixtures().join("expected/detections.json")).expect("detections.json");
    serde_json::from_str(&text).expect("detections.json parses")
}

fn clip(b: [f32; 4], w: f32, h: f32) -> Option<[f32; 4]> {
    let c = [b[0].clamp(0.0, w), b[1].clamp(0.0, h), b[2].clamp(0.0, w), b[3].clamp(0.0, h)];
    (c[2] > c[0] && c[3] > c[1]).then_some(c)
}

/// Same set of detections (matched by box, each used once), scores within 2e-4, boxes within
/// 0.05 px, same label_id where the reference's label margin exceeds 1e-4. Returns
/// (max score err, max box err, text mismatches, order matches).
fn compare_detections(
    frame_id: &str,
    got: &FrameDetections,
    want: &RefFrame,
    failures: &mut Vec<String>,
) -> (f32, f32) {
    compare_detections_within(frame_id, got, want, (2e-4, 0.05), failures)
}

fn compare_detections_within(
    frame_id: &str,
    got: &FrameDetections,
    want: &RefFrame,
    (score_tol, box_tol): (f32, f32),
    failures: &mut Vec<String>,
) -> (f32, f32) {
    let (w, h) = (want.width as f32, want.height as f32);
    assert_eq!((got.width, got.height), (want.width, want.height), "{frame_id}: frame size");
    let refs: Vec<(&RefDet, [f32; 4])> =
        want.detections.iter().filter_map(|d| clip(d.bbox, w, h).map(|c| (d, c))).collect();
    if got.detections.len() != refs.len() {
        failures.push(format!("{frame_id}: {} detections, reference {}", got.detections.len(), refs.len()));
        return (f32::INFINITY, f32::INFINITY);
    }
    let mut used = vec![false; refs.len()];
    let (mut worst_score, mut worst_box, mut text_diff, mut in_order) = (0f32, 0f32, 0usize, 0usize);
    for (i, (r, rc)) in refs.iter().enumerate() {
        let boxdiff = |b: &[f32; 4]| b.iter().zip(rc).map(|(a, c)| (a - c).abs()).fold(0f32, f32::max);
        let best = (0..got.detections.len())
            .filter(|&j| !used[j])
            .min_by(|&a, &b| boxdiff(&got.detections[a].bbox).total_cmp(&boxdiff(&got.detections[b].bbox)));
        let Some(j) = best else { break };
        used[j] = true;
        in_order += usize::from(i == j);
        let g = &got.detections[j];
        let (ds, db) = ((g.score - r.score).abs(), boxdiff(&g.bbox));
        worst_score = worst_score.max(ds);
        worst_box = worst_box.max(db);
        if ds > score_tol || db > box_tol {
            failures.push(format!("{frame_id}#{i}: score {} vs {} / box {:?} vs {rc:?}", g.score, r.score, g.bbox));
        }
        if r.label_margin > 1e-4 && g.label_id != r.label_id {
            failures.push(format!("{frame_id}#{i}: label_id {} vs {}", g.label_id, r.label_id));
        }
        text_diff += usize::from(g.text != r.text);
    }
    println!(
        "  {frame_id}: {} detections ({} before clipping), max score err {worst_score:.2e}, max box err \
         {worst_box:.2e} px, {in_order} in the reference's order, {text_diff} text labels differ",
        refs.len(),
        want.detections.len()
    );
    (worst_score, worst_box)
}

/// `tight`: a tolerance (max, mean) for the logits and boxes below the fixture's.
fn run_case(case: &str, tight: Option<(f32, f32)>) {
    let run = run_json();
    let th = thresholds(&run);
    let model = model();
    let mut exp = common::expected(case);
    // Debugging aid: extra staged tensors produced by the reference for this case.
    if let Ok(extra) = std::env::var("GDINO_EXTRA_STAGES") {
        for (k, v) in candle_core::safetensors::load(extra, &Device::Cpu).expect("extra stages") {
            exp.entry(k).or_insert(v);
        }
    }
    let names: Vec<&str> =
        run["cases"][case]["images"].as_array().expect("images").iter().map(|v| v.as_str().expect("name")).collect();
    let images: Vec<Rgb8> = names.iter().map(|n| load_rgb(&image_path(n))).collect();
    println!("case {case}: {} image(s)", images.len());

    let pixels = model.preprocess(&images).expect("preprocess");
    let ours: Vec<u8> = pixels.pixels_u8().unwrap().flatten_all().unwrap().to_vec1().unwrap();
    let want: Vec<u8> = exp["pixels_u8"].flatten_all().unwrap().to_vec1().unwrap();
    assert_eq!(ours.len(), want.len(), "{case}: pixels_u8 size");
    let max_px = ours.iter().zip(&want).map(|(a, b)| a.abs_diff(*b)).max().unwrap_or(0);
    let off = ours.iter().zip(&want).filter(|(a, b)| a != b).count();
    println!("  pixels_u8 {:?}: max diff {max_px} level(s), {off} values differ", exp["pixels_u8"].dims());
    assert!(max_px <= 1, "{case}: pixels_u8 differ by {max_px} levels");
    let mask: Vec<u8> = pixels.pixel_mask.flatten_all().unwrap().to_vec1().unwrap();
    let want_mask: Vec<u8> = exp["pixel_mask"].to_dtype(DType::U8).unwrap().flatten_all().unwrap().to_vec1().unwrap();
    assert_eq!(mask, want_mask, "{case}: pixel_mask");

    let prompt = model.prompt(run["prompt"].as_str().expect("prompt")).expect("prompt");
    let text = TextBatch::new(vec![prompt.clone(); images.len()], model.device()).expect("text batch");
    let ids: Vec<Vec<i64>> = text.input_ids.to_vec2().unwrap();
    assert_eq!(ids, exp["input_ids"].to_vec2::<i64>().unwrap(), "{case}: input_ids");

    let t0 = std::time::Instant::now();
    let out = model.forward(&pixels.pixel_values, &pixels.pixel_mask, &text).expect("forward");
    println!("  forward {:?} ({:?})", t0.elapsed(), out.times);

    let mut failures = Vec::new();
    if std::env::var("GDINO_DEBUG").is_ok() {
        check(
            "raw encoder_last_hidden_state_text",
            &out.encoder_last_hidden_state_text,
            &exp["encoder_last_hidden_state_text"],
            &mut failures,
        );
        check(
            "raw init_reference_points",
            &out.detection.init_reference_points,
            &exp["init_reference_points"],
            &mut failures,
        );
        check("raw logits", &out.detection.logits, &exp["logits"], &mut failures);
    }
    if std::env::var("GDINO_DEBUG").is_ok() {
        for (l, (f, _)) in out.encoded.levels.iter().enumerate() {
            if let Some(w) = exp.get(&format!("input_proj_level{l}")) {
                check(&format!("raw input_proj_level{l}"), f, w, &mut failures);
            }
        }
        for (i, f) in out.encoded.backbone.iter().enumerate() {
            if let Some(w) = exp.get(&format!("backbone_stage{}", i + 2)) {
                check(&format!("raw backbone_stage{}", i + 2), f, w, &mut failures);
            }
        }
        if let Some(w) = exp.get("encoder_last_hidden_state_vision") {
            check("raw encoder vision", &out.encoder_last_hidden_state_vision, w, &mut failures);
            let real = out.encoded.encoder.mask_flatten.to_dtype(DType::F32).unwrap().unsqueeze(2).unwrap();
            let g = out.encoder_last_hidden_state_vision.broadcast_mul(&real).unwrap();
            let w = w.broadcast_mul(&real).unwrap();
            check("raw encoder vision, real cells only", &g, &w, &mut failures);
        }
    }
    let aligned = align_queries(&model, &out, &exp);
    for (b, m) in aligned.moved.iter().enumerate() {
        if m.is_empty() {
            println!("  row {b}: query order identical to the reference");
        } else {
            println!(
                "  row {b}: ranks {m:?} hold near-tied proposals in swapped order; decoder rerun in reference order"
            );
        }
    }
    check("logits", &aligned.logits, &exp["logits"], &mut failures);
    check("pred_boxes", &aligned.pred_boxes, &exp["pred_boxes"], &mut failures);
    if let Some((max_tol, mean_tol)) = tight {
        for (name, got) in [("logits", &aligned.logits), ("pred_boxes", &aligned.pred_boxes)] {
            let (max, mean) = common::errors(got, &exp[name]);
            if max > max_tol || mean > mean_tol {
                failures.push(format!("{name}: max {max:.3e} mean {mean:.3e} above {max_tol:.0e} / {mean_tol:.0e}"));
            }
        }
    }
    check("last_hidden_state", &aligned.last_hidden_state, &exp["last_hidden_state"], &mut failures);
    check(
        "encoder_last_hidden_state_text",
        &out.encoder_last_hidden_state_text,
        &exp["encoder_last_hidden_state_text"],
        &mut failures,
    );
    check("init_reference_points", &aligned.init_reference_points, &exp["init_reference_points"], &mut failures);
    check(
        "intermediate_reference_points",
        &aligned.intermediate_reference_points,
        &exp["intermediate_reference_points"],
        &mut failures,
    );
    // Stage tensors, where the case stores them.
    let enc = &out.encoded;
    let mut staged: Vec<(String, Tensor)> = Vec::new();
    for (i, f) in enc.backbone.iter().enumerate() {
        staged.push((format!("backbone_stage{}", i + 2), f.clone()));
    }
    for (l, (f, _)) in enc.levels.iter().enumerate() {
        staged.push((format!("input_proj_level{l}"), f.clone()));
    }
    staged.push(("text_backbone_last_hidden_state".into(), enc.text_backbone_last_hidden_state.clone()));
    staged.push(("encoder_last_hidden_state_vision".into(), out.encoder_last_hidden_state_vision.clone()));
    for (name, t) in &staged {
        if let Some(want) = exp.get(name) {
            check(name, t, want, &mut failures);
        }
    }

    // Detections in the reference's query order (what the tolerances are for), then, for the
    // record, of the model's own order, where swapped near-tie queries move boxes by up to ~0.5 px.
    let refs = ref_detections();
    let frame_ids: Vec<&str> = run["cases"][case]["frame_ids"]
        .as_array()
        .expect("frame_ids")
        .iter()
        .map(|v| v.as_str().expect("id"))
        .collect();
    let sizes = &pixels.original_sizes;
    let frames = model.postprocess(&aligned.logits, &aligned.pred_boxes, &prompt, sizes, th).expect("postprocess");
    let own =
        model.postprocess(&out.detection.logits, &out.detection.pred_boxes, &prompt, sizes, th).expect("postprocess");
    for (b, id) in frame_ids.iter().enumerate() {
        let want = &refs.frames[*id];
        assert_eq!((want.case.as_str(), want.batch_index), (case, b), "{id}: case / batch index");
        println!("  detections, reference query order:");
        compare_detections(id, &frames[b], want, &mut failures);
        if aligned.moved[b].is_empty() {
            continue;
        }
        println!("  detections, own query order (informational):");
        let mut own_failures = Vec::new();
        compare_detections(id, &own[b], want, &mut own_failures);
        if !own_failures.is_empty() {
            println!("    {} outside the fixture tolerances, e.g. {}", own_failures.len(), own_failures[0]);
        }
    }
    assert!(failures.is_empty(), "{case}: {failures:#?}");
}

#[test]
fn case_589_877() {
    if crate::common::shared_dir().is_none() {
        return;
    }
    run_case("41069025_589.877", None);
}

#[test]
fn case_689_353() {
    if crate::common::shared_dir().is_none() {
        return;
    }
    run_case("41069025_689.353", None);
}

#[test]
fn case_large() {
    if crate::common::shared_dir().is_none() {
        return;
    }
    run_case("large", None);
}

/// Two images of different shapes as one zero-padded batch of two, at the single images' level.
#[test]
fn case_batch() {
    if crate::common::shared_dir().is_none() {
        return;
    }
    run_case("batch", Some(PADDED_TOL));
}

/// The public `detect` (each image alone) on one frame: exactly the step-wise pipeline's own-order
/// detections, and near detections.json (its own query order swaps near-tie ranks, which moves
/// boxes by up to ~0.3 px here; the strict comparison in reference order is in `case_689_353`).
#[test]
fn detect_api_matches_pipeline_and_detections_json() {
    if crate::common::shared_dir().is_none() {
        return;
    }
    let run = run_json();
    let model = model();
    let refs = ref_detections();
    let id = "41069025_689.353";
    let img = load_rgb(&image_path(&format!("{id}.png")));
    let th = thresholds(&run);
    let prompt_text = run["prompt"].as_str().expect("prompt");
    let frames = model.detect(std::slice::from_ref(&img), prompt_text, th).expect("detect");
    assert_eq!(frames.len(), 1);
    let pixels = model.preprocess(std::slice::from_ref(&img)).unwrap();
    let prompt = model.prompt(prompt_text).unwrap();
    let text = TextBatch::new(vec![prompt.clone()], model.device()).unwrap();
    let out = model.forward(&pixels.pixel_values, &pixels.pixel_mask, &text).unwrap();
    let steps = model
        .postprocess(&out.detection.logits, &out.detection.pred_boxes, &prompt, &pixels.original_sizes, th)
        .unwrap();
    assert_eq!(frames[0].detections, steps[0].detections, "detect() vs the step-wise pipeline");
    let mut failures = Vec::new();
    compare_detections_within(id, &frames[0], &refs.frames[id], (1e-3, 1.0), &mut failures);
    assert!(failures.is_empty(), "{failures:#?}");
}

#[test]
fn detect_rejects_bad_requests() {
    if crate::common::shared_dir().is_none() {
        return;
    }
    let model = model();
    let img = Rgb8::new(8, 6, vec![128; 8 * 6 * 3]).unwrap();
    let th = Thresholds::default();
    let err = |r: Result<Vec<FrameDetections>, DetectError>| r.expect_err("must fail");
    assert!(matches!(err(model.detect(std::slice::from_ref(&img), "   ", th)), DetectError::EmptyPrompt));
    assert!(matches!(err(model.detect(std::slice::from_ref(&img), " . . ", th)), DetectError::EmptyPrompt));
    let long = "chair . ".repeat(130);
    assert!(
        matches!(err(model.detect(std::slice::from_ref(&img), &long, th)), DetectError::PromptTooLong(n) if n > 256)
    );
    for (b, t) in [(0.0, 0.25), (1.0, 0.25), (0.35, 0.0), (0.35, 1.5), (f32::NAN, 0.25), (-0.1, 0.25)] {
        let th = Thresholds { box_threshold: b, text_threshold: t };
        assert!(
            matches!(err(model.detect(std::slice::from_ref(&img), "chair .", th)), DetectError::Threshold { .. }),
            "{b} {t}"
        );
        assert!(matches!(
            err(model.detect_batch(std::slice::from_ref(&img), "chair .", th)),
            DetectError::Threshold { .. }
        ));
    }
    assert!(matches!(err(model.detect_batch(&[], "chair .", th)), DetectError::NoImages));
    let broken = Rgb8 { width: 4, height: 4, data: vec![0; 5] };
    assert!(matches!(err(model.detect(&[broken], "chair .", th)), DetectError::BadImage { index: 0, .. }));
    println!("errors: {}", DetectError::PromptTooLong(262));
}

/// An owned tensor to add to a rewritten checkpoint.
struct Extra {
    name: String,
    dtype: safetensors::Dtype,
    shape: Vec<usize>,
    data: Vec<u8>,
}

/// Writes a model folder (config, tokenizer, processor config copied) whose checkpoint holds, for
/// every fixture tensor, the names `map` returns for it, plus `extra`.
fn rewrite_checkpoint(tag: &str, map: impl Fn(&str) -> Vec<String>, extra: &[Extra]) -> PathBuf {
    let src = common::model_dir();
    let dir = std::env::temp_dir().join(format!("gdino-e2e-{}-{tag}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    for f in ["config.json", "tokenizer.json", "preprocessor_config.json"] {
        std::fs::copy(src.join(f), dir.join(f)).unwrap();
    }
    let bytes = std::fs::read(src.join("model.safetensors")).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let mut out: Vec<(String, safetensors::tensor::TensorView)> = Vec::new();
    for (name, view) in st.tensors() {
        for new in map(&name) {
            out.push((new, view.clone()));
        }
    }
    for e in extra {
        out.push((e.name.clone(), safetensors::tensor::TensorView::new(e.dtype, e.shape.clone(), &e.data).unwrap()));
    }
    safetensors::serialize_to_file(out, None, &dir.join("model.safetensors")).unwrap();
    dir
}

/// transformers 4.x stores Swin's `relative_position_index` ([ws*ws, ws*ws] int64) per block.
fn relative_position_index_buffers() -> Vec<Extra> {
    let header = read_safetensors_header(&common::model_dir().join("model.safetensors")).unwrap();
    let ws = 7usize;
    let n = ws * ws;
    let mut data = Vec::with_capacity(n * n * 8);
    for i in 0..n {
        for j in 0..n {
            let (dy, dx) = (i / ws + ws - 1 - j / ws, i % ws + ws - 1 - j % ws);
            data.extend_from_slice(&((dy * (2 * ws - 1) + dx) as i64).to_le_bytes());
        }
    }
    let mut names: Vec<&String> = header.keys().filter(|k| k.ends_with("relative_position_bias_table")).collect();
    names.sort();
    names
        .into_iter()
        .map(|k| Extra {
            name: k.replace("relative_position_bias_table", "relative_position_index"),
            dtype: safetensors::Dtype::I64,
            shape: vec![n, n],
            data: data.clone(),
        })
        .collect()
}

#[test]
fn box_head_layouts_and_int64_buffers_load_identically() {
    if crate::common::shared_dir().is_none() {
        return;
    }
    // A loading test: on the CPU whatever MSG_TEST_DEVICE says, like the layouts it loads.
    let reference = GroundingDino::load(&common::model_dir(), &Device::Cpu, GemmPrecision::F32).expect("load");
    // The same random pixels (224x288: enough cells for 900 queries) for every model.
    let seed_pixels = Tensor::randn(0f32, 1.0, (1, 3, 224, 288), &Device::Cpu).unwrap();
    let run = |m: &GroundingDino| {
        let mask = Tensor::ones((1, 224, 288), DType::U8, &Device::Cpu).unwrap();
        let text = TextBatch::new(vec![m.prompt("chair . table . tv_monitor .").unwrap()], &Device::Cpu).unwrap();
        let out = m.forward(&seed_pixels, &mask, &text).unwrap();
        (out.detection.logits, out.detection.pred_boxes)
    };
    let (want_logits, want_boxes) = run(&reference);
    let n = reference.config().decoder_layers;
    let rename = move |layout: &'static str| {
        move |name: &str| -> Vec<String> {
            let Some(rest) = name.strip_prefix("bbox_embed.0.") else { return vec![name.to_string()] };
            let per_layer = (0..n).map(|i| format!("bbox_embed.{i}.{rest}"));
            let alias = (0..n).map(|i| format!("model.decoder.bbox_embed.{i}.{rest}"));
            match layout {
                "per-layer" => per_layer.collect(),
                "decoder-alias" => alias.collect(),
                "decoder-alias-once" => vec![format!("model.decoder.bbox_embed.0.{rest}")],
                _ => per_layer.chain(alias).collect(),
            }
        }
    };
    let buffers = relative_position_index_buffers();
    assert!(!buffers.is_empty());
    for (layout, extra) in [
        ("per-layer", &[][..]),
        ("decoder-alias", &[][..]),
        ("decoder-alias-once", &[][..]),
        ("both", &[][..]),
        ("hub-4x", &buffers[..]),
        ("once-with-buffers", &[][..]),
    ] {
        let dir = if layout == "once-with-buffers" {
            rewrite_checkpoint(layout, |n| vec![n.to_string()], &buffers)
        } else {
            rewrite_checkpoint(layout, rename(layout), extra)
        };
        let header = read_safetensors_header(&dir.join("model.safetensors")).unwrap();
        let n_i64 = header.values().filter(|h| h.dtype == "I64").count();
        let m = GroundingDino::load(&dir, &Device::Cpu, GemmPrecision::F32).unwrap_or_else(|e| panic!("{layout}: {e}"));
        let (logits, boxes) = run(&m);
        let (ml, _) = common::errors(&logits, &want_logits);
        let (mb, _) = common::errors(&boxes, &want_boxes);
        println!(
            "layout {layout}: {} tensors ({n_i64} int64 buffers): logits diff {ml:e}, boxes diff {mb:e}",
            header.len()
        );
        assert_eq!((ml, mb), (0.0, 0.0), "{layout}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}

#[test]
fn missing_and_misshaped_tensors_are_all_named() {
    if crate::common::shared_dir().is_none() {
        return;
    }
    let missing = "model.encoder.layers.1.fusion_layer.text_param";
    let misshaped = "model.decoder.layers.0.fc1.weight";
    let missing2 = "bbox_embed.0.layers.2.bias";
    let extra = [Extra {
        name: misshaped.to_string(),
        dtype: safetensors::Dtype::F32,
        shape: vec![128, 32],
        data: vec![0u8; 128 * 32 * 4],
    }];
    let dir = rewrite_checkpoint(
        "broken",
        |n| if n == missing || n == misshaped || n == missing2 { vec![] } else { vec![n.to_string()] },
        &extra,
    );
    let err = match GroundingDino::load(&dir, &Device::Cpu, GemmPrecision::F32) {
        Ok(_) => panic!("a broken checkpoint loaded"),
        Err(e) => e,
    };
    let msg = err.to_string();
    println!("{msg}");
    let LoadError::Tensors { problems, .. } = &err else { panic!("wrong error kind: {err:?}") };
    assert_eq!(
        problems,
        &vec![
            TensorProblem::Missing { name: missing.into(), expected: vec![64] },
            TensorProblem::Shape { name: misshaped.into(), expected: vec![128, 64], found: vec![128, 32] },
            TensorProblem::Missing { name: missing2.into(), expected: vec![4] },
        ]
    );
    for name in [missing, misshaped, missing2] {
        assert!(msg.contains(name), "message names {name}");
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

/// (name, shape) of every tensor asked for.
type Requests = std::sync::Arc<Mutex<Vec<(String, Vec<usize>)>>>;

/// Records every tensor the constructors ask for (zeros of the asked shape).
struct Recorder {
    present: HashSet<String>,
    seen: Requests,
}

impl SimpleBackend for Recorder {
    fn get(&self, s: Shape, name: &str, _: candle_nn::Init, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        self.seen.lock().unwrap().push((name.to_string(), s.dims().to_vec()));
        Tensor::zeros(s, dtype, dev)
    }
    fn get_unchecked(&self, name: &str, _: DType, _: &Device) -> candle_core::Result<Tensor> {
        candle_core::bail!("unchecked get of {name}")
    }
    fn contains_tensor(&self, name: &str) -> bool {
        self.present.contains(name)
    }
}

/// The header check's list is exactly what the constructors read, and exactly the fixture
/// checkpoint (minus a LayerNorm HF keeps but never uses).
#[test]
fn expected_tensor_list_matches_constructors_and_checkpoint() {
    if crate::common::shared_dir().is_none() {
        return;
    }
    let dir = common::model_dir();
    let cfg = msg_server::model::detector::config::GroundingDinoConfig::from_file(&dir.join("config.json")).unwrap();
    let header = read_safetensors_header(&dir.join("model.safetensors")).unwrap();
    let present: HashSet<&str> = header.keys().map(String::as_str).collect();
    let expected = expected_tensors(&cfg, &present);
    let (needed, problems) = check_tensors(&cfg, &header);
    assert_eq!(needed, expected.len());
    assert!(problems.is_empty(), "{problems:?}");
    let names: HashSet<&str> = expected.iter().map(|e| e.name.as_str()).collect();
    assert_eq!(names.len(), expected.len(), "duplicate names in the expected list");
    let mut unused: Vec<&str> = present.difference(&names).copied().collect();
    unused.sort();
    println!("{} expected tensors; in the checkpoint but unused: {unused:?}", expected.len());
    assert_eq!(
        unused,
        vec![
            "model.backbone.conv_encoder.model.swin.layernorm.bias",
            "model.backbone.conv_encoder.model.swin.layernorm.weight"
        ]
    );

    let seen = std::sync::Arc::new(Mutex::new(Vec::new()));
    let rec = Recorder { present: header.keys().cloned().collect(), seen: seen.clone() };
    let vb = VarBuilder::from_backend(Box::new(rec), DType::F32, Device::Cpu);
    GroundingDino::new(vb, cfg.clone(), ImageProcessorConfig::default(), None, GemmPrecision::F32).expect("build");
    let mut got: Vec<(String, Vec<usize>)> = seen.lock().unwrap().clone();
    got.sort();
    got.dedup();
    let mut want: Vec<(String, Vec<usize>)> = expected.iter().map(|e| (e.name.clone(), e.shape.clone())).collect();
    want.sort();
    assert_eq!(got, want);
}
