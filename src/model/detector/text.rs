//! Text side of `GroundingDinoProcessor` + `GroundingDinoModel`: caption normalisation, BERT
//! WordPiece tokenisation, and `generate_masks_with_special_tokens_and_transfer_map` (per-phrase
//! block-diagonal self-attention mask and restarting position ids).

use candle_core::{Device, Tensor};
use std::path::Path;
use tokenizers::Tokenizer;

/// `[CLS]`, `[SEP]`, `.`, `?`: the ids that close a phrase (bert-base-uncased ids).
pub const SPECIAL_TOKENS: [u32; 4] = [101, 102, 1012, 1029];
/// `config.max_text_len`.
pub const MAX_TEXT_LEN: usize = 256;
const PAD_ID: u32 = 0;

#[derive(Debug, thiserror::Error)]
pub enum TextError {
    #[error("empty prompt")]
    Empty,
    #[error("prompt has {0} tokens, more than the {MAX_TEXT_LEN} the model reads")]
    TooLong(usize),
    #[error("tokenizer: {0}")]
    Tokenizer(String),
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
}

pub type Result<T> = std::result::Result<T, TextError>;

/// `preprocess_caption` of the GroundingDINO demos: lower-case, strip, end with ".".
pub fn normalize_caption(caption: &str) -> String {
    let c = caption.to_lowercase();
    let c = c.trim();
    if c.ends_with('.') {
        c.to_string()
    } else {
        format!("{c}.")
    }
}

/// The phrases of a prompt as [`TextTokenizer::encode`] names them (no tokenizer needed):
/// the non-empty, trimmed parts between dots of the normalised caption.
pub fn phrases(prompt: &str) -> Vec<String> {
    let caption = normalize_caption(prompt);
    phrase_spans(&caption).into_iter().map(|(s, e)| caption[s..e].to_string()).collect()
}

/// Byte spans (into the normalised caption) of the phrases: the non-empty parts between dots.
fn phrase_spans(caption: &str) -> Vec<(usize, usize)> {
    let mut spans = Vec::new();
    let mut start = 0;
    for (i, ch) in caption.char_indices().chain(std::iter::once((caption.len(), '.'))) {
        if ch == '.' {
            let part = &caption[start..i];
            let lead = part.len() - part.trim_start().len();
            let trimmed = part.trim();
            if !trimmed.is_empty() {
                spans.push((start + lead, start + lead + trimmed.len()));
            }
            start = i + ch.len_utf8();
        }
    }
    spans
}

/// One tokenised prompt.
#[derive(Clone, Debug)]
pub struct Prompt {
    /// The normalised caption that was tokenised.
    pub caption: String,
    /// The phrases (class names), in caption order.
    pub phrases: Vec<String>,
    /// `[CLS] ... [SEP]` token ids.
    pub input_ids: Vec<u32>,
    /// For each token, the index into `phrases` it belongs to; `None` for `[CLS]`, `[SEP]`
    /// and the `.`/`?` separators.
    pub token_phrase: Vec<Option<usize>>,
}

/// The BERT WordPiece tokenizer of a checkpoint (`tokenizer.json`).
pub struct TextTokenizer {
    tokenizer: Tokenizer,
}

impl TextTokenizer {
    pub fn from_file(path: &Path) -> Result<Self> {
        let mut tokenizer = Tokenizer::from_file(path).map_err(|e| TextError::Tokenizer(e.to_string()))?;
        // Too-long prompts must be reported, not silently cut.
        tokenizer.with_truncation(None).map_err(|e| TextError::Tokenizer(e.to_string()))?;
        tokenizer.with_padding(None);
        Ok(Self { tokenizer })
    }

    /// HF `tokenizer.decode(ids)` (special tokens kept, clean-up of tokenization spaces on).
    pub fn decode(&self, ids: &[u32]) -> Result<String> {
        self.tokenizer.decode(ids, false).map_err(|e| TextError::Tokenizer(e.to_string()))
    }

    /// The vocabulary string of one id (`[CLS]`, `cab`, `##inet`, ...).
    pub fn id_to_token(&self, id: u32) -> Option<String> {
        self.tokenizer.id_to_token(id)
    }

    pub fn encode(&self, prompt: &str) -> Result<Prompt> {
        let caption = normalize_caption(prompt);
        let spans = phrase_spans(&caption);
        if spans.is_empty() {
            return Err(TextError::Empty);
        }
        let enc = self.tokenizer.encode(caption.as_str(), true).map_err(|e| TextError::Tokenizer(e.to_string()))?;
        let input_ids = enc.get_ids().to_vec();
        if input_ids.len() > MAX_TEXT_LEN {
            return Err(TextError::TooLong(input_ids.len()));
        }
        let specials = enc.get_special_tokens_mask();
        let token_phrase = input_ids
            .iter()
            .zip(enc.get_offsets())
            .zip(specials)
            .map(|((id, &(start, end)), &special)| {
                if special == 1 || SPECIAL_TOKENS.contains(id) {
                    return None;
                }
                spans.iter().position(|&(s, e)| start >= s && end <= e)
            })
            .collect();
        let phrases = spans.iter().map(|&(s, e)| caption[s..e].to_string()).collect();
        Ok(Prompt { caption, phrases, input_ids, token_phrase })
    }
}

/// `generate_masks_with_special_tokens_and_transfer_map` for `[B, T]` ids (row-major): the
/// `[B, T, T]` self-attention mask (1 = may attend) and `[B, T]` position ids. Each span that
/// ends in a special token (the token included) is one block with positions 0..; a special
/// token at the first or last column attends only to itself, with position 0.
pub fn masks_and_position_ids(input_ids: &[u32], batch: usize, len: usize) -> (Vec<u8>, Vec<i64>) {
    let mut mask = vec![0u8; batch * len * len];
    let mut pos = vec![0i64; batch * len];
    for b in 0..batch {
        for i in 0..len {
            mask[(b * len + i) * len + i] = 1;
        }
    }
    // As in the reference loop, `previous_col` is not reset between rows (every row starts
    // with [CLS] at column 0, which resets it).
    let mut previous_col = 0usize;
    for b in 0..batch {
        for col in 0..len {
            if !SPECIAL_TOKENS.contains(&input_ids[b * len + col]) {
                continue;
            }
            if col == 0 || col == len - 1 {
                pos[b * len + col] = 0;
            } else {
                let start = previous_col + 1;
                for i in start..=col {
                    for j in start..=col {
                        mask[(b * len + i) * len + j] = 1;
                    }
                    pos[b * len + i] = (i - start) as i64;
                }
            }
            previous_col = col;
        }
    }
    (mask, pos)
}

/// The model's text inputs for a batch of prompts, right-padded to the longest.
#[derive(Debug)]
pub struct TextBatch {
    pub prompts: Vec<Prompt>,
    /// `[B, T]` i64.
    pub input_ids: Tensor,
    /// `[B, T]` i64, 1 on real tokens.
    pub attention_mask: Tensor,
    /// `[B, T]` i64, zeros.
    pub token_type_ids: Tensor,
    /// `[B, T, T]` u8, the per-phrase block-diagonal mask.
    pub text_self_attention_mask: Tensor,
    /// `[B, T]` i64, positions restarting in each phrase.
    pub position_ids: Tensor,
}

impl TextBatch {
    pub fn new(prompts: Vec<Prompt>, device: &Device) -> Result<Self> {
        let batch = prompts.len();
        if batch == 0 {
            return Err(TextError::Empty);
        }
        let len = prompts.iter().map(|p| p.input_ids.len()).max().unwrap_or(0);
        let mut ids = vec![PAD_ID; batch * len];
        let mut attn = vec![0i64; batch * len];
        for (b, p) in prompts.iter().enumerate() {
            ids[b * len..b * len + p.input_ids.len()].copy_from_slice(&p.input_ids);
            attn[b * len..b * len + p.input_ids.len()].fill(1);
        }
        let (mask, pos) = masks_and_position_ids(&ids, batch, len);
        let ids_i64: Vec<i64> = ids.iter().map(|&i| i as i64).collect();
        Ok(Self {
            input_ids: Tensor::from_vec(ids_i64, (batch, len), device)?,
            attention_mask: Tensor::from_vec(attn, (batch, len), device)?,
            token_type_ids: Tensor::zeros((batch, len), candle_core::DType::I64, device)?,
            text_self_attention_mask: Tensor::from_vec(mask, (batch, len, len), device)?,
            position_ids: Tensor::from_vec(pos, (batch, len), device)?,
            prompts,
        })
    }
}
