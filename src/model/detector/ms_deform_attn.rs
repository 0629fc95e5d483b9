//! Multi-scale deformable attention (Deformable DETR), as `GroundingDinoMultiscaleDeformableAttention`.
//!
//! The sampling kernel works on raw f32 slices with rayon over (batch, query): per-point tensor ops would
//! cost one kernel launch per sample, and the reference's `grid_sample` formulation materialises
//! [B*H, Dh, Q, P] per level.

use candle_core::{DType, Device, Module, Result, Storage, Tensor, D};
use candle_nn::VarBuilder;

use super::linear::{linear, Linear};
use crate::model::kernels::gemm::GemmPrecision;
use crate::model::kernels::rows::scaled_softmax_row_in_place;
use rayon::prelude::*;

/// Runs `f` on the contiguous f32 data of a CPU tensor without copying it.
pub(super) fn with_f32_slice<R>(t: &Tensor, f: impl FnOnce(&[f32]) -> Result<R>) -> Result<R> {
    let t = t.to_dtype(DType::F32)?.contiguous()?;
    let (storage, layout) = t.storage_and_layout();
    let (start, end) = layout
        .contiguous_offsets()
        .ok_or_else(|| candle_core::Error::Msg("ms_deform_attn: tensor not contiguous".into()))?;
    match &*storage {
        Storage::Cpu(cpu) => f(&cpu.as_slice::<f32>()?[start..end]),
        _ => candle_core::bail!("ms_deform_attn: expected a CPU tensor"),
    }
}

/// The value map of one image: rows `[S, H, Dh]`, level `l`'s rows from `starts[l]`.
#[derive(Clone, Copy)]
struct ValueMap<'a> {
    rows: &'a [f32],
    shapes: &'a [(usize, usize)],
    starts: &'a [usize],
    heads: usize,
    head_dim: usize,
}

crate::model::kernels::rows::multiversion! {
    /// One query's output (`out`, `H * Dh`): for each head, the attention-weighted bilinear
    /// samples of its `L * P` points. `loc` is `[H, L, P, 2]` in grid_sample's [0, 1] convention
    /// (align_corners=False, zero padding), `weights` `[H, L, P]`.
    fn sample_query(map: ValueMap, points: usize, loc: &[f32], weights: &[f32], out: &mut [f32]) {
        let (h, dh, l) = (map.heads, map.head_dim, map.shapes.len());
        out.iter_mut().for_each(|v| *v = 0.0);
        for hi in 0..h {
            let acc = &mut out[hi * dh..(hi + 1) * dh];
            for (li, &(hl, wl)) in map.shapes.iter().enumerate() {
                for pi in 0..points {
                    let wi = (hi * l + li) * points + pi;
                    let aw = weights[wi];
                    // grid_sample's unnormalisation of the grid 2 * loc - 1.
                    let ix = ((2.0 * loc[wi * 2] - 1.0 + 1.0) * wl as f32 - 1.0) / 2.0;
                    let iy = ((2.0 * loc[wi * 2 + 1] - 1.0 + 1.0) * hl as f32 - 1.0) / 2.0;
                    // Also false for NaN: such a sample contributes zero, as in grid_sample.
                    if !(ix > -1.0 && ix < wl as f32 && iy > -1.0 && iy < hl as f32) {
                        continue;
                    }
                    // floor() of a value in (-1, size): truncation, or -1 below zero (libm's
                    // floorf is a call on the baseline target).
                    let x0 = if ix < 0.0 { -1 } else { ix as isize };
                    let y0 = if iy < 0.0 { -1 } else { iy as isize };
                    let fx = ix - x0 as f32;
                    let fy = iy - y0 as f32;
                    let corners = [
                        (x0, y0, (1.0 - fx) * (1.0 - fy)),
                        (x0 + 1, y0, fx * (1.0 - fy)),
                        (x0, y0 + 1, (1.0 - fx) * fy),
                        (x0 + 1, y0 + 1, fx * fy),
                    ];
                    for (cx, cy, cw) in corners {
                        if cx < 0 || cy < 0 || cx >= wl as isize || cy >= hl as isize {
                            continue;
                        }
                        let row = map.starts[li] + cy as usize * wl + cx as usize;
                        let base = (row * h + hi) * dh;
                        let k = aw * cw;
                        for (a, &x) in acc.iter_mut().zip(&map.rows[base..base + dh]) {
                            *a += k * x;
                        }
                    }
                }
            }
        }
    }
}

/// First row of each level, checked against the value's row count.
fn level_starts(spatial_shapes: &[(usize, usize)], s: usize) -> Result<Vec<usize>> {
    let mut starts = Vec::with_capacity(spatial_shapes.len());
    let mut total = 0usize;
    for &(hl, wl) in spatial_shapes {
        starts.push(total);
        total += hl * wl;
    }
    if total != s {
        candle_core::bail!("ms_deform_attn: spatial shapes cover {total} rows, value has {s}");
    }
    Ok(starts)
}

/// value: [B, S, H, Dh] f32; spatial_shapes: (h, w) per level, level l's rows start at sum of h*w of earlier levels;
/// sampling_locations: [B, Q, H, L, P, 2] normalised (x, y) in grid_sample's [0,1] convention (the caller passes
/// locations; the kernel maps them to pixel coords as grid_sample(align_corners=False, padding_mode="zeros") at 2*loc-1);
/// attention_weights: [B, Q, H, L, P] (already softmaxed). Returns [B, Q, H*Dh].
pub fn ms_deform_attn(
    value: &Tensor,
    spatial_shapes: &[(usize, usize)],
    sampling_locations: &Tensor,
    attention_weights: &Tensor,
) -> Result<Tensor> {
    let device = value.device().clone();
    if !device.is_cpu() {
        // No GPU kernel yet: round-trip through the CPU kernel so every device gives the same numbers.
        let out = ms_deform_attn(
            &value.to_device(&Device::Cpu)?,
            spatial_shapes,
            &sampling_locations.to_device(&Device::Cpu)?,
            &attention_weights.to_device(&Device::Cpu)?,
        )?;
        return out.to_device(&device);
    }
    let (b, s, h, dh) = value.dims4()?;
    let &[b2, q, h2, l, p, two] = sampling_locations.dims() else {
        candle_core::bail!("ms_deform_attn: sampling_locations must be 6-d, got {:?}", sampling_locations.dims());
    };
    let (b3, q3, h3, l3, p3) = attention_weights.dims5()?;
    if b2 != b || h2 != h || two != 2 || (b3, q3, h3, l3, p3) != (b, q, h, l, p) || l != spatial_shapes.len() {
        candle_core::bail!(
            "ms_deform_attn: shapes disagree: value {:?}, locations {:?}, weights {:?}, {} levels",
            value.dims(),
            sampling_locations.dims(),
            attention_weights.dims(),
            spatial_shapes.len()
        );
    }
    let per_query = h * l * p;
    let out = with_f32_slice(value, |val| {
        with_f32_slice(sampling_locations, |loc| {
            with_f32_slice(attention_weights, |wts| {
                per_query_rows(
                    val,
                    (b, s, h, dh),
                    q,
                    spatial_shapes,
                    || (),
                    |_, bq, map, out_row| {
                        let loc = &loc[bq * per_query * 2..(bq + 1) * per_query * 2];
                        let wts = &wts[bq * per_query..(bq + 1) * per_query];
                        sample_query(map, p, loc, wts, out_row);
                    },
                )
            })
        })
    })?;
    Tensor::from_vec(out, (b, q, h * dh), &Device::Cpu)
}

/// The `[B, Q, H * Dh]` output, each (batch, query) row written in parallel by `sample`
/// (given its task's scratch from `init`, the row's index and its image's value map).
fn per_query_rows<S>(
    val: &[f32],
    (b, s, h, dh): (usize, usize, usize, usize),
    q: usize,
    spatial_shapes: &[(usize, usize)],
    init: impl Fn() -> S + Sync + Send,
    sample: impl Fn(&mut S, usize, ValueMap, &mut [f32]) + Sync + Send,
) -> Result<Vec<f32>> {
    let starts = level_starts(spatial_shapes, s)?;
    let mut out = vec![0f32; b * q * h * dh];
    out.par_chunks_mut(h * dh).enumerate().for_each_init(init, |scratch, (bq, out_row)| {
        let bi = bq / q;
        let map = ValueMap {
            rows: &val[bi * s * h * dh..(bi + 1) * s * h * dh],
            shapes: spatial_shapes,
            starts: &starts,
            heads: h,
            head_dim: dh,
        };
        sample(scratch, bq, map, out_row);
    });
    Ok(out)
}

/// One query's sampling locations (`loc`, `[H, L, P, 2]`): its `reference` (`[L, 2]` (x, y)
/// or `[L, 4]` (cx, cy, w, h)) moved by its `offsets` (`[H, L, P, 2]`).
fn locations_of(reference: &[f32], offsets: &[f32], shapes: &[(usize, usize)], points: usize, loc: &mut [f32]) {
    let l = shapes.len();
    let r = reference.len() / l;
    for (i, (o, d)) in offsets.chunks_exact(2).zip(loc.chunks_exact_mut(2)).enumerate() {
        let li = i / points % l;
        let rf = &reference[li * r..(li + 1) * r];
        if r == 2 {
            // reference + offset / (w, h), as the tensor formulation's broadcast ops.
            let (hl, wl) = shapes[li];
            d[0] = rf[0] + o[0] / wl as f32;
            d[1] = rf[1] + o[1] / hl as f32;
        } else {
            // xy + offset / P * wh * 0.5.
            let inv_p = 1.0 / points as f32;
            d[0] = rf[0] + o[0] * inv_p * rf[2] * 0.5;
            d[1] = rf[1] + o[1] * inv_p * rf[3] * 0.5;
        }
    }
}

/// The softmax of each head's `L * P` logits, on the backbone's vectorised row.
fn softmax_rows(logits: &[f32], width: usize, out: &mut [f32]) {
    out.copy_from_slice(logits);
    out.chunks_exact_mut(width).for_each(|row| scaled_softmax_row_in_place(row, 1.0));
}

/// [`ms_deform_attn`] from the layer's raw projections, on the CPU in f32: each query's
/// locations (`reference` [B, Q, L, 2|4] + `offsets` [B, Q, H*L*P*2]) and softmaxed weights
/// (`logits` [B, Q, H*L*P]) are made in the task that samples them, instead of as five
/// broadcast tensor ops over [B, Q, H, L, P, 2].
fn ms_deform_attn_from_offsets(
    value: &Tensor,
    spatial_shapes: &[(usize, usize)],
    points: usize,
    reference: &Tensor,
    offsets: &Tensor,
    logits: &Tensor,
) -> Result<Tensor> {
    let (b, s, h, dh) = value.dims4()?;
    let (_, q, l, r) = reference.dims4()?;
    let per_query = h * l * points;
    if offsets.dims() != [b, q, per_query * 2] || logits.dims() != [b, q, per_query] || l != spatial_shapes.len() {
        candle_core::bail!(
            "ms_deform_attn: shapes disagree: value {:?}, reference {:?}, offsets {:?}, logits {:?}",
            value.dims(),
            reference.dims(),
            offsets.dims(),
            logits.dims()
        );
    }
    let out = with_f32_slice(value, |val| {
        with_f32_slice(reference, |refs| {
            with_f32_slice(offsets, |offs| {
                with_f32_slice(logits, |lg| {
                    per_query_rows(
                        val,
                        (b, s, h, dh),
                        q,
                        spatial_shapes,
                        || (vec![0f32; per_query * 2], vec![0f32; per_query]),
                        |(loc, wts), bq, map, out_row| {
                            let offs = &offs[bq * per_query * 2..(bq + 1) * per_query * 2];
                            locations_of(&refs[bq * l * r..(bq + 1) * l * r], offs, spatial_shapes, points, loc);
                            softmax_rows(&lg[bq * per_query..(bq + 1) * per_query], l * points, wts);
                            sample_query(map, points, loc, wts, out_row);
                        },
                    )
                })
            })
        })
    })?;
    Tensor::from_vec(out, (b, q, h * dh), &Device::Cpu)
}

/// `reference` [B, Q, L, 2|4] moved by `offsets` [B, Q, H, L, P, 2] as tensor ops (the other
/// devices' formulation of [`locations_of`]): `ref + offset / (w, h)` for points,
/// `xy + offset / P * wh * 0.5` for boxes.
fn sampling_locations(reference: &Tensor, offsets: &Tensor, spatial_shapes: &[(usize, usize)]) -> Result<Tensor> {
    let &[b, q, _, l, p, _] = offsets.dims() else {
        candle_core::bail!("ms_deform_attn: offsets must be 6-d, got {:?}", offsets.dims());
    };
    if reference.dim(D::Minus1)? == 2 {
        let norm: Vec<f32> = spatial_shapes.iter().flat_map(|&(hl, wl)| [wl as f32, hl as f32]).collect();
        let norm = Tensor::from_vec(norm, (1, 1, 1, l, 1, 2), reference.device())?;
        reference.reshape((b, q, 1, l, 1, 2))?.broadcast_add(&offsets.broadcast_div(&norm)?)
    } else {
        let xy = reference.narrow(D::Minus1, 0, 2)?.reshape((b, q, 1, l, 1, 2))?;
        let wh = reference.narrow(D::Minus1, 2, 2)?.reshape((b, q, 1, l, 1, 2))?;
        xy.broadcast_add(&((offsets / p as f64)?.broadcast_mul(&wh)? * 0.5)?)
    }
}

/// `GroundingDinoMultiscaleDeformableAttention`: used by the encoder (2-d reference points, self-attention over
/// image tokens) and by the decoder (4-d reference boxes, cross-attention into the encoder memory).
#[derive(Debug, Clone)]
pub struct MultiscaleDeformableAttention {
    sampling_offsets: Linear,
    attention_weights: Linear,
    value_proj: Linear,
    output_proj: Linear,
    d_model: usize,
    n_heads: usize,
    n_levels: usize,
    n_points: usize,
}

impl MultiscaleDeformableAttention {
    pub fn new(
        vb: VarBuilder,
        d_model: usize,
        n_heads: usize,
        n_levels: usize,
        n_points: usize,
        gemm: GemmPrecision,
    ) -> Result<Self> {
        if n_heads == 0 || !d_model.is_multiple_of(n_heads) {
            candle_core::bail!("d_model {d_model} not divisible by n_heads {n_heads}");
        }
        Ok(Self {
            sampling_offsets: linear(d_model, n_heads * n_levels * n_points * 2, vb.pp("sampling_offsets"), gemm)?,
            attention_weights: linear(d_model, n_heads * n_levels * n_points, vb.pp("attention_weights"), gemm)?,
            value_proj: linear(d_model, d_model, vb.pp("value_proj"), gemm)?,
            output_proj: linear(d_model, d_model, vb.pp("output_proj"), gemm)?,
            d_model,
            n_heads,
            n_levels,
            n_points,
        })
    }

    /// hidden: [B, Q, d] queries; position_embeddings: added to the queries (not to the values);
    /// reference_points: [B, Q, L, 2] (x, y) or [B, Q, L, 4] (cx, cy, w, h), normalised, already scaled by the valid
    /// ratios; value_input: [B, S, d]; value_mask: [B, S], nonzero on real pixels (the others' values are zeroed);
    /// spatial_shapes: (h, w) per level. Returns [B, Q, d].
    pub fn forward(
        &self,
        hidden: &Tensor,
        position_embeddings: Option<&Tensor>,
        reference_points: &Tensor,
        value_input: &Tensor,
        value_mask: Option<&Tensor>,
        spatial_shapes: &[(usize, usize)],
    ) -> Result<Tensor> {
        let query = match position_embeddings {
            Some(pos) => hidden.broadcast_add(pos)?,
            None => hidden.clone(),
        };
        let (b, q, _) = query.dims3()?;
        let (_, s, _) = value_input.dims3()?;
        let (h, l, p) = (self.n_heads, self.n_levels, self.n_points);
        if spatial_shapes.len() != l {
            candle_core::bail!("expected {l} levels, got {}", spatial_shapes.len());
        }
        let mut value = self.value_proj.forward(value_input)?;
        if let Some(mask) = value_mask {
            // A frame without padding (the usual single image) has nothing to zero.
            if mask.eq(0u8)?.to_dtype(DType::F32)?.sum_all()?.to_scalar::<f32>()? > 0.0 {
                let keep = mask.ne(0u8)?.to_dtype(value.dtype())?.unsqueeze(D::Minus1)?;
                value = value.broadcast_mul(&keep)?;
            }
        }
        let value = value.reshape((b, s, h, self.d_model / h))?;
        let offsets = self.sampling_offsets.forward(&query)?;
        let logits = self.attention_weights.forward(&query)?;
        let r = reference_points.dim(D::Minus1)?;
        if r != 2 && r != 4 {
            candle_core::bail!("last dim of reference_points must be 2 or 4, got {r}");
        }
        if query.device().is_cpu() && value.dtype() == DType::F32 {
            let out = ms_deform_attn_from_offsets(&value, spatial_shapes, p, reference_points, &offsets, &logits)?;
            return self.output_proj.forward(&out);
        }
        let offsets = offsets.reshape((b, q, h, l, p, 2))?;
        let weights = candle_nn::ops::softmax_last_dim(&logits.reshape((b, q, h, l * p))?)?.reshape((b, q, h, l, p))?;
        let locations = sampling_locations(reference_points, &offsets, spatial_shapes)?;
        let out = ms_deform_attn(&value, spatial_shapes, &locations, &weights)?;
        self.output_proj.forward(&out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Straight transcription of the reference: per level, per (b, head), `grid_sample` of the [Dh, h, w] map at
    /// 2*loc-1 (corner fetches return 0 outside), then the weighted sum over levels x points.
    fn reference(value: &Tensor, shapes: &[(usize, usize)], loc: &Tensor, w: &Tensor) -> Vec<f32> {
        let (b, _, h, dh) = value.dims4().unwrap();
        let &[_, q, _, l, p, _] = loc.dims() else { panic!("6-d") };
        let val: Vec<Vec<Vec<Vec<f32>>>> = (0..b).map(|bi| value.get(bi).unwrap().to_vec3().unwrap()).collect();
        let loc: Vec<f32> = loc.flatten_all().unwrap().to_vec1().unwrap();
        let w: Vec<f32> = w.flatten_all().unwrap().to_vec1().unwrap();
        let mut out = vec![0f32; b * q * h * dh];
        let mut start = 0;
        for (li, &(hl, wl)) in shapes.iter().enumerate() {
            for bi in 0..b {
                for hi in 0..h {
                    let fetch = |x: i64, y: i64, c: usize| -> f32 {
                        if x < 0 || y < 0 || x >= wl as i64 || y >= hl as i64 {
                            0.0
                        } else {
                            val[bi][start + y as usize * wl + x as usize][hi][c]
                        }
                    };
                    for qi in 0..q {
                        for pi in 0..p {
                            let idx = (((bi * q + qi) * h + hi) * l + li) * p + pi;
                            let gx = 2.0 * loc[2 * idx] - 1.0;
                            let gy = 2.0 * loc[2 * idx + 1] - 1.0;
                            let x = ((gx + 1.0) * wl as f32 - 1.0) / 2.0;
                            let y = ((gy + 1.0) * hl as f32 - 1.0) / 2.0;
                            let (x0, y0) = (x.floor() as i64, y.floor() as i64);
                            let (x1, y1) = (x0 + 1, y0 + 1);
                            for c in 0..dh {
                                let s = fetch(x0, y0, c) * (x1 as f32 - x) * (y1 as f32 - y)
                                    + fetch(x1, y0, c) * (x - x0 as f32) * (y1 as f32 - y)
                                    + fetch(x0, y1, c) * (x1 as f32 - x) * (y - y0 as f32)
                                    + fetch(x1, y1, c) * (x - x0 as f32) * (y - y0 as f32);
                                out[((bi * q + qi) * h + hi) * dh + c] += w[idx] * s;
                            }
                        }
                    }
                }
            }
            start += hl * wl;
        }
        out
    }

    #[test]
    fn kernel_matches_reference() -> Result<()> {
        let dev = Device::Cpu;
        let shapes = [(5usize, 7usize), (3, 4), (1, 2), (2, 1)];
        let s: usize = shapes.iter().map(|(h, w)| h * w).sum();
        let (b, q, h, dh, l, p) = (2, 11, 3, 5, shapes.len(), 4);
        let value = Tensor::randn(0f32, 1.0, (b, s, h, dh), &dev)?;
        // Locations well outside [0, 1] too, so that whole samples and single corners fall off the map.
        let loc = Tensor::rand(-0.3f32, 1.3, (b, q, h, l, p, 2), &dev)?;
        let mut locv: Vec<f32> = loc.flatten_all()?.to_vec1()?;
        // Exact borders and cell centres/edges: 0, 1, half a cell in, exactly on a grid line.
        let specials = [0.0f32, 1.0, 0.5, 0.1, 0.9, -0.25, 1.25, 1.0 / 14.0, 0.25];
        for (i, v) in locv.iter_mut().enumerate().step_by(3) {
            *v = specials[(i / 3) % specials.len()];
        }
        let loc = Tensor::from_vec(locv, (b, q, h, l, p, 2), &dev)?;
        let w = Tensor::rand(0f32, 1.0, (b, q, h, l * p), &dev)?;
        let w = candle_nn::ops::softmax_last_dim(&w)?.reshape((b, q, h, l, p))?;
        let got: Vec<f32> = ms_deform_attn(&value, &shapes, &loc, &w)?.flatten_all()?.to_vec1()?;
        let want = reference(&value, &shapes, &loc, &w);
        let max = got.iter().zip(&want).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
        assert!(max < 1e-5, "max abs err {max}");
        assert!(want.iter().any(|&x| x != 0.0));
        Ok(())
    }

    #[test]
    fn fused_locations_and_softmax_match_the_tensor_formulation() -> Result<()> {
        let dev = Device::Cpu;
        let shapes = [(5usize, 7usize), (3, 4), (1, 2)];
        let s: usize = shapes.iter().map(|(h, w)| h * w).sum();
        let (b, q, h, dh, l, p) = (2, 9, 2, 4, shapes.len(), 4);
        let value = Tensor::randn(0f32, 1.0, (b, s, h, dh), &dev)?;
        let offsets = Tensor::randn(0f32, 2.0, (b, q, h * l * p * 2), &dev)?;
        let logits = Tensor::randn(0f32, 3.0, (b, q, h * l * p), &dev)?;
        for r in [2, 4] {
            let reference = Tensor::rand(0f32, 1.0, (b, q, l, r), &dev)?;
            let got: Vec<f32> = ms_deform_attn_from_offsets(&value, &shapes, p, &reference, &offsets, &logits)?
                .flatten_all()?
                .to_vec1()?;
            let weights =
                candle_nn::ops::softmax_last_dim(&logits.reshape((b, q, h, l * p))?)?.reshape((b, q, h, l, p))?;
            let locations = sampling_locations(&reference, &offsets.reshape((b, q, h, l, p, 2))?, &shapes)?;
            let want: Vec<f32> = ms_deform_attn(&value, &shapes, &locations, &weights)?.flatten_all()?.to_vec1()?;
            let max = got.iter().zip(&want).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
            assert!(max < 1e-5, "reference width {r}: max abs err {max}");
            assert!(want.iter().any(|&x| x != 0.0));
        }
        Ok(())
    }

    #[test]
    fn fully_outside_is_zero_and_pixel_centre_is_exact() -> Result<()> {
        let dev = Device::Cpu;
        let shapes = [(2usize, 3usize)];
        let value = Tensor::arange(0f32, 6.0, &dev)?.reshape((1, 6, 1, 1))?;
        // (x, y): centre of pixel (2, 1) -> value 5; a point beyond the right border -> 0;
        // the right edge of row 0, half-way between pixel centre 2 and the zero padding.
        let loc = Tensor::from_vec(vec![2.5f32 / 3.0, 0.75, 1.2, 0.5, 1.0, 0.25], (1, 3, 1, 1, 1, 2), &dev)?;
        let w = Tensor::ones((1, 3, 1, 1, 1), DType::F32, &dev)?;
        let got: Vec<f32> = ms_deform_attn(&value, &shapes, &loc, &w)?.flatten_all()?.to_vec1()?;
        assert!((got[0] - 5.0).abs() < 1e-5, "{got:?}");
        assert_eq!(got[1], 0.0);
        // x = 1.0 * 3 - 0.5 = 2.5 -> half of pixel 2 (value 2 at row 0), half padding.
        assert!((got[2] - 1.0).abs() < 1e-5, "{got:?}");
        Ok(())
    }
}
