//! `--precision bf16` on the CPU. In an MKL build, the default (needs ../shared): how far the bf16 graph
//! of each fixture video is from the f32 one — the share of identical place-place entries
//! and of identical object assignments — printed and held to a floor, and the backbone
//! tokens against PyTorch's own bf16 drift. In a portable build (MSG_NO_MKL=1): the request is refused
//! up front with the reason.
//!
//! The fixture models are tiny (DINOv2 of width 64, 3 layers) and their similarities sit
//! close together, so a graph decision flips with small vector changes: the floors are set
//! under what was measured (README, Performance), not at what a full-size model gives.
//!
//!   cargo test --release --test it bf16_agreement:: -- --nocapture   (MKL comes with the default build)

use crate::common;

use serde_json::Value;
use std::collections::HashMap;
use std::path::Path;
use std::process::Command;

fn infer(shared: &Path, video: &str, precision: &str, out: &Path) -> std::process::Output {
    let fx = shared.join("fixtures/reference").join(video);
    let run: Value = serde_json::from_str(&std::fs::read_to_string(fx.join("expected/run.json")).unwrap()).unwrap();
    let dataset = tempfile::tempdir().unwrap();
    std::os::unix::fs::symlink(shared.join("data/arkitscenes-minival").join(video), dataset.path().join(video))
        .unwrap();
    Command::new(env!("CARGO_BIN_EXE_msg-server"))
        .args(["infer", "--mode", "aomsg", "--precision", precision, "--dataset"])
        .arg(dataset.path())
        .arg("--dinov2")
        .arg(fx.join("dinov2-tiny"))
        .arg("--aomsg")
        .arg(fx.join("aomsg-tiny/aomsg-tiny.pth"))
        .arg("--pp-threshold")
        .arg(run["pp_threshold"].to_string())
        .arg("--object-threshold")
        .arg(run["object_threshold"].to_string())
        .arg("--out")
        .arg(out)
        .output()
        .unwrap()
}

/// (frame, box) -> object id of every detection.
fn assignments(results: &Value) -> HashMap<(String, String), String> {
    let mut out = HashMap::new();
    for (frame, objects) in results["detections"].as_object().unwrap() {
        for (id, det) in objects.as_object().unwrap() {
            out.insert((frame.clone(), det["bbox"].to_string()), id.clone());
        }
    }
    out
}

struct Agreement {
    place_pairs: usize,
    place_same: usize,
    detections: usize,
    object_same: usize,
    detection_pairs: usize,
    pair_same: usize,
}

fn agreement(f32_results: &Value, bf16_results: &Value) -> Agreement {
    let (a, b) = (f32_results["p-p"].as_array().unwrap(), bf16_results["p-p"].as_array().unwrap());
    assert_eq!(a.len(), b.len());
    let (mut place_pairs, mut place_same) = (0, 0);
    for i in 0..a.len() {
        for j in i + 1..a.len() {
            place_pairs += 1;
            place_same += usize::from(a[i][j].as_f64() == b[i][j].as_f64());
        }
    }
    let (fa, ba) = (assignments(f32_results), assignments(bf16_results));
    assert_eq!(fa.len(), ba.len(), "both runs see the same detections");
    let keys: Vec<_> = fa.keys().cloned().collect();
    let object_same = keys.iter().filter(|k| fa[*k] == ba[*k]).count();
    // Ids are handed out in order of first sight, so one early split renames every later
    // object; co-assignment of detection pairs measures the partition itself.
    let (mut detection_pairs, mut pair_same) = (0, 0);
    for i in 0..keys.len() {
        for j in i + 1..keys.len() {
            detection_pairs += 1;
            pair_same += usize::from((fa[&keys[i]] == fa[&keys[j]]) == (ba[&keys[i]] == ba[&keys[j]]));
        }
    }
    Agreement { place_pairs, place_same, detections: keys.len(), object_same, detection_pairs, pair_same }
}

/// Cosine similarity of each frame's place vector between two runs.
fn place_cosines(a: &Path, b: &Path) -> Vec<f64> {
    let load = |d: &Path| {
        msg_server::model::weights::load_safetensors(&d.join("embeddings.safetensors"), &candle_core::Device::Cpu)
            .unwrap()
    };
    let (ea, eb) = (load(a), load(b));
    let (pa, pb): (Vec<Vec<f32>>, Vec<Vec<f32>>) =
        (ea["place_embeddings"].to_vec2().unwrap(), eb["place_embeddings"].to_vec2().unwrap());
    pa.iter()
        .zip(&pb)
        .map(|(x, y)| {
            let dot: f64 = x.iter().zip(y).map(|(p, q)| *p as f64 * *q as f64).sum();
            let nx: f64 = x.iter().map(|p| (*p as f64).powi(2)).sum::<f64>().sqrt();
            let ny: f64 = y.iter().map(|p| (*p as f64).powi(2)).sum::<f64>().sqrt();
            dot / (nx * ny)
        })
        .collect()
}

#[test]
fn bf16_graphs_agree_with_f32_or_bf16_is_refused() {
    let shared = require_shared!();
    let video = "41069025";
    if !msg_server::model::kernels::gemm::HAS_MKL {
        let out = tempfile::tempdir().unwrap();
        let run = infer(&shared, video, "bf16", out.path());
        assert!(!run.status.success(), "bf16 must be refused without mkl");
        let err = String::from_utf8_lossy(&run.stderr);
        assert!(err.contains("built without MKL"), "reason names the build option: {err}");
        return;
    }
    if let Some(why) =
        msg_server::model::kernels::gemm::unavailable_reason(msg_server::model::kernels::gemm::GemmPrecision::Bf16)
    {
        eprintln!("skipping: {why}");
        return;
    }
    for video in ["41069021", "41069025"] {
        let (f, b) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
        for (precision, dir) in [("f32", &f), ("bf16", &b)] {
            let run = infer(&shared, video, precision, dir.path());
            assert!(run.status.success(), "{precision}: {}", String::from_utf8_lossy(&run.stderr));
        }
        let read = |d: &Path| -> Value {
            serde_json::from_str(&std::fs::read_to_string(d.join(video).join("results.json")).unwrap()).unwrap()
        };
        let a = agreement(&read(f.path()), &read(b.path()));
        let cos = place_cosines(&f.path().join(video), &b.path().join(video));
        let share = |x: usize, n: usize| x as f64 / n.max(1) as f64;
        eprintln!(
            "{video}: place vectors f32 vs bf16: mean cosine {:.6}, min {:.6}",
            cos.iter().sum::<f64>() / cos.len() as f64,
            cos.iter().cloned().fold(1.0, f64::min)
        );
        eprintln!(
            "{video}: place-place entries identical {}/{} ({:.4}); object ids identical {}/{} ({:.4}); detection-pair co-assignment identical {}/{} ({:.4})",
            a.place_same, a.place_pairs, share(a.place_same, a.place_pairs),
            a.object_same, a.detections, share(a.object_same, a.detections),
            a.pair_same, a.detection_pairs, share(a.pair_same, a.detection_pairs),
        );
        assert!(share(a.place_same, a.place_pairs) >= 0.9, "{video}: place edges drift too far under bf16");
        assert!(share(a.pair_same, a.detection_pairs) >= 0.85, "{video}: object assignments drift too far under bf16");
    }
}

/// DINOv2 tokens of the fixture pixels, bf16 GEMMs vs f32. PyTorch bf16 autocast on the
/// same model and pixels gives CLS cosine 0.9996 (min 0.9993) and 2.8% relative error
/// (`bench/torch_bf16_drift.py`).
#[test]
fn bf16_backbone_tokens_stay_close_to_f32() {
    let shared = require_shared!();
    use msg_server::model::kernels::gemm::{unavailable_reason, GemmPrecision, Numerics};
    if unavailable_reason(GemmPrecision::Bf16).is_some() {
        eprintln!("skipping: {}", unavailable_reason(GemmPrecision::Bf16).unwrap());
        return;
    }
    let fx = shared.join("fixtures/reference/41069025");
    let cpu = candle_core::Device::Cpu;
    let pixels = msg_server::model::weights::load_safetensors(&fx.join("expected/pixels.safetensors"), &cpu).unwrap()
        ["pixel_values"]
        .clone();
    let run = |gemm| {
        let m = msg_server::model::weights::load_dinov2(
            &fx.join("dinov2-tiny"),
            &cpu,
            Numerics { dtype: candle_core::DType::F32, gemm },
        )
        .unwrap();
        m.forward(&pixels).unwrap()
    };
    let (f, b) = (run(GemmPrecision::F32), run(GemmPrecision::Bf16));
    let rel = ((&f - &b).unwrap().sqr().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap()
        / f.sqr().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap())
    .sqrt();
    let cls = |t: &candle_core::Tensor| -> Vec<Vec<f32>> {
        t.narrow(1, 0, 1).unwrap().squeeze(1).unwrap().to_vec2().unwrap()
    };
    let cos: Vec<f64> = cls(&f)
        .iter()
        .zip(&cls(&b))
        .map(|(x, y)| {
            let dot: f64 = x.iter().zip(y).map(|(p, q)| *p as f64 * *q as f64).sum();
            dot / (x.iter().map(|p| (*p as f64).powi(2)).sum::<f64>().sqrt()
                * y.iter().map(|p| (*p as f64).powi(2)).sum::<f64>().sqrt())
        })
        .collect();
    let min = cos.iter().cloned().fold(1.0, f64::min);
    eprintln!(
        "tokens bf16 vs f32: relative error {rel:.4}, CLS cosine mean {:.6} min {min:.6}",
        cos.iter().sum::<f64>() / cos.len() as f64
    );
    assert!(rel < 0.05 && min > 0.995, "bf16 backbone drifts further than PyTorch autocast does");
}
