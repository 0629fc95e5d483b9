//! What applying one frame changed in its session's graph: the service's answer to every
//! upload route and the payload of every `/events` message (serialised as it stands).

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use crate::graph::mapper::GraphDelta;

#[derive(Clone, Debug, Serialize, Deserialize, ToSchema)]
pub struct PlaceEdgeOut {
    /// Place index of the earlier place the new one links to.
    pub other_index: usize,
    pub other_frame_id: String,
    /// Cosine similarity of the place vectors (above the session's pp_threshold).
    pub similarity: f32,
}

#[derive(Clone, Debug, Serialize, Deserialize, ToSchema)]
pub struct AssignmentOut {
    /// Index of the detection in the frame's list.
    pub detection: usize,
    pub object_id: usize,
    /// True when the detection started a new object.
    pub created: bool,
    /// Similarity to the object's bank vector, when it was matched.
    pub similarity: Option<f32>,
}

/// A detection of the frame as the mapper used it: client boxes as sent, detector boxes as
/// found (clipped to the image).
#[derive(Clone, Debug, Serialize, Deserialize, ToSchema)]
pub struct DetectionOut {
    /// `[x1, y1, x2, y2]` in the frame's own pixels.
    pub bbox: [f32; 4],
    pub score: Option<f32>,
    /// Class index: the client's, or the 1-based index of the detector prompt's phrase.
    pub label: Option<i64>,
    /// The detector prompt's phrase (model boxes only).
    pub label_name: Option<String>,
}

/// What one frame changed in the graph.
#[derive(Clone, Debug, Serialize, Deserialize, ToSchema)]
pub struct FrameDelta {
    /// Event id of this delta in the session (`/events`, Last-Event-ID); 1, 2, ... in apply order.
    pub seq: u64,
    pub frame_id: String,
    /// Index of the new place node.
    pub place_index: usize,
    pub place_edges: Vec<PlaceEdgeOut>,
    /// The frame's detections, in order (`assignments[i]` is `detections[i]`'s object).
    pub detections: Vec<DetectionOut>,
    /// One entry per detection, in detection order.
    pub assignments: Vec<AssignmentOut>,
    pub objects_created: Vec<usize>,
    pub objects_extended: Vec<usize>,
    /// Time the frame waited for the model.
    pub queued_ms: f64,
    /// Duration of the model batch it ran in.
    pub model_ms: f64,
    /// Frames in that batch, all sessions.
    pub batch_frames: usize,
}

impl FrameDelta {
    pub fn new(
        seq: u64,
        d: GraphDelta,
        detections: Vec<DetectionOut>,
        queued_ms: f64,
        model_ms: f64,
        batch_frames: usize,
    ) -> FrameDelta {
        FrameDelta {
            seq,
            frame_id: d.frame_id,
            place_index: d.place_index,
            place_edges: d
                .place_edges
                .into_iter()
                .map(|e| PlaceEdgeOut {
                    other_index: e.other_index,
                    other_frame_id: e.other_frame_id,
                    similarity: e.similarity,
                })
                .collect(),
            detections,
            assignments: d
                .assignments
                .into_iter()
                .map(|a| AssignmentOut {
                    detection: a.detection,
                    object_id: a.object_id,
                    created: a.created,
                    similarity: a.similarity,
                })
                .collect(),
            objects_created: d.objects_created,
            objects_extended: d.objects_extended,
            queued_ms,
            model_ms,
            batch_frames,
        }
    }
}
