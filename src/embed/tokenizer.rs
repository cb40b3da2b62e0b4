//! CLIP's tokenizer, read from the weights folder's `tokenizer.json` (Hugging Face's
//! fast-tokenizer file: byte-level BPE with `</w>` word ends, lower-cased), with the
//! DMPEL release's fixed length: `<|startoftext|>` … `<|endoftext|>`, truncated and then
//! padded with `<|endoftext|>` to 25 tokens.

use std::path::{Path, PathBuf};

use tokenizers::{PaddingParams, PaddingStrategy, Tokenizer, TruncationParams};

/// Instruction length in tokens, special tokens included (the release's `max_length`).
pub const TEXT_TOKENS: usize = 25;
pub const END_OF_TEXT: &str = "<|endoftext|>";

#[derive(Debug, thiserror::Error)]
pub enum TokenizerError {
    #[error("{0}: not a usable tokenizer file: {1}")]
    Load(PathBuf, String),
    #[error("{0}: has no `{END_OF_TEXT}` token (not a CLIP tokenizer)")]
    NotClip(PathBuf),
    #[error("cannot tokenize `{0}`: {1}")]
    Encode(String, String),
}

pub struct ClipTokenizer {
    inner: Tokenizer,
    len: usize,
}

impl ClipTokenizer {
    pub fn from_file(path: &Path, len: usize) -> Result<Self, TokenizerError> {
        let mut inner = Tokenizer::from_file(path).map_err(|e| TokenizerError::Load(path.into(), e.to_string()))?;
        let pad_id = inner.token_to_id(END_OF_TEXT).ok_or_else(|| TokenizerError::NotClip(path.into()))?;
        inner
            .with_truncation(Some(TruncationParams { max_length: len, ..Default::default() }))
            .map_err(|e| TokenizerError::Load(path.into(), e.to_string()))?;
        inner.with_padding(Some(PaddingParams {
            strategy: PaddingStrategy::Fixed(len),
            pad_id,
            pad_token: END_OF_TEXT.into(),
            ..Default::default()
        }));
        Ok(ClipTokenizer { inner, len })
    }

    /// Exactly `len` ids.
    pub fn encode(&self, text: &str) -> Result<Vec<u32>, TokenizerError> {
        let enc = self.inner.encode(text, true).map_err(|e| TokenizerError::Encode(text.into(), e.to_string()))?;
        let ids = enc.get_ids().to_vec();
        if ids.len() != self.len {
            return Err(TokenizerError::Encode(text.into(), format!("{} tokens, expected {}", ids.len(), self.len)));
        }
        Ok(ids)
    }
}
