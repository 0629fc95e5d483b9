//! Post-processing (docs/grounding-dino.md section 6): from `logits` / `pred_boxes` to detections in
//! the original frame's pixels. HF `post_process_grounded_object_detection` plus msg-server's rules
//! (clip to the frame, drop empty boxes, one phrase label per box).

use candle_core::{DType, Result, Tensor};

/// Token ids that split phrases (`[CLS]`, `[SEP]`, `.`, `?`), as in transformers' `SPECIAL_TOKENS`.
pub const SEPARATOR_IDS: [u32; 4] = [101, 102, 1012, 1029];

/// What post-processing needs to know about the prompt's tokens.
#[derive(Clone, Debug, Default)]
pub struct PromptTokens {
    /// Prompt phrases in order (`label_id` = index + 1).
    pub phrases: Vec<String>,
    /// Per token position: the phrase it belongs to (`None` for specials and separators).
    pub token_phrase: Vec<Option<usize>>,
    /// Per token position: the token id (`input_ids` row).
    pub token_ids: Vec<u32>,
    /// Per token position: the vocabulary string (`[CLS]`, `cab`, `##inet`, `.`, ...), for decoding.
    pub token_text: Vec<String>,
}

impl PromptTokens {
    /// Builds the token -> phrase map from `input_ids`: the k-th non-empty run of tokens between
    /// separators (and padding id 0) is phrase k.
    pub fn from_ids(token_ids: Vec<u32>, token_text: Vec<String>, phrases: Vec<String>) -> Result<Self> {
        if token_ids.len() != token_text.len() {
            candle_core::bail!("{} token ids but {} token strings", token_ids.len(), token_text.len());
        }
        let mut token_phrase = Vec::with_capacity(token_ids.len());
        let mut next = 0usize;
        let mut in_phrase = false;
        for &id in &token_ids {
            if id == 0 || SEPARATOR_IDS.contains(&id) {
                if in_phrase {
                    next += 1;
                }
                in_phrase = false;
                token_phrase.push(None);
            } else {
                in_phrase = true;
                token_phrase.push(Some(next));
            }
        }
        let found = next + usize::from(in_phrase);
        if found != phrases.len() {
            candle_core::bail!("prompt tokens hold {found} phrases, {} phrase names given", phrases.len());
        }
        Ok(Self { phrases, token_phrase, token_ids, token_text })
    }
}

/// Thresholds of section 6 (both strict `>`).
#[derive(Clone, Copy, Debug)]
pub struct Thresholds {
    pub box_threshold: f32,
    pub text_threshold: f32,
}

impl Default for Thresholds {
    fn default() -> Self {
        // The MSG paper's settings.
        Self { box_threshold: 0.35, text_threshold: 0.25 }
    }
}

/// One detection, in the original frame's pixels.
#[derive(Clone, Debug, PartialEq)]
pub struct Detection {
    /// Query index (0..num_queries) the detection comes from.
    pub query: usize,
    /// [x0, y0, x1, y1], clipped to [0, w] x [0, h].
    pub bbox: [f32; 4],
    /// The same box before clipping (what the reference returns).
    pub bbox_unclipped: [f32; 4],
    /// max over the 256 columns of sigmoid(logits).
    pub score: f32,
    /// Phrase of the most probable phrase token.
    pub label: String,
    /// 1-based phrase index.
    pub label_id: usize,
    /// Decoded tokens above the text threshold (HF `text_labels`).
    pub text: String,
}

fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

/// `tokenizers`' WordPiece decoder with `cleanup: true` (what BERT's `tokenizer.json` uses): tokens
/// after the first get a space unless they start with `##` (which is stripped), then the
/// tokenization-space cleanup runs per token.
pub fn wordpiece_decode<S: AsRef<str>>(tokens: &[S]) -> String {
    let mut out = String::new();
    for (i, tok) in tokens.iter().enumerate() {
        let tok = tok.as_ref();
        let piece = if i == 0 {
            tok.to_string()
        } else if let Some(rest) = tok.strip_prefix("##") {
            rest.to_string()
        } else {
            format!(" {tok}")
        };
        out.push_str(&cleanup(&piece));
    }
    out
}

fn cleanup(s: &str) -> String {
    s.replace(" .", ".")
        .replace(" ?", "?")
        .replace(" !", "!")
        .replace(" ,", ",")
        .replace(" ' ", "'")
        .replace(" n't", "n't")
        .replace(" 'm", "'m")
        .replace(" do not", " don't")
        .replace(" 's", "'s")
        .replace(" 've", "'ve")
        .replace(" 're", "'re")
}

/// Post-processes one image: `logits` [Q, C] (C = max_text_len, -inf where no token), `boxes`
/// [Q, 4] cxcywh in [0, 1], `size` = (width, height) of the original frame. Token text comes from
/// `prompt.token_text` via [`wordpiece_decode`].
pub fn detections(
    logits: &Tensor,
    boxes: &Tensor,
    prompt: &PromptTokens,
    size: (u32, u32),
    th: Thresholds,
) -> Result<Vec<Detection>> {
    detections_with(logits, boxes, prompt, size, th, |pos: &[usize]| {
        let toks: Vec<&str> = pos.iter().filter_map(|&p| prompt.token_text.get(p).map(String::as_str)).collect();
        Ok(wordpiece_decode(&toks))
    })
}

/// As [`detections`], with a caller-supplied decoder over token positions (e.g. a `tokenizers`
/// `decode(&ids, false)` of `prompt.token_ids[pos]`).
pub fn detections_with<F>(
    logits: &Tensor,
    boxes: &Tensor,
    prompt: &PromptTokens,
    size: (u32, u32),
    th: Thresholds,
    decode: F,
) -> Result<Vec<Detection>>
where
    F: Fn(&[usize]) -> Result<String>,
{
    let (q, c) = logits.dims2()?;
    let (q2, four) = boxes.dims2()?;
    if q2 != q || four != 4 {
        candle_core::bail!("boxes {:?} do not match logits {:?}", boxes.dims(), logits.dims());
    }
    let logits: Vec<f32> = logits.to_dtype(DType::F32)?.flatten_all()?.to_vec1()?;
    let boxes: Vec<f32> = boxes.to_dtype(DType::F32)?.flatten_all()?.to_vec1()?;
    let (w, h) = (size.0 as f32, size.1 as f32);
    let n_tok = prompt.token_phrase.len().min(c);
    let mut out = Vec::new();
    for qi in 0..q {
        let probs: Vec<f32> = logits[qi * c..(qi + 1) * c].iter().map(|&x| sigmoid(x)).collect();
        let score = probs.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        // NaN scores never pass.
        if score.is_nan() || score <= th.box_threshold {
            continue;
        }
        let b = &boxes[qi * 4..qi * 4 + 4];
        let (cx, cy, bw, bh) = (b[0], b[1], b[2], b[3]);
        let raw = [(cx - 0.5 * bw) * w, (cy - 0.5 * bh) * h, (cx + 0.5 * bw) * w, (cy + 0.5 * bh) * h];
        let bbox = [raw[0].clamp(0.0, w), raw[1].clamp(0.0, h), raw[2].clamp(0.0, w), raw[3].clamp(0.0, h)];
        // Empty (or NaN) after clipping: dropped.
        let (bw, bh) = (bbox[2] - bbox[0], bbox[3] - bbox[1]);
        if bw.is_nan() || bh.is_nan() || bw <= 0.0 || bh <= 0.0 {
            continue;
        }
        // HF get_phrases_from_posmap: columns 0 and (C - 1) never count.
        let text_pos: Vec<usize> =
            (1..c.saturating_sub(1)).filter(|&t| t < n_tok && probs[t] > th.text_threshold).collect();
        let text = decode(&text_pos)?;
        let mut best: Option<(usize, f32)> = None;
        for (t, phrase) in prompt.token_phrase.iter().enumerate().take(n_tok) {
            if let Some(k) = phrase {
                if best.is_none_or(|(_, p)| probs[t] > p) {
                    best = Some((*k, probs[t]));
                }
            }
        }
        let Some((k, _)) = best else {
            candle_core::bail!("prompt has no phrase tokens");
        };
        let label = prompt.phrases.get(k).cloned().unwrap_or_default();
        out.push(Detection { query: qi, bbox, bbox_unclipped: raw, score, label, label_id: k + 1, text });
    }
    Ok(out)
}

/// Batched form: `logits` [B, Q, C], `boxes` [B, Q, 4], one prompt per image (`prompts[i]`) and
/// one original (width, height) per image.
pub fn detections_batch(
    logits: &Tensor,
    boxes: &Tensor,
    prompts: &[PromptTokens],
    sizes: &[(u32, u32)],
    th: Thresholds,
) -> Result<Vec<Vec<Detection>>> {
    let b = logits.dim(0)?;
    if prompts.len() != b || sizes.len() != b {
        candle_core::bail!("batch of {b} with {} prompts and {} sizes", prompts.len(), sizes.len());
    }
    (0..b).map(|i| detections(&logits.get(i)?, &boxes.get(i)?, &prompts[i], sizes[i], th)).collect()
}
