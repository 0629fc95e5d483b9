//! torchvision-compatible RoIAlign (`torchvision.ops.roi_align`, CPU kernel semantics):
//! adaptive sampling grid, out-of-range samples counted but contributing zero, edge
//! clamping, and the kernel's f32 accumulation order.

/// A feature map of `channels` x `height` x `width`, addressed through strides so both the
/// CHW layout of an image and the token-major (HWC) layout of ViT patch tokens work without
/// a transpose.
#[derive(Clone, Copy, Debug)]
pub struct FeatureMap<'a> {
    pub data: &'a [f32],
    pub channels: usize,
    pub height: usize,
    pub width: usize,
    pub channel_stride: usize,
    pub row_stride: usize,
    pub col_stride: usize,
}

impl<'a> FeatureMap<'a> {
    /// Planar layout: `data[c][y][x]`.
    pub fn chw(data: &'a [f32], channels: usize, height: usize, width: usize) -> Self {
        assert_eq!(data.len(), channels * height * width);
        Self { data, channels, height, width, channel_stride: height * width, row_stride: width, col_stride: 1 }
    }

    /// Interleaved layout: `data[y][x][c]` (ViT patch tokens, row-major).
    pub fn hwc(data: &'a [f32], channels: usize, height: usize, width: usize) -> Self {
        assert_eq!(data.len(), channels * height * width);
        Self { data, channels, height, width, channel_stride: 1, row_stride: width * channels, col_stride: channels }
    }
}

#[derive(Clone, Copy, Debug)]
pub struct RoiAlignParams {
    pub out_h: usize,
    pub out_w: usize,
    pub spatial_scale: f32,
    /// <= 0 means adaptive: `ceil(roi_size / out_size)` samples per bin.
    pub sampling_ratio: i32,
    pub aligned: bool,
}

/// One bilinear sample: four taps (offsets of channel 0 in the map's data) and their weights.
#[derive(Clone, Copy)]
struct Sample {
    pos: [usize; 4],
    w: [f32; 4],
}

fn bilinear_sample(map: &FeatureMap, mut y: f32, mut x: f32) -> Option<Sample> {
    let (height, width) = (map.height, map.width);
    let (h, w) = (height as f32, width as f32);
    if y < -1.0 || y > h || x < -1.0 || x > w {
        return None;
    }
    if y <= 0.0 {
        y = 0.0;
    }
    if x <= 0.0 {
        x = 0.0;
    }
    let mut y_low = y as usize;
    let mut x_low = x as usize;
    let (y_high, x_high);
    if y_low >= height - 1 {
        y_low = height - 1;
        y_high = y_low;
        y = y_low as f32;
    } else {
        y_high = y_low + 1;
    }
    if x_low >= width - 1 {
        x_low = width - 1;
        x_high = x_low;
        x = x_low as f32;
    } else {
        x_high = x_low + 1;
    }
    let ly = y - y_low as f32;
    let lx = x - x_low as f32;
    let hy = 1.0 - ly;
    let hx = 1.0 - lx;
    Some(Sample {
        pos: [(y_low, x_low), (y_low, x_high), (y_high, x_low), (y_high, x_high)]
            .map(|(yy, xx)| yy * map.row_stride + xx * map.col_stride),
        w: [hy * hx, hy * lx, ly * hx, ly * lx],
    })
}

/// RoIAlign of one box `[x1, y1, x2, y2]` (input coordinates, before `spatial_scale`).
/// Returns `channels * out_h * out_w` values, planar (`[c][ph][pw]`).
pub fn roi_align(map: &FeatureMap, bbox: [f32; 4], p: &RoiAlignParams) -> Vec<f32> {
    let offset = if p.aligned { 0.5 } else { 0.0 };
    let start_w = bbox[0] * p.spatial_scale - offset;
    let start_h = bbox[1] * p.spatial_scale - offset;
    let end_w = bbox[2] * p.spatial_scale - offset;
    let end_h = bbox[3] * p.spatial_scale - offset;
    let mut roi_w = end_w - start_w;
    let mut roi_h = end_h - start_h;
    if !p.aligned {
        roi_w = roi_w.max(1.0);
        roi_h = roi_h.max(1.0);
    }
    let bin_h = roi_h / p.out_h as f32;
    let bin_w = roi_w / p.out_w as f32;
    let grid_h =
        if p.sampling_ratio > 0 { p.sampling_ratio as usize } else { (roi_h / p.out_h as f32).ceil() as usize };
    let grid_w =
        if p.sampling_ratio > 0 { p.sampling_ratio as usize } else { (roi_w / p.out_w as f32).ceil() as usize };
    let count = (grid_h * grid_w).max(1) as f32;

    let plane = p.out_h * p.out_w;
    let mut out = vec![0f32; map.channels * plane];
    let mut samples: Vec<Option<Sample>> = Vec::with_capacity(grid_h * grid_w);
    for ph in 0..p.out_h {
        for pw in 0..p.out_w {
            samples.clear();
            for iy in 0..grid_h {
                let y = start_h + ph as f32 * bin_h + (iy as f32 + 0.5) * bin_h / grid_h as f32;
                for ix in 0..grid_w {
                    let x = start_w + pw as f32 * bin_w + (ix as f32 + 0.5) * bin_w / grid_w as f32;
                    samples.push(bilinear_sample(map, y, x));
                }
            }
            for c in 0..map.channels {
                let mut acc = 0f32;
                let base = c * map.channel_stride;
                for s in samples.iter().flatten() {
                    let v = |k: usize| map.data[base + s.pos[k]];
                    acc += s.w[0] * v(0) + s.w[1] * v(1) + s.w[2] * v(2) + s.w[3] * v(3);
                }
                out[c * plane + ph * p.out_w + pw] = acc / count;
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn params(out: usize, scale: f32) -> RoiAlignParams {
        RoiAlignParams { out_h: out, out_w: out, spatial_scale: scale, sampling_ratio: -1, aligned: false }
    }

    #[test]
    fn constant_map_gives_constant_inside() {
        let data = vec![2.5f32; 3 * 4 * 4];
        let map = FeatureMap::chw(&data, 3, 4, 4);
        let out = roi_align(&map, [0.0, 0.0, 4.0, 4.0], &params(2, 1.0));
        assert!(out.iter().all(|&v| (v - 2.5).abs() < 1e-6), "{out:?}");
    }

    #[test]
    fn layouts_agree() {
        let (c, h, w) = (3, 5, 6);
        let chw: Vec<f32> = (0..c * h * w).map(|i| (i as f32 * 0.37).sin()).collect();
        let mut hwc = vec![0f32; chw.len()];
        for ci in 0..c {
            for y in 0..h {
                for x in 0..w {
                    hwc[(y * w + x) * c + ci] = chw[ci * h * w + y * w + x];
                }
            }
        }
        let b = [0.7, 1.2, 4.9, 3.3];
        let a = roi_align(&FeatureMap::chw(&chw, c, h, w), b, &params(1, 1.0));
        let bb = roi_align(&FeatureMap::hwc(&hwc, c, h, w), b, &params(1, 1.0));
        assert_eq!(a, bb);
    }

    #[test]
    fn linear_ramp_samples_bin_centre() {
        // f(y, x) = x on a 1 x 8 x 8 map: a 1x1 RoIAlign of [2, 2, 6, 6] averages a 4x4 grid
        // of samples at x = 2.5..5.5, i.e. 4.0.
        let data: Vec<f32> = (0..64).map(|i| (i % 8) as f32).collect();
        let out = roi_align(&FeatureMap::chw(&data, 1, 8, 8), [2.0, 2.0, 6.0, 6.0], &params(1, 1.0));
        assert!((out[0] - 4.0).abs() < 1e-6);
    }

    #[test]
    fn samples_outside_count_but_add_zero() {
        let data = vec![1f32; 16];
        // Box from -8 to 4 in x: the adaptive grid is 12 x 4 samples; x < -1 ones add 0.
        let out = roi_align(&FeatureMap::chw(&data, 1, 4, 4), [-8.0, 0.0, 4.0, 4.0], &params(1, 1.0));
        // samples at x = -7.5..3.5: those at -7.5..-1.5 (7 of 12 columns) are dropped
        assert!((out[0] - 5.0 / 12.0).abs() < 1e-6, "{}", out[0]);
    }
}
