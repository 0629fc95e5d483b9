//! Record keys as plain bytes, laid out here rather than by the database: the embedded
//! store's tables are keyed by `&[u8]`, which redb compares byte by byte and never decodes,
//! so a damaged key is only ever a wrong key, never a panic inside the database (redb's own
//! `&str` keys are decoded with `unwrap` on every comparison). The same bytes name a record
//! in the codec's checksum ([`crate::store::codec::encode_at`]), so a record moved under
//! another key (a flipped byte in the key, a row moved by hand) fails to decode instead of
//! being read as another session's or another frame's.
//!
//! Layouts:
//! - a session's own records: the id's UTF-8 bytes;
//! - a numbered record of a session (frame, thumbnail, snapshot chunk): the id's length
//!   (u32, big-endian), the id, the number (u64, big-endian). Big-endian keeps a session's
//!   records in number order under redb's byte order, and the length prefix keeps every
//!   session's records one contiguous range whatever bytes its id holds.
//!
//! A key whose id is not UTF-8 cannot name a session; it is shown as [`damaged_key_id`]
//! (`key:` and the key's bytes in hex), which [`raw_key_of`] reads back, so an operator
//! can still list and delete it.

use crate::store::StoreError;

/// Prefix of the name a key gets when its bytes are not a session id.
pub const DAMAGED_KEY_PREFIX: &str = "key:";

/// The key of a session's own record (row, snapshot header).
pub fn session(id: &str) -> Vec<u8> {
    id.as_bytes().to_vec()
}

/// The key of record `n` of session `id` (a frame, a thumbnail, a snapshot chunk).
pub fn numbered(id: &str, n: u64) -> Vec<u8> {
    numbered_raw(id.as_bytes(), n)
}

/// [`numbered`] for an id given as raw bytes (a damaged one included).
pub fn numbered_raw(id: &[u8], n: u64) -> Vec<u8> {
    let mut key = Vec::with_capacity(4 + id.len() + 8);
    key.extend_from_slice(&(id.len() as u32).to_be_bytes());
    key.extend_from_slice(id);
    key.extend_from_slice(&n.to_be_bytes());
    key
}

/// The first and last possible key of session `id`'s numbered records (inclusive).
pub fn numbered_range(id: &[u8]) -> (Vec<u8>, Vec<u8>) {
    (numbered_raw(id, 0), numbered_raw(id, u64::MAX))
}

/// The session id a session key names.
pub fn parse_session(key: &[u8]) -> Result<&str, StoreError> {
    std::str::from_utf8(key).map_err(|e| StoreError::Corrupt {
        what: "session key",
        detail: format!("{} is not a session id ({e})", damaged_key_id(key)),
    })
}

/// The (raw id, number) a numbered key holds, without decoding the id.
pub fn split_numbered(key: &[u8]) -> Result<(&[u8], u64), StoreError> {
    let bad = |why: &str| StoreError::Corrupt { what: "record key", detail: format!("{}: {why}", damaged_key_id(key)) };
    let (len, rest) = key.split_first_chunk::<4>().ok_or_else(|| bad("shorter than its length prefix"))?;
    let len = u32::from_be_bytes(*len) as usize;
    if rest.len() != len.saturating_add(8) {
        return Err(bad(&format!("an id of {len} bytes and a number do not fill its {} bytes", key.len())));
    }
    let (id, n) = rest.split_at(len);
    let n: [u8; 8] = n.try_into().map_err(|_| bad("no number"))?;
    Ok((id, u64::from_be_bytes(n)))
}

/// The (session id, number) a numbered key names.
pub fn parse_numbered(key: &[u8]) -> Result<(&str, u64), StoreError> {
    let (id, n) = split_numbered(key)?;
    let id = std::str::from_utf8(id).map_err(|e| StoreError::Corrupt {
        what: "record key",
        detail: format!("{}: its session id is not UTF-8 ({e})", damaged_key_id(key)),
    })?;
    Ok((id, n))
}

/// How a key that names no session is listed: `key:` and its bytes in hex.
pub fn damaged_key_id(key: &[u8]) -> String {
    format!("{DAMAGED_KEY_PREFIX}{}", hex::encode(key))
}

/// The raw key bytes of an id written by [`damaged_key_id`] whose bytes are indeed no
/// session id; None for an ordinary id.
pub fn raw_key_of(id: &str) -> Option<Vec<u8>> {
    let raw = hex::decode(id.strip_prefix(DAMAGED_KEY_PREFIX)?).ok()?;
    std::str::from_utf8(&raw).is_err().then_some(raw)
}

/// The key bytes a listed id stands for: the raw bytes of a damaged key, else the id.
pub fn session_key_of(id: &str) -> Vec<u8> {
    raw_key_of(id).unwrap_or_else(|| session(id))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn numbered_keys_round_trip_and_sort_by_number_within_a_session() {
        for id in ["", "a", "s1", "ünï", "a\u{0}b"] {
            for n in [0, 1, 255, 256, u64::MAX] {
                assert_eq!(parse_numbered(&numbered(id, n)).unwrap(), (id, n));
            }
            let keys: Vec<Vec<u8>> = [0u64, 1, 2, 255, 256, 70_000].iter().map(|&n| numbered(id, n)).collect();
            assert!(keys.windows(2).all(|w| w[0] < w[1]), "{id:?}");
            let (lo, hi) = numbered_range(id.as_bytes());
            assert!(keys.iter().all(|k| &lo <= k && k <= &hi));
        }
        // Another session's records are outside the range, even one whose id extends it.
        let (lo, hi) = numbered_range(b"s1");
        for other in ["s", "s10", "s2", ""] {
            let k = numbered(other, 5);
            assert!(k < lo || k > hi, "{other:?}");
        }
    }

    #[test]
    fn damaged_keys_are_typed_errors_never_panics() {
        let good = numbered("sess", 3);
        for cut in 0..good.len() {
            assert!(split_numbered(&good[..cut]).is_err(), "cut {cut}");
        }
        let mut long = good.clone();
        long.push(0);
        assert!(split_numbered(&long).is_err());
        let mut huge = good.clone();
        huge[0] = 0xFF;
        assert!(split_numbered(&huge).is_err());
        let bad_utf8 = numbered_raw(&[0x73, 0xFF], 1);
        assert!(matches!(parse_numbered(&bad_utf8), Err(StoreError::Corrupt { .. })));
        assert!(parse_session(&[0xC3]).is_err());
        // Every single-byte change of a key either fails or names another record.
        for i in 0..good.len() {
            for bit in 0..8 {
                let mut k = good.clone();
                k[i] ^= 1 << bit;
                if let Ok(parsed) = parse_numbered(&k) {
                    assert_ne!(parsed, ("sess", 3));
                }
            }
        }
    }

    #[test]
    fn damaged_key_names_read_back_and_never_shadow_a_real_id() {
        let raw = [0x61, 0xFF, 0x62];
        let id = damaged_key_id(&raw);
        assert_eq!(id, "key:61ff62");
        assert_eq!(raw_key_of(&id), Some(raw.to_vec()));
        assert_eq!(session_key_of(&id), raw.to_vec());
        // A name of that form over bytes that are an id is that id, not a raw key.
        assert_eq!(raw_key_of(&damaged_key_id(b"ab")), None);
        assert_eq!(raw_key_of("9f2c"), None);
        assert_eq!(session_key_of("9f2c"), b"9f2c".to_vec());
    }
}
