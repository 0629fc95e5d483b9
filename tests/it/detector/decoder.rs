//! Query selection, decoder, heads and post-processing against the fixtures.

use super::common;

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Module, Tensor};
use candle_nn::VarBuilder;
use msg_server::model::detector::config::GroundingDinoConfig;
use msg_server::model::detector::decoder::{Decoder, DetectionHead, Memory};
use msg_server::model::detector::heads::{encoder_box_head, resolve_box_head_prefix, BoxHeads};
use msg_server::model::detector::postprocess::{detections, detections_with, PromptTokens, Thresholds};
use msg_server::model::detector::query_selection::{flatten_masks, valid_ratios, QuerySelection};
use msg_server::model::kernels::gemm::GemmPrecision;

const CASE: &str = "41069025_589.877";
const MAX_TOL: f32 = 1e-3;
const MEAN_TOL: f32 = 5e-5;

fn cfg() -> GroundingDinoConfig {
    GroundingDinoConfig::from_file(&common::model_dir().join("config.json")).expect("config")
}

fn weights_path() -> PathBuf {
    common::model_dir().join("model.safetensors")
}

fn vb_from(path: &Path) -> VarBuilder<'static> {
    // SAFETY: the fixture files are not modified while the test runs.
    unsafe { VarBuilder::from_mmaped_safetensors(&[path], DType::F32, &Device::Cpu).expect("weights") }
}

/// torch `interpolate(mode="nearest")` of a [B, H, W] u8 mask to (h, w): src = floor(dst * in / out).
fn nearest_mask(mask: &Tensor, h: usize, w: usize) -> Tensor {
    let (b, ih, iw) = mask.dims3().unwrap();
    let m: Vec<u8> = mask.flatten_all().unwrap().to_vec1().unwrap();
    let (sy, sx) = (ih as f32 / h as f32, iw as f32 / w as f32);
    let mut out = Vec::with_capacity(b * h * w);
    for bi in 0..b {
        for y in 0..h {
            let yy = ((y as f32 * sy).floor() as usize).min(ih - 1);
            for x in 0..w {
                let xx = ((x as f32 * sx).floor() as usize).min(iw - 1);
                out.push(m[(bi * ih + yy) * iw + xx]);
            }
        }
    }
    Tensor::from_vec(out, (b, h, w), &Device::Cpu).unwrap()
}

/// Spatial shapes and per-level masks of the first case, as the reference derives them.
fn levels(exp: &HashMap<String, Tensor>) -> (Vec<(usize, usize)>, Vec<Tensor>) {
    let shapes: Vec<(usize, usize)> = (0..4)
        .map(|l| {
            let (_, _, h, w) = exp[&format!("input_proj_level{l}")].dims4().unwrap();
            (h, w)
        })
        .collect();
    let mut masks: Vec<Tensor> = (2..5).map(|s| exp[&format!("backbone_mask{s}")].clone()).collect();
    masks.push(nearest_mask(&exp["pixel_mask"], shapes[3].0, shapes[3].1));
    for (m, &(h, w)) in masks.iter().zip(&shapes) {
        assert_eq!(m.dims()[1..], [h, w]);
    }
    (shapes, masks)
}

fn assert_close(name: &str, got: &Tensor, want: &Tensor) {
    let (max, mean) = common::errors(got, want);
    println!("{name}: max {max:.3e} mean {mean:.3e}");
    assert!(max <= MAX_TOL && mean <= MEAN_TOL, "{name}: max {max} mean {mean}");
}

#[test]
fn query_selection_matches_fixture() -> anyhow::Result<()> {
    if crate::common::shared_dir().is_none() {
        return Ok(());
    }
    let cfg = cfg();
    let exp = common::expected(CASE);
    let (shapes, masks) = levels(&exp);
    let qs = QuerySelection::new(vb_from(&weights_path()), &cfg, GemmPrecision::F32)?;
    let mask_flatten = flatten_masks(&masks)?;
    let out = qs.forward(
        &exp["encoder_last_hidden_state_vision"],
        &mask_flatten,
        &shapes,
        &exp["encoder_last_hidden_state_text"],
        &exp["attention_mask"],
    )?;
    let got: Vec<u32> = out.topk_proposals.flatten_all()?.to_vec1()?;
    let want: Vec<i64> = exp["topk_proposals"].flatten_all()?.to_vec1()?;
    let want: Vec<u32> = want.iter().map(|&i| i as u32).collect();
    let scores: Vec<f32> = out.proposal_scores.flatten_all()?.to_vec1()?;
    let moved = check_topk_order(&got, &want, &scores);
    println!("topk_proposals: same set; {} of {} ranks differ (near-ties)", moved.len(), want.len());
    // Reference boxes compared per proposal, in the reference's order.
    let rank_of: HashMap<u32, u32> = got.iter().enumerate().map(|(r, &p)| (p, r as u32)).collect();
    let perm: Vec<u32> = want.iter().map(|p| rank_of[p]).collect();
    let perm = Tensor::from_vec(perm, want.len(), &Device::Cpu)?;
    let aligned = out.reference_points.squeeze(0)?.index_select(&perm, 0)?.unsqueeze(0)?;
    assert_close("init_reference_points", &aligned, &exp["init_reference_points"]);
    Ok(())
}

/// The same proposal set, and the same order except between proposals whose scores (ours) are
/// within `NEAR_TIE` of each other: the reference's own f32 rounding decides those (e.g. the
/// fixture case ranks 16192 before 13155, whose logits are 18.4807375 vs 18.4807313 in f64).
/// Returns the ranks that differ.
fn check_topk_order(got: &[u32], want: &[u32], scores: &[f32]) -> Vec<usize> {
    const NEAR_TIE: f32 = 2e-5;
    let mut gs = got.to_vec();
    let mut ws = want.to_vec();
    gs.sort_unstable();
    ws.sort_unstable();
    assert_eq!(gs, ws, "selected proposal set differs");
    let moved: Vec<usize> = (0..want.len()).filter(|&r| got[r] != want[r]).collect();
    for &r in &moved {
        let (a, b) = (scores[got[r] as usize], scores[want[r] as usize]);
        assert!((a - b).abs() <= NEAR_TIE, "rank {r}: {} ({a}) vs reference {} ({b})", got[r], want[r]);
    }
    moved
}

#[test]
fn valid_ratios_all_real_and_padded() -> anyhow::Result<()> {
    if crate::common::shared_dir().is_none() {
        return Ok(());
    }
    // 2 images, 4x6 maps; the second real on 3 rows x 4 columns.
    let mut m = vec![1u8; 2 * 4 * 6];
    for y in 0..4 {
        for x in 0..6 {
            if y >= 3 || x >= 4 {
                m[24 + y * 6 + x] = 0;
            }
        }
    }
    let m = Tensor::from_vec(m, (2, 4, 6), &Device::Cpu)?;
    let vr: Vec<Vec<Vec<f32>>> = valid_ratios(&[m])?.to_vec3()?;
    assert_eq!(vr[0][0], vec![1.0, 1.0]);
    assert_eq!(vr[1][0], vec![4.0 / 6.0, 0.75]);
    Ok(())
}

#[test]
fn proposals_invalid_cells_are_inf() -> anyhow::Result<()> {
    if crate::common::shared_dir().is_none() {
        return Ok(());
    }
    let mask = Tensor::from_vec(vec![1u8, 1, 1, 0], (1, 4), &Device::Cpu)?;
    let (props, keep) = msg_server::model::detector::query_selection::encoder_output_proposals(&mask, &[(2, 2)])?;
    let props: Vec<Vec<f32>> = props.squeeze(0)?.to_vec2()?;
    let keep: Vec<u8> = keep.flatten_all()?.to_vec1()?;
    // valid extent 2x2 measured on the first row/column: centres 0.25 / 0.75, wh 0.05.
    let l = |p: f32| (p / (1.0 - p)).ln();
    assert_eq!(props[0], vec![l(0.25), l(0.25), l(0.05), l(0.05)]);
    assert!(props[3].iter().all(|v| v.is_infinite() && *v > 0.0));
    assert_eq!(keep, vec![1, 1, 1, 0]);
    Ok(())
}

fn memory_inputs(exp: &HashMap<String, Tensor>) -> (Vec<(usize, usize)>, Tensor, Tensor) {
    let (shapes, masks) = levels(exp);
    (shapes, flatten_masks(&masks).unwrap(), valid_ratios(&masks).unwrap())
}

#[test]
fn decoder_matches_fixture() -> anyhow::Result<()> {
    if crate::common::shared_dir().is_none() {
        return Ok(());
    }
    let cfg = cfg();
    let exp = common::expected(CASE);
    let (shapes, mask_flatten, vr) = memory_inputs(&exp);
    let vb = vb_from(&weights_path());
    let decoder = Decoder::new(vb.clone(), &cfg, GemmPrecision::F32)?;
    let target =
        vb.pp("model.query_position_embeddings").get((cfg.num_queries, cfg.d_model), "weight")?.unsqueeze(0)?;
    let mem = Memory {
        vision: &exp["encoder_last_hidden_state_vision"],
        vision_mask: &mask_flatten,
        spatial_shapes: &shapes,
        valid_ratios: &vr,
        text: &exp["encoder_last_hidden_state_text"],
        text_mask: &exp["attention_mask"],
    };
    // Decoder alone, from the fixture's own reference boxes.
    let init = &exp["init_reference_points"];
    let t0 = std::time::Instant::now();
    let out = decoder.forward(&target, init, &mem)?;
    let (logits, boxes) = decoder.predict(&out, init, mem.text, mem.text_mask)?;
    println!("decoder + heads: {:?}", t0.elapsed());
    assert_close("last_hidden_state", &out.last_hidden_state, &exp["last_hidden_state"]);
    assert_close(
        "intermediate_reference_points",
        &out.intermediate_reference_points,
        &exp["intermediate_reference_points"],
    );
    assert_close("logits", &logits, &exp["logits"]);
    assert_close("pred_boxes", &boxes, &exp["pred_boxes"]);

    // Query selection + decoder + heads end to end from the encoder outputs. Queries whose rank
    // is decided by a near-tie (see check_topk_order) are left out of the comparison.
    let head = DetectionHead::new(vb, &cfg, GemmPrecision::F32)?;
    let t0 = std::time::Instant::now();
    let full = head.forward(&mem)?;
    println!("query selection + decoder + heads: {:?}", t0.elapsed());
    let got: Vec<u32> = full.topk_proposals.flatten_all()?.to_vec1()?;
    let want: Vec<i64> = exp["topk_proposals"].flatten_all()?.to_vec1()?;
    let want: Vec<u32> = want.iter().map(|&i| i as u32).collect();
    let scores: Vec<f32> = head
        .query_selection
        .forward(mem.vision, mem.vision_mask, mem.spatial_shapes, mem.text, mem.text_mask)?
        .proposal_scores
        .flatten_all()?
        .to_vec1()?;
    let moved = check_topk_order(&got, &want, &scores);
    println!("full pipeline: ranks {moved:?} swapped by near-ties");
    // As is: the swapped pair's content queries (by rank) meet the other pair's boxes, and
    // self-attention spreads that to every query, so only a loose bound holds here.
    for (name, g, w) in [
        ("last_hidden_state", &full.last_hidden_state, &exp["last_hidden_state"]),
        ("intermediate_reference_points", &full.intermediate_reference_points, &exp["intermediate_reference_points"]),
        ("logits", &full.logits, &exp["logits"]),
        ("pred_boxes", &full.pred_boxes, &exp["pred_boxes"]),
    ] {
        let keep: Vec<u32> = (0..want.len() as u32).filter(|r| !moved.contains(&(*r as usize))).collect();
        let keep = Tensor::from_vec(keep, want.len() - moved.len(), &Device::Cpu)?;
        let dim = if name == "intermediate_reference_points" { 2 } else { 1 };
        let (max, mean) = common::errors(&g.index_select(&keep, dim)?, &w.index_select(&keep, dim)?);
        println!("full (own order, swapped queries left out): {name}: max {max:.3e} mean {mean:.3e}");
        assert!(max <= 2e-2 && mean <= 1e-3, "{name}: max {max} mean {mean}");
    }
    // In the reference's order (our boxes, permuted by proposal index) the pipeline meets the
    // fixture's tolerances.
    let rank_of: HashMap<u32, u32> = got.iter().enumerate().map(|(r, &p)| (p, r as u32)).collect();
    let perm = Tensor::from_vec(want.iter().map(|p| rank_of[p]).collect::<Vec<u32>>(), want.len(), &Device::Cpu)?;
    let aligned = full.init_reference_points.index_select(&perm, 1)?;
    assert_close("full (reference order): init_reference_points", &aligned, init);
    let out = decoder.forward(&target, &aligned, &mem)?;
    let (logits, boxes) = decoder.predict(&out, &aligned, mem.text, mem.text_mask)?;
    assert_close("full (reference order): last_hidden_state", &out.last_hidden_state, &exp["last_hidden_state"]);
    assert_close(
        "full (reference order): intermediate_reference_points",
        &out.intermediate_reference_points,
        &exp["intermediate_reference_points"],
    );
    assert_close("full (reference order): logits", &logits, &exp["logits"]);
    assert_close("full (reference order): pred_boxes", &boxes, &exp["pred_boxes"]);
    Ok(())
}

/// Rewrites the fixture checkpoint's box heads into another layout: `map` turns each
/// `bbox_embed.0.<rest>` into the names it should be stored under (possibly several, or none).
fn rewrite_box_heads(tag: &str, map: impl Fn(&str) -> Vec<String>) -> anyhow::Result<PathBuf> {
    let bytes = std::fs::read(weights_path())?;
    let st = safetensors::SafeTensors::deserialize(&bytes)?;
    let mut out: Vec<(String, safetensors::tensor::TensorView)> = Vec::new();
    for (name, view) in st.tensors() {
        if let Some(rest) = name.strip_prefix("bbox_embed.0.") {
            for new in map(rest) {
                out.push((new, view.clone()));
            }
        } else if name.starts_with("model.decoder.") || name.starts_with("model.encoder_output_bbox_embed.") {
            out.push((name, view));
        }
    }
    let path = std::env::temp_dir().join(format!("gdino-boxhead-{}-{tag}.safetensors", std::process::id()));
    safetensors::serialize_to_file(out, None, &path)?;
    Ok(path)
}

#[test]
fn box_head_forms_load_identically() -> anyhow::Result<()> {
    if crate::common::shared_dir().is_none() {
        return Ok(());
    }
    let cfg = cfg();
    let reference = BoxHeads::new(vb_from(&weights_path()), &cfg, GemmPrecision::F32)?;
    let x = Tensor::randn(0f32, 1.0, (2, 7, cfg.d_model), &Device::Cpu)?;
    let want: Vec<Tensor> = (0..cfg.decoder_layers).map(|i| reference.layer(i).unwrap().forward(&x).unwrap()).collect();
    let n = cfg.decoder_layers;
    type Form = (&'static str, Box<dyn Fn(&str) -> Vec<String>>);
    let forms: Vec<Form> = vec![
        ("per-layer", Box::new(move |r| (0..n).map(|i| format!("bbox_embed.{i}.{r}")).collect())),
        ("decoder-alias", Box::new(move |r| (0..n).map(|i| format!("model.decoder.bbox_embed.{i}.{r}")).collect())),
        (
            "both",
            Box::new(move |r| {
                (0..n)
                    .flat_map(|i| [format!("bbox_embed.{i}.{r}"), format!("model.decoder.bbox_embed.{i}.{r}")])
                    .collect()
            }),
        ),
        ("decoder-alias-once", Box::new(|r| vec![format!("model.decoder.bbox_embed.0.{r}")])),
    ];
    for (tag, map) in forms {
        let path = rewrite_box_heads(tag, map)?;
        let vb = vb_from(&path);
        let heads = BoxHeads::new(vb.clone(), &cfg, GemmPrecision::F32)?;
        for (i, w) in want.iter().enumerate() {
            let (max, _) = common::errors(&heads.layer(i)?.forward(&x)?, w);
            assert_eq!(max, 0.0, "{tag}: layer {i}");
        }
        // Whole decoder loads from every form too.
        Decoder::new(vb, &cfg, GemmPrecision::F32)?;
        println!("box head form {tag}: ok ({})", resolve_box_head_prefix(&vb_from(&path), 1, true)?);
        std::fs::remove_file(&path)?;
    }
    // No box head at all: a clear error, not a panic.
    let path = rewrite_box_heads("none", |_| vec![])?;
    assert!(BoxHeads::new(vb_from(&path), &cfg, GemmPrecision::F32).is_err());
    // Untied heads must not borrow layer 0's.
    let mut untied = cfg.clone();
    untied.decoder_bbox_embed_share = false;
    let once = rewrite_box_heads("once", |r| vec![format!("bbox_embed.0.{r}")])?;
    assert!(BoxHeads::new(vb_from(&once), &untied, GemmPrecision::F32).is_err());
    // Encoder head: its own tensors, or (when tied) the decoder's.
    let enc = encoder_box_head(vb_from(&weights_path()), &cfg, GemmPrecision::F32)?;
    let own = vb_from(&weights_path()).pp("model.encoder_output_bbox_embed");
    assert!(own.contains_tensor("layers.2.bias"));
    let _ = enc.forward(&x)?;
    let mut tied = cfg.clone();
    tied.two_stage_bbox_embed_share = true;
    let no_enc = {
        let bytes = std::fs::read(&once)?;
        let st = safetensors::SafeTensors::deserialize(&bytes)?;
        let keep: Vec<_> = st.tensors().into_iter().filter(|(n, _)| !n.starts_with("model.encoder_output")).collect();
        let p = std::env::temp_dir().join(format!("gdino-boxhead-{}-noenc.safetensors", std::process::id()));
        safetensors::serialize_to_file(keep, None, &p)?;
        p
    };
    let enc_tied = encoder_box_head(vb_from(&no_enc), &tied, GemmPrecision::F32)?;
    let (max, _) = common::errors(&enc_tied.forward(&x)?, &want[0]);
    assert_eq!(max, 0.0);
    assert!(encoder_box_head(vb_from(&no_enc), &cfg, GemmPrecision::F32).is_err());
    for p in [path, once, no_enc] {
        std::fs::remove_file(p)?;
    }
    Ok(())
}

#[derive(serde::Deserialize)]
struct RefDet {
    bbox: [f32; 4],
    score: f32,
    label: String,
    label_id: usize,
    text: String,
    label_margin: f32,
}

#[derive(serde::Deserialize)]
struct RefFrame {
    case: String,
    batch_index: usize,
    width: u32,
    height: u32,
    detections: Vec<RefDet>,
}

#[derive(serde::Deserialize)]
struct RefDetections {
    phrases: Vec<String>,
    box_threshold: f32,
    text_threshold: f32,
    frames: HashMap<String, RefFrame>,
}

fn clip(b: [f32; 4], w: f32, h: f32) -> Option<[f32; 4]> {
    let c = [b[0].clamp(0.0, w), b[1].clamp(0.0, h), b[2].clamp(0.0, w), b[3].clamp(0.0, h)];
    (c[2] > c[0] && c[3] > c[1]).then_some(c)
}

#[test]
fn postprocess_matches_detections_json() -> anyhow::Result<()> {
    if crate::common::shared_dir().is_none() {
        return Ok(());
    }
    let text = std::fs::read_to_string(common::fixtures().join("expected/detections.json"))?;
    let refs: RefDetections = serde_json::from_str(&text)?;
    let run: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(common::fixtures().join("expected/run.json"))?)?;
    let th = Thresholds {
        box_threshold: run["box_threshold"].as_f64().expect("box_threshold") as f32,
        text_threshold: run["text_threshold"].as_f64().expect("text_threshold") as f32,
    };
    assert_eq!(th.box_threshold, refs.box_threshold);
    assert_eq!(th.text_threshold, refs.text_threshold);
    let tok =
        tokenizers::Tokenizer::from_file(common::model_dir().join("tokenizer.json")).map_err(anyhow::Error::msg)?;
    let mut cases: HashMap<String, HashMap<String, Tensor>> = HashMap::new();
    let (mut worst_score, mut worst_box, mut total) = (0f32, 0f32, 0usize);
    let mut frames: Vec<_> = refs.frames.iter().collect();
    frames.sort_by_key(|(k, _)| k.as_str());
    for (frame_id, f) in frames {
        let exp = cases.entry(f.case.clone()).or_insert_with(|| common::expected(&f.case));
        let ids: Vec<i64> = exp["input_ids"].get(f.batch_index)?.to_vec1()?;
        let mask: Vec<i64> = exp["attention_mask"].get(f.batch_index)?.to_vec1()?;
        let ids: Vec<u32> = ids.iter().zip(&mask).filter(|(_, &m)| m != 0).map(|(&i, _)| i as u32).collect();
        let token_text: Vec<String> =
            ids.iter().map(|&i| tok.id_to_token(i).unwrap_or_else(|| "[UNK]".to_string())).collect();
        let prompt = PromptTokens::from_ids(ids.clone(), token_text, refs.phrases.clone())?;
        let logits = exp["logits"].get(f.batch_index)?;
        let boxes = exp["pred_boxes"].get(f.batch_index)?;
        let got = detections(&logits, &boxes, &prompt, (f.width, f.height), th)?;
        // Same through the real tokenizer's decoder.
        let via_tok = detections_with(&logits, &boxes, &prompt, (f.width, f.height), th, |pos| {
            let sel: Vec<u32> = pos.iter().map(|&p| prompt.token_ids[p]).collect();
            tok.decode(&sel, false).map_err(|e| candle_core::Error::Msg(e.to_string()))
        })?;
        let want: Vec<(&RefDet, [f32; 4])> =
            f.detections.iter().filter_map(|d| clip(d.bbox, f.width as f32, f.height as f32).map(|c| (d, c))).collect();
        assert_eq!(got.len(), want.len(), "{frame_id}: detection count");
        for (i, (g, (r, rc))) in got.iter().zip(&want).enumerate() {
            let ds = (g.score - r.score).abs();
            assert!(ds <= 2e-4, "{frame_id}#{i}: score {} vs {}", g.score, r.score);
            let db = g.bbox.iter().zip(rc).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
            assert!(db <= 0.05, "{frame_id}#{i}: box {:?} vs {:?}", g.bbox, rc);
            if r.label_margin > 1e-4 {
                assert_eq!(g.label_id, r.label_id, "{frame_id}#{i}: label_id");
                assert_eq!(g.label, r.label, "{frame_id}#{i}: label");
            }
            assert_eq!(g.text, r.text, "{frame_id}#{i}: text");
            assert_eq!(via_tok[i].text, r.text, "{frame_id}#{i}: tokenizer-decoded text");
            worst_score = worst_score.max(ds);
            worst_box = worst_box.max(db);
        }
        total += got.len();
        println!(
            "{frame_id}: {} detections ({} reference, {} clipped away)",
            got.len(),
            f.detections.len(),
            f.detections.len() - want.len()
        );
    }
    println!("postprocess: {total} detections; max score err {worst_score:.2e}, max box err {worst_box:.2e} px");
    Ok(())
}

#[test]
fn contrastive_logits_mask_and_pad() -> anyhow::Result<()> {
    if crate::common::shared_dir().is_none() {
        return Ok(());
    }
    let h = Tensor::new(&[[[1f32, 2.0], [0.5, -1.0]]], &Device::Cpu)?; // [1, 2, 2]
    let t = Tensor::new(&[[[1f32, 0.0], [0.0, 1.0], [1.0, 1.0]]], &Device::Cpu)?; // [1, 3, 2]
    let m = Tensor::new(&[[1i64, 1, 0]], &Device::Cpu)?;
    let l: Vec<Vec<f32>> =
        msg_server::model::detector::heads::contrastive_logits(&h, &t, &m, 5)?.squeeze(0)?.to_vec2()?;
    let ninf = f32::NEG_INFINITY;
    assert_eq!(l[0], vec![1.0, 2.0, ninf, ninf, ninf]);
    assert_eq!(l[1], vec![0.5, -1.0, ninf, ninf, ninf]);
    Ok(())
}

#[test]
fn batch_of_two_matches_single() -> anyhow::Result<()> {
    if crate::common::shared_dir().is_none() {
        return Ok(());
    }
    let cfg = cfg();
    let exp = common::expected(CASE);
    let (shapes, mask_flatten, vr) = memory_inputs(&exp);
    let head = DetectionHead::new(vb_from(&weights_path()), &cfg, GemmPrecision::F32)?;
    let two = |t: &Tensor| Tensor::cat(&[t, t], 0).unwrap();
    let single = Memory {
        vision: &exp["encoder_last_hidden_state_vision"],
        vision_mask: &mask_flatten,
        spatial_shapes: &shapes,
        valid_ratios: &vr,
        text: &exp["encoder_last_hidden_state_text"],
        text_mask: &exp["attention_mask"],
    };
    let (v2, m2, r2, t2, tm2) = (
        two(single.vision),
        two(single.vision_mask),
        two(single.valid_ratios),
        two(single.text),
        two(single.text_mask),
    );
    let batch = Memory {
        vision: &v2,
        vision_mask: &m2,
        spatial_shapes: &shapes,
        valid_ratios: &r2,
        text: &t2,
        text_mask: &tm2,
    };
    let a = head.forward(&single)?;
    let b = head.forward(&batch)?;
    // Not bit-equal: a GEMM library may block a product of twice the rows differently
    // (oneDNN's sgemm does on AVX2), so sums round in another order; 1e-5 is f32 rounding
    // through six layers, well under the fixtures' tolerances, and far under any cross-talk
    // between the two images.
    for i in 0..2 {
        let (max, _) = common::errors(&b.logits.get(i)?, &a.logits.get(0)?);
        assert!(max < 1e-5, "logits row {i}: {max}");
        let (max, _) = common::errors(&b.pred_boxes.get(i)?, &a.pred_boxes.get(0)?);
        assert!(max < 1e-5, "boxes row {i}: {max}");
    }
    Ok(())
}
