//! The fusion layer's two-way attention core (`GroundingDinoBiMultiHeadAttention` after its
//! input projections) on CPU slices, on MKL's sequential SGEMM with strided operands: the
//! heads are read and written in place in the `[N, embed]` rows, and the masking, shifts,
//! clamps and soft-maxes are row passes in the tasks that feed the products. As tensor ops
//! the same work was three head copies of [S, 1024] (73 MB each at 800 x 1066), three
//! batched matmuls on candle's kernel and about ten single-threaded passes over the logits.
//! An MKL build only: other builds keep the tensor formulation in `encoder.rs`.

use candle_core::{Result, Tensor};
use rayon::prelude::*;

use super::ms_deform_attn::with_f32_slice;
use crate::model::kernels::gemm::mkl::sgemm;
use crate::model::kernels::gemm::Operand;
use crate::model::kernels::rows::scaled_softmax_row_in_place;

/// Rows of one product task: enough for MKL's blocking, small enough to spread ~18k image
/// tokens over the pool.
const ROWS: usize = 256;
/// The reference clamps shifted logits to this magnitude.
const CLAMP: f32 = 50_000.0;

/// The projected inputs of `b` images, all row-major: `q` (already scaled by
/// `head_dim^-0.5`) and `v_vision` `[b, n, e]`; `k` and `v_text` `[b, t, e]`; additive
/// padding biases (0 or -inf) `vision_bias` `[b, n]` and `text_bias` `[b, t]`.
pub struct BiAttentionInputs<'a> {
    pub q: &'a [f32],
    pub k: &'a [f32],
    pub v_vision: &'a [f32],
    pub v_text: &'a [f32],
    pub vision_bias: &'a [f32],
    pub text_bias: &'a [f32],
}

/// Returns (vision context `[b, n, e]`, text context `[b, t, e]`), heads concatenated.
/// Logits are `q_h k_h^T` per image and head, shifted by their maximum over the whole batch
/// and clamped; image tokens attend over the text (with its padding bias), text tokens over
/// the image (shifted again by their row maximum, clamped, with the image's padding bias).
pub fn bi_attention(
    x: &BiAttentionInputs,
    b: usize,
    n: usize,
    t: usize,
    heads: usize,
    hd: usize,
) -> (Vec<f32>, Vec<f32>) {
    let e = heads * hd;
    assert!(
        x.q.len() == b * n * e
            && x.v_vision.len() == b * n * e
            && x.k.len() == b * t * e
            && x.v_text.len() == b * t * e,
        "bi attention: projections do not match b {b}, n {n}, t {t}, e {e}"
    );
    assert!(x.vision_bias.len() == b * n && x.text_bias.len() == b * t, "bi attention: padding biases");
    if b * n * t == 0 {
        return (vec![0.0; b * n * e], vec![0.0; b * t * e]);
    }

    // [b, heads, n, t] raw logits.
    let mut logits = vec![0f32; b * heads * n * t];
    logits.par_chunks_mut(n * t).enumerate().for_each(|(bh, lg)| {
        let (bi, h) = (bh / heads, bh % heads);
        lg.par_chunks_mut(ROWS * t).enumerate().for_each(|(ci, block)| {
            let rows = block.len() / t;
            let a = &x.q[(bi * n + ci * ROWS) * e + h * hd..];
            let k = &x.k[bi * t * e + h * hd..];
            sgemm(rows, t, hd, Operand { data: a, ld: e }, Operand { data: k, ld: e }, true, 0.0, block, t);
        });
    });
    let max = logits.par_iter().copied().reduce(|| f32::NEG_INFINITY, f32::max);
    let shifted = |v: f32| (v - max).clamp(-CLAMP, CLAMP);

    // Image tokens over the text: each task soft-maxes its rows of every head, then
    // multiplies them into its rows of the context.
    let mut vision = vec![0f32; b * n * e];
    vision.par_chunks_mut(n * e).enumerate().for_each(|(bi, image)| {
        image.par_chunks_mut(ROWS * e).enumerate().for_each_init(Vec::new, |probs, (ci, out)| {
            let rows = out.len() / e;
            probs.resize(rows * t, 0.0);
            let bias = &x.text_bias[bi * t..(bi + 1) * t];
            for h in 0..heads {
                let lg = &logits[((bi * heads + h) * n + ci * ROWS) * t..][..rows * t];
                for (p, l) in probs.chunks_exact_mut(t).zip(lg.chunks_exact(t)) {
                    for ((p, &l), &m) in p.iter_mut().zip(l).zip(bias) {
                        *p = shifted(l) + m;
                    }
                    scaled_softmax_row_in_place(p, 1.0);
                }
                let v = &x.v_text[bi * t * e + h * hd..];
                let probs = Operand { data: &probs[..], ld: t };
                sgemm(rows, hd, t, probs, Operand { data: v, ld: e }, false, 0.0, &mut out[h * hd..], e);
            }
        });
    });

    // Text tokens over the image, one (image, head) per task: its [t, n] weights, then its
    // [t, hd] context, copied into the heads' columns afterwards.
    let per_head: Vec<Vec<f32>> = (0..b * heads)
        .into_par_iter()
        .map(|bh| {
            let (bi, h) = (bh / heads, bh % heads);
            let lg = &logits[bh * n * t..(bh + 1) * n * t];
            let bias = &x.vision_bias[bi * n..(bi + 1) * n];
            let mut probs = vec![0f32; t * n];
            probs.par_chunks_mut(n).enumerate().for_each(|(j, row)| {
                for (i, r) in row.iter_mut().enumerate() {
                    *r = shifted(lg[i * t + j]);
                }
                let row_max = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
                for (r, &m) in row.iter_mut().zip(bias) {
                    *r = (*r - row_max).clamp(-CLAMP, CLAMP) + m;
                }
                scaled_softmax_row_in_place(row, 1.0);
            });
            let mut ctx = vec![0f32; t * hd];
            let v = &x.v_vision[bi * n * e + h * hd..];
            sgemm(t, hd, n, Operand { data: &probs, ld: n }, Operand { data: v, ld: e }, false, 0.0, &mut ctx, hd);
            ctx
        })
        .collect();
    let mut text = vec![0f32; b * t * e];
    for (bh, ctx) in per_head.iter().enumerate() {
        let (bi, h) = (bh / heads, bh % heads);
        for (j, row) in ctx.chunks_exact(hd).enumerate() {
            text[(bi * t + j) * e + h * hd..][..hd].copy_from_slice(row);
        }
    }
    (vision, text)
}

/// [`bi_attention`] on CPU f32 tensors: `q`, `v_vision` `[b, n, e]`, `k`, `v_text` `[b, t,
/// e]`, biases `[b, 1, 1, n]` and `[b, 1, 1, t]`. Returns `[b, n, e]` and `[b, t, e]`.
pub fn bi_attention_tensors(
    (q, k, v_vision, v_text): (&Tensor, &Tensor, &Tensor, &Tensor),
    vision_bias: &Tensor,
    text_bias: &Tensor,
    heads: usize,
) -> Result<(Tensor, Tensor)> {
    let (b, n, e) = q.dims3()?;
    let (_, t, _) = k.dims3()?;
    if heads == 0 || !e.is_multiple_of(heads) {
        candle_core::bail!("bi attention: {e} channels over {heads} heads");
    }
    let (vision, text) = with_f32_slice(q, |q| {
        with_f32_slice(k, |k| {
            with_f32_slice(v_vision, |v_vision| {
                with_f32_slice(v_text, |v_text| {
                    with_f32_slice(vision_bias, |vision_bias| {
                        with_f32_slice(text_bias, |text_bias| {
                            let x = BiAttentionInputs { q, k, v_vision, v_text, vision_bias, text_bias };
                            Ok(bi_attention(&x, b, n, t, heads, e / heads))
                        })
                    })
                })
            })
        })
    })?;
    Ok((Tensor::from_vec(vision, (b, n, e), q.device())?, Tensor::from_vec(text, (b, t, e), q.device())?))
}
