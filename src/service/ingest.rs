//! From uploaded frames to applied graph deltas, shared by every upload route:
//! 1. `check_frames`: admit the request from its frame count and image headers, then
//!    decode every image (a few at a time across all requests, off the async workers) and
//!    validate every box before anything is queued, so one bad frame leaves the session
//!    unchanged;
//! 2. `submit`: reserve the frame ids (one already applied -> 409; one still queued from an
//!    earlier request -> wait for that request's outcome) and queue the frames as one
//!    engine job;
//! 3. the job's completion, on the engine's completing thread in queue order, parks the
//!    result with the applier, which stores and applies the whole batch (`applier`).

use std::collections::HashSet;
use std::sync::Arc;

use tokio::sync::oneshot;

use crate::engine::{CancelFlag, DetectRequest, EngineError, EngineFrame, JobOutput, QueueRoom, SubmitError};
use crate::graph::frame_id::check_frame_id;
use crate::model::aomsg::FrameVectors;
use crate::model::embedder::PreparedFrame;
use crate::model::preprocess::{decode_image, probe_image, BoxSource, PreprocessError};
use crate::pipeline::{validate_detections, Detection, FrameSubmission};
use crate::service::admission;
pub use crate::service::applier::Applied;
use crate::service::applier::{FrameMeta, Parked};
use crate::service::error::ServiceError;
use crate::service::limits::Limits;
use crate::service::registry::{Service, SessionEntry};
use crate::service::session::FrameBoxes;
use crate::service::thumbnail::{make_thumbnail, THUMBNAIL_MAX_SIDE};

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

/// A queued job: yields the applier's answer once the model has run. Dropping it before
/// the model runs abandons the frames (nothing is applied).
pub struct Submitted(oneshot::Receiver<oneshot::Receiver<Applied>>);

/// How long a re-sent frame waits for its first copy, still queued, to be applied or
/// refused, before it is answered 429 (retry). The first copy's model run bounds it.
const PENDING_WAIT: std::time::Duration = std::time::Duration::from_secs(120);

/// Reserves the frame ids and queues the frames; [`applied`] waits for the deltas.
///
/// A frame already in the graph is 409 `duplicate_frame`: the retry rule reads that as
/// "stored", so it is only answered once that is true. A frame whose first copy is still
/// queued (a client that timed out and re-sent it) waits for that copy's outcome: applied,
/// the re-sent one is 409; refused or abandoned (its client went away), the re-sent one
/// is queued in its place.
///
/// `room`: queue slots reserved beforehand ([`Engine::queue_room`]); without, a full queue
/// is 429 at once.
///
/// [`Engine::queue_room`]: crate::engine::Engine::queue_room
pub async fn submit(
    state: &Arc<Service>,
    entry: &Arc<SessionEntry>,
    mut frames: Vec<CheckedFrame>,
    cancel: Option<CancelFlag>,
    mut room: Option<QueueRoom>,
) -> Result<Submitted, ServiceError> {
    let deadline = tokio::time::Instant::now() + PENDING_WAIT;
    loop {
        // Made before the check, so a release between the check and the wait still wakes it.
        let released = entry.released();
        match reserve_and_queue(state, entry, frames, cancel.clone(), room.take())? {
            Reserved::Queued(submitted) => return Ok(submitted),
            Reserved::FirstCopyQueued { frames: back, frame_id, room: kept } => {
                (frames, room) = (back, kept);
                if tokio::time::timeout_at(deadline, released).await.is_err() {
                    return Err(ServiceError::Overloaded(format!(
                        "frame {frame_id:?} is still queued from an earlier request; retry"
                    )));
                }
            }
        }
    }
}

enum Reserved {
    Queued(Submitted),
    /// Nothing queued: a frame's first copy is still queued; the frames come back.
    FirstCopyQueued {
        frames: Vec<CheckedFrame>,
        frame_id: String,
        room: Option<QueueRoom>,
    },
}

fn reserve_and_queue(
    state: &Arc<Service>,
    entry: &Arc<SessionEntry>,
    frames: Vec<CheckedFrame>,
    cancel: Option<CancelFlag>,
    room: Option<QueueRoom>,
) -> Result<Reserved, ServiceError> {
    let mut live = entry.lock();
    if let Some(dup) = frames.iter().find(|f| live.session.contains_frame(&f.frame_id)) {
        return Err(ServiceError::DuplicateFrame(dup.frame_id.clone()));
    }
    if let Some(queued) = frames.iter().find(|f| live.pending.contains(&f.frame_id)) {
        let frame_id = queued.frame_id.clone();
        return Ok(Reserved::FirstCopyQueued { frames, frame_id, room });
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
    let complete = move |result| park(&app, target, metas, result);
    // Enqueue under the session lock: reservation and queue position are taken together,
    // so the queue order of this session's jobs is the order they were accepted in.
    let rx = match room {
        Some(room) => state.engine.submit_reserved(room, prepared, cancel, complete)?,
        None => state.engine.submit_frames(prepared, cancel, complete)?,
    };
    live.pending.extend(ids);
    Ok(Reserved::Queued(Submitted(rx)))
}

/// The job's callback, on the completing thread in queue order: a result goes to the
/// applier, applied with its batch; a job that did not run releases its ids at once.
fn park(
    state: &Service,
    entry: Arc<SessionEntry>,
    metas: Vec<FrameMeta>,
    result: Result<JobOutput, EngineError>,
) -> oneshot::Receiver<Applied> {
    let (reply, rx) = oneshot::channel();
    match result {
        Ok(out) => state.applier.park(Parked { entry, metas, out, reply }),
        Err(e) => {
            let mut live = entry.lock();
            entry.release(&mut live, metas.iter().map(|(id, ..)| id.as_str()));
            drop(live);
            let _ = reply.send(Err(e.into()));
        }
    }
    rx
}

/// Waits for a submitted job to be applied (or refused).
pub async fn applied(submitted: Submitted) -> Applied {
    let stopped = || ServiceError::NotReady("the engine stopped".into());
    let answer = submitted.0.await.map_err(|_| stopped())?;
    answer.await.unwrap_or_else(|_| Err(stopped()))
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
