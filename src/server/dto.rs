//! Request and response bodies, with their OpenAPI schemas. Kept separate from the graph
//! and model types so the wire format is stated in one place.

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use crate::graph::frame_id::{check_frame_id, MAX_FRAME_ID_BYTES};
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
    #[schema(minimum = -1.0, maximum = 1.0)]
    pub pp_threshold: Option<f32>,
    /// Object association threshold (strict `>`).
    #[schema(minimum = -1.0, maximum = 1.0)]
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
    /// Class names separated by ` . `, e.g. `"chair . table ."`; at most 256 tokens, and at
    /// least one name (a character other than dots and white space).
    #[schema(pattern = r"[^.\s]")]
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

/// Whether a stored session is served: `ok`, or `damaged` (its stored data cannot be read;
/// listed under `unreadable`, its routes answer 500 `session_corrupt`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum SessionState {
    Ok,
    Damaged,
}

#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct SessionInfo {
    pub id: String,
    /// Always `ok` for a session that is served.
    pub state: SessionState,
    pub config: SessionConfigOut,
    pub counts: SessionCounts,
    pub timings: SessionTimings,
    /// Id of the newest event (`/events`), if any frame was applied.
    pub last_event_id: Option<u64>,
}

#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct SessionList {
    pub sessions: Vec<SessionInfo>,
    /// Stored sessions that cannot be read or rebuilt (damaged records): quarantined, not
    /// served (their routes answer 500 `session_corrupt`), left in the store as they are
    /// for `msg-server store check` (`--export`, `--drop-damaged`); `DELETE` removes one.
    pub unreadable: Vec<UnreadableSession>,
}

#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct UnreadableSession {
    /// The session id; `key:<hex>` for a stored key whose bytes name no session.
    pub id: String,
    /// Always `damaged`.
    pub state: SessionState,
    /// What is damaged.
    pub damage: String,
    /// The stored key's bytes in hex, present when they are no session id.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub key_hex: Option<String>,
    /// Why it cannot be served (the same as `damage`; kept for older clients).
    pub error: String,
}

/// A detection in original-image pixels.
#[derive(Clone, Debug, Serialize, Deserialize, ToSchema)]
pub struct DetectionIn {
    #[schema(schema_with = bbox_schema)]
    pub bbox: [f32; 4],
    /// Class index (see the published class list), 32-bit.
    #[serde(default, deserialize_with = "crate::pipeline::whole_number::option_i32")]
    #[schema(value_type = Option<i32>)]
    pub label: Option<i64>,
    /// Any finite number.
    #[serde(default)]
    #[schema(minimum = -3.4028235e38, maximum = 3.4028235e38)]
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
    #[schema(schema_with = frame_id_schema)]
    pub frame_id: String,
    #[schema(schema_with = image_base64_schema)]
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
    /// Applied in this order; at least one, at most the server's queue capacity (`/info`).
    #[schema(min_items = 1)]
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

/// One line of the `/stream` reply (one WebSocket message): the frame's delta, or why it
/// was not applied.
#[derive(Debug, Serialize, Deserialize, ToSchema)]
#[serde(untagged)]
pub enum StreamLine {
    Delta(FrameDelta),
    Error(StreamError),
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
    /// Most frames one request may carry (`--max-request-frames`, never more than
    /// `queue_capacity`): 413 `too_many_frames` beyond.
    pub max_request_frames: usize,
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
    /// Stored sessions quarantined as damaged (not served; as under `unreadable` in
    /// `GET /v1/sessions`): an operator's cue to run `msg-server store check`.
    pub damaged_sessions: Vec<UnreadableSession>,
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

/// The largest finite `f32`: JSON numbers above it parse to infinity, which boxes refuse.
const F32_MAX: f64 = f32::MAX as f64;

/// `[x1, y1, x2, y2]`: exactly four finite, non-negative numbers (the schema cannot say the
/// rest of the rule: x1 <= x2, y1 <= y2, inside the image; 422 otherwise).
fn bbox_schema() -> utoipa::openapi::schema::Array {
    use utoipa::openapi::schema::{ArrayBuilder, ObjectBuilder, SchemaFormat, Type};
    ArrayBuilder::new()
        .items(
            ObjectBuilder::new()
                .schema_type(Type::Number)
                .format(Some(SchemaFormat::KnownFormat(utoipa::openapi::KnownFormat::Float)))
                .minimum(Some(0.0))
                .maximum(Some(F32_MAX)),
        )
        .min_items(Some(4))
        .max_items(Some(4))
        .description(Some("`[x1, y1, x2, y2]` in original pixels, inside the image, x1 <= x2, y1 <= y2."))
        .build()
}

/// The frame-id rule ([`check_frame_id`]) as a JSON Schema `pattern`, computed from the rule
/// itself so the two cannot drift: a character class of every Basic Multilingual Plane
/// character the rule refuses. (Astral noncharacters are refused too but left out: ECMA
/// patterns without the `u` flag see astral characters as surrogate pairs.)
pub fn frame_id_pattern() -> String {
    format!("^[^{}]+$", frame_id_refused_class())
}

/// The inside of a character class (`\uXXXX` and `\uXXXX-\uXXXX` items) of the BMP
/// characters [`check_frame_id`] refuses.
fn frame_id_refused_class() -> String {
    use std::fmt::Write as _;
    let mut refused: Vec<(u32, u32)> = Vec::new();
    for c in (0..=0xFFFFu32).filter_map(char::from_u32) {
        if check_frame_id(c.encode_utf8(&mut [0; 4])).is_ok() {
            continue;
        }
        let u = c as u32;
        match refused.last_mut() {
            Some((_, end)) if *end + 1 == u => *end = u,
            _ => refused.push((u, u)),
        }
    }
    let mut class = String::new();
    for (start, end) in refused {
        let _ = match end - start {
            0 => write!(class, "\\u{start:04X}"),
            1 => write!(class, "\\u{start:04X}\\u{end:04X}"),
            _ => write!(class, "\\u{start:04X}-\\u{end:04X}"),
        };
    }
    class
}

fn frame_id_schema() -> utoipa::openapi::schema::Object {
    frame_id_string(frame_id_pattern(), String::new())
}

/// A frame id as a multipart part name: the frame-id rule, and no `\` at the end, where the
/// form parser takes `\"` for an escaped quote and reads past the name (the form encoding
/// browsers use escapes `"` but not `\`).
pub(crate) fn part_name_schema() -> utoipa::openapi::schema::Object {
    let class = frame_id_refused_class();
    frame_id_string(format!(r"^[^{class}]*[^{class}\\]$"), ", not ending in a backslash".into())
}

fn frame_id_string(pattern: String, more: String) -> utoipa::openapi::schema::Object {
    use utoipa::openapi::schema::{ObjectBuilder, Type};
    ObjectBuilder::new()
        .schema_type(Type::String)
        .min_length(Some(1))
        // The rule counts bytes of UTF-8; `maxLength` counts characters, so it is the bound
        // for ASCII ids and a longer multi-byte id is refused (400) within it.
        .max_length(Some(MAX_FRAME_ID_BYTES))
        .pattern(Some(pattern))
        .description(Some(format!(
            "Unique within the session; printable characters only, no white space, at most {MAX_FRAME_ID_BYTES} bytes of UTF-8{more}."
        )))
        .build()
}

/// White space Rust's `str::trim` removes (Unicode `White_Space`), spelled out: `\s` means
/// other sets in other regex dialects.
const TRIMMED: &str = r"[\t\n\u000B\f\r \u0085\u00A0\u1680\u2000-\u200A\u2028\u2029\u202F\u205F\u3000]*";

/// Standard, padded base64 as the decoder accepts it: canonical (the unused bits of the
/// last character are zero), white space around it only.
pub fn base64_pattern() -> String {
    let b64 = "[A-Za-z0-9+/]";
    format!("^{TRIMMED}(?:{b64}{{4}})*(?:{b64}[AQgw]==|{b64}{{2}}[AEIMQUYcgkosw048]=)?{TRIMMED}$")
}

pub(crate) fn image_base64_schema() -> utoipa::openapi::schema::Object {
    use utoipa::openapi::schema::{ObjectBuilder, Type};
    ObjectBuilder::new()
        .schema_type(Type::String)
        .content_encoding("base64")
        .pattern(Some(base64_pattern()))
        .description(Some("PNG or JPEG bytes, standard base64 (400 when they are not an image of either kind)."))
        .build()
}
