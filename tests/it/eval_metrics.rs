//! The evaluator against the published evaluator's outputs, and the dataset reader against
//! the real MSG-format data.

use crate::common;

use std::collections::BTreeMap;
use std::fs;
use std::path::{Path, PathBuf};

use msg_server::eval::dataset::{self, nearest_pose, rotation_distance, GtVideo, PUBLISHED_IMAGE_SIZE};
use msg_server::eval::metrics::{evaluate, evaluate_video, Prediction, VideoMetrics};

fn data_root(shared: &Path) -> PathBuf {
    shared.join("data/arkitscenes-minival")
}

fn read_json(path: &Path) -> serde_json::Value {
    serde_json::from_str(&fs::read_to_string(path).unwrap()).unwrap()
}

fn sorted_dirs(dir: &Path) -> Vec<PathBuf> {
    let mut dirs: Vec<PathBuf> = fs::read_dir(dir).unwrap().map(|e| e.unwrap().path()).filter(|p| p.is_dir()).collect();
    dirs.sort();
    dirs
}

/// Floats to 1e-9, counts exactly, every published key present.
fn assert_matches_published(got: &VideoMetrics, expected: &serde_json::Value, what: &str) {
    for (key, value) in [("pp_iou", got.pp_iou), ("po_iou", got.po_iou), ("graph_iou", got.graph_iou)] {
        let want = expected[key].as_f64().unwrap_or_else(|| panic!("{what}: expected.{key} missing"));
        assert!((value - want).abs() <= 1e-9, "{what}: {key} = {value}, published {want}");
    }
    for (key, value) in [
        ("num_pred_obj", got.num_pred_obj),
        ("num_unmatched_pred_obj", got.num_unmatched_pred_obj),
        ("num_gt_obj", got.num_gt_obj),
    ] {
        assert_eq!(Some(value as u64), expected[key].as_u64(), "{what}: {key}");
    }
}

#[test]
fn metric_fixtures_reproduce_published_evaluator() {
    let shared = require_shared!();
    let mut checked = 0;
    for video_dir in sorted_dirs(&shared.join("fixtures/metrics")) {
        let video = video_dir.file_name().unwrap().to_string_lossy().into_owned();
        let gt = GtVideo::load(data_root(&shared).join(&video)).unwrap();
        for case in ["perfect", "damaged", "merged", "empty"] {
            let path = video_dir.join(format!("{case}.json"));
            let fixture = read_json(&path);
            let text = serde_json::to_string(&fixture["prediction"]).unwrap();
            let pred = Prediction::from_json_str(&text, &path.display().to_string()).unwrap();
            let got = evaluate_video(&gt, &pred).unwrap();
            assert_matches_published(&got, &fixture["expected"], &format!("{video}/{case}"));
            checked += 1;
        }
    }
    assert_eq!(checked, 8, "expected 2 videos x 4 cases");
}

#[test]
fn reference_results_reproduce_their_eval_metrics() {
    let shared = require_shared!();
    let mut expected_by_video = BTreeMap::new();
    let mut inputs = Vec::new();
    for kind in ["reference", "reference-direct"] {
        for dir in sorted_dirs(&shared.join("fixtures").join(kind)) {
            let path = dir.join("expected/results.json");
            let results = read_json(&path);
            let video = results["video_id"].as_str().unwrap().to_string();
            let gt = GtVideo::load(data_root(&shared).join(&video)).unwrap();
            let pred = Prediction::load(&path).unwrap();
            let got = evaluate_video(&gt, &pred).unwrap();
            assert_matches_published(&got, &results["eval_metrics"], &format!("{kind}/{video}"));
            // Recall@1 is defined whenever pp-sim is present.
            let recall = got.recall_at_1.expect("reference results carry pp-sim");
            assert!((0.0..=1.0).contains(&recall));
            if kind == "reference" {
                expected_by_video.insert(video, results["eval_metrics"].clone());
                inputs.push((gt, pred));
            }
        }
    }
    assert_eq!(inputs.len(), 2);

    // The mean over videos is the plain average of the per-video values.
    let report = evaluate(inputs.iter().map(|(g, p)| (g, p))).unwrap();
    let want: f64 = expected_by_video.values().map(|m| m["pp_iou"].as_f64().unwrap()).sum::<f64>() / 2.0;
    assert!((report.mean.pp_iou - want).abs() < 1e-12);
    assert_eq!(report.mean.num_videos, 2);
    let json = serde_json::to_value(&report).unwrap();
    assert!(json["videos"]["41069025"]["graph_iou"].is_f64());
    assert!(json["mean"]["recall_at_1"].is_f64());
}

#[test]
fn dataset_root_lists_every_video_in_order() {
    let shared = require_shared!();
    let videos = dataset::load_dataset(data_root(&shared)).unwrap();
    let ids: Vec<&str> = videos.iter().map(|v| v.video_id.as_str()).collect();
    assert_eq!(ids, ["41069021", "41069025", "41069048", "41069050", "41069051", "41125696", "41125700"]);
    for v in &videos {
        let mut sorted = v.sampled_frames.clone();
        sorted.sort();
        assert_eq!(v.frames, sorted);
        assert_eq!(v.pp.len(), v.num_frames());
        // The rebuilt GT p-o equals the stored one on the released data.
        let stored = v.stored_po.as_ref().unwrap();
        let rebuilt = v.po_matrix();
        assert!(
            stored.iter().zip(&rebuilt).all(|(s, r)| s.iter().zip(r).all(|(&a, &b)| a == i64::from(b))),
            "{}",
            v.video_id
        );
    }
    let v = &videos[1];
    assert_eq!(v.num_frames(), 335);
    assert_eq!(v.num_objects(), 20);
    assert!(v.frame_path(&v.frames[0]).is_file());
    let first = v.gt_detections("589.877", PUBLISHED_IMAGE_SIZE).unwrap();
    assert_eq!(first.len(), 1);
    assert_eq!(first[0].uniq, "cabinet:0");
    assert_eq!(first[0].label, 3);
}

#[test]
fn poses_reproduce_the_ground_truth_place_graph() {
    let shared = require_shared!();
    let v = GtVideo::load(data_root(&shared).join("41069025")).unwrap();
    let poses = v.trajectory().unwrap();
    let cams: Vec<_> =
        v.sampled_frames.iter().map(|f| nearest_pose(&poses, f.parse().unwrap()).unwrap().camera_to_world()).collect();
    let mut disagreements = 0;
    for (a, (ra, ca)) in cams.iter().enumerate() {
        for (b, (rb, cb)) in cams.iter().enumerate() {
            if a == b {
                continue;
            }
            let dist = (0..3).map(|i| (ca[i] - cb[i]).powi(2)).sum::<f64>().sqrt();
            let linked = dist < 1.0 && rotation_distance(ra, rb) < 1.0;
            if i64::from(linked) != v.pp[a][b] {
                disagreements += 1;
            }
        }
    }
    assert_eq!(disagreements, 0);
}

#[test]
fn dataset_errors_name_the_file() {
    let shared = require_shared!();
    let err = dataset::video_dirs(shared.join("fixtures/metrics/41069025")).unwrap_err();
    assert!(err.to_string().contains("no video folder"), "{err}");
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("123");
    fs::create_dir(&dir).unwrap();
    let text = fs::read_to_string(data_root(&shared).join("41069025").join(dataset::GT_FILE)).unwrap();
    let mut gt: serde_json::Value = serde_json::from_str(&text).unwrap();
    gt["p-p"] = serde_json::json!([[0], [0], [0]]);
    fs::write(dir.join(dataset::GT_FILE), gt.to_string()).unwrap();
    let err = GtVideo::load(&dir).unwrap_err().to_string();
    assert!(err.ends_with(r#"refine_topo_gt.json: field "p-p": expected 335 rows, got 3"#), "{err}");
}
