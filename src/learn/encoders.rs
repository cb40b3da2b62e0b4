//! The CLIP encoders as the policy uses them on raw inputs: in pretraining (trained,
//! differentiable) and in the simulator (frozen, with exactly the embedding cache's
//! preprocessing). A word-level CLIP-layout tokenizer for encoders trained from scratch.

use std::path::Path;

use candle_core::{Device, Tensor};
use rayon::prelude::*;

use crate::embed::clip::{ClipText, ClipVision};
use crate::embed::preprocess::{Flip, ImageSize, Preprocess};
use crate::embed::tokenizer::{ClipTokenizer, END_OF_TEXT, TEXT_TOKENS};

/// Both towers, the tokenizer and the preprocessing of every camera.
pub struct Encoders {
    pub vision: ClipVision,
    pub text: ClipText,
    pub tokenizer: ClipTokenizer,
    pub pre: Preprocess,
}

impl Encoders {
    pub fn new(
        vision: ClipVision,
        text: ClipText,
        tokenizer: ClipTokenizer,
        frame: (usize, usize),
        convention: &str,
        image_size: ImageSize,
    ) -> anyhow::Result<Self> {
        let flip = Flip::for_convention(convention)
            .ok_or_else(|| anyhow::anyhow!("image_convention `{convention}` is neither opengl nor opencv"))?;
        let vc = vision.config().clone();
        let pre = Preprocess::new(image_size, flip, frame, vc.image_size, vc.patch_size).map_err(anyhow::Error::msg)?;
        Ok(Encoders { vision, text, tokenizer, pre })
    }

    /// Frames (N, H, W, 3) rgb8 → pooled image embeddings (N, hidden), preprocessing in parallel.
    pub fn embed_frames(&self, frames: &[u8], device: &Device) -> anyhow::Result<Tensor> {
        let (h, w) = self.pre.frame;
        let px = h * w * 3;
        let n = frames.len() / px;
        let s = self.pre.side;
        let per: Vec<Vec<f32>> = frames
            .par_chunks(px)
            .map(|f| {
                let mut out = Vec::with_capacity(3 * s * s);
                self.pre.frame_into(f, &mut out);
                out
            })
            .collect();
        let flat: Vec<f32> = per.into_iter().flatten().collect();
        let pixels = Tensor::from_vec(flat, (n, 3, s, s), device)?;
        Ok(self.vision.forward(&pixels, None)?.pooled)
    }

    /// Instructions → projected text embeddings (B, projection_dim).
    pub fn embed_texts(&self, texts: &[&str]) -> anyhow::Result<Tensor> {
        let ids = texts.iter().map(|t| self.tokenizer.encode(t)).collect::<Result<Vec<_>, _>>()?;
        Ok(self.text.forward(&ids)?)
    }

    pub fn set_differentiable(&mut self, on: bool) {
        self.vision.set_differentiable(on);
        self.text.set_differentiable(on);
    }
}

/// A CLIP-layout `tokenizer.json` for a text tower trained from scratch: one token per
/// lower-cased word of `texts` (sorted, so the same texts give the same file), `<|unk|>`
/// for unseen words, then `<|startoftext|>` and `<|endoftext|>` LAST, so that the
/// text tower's "largest id" end-of-text pooling finds it. Returns the vocabulary size.
pub fn write_word_tokenizer(texts: &[String], path: &Path) -> anyhow::Result<usize> {
    let mut words: Vec<String> = texts
        .iter()
        .flat_map(|t| t.to_lowercase().split_whitespace().map(str::to_string).collect::<Vec<_>>())
        .collect();
    words.sort();
    words.dedup();
    let mut vocab = serde_json::Map::new();
    vocab.insert("<|unk|>".into(), 0.into());
    for (i, w) in words.iter().enumerate() {
        vocab.insert(w.clone(), (i + 1).into());
    }
    let sot = words.len() + 1;
    let eot = words.len() + 2;
    vocab.insert("<|startoftext|>".into(), sot.into());
    vocab.insert(END_OF_TEXT.into(), eot.into());
    let special = |id: usize, content: &str| {
        serde_json::json!({"id": id, "content": content, "single_word": false, "lstrip": false, "rstrip": false,
                           "normalized": false, "special": true})
    };
    let json = serde_json::json!({
        "version": "1.0",
        "truncation": null,
        "padding": null,
        "added_tokens": [special(sot, "<|startoftext|>"), special(eot, END_OF_TEXT)],
        "normalizer": {"type": "Lowercase"},
        "pre_tokenizer": {"type": "Whitespace"},
        "post_processor": {
            "type": "TemplateProcessing",
            "single": [{"SpecialToken": {"id": "<|startoftext|>", "type_id": 0}}, {"Sequence": {"id": "A", "type_id": 0}},
                       {"SpecialToken": {"id": END_OF_TEXT, "type_id": 0}}],
            "pair": [{"Sequence": {"id": "A", "type_id": 0}}, {"Sequence": {"id": "B", "type_id": 1}}],
            "special_tokens": {
                "<|startoftext|>": {"id": "<|startoftext|>", "ids": [sot], "tokens": ["<|startoftext|>"]},
                END_OF_TEXT: {"id": END_OF_TEXT, "ids": [eot], "tokens": [END_OF_TEXT]}
            }
        },
        "decoder": null,
        "model": {"type": "WordLevel", "vocab": vocab, "unk_token": "<|unk|>"}
    });
    let tmp = path.with_extension("json.tmp");
    std::fs::write(&tmp, serde_json::to_string_pretty(&json)?)?;
    std::fs::rename(&tmp, path)?;
    // it must load as a CLIP tokenizer of our fixed length
    ClipTokenizer::from_file(path, TEXT_TOKENS)?;
    Ok(eot + 1)
}
