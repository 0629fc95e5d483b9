//! Bad input to the command line gets one line naming the file (and field) and a non-zero
//! exit. Runs without ../shared.

use std::process::Command;

/// Runs the binary offline: a spec that is not a local path is then a hub id that is not
/// cached, never a download.
fn run(args: &[&str]) -> (bool, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_msg-server")).args(args).env("HF_HUB_OFFLINE", "1").output().unwrap();
    (out.status.success(), String::from_utf8_lossy(&out.stderr).trim().to_string())
}

fn last_line(s: &str) -> &str {
    s.lines().last().unwrap_or("")
}

#[test]
fn missing_dataset_names_the_folder() {
    let (ok, err) = run(&["eval", "--dataset", "no/such/dir", "--predictions", "x"]);
    assert!(!ok);
    assert!(last_line(&err).starts_with("error:") && err.contains("no/such/dir"), "{err}");
}

#[test]
fn malformed_ground_truth_names_file_and_field() {
    let d = tempfile::tempdir().unwrap();
    let v = d.path().join("vid1");
    std::fs::create_dir(&v).unwrap();
    std::fs::write(
        v.join("refine_topo_gt.json"),
        r#"{"sampled_frames": ["1.000", "2.000"], "p-p": [[0]], "obj2col": {}, "uidmap": {}, "annotations": {}}"#,
    )
    .unwrap();
    let p = d.path().join("pred");
    std::fs::create_dir_all(p.join("vid1")).unwrap();
    std::fs::write(p.join("vid1/results.json"), "{}").unwrap();
    let (ok, err) = run(&["eval", "--dataset", d.path().to_str().unwrap(), "--predictions", p.to_str().unwrap()]);
    assert!(!ok);
    let line = last_line(&err);
    assert!(line.contains("refine_topo_gt.json") && line.contains("p-p"), "{err}");
}

#[test]
fn malformed_prediction_json_names_the_file() {
    let d = tempfile::tempdir().unwrap();
    let v = d.path().join("vid1");
    std::fs::create_dir(&v).unwrap();
    std::fs::write(
        v.join("refine_topo_gt.json"),
        r#"{"sampled_frames": ["1.000"], "p-p": [[0]], "obj2col": {}, "uidmap": {}, "annotations": {}}"#,
    )
    .unwrap();
    let p = d.path().join("pred");
    std::fs::create_dir_all(p.join("vid1")).unwrap();
    std::fs::write(p.join("vid1/results.json"), "{not json").unwrap();
    let (ok, err) = run(&["eval", "--dataset", d.path().to_str().unwrap(), "--predictions", p.to_str().unwrap()]);
    assert!(!ok);
    assert!(last_line(&err).contains("results.json"), "{err}");
}

#[test]
fn missing_weights_fail_cleanly() {
    let d = tempfile::tempdir().unwrap();
    let (ok, err) = run(&[
        "infer",
        "--dataset",
        d.path().to_str().unwrap(),
        "--dinov2",
        "no/dinov2",
        "--aomsg",
        "no.pth",
        "--out",
        "o",
    ]);
    assert!(!ok);
    assert!(last_line(&err).contains("no/dinov2"), "{err}");
    assert!(!err.contains("panicked"));
}

/// In a portable build (no MKL) there is no CPU bf16 GEMM: every command that takes
/// `--precision bf16` refuses it before loading anything, saying the build lacks MKL.
#[test]
fn bf16_without_mkl_is_refused_up_front() {
    if msg_server::model::kernels::gemm::HAS_MKL {
        return; // bf16 runs in this build: tests/bf16_agreement.rs measures it.
    }
    let (ok, err) = run(&[
        "bench",
        "--what",
        "model",
        "--precision",
        "bf16",
        "--batches",
        "1",
        "--iters",
        "1",
        "--backbone",
        "small",
    ]);
    assert!(!ok);
    assert!(last_line(&err).contains("built without MKL"), "{err}");
    let d = tempfile::tempdir().unwrap();
    let (ok, err) = run(&[
        "serve",
        "--precision",
        "bf16",
        "--in-memory",
        "--port",
        "0",
        "--dinov2",
        d.path().to_str().unwrap(),
        "--aomsg",
        d.path().join("x.pth").to_str().unwrap(),
    ]);
    assert!(!ok, "serve must not start: {err}");
    assert!(last_line(&err).contains("built without MKL"), "{err}");
    // The detector's projections follow --precision too.
    let image = d.path().join("frame.png");
    let (ok, err) = run(&[
        "detect",
        "--precision",
        "bf16",
        "--detector",
        d.path().to_str().unwrap(),
        "--images",
        image.to_str().unwrap(),
    ]);
    assert!(!ok, "detect must refuse bf16: {err}");
    assert!(last_line(&err).contains("built without MKL"), "{err}");
}
