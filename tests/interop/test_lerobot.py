"""LeRobot conversions read by independent readers: rosbags and mcap-ros2-support see
every vector exactly as the source parquet holds it (read here with pyarrow) and every
camera frame close to the source frames (AV1 at LeRobot's crf 30, so within codec
tolerance: mean absolute error under 10 of 255 per frame)."""

import json

import numpy as np
import pyarrow.parquet as pq
import pytest
from conftest import run
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rosbags.highlevel import AnyReader


@pytest.fixture(scope="module")
def lerobot_converted(tmp_path_factory):
    from lerobot_fixture import write_fixture

    d = tmp_path_factory.mktemp("lerobot")
    ds = d / "ds"
    truth = write_fixture(ds, version="v3.0", codec="av1", episodes=3, steps=8, size=64, per_file=2)
    out = d / "prepared"
    run("convert", ds, "-o", out)
    task = truth["tasks"][0]
    name = "".join(c if c.isalnum() else "_" for c in task.lower()).strip("_")
    while "__" in name:
        name = name.replace("__", "_")
    return ds, truth, out / f"{name}.mcap", task


def source_rows(ds, truth, task):
    """{episode_index: {column: (n, w) array}} of the task's episodes, from the parquet."""
    rows = {}
    for f in sorted(ds.glob("data/**/*.parquet")):
        t = pq.read_table(f).to_pydict()
        for i, e in enumerate(t["episode_index"]):
            if truth["episodes"][e]["task"] != task:
                continue
            r = rows.setdefault(e, {"observation.state": [], "action": []})
            for k in r:
                r[k].append(t[k][i])
    return {e: {k: np.asarray(v, dtype=np.float32) for k, v in r.items()} for e, r in sorted(rows.items())}


def check(stream, ds, truth, task):
    size = truth["size"]
    episodes, steps = [], {}
    for topic, msg in stream:
        if topic == "/episode":
            episodes.append(json.loads(msg.attributes)["episode_index"]["value"])
            continue
        if topic.startswith("/observation_images"):
            assert msg.encoding == "rgb8" and msg.step == 3 * msg.width
            v = np.frombuffer(bytes(msg.data), dtype=np.uint8).reshape(msg.height, msg.width, 3)
        else:
            v = np.asarray(msg.data, dtype=np.float32)
        steps.setdefault((len(episodes) - 1, topic), []).append(v)
    src = source_rows(ds, truth, task)
    assert episodes == list(src)
    for k, e in enumerate(episodes):
        for col, topic in [("observation.state", "/observation_state"), ("action", "/action")]:
            assert np.array_equal(np.stack(steps[(k, topic)]), src[e][col]), f"episode {e} {col}"
        for cam in truth["cameras"]:
            got = np.stack(steps[(k, "/" + cam.replace(".", "_"))]).astype(np.int16)
            raw = (ds.parent / "ds.truth" / cam / f"episode_{e:06d}.rgb").read_bytes()
            want = np.frombuffer(raw, dtype=np.uint8).reshape(-1, size, size, 3).astype(np.int16)
            assert got.shape == want.shape
            assert np.abs(got - want).mean(axis=(1, 2, 3)).max() < 10.0, f"episode {e} {cam}"


def test_rosbags_reads_lerobot_output(lerobot_converted):
    ds, truth, path, task = lerobot_converted
    with AnyReader([path]) as r:
        stream = [(c.topic, r.deserialize(raw, c.msgtype)) for c, t, raw in r.messages()]
    check(stream, ds, truth, task)


def test_mcap_ros2_reads_lerobot_output(lerobot_converted):
    ds, truth, path, task = lerobot_converted
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        stream = [(ch.topic, msg) for _, ch, _, msg in reader.iter_decoded_messages(log_time_order=True)]
        info = {m.name: m.metadata for m in reader.iter_metadata()}
    assert info["dmpel"]["language_instruction"] == task
    assert json.loads(info["lerobot.info"]["json"]) == json.loads((ds / "meta" / "info.json").read_text())
    check(stream, ds, truth, task)
