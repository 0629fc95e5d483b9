//! Small JPEG previews of the frames, for the viewer's place nodes and hover panel. The
//! store keeps them with the frames (`SessionStore::append_with_thumbnails`), so they
//! survive a restart and go with the session.

use std::io::Cursor;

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
}
