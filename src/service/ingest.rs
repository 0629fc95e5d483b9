//! From uploaded frames to applied graph deltas, shared by every upload route:
//! 1. `check_frames`: admit the request from its frame count and image headers, then
//!    decode every image (a few at a time across all requests, off the async workers) and
//!    validate every box before anything is queued, so one bad frame leaves the session
//!    unchanged;
//! 2. `submit`: reserve the frame ids (duplicates -> 409) and queue the frames as one
//!    engine job;
//! 3. the job's completion, on the engine thread in queue order, applies the frames to the
//!    session's mapper and publishes the deltas.

use std::collections::HashSet;
use std::sync::atomic::Ordering;
use std::sync::Arc;

use tokio::sync::oneshot;

use crate::engine::{CancelFlag, DetectRequest, EngineError, EngineFrame, JobOutput, SubmitError};
use crate::graph::frame_id::check_frame_id;
use crate::graph::mapper::{FrameInput, MapperError};
use crate::model::aomsg::FrameVectors;
use crate::model::embedder::PreparedFrame;
use crate::model::preprocess::{box_to_model_space, decode_image, probe_image, BoxSource, PreprocessError};
use crate::pipeline::{mapper_input, validate_detections, Detection, FrameSubmission};
use crate::service::admission;
use crate::service::delta::{DetectionOut, FrameDelta};
use crate::service::error::ServiceError;
use crate::service::limits::Limits;
use crate::service::registry::{LiveSession, Service, SessionEntry};
use crate::service::session::{now_ms, FrameBoxes, Session};
use crate::service::thumbnail::{make_thumbnail, THUMBNAIL_MAX_SIDE};
use crate::store::{RestoredSession, StoreError};

/// A frame as uploaded: encoded image bytes and detections in original pixels.
pub struct RawFrame {
    pub frame_id: String,
    pub image: Vec<u8>,
    pub detections: Vec<Detection>,
}

/// A validated frame: what the mapper needs afterwards, and the model input.
pub struct CheckedFrame {
    pub frame_id: String,
    pub image_size: (u32, u32),
    pub detections: Vec<Detection>,
    pub prepared: PreparedFrame,
    /// Small JPEG for the web viewer, stored with the frame.
    pub thumbnail: Option<Vec<u8>>,
    /// The decoded image and what to look for, when the detector finds the boxes.
    pub detect: Option<DetectRequest>,
}

/// JPEG decoders fill a file cut short with grey and report success, which would feed the
/// model a half-grey frame; a JPEG must carry its end-of-image marker (trailing padding
/// after it is tolerated).
fn check_jpeg_complete(bytes: &[u8]) -> Result<(), PreprocessError> {
    const TRAILER_WINDOW: usize = 4096;
    if !bytes.starts_with(&[0xFF, 0xD8, 0xFF]) {
        return Ok(());
    }
    let tail = &bytes[bytes.len().saturating_sub(TRAILER_WINDOW)..];
    if tail.windows(2).any(|w| w == [0xFF, 0xD9]) {
        Ok(())
    } else {
        Err(PreprocessError::Decode("the JPEG is truncated (no end-of-image marker)".into()))
    }
}

/// What can be refused from the encoded bytes alone: truncation, format, size.
fn admit_image(raw: &RawFrame, limits: &Limits) -> Result<(), ServiceError> {
    check_jpeg_complete(&raw.image).map_err(|e| ServiceError::from_image(&raw.frame_id, e))?;
    probe_image(&raw.image, limits.max_pixels).map_err(|e| ServiceError::from_image(&raw.frame_id, e))?;
    Ok(())
}

fn check_one(raw: RawFrame, limits: &Limits, boxes: &FrameBoxes) -> Result<CheckedFrame, ServiceError> {
    let image = decode_image(&raw.image, limits.max_pixels).map_err(|e| ServiceError::from_image(&raw.frame_id, e))?;
    validate_detections(&raw.detections, image.width, image.height, limits.max_boxes)
        .map_err(|e| ServiceError::from_detections(&raw.frame_id, e))?;
    let box_source = match boxes {
        FrameBoxes::Client(source) => *source,
        FrameBoxes::Detector(_) if !raw.detections.is_empty() => {
            return Err(ServiceError::BoxesFromDetector(raw.frame_id));
        }
        FrameBoxes::Detector(_) => BoxSource::Detector,
    };
    let submission = FrameSubmission { frame_id: raw.frame_id, image, detections: raw.detections, box_source };
    let prepared = submission.prepare();
    // A thumbnail that cannot be encoded only costs the viewer a placeholder.
    let thumbnail = make_thumbnail(&submission.image, THUMBNAIL_MAX_SIDE).ok();
    let image_size = submission.image_size();
    let detect = match boxes {
        FrameBoxes::Detector(settings) => Some(DetectRequest { image: submission.image, settings: settings.clone() }),
        FrameBoxes::Client(_) => None,
    };
    Ok(CheckedFrame {
        image_size,
        frame_id: submission.frame_id,
        detections: submission.detections,
        prepared,
        thumbnail,
        detect,
    })
}

fn check_ids(frames: &[RawFrame]) -> Result<(), ServiceError> {
    let mut seen = HashSet::new();
    for f in frames {
        // Every upload route comes through here, so this is the one place the rule is
        // enforced; ids end up verbatim in every export.
        check_frame_id(&f.frame_id).map_err(|e| ServiceError::InvalidRequest(format!("{e}: {:?}", f.frame_id)))?;
        if !seen.insert(f.frame_id.as_str()) {
            return Err(ServiceError::DuplicateFrame(f.frame_id.clone()));
        }
    }
    Ok(())
}

/// Refuses at once (429) when the queue has no room for `frames` more, before the body is
/// read or any image decoded: under overload a refusal must cost next to nothing, or the
/// refusals themselves eat the CPU the model needs (measured: with 32 clients retrying
/// on a full queue, decoding before refusing cut throughput several-fold). The check is
/// advisory (the queue may fill meanwhile); `submit` remains the authority.
pub fn shed_when_full(state: &Service, frames: usize) -> Result<(), ServiceError> {
    let capacity = state.engine.config().queue_capacity;
    if state.engine.queue_depth() + frames > capacity && frames <= capacity {
        return Err(ServiceError::from(SubmitError::QueueFull { capacity }));
    }
    Ok(())
}

/// The most frames one request may carry (413 beyond, before anything is decoded).
pub fn request_frame_limit(state: &Service) -> usize {
    admission::request_frame_limit(state.limits.max_request_frames, state.engine.config().queue_capacity)
}

/// Admits a request (the session's model is the server's, frame count, ids, every image
/// header), then decodes and validates its frames one at a time on the service's decoder
/// threads (all or nothing).
pub async fn check_frames(
    state: &Service,
    entry: &SessionEntry,
    frames: Vec<RawFrame>,
) -> Result<Vec<CheckedFrame>, ServiceError> {
    let server = state.engine.model_info().ok_or(ServiceError::from(SubmitError::NotReady))?;
    let boxes = {
        let live = entry.lock();
        live.session.config.check_model(&entry.id, &server.identity)?;
        live.session.config.boxes()
    };
    if frames.is_empty() {
        return Err(ServiceError::InvalidRequest("no frames in the request".into()));
    }
    admission::admit_count(frames.len(), request_frame_limit(state))?;
    check_ids(&frames)?;
    let limits = &state.limits;
    for f in &frames {
        admit_image(f, limits)?;
    }
    let mut checked = Vec::with_capacity(frames.len());
    for f in frames {
        let (limits, boxes) = (limits.clone(), boxes.clone());
        checked.push(state.admission.decode(move || check_one(f, &limits, &boxes)).await??);
    }
    Ok(checked)
}

/// What a submitted job resolves to.
pub type Applied = Result<Vec<FrameDelta>, ServiceError>;

/// Reserves the frame ids and queues the frames; the receiver yields the applied deltas.
/// Dropping the receiver before the model runs abandons the frames (nothing is applied).
pub fn submit(
    state: &Arc<Service>,
    entry: &Arc<SessionEntry>,
    frames: Vec<CheckedFrame>,
    cancel: Option<CancelFlag>,
) -> Result<oneshot::Receiver<Applied>, ServiceError> {
    let mut live = entry.lock();
    if let Some(dup) =
        frames.iter().find(|f| live.session.contains_frame(&f.frame_id) || live.pending.contains(&f.frame_id))
    {
        return Err(ServiceError::DuplicateFrame(dup.frame_id.clone()));
    }
    let ids: Vec<String> = frames.iter().map(|f| f.frame_id.clone()).collect();
    let mut prepared = Vec::with_capacity(frames.len());
    let mut metas = Vec::with_capacity(frames.len());
    for f in frames {
        // The mapper needs the model-space boxes after the pixels have gone to the engine.
        let boxes = PreparedFrame { pixels: Vec::new(), boxes_224: f.prepared.boxes_224.clone() };
        prepared.push(EngineFrame { prepared: f.prepared, detect: f.detect });
        metas.push((f.frame_id, f.image_size, f.detections, boxes, f.thumbnail));
    }
    let app = state.clone();
    let target = entry.clone();
    // Enqueue under the session lock: reservation and queue position are taken together,
    // so the queue order of this session's jobs is the order they were accepted in.
    let rx = state.engine.submit_frames(prepared, cancel, move |result| apply(&app, &target, metas, result))?;
    live.pending.extend(ids);
    Ok(rx)
}

type FrameMeta = (String, (u32, u32), Vec<Detection>, PreparedFrame, Option<Vec<u8>>);

/// Runs on the engine thread, once per job, in queue order.
fn apply(
    state: &Service,
    entry: &SessionEntry,
    mut metas: Vec<FrameMeta>,
    result: Result<JobOutput, EngineError>,
) -> Applied {
    let mut live = entry.lock();
    for (id, ..) in &metas {
        live.pending.remove(id);
    }
    let out = result?;
    if out.vectors.len() != metas.len() {
        return Err(ServiceError::Internal(format!(
            "model returned {} results for {} frames",
            out.vectors.len(),
            metas.len()
        )));
    }
    // Names of the detector's labels, per frame (None for client boxes).
    let mut label_names: Vec<Vec<Option<String>>> = Vec::with_capacity(metas.len());
    for ((_, size, dets, boxes, _), found) in metas.iter_mut().zip(&out.detections) {
        match found {
            Some(found) => {
                // The engine scaled the same boxes the same way for the embedder.
                let (w, h) = (size.0 as usize, size.1 as usize);
                boxes.boxes_224 = found.iter().map(|d| box_to_model_space(d.bbox, w, h, BoxSource::Detector)).collect();
                *dets = found.iter().map(|d| Detection::from_detector(d.bbox, d.score, &d.label)).collect();
                label_names.push(found.iter().map(|d| Some(d.label.clone())).collect());
            }
            None => label_names.push(vec![None; dets.len()]),
        }
    }
    let detection_outs: Vec<Vec<DetectionOut>> = metas
        .iter()
        .zip(label_names)
        .map(|((_, _, dets, _, _), names)| {
            dets.iter()
                .zip(names)
                .map(|(d, label_name)| DetectionOut { bbox: d.bbox, score: d.score, label: d.label, label_name })
                .collect()
        })
        .collect();
    let inputs: Vec<FrameInput> = metas
        .iter()
        .zip(out.vectors)
        .map(|((id, size, dets, boxes, _), v)| mapper_input(id, *size, dets, boxes, v))
        .collect();
    let first_seq = live.session.mapper().places().len() as u64;
    let to_service = |e: MapperError| match e {
        MapperError::DuplicateFrame { frame_id } => ServiceError::DuplicateFrame(frame_id),
        other => ServiceError::Model(other.to_string()),
    };
    // Checked, then stored, then applied: a store that refuses (full disk, I/O error)
    // leaves the graph untouched, so the session stays served, unchanged, while the store
    // recovers; nothing has to be rebuilt from a store that may be unreadable just then.
    live.session.mapper().check(&inputs).map_err(to_service)?;
    let thumbnails: Vec<Option<&[u8]>> = metas.iter().map(|(.., t)| t.as_deref()).collect();
    if let Err(e) = record_model(state, &entry.id, &mut live.session)
        .and_then(|()| persist(state, &entry.id, first_seq, &inputs, &thumbnails))
    {
        // A shared store: the write may have lost the lease, or failed at a commit whose
        // outcome is unknown. Either way this copy may now differ from the store, so it is
        // dropped; the next request restores the session from the store (or finds its new
        // owner).
        if state.store.leases().is_some() {
            state.forget(&entry.id);
        }
        return Err(e);
    }
    let deltas = match live.session.apply(inputs) {
        Ok(deltas) => deltas,
        Err(e) => {
            // Stored but refused after the check passed (an assignment failure): the store
            // is the truth, so the graph is rebuilt from it.
            tracing::error!(session = %entry.id, error = %e, "stored frames could not be applied; reloading the session");
            match reload(state, &entry.id) {
                Ok(session) => live.session = session,
                Err(reload) => {
                    tracing::error!(session = %entry.id, error = %reload, "cannot reload the session from the store; unloading it");
                    state.forget(&entry.id);
                }
            }
            return Err(to_service(e));
        }
    };
    if state.snapshots.due(first_seq, first_seq + deltas.len() as u64) {
        snapshot_in_background(state, entry, &live);
    }
    let n = deltas.len() as f64;
    live.session.stats.model_ms_total += out.model_ms * n;
    live.session.stats.queued_ms_total += out.queued_ms * n;
    state.count_applied(deltas.len());
    Ok(deltas
        .into_iter()
        .zip(detection_outs)
        .map(|(d, dets)| {
            entry.events.push(|seq| FrameDelta::new(seq, d, dets, out.queued_ms, out.model_ms, out.batch_frames))
        })
        .collect())
}

/// A session created while the model was loading records it with its first frame, in
/// the store before the frame, so no restart can pair its vectors with another model.
fn record_model(state: &Service, id: &str, session: &mut Session) -> Result<(), ServiceError> {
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

/// Makes the frames (with their previews) durable before they are applied and anyone is told.
fn persist(
    state: &Service,
    id: &str,
    first_seq: u64,
    frames: &[FrameInput],
    thumbnails: &[Option<&[u8]>],
) -> Result<(), ServiceError> {
    state.store.append_with_thumbnails(id, first_seq, frames, thumbnails, now_ms()).map_err(|e| {
        tracing::error!(session = id, error = %e, "storing frames failed; nothing was applied");
        ServiceError::Store(e)
    })
}

fn reload(state: &Service, id: &str) -> Result<Session, StoreError> {
    let stored = state.store.load(id)?.ok_or_else(|| StoreError::SessionNotFound(id.to_string()))?;
    let (meta, last_active_ms) = (stored.meta.clone(), stored.last_active_ms);
    Session::restored(RestoredSession { meta, last_active_ms, mapper: stored.restore()? })
}

/// Encoding and writing a snapshot of an hour-long session takes about half a second, too
/// long for the model thread; it gets a copy of the graph (a memcpy) and a thread of its
/// own. One at a time per session; a due point skipped while one runs is caught up at the
/// next. A failed snapshot loses nothing (the log is whole).
fn snapshot_in_background(state: &Service, entry: &SessionEntry, live: &LiveSession) {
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

/// Waits for a submitted job.
pub async fn applied(rx: oneshot::Receiver<Applied>) -> Applied {
    rx.await.unwrap_or_else(|_| Err(ServiceError::NotReady("the engine stopped".into())))
}

/// The name a localisation query is validated under (it appears in error messages only).
const QUERY_FRAME_ID: &str = "query";

/// Runs a session's model on an image without adding it to the graph: validated as frames
/// are, queued with them (so it obeys the same limits and waits its turn).
pub async fn embed_query(
    state: &Service,
    entry: &SessionEntry,
    image: Vec<u8>,
    detections: Vec<Detection>,
) -> Result<FrameVectors, ServiceError> {
    let raw = RawFrame { frame_id: QUERY_FRAME_ID.to_string(), image, detections };
    let checked = check_frames(state, entry, vec![raw])
        .await?
        .pop()
        .ok_or_else(|| ServiceError::Internal("the query frame vanished".into()))?;
    let frame = EngineFrame { prepared: checked.prepared, detect: checked.detect };
    let rx = state.engine.submit_frames(vec![frame], None, |result| result.map(|out| out.vectors))?;
    let vectors = rx.await.map_err(|_| ServiceError::NotReady("the engine stopped".into()))??;
    vectors
        .into_iter()
        .next()
        .ok_or_else(|| ServiceError::Internal("the model returned no vectors for the query".into()))
}
