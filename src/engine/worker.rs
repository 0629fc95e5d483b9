//! The model thread: load, warm up, then loop over dynamic batches.

use std::sync::atomic::Ordering;
use std::sync::mpsc::{Receiver, TryRecvError};
use std::sync::Arc;
use std::time::Instant;

use tokio::sync::watch;

use super::job::Job;
use super::{EngineError, EngineStats, EngineStatus, JobOutput, Loader, ModelInfo};
use crate::model::aomsg::FrameVectors;
use crate::model::embedder::{Embedder, Head, PreparedFrame};
use crate::model::preprocess::MODEL_SIZE;

pub(super) struct Worker {
    pub rx: Receiver<Job>,
    pub max_batch: usize,
    pub stats: Arc<EngineStats>,
}

/// A mid-grey frame with one box: exercises the backbone, RoIAlign and the head.
fn warmup_frame() -> PreparedFrame {
    PreparedFrame { pixels: vec![0.0; 3 * MODEL_SIZE * MODEL_SIZE], boxes_224: vec![[32.0, 32.0, 160.0, 128.0]] }
}

fn model_info(embedder: &Embedder, load_ms: u64, warmup_ms: u64) -> ModelInfo {
    let cfg = embedder.backbone().config();
    ModelInfo {
        mode: embedder.mode(),
        output_dim: embedder.output_dim(),
        backbone_hidden_size: cfg.hidden_size,
        backbone_layers: cfg.num_hidden_layers,
        backbone_heads: cfg.num_attention_heads,
        patch_size: cfg.patch_size,
        decoder: match embedder.head() {
            Head::Aomsg(a) => Some(a.config().clone()),
            Head::Direct => None,
        },
        load_ms,
        warmup_ms,
    }
}

impl Worker {
    pub fn run(self, loader: Loader, status: watch::Sender<EngineStatus>) {
        let started = Instant::now();
        let embedder = match loader() {
            Ok(e) => e,
            Err(e) => {
                tracing::error!(error = %format!("{e:#}"), "loading the model failed");
                status.send_replace(EngineStatus::Failed(format!("{e:#}")));
                return self.drain();
            }
        };
        let load_ms = started.elapsed().as_millis() as u64;
        let warm = Instant::now();
        if let Err(e) = embedder.embed(&[warmup_frame()]) {
            tracing::error!(error = %e, "warm-up forward pass failed");
            status.send_replace(EngineStatus::Failed(format!("warm-up forward pass failed: {e}")));
            return self.drain();
        }
        let info = model_info(&embedder, load_ms, warm.elapsed().as_millis() as u64);
        tracing::info!(mode = %info.mode, output_dim = info.output_dim, load_ms, warmup_ms = info.warmup_ms, "model ready");
        status.send_replace(EngineStatus::Ready(Arc::new(info)));
        while let Some(jobs) = self.next_batch() {
            self.run_batch(&embedder, jobs);
        }
        tracing::info!("engine stopped");
    }

    /// Drops queued jobs (their callbacks report `Stopped`) until the engine is shut down.
    fn drain(self) {
        while self.rx.recv().is_ok() {}
    }

    /// Blocks for one job, then takes whatever else is already queued, up to `max_batch`
    /// frames. Never waits to fill a batch: latency stays that of a single run when idle.
    fn next_batch(&self) -> Option<Vec<Job>> {
        let first = self.rx.recv().ok()?;
        let mut frames = first.frames.len();
        let mut jobs = vec![first];
        while frames < self.max_batch {
            match self.rx.try_recv() {
                Ok(job) => {
                    frames += job.frames.len();
                    jobs.push(job);
                }
                Err(TryRecvError::Empty | TryRecvError::Disconnected) => break,
            }
        }
        Some(jobs)
    }

    fn run_batch(&self, embedder: &Embedder, jobs: Vec<Job>) {
        let mut live = Vec::with_capacity(jobs.len());
        let mut skipped = 0;
        for job in jobs {
            if job.abandoned() {
                skipped += 1;
                job.skip();
            } else {
                live.push(job);
            }
        }
        self.stats.jobs_skipped_total.fetch_add(skipped, Ordering::Relaxed);
        if live.is_empty() {
            tracing::debug!(skipped, "batch had only abandoned jobs");
            return;
        }
        let counts: Vec<usize> = live.iter().map(|j| j.frames.len()).collect();
        let mut frames: Vec<PreparedFrame> = Vec::with_capacity(counts.iter().sum());
        for job in &mut live {
            frames.append(&mut job.frames);
        }
        let started = Instant::now();
        let result = self.embed_chunks(embedder, &frames);
        let model_ms = started.elapsed().as_secs_f64() * 1e3;
        self.stats.batches_total.fetch_add(1, Ordering::Relaxed);
        self.stats.frames_total.fetch_add(frames.len() as u64, Ordering::Relaxed);
        self.stats.batch_size.observe(frames.len() as f64);
        self.stats.batch_seconds.observe(model_ms / 1e3);
        tracing::info!(jobs = live.len(), frames = frames.len(), skipped, model_ms = format!("{model_ms:.1}"), "batch");
        match result {
            Ok(vectors) => {
                let mut it = vectors.into_iter();
                for (mut job, n) in live.into_iter().zip(counts) {
                    let queued_ms = started.duration_since(job.submitted).as_secs_f64() * 1e3;
                    let out = JobOutput {
                        vectors: it.by_ref().take(n).collect(),
                        queued_ms,
                        model_ms,
                        batch_frames: frames.len(),
                    };
                    job.finish(Ok(out));
                }
            }
            Err(e) => {
                self.stats.model_errors_total.fetch_add(1, Ordering::Relaxed);
                tracing::error!(error = %e, "model run failed");
                for mut job in live {
                    job.finish(Err(EngineError::Model(e.to_string())));
                }
            }
        }
    }

    /// One `embed` call per `max_batch` frames (a single large request may exceed it).
    fn embed_chunks(&self, embedder: &Embedder, frames: &[PreparedFrame]) -> candle_core::Result<Vec<FrameVectors>> {
        let mut out = Vec::with_capacity(frames.len());
        for chunk in frames.chunks(self.max_batch) {
            // Input is validated before it is queued; a panic here would still take the
            // only model thread down with it, so it becomes an ordinary error instead.
            let run = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| embedder.embed(chunk)));
            out.extend(
                run.unwrap_or_else(|_| Err(candle_core::Error::Msg("the model panicked on this batch".into())))?,
            );
        }
        Ok(out)
    }
}
