//! Swin's windowed self-attention core on CPU slices: per (window, head), `softmax(q k^T +
//! bias [+ mask]) v`, read straight out of the fused q|k|v rows and written into the heads'
//! columns of the context.
//!
//! As tensor ops the same work is ~1,200 batched 49 x 49 products per layer at 480 x 640,
//! a [windows, heads, 49, 49] score tensor written, broadcast-added twice and soft-maxed, and
//! two head permutes; Swin took over twice PyTorch's time that way. Here one task keeps its
//! window's scores (10 kB) in L1.

use rayon::prelude::*;

use crate::model::kernels::rows::scaled_softmax_row_in_place;

/// The attention of `windows` windows of `n` tokens, from `qkv` rows of `3 * heads * hd`
/// values (q already scaled by 1/sqrt(hd)): `bias` is `[heads, n, n]`, `mask` (shifted
/// blocks) `[mask_windows, n, n]` for window `w % mask_windows`. Returns `[windows, n, heads
/// * hd]`.
pub fn window_attention(
    qkv: &[f32],
    windows: usize,
    n: usize,
    heads: usize,
    hd: usize,
    bias: &[f32],
    mask: Option<(&[f32], usize)>,
) -> Vec<f32> {
    let c = heads * hd;
    assert_eq!(qkv.len(), windows * n * 3 * c, "window attention: qkv is not [windows, n, 3c]");
    assert_eq!(bias.len(), heads * n * n, "window attention: bias is not [heads, n, n]");
    if let Some((m, nw)) = mask {
        assert!(nw > 0 && m.len() == nw * n * n, "window attention: mask is not [nW, n, n]");
    }
    let mut out = vec![0f32; windows * n * c];
    out.par_chunks_mut(n * c).zip(qkv.par_chunks(n * 3 * c)).enumerate().for_each_init(
        || Scratch { k_t: vec![0f32; hd * n], row: vec![0f32; n], ctx: vec![0f32; hd] },
        |scratch, (w, (out, qkv))| {
            let mask = mask.map(|(m, nw)| &m[(w % nw) * n * n..(w % nw + 1) * n * n]);
            attend_window(qkv, heads, bias, mask, scratch, out);
        },
    );
    out
}

/// One task's buffers: k transposed (`hd * n`), a score row (`n`), a context row (`hd`).
struct Scratch {
    k_t: Vec<f32>,
    row: Vec<f32>,
    ctx: Vec<f32>,
}

crate::model::kernels::rows::multiversion! {
    /// One window: `qkv` its `[n, 3c]` rows, `out` its `[n, c]` context.
    fn attend_window(qkv: &[f32], heads: usize, bias: &[f32], mask: Option<&[f32]>, scratch: &mut Scratch, out: &mut [f32]) {
        let Scratch { k_t, row, ctx } = scratch;
        let (n, hd) = (row.len(), ctx.len());
        let c = heads * hd;
        for h in 0..heads {
            // k transposed to [hd, n]: each score row is then hd axpys over n keys.
            for (j, token) in qkv.chunks_exact(3 * c).enumerate() {
                for (d, &x) in token[c + h * hd..c + (h + 1) * hd].iter().enumerate() {
                    k_t[d * n + j] = x;
                }
            }
            let bias = &bias[h * n * n..(h + 1) * n * n];
            for i in 0..n {
                let q = &qkv[i * 3 * c + h * hd..i * 3 * c + (h + 1) * hd];
                row.copy_from_slice(&bias[i * n..(i + 1) * n]);
                if let Some(m) = mask {
                    for (r, &mv) in row.iter_mut().zip(&m[i * n..(i + 1) * n]) {
                        *r += mv;
                    }
                }
                add_scores(q, k_t, row);
                // The backbone's vectorised row (Cephes exp, ~1 ulp): libm's expf, one call
                // per score, cost more than the products.
                scaled_softmax_row_in_place(row, 1.0);
                ctx.iter_mut().for_each(|x| *x = 0.0);
                for (j, &p) in row.iter().enumerate() {
                    let v = &qkv[j * 3 * c + 2 * c + h * hd..j * 3 * c + 2 * c + (h + 1) * hd];
                    for (x, &vv) in ctx.iter_mut().zip(v) {
                        *x += p * vv;
                    }
                }
                out[i * c + h * hd..i * c + (h + 1) * hd].copy_from_slice(ctx);
            }
        }
    }
}

/// `row[j] += q . k_j` for the keys of `k_t` ([hd, n], n = `row.len()`).
#[inline(always)]
fn add_scores(q: &[f32], k_t: &[f32], row: &mut [f32]) {
    let n = row.len();
    for (d, &qd) in q.iter().enumerate() {
        for (sj, &kj) in row.iter_mut().zip(&k_t[d * n..(d + 1) * n]) {
            *sj += qd * kj;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The same attention in f64, straight from the definition.
    fn naive(
        qkv: &[f32],
        windows: usize,
        n: usize,
        heads: usize,
        hd: usize,
        bias: &[f32],
        mask: Option<(&[f32], usize)>,
    ) -> Vec<f64> {
        let c = heads * hd;
        let at = |w: usize, t: usize, part: usize, h: usize, d: usize| {
            f64::from(qkv[((w * n + t) * 3 + part) * c + h * hd + d])
        };
        let mut out = vec![0f64; windows * n * c];
        for w in 0..windows {
            for h in 0..heads {
                for i in 0..n {
                    let mut s: Vec<f64> = (0..n)
                        .map(|j| {
                            let mut v = f64::from(bias[(h * n + i) * n + j]);
                            if let Some((m, nw)) = mask {
                                v += f64::from(m[((w % nw) * n + i) * n + j]);
                            }
                            v + (0..hd).map(|d| at(w, i, 0, h, d) * at(w, j, 1, h, d)).sum::<f64>()
                        })
                        .collect();
                    let max = s.iter().copied().fold(f64::NEG_INFINITY, f64::max);
                    s.iter_mut().for_each(|v| *v = (*v - max).exp());
                    let sum: f64 = s.iter().sum();
                    for d in 0..hd {
                        out[(w * n + i) * c + h * hd + d] = (0..n).map(|j| s[j] / sum * at(w, j, 2, h, d)).sum();
                    }
                }
            }
        }
        out
    }

    #[test]
    fn matches_the_definition_with_and_without_a_mask() {
        let (windows, n, heads, hd) = (6, 9, 3, 5);
        let c = heads * hd;
        let val = |i: usize, m: usize| ((i * 7919 + 13) % m) as f32 / m as f32 - 0.5;
        let qkv: Vec<f32> = (0..windows * n * 3 * c).map(|i| val(i, 101) * 2.0).collect();
        let bias: Vec<f32> = (0..heads * n * n).map(|i| val(i, 37)).collect();
        let mask: Vec<f32> = (0..2 * n * n).map(|i| if i % 5 == 0 { -100.0 } else { 0.0 }).collect();
        for m in [None, Some((&mask[..], 2))] {
            let got = window_attention(&qkv, windows, n, heads, hd, &bias, m);
            let want = naive(&qkv, windows, n, heads, hd, &bias, m);
            let err = got.iter().zip(&want).map(|(&a, &b)| (f64::from(a) - b).abs()).fold(0.0, f64::max);
            assert!(err < 1e-5, "max error {err}");
        }
    }
}
