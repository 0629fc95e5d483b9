//! Helpers shared by the integration tests.
#![allow(dead_code)]

#[macro_use]
pub mod pg;
pub mod tiny_weights;

use std::path::PathBuf;

use serde_json::Value;

/// The `../shared` folder (fixtures and real data) beside the repository, or `MSG_SHARED_DIR`.
/// Tests that need it call this and return early, printing why, when it is absent; `.ci/run`
/// sets `MSG_REQUIRE_SHARED=1` so that a missing folder fails CI instead of skipping.
pub fn shared_dir() -> Option<PathBuf> {
    let dir = std::env::var_os("MSG_SHARED_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../shared"));
    if dir.join("fixtures").is_dir() {
        return Some(dir);
    }
    if std::env::var_os("MSG_REQUIRE_SHARED").is_some() {
        panic!("MSG_REQUIRE_SHARED is set but {} has no fixtures/", dir.display());
    }
    eprintln!("skipping: needs ../shared (fixtures and data), not found at {}", dir.display());
    None
}

/// The device the model parity tests (`model_parity`, `detector::end_to_end`) run on:
/// `MSG_TEST_DEVICE` (`cpu`, `cuda:N`; default `cpu`), parsed and opened as `--device` is.
/// `bench/gpu_check.sh` sets it to run the same tests, tolerances included, on a GPU.
pub fn test_device() -> candle_core::Device {
    let spec = std::env::var("MSG_TEST_DEVICE").unwrap_or_else(|_| "cpu".into());
    let spec: msg_server::model::spec::DeviceSpec = spec.parse().unwrap_or_else(|e| panic!("MSG_TEST_DEVICE: {e}"));
    spec.open().unwrap_or_else(|e| panic!("MSG_TEST_DEVICE={spec}: {e:#}"))
}

/// Returns early from a test when `../shared` is not available.
#[macro_export]
macro_rules! require_shared {
    () => {
        match common::shared_dir() {
            Some(d) => d,
            None => return,
        }
    };
}

/// `ours` (a `results.json`) is the published graph `reference`: identical detections (ids,
/// boxes, labels, uniq) frame by frame, and identical place edges except where the
/// reference similarity is within 1e-5 of the threshold (batching moves similarities by an
/// ulp; the published run was in another library). Returns how many edges sat at it.
pub fn assert_published_graph(ours: &Value, reference: &Value, pp_threshold: f64) -> usize {
    let (od, rd) = (ours["detections"].as_object().unwrap(), reference["detections"].as_object().unwrap());
    assert_eq!(od.keys().collect::<Vec<_>>(), rd.keys().collect::<Vec<_>>(), "frames");
    for (frame, o) in od {
        let r = rd[frame].as_object().unwrap();
        assert_eq!(
            o.as_object().unwrap().keys().collect::<Vec<_>>(),
            r.keys().collect::<Vec<_>>(),
            "frame {frame} object ids"
        );
        for (id, rdet) in r {
            assert_eq!(o[id]["bbox"], rdet["bbox"], "frame {frame} object {id}");
            assert_eq!(o[id]["uniq"], rdet["uniq"], "frame {frame} object {id}");
            assert_eq!(o[id]["label"].as_f64(), rdet["label"].as_f64(), "frame {frame} object {id}");
        }
    }
    let (op, rp, sim) = (
        ours["p-p"].as_array().unwrap(),
        reference["p-p"].as_array().unwrap(),
        reference["pp-sim"].as_array().unwrap(),
    );
    assert_eq!(op.len(), rp.len());
    let mut at_threshold = 0;
    for i in 0..rp.len() {
        for j in 0..rp.len() {
            if op[i][j].as_f64() != rp[i][j].as_f64() {
                let s = sim[i][j].as_f64().unwrap();
                assert!((s - pp_threshold).abs() <= 1e-5, "p-p[{i}][{j}] differs at similarity {s}");
                at_threshold += 1;
            }
        }
    }
    at_threshold
}
