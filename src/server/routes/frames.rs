//! `POST /v1/sessions/{id}/frames`: one or many frames per request, multipart or JSON.
//! The whole request is validated before anything is queued; frames are applied in the
//! order given; the reply carries one delta per frame.

use std::collections::HashMap;

use axum::extract::{FromRequest, Multipart, Path, Request, State};
use axum::http::header::CONTENT_TYPE;
use axum::Json;
use utoipa::ToSchema;

use crate::pipeline::Detection;
use crate::server::dto::{DetectionIn, ErrorBody, FrameIn, FramesRequest, FramesResponse};
use crate::server::error::ApiError;
use crate::server::routes::body_bytes;
use crate::server::state::SharedState;
use crate::service::admission;
use crate::service::ingest::{self, RawFrame};

/// The multipart form: one binary part per frame, named by its frame id (part order is
/// apply order), and an optional `detections` part. Described by hand: the part names are
/// frame ids, which utoipa's derive cannot say.
pub struct FramesMultipart;

impl utoipa::PartialSchema for FramesMultipart {
    fn schema() -> utoipa::openapi::RefOr<utoipa::openapi::schema::Schema> {
        use utoipa::openapi::schema::{KnownFormat, ObjectBuilder, SchemaFormat, Type};
        let image = |description: &str| {
            ObjectBuilder::new()
                .schema_type(Type::String)
                .format(Some(SchemaFormat::KnownFormat(KnownFormat::Binary)))
                .description(Some(description))
        };
        ObjectBuilder::new()
            .description(Some(
                "One image part (PNG/JPEG) per frame, named by its frame id (part order is apply order; \
                 `frame_id` stands for any name), and an optional `detections` part.",
            ))
            .property(
                "detections",
                ObjectBuilder::new().schema_type(Type::String).content_media_type("application/json").description(
                    Some(
                        "JSON `{part name: [{bbox: [x1, y1, x2, y2], label?, score?, uniq?}]}` in original pixels, \
                     keyed by image part names. Frames without an entry build place nodes only.",
                    ),
                ),
            )
            .property("frame_id", image("An image part; its name is the frame id."))
            .additional_properties(Some(image("More image parts, each named by its frame id.")))
            .property_names(Some(crate::server::dto::part_name_schema()))
            // At least one image part: two parts, or one that is not `detections`. utoipa has
            // no `anyOf` keyword on an object; extensions built from pairs are written verbatim.
            .min_properties(Some(1))
            .extensions(Some(utoipa::openapi::extensions::Extensions::from_iter([(
                "anyOf",
                serde_json::json!([{"minProperties": 2}, {"properties": {"detections": false}}]),
            )])))
            .into()
    }
}

impl ToSchema for FramesMultipart {}

fn multipart_error(limit: usize) -> impl Fn(axum::extract::multipart::MultipartError) -> ApiError {
    move |e| {
        if e.status() == axum::http::StatusCode::PAYLOAD_TOO_LARGE {
            ApiError::PayloadTooLarge { limit }
        } else {
            ApiError::MalformedMultipart(e.body_text())
        }
    }
}

/// Reads the parts, refusing the request as soon as it carries more than `max_frames`
/// image parts (the rest of the body is never buffered).
async fn read_multipart(mut mp: Multipart, limit: usize, max_frames: usize) -> Result<Vec<RawFrame>, ApiError> {
    let err = multipart_error(limit);
    let mut images: Vec<(String, Vec<u8>)> = Vec::new();
    let mut detections: Option<HashMap<String, Vec<DetectionIn>>> = None;
    while let Some(field) = mp.next_field().await.map_err(&err)? {
        let name = field
            .name()
            .map(str::to_string)
            .ok_or_else(|| ApiError::MalformedMultipart("a part has no name".into()))?;
        let data = field.bytes().await.map_err(&err)?;
        if name == "detections" {
            if detections.is_some() {
                return Err(ApiError::InvalidRequest("more than one detections part".into()));
            }
            detections = Some(serde_json::from_slice(&data).map_err(ApiError::from_json)?);
        } else {
            images.push((name, data.to_vec()));
            if let Err(e) = admission::admit_count(images.len(), max_frames) {
                drop(images);
                drain(mp).await;
                return Err(e.into());
            }
        }
    }
    let mut detections = detections.unwrap_or_default();
    let frames: Vec<RawFrame> = images
        .into_iter()
        .map(|(frame_id, image)| {
            let dets = detections.remove(&frame_id).unwrap_or_default();
            RawFrame { frame_id, image, detections: dets.into_iter().map(Detection::from).collect() }
        })
        .collect();
    if let Some(orphan) = detections.keys().next() {
        return Err(ApiError::InvalidRequest(format!(
            "detections given for frame {orphan:?}, which has no image part"
        )));
    }
    Ok(frames)
}

/// Reads the rest of a refused body without keeping it (it is bounded by the body limit):
/// a client still sending when the server answers and closes would get a broken pipe
/// instead of the 413 and its reason.
async fn drain(mut mp: Multipart) {
    while let Ok(Some(mut field)) = mp.next_field().await {
        while let Ok(Some(_)) = field.chunk().await {}
    }
}

fn is_json(content_type: &str) -> bool {
    let essence = content_type.split(';').next().unwrap_or("").trim().to_ascii_lowercase();
    essence == "application/json" || essence.ends_with("+json")
}

/// Add frames to a session.
///
/// A frame id may be added once per session: a request naming an id the session already
/// has (or one twice) fails with 409 and changes nothing. Any invalid frame fails the whole
/// request, before any frame is applied.
#[utoipa::path(post, path = "/v1/sessions/{id}/frames", tag = "frames",
    params(("id" = String, Path, description = "Session id")),
    request_body(description = "Frames in apply order", content(
        (FramesRequest = "application/json"),
        (FramesMultipart = "multipart/form-data"),
    )),
    responses(
        (status = 200, description = "One delta per frame, in order", body = FramesResponse, links(
            ("Thumbnail" = (operation_id = "thumbnail", parameters(("id" = "$request.path.id"), ("frame_id" = "$response.body#/frames/0/frame_id")))),
            ("GetSession" = (operation_id = "get_session", parameters(("id" = "$request.path.id")))),
        )),
        (status = 400, description = "Malformed JSON/multipart, undecodable image, bad base64", body = ErrorBody),
        (status = 404, description = "Unknown session", body = ErrorBody),
        (status = 409, description = "Frame id already in the session or repeated", body = ErrorBody),
        (status = 413, description = "Body over --max-body-bytes, image over --max-pixels (from its header), more frames than --max-request-frames or the queue", body = ErrorBody),
        (status = 415, description = "Neither JSON nor multipart", body = ErrorBody),
        (status = 422, description = "Bad boxes (non-finite, inverted, outside the image, over --max-boxes)", body = ErrorBody),
        (status = 429, description = "Queue full", body = ErrorBody),
        (status = 503, description = "Model not ready", body = ErrorBody),
    ))]
pub async fn post_frames(
    State(state): State<SharedState>,
    Path(id): Path<String>,
    req: Request,
) -> Result<Json<FramesResponse>, ApiError> {
    let entry = state.service.session(&id)?;
    state.service.require_model()?;
    ingest::shed_when_full(&state.service, 1)?;
    let limit = state.http.max_body_bytes;
    let content_type = req.headers().get(CONTENT_TYPE).and_then(|v| v.to_str().ok()).unwrap_or("").to_string();
    let max_frames = ingest::request_frame_limit(&state.service);
    let raw = if is_json(&content_type) {
        let bytes = body_bytes(axum::body::Bytes::from_request(req, &()).await, limit)?;
        let body: FramesRequest = serde_json::from_slice(&bytes).map_err(ApiError::from_json)?;
        admission::admit_count(body.frames.len(), max_frames)?;
        body.frames.into_iter().map(FrameIn::into_raw).collect::<Result<Vec<_>, _>>()?
    } else if content_type.to_ascii_lowercase().starts_with("multipart/form-data") {
        let mp = Multipart::from_request(req, &()).await.map_err(|e| ApiError::MalformedMultipart(e.body_text()))?;
        read_multipart(mp, limit, max_frames).await?
    } else {
        return Err(ApiError::UnsupportedMediaType(content_type));
    };
    ingest::shed_when_full(&state.service, raw.len())?;
    let checked = ingest::check_frames(&state.service, &entry, raw).await?;
    let n = checked.len();
    // If this request is dropped (client gone) before the model runs, dropping `rx`
    // abandons the job and nothing is applied.
    let rx = ingest::submit(&state.service, &entry, checked, None, None).await?;
    let frames = ingest::applied(rx).await?;
    tracing::debug!(session = %id, frames = n, "frames applied");
    Ok(Json(FramesResponse { session_id: id, frames }))
}
