//! PyTorch's `interpolate(mode="bicubic", align_corners=False, scale_factor=...)` on CPU for
//! f32: Keys cubic with A = -0.75, border indices clamped, source index
//! `(dst + 0.5) / scale_factor - 0.5`, separable with the height tap outermost, all in f32
//! as ATen's generic upsample kernel does.

const A: f32 = -0.75;

fn cubic1(x: f32) -> f32 {
    ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0
}

fn cubic2(x: f32) -> f32 {
    ((A * x - 5.0 * A) * x + 8.0 * A) * x - 4.0 * A
}

/// The four source indices and weights of each output index along one axis.
fn axis_taps(input: usize, output: usize, scale_factor: f64) -> Vec<([usize; 4], [f32; 4])> {
    // ATen passes 1/scale_factor (not input/output) when a scale factor was given.
    let scale = (1.0 / scale_factor) as f32;
    (0..output)
        .map(|i| {
            let real = scale * (i as f32 + 0.5) - 0.5;
            let index = (real.floor() as i64).min(input as i64 - 1);
            let t = (real - index as f32).clamp(0.0, 1.0);
            let x2 = 1.0 - t;
            let w = [cubic2(t + 1.0), cubic1(t), cubic1(x2), cubic2(x2 + 1.0)];
            let idx = [0i64, 1, 2, 3].map(|j| (index - 1 + j).clamp(0, input as i64 - 1) as usize);
            (idx, w)
        })
        .collect()
}

/// Interpolates a `rows x cols` grid of `channels`-vectors (row-major, channel-last) by the
/// given per-axis scale factors. Output size is `floor(n * factor)`, as torch computes it.
/// Returns (out_rows, out_cols, data) in the same channel-last layout.
pub fn interpolate_bicubic_scale_factor(
    grid: &[f32],
    rows: usize,
    cols: usize,
    channels: usize,
    factor_rows: f64,
    factor_cols: f64,
) -> (usize, usize, Vec<f32>) {
    assert_eq!(grid.len(), rows * cols * channels);
    let out_rows = (rows as f64 * factor_rows).floor() as usize;
    let out_cols = (cols as f64 * factor_cols).floor() as usize;
    let ty = axis_taps(rows, out_rows, factor_rows);
    let tx = axis_taps(cols, out_cols, factor_cols);
    let mut out = vec![0f32; out_rows * out_cols * channels];
    for (oy, (iy, wy)) in ty.iter().enumerate() {
        for (ox, (ix, wx)) in tx.iter().enumerate() {
            let dst = &mut out[(oy * out_cols + ox) * channels..][..channels];
            for (c, d) in dst.iter_mut().enumerate() {
                let row = |r: usize| {
                    let at = |x: usize| grid[(r * cols + x) * channels + c];
                    let mut acc = at(ix[0]) * wx[0];
                    for k in 1..4 {
                        acc += at(ix[k]) * wx[k];
                    }
                    acc
                };
                let mut acc = row(iy[0]) * wy[0];
                for k in 1..4 {
                    acc += row(iy[k]) * wy[k];
                }
                *d = acc;
            }
        }
    }
    (out_rows, out_cols, out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn output_size_uses_floor_of_factor() {
        let grid = vec![1f32; 37 * 37 * 2];
        let (r, c, data) = interpolate_bicubic_scale_factor(&grid, 37, 37, 2, 16.1 / 37.0, 16.1 / 37.0);
        assert_eq!((r, c), (16, 16));
        // Cubic weights sum to one, so a constant grid stays constant.
        assert!(data.iter().all(|v| (v - 1.0).abs() < 1e-5));
    }

    #[test]
    fn unit_factor_is_identity() {
        let grid: Vec<f32> = (0..5 * 4).map(|i| i as f32).collect();
        let (_, _, data) = interpolate_bicubic_scale_factor(&grid, 5, 4, 1, 1.0, 1.0);
        for (a, b) in grid.iter().zip(&data) {
            assert!((a - b).abs() < 1e-5);
        }
    }

    #[test]
    fn linear_ramp_is_reproduced_inside() {
        // Keys cubic reproduces linear functions away from clamped borders.
        let n = 20;
        let grid: Vec<f32> = (0..n * n).map(|i| (i % n) as f32).collect();
        let f = 0.5;
        let (_, c, data) = interpolate_bicubic_scale_factor(&grid, n, n, 1, f, f);
        for ox in 2..c - 2 {
            let src = (ox as f32 + 0.5) / f as f32 - 0.5;
            assert!((data[5 * c + ox] - src).abs() < 1e-4, "{ox}");
        }
    }
}
