//! The one path from a submitted frame (image + detections in original pixels) to the
//! model input and from the model output to the mapper input. `infer`, `embed` and the
//! service all go through it, so a frame gives the same graph whichever way it came in.

use crate::graph::mapper::{DetectionInput, FrameInput};
use crate::graph::scene_graph::{class_label, DETECTOR_SOURCE_ID, UNKNOWN_LABEL};
use crate::model::aomsg::FrameVectors;
use crate::model::embedder::PreparedFrame;
use crate::model::preprocess::{box_to_model_space, pixel_values, BoxSource, RgbFrame};

/// A detection as clients and datasets give it.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Detection {
    /// `[x1, y1, x2, y2]` in original-image pixels.
    pub bbox: [f32; 4],
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub label: Option<i64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub score: Option<f32>,
    /// `"<class>:<source id>"`, kept through to `results.json`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub uniq: Option<String>,
}

impl Detection {
    /// A box of the in-process detector, labelled like the published data: `label` is the
    /// ARKitScenes class index when the prompt phrase names one (unknown otherwise), `uniq`
    /// is `"<phrase>:1"` (source id 1: a detector, as the published detections).
    pub fn from_detector(bbox: [f32; 4], score: f32, phrase: &str) -> Detection {
        Detection {
            bbox,
            label: Some(class_label(phrase).unwrap_or(UNKNOWN_LABEL)),
            score: Some(score),
            uniq: Some(format!("{phrase}:{DETECTOR_SOURCE_ID}")),
        }
    }
}

#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum DetectionError {
    #[error("detection {index}: box {bbox:?} has a non-finite coordinate")]
    NonFinite { index: usize, bbox: [f32; 4] },
    #[error("detection {index}: box {bbox:?} is inverted (x2 < x1 or y2 < y1)")]
    Inverted { index: usize, bbox: [f32; 4] },
    #[error("detection {index}: box {bbox:?} lies outside the {width}x{height} image")]
    OutOfImage { index: usize, bbox: [f32; 4], width: usize, height: usize },
    #[error("{count} detections, over the limit of {limit} per frame")]
    TooMany { count: usize, limit: usize },
    #[error("detection {index}: score {score} is not finite")]
    BadScore { index: usize, score: f32 },
}

/// Checks detections against the image they belong to.
pub fn validate_detections(
    dets: &[Detection],
    width: usize,
    height: usize,
    max_boxes: usize,
) -> Result<(), DetectionError> {
    if dets.len() > max_boxes {
        return Err(DetectionError::TooMany { count: dets.len(), limit: max_boxes });
    }
    for (index, d) in dets.iter().enumerate() {
        let b = d.bbox;
        if b.iter().any(|v| !v.is_finite()) {
            return Err(DetectionError::NonFinite { index, bbox: b });
        }
        if b[2] < b[0] || b[3] < b[1] {
            return Err(DetectionError::Inverted { index, bbox: b });
        }
        if b[0] < 0.0 || b[1] < 0.0 || b[2] > width as f32 || b[3] > height as f32 {
            return Err(DetectionError::OutOfImage { index, bbox: b, width, height });
        }
        if let Some(score) = d.score {
            if !score.is_finite() {
                return Err(DetectionError::BadScore { index, score });
            }
        }
    }
    Ok(())
}

/// A decoded frame with its detections, ready to be prepared for the model.
#[derive(Clone, Debug)]
pub struct FrameSubmission {
    pub frame_id: String,
    pub image: RgbFrame,
    pub detections: Vec<Detection>,
    pub box_source: BoxSource,
}

impl FrameSubmission {
    pub fn image_size(&self) -> (u32, u32) {
        (self.image.width as u32, self.image.height as u32)
    }

    /// Normalised 224 x 224 pixels and the boxes in model space.
    pub fn prepare(&self) -> PreparedFrame {
        let (w, h) = (self.image.width, self.image.height);
        PreparedFrame {
            pixels: pixel_values(&self.image),
            boxes_224: self.detections.iter().map(|d| box_to_model_space(d.bbox, w, h, self.box_source)).collect(),
        }
    }
}

/// The mapper's view of a frame once the model has run on it.
pub fn mapper_input(
    frame_id: &str,
    image_size: (u32, u32),
    detections: &[Detection],
    prepared: &PreparedFrame,
    vectors: FrameVectors,
) -> FrameInput {
    FrameInput {
        frame_id: frame_id.to_string(),
        place: vectors.place,
        detections: detections
            .iter()
            .zip(&prepared.boxes_224)
            .zip(vectors.objects)
            .map(|((d, b), vector)| DetectionInput {
                bbox: *b,
                vector,
                label: d.label,
                score: d.score,
                uniq: d.uniq.clone(),
            })
            .collect(),
        image_size,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn det(b: [f32; 4]) -> Detection {
        Detection { bbox: b, label: None, score: None, uniq: None }
    }

    #[test]
    fn rejects_bad_boxes() {
        let v = |b| validate_detections(&[det(b)], 256, 192, 10);
        assert!(v([0.0, 0.0, 256.0, 192.0]).is_ok());
        assert!(matches!(v([f32::NAN, 0.0, 1.0, 1.0]), Err(DetectionError::NonFinite { .. })));
        assert!(matches!(v([5.0, 0.0, 1.0, 1.0]), Err(DetectionError::Inverted { .. })));
        assert!(matches!(v([-1.0, 0.0, 1.0, 1.0]), Err(DetectionError::OutOfImage { .. })));
        assert!(matches!(v([0.0, 0.0, 1.0, 193.0]), Err(DetectionError::OutOfImage { .. })));
        let many = vec![det([0.0, 0.0, 1.0, 1.0]); 11];
        assert!(matches!(validate_detections(&many, 256, 192, 10), Err(DetectionError::TooMany { .. })));
    }

    #[test]
    fn prepare_scales_boxes_by_source() {
        let image = RgbFrame::new(256, 192, vec![0; 256 * 192 * 3]);
        let mut s = FrameSubmission {
            frame_id: "1".into(),
            image,
            detections: vec![det([10.5, 20.0, 100.0, 150.0])],
            box_source: BoxSource::GroundTruth,
        };
        assert_eq!(s.prepare().boxes_224[0], [9.0, 23.0, 87.0, 175.0]);
        s.box_source = BoxSource::Detector;
        assert!((s.prepare().boxes_224[0][0] - 9.1875).abs() < 1e-6);
    }
}
