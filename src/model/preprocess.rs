//! Frame preprocessing exactly as the published pipeline: decode, PyTorch's antialiased
//! bilinear uint8 resize to the model size, `/255` + ImageNet normalisation, box scaling.
//!
//! The resize reproduces `torch.nn.functional.interpolate(uint8, antialias=True)` level for
//! level (reference-semantics.md section 1): separable weights computed the way ATen computes
//! them, width pass first, fused multiply-add accumulation in f32, round half to even.

use image::{ImageDecoder, ImageReader, Limits};
use std::io::Cursor;

pub const MODEL_SIZE: usize = 224;
const MEAN: [f32; 3] = [0.485, 0.456, 0.406];
const STD: [f32; 3] = [0.229, 0.224, 0.225];

#[derive(Debug, thiserror::Error)]
pub enum PreprocessError {
    #[error("image is empty (0 bytes)")]
    Empty,
    #[error("image format not recognised (PNG and JPEG are supported)")]
    UnknownFormat,
    #[error("image is {width}x{height} = {pixels} pixels, over the limit of {limit}")]
    TooManyPixels { width: u32, height: u32, pixels: u64, limit: u64 },
    #[error("image has a zero dimension ({width}x{height})")]
    ZeroSize { width: u32, height: u32 },
    #[error("image could not be decoded: {0}")]
    Decode(String),
}

/// An 8-bit RGB image, row-major, interleaved (HWC).
#[derive(Clone, Debug, PartialEq)]
pub struct RgbFrame {
    pub width: usize,
    pub height: usize,
    pub data: Vec<u8>,
}

impl RgbFrame {
    pub fn new(width: usize, height: usize, data: Vec<u8>) -> Self {
        assert_eq!(data.len(), width * height * 3, "RGB buffer size");
        Self { width, height, data }
    }
}

/// Decodes PNG or JPEG bytes to RGB, refusing images over `max_pixels` before any pixel
/// buffer is allocated (decompression bombs are stopped at the header).
pub fn decode_image(bytes: &[u8], max_pixels: u64) -> Result<RgbFrame, PreprocessError> {
    let (decoder, (width, height)) = checked_decoder(bytes, max_pixels)?;
    let img = image::DynamicImage::from_decoder(decoder).map_err(|e| PreprocessError::Decode(e.to_string()))?;
    let rgb = img.into_rgb8();
    Ok(RgbFrame::new(width as usize, height as usize, rgb.into_raw()))
}

/// The size `decode_image` would give, read from the header alone (no pixel buffer), with
/// the same refusals: how a request is admitted before any of its images is decoded.
pub fn probe_image(bytes: &[u8], max_pixels: u64) -> Result<(u32, u32), PreprocessError> {
    checked_decoder(bytes, max_pixels).map(|(_, size)| size)
}

/// A decoder past every check that needs only the header: known format, non-zero size,
/// at most `max_pixels`, and an allocation cap for the decode itself.
fn checked_decoder(bytes: &[u8], max_pixels: u64) -> Result<(impl ImageDecoder + '_, (u32, u32)), PreprocessError> {
    if bytes.is_empty() {
        return Err(PreprocessError::Empty);
    }
    let mut reader = ImageReader::new(Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| PreprocessError::Decode(e.to_string()))?;
    if reader.format().is_none() {
        return Err(PreprocessError::UnknownFormat);
    }
    let mut limits = Limits::default();
    limits.max_alloc = Some(max_pixels.saturating_mul(8).max(1 << 20));
    reader.limits(limits);
    let decoder = reader.into_decoder().map_err(|e| PreprocessError::Decode(e.to_string()))?;
    let (width, height) = decoder.dimensions();
    if width == 0 || height == 0 {
        return Err(PreprocessError::ZeroSize { width, height });
    }
    let pixels = width as u64 * height as u64;
    if pixels > max_pixels {
        return Err(PreprocessError::TooManyPixels { width, height, pixels, limit: max_pixels });
    }
    Ok((decoder, (width, height)))
}

/// Per-output-pixel taps of one axis of an antialiased bilinear resize.
struct AxisWeights {
    starts: Vec<usize>,
    /// `taps[i]` holds the weights for output i (normalised, f32).
    taps: Vec<Vec<f32>>,
}

/// ATen's `_compute_weights_aa` with the bilinear filter. The mixed f32/f64 arithmetic is
/// deliberate: ATen stores `center`, `scale`, `support` as f32 but evaluates some
/// expressions through doubles (`i + 0.5`, `+ 0.5` literals), and matching that keeps
/// every output level identical.
fn axis_weights(input: usize, output: usize) -> AxisWeights {
    let scale = (input as f64 / output as f64) as f32;
    let support: f32 = if scale >= 1.0 { scale } else { 1.0 };
    let invscale: f32 = if scale >= 1.0 { 1.0 / scale } else { 1.0 };
    let mut starts = Vec::with_capacity(output);
    let mut taps = Vec::with_capacity(output);
    for i in 0..output {
        let center = (scale as f64 * (i as f64 + 0.5)) as f32;
        let xmin = ((center - support) as f64 + 0.5).trunc().max(0.0) as i64;
        let xmax = (((center + support) as f64 + 0.5).trunc() as i64).min(input as i64);
        let xsize = (xmax - xmin).max(0) as usize;
        let mut w = Vec::with_capacity(xsize);
        let mut total: f32 = 0.0;
        for j in 0..xsize {
            let arg = (((j as i64 + xmin) as f32 - center) as f64 + 0.5) * invscale as f64;
            let x = (arg as f32).abs();
            let v = if x < 1.0 { 1.0 - x } else { 0.0 };
            w.push(v);
            total += v;
        }
        if total != 0.0 {
            for v in &mut w {
                *v /= total;
            }
        }
        starts.push(xmin as usize);
        taps.push(w);
    }
    AxisWeights { starts, taps }
}

#[inline]
fn accumulate(weights: &[f32], mut sample: impl FnMut(usize) -> f32) -> f32 {
    let mut acc = sample(0) * weights[0];
    for (j, &w) in weights.iter().enumerate().skip(1) {
        acc = sample(j).mul_add(w, acc);
    }
    acc
}

/// Antialiased bilinear resize of an RGB frame to `out_w` x `out_h`, uint8 result (HWC).
pub fn resize_antialias(frame: &RgbFrame, out_w: usize, out_h: usize) -> RgbFrame {
    let (in_w, in_h) = (frame.width, frame.height);
    let wx = axis_weights(in_w, out_w);
    let wy = axis_weights(in_h, out_h);
    // Pass 1 along the width; kept in f32 (no rounding before the second pass).
    let mut horizontal = vec![0f32; in_h * out_w * 3];
    for y in 0..in_h {
        let row = &frame.data[y * in_w * 3..(y + 1) * in_w * 3];
        for x in 0..out_w {
            let start = wx.starts[x];
            for c in 0..3 {
                horizontal[(y * out_w + x) * 3 + c] = accumulate(&wx.taps[x], |j| row[(start + j) * 3 + c] as f32);
            }
        }
    }
    let mut out = vec![0u8; out_h * out_w * 3];
    for y in 0..out_h {
        let start = wy.starts[y];
        for x in 0..out_w {
            for c in 0..3 {
                let v = accumulate(&wy.taps[y], |j| horizontal[((start + j) * out_w + x) * 3 + c]);
                out[(y * out_w + x) * 3 + c] = v.round_ties_even().clamp(0.0, 255.0) as u8;
            }
        }
    }
    RgbFrame::new(out_w, out_h, out)
}

/// `x/255`, then ImageNet mean/std, as planar CHW f32.
pub fn normalize(frame: &RgbFrame) -> Vec<f32> {
    let plane = frame.width * frame.height;
    let mut out = vec![0f32; 3 * plane];
    for (p, px) in frame.data.chunks_exact(3).enumerate() {
        for c in 0..3 {
            out[c * plane + p] = (px[c] as f32 / 255.0 - MEAN[c]) / STD[c];
        }
    }
    out
}

/// Resize to the model size and normalise: the published `pixel_values` of one frame.
pub fn pixel_values(frame: &RgbFrame) -> Vec<f32> {
    normalize(&resize_antialias(frame, MODEL_SIZE, MODEL_SIZE))
}

/// Where a box came from decides how it is scaled: the published loader truncates
/// ground-truth boxes to integers after scaling, detector boxes stay float.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum BoxSource {
    GroundTruth,
    Detector,
}

/// Maps a box `[x1, y1, x2, y2]` in original pixels to the 224 x 224 model space.
pub fn box_to_model_space(bbox: [f32; 4], width: usize, height: usize, source: BoxSource) -> [f32; 4] {
    // The published code multiplies an f32 tensor by the Python double `224 / size`,
    // which torch casts to f32 first.
    let sx = (MODEL_SIZE as f64 / width as f64) as f32;
    let sy = (MODEL_SIZE as f64 / height as f64) as f32;
    let scaled = [bbox[0] * sx, bbox[1] * sy, bbox[2] * sx, bbox[3] * sy];
    match source {
        BoxSource::GroundTruth => scaled.map(|v| v.trunc()),
        BoxSource::Detector => scaled,
    }
}

/// The box enlarged by `scale` around its centre and clamped to the model image, as the
/// published `enlarge_boxes` does before RoIAlign.
pub fn enlarge_box(bbox: [f32; 4], scale: f32) -> [f32; 4] {
    let limit = MODEL_SIZE as f32;
    let cx = (bbox[0] + bbox[2]) / 2.0;
    let cy = (bbox[1] + bbox[3]) / 2.0;
    let w = (bbox[2] - bbox[0]) * scale;
    let h = (bbox[3] - bbox[1]) * scale;
    [(cx - w / 2.0).max(0.0), (cy - h / 2.0).max(0.0), (cx + w / 2.0).min(limit), (cy + h / 2.0).min(limit)]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn weights_sum_to_one_and_cover_input() {
        for (i, o) in [(256, 224), (192, 224), (37, 16), (5, 224), (1000, 224)] {
            let w = axis_weights(i, o);
            for (s, taps) in w.starts.iter().zip(&w.taps) {
                let sum: f32 = taps.iter().sum();
                assert!((sum - 1.0).abs() < 1e-5, "{i}->{o}: sum {sum}");
                assert!(s + taps.len() <= i);
            }
        }
    }

    #[test]
    fn constant_image_stays_constant() {
        let frame = RgbFrame::new(256, 192, vec![77; 256 * 192 * 3]);
        let out = resize_antialias(&frame, 224, 224);
        assert!(out.data.iter().all(|&v| v == 77));
    }

    #[test]
    fn identity_size_is_identity() {
        let data: Vec<u8> = (0..(10 * 7 * 3)).map(|i| (i * 37 % 256) as u8).collect();
        let frame = RgbFrame::new(10, 7, data.clone());
        assert_eq!(resize_antialias(&frame, 10, 7).data, data);
    }

    #[test]
    fn gt_boxes_truncate_detector_boxes_do_not() {
        let b = [10.5, 20.0, 100.0, 150.0];
        assert_eq!(box_to_model_space(b, 256, 192, BoxSource::GroundTruth), [9.0, 23.0, 87.0, 175.0]);
        let d = box_to_model_space(b, 256, 192, BoxSource::Detector);
        assert!((d[0] - 9.1875).abs() < 1e-6);
    }

    #[test]
    fn enlarge_clamps_to_image() {
        assert_eq!(enlarge_box([0.0, 0.0, 224.0, 224.0], 1.1), [0.0, 0.0, 224.0, 224.0]);
        let e = enlarge_box([100.0, 100.0, 120.0, 110.0], 1.1);
        assert!((e[0] - 99.0).abs() < 1e-4 && (e[3] - 110.5).abs() < 1e-4);
    }

    #[test]
    fn decode_rejects_garbage_and_bombs() {
        assert!(matches!(decode_image(&[], 100), Err(PreprocessError::Empty)));
        assert!(decode_image(b"not an image at all", 100).is_err());
        let mut png = Vec::new();
        image::RgbImage::new(64, 64).write_to(&mut Cursor::new(&mut png), image::ImageFormat::Png).unwrap();
        assert!(matches!(decode_image(&png, 100), Err(PreprocessError::TooManyPixels { .. })));
        assert_eq!(decode_image(&png, 64 * 64).unwrap().width, 64);
    }

    #[test]
    fn probe_reads_the_size_and_refuses_what_decode_refuses() {
        let mut png = Vec::new();
        image::RgbImage::new(40, 30).write_to(&mut Cursor::new(&mut png), image::ImageFormat::Png).unwrap();
        assert_eq!(probe_image(&png, 40 * 30).unwrap(), (40, 30));
        assert!(matches!(probe_image(&png, 40 * 30 - 1), Err(PreprocessError::TooManyPixels { .. })));
        assert!(matches!(probe_image(&[], 100), Err(PreprocessError::Empty)));
        assert!(matches!(
            probe_image(b"GIF89a-or-anything", 100),
            Err(PreprocessError::UnknownFormat | PreprocessError::Decode(_))
        ));
    }
}
