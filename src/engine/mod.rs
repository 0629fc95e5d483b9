//! The model runs on one dedicated `std::thread`, never on the async runtime.
//!
//! Requests enter a bounded queue: capacity is counted in frames with a semaphore, and a
//! full queue refuses at once ([`SubmitError::QueueFull`], answered 429) instead of
//! building a backlog. The worker takes what is queued, up to `max_batch` frames, runs one
//! [`Embedder::embed`](crate::model::embedder::Embedder::embed) call over frames of
//! possibly many sessions, and completes every job on the worker thread in queue order.
//!
//! Ordering: there is exactly one consumer and the queue is FIFO, so jobs complete in the
//! order they were submitted. A caller that submits a session's frames in arrival order and
//! applies them to the session in the job's completion callback (which runs on the worker,
//! see [`Engine::submit`]) therefore applies them in arrival order, however they were
//! batched with other sessions' frames.
//!
//! Abandoned work: a job whose reply receiver is gone (the client disconnected) is not run;
//! its callback still runs, with [`EngineError::Abandoned`], so the caller can release what
//! it reserved. Jobs can share a cancel flag (one streaming connection): once one of them is
//! skipped the later ones are skipped too, so a session never gets a later frame of a
//! stream without the earlier ones.

mod job;
pub mod stats;
mod worker;

use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::Instant;

use tokio::sync::{oneshot, watch, Semaphore};

use crate::model::aomsg::FrameVectors;
use crate::model::embedder::{Embedder, Mode, PreparedFrame};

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
}

/// What the loaded model is, reported once it has been loaded and warmed up.
#[derive(Clone, Debug, serde::Serialize)]
pub struct ModelInfo {
    pub mode: Mode,
    /// Length of place and object vectors.
    pub output_dim: usize,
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

/// The vectors of one job's frames (in its frame order) and how they were computed.
#[derive(Debug)]
pub struct JobOutput {
    pub vectors: Vec<FrameVectors>,
    /// Time from submission to the start of the model run.
    pub queued_ms: f64,
    /// Duration of the batch's model run(s) this job was part of.
    pub model_ms: f64,
    /// Frames in the batch (all sessions).
    pub batch_frames: usize,
}

/// Builds the model on the engine thread (so loading never blocks the runtime).
pub type Loader = Box<dyn FnOnce() -> anyhow::Result<Embedder> + Send + 'static>;

/// Handle to the model thread; cheap to share behind an `Arc`.
pub struct Engine {
    tx: std::sync::Mutex<Option<std::sync::mpsc::Sender<Job>>>,
    permits: Arc<Semaphore>,
    config: EngineConfig,
    status: watch::Receiver<EngineStatus>,
    stats: Arc<EngineStats>,
    thread: std::sync::Mutex<Option<std::thread::JoinHandle<()>>>,
}

impl Engine {
    /// Starts the model thread: load, warm up with one forward pass, then serve jobs.
    pub fn start(loader: Loader, config: EngineConfig) -> std::io::Result<Engine> {
        let config = EngineConfig { max_batch: config.max_batch.max(1), queue_capacity: config.queue_capacity.max(1) };
        let (tx, rx) = std::sync::mpsc::channel::<Job>();
        let (status_tx, status_rx) = watch::channel(EngineStatus::Loading);
        let stats = Arc::new(EngineStats::default());
        let worker = worker::Worker { rx, max_batch: config.max_batch, stats: stats.clone() };
        let thread =
            std::thread::Builder::new().name("msg-engine".into()).spawn(move || worker.run(loader, status_tx))?;
        Ok(Engine {
            tx: std::sync::Mutex::new(Some(tx)),
            permits: Arc::new(Semaphore::new(config.queue_capacity)),
            config,
            status: status_rx,
            stats,
            thread: std::sync::Mutex::new(Some(thread)),
        })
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

    /// Queues `frames` for one model run. If this returns `Ok`, `complete` runs on the
    /// engine thread exactly once, in submission order relative to every other job: with the vectors, or with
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
        match &*self.status.borrow() {
            EngineStatus::Ready(_) => {}
            EngineStatus::Loading => return Err(SubmitError::NotReady),
            EngineStatus::Failed(msg) => return Err(SubmitError::Failed(msg.clone())),
        }
        let n = frames.len().max(1);
        if n > self.config.queue_capacity {
            return Err(SubmitError::TooManyFrames { frames: n, capacity: self.config.queue_capacity });
        }
        let permit = self
            .permits
            .clone()
            .try_acquire_many_owned(n as u32)
            .map_err(|_| SubmitError::QueueFull { capacity: self.config.queue_capacity })?;
        let (tx, rx) = oneshot::channel();
        let job = Job::new(frames, Box::new(Reply { tx, complete }), cancel, permit, Instant::now());
        let guard = self.tx.lock().unwrap_or_else(|e| e.into_inner());
        let sender = guard.as_ref().ok_or(SubmitError::Stopped)?;
        // The worker has gone: the job is handed back and dropped unrun, callback included.
        sender.send(job).map_err(|e| {
            e.0.discard();
            SubmitError::Stopped
        })?;
        Ok(rx)
    }

    /// Stops accepting jobs, lets the worker finish what is queued, and joins it.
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
