//! How records are laid out in the store: one format byte, an 8-byte checksum, then
//! postcard (serde, compact: varint lengths, f32 as 4 little-endian bytes, so a vector
//! costs its own bytes plus a length). The format byte lets a later layout be told apart
//! from this one instead of being misread; the checksum (the first 8 bytes of a SHA-256)
//! turns a flipped bit on disk into a `Corrupt` error instead of a silently different
//! similarity or box.
//!
//! Format 3 (written now) checksums the record's kind (`what`: "frame", "session row", ...)
//! and its key ([`crate::store::keys`]) with the body, so a record is only ever read under
//! the key and in the table it was written to: one whose key was damaged, or that was moved
//! (by hand, or by damage to the database's own pages), fails its checksum instead of being
//! served as another session's or another frame's data. The kind strings are therefore part
//! of the format: never rename one. Records of format 2 (checksum of the body alone),
//! written before, are still read. Format 1 (no checksum at all) is not read in place: a
//! flipped bit in a format byte would turn any record into one (3 ^ 2 = 1) and have its
//! checksum read as data; the only format-1 records are those of files older than the
//! checksums, which [`rebind`] carries into format 3 once, when such a file is moved to the
//! embedded store's layout 2.
//!
//! Every decode of stored bytes returns a typed error ([`StoreError::Corrupt`]); none panics.

use serde::de::DeserializeOwned;
use serde::Serialize;
use sha2::{Digest, Sha256};

use crate::store::StoreError;

/// What this build writes. Bump when any stored type changes shape; older records then
/// fail to decode loudly.
pub const FORMAT: u8 = 3;
/// The layout before records were bound to their key: checksum of the body alone.
pub const FORMAT_UNBOUND: u8 = 2;
/// The layout before checksums: format byte + postcard. Only [`rebind`] reads it.
pub const FORMAT_UNCHECKED: u8 = 1;
const CHECKSUM_BYTES: usize = 8;

fn truncated(digest: impl AsRef<[u8]>) -> [u8; CHECKSUM_BYTES] {
    let mut out = [0u8; CHECKSUM_BYTES];
    out.copy_from_slice(&digest.as_ref()[..CHECKSUM_BYTES]);
    out
}

/// Format 2's checksum: the body alone.
fn checksum_unbound(body: &[u8]) -> [u8; CHECKSUM_BYTES] {
    truncated(Sha256::digest(body))
}

/// Format 3's checksum: the kind, the key and the body (each length-prefixed where needed,
/// so no two (kind, key) pairs hash alike).
fn checksum_bound(what: &str, key: &[u8], body: &[u8]) -> [u8; CHECKSUM_BYTES] {
    let mut h = Sha256::new();
    h.update((what.len() as u32).to_le_bytes());
    h.update(what.as_bytes());
    h.update((key.len() as u32).to_le_bytes());
    h.update(key);
    h.update(body);
    truncated(h.finalize())
}

/// `value` as a record of kind `what` stored under `key`.
pub fn encode_at<T: Serialize>(what: &'static str, key: &[u8], value: &T) -> Result<Vec<u8>, StoreError> {
    let mut out = postcard::to_extend(value, vec![FORMAT; 1 + CHECKSUM_BYTES])
        .map_err(|e| StoreError::Encode { what, detail: e.to_string() })?;
    let sum = checksum_bound(what, key, &out[1 + CHECKSUM_BYTES..]);
    out[1..1 + CHECKSUM_BYTES].copy_from_slice(&sum);
    Ok(out)
}

/// A record bound to no key (the empty one).
pub fn encode<T: Serialize>(what: &'static str, value: &T) -> Result<Vec<u8>, StoreError> {
    encode_at(what, &[], value)
}

/// A record of format 2, as builds before format 3 wrote it (for tests of reading and
/// moving old files).
#[cfg(test)]
pub(crate) fn encode_unbound<T: Serialize>(value: &T) -> Vec<u8> {
    let mut out = postcard::to_extend(value, vec![FORMAT_UNBOUND; 1 + CHECKSUM_BYTES]).expect("encodes");
    let sum = checksum_unbound(&out[1 + CHECKSUM_BYTES..]);
    out[1..1 + CHECKSUM_BYTES].copy_from_slice(&sum);
    out
}

/// [`crate::store::Snapshot`]'s layout, borrowing the mapper so saving does not clone it.
#[derive(Serialize)]
pub struct SnapshotRef<'a> {
    pub frames: u64,
    pub mapper: &'a crate::graph::mapper::Mapper,
}

/// The body of a record of kind `what` read under `key`, its checksum verified.
fn verified_body<'a>(what: &'static str, key: &[u8], bytes: &'a [u8]) -> Result<&'a [u8], StoreError> {
    let corrupt = |detail: String| StoreError::Corrupt { what, detail };
    match bytes.split_first() {
        Some((&format @ (FORMAT | FORMAT_UNBOUND), rest)) => {
            if rest.len() < CHECKSUM_BYTES {
                return Err(corrupt(format!("{} bytes, shorter than its checksum", bytes.len())));
            }
            let (sum, body) = rest.split_at(CHECKSUM_BYTES);
            let expected = if format == FORMAT { checksum_bound(what, key, body) } else { checksum_unbound(body) };
            if sum != expected {
                return Err(corrupt(if format == FORMAT {
                    "checksum mismatch (the stored bytes were changed, or this is not the record stored under this key)"
                        .into()
                } else {
                    "checksum mismatch (the stored bytes were changed)".into()
                }));
            }
            Ok(body)
        }
        Some((&FORMAT_UNCHECKED, _)) => Err(corrupt(format!(
            "record format {FORMAT_UNCHECKED} (no checksum) where only formats {FORMAT_UNBOUND} and {FORMAT} are stored: a damaged format byte"
        ))),
        Some((other, _)) => {
            Err(corrupt(format!("record format {other}, this build reads {FORMAT_UNBOUND} and {FORMAT}")))
        }
        None => Err(corrupt("empty record".into())),
    }
}

/// Decodes a record of kind `what` read under `key`.
pub fn decode_at<T: DeserializeOwned>(what: &'static str, key: &[u8], bytes: &[u8]) -> Result<T, StoreError> {
    let body = verified_body(what, key, bytes)?;
    postcard::from_bytes(body).map_err(|e| StoreError::Corrupt { what, detail: e.to_string() })
}

/// Decodes a record bound to no key (see [`encode`]).
pub fn decode<T: DeserializeOwned>(what: &'static str, bytes: &[u8]) -> Result<T, StoreError> {
    decode_at(what, &[], bytes)
}

/// A record written before records were bound to keys, as this build writes it under `key`
/// (for moving old records into a new layout without decoding them): a format-2 record
/// whose checksum holds is re-checksummed as format 3; a format-1 record, which has no
/// checksum to verify (its damage, if any, could never be found), is checksummed as it is;
/// any other record (one that fails its checksum) is kept byte for byte, so damage is never
/// blessed and is still found when the record is read.
pub fn rebind(what: &'static str, key: &[u8], bytes: &[u8]) -> Vec<u8> {
    let body = match bytes.split_first() {
        Some((&FORMAT_UNBOUND, _)) => verified_body(what, key, bytes).ok(),
        Some((&FORMAT_UNCHECKED, body)) => Some(body),
        _ => None,
    };
    let Some(body) = body else { return bytes.to_vec() };
    let mut out = Vec::with_capacity(1 + CHECKSUM_BYTES + body.len());
    out.push(FORMAT);
    out.extend_from_slice(&checksum_bound(what, key, body));
    out.extend_from_slice(body);
    out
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
    fn format_1_is_never_read_in_place_a_damaged_format_byte_would_make_one() {
        let old = postcard::to_extend(&frame(), vec![FORMAT_UNCHECKED]).unwrap();
        assert!(decode::<FrameInput>("frame", &old).is_err());
        let key = crate::store::keys::numbered("s", 1);
        let mut record = encode_at("frame", &key, &frame()).unwrap();
        record[0] ^= 2; // 3 -> 1
        let err = decode_at::<FrameInput>("frame", &key, &record).unwrap_err();
        assert!(err.to_string().contains("format byte"), "{err}");
        // Moved to format 3 as it is (nothing to verify) when an old file is moved.
        let rebound = rebind("frame", &key, &old);
        assert_eq!(decode_at::<FrameInput>("frame", &key, &rebound).unwrap(), frame());
    }

    /// Format 2 as it was written: the body's checksum alone.
    fn format_2(value: &FrameInput) -> Vec<u8> {
        encode_unbound(value)
    }

    #[test]
    fn a_record_is_read_only_under_its_own_key_and_kind() {
        let key = crate::store::keys::numbered("s1", 3);
        let bytes = encode_at("frame", &key, &frame()).unwrap();
        assert_eq!(decode_at::<FrameInput>("frame", &key, &bytes).unwrap(), frame());
        for other in [crate::store::keys::numbered("s1", 4), crate::store::keys::numbered("s3", 3), Vec::new()] {
            let err = decode_at::<FrameInput>("frame", &other, &bytes).unwrap_err();
            assert!(err.to_string().contains("checksum"), "{err}");
        }
        assert!(decode_at::<FrameInput>("thumbnail", &key, &bytes).is_err(), "another table's kind");
    }

    #[test]
    fn format_2_records_are_read_and_rebound_only_when_intact() {
        let old = format_2(&frame());
        let key = crate::store::keys::numbered("s", 0);
        assert_eq!(decode_at::<FrameInput>("frame", &key, &old).unwrap(), frame(), "read under any key");
        let rebound = rebind("frame", &key, &old);
        assert_eq!(rebound[0], FORMAT);
        assert_eq!(decode_at::<FrameInput>("frame", &key, &rebound).unwrap(), frame());
        assert!(decode_at::<FrameInput>("frame", b"other", &rebound).is_err());
        let mut damaged = old.clone();
        let mid = damaged.len() / 2;
        damaged[mid] ^= 4;
        assert_eq!(rebind("frame", &key, &damaged), damaged, "damage is kept, not blessed");
        let mut foreign = old.clone();
        foreign[0] = 9;
        assert_eq!(rebind("frame", &key, &foreign), foreign);
    }
}
