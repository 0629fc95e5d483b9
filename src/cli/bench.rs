//! `msg-server bench`: throughput of the published configuration (DINOv2-base + AoMSG-S-4
//! shapes, random weights, 224 x 224, 4 boxes a frame) and of the mapper alone.
//! Reports are JSON on stdout; timings are medians of repeated runs.

use anyhow::Result;
use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use std::collections::HashMap;
use std::time::Instant;

use super::args::ComputeArgs;
use crate::engine::Loader;
use crate::graph::mapper::{DetectionInput, FrameInput, Mapper, MapperConfig};
use crate::model::aomsg::{self, Aomsg, AomsgConfig};
use crate::model::dinov2::{self, Dinov2, Dinov2Config};
use crate::model::embedder::{Embedder, Head, PreparedFrame};

#[derive(clap::Args, Clone, Debug)]
pub struct BenchArgs {
    /// What to measure.
    #[arg(long, value_enum, default_value = "model")]
    pub what: BenchTarget,
    /// Batch sizes to time (model).
    #[arg(long, value_delimiter = ',', default_value = "1,8")]
    pub batches: Vec<usize>,
    /// Timed repetitions per batch size (after one warm-up).
    #[arg(long, default_value_t = 5)]
    pub iters: usize,
    /// Image sizes `HxW` for the detector (the processor's output sizes: 800x1066 is a 4:3 frame at the published 800).
    #[arg(long, default_value = "800x1066,480x640")]
    pub sizes: String,
    #[command(flatten)]
    pub compute: ComputeArgs,
    /// Frames in the synthetic mapper session.
    #[arg(long, default_value_t = 10_000)]
    pub frames: usize,
    /// Backbone size: base (published) or small.
    #[arg(long, default_value = "base")]
    pub backbone: String,
    /// Concurrent sessions uploading (server), one client each.
    #[arg(long, default_value_t = 16)]
    pub sessions: usize,
    /// Frames timed over HTTP (server), after a warm-up of two batches.
    #[arg(long, default_value_t = 64)]
    pub server_frames: usize,
    /// Model threads of the server (server).
    #[arg(long, default_value_t = crate::engine::DEFAULT_WORKERS)]
    pub workers: usize,
}

#[derive(Clone, Copy, Debug, clap::ValueEnum)]
pub enum BenchTarget {
    /// DINOv2 + AoMSG end to end (RoIAlign included), frames/s per batch size.
    Model,
    /// DINOv2 alone, forward ms per batch size.
    Backbone,
    /// Mapper updates of a long synthetic session: per-frame time and memory.
    Mapper,
    /// The GEMM kernels alone at the ViT-B projection shapes (batch 8): GFLOP/s of
    /// candle's f32 matmul and, in an mkl build, MKL (or oneDNN) f32 and MKL bf16, each
    /// beside the CPU's f32 FMA peak (timed before and after them, the faster kept).
    Gemm,
    /// GroundingDINO at the grounding-dino-tiny shapes: seconds per frame at `--sizes`.
    Detector,
    /// The live server over HTTP with the `model` weights and a redb store: acknowledged
    /// frames/s of `--sessions` concurrent uploaders, next to `model` at batch 8 timed
    /// before and after it in the same run.
    Server,
}

pub fn dinov2_config(name: &str) -> Result<Dinov2Config> {
    let (hidden, layers, heads) = match name {
        "small" => (384, 12, 6),
        "base" => (768, 12, 12),
        "large" => (1024, 24, 16),
        other => anyhow::bail!("unknown backbone {other:?} (small, base, large)"),
    };
    Ok(Dinov2Config::standard(hidden, layers, heads, 518))
}

/// AoMSG-S-4: hidden 384, 6 heads, 4 layers, output 1024.
pub fn aomsg_s4_config(feature_dim: usize) -> AomsgConfig {
    AomsgConfig { hidden_dim: 384, num_heads: 6, num_layers: 4, output_dim: 1024, feature_dim, num_positions: 257 }
}

/// Random weights of the given shapes (N(0, 0.02); norms and layer scales 1).
pub fn random_weights(shapes: &[(String, Vec<usize>)], device: &Device) -> Result<HashMap<String, Tensor>> {
    shapes
        .iter()
        .map(|(name, shape)| {
            let unit = (name.ends_with(".weight") && name.contains("norm")) || name.ends_with("lambda1");
            let t = if unit {
                Tensor::ones(shape.as_slice(), DType::F32, device)?
            } else {
                Tensor::randn(0f32, 0.02, shape.as_slice(), device)?
            };
            Ok((name.clone(), t))
        })
        .collect()
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

/// Median wall time of `iters` (at least one) runs of `f`, after one untimed warm-up run.
fn median_secs(iters: usize, mut f: impl FnMut() -> Result<()>) -> Result<f64> {
    f()?;
    let mut times = Vec::new();
    for _ in 0..iters.max(1) {
        let t = Instant::now();
        f()?;
        times.push(t.elapsed().as_secs_f64());
    }
    Ok(median(times))
}

fn rss_kib() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    s.lines().find(|l| l.starts_with("VmRSS:"))?.split_whitespace().nth(1)?.parse().ok()
}

/// DINOv2 + AoMSG-S-4 on random weights of the published shapes (`--backbone`).
pub fn random_embedder(compute: &ComputeArgs, backbone: &str) -> Result<Embedder> {
    let (device, numerics) = compute.resolve()?;
    let dtype = numerics.dtype;
    let dcfg = dinov2_config(backbone)?;
    let dinov2 = Dinov2::with_gemm(
        VarBuilder::from_tensors(random_weights(&dinov2::expected_tensors(&dcfg), &device)?, dtype, &device),
        &dcfg,
        numerics.gemm,
    )?;
    let acfg = aomsg_s4_config(dcfg.hidden_size);
    let decoder = Aomsg::new(
        VarBuilder::from_tensors(random_weights(&aomsg::expected_tensors(&acfg), &device)?, dtype, &device),
        &acfg,
    )?;
    Embedder::assemble(dinov2, Head::Aomsg(decoder)).map_err(anyhow::Error::msg)
}

fn bench_model(args: &BenchArgs, backbone_only: bool) -> Result<serde_json::Value> {
    let embedder = random_embedder(&args.compute, &args.backbone)?;
    let boxes = vec![
        [10.0, 20.0, 100.0, 150.0],
        [120.0, 30.0, 200.0, 90.0],
        [0.0, 100.0, 224.0, 224.0],
        [60.0, 60.0, 90.0, 200.0],
    ];
    let mut rows = Vec::new();
    for &b in &args.batches {
        let frames: Vec<PreparedFrame> = (0..b)
            .map(|i| PreparedFrame {
                pixels: (0..3 * 224 * 224).map(|j| ((i * 31 + j) % 97) as f32 / 50.0 - 1.0).collect(),
                boxes_224: boxes.clone(),
            })
            .collect();
        let run = || -> Result<()> {
            if backbone_only {
                embedder.tokens(&frames)?;
            } else {
                embedder.embed(&frames)?;
            }
            Ok(())
        };
        // The warm-up caches position embeddings and faults in the weights.
        let secs = median_secs(args.iters, run)?;
        tracing::info!(batch = b, ms = secs * 1e3, frames_per_s = b as f64 / secs, "timed");
        rows.push(serde_json::json!({"batch": b, "ms_per_batch": secs * 1e3, "frames_per_s": b as f64 / secs}));
    }
    Ok(serde_json::json!({
        "target": if backbone_only { "backbone" } else { "model" },
        "backbone": args.backbone, "precision": args.compute.precision, "threads": candle_core::utils::get_num_threads(),
        "boxes_per_frame": if backbone_only { 0 } else { boxes.len() }, "results": rows,
    }))
}

/// A cheap deterministic pseudo-random stream for synthetic vectors.
struct Lcg(u64);
impl Lcg {
    fn next(&mut self) -> f32 {
        self.0 = self.0.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        ((self.0 >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
    }
    fn vec(&mut self, n: usize) -> Vec<f32> {
        (0..n).map(|_| self.next()).collect()
    }
}

/// This thread's CPU time: on a shared machine the wall time of a frame also counts the
/// time other processes held the core.
fn thread_cpu_secs() -> f64 {
    let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: `ts` is a valid timespec for the call to fill.
    unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) };
    ts.tv_sec as f64 + ts.tv_nsec as f64 * 1e-9
}

fn bench_mapper(args: &BenchArgs) -> Result<serde_json::Value> {
    let dim = 1024;
    let mut rng = Lcg(42);
    // Thresholds that link some places and reuse some objects on random vectors.
    let mut mapper = Mapper::new(MapperConfig { pp_threshold: 0.05, object_threshold: 0.08 });
    let rss_start = rss_kib();
    let mut per_frame = Vec::with_capacity(args.frames);
    let mut per_frame_cpu = Vec::with_capacity(args.frames);
    for i in 0..args.frames {
        let frame = FrameInput {
            frame_id: format!("{i:08}"),
            place: rng.vec(dim),
            detections: (0..4)
                .map(|k| DetectionInput {
                    bbox: [k as f32 * 10.0, 0.0, k as f32 * 10.0 + 50.0, 60.0],
                    vector: rng.vec(dim),
                    label: Some(3),
                    score: Some(1.0),
                    uniq: None,
                })
                .collect(),
            image_size: (256, 192),
        };
        let (t, cpu) = (Instant::now(), thread_cpu_secs());
        mapper.update(frame)?;
        per_frame.push(t.elapsed().as_secs_f64());
        per_frame_cpu.push(thread_cpu_secs() - cpu);
    }
    let last: Vec<f64> = per_frame[per_frame.len().saturating_sub(1000)..].to_vec();
    let last_cpu = &per_frame_cpu[per_frame_cpu.len().saturating_sub(1000)..];
    let mut sorted = last.clone();
    sorted.sort_by(|a, b| a.total_cmp(b));
    let edges: usize = mapper.places().iter().map(|p| p.edges.len()).sum();
    Ok(serde_json::json!({
        "target": "mapper", "frames": args.frames, "dim": dim, "detections_per_frame": 4,
        "objects": mapper.objects().len(), "place_edges": edges,
        // Updates only: generating the synthetic vectors is not the mapper's time.
        "mean_ms_per_frame": per_frame.iter().sum::<f64>() / args.frames.max(1) as f64 * 1e3,
        "last_1000_mean_ms": last.iter().sum::<f64>() / last.len().max(1) as f64 * 1e3,
        "last_1000_p99_ms": sorted.get(sorted.len() * 99 / 100).copied().unwrap_or(0.0) * 1e3,
        "last_1000_cpu_mean_ms": last_cpu.iter().sum::<f64>() / last_cpu.len().max(1) as f64 * 1e3,
        "rss_start_mib": rss_start.map(|k| k as f64 / 1024.0),
        "rss_end_mib": rss_kib().map(|k| k as f64 / 1024.0),
    }))
}

fn bench_gemm(args: &BenchArgs) -> Result<serde_json::Value> {
    use crate::model::kernels::dense::Dense;
    use crate::model::kernels::gemm::{self, GemmPrecision};
    let m = 8 * 257;
    let mut precisions = Vec::new();
    if gemm::HAS_MKL {
        precisions.push((format!("{}-f32", gemm::f32_kernel().name()), GemmPrecision::F32));
        if gemm::unavailable_reason(GemmPrecision::Bf16).is_none() {
            precisions.push(("mkl-bf16".to_string(), GemmPrecision::Bf16));
        }
    }
    // The limit every rate below is read against: timed before and after them (the machine's
    // other load comes and goes), the faster kept.
    let before = crate::model::kernels::fma_peak::measure(1.0);
    let mut rows = Vec::new();
    for (k, n) in [(768, 2304), (768, 3072), (3072, 768)] {
        let mut rng = Lcg(7);
        let x = Tensor::from_vec(rng.vec(m * k), (m, k), &Device::Cpu)?;
        let w = Tensor::from_vec(rng.vec(n * k), (n, k), &Device::Cpu)?;
        let w_t = w.t()?.contiguous()?;
        let candle = || -> Result<()> {
            x.matmul(&w_t)?;
            Ok(())
        };
        let secs = median_secs(args.iters, candle)?;
        let gflops = 2.0 * (m * n * k) as f64 / secs / 1e9;
        rows.push(serde_json::json!({"kernel": "candle-f32", "m": m, "n": n, "k": k, "ms": secs * 1e3, "gflop_per_s": gflops}));
        for (name, p) in &precisions {
            let (name, p) = (name.as_str(), *p);
            let dense = Dense::new(&w, None, p)?;
            let secs = median_secs(args.iters, || -> Result<()> {
                dense.forward(&x)?;
                Ok(())
            })?;
            let gflops = 2.0 * (m * n * k) as f64 / secs / 1e9;
            tracing::info!(kernel = name, m, n, k, gflops, "timed");
            rows.push(
                serde_json::json!({"kernel": name, "m": m, "n": n, "k": k, "ms": secs * 1e3, "gflop_per_s": gflops}),
            );
        }
    }
    let after = crate::model::kernels::fma_peak::measure(1.0);
    let before_gflops = before.gflop_per_s;
    let peak = if after.gflop_per_s > before_gflops { after } else { before };
    tracing::info!(
        isa = peak.isa.name(),
        threads = peak.threads,
        lanes = peak.isa.lanes(),
        nominal_ghz = peak.nominal_ghz,
        fma_per_cycle_at_nominal = peak.fma_per_cycle(),
        gflops = peak.gflop_per_s,
        before = before_gflops,
        "f32 FMA peak: threads x lanes x 2 flops x FMAs a cycle x clock"
    );
    for row in &mut rows {
        let gflops = row["gflop_per_s"].as_f64().unwrap_or(0.0);
        row["of_f32_peak"] = serde_json::json!(gflops / peak.gflop_per_s);
    }
    #[cfg(msg_mkl)]
    let amx = gemm::mkl::request_amx();
    #[cfg(not(msg_mkl))]
    let amx = false;
    Ok(
        serde_json::json!({"target": "gemm", "threads": rayon::current_num_threads(), "amx_granted": amx, "f32_kernel": gemm::f32_kernel().name(), "onednn": gemm::onednn_version(), "f32_peak": peak.to_json(), "results": rows}),
    )
}

/// `model` at batch 8, the server, `model` at batch 8 again: the server's frames/s against
/// the mean of the two model runs.
fn bench_server(args: &BenchArgs) -> Result<serde_json::Value> {
    let model_args = |a: &BenchArgs| BenchArgs { batches: vec![8], ..a.clone() };
    let model_fps = |a: &BenchArgs| -> Result<f64> {
        let report = bench_model(&model_args(a), false)?;
        report["results"][0]["frames_per_s"].as_f64().ok_or_else(|| anyhow::anyhow!("no batch-8 row"))
    };
    let before = model_fps(args)?;
    let (compute, backbone) = (args.compute.clone(), args.backbone.clone());
    let loader: Loader = Box::new(move || random_embedder(&compute, &backbone));
    let served = crate::server::bench::run(
        loader,
        crate::server::bench::ServerBench {
            sessions: args.sessions,
            frames: args.server_frames,
            warmup: 16,
            workers: args.workers,
            width: 320,
        },
    )?;
    let after = model_fps(args)?;
    let model = (before + after) / 2.0;
    let fps = served["frames_per_s"].as_f64().unwrap_or(0.0);
    Ok(serde_json::json!({
        "target": "server", "backbone": args.backbone, "precision": args.compute.precision,
        "threads": candle_core::utils::get_num_threads(),
        "model_batch8_frames_per_s": {"before": before, "after": after, "mean": model},
        "server": served,
        "server_vs_model": fps / model,
    }))
}

/// `msg-server bench`.
pub fn run(args: BenchArgs) -> Result<()> {
    let report = match args.what {
        BenchTarget::Server => bench_server(&args)?,
        BenchTarget::Model => bench_model(&args, false)?,
        BenchTarget::Backbone => bench_model(&args, true)?,
        BenchTarget::Mapper => bench_mapper(&args)?,
        BenchTarget::Gemm => bench_gemm(&args)?,
        BenchTarget::Detector => {
            let gemm = args.compute.precision.numerics_on(&candle_core::Device::Cpu)?.gemm;
            super::bench_detector::bench_detector(&super::bench_detector::parse_sizes(&args.sizes)?, args.iters, gemm)?
        }
    };
    println!("{}", serde_json::to_string_pretty(&report)?);
    Ok(())
}
