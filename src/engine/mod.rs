//! The model runs on dedicated `std::thread`s, never on the async runtime.
//!
//! Requests enter a bounded queue: capacity is counted in frames with a semaphore, and a
//! full queue refuses at once ([`SubmitError::QueueFull`], answered 429) instead of
//! building a backlog. A model thread takes what is queued, up to `max_batch` frames, and
//! runs one [`Embedder::embed`](crate::model::embedder::Embedder::embed) call over frames of
//! possibly many sessions. With `workers` > 1 several model threads do so at once, sharing
//! one copy of the weights, each on its share of the cores.
//!
//! The model threads only run the model. Finished batches go to one completing thread (the
//! one that loaded the model), which runs the jobs' callbacks in queue order and then the
//! batch hooks ([`Engine::on_batch_done`]).
//!
//! Ordering: batches are formed under one lock and numbered in queue order, and the
//! completing thread releases them by number, so jobs complete in the order they were
//! submitted, however many model threads ran them. A caller that submits a session's
//! frames in arrival order and takes them in completion order therefore applies them in
//! arrival order, however they were batched with other sessions' frames.
//!
//! Abandoned work: a job whose reply receiver is gone (the client disconnected) is not run,
//! and one whose client goes while it runs is not completed with its result; either way its
//! callback still runs, with [`EngineError::Abandoned`], so the caller can release what it
//! reserved. Jobs can share a cancel flag (one streaming connection): once one of them is
//! skipped the later ones are skipped too, so a session never gets a later frame of a
//! stream without the earlier ones.

mod job;
pub mod stats;
mod worker;

use std::sync::atomic::AtomicBool;
use std::sync::{Arc, RwLock};
use std::time::Instant;

use tokio::sync::{oneshot, watch, Semaphore};

use crate::model::aomsg::FrameVectors;
use crate::model::detector::{Detection, Detector, DetectorSettings};
use crate::model::embedder::{Embedder, Mode, PreparedFrame};
use crate::model::preprocess::RgbFrame;

pub use job::CancelFlag;
use job::{Job, Reply};
pub use stats::{EngineStats, Histogram};

/// Queue and batching limits.
#[derive(Clone, Copy, Debug)]
pub struct EngineConfig {
    /// Most frames per `embed` call.
    pub max_batch: usize,
    /// Most frames queued or running at once.
    pub queue_capacity: usize,
    /// Model threads running batches at once (one copy of the weights).
    pub workers: usize,
}

impl EngineConfig {
    /// `workers` model threads; [`DEFAULT_WORKERS`] is what the measurement chose.
    pub fn new(max_batch: usize, queue_capacity: usize) -> EngineConfig {
        EngineConfig { max_batch, queue_capacity, workers: DEFAULT_WORKERS }
    }
}

/// Model threads by default (`--workers`): see the README's Performance section.
pub const DEFAULT_WORKERS: usize = 1;

type BatchHook = Box<dyn Fn() + Send + Sync>;

/// Callbacks run on the completing thread after each batch's job callbacks.
#[derive(Clone, Default)]
pub(crate) struct BatchHooks(Arc<RwLock<Vec<BatchHook>>>);

impl BatchHooks {
    fn add(&self, hook: BatchHook) {
        self.0.write().unwrap_or_else(|e| e.into_inner()).push(hook);
    }

    fn batch_done(&self) {
        for hook in self.0.read().unwrap_or_else(|e| e.into_inner()).iter() {
            hook();
        }
    }
}

/// A frame whose boxes come from the detector: the decoded image it runs on and what to look
/// for. Its boxes replace the frame's (empty) `boxes_224` before the embedder runs.
pub struct DetectRequest {
    pub image: RgbFrame,
    pub settings: Arc<DetectorSettings>,
}

/// One frame of a job.
pub struct EngineFrame {
    pub prepared: PreparedFrame,
    pub detect: Option<DetectRequest>,
}

impl From<PreparedFrame> for EngineFrame {
    fn from(prepared: PreparedFrame) -> EngineFrame {
        EngineFrame { prepared, detect: None }
    }
}

/// The detector's dimensions, for `/info`.
#[derive(Clone, Debug)]
pub struct DetectorInfo {
    pub backbone_embed_dim: usize,
    pub backbone_depths: Vec<usize>,
    pub text_hidden_size: usize,
    pub d_model: usize,
    pub encoder_layers: usize,
    pub decoder_layers: usize,
    pub num_queries: usize,
    /// Shortest image edge it resizes to (`--detector-size`).
    pub shortest_edge: usize,
}

/// What the loaded model is, reported once it has been loaded and warmed up.
#[derive(Clone, Debug, serde::Serialize)]
pub struct ModelInfo {
    pub mode: Mode,
    /// Length of place and object vectors.
    pub output_dim: usize,
    /// Weights digest, mode and vector size: what sessions record and check.
    pub identity: crate::model::embedder::ModelIdentity,
    pub backbone_hidden_size: usize,
    pub backbone_layers: usize,
    pub backbone_heads: usize,
    pub patch_size: usize,
    /// AoMSG decoder dimensions (aomsg mode only).
    pub decoder: Option<crate::model::aomsg::AomsgConfig>,
    pub load_ms: u64,
    pub warmup_ms: u64,
}

/// Where the model thread stands.
#[derive(Clone, Debug)]
pub enum EngineStatus {
    Loading,
    Ready(Arc<ModelInfo>),
    Failed(String),
}

#[derive(Clone, Debug, thiserror::Error)]
pub enum EngineError {
    #[error("the client went away before the model ran; the frames were not applied")]
    Abandoned,
    #[error("model run failed: {0}")]
    Model(String),
    #[error("the engine stopped before the job ran")]
    Stopped,
}

#[derive(Clone, Debug, thiserror::Error)]
pub enum SubmitError {
    #[error("the model is not ready yet")]
    NotReady,
    #[error("model loading failed: {0}")]
    Failed(String),
    #[error("the queue is full ({capacity} frames); retry later")]
    QueueFull { capacity: usize },
    #[error("{frames} frames in one request, more than the queue holds ({capacity})")]
    TooManyFrames { frames: usize, capacity: usize },
    #[error("the engine has stopped")]
    Stopped,
}

/// Queue slots reserved for one job ([`Engine::queue_room`]); given back when dropped unused.
pub struct QueueRoom {
    permit: tokio::sync::OwnedSemaphorePermit,
    frames: usize,
}

/// The vectors of one job's frames (in its frame order) and how they were computed.
#[derive(Debug)]
pub struct JobOutput {
    pub vectors: Vec<FrameVectors>,
    /// Per frame: the detector's boxes (original pixels), for frames that asked for them.
    pub detections: Vec<Option<Vec<Detection>>>,
    /// Detector time of this job's frames.
    pub detector_ms: f64,
    /// Time from submission to the start of the model run.
    pub queued_ms: f64,
    /// Duration of the batch's model run(s) this job was part of.
    pub model_ms: f64,
    /// Frames in the batch (all sessions).
    pub batch_frames: usize,
}

/// Builds the model on the engine thread (so loading never blocks the runtime).
pub type Loader = Box<dyn FnOnce() -> anyhow::Result<Embedder> + Send + 'static>;
/// Builds the detector, on a thread of its own: its download and load (hundreds of MB) do
/// not hold up the embedder's readiness.
pub type DetectorLoader = Box<dyn FnOnce() -> anyhow::Result<Detector> + Send + 'static>;

/// Where the detector stands.
#[derive(Clone, Debug, PartialEq)]
pub enum DetectorStatus {
    /// The server runs without one (`--detector off`).
    Off,
    Loading,
    Ready,
    Failed(String),
}

/// Handle to the model thread; cheap to share behind an `Arc`.
pub struct Engine {
    tx: std::sync::Mutex<Option<std::sync::mpsc::Sender<Job>>>,
    permits: Arc<Semaphore>,
    config: EngineConfig,
    status: watch::Receiver<EngineStatus>,
    stats: Arc<EngineStats>,
    thread: std::sync::Mutex<Option<std::thread::JoinHandle<()>>>,
    /// Set once the detector has loaded and warmed up: the worker runs it, the service checks
    /// prompts against its tokenizer.
    detector: Arc<std::sync::OnceLock<Arc<Detector>>>,
    detector_status: Arc<std::sync::RwLock<DetectorStatus>>,
    hooks: BatchHooks,
}

impl Engine {
    /// Starts the model thread: load, warm up with one forward pass, then serve jobs.
    pub fn start(loader: Loader, config: EngineConfig) -> std::io::Result<Engine> {
        Engine::start_with_detector(loader, None, config)
    }

    /// [`Engine::start`], and the detector loaded beside it (when given) on a thread of its
    /// own; frames that need it wait in the same queue once it is ready.
    pub fn start_with_detector(
        loader: Loader,
        detector_loader: Option<DetectorLoader>,
        config: EngineConfig,
    ) -> std::io::Result<Engine> {
        let config = EngineConfig {
            max_batch: config.max_batch.max(1),
            queue_capacity: config.queue_capacity.max(1),
            workers: config.workers.max(1),
        };
        let (tx, rx) = std::sync::mpsc::channel::<Job>();
        let (status_tx, status_rx) = watch::channel(EngineStatus::Loading);
        let stats = Arc::new(EngineStats::default());
        let detector: Arc<std::sync::OnceLock<Arc<Detector>>> = Arc::new(std::sync::OnceLock::new());
        let detector_status = Arc::new(std::sync::RwLock::new(match detector_loader {
            Some(_) => DetectorStatus::Loading,
            None => DetectorStatus::Off,
        }));
        if let Some(load) = detector_loader {
            let (slot, status) = (detector.clone(), detector_status.clone());
            std::thread::Builder::new().name("msg-detector-load".into()).spawn(move || {
                let set = |s: DetectorStatus| *status.write().unwrap_or_else(|e| e.into_inner()) = s;
                match load_detector(load) {
                    Ok(d) => {
                        let _ = slot.set(Arc::new(d));
                        set(DetectorStatus::Ready);
                    }
                    Err(e) => {
                        tracing::error!(error = %e, "the detector could not be loaded; sessions with model boxes are refused");
                        set(DetectorStatus::Failed(e));
                    }
                }
            })?;
        }
        let hooks = BatchHooks::default();
        let shared = Arc::new(worker::Shared {
            rx: std::sync::Mutex::new(worker::BatchQueue { rx, next: 0 }),
            max_batch: config.max_batch,
            stats: stats.clone(),
            detector: detector.clone(),
            hooks: hooks.clone(),
        });
        let workers = config.workers;
        let thread = std::thread::Builder::new()
            .name("msg-engine".into())
            .spawn(move || worker::run(shared, workers, loader, status_tx))?;
        Ok(Engine {
            tx: std::sync::Mutex::new(Some(tx)),
            permits: Arc::new(Semaphore::new(config.queue_capacity)),
            config,
            status: status_rx,
            stats,
            thread: std::sync::Mutex::new(Some(thread)),
            detector,
            detector_status,
            hooks,
        })
    }

    /// Runs `hook` on the completing thread after the callbacks of every batch (jobs of
    /// one batch complete together, then the hook): for callers that group per batch.
    pub fn on_batch_done(&self, hook: impl Fn() + Send + Sync + 'static) {
        self.hooks.add(Box::new(hook));
    }

    pub fn config(&self) -> EngineConfig {
        self.config
    }

    pub fn status(&self) -> EngineStatus {
        self.status.borrow().clone()
    }

    pub fn model_info(&self) -> Option<Arc<ModelInfo>> {
        match &*self.status.borrow() {
            EngineStatus::Ready(info) => Some(info.clone()),
            _ => None,
        }
    }

    /// Waits until the model is loaded and warmed up (or failed to).
    pub async fn wait_ready(&self) -> Result<Arc<ModelInfo>, SubmitError> {
        let mut rx = self.status.clone();
        loop {
            match &*rx.borrow_and_update() {
                EngineStatus::Ready(info) => return Ok(info.clone()),
                EngineStatus::Failed(msg) => return Err(SubmitError::Failed(msg.clone())),
                EngineStatus::Loading => {}
            }
            if rx.changed().await.is_err() {
                return Err(SubmitError::Stopped);
            }
        }
    }

    /// Frames queued or running now.
    pub fn queue_depth(&self) -> usize {
        self.config.queue_capacity - self.permits.available_permits().min(self.config.queue_capacity)
    }

    pub fn stats(&self) -> &EngineStats {
        &self.stats
    }

    /// The loaded detector (None while loading, or when the server runs none).
    pub fn detector(&self) -> Option<Arc<Detector>> {
        self.detector.get().cloned()
    }

    /// The loaded detector's dimensions.
    pub fn detector_info(&self) -> Option<DetectorInfo> {
        let d = self.detector.get()?;
        let cfg = d.model().config();
        Some(DetectorInfo {
            backbone_embed_dim: cfg.backbone_config.embed_dim,
            backbone_depths: cfg.backbone_config.depths.clone(),
            text_hidden_size: cfg.text_config.hidden_size,
            d_model: cfg.d_model,
            encoder_layers: cfg.encoder_layers,
            decoder_layers: cfg.decoder_layers,
            num_queries: cfg.num_queries,
            shortest_edge: d.model().image_processor_config().shortest_edge,
        })
    }

    pub fn detector_status(&self) -> DetectorStatus {
        self.detector_status.read().unwrap_or_else(|e| e.into_inner()).clone()
    }

    /// Queues `frames` for one model run. If this returns `Ok`, `complete` runs on the
    /// completing thread exactly once, in submission order relative to every other job
    /// (keep it short: it holds up every later job): with the vectors, or with
    /// the reason the job did not run. Its result is sent to the returned receiver; drop
    /// the receiver to abandon the job (it is then skipped if it has not started).
    pub fn submit<T, F>(
        &self,
        frames: Vec<PreparedFrame>,
        cancel: Option<CancelFlag>,
        complete: F,
    ) -> Result<oneshot::Receiver<T>, SubmitError>
    where
        T: Send + 'static,
        F: FnOnce(Result<JobOutput, EngineError>) -> T + Send + 'static,
    {
        self.submit_frames(frames.into_iter().map(EngineFrame::from).collect(), cancel, complete)
    }

    /// [`Engine::submit`] for frames of which some need the detector first.
    pub fn submit_frames<T, F>(
        &self,
        frames: Vec<EngineFrame>,
        cancel: Option<CancelFlag>,
        complete: F,
    ) -> Result<oneshot::Receiver<T>, SubmitError>
    where
        T: Send + 'static,
        F: FnOnce(Result<JobOutput, EngineError>) -> T + Send + 'static,
    {
        let n = self.admissible(frames.len())?;
        let permit = self
            .permits
            .clone()
            .try_acquire_many_owned(n as u32)
            .map_err(|_| SubmitError::QueueFull { capacity: self.config.queue_capacity })?;
        self.submit_reserved(QueueRoom { permit, frames: n }, frames, cancel, complete)
    }

    /// Waits until the queue has room for `frames` more and reserves it: for a stream,
    /// whose later messages must not overtake a refused one, so it waits where a single
    /// request is refused at once (429).
    pub async fn queue_room(&self, frames: usize) -> Result<QueueRoom, SubmitError> {
        let n = self.admissible(frames)?;
        let permit = self.permits.clone().acquire_many_owned(n as u32).await.map_err(|_| SubmitError::Stopped)?;
        Ok(QueueRoom { permit, frames: n })
    }

    /// [`Engine::submit_frames`] into room reserved by [`Engine::queue_room`] (for as many
    /// frames as `frames` holds).
    pub fn submit_reserved<T, F>(
        &self,
        room: QueueRoom,
        frames: Vec<EngineFrame>,
        cancel: Option<CancelFlag>,
        complete: F,
    ) -> Result<oneshot::Receiver<T>, SubmitError>
    where
        T: Send + 'static,
        F: FnOnce(Result<JobOutput, EngineError>) -> T + Send + 'static,
    {
        // The queue depth counts permits: a job must hold one per frame.
        debug_assert_eq!(room.frames, frames.len().max(1), "queue room reserved for another frame count");
        let (tx, rx) = oneshot::channel();
        let job = Job::new(frames, Box::new(Reply { tx, complete }), cancel, room.permit, Instant::now());
        let guard = self.tx.lock().unwrap_or_else(|e| e.into_inner());
        let sender = guard.as_ref().ok_or(SubmitError::Stopped)?;
        // The worker has gone: the job is handed back and dropped unrun, callback included.
        sender.send(job).map_err(|e| {
            e.0.discard();
            SubmitError::Stopped
        })?;
        Ok(rx)
    }

    /// The queue slots `frames` frames take, when the engine takes jobs and they fit at all.
    fn admissible(&self, frames: usize) -> Result<usize, SubmitError> {
        match &*self.status.borrow() {
            EngineStatus::Ready(_) => {}
            EngineStatus::Loading => return Err(SubmitError::NotReady),
            EngineStatus::Failed(msg) => return Err(SubmitError::Failed(msg.clone())),
        }
        let n = frames.max(1);
        if n > self.config.queue_capacity {
            return Err(SubmitError::TooManyFrames { frames: n, capacity: self.config.queue_capacity });
        }
        Ok(n)
    }

    /// Stops accepting jobs, lets the model threads finish what is queued, completes it,
    /// and joins them.
    pub fn shutdown(&self) {
        self.tx.lock().unwrap_or_else(|e| e.into_inner()).take();
        if let Some(handle) = self.thread.lock().unwrap_or_else(|e| e.into_inner()).take() {
            if handle.join().is_err() {
                tracing::error!("engine thread panicked");
            }
        }
    }
}

/// A new cancel flag to share between the jobs of one connection.
pub fn cancel_flag() -> CancelFlag {
    Arc::new(AtomicBool::new(false))
}

/// Loads and warms up the detector (one small grey frame through the whole model, so a
/// shape problem shows now rather than at a client's first frame).
fn load_detector(load: DetectorLoader) -> Result<Detector, String> {
    let started = Instant::now();
    let detector = load().map_err(|e| format!("{e:#}"))?;
    let grey = RgbFrame::new(64, 48, vec![128; 64 * 48 * 3]);
    detector.detect(&[&grey], &DetectorSettings::default()).map_err(|e| format!("detector warm-up failed: {e}"))?;
    tracing::info!(ms = started.elapsed().as_millis() as u64, "detector ready");
    Ok(detector)
}
