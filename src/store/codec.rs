//! How records are laid out in the store: one format byte, then postcard (serde, compact:
//! varint lengths, f32 as 4 little-endian bytes, so a vector costs its own bytes plus a
//! length). The format byte lets a later layout be told apart from this one instead of being
//! misread.

use serde::de::DeserializeOwned;
use serde::Serialize;

use crate::store::StoreError;

/// Bump when any stored type changes shape; older records then fail to decode loudly.
pub const FORMAT: u8 = 1;

pub fn encode<T: Serialize>(what: &'static str, value: &T) -> Result<Vec<u8>, StoreError> {
    postcard::to_extend(value, vec![FORMAT]).map_err(|e| StoreError::Encode { what, detail: e.to_string() })
}

pub fn decode<T: DeserializeOwned>(what: &'static str, bytes: &[u8]) -> Result<T, StoreError> {
    let corrupt = |detail: String| StoreError::Corrupt { what, detail };
    match bytes.split_first() {
        Some((&FORMAT, body)) => postcard::from_bytes(body).map_err(|e| corrupt(e.to_string())),
        Some((other, _)) => Err(corrupt(format!("record format {other}, this build reads {FORMAT}"))),
        None => Err(corrupt("empty record".into())),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::graph::mapper::{DetectionInput, FrameInput};

    fn frame() -> FrameInput {
        FrameInput {
            frame_id: "f1".into(),
            place: vec![0.5, -1.25, f32::MIN_POSITIVE, 3.0e38],
            detections: vec![DetectionInput {
                bbox: [1.0, 2.0, 3.5, 4.0],
                vector: vec![0.1; 8],
                label: Some(7),
                score: Some(0.9),
                uniq: Some("chair:12".into()),
            }],
            image_size: (256, 192),
        }
    }

    #[test]
    fn frame_round_trips_bit_exactly_and_compactly() {
        let f = frame();
        let bytes = encode("frame", &f).unwrap();
        assert_eq!(decode::<FrameInput>("frame", &bytes).unwrap(), f);
        let floats = (f.place.len() + f.detections[0].vector.len() + 4 + 1) * 4;
        // Floats dominate; the rest (ids, lengths, tags) is a few dozen bytes.
        assert!(bytes.len() < floats + 40, "{} bytes for {floats} bytes of floats", bytes.len());
    }

    #[test]
    fn truncated_or_foreign_records_are_corrupt_not_misread() {
        let bytes = encode("frame", &frame()).unwrap();
        for cut in [0, 1, bytes.len() / 2, bytes.len() - 1] {
            let err = decode::<FrameInput>("frame", &bytes[..cut]).unwrap_err();
            assert!(matches!(err, StoreError::Corrupt { what: "frame", .. }), "cut {cut}: {err}");
        }
        let mut other = bytes.clone();
        other[0] = FORMAT + 1;
        assert!(decode::<FrameInput>("frame", &other).unwrap_err().to_string().contains("record format"));
    }
}
