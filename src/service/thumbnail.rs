//! Small JPEG previews of the frames, for the viewer's place nodes and hover panel, and the
//! per-session store the server fills as frames are accepted.

use std::collections::HashMap;
use std::io::Cursor;
use std::sync::{Arc, RwLock};

use image::codecs::jpeg::JpegEncoder;
use image::imageops::FilterType;
use image::{ExtendedColorType, ImageBuffer, Rgb, RgbImage};
use thiserror::Error;

use crate::model::preprocess::RgbFrame;

/// Longest side of the stored frame previews, in pixels.
pub const THUMBNAIL_MAX_SIDE: u32 = 160;

/// Good enough for a 160-pixel preview, a few kB per frame.
const JPEG_QUALITY: u8 = 75;

#[derive(Debug, Error)]
pub enum ThumbnailError {
    #[error("thumbnail size must be positive")]
    ZeroSize,
    #[error("frame buffer does not match its {width}x{height} size")]
    BadBuffer { width: usize, height: usize },
    #[error("JPEG encoding failed: {0}")]
    Encode(#[from] image::ImageError),
}

/// A JPEG of `frame` scaled so its longer side is at most `max_side` (never enlarged),
/// aspect ratio kept.
pub fn make_thumbnail(frame: &RgbFrame, max_side: u32) -> Result<Vec<u8>, ThumbnailError> {
    if max_side == 0 || frame.width == 0 || frame.height == 0 {
        return Err(ThumbnailError::ZeroSize);
    }
    let (w, h) = (frame.width as u32, frame.height as u32);
    // A view of the frame, not a copy: at 4096x4096 a copy is 48 MiB per decode slot.
    let image = ImageBuffer::<Rgb<u8>, &[u8]>::from_raw(w, h, &frame.data[..])
        .ok_or(ThumbnailError::BadBuffer { width: frame.width, height: frame.height })?;
    let scale = (f64::from(max_side) / f64::from(w.max(h))).min(1.0);
    let (tw, th) = (((f64::from(w) * scale).round() as u32).max(1), ((f64::from(h) * scale).round() as u32).max(1));
    let mut out = Cursor::new(Vec::new());
    let mut jpeg = JpegEncoder::new_with_quality(&mut out, JPEG_QUALITY);
    if (tw, th) == (w, h) {
        jpeg.encode(&frame.data, w, h, ExtendedColorType::Rgb8)?;
    } else {
        let small: RgbImage = image::imageops::resize(&image, tw, th, FilterType::Triangle);
        jpeg.encode_image(&small)?;
    }
    Ok(out.into_inner())
}

/// JPEG bytes by frame id, for one session.
type FrameThumbnails = HashMap<String, Arc<[u8]>>;

/// Thumbnails by session and frame id. Shared between the ingest path (writes once per
/// accepted frame) and the viewer routes (reads); the bytes are shared, not copied, on read.
#[derive(Default)]
pub struct ThumbnailStore {
    sessions: RwLock<HashMap<String, FrameThumbnails>>,
}

impl ThumbnailStore {
    pub fn new() -> ThumbnailStore {
        ThumbnailStore::default()
    }

    pub fn insert(&self, session: &str, frame_id: &str, jpeg: Vec<u8>) {
        let mut sessions = self.sessions.write().unwrap_or_else(|e| e.into_inner());
        sessions.entry(session.to_string()).or_default().insert(frame_id.to_string(), jpeg.into());
    }

    pub fn get(&self, session: &str, frame_id: &str) -> Option<Arc<[u8]>> {
        let sessions = self.sessions.read().unwrap_or_else(|e| e.into_inner());
        sessions.get(session)?.get(frame_id).cloned()
    }

    /// Forgets a deleted session's thumbnails.
    pub fn remove_session(&self, session: &str) {
        self.sessions.write().unwrap_or_else(|e| e.into_inner()).remove(session);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn gradient(width: usize, height: usize) -> RgbFrame {
        let data = (0..width * height).flat_map(|i| [(i % 256) as u8, (i / width % 256) as u8, 128]).collect();
        RgbFrame::new(width, height, data)
    }

    #[test]
    fn keeps_the_aspect_ratio_and_never_enlarges() {
        let decode = |bytes: &[u8]| image::load_from_memory_with_format(bytes, image::ImageFormat::Jpeg).unwrap();
        let t = decode(&make_thumbnail(&gradient(256, 192), 160).unwrap());
        assert_eq!((t.width(), t.height()), (160, 120));
        let t = decode(&make_thumbnail(&gradient(30, 90), 45).unwrap());
        assert_eq!((t.width(), t.height()), (15, 45));
        let t = decode(&make_thumbnail(&gradient(64, 48), 160).unwrap());
        assert_eq!((t.width(), t.height()), (64, 48));
    }

    #[test]
    fn zero_size_is_an_error() {
        assert!(matches!(make_thumbnail(&gradient(4, 4), 0), Err(ThumbnailError::ZeroSize)));
    }

    #[test]
    fn store_is_per_session() {
        let store = ThumbnailStore::new();
        store.insert("s1", "f", vec![1, 2]);
        store.insert("s2", "f", vec![3]);
        assert_eq!(store.get("s1", "f").as_deref(), Some(&[1u8, 2][..]));
        store.remove_session("s1");
        assert!(store.get("s1", "f").is_none());
        assert_eq!(store.get("s2", "f").as_deref(), Some(&[3u8][..]));
    }
}
