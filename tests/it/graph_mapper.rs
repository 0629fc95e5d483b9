//! Parity of the mapper with the published mapper: replay the published run's vectors
//! (ground-truth boxes) frame by frame and compare the exported `results.json`.

use crate::common;

use std::collections::HashMap;
use std::fs;
use std::path::Path;

use msg_server::eval::dataset::{GtVideo, PUBLISHED_IMAGE_SIZE};
use msg_server::eval::metrics::{evaluate_video, Prediction};
use msg_server::graph::scene_graph::{pairs_txt, results_json};
use msg_server::graph::{DetectionInput, FrameInput, Mapper, MapperConfig, ResultsJson};

/// Minimal safetensors reader: 8-byte LE header length, JSON header, raw little-endian data.
struct SafeTensors {
    header: serde_json::Value,
    data: Vec<u8>,
}

impl SafeTensors {
    fn read(path: &Path) -> Self {
        let bytes = fs::read(path).unwrap();
        let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
        let header = serde_json::from_slice(&bytes[8..8 + n]).unwrap();
        Self { header, data: bytes[8 + n..].to_vec() }
    }

    fn raw(&self, name: &str, dtype: &str) -> (Vec<usize>, &[u8]) {
        let t = &self.header[name];
        assert_eq!(t["dtype"], dtype, "{name}");
        let shape = t["shape"].as_array().unwrap().iter().map(|d| d.as_u64().unwrap() as usize).collect();
        let off = &t["data_offsets"];
        let (a, b) = (off[0].as_u64().unwrap() as usize, off[1].as_u64().unwrap() as usize);
        (shape, &self.data[a..b])
    }

    fn f32(&self, name: &str) -> (Vec<usize>, Vec<f32>) {
        let (shape, raw) = self.raw(name, "F32");
        (shape, raw.chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().unwrap())).collect())
    }

    fn i64(&self, name: &str) -> Vec<i64> {
        let (_, raw) = self.raw(name, "I64");
        raw.chunks_exact(8).map(|c| i64::from_le_bytes(c.try_into().unwrap())).collect()
    }
}

struct Reference {
    video: String,
    config: MapperConfig,
    frames: Vec<FrameInput>,
    results: ResultsJson,
    metrics: serde_json::Value,
}

/// The published run's inputs as mapper frames, checking the GT boxes on the way.
fn load_reference(shared: &Path, kind: &str, video: &str) -> Reference {
    let dir = shared.join("fixtures").join(kind).join(video).join("expected");
    let run: serde_json::Value = serde_json::from_str(&fs::read_to_string(dir.join("run.json")).unwrap()).unwrap();
    let config = MapperConfig {
        pp_threshold: run["pp_threshold"].as_f64().unwrap() as f32,
        object_threshold: run["object_threshold"].as_f64().unwrap() as f32,
    };
    let gt = GtVideo::load(shared.join("data/arkitscenes-minival").join(video)).unwrap();
    let run_frames: Vec<&str> = run["frames"].as_array().unwrap().iter().map(|f| f.as_str().unwrap()).collect();
    assert_eq!(gt.frames, run_frames, "published frame order is sampled_frames sorted as strings");

    let st = SafeTensors::read(&dir.join("aomsg.safetensors"));
    let (pshape, places) = st.f32("place_embeddings");
    let (oshape, objects) = st.f32("object_embeddings");
    let (_, boxes) = st.f32("boxes_224");
    let offsets = st.i64("object_offsets");
    let (n, dp, dobj) = (pshape[0], pshape[1], oshape[1]);
    assert_eq!(n, gt.num_frames());
    assert_eq!(offsets.len(), n + 1);

    let frames = gt
        .frames
        .iter()
        .enumerate()
        .map(|(i, frame_id)| {
            let dets = gt.gt_detections(frame_id, PUBLISHED_IMAGE_SIZE).unwrap();
            let (a, b) = (offsets[i] as usize, offsets[i + 1] as usize);
            assert_eq!(dets.len(), b - a, "frame {frame_id}: GT boxes in the annotation dict");
            let detections = dets
                .iter()
                .zip(a..b)
                .map(|(d, row)| {
                    let bbox: [f32; 4] = boxes[row * 4..row * 4 + 4].try_into().unwrap();
                    assert_eq!(d.bbox_224, bbox, "frame {frame_id}: 224-space box of {}", d.uid);
                    DetectionInput {
                        bbox,
                        vector: objects[row * dobj..(row + 1) * dobj].to_vec(),
                        label: Some(d.label),
                        score: Some(1.0),
                        uniq: Some(d.uniq.clone()),
                    }
                })
                .collect();
            FrameInput {
                frame_id: frame_id.clone(),
                place: places[i * dp..(i + 1) * dp].to_vec(),
                detections,
                image_size: PUBLISHED_IMAGE_SIZE,
            }
        })
        .collect();

    let text = fs::read_to_string(dir.join("results.json")).unwrap();
    let results: ResultsJson = serde_json::from_str(&text).unwrap();
    let full: serde_json::Value = serde_json::from_str(&text).unwrap();
    Reference { video: video.to_string(), config, frames, results, metrics: full["eval_metrics"].clone() }
}

fn run_mapper(reference: &Reference) -> Mapper {
    let mut mapper = Mapper::new(reference.config);
    for frame in &reference.frames {
        let delta = mapper.update(frame.clone()).unwrap();
        assert_eq!(delta.assignments.len(), frame.detections.len());
    }
    mapper
}

fn assert_same_graph(ours: &ResultsJson, reference: &Reference, what: &str) {
    let want = &reference.results;
    assert_eq!(ours.video_id, want.video_id);
    // The object graph must match exactly: ids, boxes, labels, scores, uniq, key order.
    assert_eq!(ours.detections.len(), want.detections.len(), "{what}");
    for ((f1, d1), (f2, d2)) in ours.detections.iter().zip(want.detections.iter()) {
        assert_eq!(f1, f2, "{what}: frame order");
        assert_eq!(d1, d2, "{what}: detections of frame {f1}");
    }

    let threshold = f64::from(reference.config.pp_threshold);
    let (sim, want_sim) = (ours.pp_sim.as_ref().unwrap(), want.pp_sim.as_ref().unwrap());
    let mut near_threshold = 0;
    for i in 0..want.pp.len() {
        for j in 0..want.pp.len() {
            let (s, w) = (sim[i][j], want_sim[i][j]);
            assert!((s - w).abs() <= 1e-5, "{what}: pp-sim[{i}][{j}] = {s}, reference {w}");
            if (w - threshold).abs() <= 1e-5 {
                near_threshold += 1;
            } else {
                assert_eq!(ours.pp[i][j], want.pp[i][j], "{what}: p-p[{i}][{j}] (sim {w})");
            }
        }
    }
    // Only a handful of pairs may sit on the threshold, or the p-p check would be vacuous.
    let pairs = want.pp.len() * want.pp.len();
    assert!(near_threshold * 1000 <= pairs, "{what}: {near_threshold} of {pairs} pairs within 1e-5 of the threshold");
}

fn check_parity(kind: &str, video: &str) {
    let shared = require_shared!();
    let reference = load_reference(&shared, kind, video);
    let mapper = run_mapper(&reference);
    let ours = results_json(&mapper, &reference.video, true);
    assert_same_graph(&ours, &reference, &format!("{kind}/{video}"));

    // Metrics of our own graph agree with the published run (README: within 1e-3).
    let gt = GtVideo::load(shared.join("data/arkitscenes-minival").join(video)).unwrap();
    let got = evaluate_video(&gt, &Prediction::from_results(&ours, "ours")).unwrap();
    for (key, value) in [("pp_iou", got.pp_iou), ("po_iou", got.po_iou), ("graph_iou", got.graph_iou)] {
        let want = reference.metrics[key].as_f64().unwrap();
        assert!((value - want).abs() <= 1e-3, "{kind}/{video}: {key} {value} vs {want}");
    }
    assert_eq!(Some(got.num_pred_obj as u64), reference.metrics["num_pred_obj"].as_u64());
}

#[test]
fn mapper_reproduces_published_graph_41069025() {
    check_parity("reference", "41069025");
}

#[test]
fn mapper_reproduces_published_graph_41069021() {
    check_parity("reference", "41069021");
}

#[test]
fn mapper_reproduces_published_direct_baseline_graph() {
    check_parity("reference-direct", "41069025");
}

#[test]
fn persisted_session_continues_exactly() {
    let shared = require_shared!();
    let reference = load_reference(&shared, "reference", "41069025");
    let full = run_mapper(&reference);

    let half = reference.frames.len() / 2;
    let mut first = Mapper::new(reference.config);
    for frame in &reference.frames[..half] {
        first.update(frame.clone()).unwrap();
    }
    let saved = serde_json::to_vec(&first).unwrap();
    let mut resumed: Mapper = serde_json::from_slice(&saved).unwrap();
    for frame in &reference.frames[half..] {
        resumed.update(frame.clone()).unwrap();
    }
    assert_eq!(results_json(&resumed, "v", true), results_json(&full, "v", true));
    assert!(resumed.update(reference.frames[0].clone()).is_err(), "frame ids stay unique after a reload");

    // pairs.txt lists each place-place edge once, earlier frame first, with image names.
    let names: HashMap<String, String> = reference
        .frames
        .iter()
        .map(|f| (f.frame_id.clone(), format!("{}_{}.png", reference.video, f.frame_id)))
        .collect();
    let pairs = pairs_txt(&full, &names);
    let edges: usize = full.places().iter().map(|p| p.edges.len()).sum();
    assert_eq!(pairs.lines().count() * 2, edges);
    for line in pairs.lines() {
        let (a, b) = line.split_once(' ').unwrap();
        assert!(a < b && a.ends_with(".png") && b.starts_with(&reference.video), "{line}");
    }
}
