//! `msg-server infer`, `embed` and `eval` end to end on the fixture videos (needs ../shared):
//! the published graph, vectors and metrics come out of the binary.

use crate::common;

use msg_server::eval::dataset::GtVideo;
use msg_server::eval::metrics::{evaluate_video, Prediction};
use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::Command;

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_msg-server"))
}

fn read_json(p: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))).unwrap()
}

/// A dataset folder holding just `video` (linked from ../shared).
fn one_video_dataset(shared: &Path, video: &str) -> tempfile::TempDir {
    let d = tempfile::tempdir().unwrap();
    std::os::unix::fs::symlink(shared.join("data/arkitscenes-minival").join(video), d.path().join(video)).unwrap();
    d
}

fn run_infer(shared: &Path, kind: &str, video: &str, mode: &str) -> (PathBuf, tempfile::TempDir, Value) {
    let fx = shared.join("fixtures").join(kind).join(video);
    let run = read_json(&fx.join("expected/run.json"));
    let dataset = one_video_dataset(shared, video);
    let out = tempfile::tempdir().unwrap();
    let mut cmd = bin();
    cmd.args(["infer", "--mode", mode, "--dataset"]).arg(dataset.path()).arg("--dinov2").arg(fx.join("dinov2-tiny"));
    if mode == "aomsg" {
        cmd.arg("--aomsg").arg(fx.join("aomsg-tiny/aomsg-tiny.pth"));
    }
    cmd.arg("--pp-threshold").arg(run["pp_threshold"].to_string());
    cmd.arg("--object-threshold").arg(run["object_threshold"].to_string());
    let status = cmd.arg("--out").arg(out.path()).status().unwrap();
    assert!(status.success(), "infer failed for {kind}/{video}");
    (fx, out, run)
}

fn check_graph(shared: &Path, fx: &Path, out: &Path, video: &str, run: &Value) {
    let ours = read_json(&out.join(video).join("results.json"));
    let reference = read_json(&fx.join("expected/results.json"));
    let differ = common::assert_published_graph(&ours, &reference, run["pp_threshold"].as_f64().unwrap());
    // Metrics of our own graph within 1e-3 of the published evaluator's.
    let gt = GtVideo::load(shared.join("data/arkitscenes-minival").join(video)).unwrap();
    let m = evaluate_video(&gt, &Prediction::load(&out.join(video).join("results.json")).unwrap()).unwrap();
    let e = &run["metrics"];
    for (name, got) in [("pp_iou", m.pp_iou), ("po_iou", m.po_iou), ("graph_iou", m.graph_iou)] {
        let want = e[name].as_f64().unwrap();
        assert!((got - want).abs() <= 1e-3, "{video} {name}: {got} vs {want}");
    }
    assert_eq!(m.num_pred_obj as u64, e["num_pred_obj"].as_u64().unwrap());
    eprintln!("{video}: graph identical ({differ} p-p entries at the threshold differ), metrics {m:?}");
}

#[test]
fn infer_reproduces_the_published_graph_on_both_videos() {
    let shared = require_shared!();
    for video in ["41069021", "41069025"] {
        let (fx, out, run) = run_infer(&shared, "reference", video, "aomsg");
        check_graph(&shared, &fx, out.path(), video, &run);
        // The embeddings file has the fixture layout and values.
        let ours = msg_server::model::weights::load_safetensors(
            &out.path().join(video).join("embeddings.safetensors"),
            &candle_core::Device::Cpu,
        )
        .unwrap();
        let reference = msg_server::model::weights::load_safetensors(
            &fx.join("expected/aomsg.safetensors"),
            &candle_core::Device::Cpu,
        )
        .unwrap();
        for name in ["place_embeddings", "object_embeddings", "object_offsets", "boxes_224"] {
            assert_eq!(ours[name].dims(), reference[name].dims(), "{name}");
        }
        let d =
            (&ours["object_embeddings"] - &reference["object_embeddings"]).unwrap().abs().unwrap().max_all().unwrap();
        assert!(d.to_scalar::<f32>().unwrap() <= 1e-3);
    }
}

#[test]
fn infer_direct_mode_reproduces_the_published_baseline() {
    let shared = require_shared!();
    let (fx, out, run) = run_infer(&shared, "reference-direct", "41069025", "direct");
    check_graph(&shared, &fx, out.path(), "41069025", &run);
}

#[test]
fn eval_prints_the_published_metrics_for_reference_predictions() {
    let shared = require_shared!();
    let preds = tempfile::tempdir().unwrap();
    for video in ["41069021", "41069025"] {
        std::fs::create_dir(preds.path().join(video)).unwrap();
        std::fs::copy(
            shared.join("fixtures/reference").join(video).join("expected/results.json"),
            preds.path().join(video).join("results.json"),
        )
        .unwrap();
    }
    let out = bin()
        .args(["eval", "--dataset"])
        .arg(shared.join("data/arkitscenes-minival"))
        .arg("--predictions")
        .arg(preds.path())
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let report: Value = serde_json::from_slice(&out.stdout).unwrap();
    for video in ["41069021", "41069025"] {
        let want =
            &read_json(&shared.join("fixtures/reference").join(video).join("expected/results.json"))["eval_metrics"];
        let got = &report["videos"][video];
        for k in ["pp_iou", "po_iou", "graph_iou"] {
            assert!((got[k].as_f64().unwrap() - want[k].as_f64().unwrap()).abs() <= 1e-9, "{video} {k}");
        }
        assert!(got["recall_at_1"].as_f64().is_some());
    }
    assert!(report["mean"]["pp_iou"].as_f64().is_some());
}

#[test]
fn embed_writes_the_fixture_layout() {
    let shared = require_shared!();
    let fx = shared.join("fixtures/reference/41069025");
    let data = shared.join("data/arkitscenes-minival/41069025");
    let out = tempfile::tempdir().unwrap();
    let file = out.path().join("e.safetensors");
    let status = bin()
        .args(["embed", "--dinov2"])
        .arg(fx.join("dinov2-tiny"))
        .arg("--aomsg")
        .arg(fx.join("aomsg-tiny/aomsg-tiny.safetensors"))
        .arg("--frames-dir")
        .arg(data.join("41069025_frames/lowres_wide"))
        .arg("--gt")
        .arg(data.join("refine_topo_gt.json"))
        .arg("--out")
        .arg(&file)
        .status()
        .unwrap();
    assert!(status.success());
    let ours = msg_server::model::weights::load_safetensors(&file, &candle_core::Device::Cpu).unwrap();
    let reference =
        msg_server::model::weights::load_safetensors(&fx.join("expected/aomsg.safetensors"), &candle_core::Device::Cpu)
            .unwrap();
    let offsets: Vec<i64> = ours["object_offsets"].to_vec1().unwrap();
    assert_eq!(offsets, reference["object_offsets"].to_vec1::<i64>().unwrap());
    let d = (&ours["place_embeddings"] - &reference["place_embeddings"]).unwrap().abs().unwrap().max_all().unwrap();
    assert!(d.to_scalar::<f32>().unwrap() <= 1e-3);
}
