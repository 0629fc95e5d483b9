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
    /// A 32-bit class index (stored wide): in that range a whole number written as a float
    /// (`38.0`) is read exactly, which serde_json does not promise past 2^53 / 10.
    #[serde(default, skip_serializing_if = "Option::is_none", deserialize_with = "whole_number::option_i32")]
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

/// Integers as JSON counts them: `38.0` is the integer 38 (JSON Schema's `integer`, and
/// clients that write every number as a float), `38.5` is no integer. Plain serde refuses
/// `38.0` for an integer field, which refused requests their schema allows.
pub mod whole_number {
    use std::fmt;
    use std::marker::PhantomData;

    use serde::de::{self, Deserializer, Visitor};

    struct Whole<T>(PhantomData<T>);

    impl<T: TryFrom<i128>> Visitor<'_> for Whole<T> {
        type Value = T;

        fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
            write!(f, "an integer in the range of {}", std::any::type_name::<T>())
        }

        fn visit_i128<E: de::Error>(self, v: i128) -> Result<T, E> {
            T::try_from(v).map_err(|_| E::invalid_value(de::Unexpected::Other(&v.to_string()), &self))
        }

        fn visit_i64<E: de::Error>(self, v: i64) -> Result<T, E> {
            self.visit_i128(v.into())
        }

        fn visit_u64<E: de::Error>(self, v: u64) -> Result<T, E> {
            self.visit_i128(v.into())
        }

        fn visit_f64<E: de::Error>(self, v: f64) -> Result<T, E> {
            // Below 2^64 in magnitude a whole f64 converts to i128 exactly.
            if v.fract() == 0.0 && v.abs() < 18_446_744_073_709_551_616.0 {
                self.visit_i128(v as i128)
            } else {
                Err(E::invalid_type(de::Unexpected::Float(v), &self))
            }
        }
    }

    struct Optional<T>(PhantomData<T>);

    impl<'de, T: TryFrom<i128>> Visitor<'de> for Optional<T> {
        type Value = Option<T>;

        fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
            f.write_str("an integer or null")
        }

        fn visit_none<E: de::Error>(self) -> Result<Option<T>, E> {
            Ok(None)
        }

        fn visit_unit<E: de::Error>(self) -> Result<Option<T>, E> {
            Ok(None)
        }

        fn visit_some<D: Deserializer<'de>>(self, d: D) -> Result<Option<T>, D::Error> {
            d.deserialize_any(Whole(PhantomData)).map(Some)
        }
    }

    /// For `Option<integer>` fields: null, absent (with `#[serde(default)]`) or a whole number.
    pub fn option<'de, D: Deserializer<'de>, T: TryFrom<i128>>(d: D) -> Result<Option<T>, D::Error> {
        d.deserialize_option(Optional(PhantomData))
    }

    /// [`option`] for a 32-bit value kept in an `i64`.
    pub fn option_i32<'de, D: Deserializer<'de>>(d: D) -> Result<Option<i64>, D::Error> {
        option::<D, i32>(d).map(|v| v.map(i64::from))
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

    #[test]
    fn labels_are_integers_as_json_counts_them() {
        let label = |json: &str| serde_json::from_str::<Detection>(json).map(|d| d.label);
        assert_eq!(label(r#"{"bbox": [0, 0, 1, 1]}"#).unwrap(), None);
        assert_eq!(label(r#"{"bbox": [0, 0, 1, 1], "label": null}"#).unwrap(), None);
        assert_eq!(label(r#"{"bbox": [0, 0, 1, 1], "label": 38}"#).unwrap(), Some(38));
        assert_eq!(label(r#"{"bbox": [0, 0, 1, 1], "label": 38.0}"#).unwrap(), Some(38));
        assert_eq!(label(r#"{"bbox": [0, 0, 1, 1], "label": -5e3}"#).unwrap(), Some(-5000));
        assert_eq!(label(r#"{"bbox": [0, 0, 1, 1], "label": -2147483648.0}"#).unwrap(), Some(i64::from(i32::MIN)));
        assert_eq!(label(r#"{"bbox": [0, 0, 1, 1], "label": 2147483647}"#).unwrap(), Some(i64::from(i32::MAX)));
        for bad in ["38.5", "1e300", "2147483648", "-2012111693875951.0", "\"38\"", "true"] {
            let json = format!(r#"{{"bbox": [0, 0, 1, 1], "label": {bad}}}"#);
            assert!(label(&json).is_err(), "label {bad} was accepted");
        }
    }
}
