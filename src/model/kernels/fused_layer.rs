//! One DINOv2 layer (`h + ls1 * attn(norm1(h))`, then `h + ls2 * mlp(norm2(h))`) as three
//! parallel passes over CPU slices, for MKL builds.
//!
//! Run op by op, the layer streams its ~6 MB (batch 8) activations through memory about a
//! dozen times: each norm, residual, bias fill and bf16 rounding is its own pass. Here every
//! row-local step is done on one row block while it sits in L2:
//! 1. per row block: norm1, the q|k|v projection (rounded to bf16 in the bf16 build);
//! 2. per (image, head): attention, written straight into its columns of the context;
//! 3. per row block: output projection, residual, norm2, the MLP, residual.
//!
//! The arithmetic is the op-by-op path's, in the same order and on the same row blocks, so
//! f32 results are identical to it (tested below).

use rayon::prelude::*;

use super::gemm::{self, block_rows, GemmPrecision, PackedWeight};
use super::ops::LayerNorm;
use super::rows::{add_biased_scaled_rows, add_scaled_rows, as_uninit_mut, bias_to_bf16_rows};

/// A projection `x W' + bias` with MKL-packed weights.
#[derive(Clone, Copy)]
pub struct Projection<'a> {
    pub weight: &'a PackedWeight,
    pub bias: Option<&'a [f32]>,
}

/// The parameters of one pre-norm ViT layer with a GELU MLP.
pub struct LayerParts<'a> {
    pub norm1: &'a LayerNorm,
    pub qkv: Projection<'a>,
    pub heads: usize,
    pub head_dim: usize,
    pub out: Projection<'a>,
    pub scale1: &'a [f32],
    pub norm2: &'a LayerNorm,
    pub fc1: Projection<'a>,
    pub fc2: Projection<'a>,
    pub scale2: &'a [f32],
    pub precision: GemmPrecision,
}

/// Per-thread buffers of one row block, grown on demand and never re-zeroed.
#[derive(Default)]
struct BlockScratch {
    normed: Vec<f32>,
    projected: Vec<f32>,
    residual: Vec<f32>,
    /// The bf16 GEMMs' A rows (normed or context rows, rounded), and one f32 row.
    rounded: Vec<u16>,
    row: Vec<f32>,
}

thread_local! {
    static SCRATCH: std::cell::RefCell<BlockScratch> = std::cell::RefCell::new(BlockScratch::default());
}

fn grown<T: Copy + Default>(v: &mut Vec<T>, len: usize) -> &mut [T] {
    if v.len() < len {
        v.resize(len, T::default());
    }
    &mut v[..len]
}

/// The layer applied to `h`, (images x tokens) rows of `d = heads * head_dim` values.
pub fn forward(h: &[f32], images: usize, tokens: usize, p: &LayerParts) -> Vec<f32> {
    let d = p.heads * p.head_dim;
    let m = images * tokens;
    assert_eq!(h.len(), m * d, "fused layer: input is not (images x tokens) x d");
    let qkv = project_qkv(h, m, d, p);
    let ctx = gemm::attention(qkv.rows(), images, tokens, p.heads, p.head_dim);
    drop(qkv);
    finish(h, &ctx, m, d, p)
}

/// Pass 1: `norm1(h) Wqkv' + b` per row block.
fn project_qkv(h: &[f32], m: usize, d: usize, p: &LayerParts) -> gemm::Qkv {
    let rows = block_rows(m);
    let width = 3 * d;
    match p.precision {
        GemmPrecision::F32 => {
            let mut qkv: Vec<f32> = Vec::with_capacity(m * width);
            qkv.spare_capacity_mut()[..m * width].par_chunks_mut(rows * width).zip(h.par_chunks(rows * d)).for_each(
                |(block, h)| {
                    SCRATCH.with_borrow_mut(|s| {
                        let normed = grown(&mut s.normed, h.len());
                        p.norm1.rows(h, as_uninit_mut(normed));
                        gemm::project_rows(normed, p.qkv.weight, p.qkv.bias, block);
                    });
                },
            );
            // SAFETY: the blocks cover all m * width elements, each written by project_rows.
            unsafe { qkv.set_len(m * width) };
            gemm::Qkv::F32(qkv)
        }
        GemmPrecision::Bf16 => {
            let mut qkv = vec![0u16; m * width];
            qkv.par_chunks_mut(rows * width).zip(h.par_chunks(rows * d)).for_each(|(block, h)| {
                SCRATCH.with_borrow_mut(|s| {
                    let normed = grown(&mut s.rounded, h.len());
                    p.norm1.rows_bf16(h, &mut s.row, normed);
                    let projected = grown(&mut s.projected, block.len());
                    gemm::product_bf16_rows(normed, p.qkv.weight, projected);
                    match p.qkv.bias {
                        Some(b) => bias_to_bf16_rows(projected, b, block),
                        None => gemm::to_bf16(projected, block),
                    }
                });
            });
            gemm::Qkv::Bf16(qkv)
        }
    }
}

/// `out = h + (a + bias) * scale`, or without the bias.
fn residual(h: &[f32], a: &[f32], bias: Option<&[f32]>, scale: &[f32], out: &mut [std::mem::MaybeUninit<f32>]) {
    match bias {
        Some(b) => add_biased_scaled_rows(h, a, b, scale, out),
        None => add_scaled_rows(h, a, scale, out),
    }
}

/// Pass 3: `h1 = h + ls1 * (ctx Wo' + bo)`, then `h1 + ls2 * mlp(norm2(h1))`, per row block.
fn finish(h: &[f32], ctx: &[f32], m: usize, d: usize, p: &LayerParts) -> Vec<f32> {
    let rows = block_rows(m);
    let mut y: Vec<f32> = Vec::with_capacity(m * d);
    y.spare_capacity_mut()[..m * d]
        .par_chunks_mut(rows * d)
        .zip(h.par_chunks(rows * d).zip(ctx.par_chunks(rows * d)))
        .for_each(|(block, (h, ctx))| {
            SCRATCH.with_borrow_mut(|s| match p.precision {
                GemmPrecision::F32 => finish_block(s, h, ctx, p, block),
                GemmPrecision::Bf16 => finish_block_bf16(s, h, ctx, p, block),
            });
        });
    // SAFETY: the blocks cover all m * d elements, each written by its block's last residual.
    unsafe { y.set_len(m * d) };
    y
}

/// Pass 3 on one row block with f32 GEMMs (biases added by the products).
fn finish_block(
    s: &mut BlockScratch,
    h: &[f32],
    ctx: &[f32],
    p: &LayerParts,
    block: &mut [std::mem::MaybeUninit<f32>],
) {
    let n = h.len();
    let projected = grown(&mut s.projected, n);
    gemm::project_rows(ctx, p.out.weight, p.out.bias, as_uninit_mut(projected));
    let residual = grown(&mut s.residual, n);
    add_scaled_rows(h, projected, p.scale1, as_uninit_mut(residual));
    let normed = grown(&mut s.normed, n);
    p.norm2.rows(residual, as_uninit_mut(normed));
    gemm::mlp_rows(
        normed,
        p.fc1.weight,
        p.fc1.bias,
        gemm::Activation::GeluErf,
        p.fc2.weight,
        p.fc2.bias,
        as_uninit_mut(projected),
    );
    add_scaled_rows(residual, projected, p.scale2, block);
}

/// Pass 3 on one row block with bf16 GEMMs: each GEMM's A rows are rounded once (the
/// context here, norm2's output by the norm itself) and each bias goes into the pass after
/// its product (the residual, or fc1's GELU), so no output is filled with a bias first.
fn finish_block_bf16(
    s: &mut BlockScratch,
    h: &[f32],
    ctx: &[f32],
    p: &LayerParts,
    block: &mut [std::mem::MaybeUninit<f32>],
) {
    let n = h.len();
    let rounded = grown(&mut s.rounded, n);
    gemm::to_bf16(ctx, rounded);
    let projected = grown(&mut s.projected, n);
    gemm::product_bf16_rows(rounded, p.out.weight, projected);
    let h1 = grown(&mut s.residual, n);
    residual(h, projected, p.out.bias, p.scale1, as_uninit_mut(h1));
    p.norm2.rows_bf16(h1, &mut s.row, rounded);
    gemm::mlp_bf16_rows(rounded, p.fc1.weight, p.fc1.bias, gemm::Activation::GeluErf, p.fc2.weight, projected);
    residual(h1, projected, p.fc2.bias, p.scale2, block);
}
