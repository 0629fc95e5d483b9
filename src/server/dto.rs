//! Request and response bodies, with their OpenAPI schemas. Kept separate from the graph
//! and model types so the wire format is stated in one place.

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use crate::model::embedder::Mode;
use crate::model::preprocess::BoxSource;
use crate::pipeline::Detection;
use crate::server::error::ApiError;
pub use crate::server::error::ErrorBody;
pub use crate::service::delta::{AssignmentOut, FrameDelta, PlaceEdgeOut};
use crate::service::ingest::RawFrame;

#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum ModeName {
    Aomsg,
    Direct,
}

impl From<ModeName> for Mode {
    fn from(m: ModeName) -> Mode {
        match m {
            ModeName::Aomsg => Mode::Aomsg,
            ModeName::Direct => Mode::Direct,
        }
    }
}

impl From<Mode> for ModeName {
    fn from(m: Mode) -> ModeName {
        match m {
            Mode::Aomsg => ModeName::Aomsg,
            Mode::Direct => ModeName::Direct,
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum BoxSourceName {
    /// Boxes from a detector: scaled to model space as floats.
    Detector,
    /// Ground-truth boxes: scaled and truncated to integers, like the published loader.
    GroundTruth,
}

impl From<BoxSourceName> for BoxSource {
    fn from(b: BoxSourceName) -> BoxSource {
        match b {
            BoxSourceName::Detector => BoxSource::Detector,
            BoxSourceName::GroundTruth => BoxSource::GroundTruth,
        }
    }
}

impl From<BoxSource> for BoxSourceName {
    fn from(b: BoxSource) -> BoxSourceName {
        match b {
            BoxSource::Detector => BoxSourceName::Detector,
            BoxSource::GroundTruth => BoxSourceName::GroundTruth,
        }
    }
}

/// Body of `POST /v1/sessions`; every field is optional.
#[derive(Debug, Default, Deserialize, Serialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct CreateSession {
    /// Must be the server's mode (`GET /info`); another mode is refused with 422.
    pub mode: Option<ModeName>,
    /// Place-place cosine threshold (strict `>`); default: the server's, else the published one for the mode.
    pub pp_threshold: Option<f32>,
    /// Object association threshold (strict `>`).
    pub object_threshold: Option<f32>,
    /// How the client's boxes are scaled (default `detector`: boxes from a detector, as floats).
    pub box_source: Option<BoxSourceName>,
    /// Boxes from the server's GroundingDINO instead of the client: frames then carry no
    /// detections. Unset fields take the server's `--prompt`, `--box-threshold`,
    /// `--text-threshold`. 422 `detector_unavailable` when the server runs none.
    pub model_boxes: Option<ModelBoxesIn>,
}

/// What the detector looks for in a model-boxes session.
#[derive(Debug, Default, Deserialize, Serialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct ModelBoxesIn {
    /// Class names separated by ` . `, e.g. `"chair . table ."`; at most 256 tokens.
    pub prompt: Option<String>,
    /// Keep a box when its best token's probability is above this; in (0, 1).
    #[schema(exclusive_minimum = 0.0, exclusive_maximum = 1.0)]
    pub box_threshold: Option<f32>,
    /// Tokens above this probability make a box's `text`; in (0, 1).
    #[schema(exclusive_minimum = 0.0, exclusive_maximum = 1.0)]
    pub text_threshold: Option<f32>,
}

/// A model-boxes session's detector settings.
#[derive(Debug, Deserialize, Serialize, ToSchema)]
pub struct ModelBoxesOut {
    pub prompt: String,
    pub box_threshold: f32,
    pub text_threshold: f32,
}

#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct SessionCreated {
    pub id: String,
}

#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct SessionConfigOut {
    pub mode: ModeName,
    pub pp_threshold: f32,
    pub object_threshold: f32,
    pub box_source: BoxSourceName,
    /// Present when the session's boxes come from the server's detector.
    pub model_boxes: Option<ModelBoxesOut>,
    /// The model the session's vectors come from (absent until known: a session created
    /// while the model loads records it with its first frame). Frames from a server with
    /// another model are refused with 409 `model_mismatch`.
    pub model: Option<SessionModelOut>,
}

#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct SessionModelOut {
    /// SHA-256 over the weight and config files' digests.
    pub weights_digest: Option<String>,
    pub mode: ModeName,
    /// Length of the place and object vectors.
    pub output_dim: usize,
}

#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct SessionCounts {
    /// Place nodes (= frames applied).
    pub places: usize,
    /// Place-place edges, each counted once.
    pub place_edges: usize,
    pub objects: usize,
    /// Detections applied (place-object edges).
    pub detections: u64,
    /// Frames accepted but not yet applied.
    pub pending_frames: usize,
}

#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct SessionTimings {
    /// Unix milliseconds.
    pub created_at_ms: u64,
    pub updated_at_ms: Option<u64>,
    /// Sums over the session's frames.
    pub model_ms_total: f64,
    pub queued_ms_total: f64,
    pub mapper_ms_total: f64,
}

#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct SessionInfo {
    pub id: String,
    pub config: SessionConfigOut,
    pub counts: SessionCounts,
    pub timings: SessionTimings,
    /// Id of the newest event (`/events`), if any frame was applied.
    pub last_event_id: Option<u64>,
}

#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct SessionList {
    pub sessions: Vec<SessionInfo>,
    /// Stored sessions that cannot be read or rebuilt (corrupt records): not served, left in
    /// the store for inspection; `DELETE` removes one.
    pub unreadable: Vec<UnreadableSession>,
}

#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct UnreadableSession {
    pub id: String,
    /// Why it cannot be served.
    pub error: String,
}

/// A detection in original-image pixels.
#[derive(Clone, Debug, Serialize, Deserialize, ToSchema)]
pub struct DetectionIn {
    /// `[x1, y1, x2, y2]`, inside the image, x1 <= x2, y1 <= y2.
    pub bbox: [f32; 4],
    /// Class index (see the published class list).
    #[serde(default)]
    pub label: Option<i64>,
    #[serde(default)]
    pub score: Option<f32>,
    /// `"<class>:<source id>"`, kept through to `results.json`.
    #[serde(default)]
    pub uniq: Option<String>,
}

impl From<DetectionIn> for Detection {
    fn from(d: DetectionIn) -> Detection {
        Detection { bbox: d.bbox, label: d.label, score: d.score, uniq: d.uniq }
    }
}

/// One frame as JSON (also one NDJSON line of `/stream` and one WebSocket message).
#[derive(Clone, Debug, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct FrameIn {
    /// Unique within the session.
    pub frame_id: String,
    /// PNG or JPEG bytes, standard base64.
    pub image_base64: String,
    /// Omit (or leave empty) for a place-only frame.
    #[serde(default)]
    pub detections: Vec<DetectionIn>,
}

impl FrameIn {
    /// The frame with its image decoded from base64 (not yet from PNG/JPEG).
    pub fn into_raw(self) -> Result<RawFrame, ApiError> {
        use base64::Engine as _;
        let image = base64::engine::general_purpose::STANDARD.decode(self.image_base64.trim()).map_err(|e| {
            ApiError::InvalidRequest(format!("frame {:?}: image_base64 is not valid base64: {e}", self.frame_id))
        })?;
        Ok(RawFrame {
            frame_id: self.frame_id,
            image,
            detections: self.detections.into_iter().map(Detection::from).collect(),
        })
    }
}

/// Body of `POST /v1/sessions/{id}/frames` as JSON.
#[derive(Debug, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct FramesRequest {
    /// Applied in this order.
    pub frames: Vec<FrameIn>,
}

#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct FramesResponse {
    pub session_id: String,
    /// One delta per frame, in the order given.
    pub frames: Vec<FrameDelta>,
}

/// An NDJSON / WebSocket line for a frame that was not applied. The stream goes on.
#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct StreamError {
    /// 1-based line (or message) number of the input.
    pub line: usize,
    pub frame_id: Option<String>,
    pub error: String,
    pub error_type: String,
}

#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct Health {
    /// Always `ok` while the process serves HTTP.
    pub status: String,
}

#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct Ready {
    pub ready: bool,
    /// `ready`, `loading` or `failed: <reason>`.
    pub status: String,
}

#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct ModelOut {
    pub mode: ModeName,
    /// Spec of the backbone as given (--dinov2).
    pub dinov2: String,
    /// Spec of the decoder as given (--aomsg), aomsg mode only.
    pub aomsg: Option<String>,
    pub output_dim: usize,
    pub backbone_hidden_size: usize,
    pub backbone_layers: usize,
    pub backbone_heads: usize,
    pub patch_size: usize,
    pub decoder_hidden_dim: Option<usize>,
    pub decoder_layers: Option<usize>,
    pub decoder_heads: Option<usize>,
    pub load_ms: u64,
    pub warmup_ms: u64,
}

#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct LimitsOut {
    pub max_batch: usize,
    pub queue_capacity: usize,
    pub max_body_bytes: usize,
    pub max_pixels: u64,
    pub max_boxes: usize,
    pub max_sessions: usize,
    pub event_buffer: usize,
}

#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct Info {
    pub name: String,
    pub version: String,
    /// Version of the HTTP API (the `/v1` prefix).
    pub api_version: String,
    /// Model details; null until the model is loaded.
    pub model: Option<ModelOut>,
    pub mode: ModeName,
    pub default_pp_threshold: f32,
    pub default_object_threshold: f32,
    pub limits: LimitsOut,
    pub device: String,
    pub detector: DetectorOut,
}

/// The loaded detector's dimensions.
#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct DetectorModelOut {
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

/// The server's detector: status (`off`, `loading`, `ready`, `failed` with its reason),
/// where it came from, its dimensions once loaded, and the defaults of model-boxes sessions.
#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct DetectorOut {
    /// `off`, `loading`, `ready` or `failed`.
    pub status: String,
    /// Why it failed to load.
    pub reason: Option<String>,
    pub weights: Option<String>,
    pub model: Option<DetectorModelOut>,
    pub default_prompt: String,
    pub default_box_threshold: f32,
    pub default_text_threshold: f32,
}
