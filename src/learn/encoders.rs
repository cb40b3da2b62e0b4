//! The CLIP encoders as the policy uses them on raw inputs: in pretraining (trained,
//! differentiable) and in the simulator (frozen, with exactly the embedding cache's
//! preprocessing). A CLIP-layout WordPiece tokenizer for encoders trained from scratch.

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

/// Printable ASCII that is not a letter, digit or space: pieces of their own.
const PUNCTUATION: &str = "!\"#$%&'()*+,-./:;<=>?@[\\]^`{|}~";

/// The words of `text` as the tokenizer's pre-tokenizer splits them (lower-cased,
/// `\w+|[^\w\s]+`), so the vocabulary holds exactly the pieces encoding looks up.
fn pre_tokenized_words(text: &str) -> anyhow::Result<Vec<String>> {
    use tokenizers::pre_tokenizers::whitespace::Whitespace;
    use tokenizers::{OffsetReferential, OffsetType, PreTokenizedString, PreTokenizer};
    let mut pts = PreTokenizedString::from(text.to_lowercase().as_str());
    Whitespace.pre_tokenize(&mut pts).map_err(|e| anyhow::anyhow!("pre-tokenizing `{text}`: {e}"))?;
    Ok(pts.get_splits(OffsetReferential::Original, OffsetType::Byte).into_iter().map(|(w, _, _)| w.into()).collect())
}

/// A CLIP-layout `tokenizer.json` for a text tower trained from scratch (WordPiece, which
/// the `tokenizers` crate reads like any other tokenizer file). The vocabulary:
/// `<|unk|>` (id 0), every lower-cased word of `texts` (sorted, so the same texts give
/// the same file), then sub-word pieces for words `texts` never had: every letter pair
/// and every single letter, digit, `_` and ASCII punctuation mark, each both as a word
/// start and as a `##` continuation; `<|startoftext|>` and `<|endoftext|>` come LAST, so
/// that the text tower's "largest id" end-of-text pooling finds the end.
///
/// Encoding is WordPiece's greedy longest match: a known word is one token, an unknown
/// one is spelled in pairs and letters (`alphabet` → `al ##ph ##ab ##et`), so two
/// instructions that differ in a word get different ids even when pretraining never saw
/// the word (the pieces' concatenation is the word). Only a word with a character
/// outside ASCII becomes `<|unk|>`, and instructions longer than the fixed 25 tokens are
/// truncated as before. Returns the vocabulary size.
pub fn write_wordpiece_tokenizer(texts: &[String], path: &Path) -> anyhow::Result<usize> {
    let mut words: Vec<String> = Vec::new();
    for t in texts {
        words.extend(pre_tokenized_words(t)?);
    }
    words.sort();
    words.dedup();
    let letters: Vec<char> = ('a'..='z').collect();
    let singles: Vec<String> =
        letters.iter().copied().chain('0'..='9').chain(['_']).chain(PUNCTUATION.chars()).map(String::from).collect();
    let pairs: Vec<String> = letters.iter().flat_map(|a| letters.iter().map(move |b| format!("{a}{b}"))).collect();
    let mut pieces: Vec<String> = Vec::new();
    pieces.extend(singles.iter().cloned());
    pieces.extend(pairs.iter().cloned());
    pieces.extend(singles.iter().map(|p| format!("##{p}")));
    pieces.extend(pairs.iter().map(|p| format!("##{p}")));
    let mut vocab = serde_json::Map::new();
    vocab.insert("<|unk|>".into(), 0.into());
    for w in words.into_iter().chain(pieces) {
        if !vocab.contains_key(&w) {
            let id = vocab.len();
            vocab.insert(w, id.into());
        }
    }
    let sot = vocab.len();
    let eot = sot + 1;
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
        "model": {"type": "WordPiece", "unk_token": "<|unk|>", "continuing_subword_prefix": "##",
                  "max_input_chars_per_word": 100, "vocab": vocab}
    });
    crate::atomic::write_atomic(path, serde_json::to_string_pretty(&json)?.as_bytes())?;
    // it must load as a CLIP tokenizer of our fixed length
    ClipTokenizer::from_file(path, TEXT_TOKENS)?;
    Ok(eot + 1)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::DType;
    use candle_nn::{VarBuilder, VarMap};

    /// The main job's LIBERO-90 pretraining instructions (tools/run-default PRE_TASKS) and more kitchen tasks.
    const PRETRAINING: [&str; 9] = [
        "put the black bowl in the top drawer of the cabinet",
        "put the black bowl on the plate",
        "put the black bowl on top of the cabinet",
        "put the black bowl at the back on the plate",
        "put the black bowl at the front on the plate",
        "put the middle black bowl on the plate",
        "open the top drawer of the cabinet",
        "turn on the stove",
        "put the frying pan on the stove",
    ];
    /// LIBERO-Object's first three tasks: none of their object words occur above.
    const LIFELONG: [&str; 3] = [
        "pick up the alphabet soup and place it in the basket",
        "pick up the cream cheese and place it in the basket",
        "pick up the salad dressing and place it in the basket",
    ];

    fn tokenizer() -> (tempfile::TempDir, ClipTokenizer, usize) {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("tokenizer.json");
        let texts: Vec<String> = PRETRAINING.iter().map(|s| s.to_string()).collect();
        let vocab = write_wordpiece_tokenizer(&texts, &path).expect("write tokenizer");
        (dir, ClipTokenizer::from_file(&path, TEXT_TOKENS).expect("load"), vocab)
    }

    #[test]
    fn unseen_instructions_keep_distinct_ids_and_embeddings() {
        let (_dir, tok, vocab) = tokenizer();
        let (sot, eot) = (vocab as u32 - 2, vocab as u32 - 1);
        // known words: one token each, between start and end of text, padded with end of text
        let known = tok.encode("Put the black bowl on the plate").expect("encode");
        assert_eq!(known[0], sot);
        assert_eq!(known[8], eot, "{known:?}");
        assert!(known[1..8].iter().all(|&t| t != 0 && t < sot), "{known:?}");
        assert!(known[9..].iter().all(|&t| t == eot));
        let ids: Vec<Vec<u32>> = LIFELONG.iter().map(|t| tok.encode(t).expect("encode")).collect();
        for (t, row) in LIFELONG.iter().zip(&ids) {
            assert_eq!(row.len(), TEXT_TOKENS);
            assert!(!row.contains(&0), "`{t}` has unknown tokens: {row:?}");
            assert_eq!(row[0], sot);
            // the whole instruction fits: it ends with end of text, which is the largest id
            let end = row.iter().position(|&x| x == eot).expect("end of text");
            assert!(row[1..end].iter().all(|&x| x < sot), "{row:?}");
            assert_eq!(row.iter().copied().max(), Some(eot));
        }
        assert!(ids[0] != ids[1] && ids[0] != ids[2] && ids[1] != ids[2], "{ids:?}");
        // a fresh text tower (seeded init, as pretraining starts) tells them apart
        let mut clip = crate::learn::policy::PolicyConfig::cpu(vec![]).clip;
        clip.text_config.vocab_size = vocab;
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
        let text = ClipText::new(&clip, vb.pp("encoders").pp("clip")).expect("text tower");
        crate::learn::policy::init_vars(&vm, 7).expect("init");
        let emb: Vec<Vec<f32>> = text.forward(&ids).and_then(|e| e.to_vec2()).expect("forward");
        let scale = emb[0].iter().map(|x| x.abs()).fold(0f32, f32::max);
        for (i, j) in [(0, 1), (0, 2), (1, 2)] {
            let d = emb[i].iter().zip(&emb[j]).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
            assert!(d > 1e-3 * scale, "`{}` and `{}` embed alike (max difference {d})", LIFELONG[i], LIFELONG[j]);
        }
    }

    #[test]
    fn unknown_words_are_spelled_in_pieces() {
        let (_dir, tok, vocab) = tokenizer();
        let eot = vocab as u32 - 1;
        let len = |t: &str| tok.encode(t).expect("encode").iter().position(|&x| x == eot).expect("end") - 1;
        assert_eq!(len("bowl"), 1);
        assert_eq!(len("alphabet"), 4); // al ##ph ##ab ##et
        assert_eq!(len("basket,"), 4); // ba ##sk ##et ,
        assert_ne!(tok.encode("ketchup").expect("a"), tok.encode("ketchpu").expect("b"));
        // the same texts give the same file
        let (_d2, tok2, vocab2) = tokenizer();
        assert_eq!(vocab, vocab2);
        assert_eq!(tok.encode(LIFELONG[0]).expect("a"), tok2.encode(LIFELONG[0]).expect("b"));
    }
}
