"""`dmpel-data cache-embeddings` against an independent numpy reference.

Everything the Rust side reads is written here with numpy and the standard library:
tiny CLIP-shaped weights in Hugging Face's layout (safetensors written by hand: 8-byte
header length, JSON header, raw little-endian data), a CLIP tokenizer file (byte-level
BPE, merges learned here), and config.json. The reference forward (preprocessing,
ViT with resampled position embeddings, causal text transformer, EOS pooling), the
reference tokenizer (CLIP's BPE algorithm) and the cache reader (mcap +
mcap-ros2-support) are all written from the definitions, not from the Rust code.
"""

import json
import re
import struct
import unicodedata

import h5py
import numpy as np
import pytest
from conftest import run
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

VISION = dict(hidden_size=32, intermediate_size=48, num_hidden_layers=3, num_attention_heads=4, patch_size=4, image_size=32)
TEXT = dict(hidden_size=32, intermediate_size=48, num_hidden_layers=2, num_attention_heads=4, max_position_embeddings=30)
PROJ = 24
MEAN = np.array([0.48145466, 0.4578275, 0.40821073])
STD = np.array([0.26862954, 0.26130258, 0.27577711])
INSTRUCTIONS = [
    "pick up the alphabet soup and place it in the basket",
    "Open the TOP drawer   of the cabinet, then put the bowl on it!",
    "turn on the stove and put the moka pot on it 2 times 10 times 300 times over and over again until done",
]
PAT = r"<\|startoftext\|>|<\|endoftext\|>|'s|'t|'re|'ve|'m|'ll|'d|[^\W\d_]+|\d|(?:[^\s\w]|_)+"


# ---------------------------------------------------------------- tokenizer


def bytes_to_unicode():
    bs = list(range(ord("!"), ord("~") + 1)) + list(range(0xA1, 0xAD)) + list(range(0xAE, 0x100))
    cs = bs[:]
    n = 0
    for b in range(256):
        if b not in bs:
            bs.append(b)
            cs.append(256 + n)
            n += 1
    return dict(zip(bs, map(chr, cs)))


BYTES = bytes_to_unicode()


def normalize(text):
    return re.sub(r"\s+", " ", unicodedata.normalize("NFC", text)).lower()


def words(text):
    return ["".join(BYTES[b] for b in w.encode("utf-8")) for w in re.findall(PAT, normalize(text))]


def learn_merges(texts, n):
    """Plain BPE training on the words of `texts` (ties: the smallest pair)."""
    vocab = {}
    for t in texts:
        for w in words(t):
            sym = tuple(w[:-1]) + (w[-1] + "</w>",)
            vocab[sym] = vocab.get(sym, 0) + 1
    merges = []
    for _ in range(n):
        pairs = {}
        for sym, f in vocab.items():
            for p in zip(sym, sym[1:]):
                pairs[p] = pairs.get(p, 0) + f
        if not pairs:
            break
        best = min(pairs, key=lambda p: (-pairs[p], p))
        merges.append(best)
        vocab = {tuple(merge_pair(sym, best)): f for sym, f in vocab.items()}
    return merges


def merge_pair(sym, pair):
    """Symbols with every adjacent occurrence of `pair` merged, left to right."""
    out, i = [], 0
    while i < len(sym):
        if i + 1 < len(sym) and (sym[i], sym[i + 1]) == pair:
            out.append(sym[i] + sym[i + 1])
            i += 2
        else:
            out.append(sym[i])
            i += 1
    return out


def bpe(word, ranks):
    """CLIP's `SimpleTokenizer.bpe`."""
    sym = list(word[:-1]) + [word[-1] + "</w>"]
    while len(sym) > 1:
        pairs = {(a, b) for a, b in zip(sym, sym[1:])}
        best = min(pairs, key=lambda p: ranks.get(p, float("inf")))
        if best not in ranks:
            break
        sym = merge_pair(sym, best)
    return sym


def reference_tokens(text, encoder, ranks, length=25):
    ids = [encoder[t] for w in words(text) for t in bpe(w, ranks)]
    ids = [encoder["<|startoftext|>"]] + ids[: length - 2] + [encoder["<|endoftext|>"]]
    return ids + [encoder["<|endoftext|>"]] * (length - len(ids))


def clip_vocab(merges):
    base = list(BYTES.values())
    vocab = base + [c + "</w>" for c in base] + ["".join(m) for m in merges] + ["<|startoftext|>", "<|endoftext|>"]
    return {t: i for i, t in enumerate(vocab)}


def tokenizer_json(encoder, merges):
    special = lambda i, c: {"id": i, "content": c, "single_word": False, "lstrip": False, "rstrip": False, "normalized": True, "special": True}
    sot, eot = encoder["<|startoftext|>"], encoder["<|endoftext|>"]
    split = r"<\|startoftext\|>|<\|endoftext\|>|'s|'t|'re|'ve|'m|'ll|'d|[\p{L}]+|[\p{N}]|[^\s\p{L}\p{N}]+"
    return {
        "version": "1.0",
        "truncation": None,
        "padding": None,
        "added_tokens": [special(sot, "<|startoftext|>"), special(eot, "<|endoftext|>")],
        "normalizer": {"type": "Sequence", "normalizers": [{"type": "NFC"}, {"type": "Replace", "pattern": {"Regex": r"\s+"}, "content": " "}, {"type": "Lowercase"}]},
        "pre_tokenizer": {
            "type": "Sequence",
            "pretokenizers": [
                {"type": "Split", "pattern": {"Regex": split}, "behavior": "Removed", "invert": True},
                {"type": "ByteLevel", "add_prefix_space": False, "trim_offsets": True, "use_regex": False},
            ],
        },
        "post_processor": {"type": "RobertaProcessing", "sep": ["<|endoftext|>", eot], "cls": ["<|startoftext|>", sot], "trim_offsets": False, "add_prefix_space": False},
        "decoder": {"type": "ByteLevel", "add_prefix_space": True, "trim_offsets": True, "use_regex": True},
        "model": {
            "type": "BPE",
            "dropout": None,
            "unk_token": "<|endoftext|>",
            "continuing_subword_prefix": "",
            "end_of_word_suffix": "</w>",
            "fuse_unk": False,
            "byte_fallback": False,
            "vocab": encoder,
            "merges": [" ".join(m) for m in merges],
        },
    }


# ---------------------------------------------------------------- weights


def save_safetensors(path, tensors):
    header, blobs, off = {}, [], 0
    for name in sorted(tensors):
        b = np.ascontiguousarray(tensors[name], dtype="<f4").tobytes()
        header[name] = {"dtype": "F32", "shape": list(tensors[name].shape), "data_offsets": [off, off + len(b)]}
        blobs.append(b)
        off += len(b)
    h = json.dumps(header).encode()
    h += b" " * (-len(h) % 8)
    with open(path, "wb") as f:
        f.write(struct.pack("<Q", len(h)) + h + b"".join(blobs))


def clip_weights(rng, vocab_size):
    w = {}
    g = rng.normal

    def block(prefix, d, inter):
        for p in ("q_proj", "k_proj", "v_proj", "out_proj"):
            w[f"{prefix}.self_attn.{p}.weight"] = g(0, 0.1, (d, d))
            w[f"{prefix}.self_attn.{p}.bias"] = g(0, 0.1, d)
        for ln in ("layer_norm1", "layer_norm2"):
            w[f"{prefix}.{ln}.weight"] = 1 + g(0, 0.1, d)
            w[f"{prefix}.{ln}.bias"] = g(0, 0.1, d)
        w[f"{prefix}.mlp.fc1.weight"] = g(0, 0.1, (inter, d))
        w[f"{prefix}.mlp.fc1.bias"] = g(0, 0.1, inter)
        w[f"{prefix}.mlp.fc2.weight"] = g(0, 0.1, (d, inter))
        w[f"{prefix}.mlp.fc2.bias"] = g(0, 0.1, d)

    v, t = VISION, TEXT
    d, p = v["hidden_size"], v["patch_size"]
    g0 = v["image_size"] // p
    w["vision_model.embeddings.patch_embedding.weight"] = g(0, 0.1, (d, 3, p, p))
    w["vision_model.embeddings.class_embedding"] = g(0, 0.5, d)
    w["vision_model.embeddings.position_embedding.weight"] = g(0, 0.5, (g0 * g0 + 1, d))
    for ln in ("pre_layrnorm", "post_layernorm"):
        w[f"vision_model.{ln}.weight"] = 1 + g(0, 0.1, d)
        w[f"vision_model.{ln}.bias"] = g(0, 0.1, d)
    for i in range(v["num_hidden_layers"]):
        block(f"vision_model.encoder.layers.{i}", d, v["intermediate_size"])
    w["visual_projection.weight"] = g(0, 0.1, (PROJ, d))
    d = t["hidden_size"]
    w["text_model.embeddings.token_embedding.weight"] = g(0, 0.5, (vocab_size, d))
    w["text_model.embeddings.position_embedding.weight"] = g(0, 0.5, (t["max_position_embeddings"], d))
    for i in range(t["num_hidden_layers"]):
        block(f"text_model.encoder.layers.{i}", d, t["intermediate_size"])
    w["text_model.final_layer_norm.weight"] = 1 + g(0, 0.1, d)
    w["text_model.final_layer_norm.bias"] = g(0, 0.1, d)
    w["text_projection.weight"] = g(0, 0.1, (PROJ, d))
    return {k: np.asarray(a, dtype=np.float32) for k, a in w.items()}


@pytest.fixture(scope="session")
def clip_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("clip")
    merges = learn_merges(INSTRUCTIONS + ["put the cream cheese in the bowl"], 80)
    encoder = clip_vocab(merges)
    weights = clip_weights(np.random.default_rng(11), len(encoder))
    save_safetensors(d / "model.safetensors", weights)
    (d / "tokenizer.json").write_text(json.dumps(tokenizer_json(encoder, merges)))
    config = {"projection_dim": PROJ, "vision_config": VISION, "text_config": dict(TEXT, vocab_size=len(encoder)), "model_type": "clip"}
    (d / "config.json").write_text(json.dumps(config))
    ranks = {m: i for i, m in enumerate(merges)}
    return d, {k: v.astype(np.float64) for k, v in weights.items()}, encoder, ranks


# ---------------------------------------------------------------- reference forward


def layer_norm(x, w, b, eps=1e-5):
    m = x.mean(-1, keepdims=True)
    v = ((x - m) ** 2).mean(-1, keepdims=True)
    return (x - m) / np.sqrt(v + eps) * w + b


def quick_gelu(x):
    return x / (1 + np.exp(-1.702 * x))


def encoder_layers(x, w, prefix, layers, heads, causal):
    """Blocks `layers` (a range) of the encoder at `prefix`; x: (B, N, D)."""
    b, t, d = x.shape
    hd = d // heads
    mask = np.triu(np.full((t, t), -np.inf), 1) if causal else np.zeros((t, t))
    lin = lambda h, name: h @ w[f"{name}.weight"].T + w[f"{name}.bias"]
    for i in layers:
        p = f"{prefix}.{i}"
        h = layer_norm(x, w[f"{p}.layer_norm1.weight"], w[f"{p}.layer_norm1.bias"])
        q, k, v = (lin(h, f"{p}.self_attn.{n_}_proj").reshape(b, t, heads, hd).transpose(0, 2, 1, 3) for n_ in "qkv")
        s = q @ k.transpose(0, 1, 3, 2) / np.sqrt(hd) + mask
        s = np.exp(s - s.max(-1, keepdims=True))
        a = (s / s.sum(-1, keepdims=True)) @ v
        x = x + lin(a.transpose(0, 2, 1, 3).reshape(b, t, d), f"{p}.self_attn.out_proj")
        h = layer_norm(x, w[f"{p}.layer_norm2.weight"], w[f"{p}.layer_norm2.bias"])
        x = x + lin(quick_gelu(lin(h, f"{p}.mlp.fc1")), f"{p}.mlp.fc2")
    return x


def torch_bicubic_weights(n_in, n_out, a=-0.75):
    """PyTorch's upsample_bicubic2d (align_corners=False), one axis, as a matrix."""
    def cubic(x):
        x = abs(x)
        if x <= 1:
            return ((a + 2) * x - (a + 3)) * x * x + 1
        if x < 2:
            return ((a * x - 5 * a) * x + 8 * a) * x - 4 * a
        return 0.0

    m = np.zeros((n_out, n_in))
    for i in range(n_out):
        src = (i + 0.5) * n_in / n_out - 0.5
        x0 = int(np.floor(src))
        t = src - x0
        for k in range(-1, 3):
            m[i, min(max(x0 + k, 0), n_in - 1)] += cubic(t - k)
    return m


def pil_bicubic_weights(n_in, n_out):
    """PIL's ImagingResample bicubic coefficients (a = -0.5), one axis, as a matrix."""
    def cubic(x, a=-0.5):
        x = abs(x)
        if x < 1:
            return ((a + 2) * x - (a + 3)) * x * x + 1
        if x < 2:
            return ((a * x - 5 * a) * x + 8 * a) * x - 4 * a
        return 0.0

    scale = n_in / n_out
    fs = max(scale, 1.0)
    support = 2.0 * fs
    m = np.zeros((n_out, n_in))
    for i in range(n_out):
        center = (i + 0.5) * scale
        lo = max(int(np.floor(center - support + 0.5)), 0)
        hi = min(int(np.floor(center + support + 0.5)), n_in)
        ws = np.array([cubic((j - center + 0.5) / fs) for j in range(lo, hi)])
        m[i, lo:hi] = ws / ws.sum()
    return m


def preprocess(frames, image_size):
    """(N, H, W, 3) uint8 in OpenGL order → (N, 3, S, S) CLIP-normalised."""
    x = frames[:, ::-1].astype(np.float64)  # bottom row first → top row first
    if image_size == "224":
        s = VISION["image_size"]
        cols, rows = pil_bicubic_weights(x.shape[2], s), pil_bicubic_weights(x.shape[1], s)
        x = np.clip(np.floor(np.einsum("xw,nhwc->nhxc", cols, x) + 0.5), 0, 255)
        x = np.clip(np.floor(np.einsum("yh,nhxc->nyxc", rows, x) + 0.5), 0, 255)
    return ((x / 255.0 - MEAN) / STD).transpose(0, 3, 1, 2)


def vision_forward(w, pixels, tap=None):
    """pixels: (B, 3, S, S) → pooled (B, D), tokens entering block `tap`."""
    v = VISION
    b, _, s, _ = pixels.shape
    p, d = v["patch_size"], v["hidden_size"]
    g, g0 = s // p, v["image_size"] // p
    patches = pixels.reshape(b, 3, g, p, g, p).transpose(0, 2, 4, 1, 3, 5).reshape(b, g * g, 3 * p * p)
    x = patches @ w["vision_model.embeddings.patch_embedding.weight"].reshape(d, -1).T
    pos = w["vision_model.embeddings.position_embedding.weight"]
    if g != g0:
        m = torch_bicubic_weights(g0, g)
        grid = pos[1:].reshape(g0, g0, d)
        grid = np.einsum("ia,jb,abd->ijd", m, m, grid).reshape(g * g, d)
        pos = np.concatenate([pos[:1], grid])
    cls = np.broadcast_to(w["vision_model.embeddings.class_embedding"], (b, 1, d))
    x = np.concatenate([cls, x], 1) + pos
    x = layer_norm(x, w["vision_model.pre_layrnorm.weight"], w["vision_model.pre_layrnorm.bias"])
    n, heads = v["num_hidden_layers"], v["num_attention_heads"]
    tap = n if tap is None else tap
    x = encoder_layers(x, w, "vision_model.encoder.layers", range(tap), heads, False)
    tapped = x
    x = encoder_layers(x, w, "vision_model.encoder.layers", range(tap, n), heads, False)
    return layer_norm(x[:, 0], w["vision_model.post_layernorm.weight"], w["vision_model.post_layernorm.bias"]), tapped


def text_forward(w, ids):
    ids = np.asarray(ids)[None]
    x = w["text_model.embeddings.token_embedding.weight"][ids] + w["text_model.embeddings.position_embedding.weight"][: ids.shape[1]]
    x = encoder_layers(x, w, "text_model.encoder.layers", range(TEXT["num_hidden_layers"]), TEXT["num_attention_heads"], True)
    x = layer_norm(x, w["text_model.final_layer_norm.weight"], w["text_model.final_layer_norm.bias"])
    pooled = x[0, ids[0].argmax()]  # first end-of-text token (the largest id)
    return pooled @ w["text_projection.weight"].T


# ---------------------------------------------------------------- cache reading


def read_cache(path):
    """{topic: [(log_time, array)]} and the metadata records."""
    out, records = {}, {}
    with open(path, "rb") as f:
        r = make_reader(f, decoder_factories=[DecoderFactory()])
        assert r.get_header().profile == "ros2"
        for schema, channel, message, msg in r.iter_decoded_messages():
            if schema.name == "dmpel_msgs/msg/Float16Array":
                data = np.asarray(msg.data, dtype=np.uint16).view(np.float16).astype(np.float64)
            else:
                assert schema.name == "dmpel_msgs/msg/Float32Array", schema.name
                data = np.asarray(msg.data, dtype=np.float64)
            stamp = msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
            assert stamp == message.log_time == message.publish_time
            out.setdefault(channel.topic, []).append((message.log_time, data.reshape(msg.shape)))
        for m in r.iter_metadata():
            records[m.name] = dict(m.metadata)
    return out, records


def source_frames(src):
    with h5py.File(src, "r") as f:
        names = sorted(f["data"].keys(), key=lambda n: int(n.split("_")[1]))
        return {cam: [f["data"][n]["obs"][cam][()] for n in names] for cam in ("agentview_rgb", "eye_in_hand_rgb")}


def close(got, want, tol):
    err = np.abs(got - want).max()
    assert err <= tol, f"max abs error {err:.2e} > {tol:.0e}"
    return err


@pytest.mark.parametrize("image_size", ["native", "224"])
def test_embeddings_match_the_numpy_reference(converted, clip_dir, tmp_path, image_size):
    src, prepared = converted
    d, w, encoder, ranks = clip_dir
    out = tmp_path / "cache"
    run("cache-embeddings", prepared, "--weights", d, "--cache-dir", out, "--dtype", "f32", "--tap-block", "1", "--batch", "7", "--image-size", image_size)
    cache, records = read_cache(out / prepared.name.replace(".mcap", ".clip.mcap"))
    rec = records["dmpel.embeddings"]
    assert rec["image_flip"] == "vertical" and rec["image_size"] == image_size and rec["dtype"] == "f32"
    frames = source_frames(src)
    with open(prepared, "rb") as f:
        meta = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
    episodes = json.loads(meta["dmpel.episodes"]["json"])
    for cam, eps in frames.items():
        got = cache[f"/embed/obs/{cam}"]
        tap = cache[f"/tap/obs/{cam}"]
        assert len(got) == sum(len(e) for e in eps)
        i = 0
        for ep, fr in zip(episodes, eps):
            pooled, tapped = vision_forward(w, preprocess(fr, image_size), tap=1)
            times = [t for t, _ in got[i : i + len(fr)]]
            assert times == [ep["start_ns"] + round(k * 1e9 / 20) for k in range(len(fr))]
            close(np.stack([a for _, a in got[i : i + len(fr)]]), pooled, 1e-4)
            close(np.stack([a for _, a in tap[i : i + len(fr)]]), tapped, 1e-4)
            i += len(fr)
    # the instruction: once per episode, at its first step
    text = cache["/embed/instruction"]
    assert [t for t, _ in text] == [e["start_ns"] for e in episodes]
    want = text_forward(w, reference_tokens(meta["dmpel"]["language_instruction"], encoder, ranks))
    for _, a in text:
        close(a, want, 1e-4)


def test_f16_cache_decodes_with_mcap_ros2_and_matches_f32(converted, clip_dir, tmp_path):
    _, prepared = converted
    d, *_ = clip_dir
    name = prepared.name.replace(".mcap", ".clip.mcap")
    run("cache-embeddings", prepared, "--weights", d, "--cache-dir", tmp_path / "a", "--dtype", "f32")
    run("cache-embeddings", prepared, "--weights", d, "--cache-dir", tmp_path / "b")
    a, _ = read_cache(tmp_path / "a" / name)
    b, rb = read_cache(tmp_path / "b" / name)
    assert rb["dmpel.embeddings"]["dtype"] == "f16"
    for topic in a:
        x = np.stack([v for _, v in a[topic]])
        y = np.stack([v for _, v in b[topic]])
        assert np.all(np.abs(x - y) <= 1e-3 * np.maximum(np.abs(x), 1.0)), topic


def test_tokenizer_matches_the_reference_bpe(converted, clip_dir, tmp_path):
    src, _ = converted
    d, _, encoder, ranks = clip_dir
    from libero_fixture import INSTRUCTION

    for k, text in enumerate(INSTRUCTIONS + [INSTRUCTION]):
        task = tmp_path / f"task_{k}_demo.hdf5"
        task.write_bytes(src.read_bytes())
        with h5py.File(task, "r+") as f:
            info = json.loads(f["data"].attrs["problem_info"])
            info["language_instruction"] = text
            f["data"].attrs["problem_info"] = json.dumps(info)
        run("convert", task, "-o", tmp_path / "prepared")
    run("cache-embeddings", tmp_path / "prepared", "--weights", d)
    for k, text in enumerate(INSTRUCTIONS + [INSTRUCTION]):
        _, records = read_cache(tmp_path / "prepared" / f"task_{k}_demo.clip.mcap")
        rec = records["dmpel.embeddings"]
        assert rec["instruction"] == text
        want = reference_tokens(text, encoder, ranks)
        assert json.loads(rec["instruction_tokens"]) == want, text
        assert len(want) == 25
    # the long instruction was truncated; merges were used
    long_ids = reference_tokens(INSTRUCTIONS[2], encoder, ranks)
    assert long_ids[-1] == encoder["<|endoftext|>"] and long_ids[-2] != encoder["<|endoftext|>"]
    assert any(i >= 512 for i in reference_tokens(INSTRUCTIONS[0], encoder, ranks)[1:-1])
