//! The model thread: load, warm up, then loop over dynamic batches.

use std::sync::atomic::Ordering;
use std::sync::mpsc::{Receiver, TryRecvError};
use std::sync::Arc;
use std::time::Instant;

use tokio::sync::watch;

use super::job::Job;
use super::{EngineError, EngineFrame, EngineStats, EngineStatus, JobOutput, Loader, ModelInfo};
use crate::model::aomsg::FrameVectors;
use crate::model::detector::{Detection, Detector};
use crate::model::embedder::{Embedder, Head, PreparedFrame};
use crate::model::preprocess::{box_to_model_space, BoxSource, MODEL_SIZE};

pub(super) struct Worker {
    pub rx: Receiver<Job>,
    pub max_batch: usize,
    pub stats: Arc<EngineStats>,
    pub detector: Arc<std::sync::OnceLock<Arc<Detector>>>,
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
        identity: embedder.identity(),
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
            self.run_batch(&embedder, self.detector.get().map(|d| d.as_ref()), jobs);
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

    fn run_batch(&self, embedder: &Embedder, detector: Option<&Detector>, jobs: Vec<Job>) {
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
        let mut work: Vec<EngineFrame> = Vec::with_capacity(counts.iter().sum());
        for job in &mut live {
            work.append(&mut job.frames);
        }
        let started = Instant::now();
        let (frames, detections, detector_ms) = match self.detect_boxes(detector, work) {
            Ok(d) => d,
            Err(e) => {
                self.stats.model_errors_total.fetch_add(1, Ordering::Relaxed);
                tracing::error!(error = %e, "detector run failed");
                for mut job in live {
                    job.finish(Err(EngineError::Model(e.clone())));
                }
                return;
            }
        };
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
                let mut dets = detections.into_iter().zip(detector_ms);
                for (mut job, n) in live.into_iter().zip(counts) {
                    let queued_ms = started.duration_since(job.submitted).as_secs_f64() * 1e3;
                    let (detections, times): (Vec<_>, Vec<f64>) = dets.by_ref().take(n).unzip();
                    let out = JobOutput {
                        vectors: it.by_ref().take(n).collect(),
                        detections,
                        detector_ms: times.iter().sum(),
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

    /// Runs the detector on the frames that ask for it (each alone, as the reference runs a
    /// single image) and puts its boxes, in model space, into their `boxes_224`.
    #[allow(clippy::type_complexity)]
    fn detect_boxes(
        &self,
        detector: Option<&Detector>,
        work: Vec<EngineFrame>,
    ) -> Result<(Vec<PreparedFrame>, Vec<Option<Vec<Detection>>>, Vec<f64>), String> {
        let mut frames = Vec::with_capacity(work.len());
        let mut detections = Vec::with_capacity(work.len());
        let mut times = Vec::with_capacity(work.len());
        for EngineFrame { mut prepared, detect } in work {
            let Some(req) = detect else {
                frames.push(prepared);
                detections.push(None);
                times.push(0.0);
                continue;
            };
            let detector = detector.ok_or("this server runs no detector")?;
            let started = Instant::now();
            let run = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                detector.detect(&[&req.image], &req.settings)
            }));
            let found = match run {
                Ok(Ok(mut f)) => f.pop().map(|f| f.detections).unwrap_or_default(),
                Ok(Err(e)) => return Err(format!("detector: {e}")),
                Err(_) => return Err("the detector panicked on this frame".into()),
            };
            let ms = started.elapsed().as_secs_f64() * 1e3;
            self.stats.detector_frames_total.fetch_add(1, Ordering::Relaxed);
            self.stats.detector_seconds.observe(ms / 1e3);
            tracing::info!(boxes = found.len(), ms = format!("{ms:.0}"), "detector");
            let (w, h) = (req.image.width, req.image.height);
            prepared.boxes_224 = found.iter().map(|d| box_to_model_space(d.bbox, w, h, BoxSource::Detector)).collect();
            frames.push(prepared);
            detections.push(Some(found));
            times.push(ms);
        }
        Ok((frames, detections, times))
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
