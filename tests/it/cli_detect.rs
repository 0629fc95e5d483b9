//! `msg-server detect` and `msg-server infer --detector` on real frames with the fixture's
//! tiny GroundingDINO (needs `../shared`), and their bad-input errors: one line, exit 1.

use std::path::{Path, PathBuf};
use std::process::Command;

use serde_json::Value;

use crate::common;

fn run(args: &[&str]) -> (bool, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_msg-server"))
        .args(args)
        .env("HF_HUB_OFFLINE", "1")
        .env("RUST_LOG", "error")
        .output()
        .unwrap();
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).to_string(),
        String::from_utf8_lossy(&out.stderr).trim().to_string(),
    )
}

fn gdino(shared: &Path) -> PathBuf {
    shared.join("fixtures/grounding-dino/41069025")
}

fn frame(shared: &Path, id: &str) -> String {
    shared
        .join(format!("data/arkitscenes-minival/41069025/41069025_frames/lowres_wide/41069025_{id}.png"))
        .display()
        .to_string()
}

fn thresholds(shared: &Path) -> (String, String) {
    let run: Value =
        serde_json::from_str(&std::fs::read_to_string(gdino(shared).join("expected/run.json")).unwrap()).unwrap();
    (run["box_threshold"].to_string(), run["text_threshold"].to_string())
}

#[test]
fn detect_writes_the_reference_boxes_by_frame_id() {
    let shared = require_shared!();
    let (bt, tt) = thresholds(&shared);
    let model = gdino(&shared).join("gdino-tiny").display().to_string();
    let out = tempfile::tempdir().unwrap();
    let file = out.path().join("d.json");
    let image = frame(&shared, "689.353");
    let (ok, _, err) = run(&[
        "detect",
        "--detector",
        &model,
        "--images",
        &image,
        "--box-threshold",
        &bt,
        "--text-threshold",
        &tt,
        "--out",
        file.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    let got: Value = serde_json::from_str(&std::fs::read_to_string(&file).unwrap()).unwrap();
    assert_eq!(got["phrases"].as_array().unwrap().len(), 17);
    assert!(got["prompt"].as_str().unwrap().starts_with("cabinet . refrigerator"));
    let want: Value =
        serde_json::from_str(&std::fs::read_to_string(gdino(&shared).join("expected/detections.json")).unwrap())
            .unwrap();
    let (g, w) = (&got["frames"]["41069025_689.353"], &want["frames"]["41069025_689.353"]);
    assert_eq!((g["width"].clone(), g["height"].clone()), (w["width"].clone(), w["height"].clone()));
    let (gd, wd) = (g["detections"].as_array().unwrap(), w["detections"].as_array().unwrap());
    assert_eq!(gd.len(), wd.len(), "{g}");
    for (a, b) in gd.iter().zip(wd) {
        assert!((a["score"].as_f64().unwrap() - b["score"].as_f64().unwrap()).abs() < 1e-3, "{a} vs {b}");
        assert_eq!(a["label_id"], b["label_id"]);
        assert_eq!(a["text"], b["text"]);
        let size = [w["width"].as_f64().unwrap(), w["height"].as_f64().unwrap()];
        for (i, (x, y)) in a["bbox"].as_array().unwrap().iter().zip(b["bbox"].as_array().unwrap()).enumerate() {
            let (x, y) = (x.as_f64().unwrap(), y.as_f64().unwrap());
            // The reference's boxes are unclipped; ours are clipped to the frame. Its own
            // query order moves a box by a fraction of a pixel (near-tied proposals).
            assert!((x - y.clamp(0.0, size[i % 2])).abs() < 1.0, "{a} vs {b}");
        }
    }
    // The same frames as one padded batch of two still answer per frame.
    let second = frame(&shared, "589.877");
    let (ok, stdout, err) = run(&[
        "detect",
        "--detector",
        &model,
        "--images",
        &image,
        &second,
        "--batch",
        "2",
        "--box-threshold",
        &bt,
        "--text-threshold",
        &tt,
    ]);
    assert!(ok, "{err}");
    let batch: Value = serde_json::from_str(&stdout).unwrap();
    assert_eq!(batch["frames"].as_object().unwrap().len(), 2);
}

#[test]
fn detect_refuses_bad_prompts_thresholds_and_images_in_one_line() {
    let shared = require_shared!();
    let model = gdino(&shared).join("gdino-tiny").display().to_string();
    let image = frame(&shared, "689.353");
    let long = vec!["chair"; 300].join(" . ");
    let not_an_image = tempfile::NamedTempFile::new().unwrap();
    std::fs::write(not_an_image.path(), b"not a png").unwrap();
    for (args, says) in [
        (vec!["--prompt", " "], "empty prompt"),
        (vec!["--prompt", long.as_str()], "tokens"),
        (vec!["--box-threshold", "1.5"], "box_threshold"),
        (vec!["--text-threshold", "0"], "text_threshold"),
    ] {
        let mut all = vec!["detect", "--detector", &model, "--images", &image];
        all.extend(args);
        let (ok, _, err) = run(&all);
        assert!(!ok, "{all:?} succeeded");
        assert_eq!(err.lines().count(), 1, "{err}");
        assert!(err.starts_with("error:") && err.contains(says), "{err}");
    }
    let (ok, _, err) = run(&["detect", "--detector", &model, "--images", not_an_image.path().to_str().unwrap()]);
    assert!(!ok && err.lines().count() == 1 && err.contains("not a usable image"), "{err}");
    let (ok, _, err) = run(&["detect", "--detector", "/no/such/detector", "--images", &image]);
    assert!(!ok && err.lines().count() == 1 && err.contains("/no/such/detector"), "{err}");
}

#[test]
fn infer_with_the_detector_uses_its_boxes_and_writes_them() {
    let shared = require_shared!();
    let (bt, tt) = thresholds(&shared);
    let fx = shared.join("fixtures/reference/41069025");
    // Three frames of the video: a dataset folder holding only them.
    let data = shared.join("data/arkitscenes-minival/41069025");
    let gt: Value = serde_json::from_str(&std::fs::read_to_string(data.join("refine_topo_gt.json")).unwrap()).unwrap();
    let mut frames: Vec<String> =
        gt["sampled_frames"].as_array().unwrap().iter().map(|f| f.as_str().unwrap().to_string()).collect();
    frames.sort();
    let keep: Vec<String> = frames.into_iter().take(3).collect();
    let rows: Vec<usize> = gt["sampled_frames"]
        .as_array()
        .unwrap()
        .iter()
        .enumerate()
        .filter(|(_, f)| keep.iter().any(|k| k == f.as_str().unwrap()))
        .map(|(i, _)| i)
        .collect();
    let mut sub = gt.clone();
    sub["sampled_frames"] = rows.iter().map(|&i| gt["sampled_frames"][i].clone()).collect();
    sub["p-p"] = rows.iter().map(|&i| rows.iter().map(|&j| gt["p-p"][i][j].clone()).collect::<Value>()).collect();
    if gt.get("p-o").is_some() {
        sub["p-o"] = rows.iter().map(|&i| gt["p-o"][i].clone()).collect();
    }
    sub["annotations"] = gt["annotations"]
        .as_object()
        .unwrap()
        .iter()
        .filter(|(f, _)| keep.contains(f))
        .map(|(f, v)| (f.clone(), v.clone()))
        .collect();
    for key in ["noobj_frames", "allsmall_frames"] {
        if let Some(list) = gt.get(key).and_then(Value::as_array) {
            sub[key] = list.iter().filter(|f| keep.iter().any(|k| k == f.as_str().unwrap_or(""))).cloned().collect();
        }
    }
    let dataset = tempfile::tempdir().unwrap();
    let vdir = dataset.path().join("41069025");
    std::fs::create_dir(&vdir).unwrap();
    std::fs::write(vdir.join("refine_topo_gt.json"), sub.to_string()).unwrap();
    std::os::unix::fs::symlink(data.join("41069025_frames"), vdir.join("41069025_frames")).unwrap();
    let out = tempfile::tempdir().unwrap();
    let (ok, _, err) = run(&[
        "infer",
        "--dataset",
        dataset.path().to_str().unwrap(),
        "--dinov2",
        fx.join("dinov2-tiny").to_str().unwrap(),
        "--aomsg",
        fx.join("aomsg-tiny/aomsg-tiny.pth").to_str().unwrap(),
        "--detector",
        gdino(&shared).join("gdino-tiny").to_str().unwrap(),
        "--box-threshold",
        &bt,
        "--text-threshold",
        &tt,
        "--out",
        out.path().to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    let written: Value =
        serde_json::from_str(&std::fs::read_to_string(out.path().join("41069025/detections.json")).unwrap()).unwrap();
    let results: Value =
        serde_json::from_str(&std::fs::read_to_string(out.path().join("41069025/results.json")).unwrap()).unwrap();
    for f in &keep {
        let boxes = written["frames"][f]["detections"].as_array().unwrap();
        let used = results["detections"][f].as_object().map_or(0, |o| o.len());
        // Every detector box of the frame became a detection of the graph, labelled by phrase.
        assert_eq!(used, boxes.len(), "frame {f}");
        if let Some(obj) = results["detections"][f].as_object() {
            for d in obj.values() {
                let d = if d.is_array() { &d[0] } else { d };
                assert!(d["uniq"].as_str().unwrap().ends_with(":1"), "{d}");
            }
        }
    }
    assert!(keep.iter().any(|f| !written["frames"][f]["detections"].as_array().unwrap().is_empty()));
    common::shared_dir();
}

/// A copy of the published detector (found by its hub cache folder) whose bytes are not the
/// published ones is refused before it is loaded, as the other published weights are.
#[test]
fn the_published_detector_file_is_checked_against_the_manifest() {
    let root = tempfile::tempdir().unwrap();
    let dir = root.path().join("models--IDEA-Research--grounding-dino-tiny/snapshots/rev");
    std::fs::create_dir_all(&dir).unwrap();
    for name in ["config.json", "tokenizer.json"] {
        std::fs::write(dir.join(name), "{}").unwrap();
    }
    std::fs::write(dir.join("model.safetensors"), b"not the published weights").unwrap();
    let err = match msg_server::model::spec::load_detector(
        dir.to_str().unwrap(),
        &candle_core::Device::Cpu,
        800,
        msg_server::model::kernels::gemm::Numerics::from(candle_core::DType::F32),
    ) {
        Ok(_) => panic!("a corrupt copy of the published detector loaded"),
        Err(e) => format!("{e:#}"),
    };
    assert!(err.contains("grounding-dino-tiny") && err.contains("differs from the published"), "{err}");
}
