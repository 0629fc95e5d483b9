//! Two-stage query selection (`GroundingDinoModel.forward`, "prepare decoder inputs"): a proposal
//! per encoder cell, scored against the text, the top `num_queries` become the decoder's reference
//! boxes; the content queries are the learned `query_position_embeddings`.

use crate::model::kernels::gemm::GemmPrecision;
use candle_core::{DType, Module, Result, Tensor, D};
use candle_nn::VarBuilder;

use super::norm::{layer_norm, LayerNorm};

use super::linear::{linear, Linear};

use crate::model::detector::config::GroundingDinoConfig;
use crate::model::detector::heads::{contrastive_logits, encoder_box_head, MlpHead};

/// `GroundingDinoModel.get_valid_ratio` for every level: masks [B, H_l, W_l] (nonzero = real
/// pixel) -> [B, L, 2] as (width ratio, height ratio), counted along the first column / row.
pub fn valid_ratios(masks: &[Tensor]) -> Result<Tensor> {
    let mut per_level = Vec::with_capacity(masks.len());
    for m in masks {
        let (_, h, w) = m.dims3()?;
        let m = m.ne(0u8)?.to_dtype(DType::F32)?;
        let valid_h = m.narrow(2, 0, 1)?.squeeze(2)?.sum(1)?;
        let valid_w = m.narrow(1, 0, 1)?.squeeze(1)?.sum(1)?;
        let ratio = Tensor::stack(&[(valid_w / w as f64)?, (valid_h / h as f64)?], 1)?;
        per_level.push(ratio);
    }
    Tensor::stack(&per_level, 1)
}

/// `generate_encoder_output_proposals`: returns (proposals [B, S, 4] in logit space, +inf where
/// invalid or padded; keep [B, S] u8, 1 where the proposal is valid and the cell real).
///
/// `mask_flatten` [B, S]: nonzero on real cells (levels flattened row-major, level 0 first).
pub fn encoder_output_proposals(mask_flatten: &Tensor, spatial_shapes: &[(usize, usize)]) -> Result<(Tensor, Tensor)> {
    let (b, s) = mask_flatten.dims2()?;
    let total: usize = spatial_shapes.iter().map(|(h, w)| h * w).sum();
    if total != s {
        candle_core::bail!("spatial shapes cover {total} cells, mask has {s}");
    }
    let mask: Vec<u8> = mask_flatten.ne(0u8)?.to_dtype(DType::U8)?.flatten_all()?.to_vec1()?;
    let mut props = vec![0f32; b * s * 4];
    let mut keep = vec![0u8; b * s];
    for bi in 0..b {
        let row = &mask[bi * s..(bi + 1) * s];
        let mut start = 0usize;
        for (level, &(h, w)) in spatial_shapes.iter().enumerate() {
            let lvl = &row[start..start + h * w];
            // Valid extent measured along the first column / first row, as the reference does.
            let valid_h = (0..h).filter(|&y| lvl[y * w] != 0).count() as f32;
            let valid_w = (0..w).filter(|&x| lvl[x] != 0).count() as f32;
            let wh = 0.05f32 * 2f32.powi(level as i32);
            for y in 0..h {
                for x in 0..w {
                    let idx = start + y * w + x;
                    let p = [(x as f32 + 0.5) / valid_w, (y as f32 + 0.5) / valid_h, wh, wh];
                    let valid = p.iter().all(|&v| v > 0.01 && v < 0.99);
                    let real = row[idx] != 0;
                    let out = &mut props[(bi * s + idx) * 4..(bi * s + idx) * 4 + 4];
                    if valid && real {
                        for (o, &v) in out.iter_mut().zip(&p) {
                            *o = (v / (1.0 - v)).ln();
                        }
                        keep[bi * s + idx] = 1;
                    } else {
                        out.fill(f32::INFINITY);
                    }
                }
            }
            start += h * w;
        }
    }
    let dev = mask_flatten.device();
    Ok((Tensor::from_vec(props, (b, s, 4), dev)?, Tensor::from_vec(keep, (b, s), dev)?))
}

/// Indices of the `k` largest values of each row, in descending order. Ties keep the lower index
/// first (what torch's CPU topk does for equal values in practice); NaN sorts as largest.
pub fn topk_indices(scores: &Tensor, k: usize) -> Result<Vec<Vec<usize>>> {
    let (b, s) = scores.dims2()?;
    if k > s {
        candle_core::bail!("topk: k = {k} > {s} candidates");
    }
    let all: Vec<f32> = scores.to_dtype(DType::F32)?.flatten_all()?.to_vec1()?;
    let mut out = Vec::with_capacity(b);
    for row in all.chunks(s) {
        let mut idx: Vec<usize> = (0..s).collect();
        let key = |i: usize| row[i];
        // Partial selection first: full sorts of ~18k per image are cheap, but k << s in general.
        if k < s {
            idx.select_nth_unstable_by(k - 1, |&a, &c| key(c).total_cmp(&key(a)).then(a.cmp(&c)));
            idx.truncate(k);
        }
        idx.sort_by(|&a, &c| key(c).total_cmp(&key(a)).then(a.cmp(&c)));
        out.push(idx);
    }
    Ok(out)
}

/// What query selection hands to the decoder (and what the fixtures record).
#[derive(Debug, Clone)]
pub struct QuerySelectionOutput {
    /// [B, Q] u32: selected proposal indices into S, descending score.
    pub topk_proposals: Tensor,
    /// [B, Q, 4] cxcywh in (0, 1): sigmoid(proposal + box delta) of the selected cells
    /// (`init_reference_points`; detached in the reference, which only matters for training).
    pub reference_points: Tensor,
    /// [B, Q, D] content queries (`query_position_embeddings`, `embedding_init_target`).
    pub target: Tensor,
    /// [B, S] per-proposal max logit over the real tokens (the topk score).
    pub proposal_scores: Tensor,
}

/// `enc_output`, `enc_output_norm`, `encoder_output_bbox_embed`, `encoder_output_class_embed`
/// and `query_position_embeddings`.
#[derive(Clone, Debug)]
pub struct QuerySelection {
    enc_output: Linear,
    enc_output_norm: LayerNorm,
    bbox_head: MlpHead,
    query_embed: Option<Tensor>,
    num_queries: usize,
}

impl QuerySelection {
    /// `root` is the checkpoint root (tensor names start with `model.`).
    pub fn new(root: VarBuilder, cfg: &GroundingDinoConfig, gemm: GemmPrecision) -> Result<Self> {
        if !cfg.two_stage {
            candle_core::bail!("only two-stage GroundingDINO is supported");
        }
        let m = root.pp("model");
        let d = cfg.d_model;
        let enc_output = linear(d, d, m.pp("enc_output"), gemm)?;
        let enc_output_norm = layer_norm(d, cfg.layer_norm_eps, m.pp("enc_output_norm"))?;
        let bbox_head = encoder_box_head(root.clone(), cfg, gemm)?;
        let query_embed = if cfg.embedding_init_target {
            Some(m.pp("query_position_embeddings").get((cfg.num_queries, d), "weight")?)
        } else {
            None
        };
        Ok(Self { enc_output, enc_output_norm, bbox_head, query_embed, num_queries: cfg.num_queries })
    }

    /// `memory` [B, S, D] (encoder vision output), `mask_flatten` [B, S] (nonzero = real cell),
    /// `text_memory` [B, T, D] (encoder text output), `text_mask` [B, T] (attention_mask).
    pub fn forward(
        &self,
        memory: &Tensor,
        mask_flatten: &Tensor,
        spatial_shapes: &[(usize, usize)],
        text_memory: &Tensor,
        text_mask: &Tensor,
    ) -> Result<QuerySelectionOutput> {
        let (b, s, d) = memory.dims3()?;
        let dev = memory.device();
        let (proposals, keep) = encoder_output_proposals(mask_flatten, spatial_shapes)?;

        let keep3 = keep.unsqueeze(2)?.broadcast_as((b, s, d))?;
        let object_query = keep3.where_cond(memory, &memory.zeros_like()?)?;
        let object_query = self.enc_output_norm.forward(&self.enc_output.forward(&object_query)?)?;

        // Max over the real tokens equals the max over the -inf padded 256 columns.
        let logits = contrastive_logits(&object_query, text_memory, text_mask, text_memory.dim(1)?)?;
        let scores = logits.max(D::Minus1)?;
        let topk = topk_indices(&scores, self.num_queries)?;
        let flat: Vec<u32> = topk.iter().flatten().map(|&i| i as u32).collect();
        let topk_t = Tensor::from_vec(flat, (b, self.num_queries), dev)?;

        // Box deltas only for the selected cells: the MLP is per-row, so gather first.
        let idx_d = topk_t.unsqueeze(2)?.broadcast_as((b, self.num_queries, d))?.contiguous()?;
        let sel_query = object_query.contiguous()?.gather(&idx_d, 1)?;
        let idx_4 = topk_t.unsqueeze(2)?.broadcast_as((b, self.num_queries, 4))?.contiguous()?;
        let sel_props = proposals.gather(&idx_4, 1)?;
        let delta = self.bbox_head.forward(&sel_query)?;
        let reference_points = candle_nn::ops::sigmoid(&(delta + sel_props)?)?;

        let target = match &self.query_embed {
            Some(q) => q.unsqueeze(0)?.broadcast_as((b, self.num_queries, d))?.contiguous()?,
            // embedding_init_target = false: the selected (detached) encoder queries.
            None => sel_query,
        };
        Ok(QuerySelectionOutput { topk_proposals: topk_t, reference_points, target, proposal_scores: scores })
    }

    pub fn num_queries(&self) -> usize {
        self.num_queries
    }
}

/// Flattens per-level masks [B, H_l, W_l] into [B, S] u8 (level 0 first, row-major).
pub fn flatten_masks(masks: &[Tensor]) -> Result<Tensor> {
    let flat: Vec<Tensor> =
        masks.iter().map(|m| m.ne(0u8)?.to_dtype(DType::U8)?.flatten_from(1)).collect::<Result<_>>()?;
    Tensor::cat(&flat, 1)
}
