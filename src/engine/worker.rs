//! The model threads: the first loads and warms up the model, then `workers` threads share
//! it (one copy of the weights) and each runs whole batches; the loading thread then
//! completes the finished batches in the order they were formed (see [`complete_in_order`]).

use std::collections::BTreeMap;
use std::sync::atomic::Ordering;
use std::sync::mpsc::{Receiver, Sender, TryRecvError};
use std::sync::{Arc, Mutex};
use std::time::Instant;

use tokio::sync::watch;

use super::job::Job;
use super::{BatchHooks, EngineError, EngineFrame, EngineStats, EngineStatus, JobOutput, Loader, ModelInfo};
use crate::model::aomsg::FrameVectors;
use crate::model::detector::{Detection, Detector};
use crate::model::embedder::{Embedder, Head, PreparedFrame};
use crate::model::preprocess::{box_to_model_space, BoxSource, MODEL_SIZE};

/// What every model thread shares.
pub(super) struct Shared {
    /// Batches are formed under this lock, so each is a run of consecutive jobs and the
    /// batch numbers follow the queue order.
    pub rx: Mutex<BatchQueue>,
    pub max_batch: usize,
    pub stats: Arc<EngineStats>,
    pub detector: Arc<std::sync::OnceLock<Arc<Detector>>>,
    pub hooks: BatchHooks,
}

pub(super) struct BatchQueue {
    pub rx: Receiver<Job>,
    pub next: u64,
}

/// A job with its result.
type Outcome = (Job, Result<JobOutput, EngineError>);

/// A batch whose model run is over, with each job's result, in queue order.
struct Finished {
    number: u64,
    results: Vec<Outcome>,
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

/// Loads and warms up the model, starts `workers` model threads on the one copy of it, then
/// completes their batches in queue order on this thread until the engine shuts down.
pub(super) fn run(shared: Arc<Shared>, workers: usize, loader: Loader, status: watch::Sender<EngineStatus>) {
    let started = Instant::now();
    let embedder = match loader() {
        Ok(e) => Arc::new(e),
        Err(e) => {
            tracing::error!(error = %format!("{e:#}"), "loading the model failed");
            status.send_replace(EngineStatus::Failed(format!("{e:#}")));
            return drain(&shared);
        }
    };
    let load_ms = started.elapsed().as_millis() as u64;
    let warm = Instant::now();
    if let Err(e) = embedder.embed(&[warmup_frame()]) {
        tracing::error!(error = %e, "warm-up forward pass failed");
        status.send_replace(EngineStatus::Failed(format!("warm-up forward pass failed: {e}")));
        return drain(&shared);
    }
    let info = model_info(&embedder, load_ms, warm.elapsed().as_millis() as u64);
    let (done_tx, done_rx) = std::sync::mpsc::channel::<Finished>();
    let threads_each = (rayon::current_num_threads() / workers.max(1)).max(1);
    let mut threads = Vec::with_capacity(workers);
    for i in 0..workers.max(1) {
        let (shared, embedder, done) = (shared.clone(), embedder.clone(), done_tx.clone());
        let spawned = std::thread::Builder::new()
            .name(format!("msg-model-{i}"))
            .spawn(move || model_loop(&shared, &embedder, own_pool(workers, threads_each), &done));
        match spawned {
            Ok(handle) => threads.push(handle),
            Err(e) => tracing::error!(worker = i, error = %e, "cannot start a model thread"),
        }
    }
    drop(done_tx);
    if threads.is_empty() {
        status.send_replace(EngineStatus::Failed("no model thread could be started".into()));
        return drain(&shared);
    }
    tracing::info!(mode = %info.mode, output_dim = info.output_dim, load_ms, warmup_ms = info.warmup_ms, workers = threads.len(), threads_each, "model ready");
    status.send_replace(EngineStatus::Ready(Arc::new(info)));
    complete_in_order(&shared, done_rx);
    for handle in threads {
        if handle.join().is_err() {
            tracing::error!("a model thread panicked");
        }
    }
    tracing::info!("engine stopped");
}

/// With several workers each gets a rayon pool of its own share of the cores: whole batches
/// per thread group instead of every batch split over every core (measured in the README).
/// One worker keeps the global pool.
fn own_pool(workers: usize, threads: usize) -> Option<rayon::ThreadPool> {
    if workers <= 1 {
        return None;
    }
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .thread_name(|i| format!("msg-model-pool-{i}"))
        .build()
        .map_err(|e| tracing::warn!(error = %e, "cannot build a model thread pool; sharing the global one"))
        .ok()
}

/// Drops queued jobs (their callbacks report `Stopped`) until the engine is shut down.
fn drain(shared: &Shared) {
    let queue = shared.rx.lock().unwrap_or_else(|e| e.into_inner());
    while queue.rx.recv().is_ok() {}
}

/// One model thread: forms a batch, runs it, hands it to the completing thread.
fn model_loop(shared: &Shared, embedder: &Embedder, pool: Option<rayon::ThreadPool>, done: &Sender<Finished>) {
    while let Some((number, jobs)) = shared.next_batch() {
        let run = || shared.run_batch(embedder, shared.detector.get().map(|d| d.as_ref()), jobs);
        let results = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| match &pool {
            Some(pool) => pool.install(run),
            None => run(),
        }));
        // A panic outside the guarded model calls dropped the batch's jobs (each reported
        // `Stopped`); the number must still reach the completer, or every later batch waits.
        let results = results.unwrap_or_else(|_| {
            tracing::error!(batch = number, "a model thread panicked outside the model run");
            Vec::new()
        });
        if done.send(Finished { number, results }).is_err() {
            break;
        }
    }
}

/// Runs the callbacks of finished batches in batch order (batches of several model threads
/// finish in any order), so every job completes in submission order; after each batch the
/// batch hooks run (a caller that groups work per batch flushes there).
fn complete_in_order(shared: &Shared, done: Receiver<Finished>) {
    let mut waiting: BTreeMap<u64, Vec<Outcome>> = BTreeMap::new();
    let mut next = 0u64;
    while let Ok(finished) = done.recv() {
        waiting.insert(finished.number, finished.results);
        while let Some(results) = waiting.remove(&next) {
            next += 1;
            finish_batch(shared, results);
        }
    }
    // Every model thread has stopped; a gap left by one that died cannot fill any more.
    for (_, results) in std::mem::take(&mut waiting) {
        finish_batch(shared, results);
    }
}

/// A job run for a client that has gone since is completed as abandoned (so nothing of it
/// is applied, as if it had been skipped before the run), and its connection's later jobs
/// are skipped too; completion is in queue order, so they have not completed yet.
fn finish_batch(shared: &Shared, results: Vec<Outcome>) {
    for (mut job, result) in results {
        let result = match result {
            Ok(_) if job.abandoned() => {
                job.skip();
                shared.stats.jobs_skipped_total.fetch_add(1, Ordering::Relaxed);
                Err(EngineError::Abandoned)
            }
            other => other,
        };
        job.finish(result);
    }
    shared.hooks.batch_done();
}

impl Shared {
    /// Blocks for one job, then takes whatever else is already queued, up to `max_batch`
    /// frames. Never waits to fill a batch: latency stays that of a single run when idle.
    /// Abandoned jobs are marked here, under the queue lock, so a connection's later jobs
    /// in later batches (on any model thread) see its cancel flag.
    fn next_batch(&self) -> Option<(u64, Vec<Job>)> {
        let mut queue = self.rx.lock().unwrap_or_else(|e| e.into_inner());
        let first = queue.rx.recv().ok()?;
        let mut frames = first.frames.len();
        let mut jobs = vec![first];
        while frames < self.max_batch {
            match queue.rx.try_recv() {
                Ok(job) => {
                    frames += job.frames.len();
                    jobs.push(job);
                }
                Err(TryRecvError::Empty | TryRecvError::Disconnected) => break,
            }
        }
        for job in &mut jobs {
            if job.abandoned() {
                job.skip();
            }
        }
        let number = queue.next;
        queue.next += 1;
        Some((number, jobs))
    }

    fn run_batch(&self, embedder: &Embedder, detector: Option<&Detector>, jobs: Vec<Job>) -> Vec<Outcome> {
        let mut results = Vec::with_capacity(jobs.len());
        let mut live = Vec::with_capacity(jobs.len());
        for (i, job) in jobs.into_iter().enumerate() {
            results.push(None);
            if job.is_skipped() {
                results[i] = Some((job, Err(EngineError::Abandoned)));
            } else {
                live.push((i, job));
            }
        }
        let skipped = (results.len() - live.len()) as u64;
        self.stats.jobs_skipped_total.fetch_add(skipped, Ordering::Relaxed);
        for (i, outcome) in self.run_live(embedder, detector, live, skipped) {
            results[i] = Some(outcome);
        }
        results.into_iter().flatten().collect()
    }

    /// The model run of a batch's live jobs: `(position in the batch, (job, result))`.
    fn run_live(
        &self,
        embedder: &Embedder,
        detector: Option<&Detector>,
        mut live: Vec<(usize, Job)>,
        skipped: u64,
    ) -> Vec<(usize, Outcome)> {
        if live.is_empty() {
            tracing::debug!(skipped, "batch had only abandoned jobs");
            return Vec::new();
        }
        let counts: Vec<usize> = live.iter().map(|(_, j)| j.frames.len()).collect();
        let mut work: Vec<EngineFrame> = Vec::with_capacity(counts.iter().sum());
        for (_, job) in &mut live {
            work.append(&mut job.frames);
        }
        let started = Instant::now();
        let failed = |live: Vec<(usize, Job)>, e: String| {
            self.stats.model_errors_total.fetch_add(1, Ordering::Relaxed);
            live.into_iter().map(|(i, job)| (i, (job, Err(EngineError::Model(e.clone()))))).collect()
        };
        let (frames, detections, detector_ms) = match self.detect_boxes(detector, work) {
            Ok(d) => d,
            Err(e) => {
                tracing::error!(error = %e, "detector run failed");
                return failed(live, e);
            }
        };
        let result = self.embed_chunks(embedder, &frames);
        let model_ms = started.elapsed().as_secs_f64() * 1e3;
        self.stats.batches_total.fetch_add(1, Ordering::Relaxed);
        self.stats.frames_total.fetch_add(frames.len() as u64, Ordering::Relaxed);
        self.stats.batch_size.observe(frames.len() as f64);
        self.stats.batch_seconds.observe(model_ms / 1e3);
        tracing::info!(jobs = live.len(), frames = frames.len(), skipped, model_ms = format!("{model_ms:.1}"), "batch");
        let vectors = match result {
            Ok(vectors) => vectors,
            Err(e) => {
                tracing::error!(error = %e, "model run failed");
                return failed(live, e.to_string());
            }
        };
        let mut it = vectors.into_iter();
        let mut dets = detections.into_iter().zip(detector_ms);
        live.into_iter()
            .zip(counts)
            .map(|((i, job), n)| {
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
                (i, (job, Ok(out)))
            })
            .collect()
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
            // Input is validated before it is queued; a panic here would still take a
            // model thread down with it, so it becomes an ordinary error instead.
            let run = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| embedder.embed(chunk)));
            out.extend(
                run.unwrap_or_else(|_| Err(candle_core::Error::Msg("the model panicked on this batch".into())))?,
            );
        }
        Ok(out)
    }
}
