//! `dmpel-data cache-embeddings` through the real binary, on tiny CLIP-shaped weights in
//! Hugging Face's layout written here: outputs, skips, stale caches, bad weights.
#![allow(clippy::unwrap_used)] // tests: a panic is the failure report

mod common;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use candle_core::Device;
use common::*;
use dmpel::embed::cache::{check_cache, CacheError, CacheFile, CacheStorage};
use dmpel::embed::clip::{random_weights, ClipConfig, TextConfig, VisionConfig};
use dmpel::embed::preprocess::ImageSize;
use dmpel::embed::{self, Encoder, StoreDType};
use dmpel::format::reader::PreparedFile;
use dmpel::format::writer::{PreparedWriter, WriterOptions};

fn tiny_config() -> ClipConfig {
    ClipConfig {
        vision_config: VisionConfig {
            hidden_size: 32,
            intermediate_size: 64,
            num_hidden_layers: 3,
            num_attention_heads: 4,
            patch_size: 4,
            image_size: 32,
            ..VisionConfig::default()
        },
        text_config: TextConfig {
            hidden_size: 32,
            intermediate_size: 64,
            num_hidden_layers: 2,
            num_attention_heads: 4,
            vocab_size: 600,
            max_position_embeddings: 32,
            ..TextConfig::default()
        },
        projection_dim: 16,
    }
}

/// GPT-2's byte → printable character table, as CLIP's tokenizer uses it.
fn byte_chars() -> Vec<char> {
    let mut bs: Vec<u32> = (b'!' as u32..=b'~' as u32).chain(0xA1..=0xAC).chain(0xAE..=0xFF).collect();
    let mut cs = bs.clone();
    let mut n = 0;
    for b in 0..256u32 {
        if !bs.contains(&b) {
            bs.push(b);
            cs.push(256 + n);
            n += 1;
        }
    }
    cs.into_iter().map(|c| char::from_u32(c).unwrap()).collect()
}

/// A CLIP tokenizer file with the byte alphabet only (no merges): every letter a token.
fn write_tokenizer(path: &Path) {
    let chars = byte_chars();
    let mut vocab = serde_json::Map::new();
    for (i, c) in chars.iter().enumerate() {
        vocab.insert(c.to_string(), (i as u64).into());
        vocab.insert(format!("{c}</w>"), (256 + i as u64).into());
    }
    vocab.insert("<|startoftext|>".into(), 512.into());
    vocab.insert("<|endoftext|>".into(), 513.into());
    let special = |id: u32, content: &str| {
        serde_json::json!({"id": id, "content": content, "single_word": false, "lstrip": false,
            "rstrip": false, "normalized": true, "special": true})
    };
    let pattern = r"<\|startoftext\|>|<\|endoftext\|>|'s|'t|'re|'ve|'m|'ll|'d|[\p{L}]+|[\p{N}]|[^\s\p{L}\p{N}]+";
    let t = serde_json::json!({
        "version": "1.0",
        "truncation": null,
        "padding": null,
        "added_tokens": [special(512, "<|startoftext|>"), special(513, "<|endoftext|>")],
        "normalizer": {"type": "Sequence", "normalizers": [
            {"type": "NFC"},
            {"type": "Replace", "pattern": {"Regex": r"\s+"}, "content": " "},
            {"type": "Lowercase"}]},
        "pre_tokenizer": {"type": "Sequence", "pretokenizers": [
            {"type": "Split", "pattern": {"Regex": pattern}, "behavior": "Removed", "invert": true},
            {"type": "ByteLevel", "add_prefix_space": false, "trim_offsets": true, "use_regex": false}]},
        "post_processor": {"type": "RobertaProcessing", "sep": ["<|endoftext|>", 513],
            "cls": ["<|startoftext|>", 512], "trim_offsets": false, "add_prefix_space": false},
        "decoder": {"type": "ByteLevel", "add_prefix_space": true, "trim_offsets": true, "use_regex": true},
        "model": {"type": "BPE", "dropout": null, "unk_token": "<|endoftext|>",
            "continuing_subword_prefix": "", "end_of_word_suffix": "</w>", "fuse_unk": false,
            "byte_fallback": false, "vocab": vocab, "merges": []}
    });
    std::fs::write(path, serde_json::to_string(&t).unwrap()).unwrap();
}

/// A Hugging Face-layout CLIP folder with random tiny weights (seeded).
fn write_weights(dir: &Path, cfg: &ClipConfig, seed: u64) -> PathBuf {
    std::fs::create_dir_all(dir).unwrap();
    let w = random_weights(cfg, seed, &Device::Cpu).unwrap();
    candle_core::safetensors::save(&w, dir.join("model.safetensors")).unwrap();
    std::fs::write(dir.join("config.json"), serde_json::to_string(cfg).unwrap()).unwrap();
    write_tokenizer(&dir.join("tokenizer.json"));
    dir.to_path_buf()
}

/// A converted fixture: 2 episodes (5 and 6 steps), two 16×16 cameras.
fn prepared(dir: &Path) -> PathBuf {
    let src = dir.join(format!("{}_demo.hdf5", task_name()));
    libero_fixture(2, 5, 16).write(&src);
    let out = dir.join("prepared");
    let o = run(&["convert", src.to_str().unwrap(), "-o", out.to_str().unwrap()]);
    assert!(o.status.success(), "{}", stderr(&o));
    out.join(format!("{}_demo.mcap", task_name()))
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// `cache-embeddings` with no `--weights`, searching the HF cache at `hub`.
fn cache_without_weights(prepared: &Path, hub: &Path) -> std::process::Output {
    std::process::Command::new(bin())
        .args(["cache-embeddings", s(prepared)])
        .env("HF_HUB_CACHE", hub)
        .env("HDF5_USE_FILE_LOCKING", "FALSE")
        .output()
        .unwrap()
}

fn cache_path(prepared: &Path) -> PathBuf {
    prepared.with_file_name(format!("{}_demo.clip.mcap", task_name()))
}

#[test]
fn caches_every_frame_with_metadata_and_skips_valid_caches() {
    let tmp = tempfile::tempdir().unwrap();
    let weights = write_weights(&tmp.path().join("clip"), &tiny_config(), 1);
    let p = prepared(tmp.path());
    let o = run(&["cache-embeddings", s(&p), "--weights", s(&weights), "--tap-block", "1", "--batch", "4"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stdout(&o).starts_with("wrote "), "{}", stdout(&o));
    let cache = cache_path(&p);
    let f = CacheFile::open(&cache).unwrap();
    let src = PreparedFile::open(&p).unwrap();
    assert_eq!(f.episodes(), src.episodes());
    assert_eq!(
        f.topics(),
        [
            "/embed/instruction",
            "/embed/obs/agentview_rgb",
            "/embed/obs/eye_in_hand_rgb",
            "/tap/obs/agentview_rgb",
            "/tap/obs/eye_in_hand_rgb"
        ]
    );
    for (ep, info) in src.episodes().iter().enumerate() {
        let (shape, v) = f.read(ep, "/embed/obs/agentview_rgb").unwrap();
        assert_eq!(shape, vec![info.num_steps, 32]);
        assert!(v.iter().all(|x| x.is_finite()));
        // 16×16 frames natively: 4×4 patches + class token
        let (shape, _) = f.read(ep, "/tap/obs/eye_in_hand_rgb").unwrap();
        assert_eq!(shape, vec![info.num_steps, 17, 32]);
        let (shape, _) = f.read(ep, "/embed/instruction").unwrap();
        assert_eq!(shape, vec![1, 16]);
    }
    let r = f.record();
    for (k, v) in [
        ("image_flip", "vertical"),
        ("image_size", "native"),
        ("image_input", "16x16"),
        ("dtype", "f16"),
        ("tap_block", "1"),
        ("encoder", "clip"),
        ("encoder_source", "hf_clip"),
    ] {
        assert_eq!(r.get(k).map(String::as_str), Some(v), "{k}");
    }
    assert_eq!(f.storage().unwrap(), CacheStorage { dtype: StoreDType::F16, tap_block: Some(1) });
    assert_eq!(r["source_sha256"], dmpel::hash::sha256_file(&p).unwrap());
    assert_eq!(r["weights_sha256"], dmpel::hash::sha256_file(&weights.join("model.safetensors")).unwrap());
    let tokens: Vec<u32> = serde_json::from_str(&r["instruction_tokens"]).unwrap();
    assert_eq!((tokens.len(), tokens[0], tokens[24]), (25, 512, 513));
    // different frames give different embeddings
    let (_, v) = f.read(0, "/embed/obs/agentview_rgb").unwrap();
    assert_ne!(v[..32], v[32..64]);

    // rerun: up to date, file untouched
    let before = std::fs::read(&cache).unwrap();
    let o = run(&["cache-embeddings", s(&p), "--weights", s(&weights), "--tap-block", "1"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stdout(&o).starts_with("up to date"), "{}", stdout(&o));
    assert_eq!(std::fs::read(&cache).unwrap(), before);
    // the folder holds no temporary leftovers
    assert_eq!(entries(cache.parent().unwrap()).len(), 2);
    // validate and inspect on the folder ignore the sidecar
    let o = run(&["validate", s(cache.parent().unwrap())]);
    assert!(o.status.success(), "{}", stderr(&o));
}

#[test]
fn f16_matches_f32_and_batches_do_not_change_results() {
    let tmp = tempfile::tempdir().unwrap();
    let weights = write_weights(&tmp.path().join("clip"), &tiny_config(), 2);
    let p = prepared(tmp.path());
    let a = tmp.path().join("a");
    let b = tmp.path().join("b");
    let o = run(&["cache-embeddings", s(&p), "--weights", s(&weights), "--cache-dir", s(&a), "--batch", "1"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let o = run(&[
        "cache-embeddings",
        s(&p),
        "--weights",
        s(&weights),
        "--cache-dir",
        s(&b),
        "--dtype",
        "f32",
        "--batch",
        "64",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let name = format!("{}_demo.clip.mcap", task_name());
    let fa = CacheFile::open(a.join(&name)).unwrap();
    let fb = CacheFile::open(b.join(&name)).unwrap();
    for topic in ["/embed/obs/agentview_rgb", "/embed/instruction"] {
        let (sa, va) = fa.read(1, topic).unwrap();
        let (sb, vb) = fb.read(1, topic).unwrap();
        assert_eq!(sa, sb);
        for (x, y) in va.iter().zip(&vb) {
            assert!((x - y).abs() <= 2e-3 * y.abs().max(1.0), "{topic}: {x} vs {y}");
        }
    }
}

#[test]
fn stale_caches_are_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = tiny_config();
    let weights = write_weights(&tmp.path().join("clip"), &cfg, 3);
    let p = prepared(tmp.path());
    let o = run(&["cache-embeddings", s(&p), "--weights", s(&weights)]);
    assert!(o.status.success(), "{}", stderr(&o));
    let cache = cache_path(&p);
    let files = embed::locate(Some(&weights)).unwrap();
    let enc = Encoder::load(&files, &Device::Cpu).unwrap();
    let id = enc.identity(ImageSize::Native, None, StoreDType::F16);
    check_cache(&p, &cache, &id).unwrap();
    // another preprocessing, another tap, other weights: all stale
    for (what, other) in [
        ("image_size", enc.identity(ImageSize::Train, None, StoreDType::F16)),
        ("tap_block", enc.identity(ImageSize::Native, Some(0), StoreDType::F16)),
        ("weights_sha256", embed::EncoderIdentity { weights_sha256: "0".repeat(64), ..id.clone() }),
    ] {
        match check_cache(&p, &cache, &other) {
            Err(CacheError::Stale { field, .. }) => assert_eq!(field, what),
            Err(e) => panic!("{what}: {e}"),
            Ok(_) => panic!("{what}: stale cache accepted"),
        }
    }
    // the source changed (re-converted with another compression): stale
    let src = tmp.path().join(format!("{}_demo.hdf5", task_name()));
    let o = run(&["convert", s(&src), "-o", s(p.parent().unwrap()), "--overwrite", "--compression", "lz4"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let e = check_cache(&p, &cache, &id).err().expect("stale source accepted");
    assert!(e.to_string().contains("stale embedding cache: source_sha256"), "{e}");
    assert!(e.to_string().contains("hint: "), "{e}");
    // the command refuses to replace it without --overwrite, and replaces it with it
    let o = run(&["cache-embeddings", s(&p), "--weights", s(&weights)]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(stderr(&o).contains("does not match this source and encoder (source_sha256 differs)"), "{}", stderr(&o));
    assert!(stderr(&o).contains("hint: pass --overwrite"), "{}", stderr(&o));
    let o = run(&["cache-embeddings", s(&p), "--weights", s(&weights), "--overwrite"]);
    assert!(o.status.success(), "{}", stderr(&o));
    check_cache(&p, &cache, &id).unwrap();
}

#[test]
fn missing_and_wrong_weights_fail_with_a_hint() {
    let tmp = tempfile::tempdir().unwrap();
    let p = prepared(tmp.path());
    // no --weights and an empty HF cache
    let o = cache_without_weights(&p, &tmp.path().join("hub"));
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("no CLIP weights found"), "{}", stderr(&o));
    assert!(stderr(&o).contains("hint: pass --weights DIR"), "{}", stderr(&o));
    // a folder without model.safetensors
    let empty = tmp.path().join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    let o = run(&["cache-embeddings", s(&p), "--weights", s(&empty)]);
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("no model.safetensors in this folder"), "{}", stderr(&o));
    // weights of other sizes than config.json says
    let mut small = tiny_config();
    small.vision_config.hidden_size = 16;
    let wrong = write_weights(&tmp.path().join("wrong"), &small, 4);
    std::fs::write(wrong.join("config.json"), serde_json::to_string(&tiny_config()).unwrap()).unwrap();
    let o = run(&["cache-embeddings", s(&p), "--weights", s(&wrong)]);
    assert_eq!(o.status.code(), Some(1));
    let e = stderr(&o);
    assert!(e.contains("weights do not fit the encoder configuration") && e.contains("shape mismatch"), "{e}");
    assert!(e.contains("vision_model.embeddings"), "{e}");
    assert!(!cache_path(&p).exists());
    // a tensor missing
    let partial = write_weights(&tmp.path().join("partial"), &tiny_config(), 5);
    let mut w = candle_core::safetensors::load(partial.join("model.safetensors"), &Device::Cpu).unwrap();
    w.remove("text_projection.weight");
    candle_core::safetensors::save(&w, partial.join("model.safetensors")).unwrap();
    let o = run(&["cache-embeddings", s(&p), "--weights", s(&partial)]);
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("text_projection.weight"), "{}", stderr(&o));
    // a tap past the last block
    let good = write_weights(&tmp.path().join("good"), &tiny_config(), 6);
    let o = run(&["cache-embeddings", s(&p), "--weights", s(&good), "--tap-block", "3"]);
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("--tap-block 3: the image tower has blocks 0..2"), "{}", stderr(&o));
}

#[test]
fn a_file_with_zero_frames_gives_an_empty_valid_cache() {
    let tmp = tempfile::tempdir().unwrap();
    let weights = write_weights(&tmp.path().join("clip"), &tiny_config(), 7);
    let full = prepared(tmp.path());
    let keys = PreparedFile::open(&full).unwrap().keys().to_vec();
    let empty_dir = tmp.path().join("zero");
    std::fs::create_dir_all(&empty_dir).unwrap();
    let p = empty_dir.join("empty_task_demo.mcap");
    let w = PreparedWriter::new(std::fs::File::create(&p).unwrap(), keys, 20.0, "opengl", &WriterOptions::default())
        .unwrap();
    let info = BTreeMap::from([
        ("language_instruction".to_string(), "do nothing".to_string()),
        ("image_convention".to_string(), "opengl".to_string()),
    ]);
    w.finish(info, Vec::new()).unwrap();
    let o = run(&["cache-embeddings", s(&p), "--weights", s(&weights)]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stdout(&o).contains("(0 episodes, 0 frames"), "{}", stdout(&o));
    let cache = empty_dir.join("empty_task_demo.clip.mcap");
    let files = embed::locate(Some(&weights)).unwrap();
    let enc = Encoder::load(&files, &Device::Cpu).unwrap();
    let f = check_cache(&p, &cache, &enc.identity(ImageSize::Native, None, StoreDType::F16)).unwrap();
    assert!(f.episodes().is_empty());
}

#[test]
fn a_policy_checkpoint_gives_the_same_embeddings_as_its_clip_weights() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = tiny_config();
    let hf = write_weights(&tmp.path().join("clip"), &cfg, 8);
    let ckpt = tmp.path().join("policy");
    std::fs::create_dir_all(&ckpt).unwrap();
    let w = candle_core::safetensors::load(hf.join("model.safetensors"), &Device::Cpu).unwrap();
    let prefixed: std::collections::HashMap<String, candle_core::Tensor> =
        w.into_iter().map(|(k, v)| (format!("encoders.clip.{k}"), v)).collect();
    candle_core::safetensors::save(&prefixed, ckpt.join("model.safetensors")).unwrap();
    let config = serde_json::json!({"format": "dmpel.policy", "clip": cfg});
    std::fs::write(ckpt.join("config.json"), config.to_string()).unwrap();
    std::fs::copy(hf.join("tokenizer.json"), ckpt.join("tokenizer.json")).unwrap();
    let p = prepared(tmp.path());
    let (a, b) = (tmp.path().join("a"), tmp.path().join("b"));
    for (weights, out) in [(&hf, &a), (&ckpt, &b)] {
        let o =
            run(&["cache-embeddings", s(&p), "--weights", s(weights), "--cache-dir", s(out), "--image-size", "224"]);
        assert!(o.status.success(), "{}", stderr(&o));
    }
    let name = format!("{}_demo.clip.mcap", task_name());
    let (fa, fb) = (CacheFile::open(a.join(&name)).unwrap(), CacheFile::open(b.join(&name)).unwrap());
    assert_eq!(fb.record()["encoder_source"], "dmpel_policy");
    assert_eq!(fb.record()["image_input"], "32x32");
    assert_eq!(fa.read(0, "/embed/obs/agentview_rgb").unwrap(), fb.read(0, "/embed/obs/agentview_rgb").unwrap());
    assert_eq!(fa.read(0, "/embed/instruction").unwrap(), fb.read(0, "/embed/instruction").unwrap());
}

#[test]
fn weights_are_found_in_the_hugging_face_cache() {
    let tmp = tempfile::tempdir().unwrap();
    let repo = tmp.path().join("hub").join("models--openai--clip-vit-base-patch16");
    write_weights(&repo.join("snapshots").join("0123abcd"), &tiny_config(), 9);
    std::fs::create_dir_all(repo.join("refs")).unwrap();
    std::fs::write(repo.join("refs").join("main"), "0123abcd").unwrap();
    let p = prepared(tmp.path());
    let o = cache_without_weights(&p, &tmp.path().join("hub"));
    assert!(o.status.success(), "{}", stderr(&o));
    let f = CacheFile::open(cache_path(&p)).unwrap();
    let w = repo.join("snapshots").join("0123abcd").join("model.safetensors");
    assert_eq!(f.record()["weights_sha256"], dmpel::hash::sha256_file(&w).unwrap());
}

/// A LeRobot dataset (v3.0, AV1) converted with the LIBERO mapping caches like a LIBERO
/// file: same topics, one embedding per frame, no flip (LeRobot frames are top-row-first).
#[test]
fn lerobot_outputs_cache_unchanged() {
    let tmp = tempfile::tempdir().unwrap();
    let weights = write_weights(&tmp.path().join("clip"), &tiny_config(), 1);
    let ds = tmp.path().join("ds");
    let o = std::process::Command::new(Path::new(env!("CARGO_MANIFEST_DIR")).join("tools/.venv-test/bin/python"))
        .arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("tools/py/lerobot_fixture.py"))
        .arg(&ds)
        .args(["--version", "v3.0", "--codec", "av1", "--episodes", "2", "--steps", "4", "--size", "64"])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let out = tmp.path().join("prepared");
    let o = run(&["convert", s(&ds), "-o", s(&out), "--preset", "libero"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let p = out.join("put_the_black_bowl_on_the_plate.mcap");
    let o = run(&["cache-embeddings", s(&p), "--weights", s(&weights)]);
    assert!(o.status.success(), "{}", stderr(&o));
    let f = CacheFile::open(p.with_file_name("put_the_black_bowl_on_the_plate.clip.mcap")).unwrap();
    assert_eq!(f.topics(), ["/embed/instruction", "/embed/obs/agentview_rgb", "/embed/obs/eye_in_hand_rgb"]);
    let src = PreparedFile::open(&p).unwrap();
    for (ep, info) in src.episodes().iter().enumerate() {
        let (shape, v) = f.read(ep, "/embed/obs/eye_in_hand_rgb").unwrap();
        assert_eq!(shape, vec![info.num_steps, 32]);
        assert!(v.iter().all(|x| x.is_finite()));
    }
    assert_eq!(f.record()["image_flip"], "none");
    assert_eq!(f.record()["instruction"], "put the black bowl on the plate");
}

/// `--list` names each cache without loading an encoder (no weights needed), and
/// `--only FILE` caches that one file, the same bytes as caching them all.
#[test]
fn list_and_only_shard_a_run_into_identical_caches() {
    let tmp = tempfile::tempdir().unwrap();
    let weights = write_weights(&tmp.path().join("clip"), &tiny_config(), 1);
    let p = prepared(tmp.path());
    let other = p.with_file_name("other_demo.mcap");
    std::fs::copy(&p, &other).unwrap();
    let dir = p.parent().unwrap();
    let (whole, shards) = (tmp.path().join("whole"), tmp.path().join("shards"));
    let l = run(&["cache-embeddings", s(dir), "--cache-dir", s(&shards), "--list", "--weights", "/nonexistent"]);
    assert!(l.status.success(), "{}", stderr(&l));
    assert!(!shards.exists(), "--list wrote nothing");
    let listed: Vec<serde_json::Value> = stdout(&l).lines().map(|x| serde_json::from_str(x).unwrap()).collect();
    let want: Vec<(PathBuf, PathBuf)> = [&other, &p]
        .iter()
        .map(|f| {
            let name = f.file_name().unwrap().to_str().unwrap().replace(".mcap", ".clip.mcap");
            (f.to_path_buf(), shards.join(name))
        })
        .collect();
    let got: Vec<(PathBuf, PathBuf)> =
        listed.iter().map(|v| (v["input"].as_str().unwrap().into(), v["output"].as_str().unwrap().into())).collect();
    assert_eq!(got, want);
    let o = run(&["cache-embeddings", s(dir), "--cache-dir", s(&whole), "--weights", s(&weights)]);
    assert!(o.status.success(), "{}", stderr(&o));
    for (input, cache) in &want {
        let o =
            run(&["cache-embeddings", s(dir), "--cache-dir", s(&shards), "--weights", s(&weights), "--only", s(input)]);
        assert!(o.status.success(), "{}", stderr(&o));
        assert_eq!(stdout(&o).lines().count(), 1, "one file, no total: {}", stdout(&o));
        let name = cache.file_name().unwrap();
        assert!(std::fs::read(cache).unwrap() == std::fs::read(whole.join(name)).unwrap(), "{}", cache.display());
    }
    assert_eq!(entries(&shards).len(), 2, "{:?}", entries(&shards));
    let o = run(&["cache-embeddings", s(dir), "--list", "--only", s(&tmp.path().join("x.mcap"))]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("x.mcap: not among the inputs"), "{}", stderr(&o));
}
