//! `GroundingDinoImageProcessor` (transformers, torchvision backend): aspect-preserving resize to
//! shortest edge 800 / longest edge 1333, uint8 bilinear antialiased resize, fused
//! rescale+normalize, and zero padding of a batch to its largest image with a pixel mask.

use candle_core::{Device, Result, Tensor};
use rayon::prelude::*;

/// An 8-bit RGB image, row-major HWC (`data.len() == width * height * 3`).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Rgb8 {
    pub width: usize,
    pub height: usize,
    pub data: Vec<u8>,
}

impl Rgb8 {
    pub fn new(width: usize, height: usize, data: Vec<u8>) -> Result<Self> {
        if data.len() != width * height * 3 {
            candle_core::bail!("Rgb8: {} bytes for {width}x{height}x3", data.len())
        }
        Ok(Self { width, height, data })
    }
}

/// What the image processor is configured with (`preprocessor_config.json`).
#[derive(Clone, Debug)]
pub struct ImageProcessorConfig {
    pub shortest_edge: usize,
    pub longest_edge: usize,
    pub image_mean: [f64; 3],
    pub image_std: [f64; 3],
    pub rescale_factor: f64,
}

impl Default for ImageProcessorConfig {
    fn default() -> Self {
        Self {
            shortest_edge: 800,
            longest_edge: 1333,
            image_mean: [0.485, 0.456, 0.406],
            image_std: [0.229, 0.224, 0.225],
            rescale_factor: 1.0 / 255.0,
        }
    }
}

/// `transformers.image_transforms.get_size_with_aspect_ratio((h, w), shortest, longest)`:
/// returns the resized `(height, width)`.
pub fn target_size(height: usize, width: usize, shortest: usize, longest: usize) -> (usize, usize) {
    let (h, w) = (height as f64, width as f64);
    let mut size = shortest;
    let mut raw_size: Option<f64> = None;
    let min_orig = h.min(w);
    let max_orig = h.max(w);
    if max_orig / min_orig * shortest as f64 > longest as f64 {
        let raw = longest as f64 * min_orig / max_orig;
        raw_size = Some(raw);
        // Python's round() is round-half-to-even.
        size = raw.round_ties_even() as usize;
    }
    if (height <= width && height == size) || (width <= height && width == size) {
        (height, width)
    } else if width < height {
        let s = raw_size.unwrap_or(size as f64);
        (((s * h / w) as usize), size)
    } else {
        let s = raw_size.unwrap_or(size as f64);
        (size, (s * w / h) as usize)
    }
}

/// Per-output-pixel filter taps for one axis, in the int16 fixed point that torch's uint8
/// antialiased kernel (`upsample_avx_bilinear_bicubic_uint8`, Pillow-SIMD derived) uses.
struct AxisTaps {
    /// (first input index, number of taps) per output index.
    ranges: Vec<(usize, usize)>,
    /// `stride` weights per output index.
    weights: Vec<i32>,
    stride: usize,
    precision: u32,
}

fn triangle(x: f64) -> f64 {
    let x = x.abs();
    if x < 1.0 {
        1.0 - x
    } else {
        0.0
    }
}

impl AxisTaps {
    fn new(input_size: usize, output_size: usize) -> Self {
        // align_corners=False, no explicit scale factor: scale = in / out (in double).
        let scale = input_size as f64 / output_size as f64;
        // Bilinear: interp_size 2, so the support is 1 widened by the downscale factor.
        let support = if scale >= 1.0 { scale } else { 1.0 };
        let stride = (support.ceil() as usize) * 2 + 1;
        let invscale = if scale >= 1.0 { 1.0 / scale } else { 1.0 };
        let mut ranges = Vec::with_capacity(output_size);
        let mut wf = vec![0f64; output_size * stride];
        let mut wt_max = 0f64;
        for i in 0..output_size {
            let center = scale * (i as f64 + 0.5);
            // C++ casts to int64 (truncation toward zero) before clamping at 0.
            let xmin = ((center - support + 0.5) as i64).max(0);
            let xmax = ((center + support + 0.5) as i64).min(input_size as i64);
            let xsize = (xmax - xmin).clamp(0, stride as i64) as usize;
            let xmin = xmin as usize;
            let w = &mut wf[i * stride..(i + 1) * stride];
            let mut total = 0f64;
            for (j, wj) in w.iter_mut().enumerate().take(xsize) {
                *wj = triangle((j as f64 + xmin as f64 - center + 0.5) * invscale);
                total += *wj;
            }
            if total != 0.0 {
                for wj in w.iter_mut().take(xsize) {
                    *wj /= total;
                    wt_max = wt_max.max(*wj);
                }
            }
            ranges.push((xmin, xsize));
        }
        // The largest precision whose scaled maximum weight still fits int16 after doubling.
        let mut precision = 0u32;
        while precision < 22 {
            let next = (0.5 + wt_max * (1u64 << (precision + 1)) as f64) as i64;
            if next >= 1 << 15 {
                break;
            }
            precision += 1;
        }
        let weights = wf
            .iter()
            .map(|&w| {
                let v = w * (1u64 << precision) as f64;
                (if v < 0.0 { v - 0.5 } else { v + 0.5 }) as i16 as i32
            })
            .collect();
        Self { ranges, weights, stride, precision }
    }

    #[inline]
    fn apply(&self, out_index: usize, sample: impl Fn(usize) -> i32) -> u8 {
        let (xmin, xsize) = self.ranges[out_index];
        let w = &self.weights[out_index * self.stride..out_index * self.stride + xsize];
        let mut acc: i32 = 1 << (self.precision - 1);
        for (j, &wj) in w.iter().enumerate() {
            acc += sample(xmin + j) * wj;
        }
        (acc >> self.precision).clamp(0, 255) as u8
    }
}

/// torchvision `resize(img_u8, (out_h, out_w), BILINEAR, antialias=True)` on an x86 CPU: torch's
/// native uint8 kernel, horizontal pass first (rounded to uint8), then vertical.
pub fn resize_bilinear_u8(img: &Rgb8, out_h: usize, out_w: usize) -> Rgb8 {
    let (in_h, in_w) = (img.height, img.width);
    if (in_h, in_w) == (out_h, out_w) {
        return img.clone();
    }
    let horizontal = if out_w != in_w {
        let taps = AxisTaps::new(in_w, out_w);
        let mut out = vec![0u8; in_h * out_w * 3];
        out.par_chunks_mut(out_w * 3).enumerate().for_each(|(y, row)| {
            let src = &img.data[y * in_w * 3..(y + 1) * in_w * 3];
            for x in 0..out_w {
                for c in 0..3 {
                    row[x * 3 + c] = taps.apply(x, |i| src[i * 3 + c] as i32);
                }
            }
        });
        Rgb8 { width: out_w, height: in_h, data: out }
    } else {
        img.clone()
    };
    if out_h == in_h {
        return horizontal;
    }
    let taps = AxisTaps::new(in_h, out_h);
    let row_len = out_w * 3;
    let src = &horizontal.data;
    let mut out = vec![0u8; out_h * row_len];
    out.par_chunks_mut(row_len).enumerate().for_each(|(y, row)| {
        for (k, v) in row.iter_mut().enumerate() {
            *v = taps.apply(y, |i| src[i * row_len + k] as i32);
        }
    });
    Rgb8 { width: out_w, height: out_h, data: out }
}

/// The processor's output for a batch.
#[derive(Debug)]
pub struct PixelBatch {
    /// `[B, 3, H, W]` f32, normalized, zero-padded bottom/right.
    pub pixel_values: Tensor,
    /// `[B, H, W]` u8, 1 on real pixels.
    pub pixel_mask: Tensor,
    /// The resized uint8 images (before normalisation and padding).
    pub resized: Vec<Rgb8>,
    /// `(height, width)` of each input image (post-processing scales boxes to these).
    pub original_sizes: Vec<(usize, usize)>,
}

impl PixelBatch {
    /// `[B, 3, H, W]` u8: the resized images zero-padded like `pixel_values` (the fixtures'
    /// `pixels_u8`).
    pub fn pixels_u8(&self) -> Result<Tensor> {
        let (_, _, h, w) = self.pixel_values.dims4()?;
        let mut buf = vec![0u8; self.resized.len() * 3 * h * w];
        for (b, img) in self.resized.iter().enumerate() {
            for c in 0..3 {
                let plane = &mut buf[(b * 3 + c) * h * w..(b * 3 + c + 1) * h * w];
                for y in 0..img.height {
                    for x in 0..img.width {
                        plane[y * w + x] = img.data[(y * img.width + x) * 3 + c];
                    }
                }
            }
        }
        Tensor::from_vec(buf, (self.resized.len(), 3, h, w), self.pixel_values.device())
    }
}

/// Resize, normalise and pad a batch of images as `GroundingDinoImageProcessor.__call__` does.
pub fn preprocess(images: &[Rgb8], cfg: &ImageProcessorConfig, device: &Device) -> Result<PixelBatch> {
    if images.is_empty() {
        candle_core::bail!("preprocess: no images")
    }
    let resized: Vec<Rgb8> = images
        .iter()
        .map(|img| {
            let (h, w) = target_size(img.height, img.width, cfg.shortest_edge, cfg.longest_edge);
            resize_bilinear_u8(img, h, w)
        })
        .collect();
    let h = resized.iter().map(|r| r.height).max().unwrap_or(0);
    let w = resized.iter().map(|r| r.width).max().unwrap_or(0);
    // The processor fuses rescale into normalize: float32 tensors mean*(1/rescale_factor) and
    // std*(1/rescale_factor), then (x - mean) / std in float32.
    let inv = (1.0 / cfg.rescale_factor) as f32;
    let mean: Vec<f32> = cfg.image_mean.iter().map(|&m| m as f32 * inv).collect();
    let std: Vec<f32> = cfg.image_std.iter().map(|&s| s as f32 * inv).collect();
    let n = resized.len();
    let mut values = vec![0f32; n * 3 * h * w];
    values.par_chunks_mut(h * w).enumerate().for_each(|(bc, plane)| {
        let (img, c) = (&resized[bc / 3], bc % 3);
        for y in 0..img.height {
            for x in 0..img.width {
                let v = img.data[(y * img.width + x) * 3 + c] as f32;
                plane[y * w + x] = (v - mean[c]) / std[c];
            }
        }
    });
    let mut mask = vec![0u8; n * h * w];
    for (b, img) in resized.iter().enumerate() {
        for y in 0..img.height {
            mask[(b * h + y) * w..(b * h + y) * w + img.width].fill(1);
        }
    }
    Ok(PixelBatch {
        pixel_values: Tensor::from_vec(values, (n, 3, h, w), device)?,
        pixel_mask: Tensor::from_vec(mask, (n, h, w), device)?,
        resized,
        original_sizes: images.iter().map(|i| (i.height, i.width)).collect(),
    })
}
