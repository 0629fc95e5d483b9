//! Swin's window partition and its inverse on CPU rows, each as one pass: the block's
//! LayerNorm, zero padding to whole windows, the cyclic shift (`torch.roll`) and the
//! partition are one gather; the reverse, the shift back, the crop and the residual add are
//! one scatter. As tensor ops they were about ten copies of the activation per block (two
//! pads, four rolls, two permutes, a crop, the add), each on one thread.

use rayon::prelude::*;

use crate::model::kernels::ops::LayerNorm;

/// One block's windows over a `[b, h, w, c]` map: `ws` x `ws` windows over the map padded
/// to whole windows, after rolling it by `-shift` on both axes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct WindowGrid {
    pub b: usize,
    pub h: usize,
    pub w: usize,
    pub c: usize,
    pub ws: usize,
    pub shift: usize,
}

impl WindowGrid {
    fn padded(&self) -> (usize, usize) {
        (self.h.div_ceil(self.ws) * self.ws, self.w.div_ceil(self.ws) * self.ws)
    }

    /// Windows per image along (rows, columns).
    fn per_image(&self) -> (usize, usize) {
        let (hp, wp) = self.padded();
        (hp / self.ws, wp / self.ws)
    }

    pub fn windows(&self) -> usize {
        let (nh, nw) = self.per_image();
        self.b * nh * nw
    }

    /// The map row (`(b * h + y) * w + x`) that slot `slot` of window `win` holds, or `None`
    /// for padding. `roll(-s)` puts input position `(i + s) mod n` at `i`.
    fn source(&self, win: usize, slot: usize) -> Option<usize> {
        let (hp, wp) = self.padded();
        let (nh, nw) = self.per_image();
        let (bi, wy, wx) = (win / (nh * nw), win / nw % nh, win % nw);
        let y = (wy * self.ws + slot / self.ws + self.shift) % hp;
        let x = (wx * self.ws + slot % self.ws + self.shift) % wp;
        (y < self.h && x < self.w).then(|| (bi * self.h + y) * self.w + x)
    }

    /// The window row (`win * ws * ws + slot`) holding map row `(bi, y, x)`: the inverse of
    /// [`WindowGrid::source`].
    fn slot_of(&self, bi: usize, y: usize, x: usize) -> usize {
        let (hp, wp) = self.padded();
        let (nh, nw) = self.per_image();
        let py = (y + hp - self.shift % hp) % hp;
        let px = (x + wp - self.shift % wp) % wp;
        let win = (bi * nh + py / self.ws) * nw + px / self.ws;
        win * self.ws * self.ws + (py % self.ws) * self.ws + px % self.ws
    }
}

/// `norm(x)` ([b, h, w, c] rows) partitioned into `[windows, ws * ws, c]`; padding slots are
/// zero (HF pads after the norm).
pub fn gather(x: &[f32], g: WindowGrid, norm: &LayerNorm) -> Vec<f32> {
    assert_eq!(x.len(), g.b * g.h * g.w * g.c, "window gather: input is not [b, h, w, c]");
    let n = g.ws * g.ws;
    let mut out: Vec<f32> = Vec::with_capacity(g.windows() * n * g.c);
    out.spare_capacity_mut()[..g.windows() * n * g.c].par_chunks_mut(n * g.c).enumerate().for_each(|(win, dst)| {
        for (slot, row) in dst.chunks_mut(g.c).enumerate() {
            match g.source(win, slot) {
                Some(src) => norm.rows(&x[src * g.c..(src + 1) * g.c], row),
                None => row.iter_mut().for_each(|v| {
                    v.write(0.0);
                }),
            }
        }
    });
    // SAFETY: every slot of every window was written above.
    unsafe { out.set_len(g.windows() * n * g.c) };
    out
}

/// `x + windows` mapped back to `[b, h, w, c]`: the inverse partition and shift, padding
/// dropped.
pub fn scatter_add(x: &[f32], windows: &[f32], g: WindowGrid) -> Vec<f32> {
    assert_eq!(x.len(), g.b * g.h * g.w * g.c, "window scatter: input is not [b, h, w, c]");
    assert_eq!(windows.len(), g.windows() * g.ws * g.ws * g.c, "window scatter: windows do not match the grid");
    let line = g.w * g.c;
    let mut out: Vec<f32> = Vec::with_capacity(x.len());
    out.spare_capacity_mut()[..x.len()].par_chunks_mut(line).enumerate().for_each(|(row, dst)| {
        let (bi, y) = (row / g.h, row % g.h);
        for (xi, (o, src)) in dst.chunks_mut(g.c).zip(x[row * line..(row + 1) * line].chunks(g.c)).enumerate() {
            let s = g.slot_of(bi, y, xi) * g.c;
            for ((o, &a), &b) in o.iter_mut().zip(src).zip(&windows[s..s + g.c]) {
                o.write(a + b);
            }
        }
    });
    // SAFETY: every row of the map was written above.
    unsafe { out.set_len(x.len()) };
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Result, Tensor};

    /// The tensor-op formulation `swin.rs` keeps for other devices.
    fn reference(x: &Tensor, g: WindowGrid) -> Result<Tensor> {
        let (hp, wp) = g.padded();
        let (nh, nw) = g.per_image();
        let s = g.shift as i32;
        let xs = x.pad_with_zeros(1, 0, hp - g.h)?.pad_with_zeros(2, 0, wp - g.w)?;
        let xs = if s > 0 { xs.roll(-s, 1)?.roll(-s, 2)? } else { xs };
        xs.reshape((g.b, nh, g.ws, nw, g.ws, g.c))?.permute((0, 1, 3, 2, 4, 5))?.contiguous()?.reshape((
            g.windows(),
            g.ws * g.ws,
            g.c,
        ))
    }

    #[test]
    fn gather_and_scatter_match_pad_roll_partition() -> Result<()> {
        let dev = Device::Cpu;
        let c = 5;
        let ones = Tensor::ones(c, candle_core::DType::F32, &dev)?;
        let zeros = Tensor::zeros(c, candle_core::DType::F32, &dev)?;
        let norm = LayerNorm::new(ones, zeros, 1e-5)?;
        for (b, h, w, ws, shift) in [(1, 7, 7, 7, 0), (2, 9, 13, 7, 3), (1, 14, 10, 7, 3), (2, 5, 6, 4, 2)] {
            let g = WindowGrid { b, h, w, c, ws, shift };
            let x = Tensor::randn(0f32, 1.0, (b, h, w, c), &dev)?;
            let xv: Vec<f32> = x.flatten_all()?.to_vec1()?;
            let want = reference(&norm.forward(&x)?, g)?.flatten_all()?.to_vec1::<f32>()?;
            let got = gather(&xv, g, &norm);
            assert_eq!(got.len(), want.len());
            let err = got.iter().zip(&want).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
            assert!(err == 0.0, "gather {g:?}: max error {err}");

            // Scatter inverts the partition: windows holding the map itself give 2x.
            let windows = reference(&x, g)?.flatten_all()?.to_vec1::<f32>()?;
            let back = scatter_add(&xv, &windows, g);
            assert!(back.iter().zip(&xv).all(|(a, b)| *a == 2.0 * b), "scatter {g:?}");
        }
        Ok(())
    }
}
