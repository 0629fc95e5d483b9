//! How records are laid out in the store: one format byte, an 8-byte checksum, then
//! postcard (serde, compact: varint lengths, f32 as 4 little-endian bytes, so a vector
//! costs its own bytes plus a length). The format byte lets a later layout be told apart
//! from this one instead of being misread; the checksum (the first 8 bytes of the body's
//! SHA-256) turns a flipped bit on disk into a `Corrupt` error instead of a silently
//! different similarity or box. Format 1 (no checksum) records, written before it
//! existed, are still read.

use serde::de::DeserializeOwned;
use serde::Serialize;
use sha2::{Digest, Sha256};

use crate::store::StoreError;

/// What this build writes. Bump when any stored type changes shape; older records then
/// fail to decode loudly.
pub const FORMAT: u8 = 2;
/// The layout before checksums: format byte + postcard.
pub const FORMAT_UNCHECKED: u8 = 1;
const CHECKSUM_BYTES: usize = 8;

fn checksum(body: &[u8]) -> [u8; CHECKSUM_BYTES] {
    let digest = Sha256::digest(body);
    let mut out = [0u8; CHECKSUM_BYTES];
    out.copy_from_slice(&digest[..CHECKSUM_BYTES]);
    out
}

pub fn encode<T: Serialize>(what: &'static str, value: &T) -> Result<Vec<u8>, StoreError> {
    let mut out = postcard::to_extend(value, vec![FORMAT; 1 + CHECKSUM_BYTES])
        .map_err(|e| StoreError::Encode { what, detail: e.to_string() })?;
    let sum = checksum(&out[1 + CHECKSUM_BYTES..]);
    out[1..1 + CHECKSUM_BYTES].copy_from_slice(&sum);
    Ok(out)
}

/// [`crate::store::Snapshot`]'s layout, borrowing the mapper so saving does not clone it.
#[derive(Serialize)]
pub struct SnapshotRef<'a> {
    pub frames: u64,
    pub mapper: &'a crate::graph::mapper::Mapper,
}

pub fn decode<T: DeserializeOwned>(what: &'static str, bytes: &[u8]) -> Result<T, StoreError> {
    let corrupt = |detail: String| StoreError::Corrupt { what, detail };
    match bytes.split_first() {
        Some((&FORMAT, rest)) => {
            if rest.len() < CHECKSUM_BYTES {
                return Err(corrupt(format!("{} bytes, shorter than its checksum", bytes.len())));
            }
            let (sum, body) = rest.split_at(CHECKSUM_BYTES);
            if sum != checksum(body) {
                return Err(corrupt("checksum mismatch (the stored bytes were changed)".into()));
            }
            postcard::from_bytes(body).map_err(|e| corrupt(e.to_string()))
        }
        Some((&FORMAT_UNCHECKED, body)) => postcard::from_bytes(body).map_err(|e| corrupt(e.to_string())),
        Some((other, _)) => {
            Err(corrupt(format!("record format {other}, this build reads {FORMAT_UNCHECKED} and {FORMAT}")))
        }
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
        // Floats dominate; the rest (ids, lengths, tags, the checksum) is a few dozen bytes.
        assert!(bytes.len() < floats + 48, "{} bytes for {floats} bytes of floats", bytes.len());
    }

    #[test]
    fn truncated_or_foreign_records_are_corrupt_not_misread() {
        let bytes = encode("frame", &frame()).unwrap();
        for cut in [0, 1, 5, bytes.len() / 2, bytes.len() - 1] {
            let err = decode::<FrameInput>("frame", &bytes[..cut]).unwrap_err();
            assert!(matches!(err, StoreError::Corrupt { what: "frame", .. }), "cut {cut}: {err}");
        }
        let mut other = bytes.clone();
        other[0] = FORMAT + 1;
        assert!(decode::<FrameInput>("frame", &other).unwrap_err().to_string().contains("record format"));
    }

    #[test]
    fn every_flipped_bit_is_detected() {
        let bytes = encode("frame", &frame()).unwrap();
        for i in 1..bytes.len() {
            for bit in 0..8 {
                let mut flipped = bytes.clone();
                flipped[i] ^= 1 << bit;
                let err = decode::<FrameInput>("frame", &flipped).unwrap_err();
                assert!(matches!(err, StoreError::Corrupt { .. }), "byte {i} bit {bit}: {err}");
            }
        }
    }

    #[test]
    fn unchecked_records_of_format_1_are_still_read() {
        let old = postcard::to_extend(&frame(), vec![FORMAT_UNCHECKED]).unwrap();
        assert_eq!(decode::<FrameInput>("frame", &old).unwrap(), frame());
    }
}
