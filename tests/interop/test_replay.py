"""The coefficient-replay buffer file (`datasets/FORMAT.md`, "Coefficient-replay buffer")
read by independent readers: rosbags (AnyReader, and a typestore built from the schema
text with get_types_from_msg) and mcap + mcap-ros2-support.

The file is written by `examples/replay_buffer.rs`, which prints the float32 values it
pushed; every decoded field must equal them rounded to float16 by numpy."""

import json
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest
from conftest import dmpel_data
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

SCHEMA = "dmpel_msgs/msg/CoefficientSample"
TOPIC = "/replay/sample"
FIELDS = ("task", "groups", "experts", "router_input_f16", "counts", "index", "value_f16")


def example_binary():
    """$DMPEL_REPLAY_EXAMPLE, else the example next to the dmpel-data under test."""
    if os.environ.get("DMPEL_REPLAY_EXAMPLE"):
        return os.environ["DMPEL_REPLAY_EXAMPLE"]
    exe = Path(dmpel_data()).parent / "examples" / "replay_buffer"
    if not exe.exists():
        pytest.fail(f"{exe} is not built; hint: run `cargo build --examples` (cargo test builds it too)")
    return str(exe)


@pytest.fixture(scope="module")
def replay(tmp_path_factory):
    path = tmp_path_factory.mktemp("replay") / "tasks.replay.mcap"
    r = subprocess.run([example_binary(), str(path)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    return path, json.loads(r.stdout)


def check_samples(decoded, want):
    """decoded: [(log_time, msg as dict of numpy arrays / ints)] in file order."""
    groups = want["groups"]
    assert len(decoded) == len(want["samples"])
    for i, ((t, m), w) in enumerate(zip(decoded, want["samples"])):
        assert t == i
        d = w["experts"]
        assert (m["task"], m["groups"]) == (w["task"], groups)
        assert list(m["experts"]) == [d] * groups
        r = np.asarray(m["router_input_f16"], dtype=np.uint16).view(np.float16)
        assert np.array_equal(r, np.asarray(w["r"], dtype=np.float32).astype(np.float16)), f"sample {i}: r"
        counts = np.asarray(m["counts"], dtype=np.int64)
        index = np.asarray(m["index"], dtype=np.int64)
        value = np.asarray(m["value_f16"], dtype=np.uint16).view(np.float16)
        assert len(counts) == groups and counts.sum() == len(index) == len(value)
        dense = np.zeros((groups, d), dtype=np.float16)
        starts = np.concatenate([[0], np.cumsum(counts)])
        for g in range(groups):
            ix = index[starts[g] : starts[g + 1]]
            assert np.all(np.diff(ix) > 0), f"sample {i} group {g}: indices not ascending"
            dense[g, ix] = value[starts[g] : starts[g + 1]]
        c = np.asarray(w["c"], dtype=np.float32).reshape(groups, d)
        assert np.array_equal(dense, c.astype(np.float16)), f"sample {i}: c"
        # top-k routing: exactly k non-zeros per group
        assert list(counts) == [want["top_k"]] * groups


def test_rosbags_anyreader(replay):
    path, want = replay
    with AnyReader([path]) as r:
        assert [(c.topic, c.msgtype) for c in r.connections] == [(TOPIC, SCHEMA)]
        decoded = []
        for c, t, raw in r.messages():
            m = r.deserialize(raw, c.msgtype)
            decoded.append((t, {k: getattr(m, k) for k in FIELDS}))
    check_samples(decoded, want)


def test_rosbags_typestore_from_schema_text(replay):
    path, want = replay
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        (schema,) = summary.schemas.values()
        assert (schema.name, schema.encoding) == (SCHEMA, "ros2msg")
        store = get_typestore(Stores.EMPTY)
        store.register(get_types_from_msg(schema.data.decode(), SCHEMA))
        decoded = []
        for _, channel, message in reader.iter_messages():
            assert channel.message_encoding == "cdr"
            m = store.deserialize_cdr(message.data, SCHEMA)
            decoded.append((message.log_time, {k: getattr(m, k) for k in FIELDS}))
    check_samples(decoded, want)


def test_mcap_ros2_support_and_metadata(replay):
    path, want = replay
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        assert reader.get_header().profile == "ros2"
        decoded = [
            (message.log_time, {k: getattr(m, k) for k in FIELDS})
            for _, _, message, m in reader.iter_decoded_messages(log_time_order=True)
        ]
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        chunks = {c.compression for c in reader.get_summary().chunk_indexes}
    check_samples(decoded, want)
    info = meta["dmpel"]
    assert (info["format"], info["format_version"]) == ("dmpel.replay", "1")
    assert (int(info["groups"]), int(info["input_dim"])) == (want["groups"], want["input_dim"])
    assert int(info["num_samples"]) == len(want["samples"])
    tasks = {}
    for s in want["samples"]:
        tasks[str(s["task"])] = tasks.get(str(s["task"]), 0) + 1
    assert json.loads(info["task_counts"]) == tasks
    assert chunks == {"zstd"}
