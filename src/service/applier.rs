//! The applier: takes the model's results off the model threads and applies them, one
//! model batch at a time, on the engine's completing thread (its batch hook).
//!
//! A job's callback only parks its result here ([`Applier::park`]); once every job of the
//! batch has done so, the batch hook ([`Applier::flush`]) applies them in queue order,
//! which is each session's submission order:
//! 1. stage: per job, under its session's lock, build the mapper inputs and check them
//!    against the graph as it will be after the batch's earlier jobs of that session;
//! 2. commit: every staged job's frames in one store call ([`SessionStore::append_many`],
//!    one transaction and one fsync for the batch in redb: group commit);
//! 3. apply: per committed job, update its session's graph, publish the deltas, answer.
//!
//! Nothing is acknowledged before its commit; a job refused at any step leaves its session
//! unchanged and gets its error, the batch's other jobs go on.

use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

use tokio::sync::oneshot;

use crate::engine::{Engine, Histogram, JobOutput};
use crate::graph::mapper::{FrameInput, MapperError};
use crate::model::embedder::PreparedFrame;
use crate::model::preprocess::{box_to_model_space, BoxSource};
use crate::pipeline::{mapper_input, Detection};
use crate::service::delta::{DetectionOut, FrameDelta};
use crate::service::entry::{LiveSession, SessionEntry};
use crate::service::error::ServiceError;
use crate::service::session::{now_ms, Session};
use crate::store::{Append, RestoredSession, SessionStore, SnapshotPolicy, StoreError};

/// What a submitted job resolves to.
pub type Applied = Result<Vec<FrameDelta>, ServiceError>;

/// What the applier needs of a frame besides its vectors: id, image size, uploaded
/// detections, model-space boxes, preview.
pub(crate) type FrameMeta = (String, (u32, u32), Vec<Detection>, PreparedFrame, Option<Vec<u8>>);

/// A job whose model run succeeded, waiting for the end of its batch.
pub(crate) struct Parked {
    pub entry: Arc<SessionEntry>,
    pub metas: Vec<FrameMeta>,
    pub out: JobOutput,
    pub reply: oneshot::Sender<Applied>,
}

/// The jobs of the batch being completed, and what the commits cost.
#[derive(Default)]
pub struct Applier {
    parked: Mutex<Vec<Parked>>,
    commits: CommitStats,
}

/// The service's parts a flush works with.
pub(crate) struct ApplyContext<'a> {
    pub store: &'a Arc<dyn SessionStore>,
    pub snapshots: SnapshotPolicy,
    pub engine: &'a Engine,
    /// Frames applied since start, all sessions.
    pub frames_applied: &'a AtomicU64,
    /// Unloads a copy of a session (one that cannot be rebuilt from the store, or that may
    /// differ from it), unless a newer copy has replaced it.
    pub forget: &'a dyn Fn(&SessionEntry) -> bool,
}

/// Group commits: how many, how many frames, how long (for `/metrics`).
pub struct CommitStats {
    pub commits_total: AtomicU64,
    pub frames_total: AtomicU64,
    pub seconds: Histogram,
}

impl Default for CommitStats {
    fn default() -> Self {
        CommitStats {
            commits_total: AtomicU64::new(0),
            frames_total: AtomicU64::new(0),
            seconds: Histogram::new(&[0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 1.0]),
        }
    }
}

impl CommitStats {
    fn observe(&self, seconds: f64, frames: usize) {
        self.commits_total.fetch_add(1, Ordering::Relaxed);
        self.frames_total.fetch_add(frames as u64, Ordering::Relaxed);
        self.seconds.observe(seconds);
    }
}

/// A job checked and ready to be stored.
struct Staged {
    entry: Arc<SessionEntry>,
    first_seq: u64,
    inputs: Vec<FrameInput>,
    thumbnails: Vec<Option<Vec<u8>>>,
    detections: Vec<Vec<DetectionOut>>,
    out: JobOutput,
    reply: oneshot::Sender<Applied>,
}

impl Applier {
    /// Called from a job's callback: keeps the result for the batch's flush.
    pub(crate) fn park(&self, job: Parked) {
        self.parked.lock().unwrap_or_else(|e| e.into_inner()).push(job);
    }

    pub fn commits(&self) -> &CommitStats {
        &self.commits
    }

    /// The batch hook: applies the parked jobs, in the order they were parked.
    pub(crate) fn flush(&self, state: &ApplyContext<'_>) {
        let jobs = std::mem::take(&mut *self.parked.lock().unwrap_or_else(|e| e.into_inner()));
        if jobs.is_empty() {
            return;
        }
        let staged = stage_all(state, jobs);
        let stored = commit(state.store.as_ref(), &self.commits, &staged);
        let mut reloaded: Vec<Arc<SessionEntry>> = Vec::new();
        for (mut job, stored) in staged.into_iter().zip(stored) {
            let reply = match stored {
                Ok(()) if reloaded.iter().any(|e| Arc::ptr_eq(e, &job.entry)) => {
                    // An earlier job of this batch reloaded the session from the store, and
                    // the store has this one's frames too: they are in the reloaded graph.
                    Err(ServiceError::Internal("the session was reloaded from the store while these frames were applied; they are stored, read the graph".into()))
                }
                Ok(()) => apply(state, &mut job, &mut reloaded),
                Err(e) => {
                    tracing::error!(session = %job.entry.id, error = %e, "storing frames failed; nothing was applied");
                    forget_if_shared(state, &job.entry);
                    Err(ServiceError::Store(e))
                }
            };
            // The client may have gone; the frames are applied either way.
            let _ = job.reply.send(reply);
        }
    }
}

/// A failed write to a shared store may have lost the lease, or failed at a commit whose
/// outcome is unknown: this copy may now differ from the store, so it is dropped, and the
/// next request restores the session from the store (or finds its new owner). The embedded
/// store keeps the session served, unchanged, while it recovers.
fn forget_if_shared(state: &ApplyContext<'_>, copy: &SessionEntry) {
    if state.store.leases().is_some() {
        (state.forget)(copy);
    }
}

fn stage_all(state: &ApplyContext<'_>, jobs: Vec<Parked>) -> Vec<Staged> {
    // Per session in this batch: the inputs staged before (to check the next job against).
    let mut earlier: HashMap<*const SessionEntry, Vec<FrameInput>> = HashMap::new();
    let mut staged = Vec::with_capacity(jobs.len());
    for job in jobs {
        let key = Arc::as_ptr(&job.entry);
        let prior = earlier.entry(key).or_default();
        match stage(state, job, prior) {
            Ok(s) => {
                prior.extend(s.inputs.iter().cloned());
                staged.push(s);
            }
            Err((reply, e)) => {
                let _ = reply.send(Err(e));
            }
        }
    }
    staged
}

type Refused = (oneshot::Sender<Applied>, ServiceError);

/// Builds the job's mapper inputs and checks them, after `prior` (the batch's earlier
/// staged frames of the same session). Records the session's model first when needed.
fn stage(state: &ApplyContext<'_>, job: Parked, prior: &[FrameInput]) -> Result<Staged, Refused> {
    let Parked { entry, mut metas, mut out, reply } = job;
    let mut live = entry.lock();
    // Released now, not once applied: a re-sent copy that gets in before this job is applied
    // is refused at its own stage (the graph then has the frame, 409), or applied if this
    // job fails to commit, so the frame is neither doubled nor lost.
    entry.release(&mut live, metas.iter().map(|(id, ..)| id.as_str()));
    if out.vectors.len() != metas.len() {
        let e = format!("model returned {} results for {} frames", out.vectors.len(), metas.len());
        return Err((reply, ServiceError::Internal(e)));
    }
    let detections = detector_boxes(&mut metas, &out);
    let inputs: Vec<FrameInput> = metas
        .iter()
        .zip(std::mem::take(&mut out.vectors))
        .map(|((id, size, dets, boxes, _), v)| mapper_input(id, *size, dets, boxes, v))
        .collect();
    let first_seq = (live.session.mapper().places().len() + prior.len()) as u64;
    // Checked before anything is stored: a store that then refuses (full disk, I/O error)
    // leaves the graph untouched, so the session stays served, unchanged, while the store
    // recovers.
    let checked = if prior.is_empty() {
        live.session.mapper().check(&inputs)
    } else {
        let all: Vec<FrameInput> = prior.iter().chain(&inputs).cloned().collect();
        live.session.mapper().check(&all)
    };
    if let Err(e) = checked {
        return Err((reply, to_service(e)));
    }
    if let Err(e) = record_model(state, &entry.id, &mut live.session) {
        drop(live);
        forget_if_shared(state, &entry);
        return Err((reply, e));
    }
    drop(live);
    let thumbnails = metas.into_iter().map(|(.., t)| t).collect();
    Ok(Staged { entry, first_seq, inputs, thumbnails, detections, out, reply })
}

/// For frames whose boxes the detector found: their boxes and detections in place of the
/// (empty) uploaded ones. Returns every frame's detections as answered.
fn detector_boxes(metas: &mut [FrameMeta], out: &JobOutput) -> Vec<Vec<DetectionOut>> {
    let mut answers = Vec::with_capacity(metas.len());
    for ((_, size, dets, boxes, _), found) in metas.iter_mut().zip(&out.detections) {
        let names: Vec<Option<String>> = match found {
            Some(found) => {
                // The engine scaled the same boxes the same way for the embedder.
                let (w, h) = (size.0 as usize, size.1 as usize);
                boxes.boxes_224 = found.iter().map(|d| box_to_model_space(d.bbox, w, h, BoxSource::Detector)).collect();
                *dets = found.iter().map(|d| Detection::from_detector(d.bbox, d.score, &d.label)).collect();
                found.iter().map(|d| Some(d.label.clone())).collect()
            }
            None => vec![None; dets.len()],
        };
        answers.push(
            dets.iter()
                .zip(names)
                .map(|(d, label_name)| DetectionOut { bbox: d.bbox, score: d.score, label: d.label, label_name })
                .collect(),
        );
    }
    answers
}

fn to_service(e: MapperError) -> ServiceError {
    match e {
        MapperError::DuplicateFrame { frame_id } => ServiceError::DuplicateFrame(frame_id),
        other => ServiceError::Model(other.to_string()),
    }
}

/// The batch's frames, with their previews, durable in one store call.
fn commit(store: &dyn SessionStore, stats: &CommitStats, staged: &[Staged]) -> Vec<Result<(), StoreError>> {
    let now = now_ms();
    let thumbnails: Vec<Vec<Option<&[u8]>>> =
        staged.iter().map(|s| s.thumbnails.iter().map(|t| t.as_deref()).collect()).collect();
    let appends: Vec<Append<'_>> = staged
        .iter()
        .zip(&thumbnails)
        .map(|(s, t)| Append {
            id: &s.entry.id,
            first_seq: s.first_seq,
            frames: &s.inputs,
            thumbnails: t,
            now_ms: now,
            fence: s.entry.fence,
        })
        .collect();
    if appends.is_empty() {
        return Vec::new();
    }
    let started = std::time::Instant::now();
    let results = store.append_many(&appends);
    stats.observe(started.elapsed().as_secs_f64(), appends.iter().map(|a| a.frames.len()).sum());
    results
}

/// Applies one committed job to its session and publishes its deltas.
fn apply(state: &ApplyContext<'_>, job: &mut Staged, reloaded: &mut Vec<Arc<SessionEntry>>) -> Applied {
    let entry = &job.entry;
    let mut live = entry.lock();
    let first_seq = live.session.mapper().places().len() as u64;
    let deltas = match live.session.apply(std::mem::take(&mut job.inputs)) {
        Ok(deltas) => deltas,
        Err(e) => {
            // Stored but refused after the check passed (an assignment failure): the store
            // is the truth, so the graph is rebuilt from it.
            tracing::error!(session = %entry.id, error = %e, "stored frames could not be applied; reloading the session");
            match reload(state, &entry.id) {
                Ok(session) => live.session = session,
                Err(reload) => {
                    tracing::error!(session = %entry.id, error = %reload, "cannot reload the session from the store; unloading it");
                    (state.forget)(entry);
                }
            }
            reloaded.push(entry.clone());
            return Err(to_service(e));
        }
    };
    if state.snapshots.due(first_seq, first_seq + deltas.len() as u64) {
        snapshot_in_background(state, entry, &live);
    }
    let out = &job.out;
    let n = deltas.len() as f64;
    live.session.stats.model_ms_total += out.model_ms * n;
    live.session.stats.queued_ms_total += out.queued_ms * n;
    state.frames_applied.fetch_add(deltas.len() as u64, Ordering::Relaxed);
    Ok(deltas
        .into_iter()
        .zip(std::mem::take(&mut job.detections))
        .map(|(d, dets)| {
            entry.events.push(|seq| FrameDelta::new(seq, d, dets, out.queued_ms, out.model_ms, out.batch_frames))
        })
        .collect())
}

/// A session created while the model was loading records it with its first frame, in
/// the store before the frame, so no restart can pair its vectors with another model.
fn record_model(state: &ApplyContext<'_>, id: &str, session: &mut Session) -> Result<(), ServiceError> {
    if session.config.model.is_some() || !session.mapper().places().is_empty() {
        return Ok(());
    }
    let Some(info) = state.engine.model_info() else { return Ok(()) };
    session.config.model = Some(info.identity.clone());
    state.store.update_meta(&session.store_meta()).map_err(|e| {
        session.config.model = None;
        tracing::error!(session = id, error = %e, "recording the session's model failed; nothing was applied");
        ServiceError::Store(e)
    })
}

fn reload(state: &ApplyContext<'_>, id: &str) -> Result<Session, StoreError> {
    let stored = state.store.load(id)?.ok_or_else(|| StoreError::SessionNotFound(id.to_string()))?;
    let (meta, last_active_ms) = (stored.meta.clone(), stored.last_active_ms);
    Session::restored(RestoredSession { meta, last_active_ms, mapper: stored.restore()? })
}

/// Encoding and writing a snapshot of an hour-long session takes about half a second, too
/// long for the applier; it gets a copy of the graph (a memcpy) and a thread of its own.
/// One at a time per session; a due point skipped while one runs is caught up at the
/// next. A failed snapshot loses nothing (the log is whole).
fn snapshot_in_background(state: &ApplyContext<'_>, entry: &SessionEntry, live: &LiveSession) {
    let busy = entry.snapshot_busy.clone();
    if busy.swap(true, Ordering::AcqRel) {
        return;
    }
    let (store, id, mapper) = (state.store.clone(), entry.id.clone(), live.session.mapper().clone());
    let spawned = std::thread::Builder::new().name("snapshot".into()).spawn(move || {
        if let Err(e) = store.save_snapshot(&id, &mapper) {
            tracing::warn!(session = %id, error = %e, "snapshot failed");
        }
        busy.store(false, Ordering::Release);
    });
    if let Err(e) = spawned {
        tracing::warn!(session = %entry.id, error = %e, "cannot start a snapshot thread");
        entry.snapshot_busy.store(false, Ordering::Release);
    }
}
