//! `msg-server bench --what gemm`: the GEMM peak report lists every kernel this build has
//! at every projection shape, with a time and a GFLOP/s figure consistent with it, each
//! beside the CPU's f32 FMA peak.

use serde_json::Value;
use std::process::Command;

#[test]
fn gemm_bench_reports_each_kernel_and_shape() {
    let out = Command::new(env!("CARGO_BIN_EXE_msg-server"))
        .args(["bench", "--what", "gemm", "--iters", "1"])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let report: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(report["target"], "gemm");
    let rows = report["results"].as_array().unwrap();
    let mut kernels = vec!["candle-f32".to_string()];
    if msg_server::model::kernels::gemm::HAS_MKL {
        // The same process-wide choice as the child's: same CPU, same MSG_F32_GEMM.
        let f32_kernel = msg_server::model::kernels::gemm::f32_kernel().name();
        assert_eq!(report["f32_kernel"], f32_kernel);
        kernels.push(format!("{f32_kernel}-f32"));
        if msg_server::model::kernels::gemm::unavailable_reason(msg_server::model::kernels::gemm::GemmPrecision::Bf16)
            .is_none()
        {
            kernels.push("mkl-bf16".into());
        }
    }
    match msg_server::model::kernels::gemm::onednn_version() {
        Some(v) => assert_eq!(report["onednn"], v.as_str()),
        None => assert!(report["onednn"].is_null(), "{}", report["onednn"]),
    }
    let peak = &report["f32_peak"];
    let peak_gflops = peak["gflop_per_s"].as_f64().unwrap();
    assert!(peak_gflops > 0.0, "{peak}");
    assert_eq!(peak["threads"], report["threads"], "{peak}");
    let lanes = match peak["isa"].as_str().unwrap() {
        "avx512" => 16,
        "avx2" => 8,
        "scalar" => 1,
        other => panic!("isa {other}"),
    };
    assert_eq!(peak["lanes"], lanes, "{peak}");
    if let Some(ghz) = peak["nominal_ghz"].as_f64() {
        // The decomposition multiplies back to the rate: threads x lanes x 2 x FMAs x clock.
        let per_cycle = peak["fma_per_cycle_at_nominal"].as_f64().unwrap();
        let threads = peak["threads"].as_f64().unwrap();
        let rebuilt = threads * lanes as f64 * 2.0 * per_cycle * ghz;
        assert!((rebuilt - peak_gflops).abs() <= 1e-6 * peak_gflops, "{peak}");
    }
    assert_eq!(rows.len(), 3 * kernels.len(), "{rows:?}");
    for row in rows {
        assert!(kernels.iter().any(|k| k == row["kernel"].as_str().unwrap()), "{row}");
        let (m, n, k) = (row["m"].as_f64().unwrap(), row["n"].as_f64().unwrap(), row["k"].as_f64().unwrap());
        let (ms, gflops) = (row["ms"].as_f64().unwrap(), row["gflop_per_s"].as_f64().unwrap());
        assert!(ms > 0.0 && gflops > 0.0);
        assert!((2.0 * m * n * k / (ms * 1e-3) / 1e9 - gflops).abs() <= 1e-6 * gflops, "{row}");
        let of_peak = row["of_f32_peak"].as_f64().unwrap();
        assert!((of_peak * peak_gflops - gflops).abs() <= 1e-6 * gflops, "{row}");
    }
}
