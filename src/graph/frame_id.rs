//! What a frame id may be. Ids name graph nodes and land verbatim in every export (JSON,
//! GraphML, hloc pairs files, URLs of thumbnails), so the rule is the intersection of what
//! those formats carry unchanged: printable characters only, no whitespace (a pairs line
//! is `a b`), no control or invisible formatting characters, no Unicode noncharacters
//! (XML 1.0 forbids U+FFFE/U+FFFF), and at most [`MAX_FRAME_ID_BYTES`] bytes of UTF-8.

use std::fmt::Write as _;

/// Longest frame id, in bytes of UTF-8.
pub const MAX_FRAME_ID_BYTES: usize = 256;

#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum FrameIdError {
    #[error("frame_id must not be empty")]
    Empty,
    #[error("frame_id is {len} bytes long; at most {MAX_FRAME_ID_BYTES} are allowed")]
    TooLong { len: usize },
    #[error("frame_id contains {0}, which is not allowed (printable characters only, no whitespace)")]
    BadChar(String),
}

/// Characters that print nothing, or that some consumer of an export would reject or
/// rewrite, although they are neither whitespace nor controls to `char`.
fn is_invisible_or_nonchar(c: char) -> bool {
    let u = c as u32;
    matches!(u,
        // soft hyphen; zero-width space, joiners, direction marks; bidi embeddings and
        // isolates (they reorder the text around them); word joiner .. invisible operators;
        // the byte order mark.
        0xAD | 0x200B..=0x200F | 0x202A..=0x202E | 0x2060..=0x206F | 0xFEFF
        // interlinear annotation and object replacement; noncharacters.
        | 0xFFF9..=0xFFFB | 0xFDD0..=0xFDEF)
        || u & 0xFFFE == 0xFFFE
}

fn is_allowed(c: char) -> bool {
    !(c.is_control() || c.is_whitespace() || is_invisible_or_nonchar(c))
}

/// Checks `id` against the rule above.
pub fn check_frame_id(id: &str) -> Result<(), FrameIdError> {
    if id.is_empty() {
        return Err(FrameIdError::Empty);
    }
    if id.len() > MAX_FRAME_ID_BYTES {
        return Err(FrameIdError::TooLong { len: id.len() });
    }
    match id.chars().find(|&c| !is_allowed(c)) {
        Some(c) => Err(FrameIdError::BadChar(format!("U+{:04X}", c as u32))),
        None => Ok(()),
    }
}

/// `id` as one whitespace-free token for line formats (hloc pairs). Ids that pass
/// [`check_frame_id`] come back unchanged; ids stored before the rule existed get each
/// offending character percent-encoded as UTF-8 (and `%` itself then too, so the mapping
/// stays reversible), so one edge is still exactly one `a b` line.
pub fn pairs_token(id: &str) -> std::borrow::Cow<'_, str> {
    if check_frame_id(id).is_ok() || (id.len() > MAX_FRAME_ID_BYTES && id.chars().all(is_allowed)) {
        return id.into();
    }
    if id.is_empty() {
        return "%".into();
    }
    let mut out = String::with_capacity(id.len() + 8);
    for c in id.chars() {
        if is_allowed(c) && c != '%' {
            out.push(c);
        } else {
            let mut buf = [0u8; 4];
            for b in c.encode_utf8(&mut buf).bytes() {
                let _ = write!(out, "%{b:02X}");
            }
        }
    }
    out.into()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_rule() {
        for ok in ["590.360", "a\"b<c>&d'e", "🦀frame", "é", &"x".repeat(256), &"é".repeat(128)] {
            assert_eq!(check_frame_id(ok), Ok(()), "{ok:?}");
        }
        assert_eq!(check_frame_id(""), Err(FrameIdError::Empty));
        assert_eq!(check_frame_id(&"x".repeat(257)), Err(FrameIdError::TooLong { len: 257 }));
        for bad in [
            "a b",
            "a\tb",
            "a\nb",
            "a\u{0}b",
            "\u{7f}",
            "\u{85}",
            "a\u{a0}b",
            "\u{200b}",
            "\u{fffe}",
            "\u{ffff}",
            "\u{1fffe}",
            "\u{202e}x",
            "\u{feff}",
        ] {
            assert!(matches!(check_frame_id(bad), Err(FrameIdError::BadChar(_))), "{bad:?}");
        }
    }

    #[test]
    fn pairs_tokens_have_no_whitespace() {
        assert_eq!(pairs_token("a\"b"), "a\"b");
        assert_eq!(pairs_token("50%"), "50%");
        assert_eq!(pairs_token("a b%"), "a%20b%25");
        assert_eq!(pairs_token("x\u{2028}y"), "x%E2%80%A8y");
        assert_eq!(pairs_token(""), "%");
    }
}
