//! The one error type of the service layer. It knows nothing of HTTP: `server/error.rs`
//! maps each variant to a status and an `error_type` once.

use crate::engine::{EngineError, SubmitError};
use crate::model::preprocess::PreprocessError;
use crate::pipeline::DetectionError;
use crate::store::StoreError;

#[derive(Debug, thiserror::Error)]
pub enum ServiceError {
    #[error("session {0:?} not found")]
    SessionNotFound(String),
    /// The request is well-formed but asks for something the service cannot do with it
    /// (no frames, an empty frame id).
    #[error("invalid request: {0}")]
    InvalidRequest(String),
    #[error("frame {frame_id:?}: {source}")]
    InvalidImage { frame_id: String, source: PreprocessError },
    #[error("frame {frame_id:?}: {source}")]
    ImageTooLarge { frame_id: String, source: PreprocessError },
    #[error("frame {frame_id:?}: {source}")]
    InvalidDetections { frame_id: String, source: DetectionError },
    #[error("frame {frame_id:?}: {source}")]
    TooManyBoxes { frame_id: String, source: DetectionError },
    #[error("frame {0:?} was already added to this session (a frame id may be added once per session)")]
    DuplicateFrame(String),
    #[error("this server runs the {server} model; a session cannot use {requested} (start the server with --mode {requested})")]
    ModeMismatch { server: String, requested: String },
    /// The session's vectors come from another model than the server's: its graph stays
    /// readable, new frames would mix two models' vectors.
    #[error("session {session:?} was made with another model ({detail}); its graph is readable, but frames need a server with its model")]
    ModelMismatch { session: String, detail: String },
    #[error("invalid session config: {0}")]
    InvalidConfig(String),
    /// The session asks for model boxes and the server has no detector (`--detector off`,
    /// or it failed to load).
    #[error("this server runs no detector ({0}); send boxes with each frame instead")]
    DetectorUnavailable(String),
    /// A frame of a model-boxes session carries its own boxes.
    #[error("frame {0:?}: this session's boxes come from the detector; send the frame without detections")]
    BoxesFromDetector(String),
    #[error("too many frames in one request: {frames}, at most {capacity} (--max-request-frames, and never more than --queue-capacity)")]
    TooManyFrames { frames: usize, capacity: usize },
    #[error("server overloaded: {0}")]
    Overloaded(String),
    #[error("session limit reached ({0} sessions); delete one first")]
    SessionLimit(usize),
    #[error("model not ready: {0}")]
    NotReady(String),
    #[error("model error: {0}")]
    Model(String),
    #[error("the request was cancelled before the model ran")]
    Cancelled,
    /// A shared store: a live replica holds the session's lease and the request could not
    /// be passed to it; worth retrying (its lease runs out within `retry_after_ms`).
    #[error("session {session:?} is served by another replica ({owner}), which could not be reached; retry")]
    OwnedElsewhere { session: String, owner: String, retry_after_ms: u64 },
    /// The session's stored data is damaged (a record fails its checksum, a frame is
    /// missing, its key names no session, its replay fails): it is quarantined, neither
    /// served nor written, and kept in the store as it is, for `msg-server store check`
    /// (`--export ID FILE`, `--drop-damaged`) or a `DELETE`. HTTP 500 `session_corrupt`,
    /// not 410 Gone: the fault is the server's storage, not the client's request, and
    /// nothing is gone yet (an operator may still export it, put a backup back or delete
    /// it), so it must count as a server error where 5xx is watched; and, unlike a 503, it
    /// carries no Retry-After: retrying will not help until an operator acts.
    #[error("session {session:?} is damaged in the store and is not served ({damage}); an operator can export what is readable or drop it (`msg-server store check`)")]
    SessionCorrupt { session: String, damage: String },
    /// The session store failed; nothing of the request was acknowledged.
    #[error("{0}")]
    Store(#[from] StoreError),
    #[error("internal error: {0}")]
    Internal(String),
}

impl ServiceError {
    pub fn from_image(frame_id: &str, e: PreprocessError) -> ServiceError {
        let frame_id = frame_id.to_string();
        match e {
            PreprocessError::TooManyPixels { .. } => ServiceError::ImageTooLarge { frame_id, source: e },
            _ => ServiceError::InvalidImage { frame_id, source: e },
        }
    }

    pub fn from_detections(frame_id: &str, e: DetectionError) -> ServiceError {
        let frame_id = frame_id.to_string();
        match e {
            DetectionError::TooMany { .. } => ServiceError::TooManyBoxes { frame_id, source: e },
            _ => ServiceError::InvalidDetections { frame_id, source: e },
        }
    }
}

impl From<SubmitError> for ServiceError {
    fn from(e: SubmitError) -> ServiceError {
        match e {
            SubmitError::NotReady => ServiceError::NotReady("weights are loading or warming up".into()),
            SubmitError::Failed(msg) => ServiceError::NotReady(msg),
            SubmitError::QueueFull { .. } => ServiceError::Overloaded(e.to_string()),
            SubmitError::TooManyFrames { frames, capacity } => ServiceError::TooManyFrames { frames, capacity },
            SubmitError::Stopped => ServiceError::NotReady("the server is shutting down".into()),
        }
    }
}

impl From<EngineError> for ServiceError {
    fn from(e: EngineError) -> ServiceError {
        match e {
            EngineError::Abandoned => ServiceError::Cancelled,
            EngineError::Model(msg) => ServiceError::Model(msg),
            EngineError::Stopped => ServiceError::NotReady("the server is shutting down".into()),
        }
    }
}
