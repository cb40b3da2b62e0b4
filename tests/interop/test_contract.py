"""Every channel of every file kind against datasets/FORMAT.md, read with mcap +
mcap-ros2-support: prepared files, embedding caches (f16 and f32, with a tap block) and
replay buffers. Schema names and encodings, channel metadata, and per message the
header (`stamp` = log_time = publish_time, `frame_id` = the camera name on camera
channels and empty elsewhere) and the fields FORMAT.md fixes. Plus the mode of the
files written (0666 minus the umask)."""

import json
import os
import re
import subprocess

import numpy as np
import pytest
from conftest import dmpel_data, run
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from test_embed import clip_dir  # noqa: F401 (fixture)
from test_replay import example_binary

ARRAY = {
    "uint8": "UInt8", "int8": "Int8", "uint16": "UInt16", "int16": "Int16", "uint32": "UInt32",
    "int32": "Int32", "uint64": "UInt64", "int64": "Int64", "float32": "Float32", "float64": "Float64",
}
JOINTS = {
    "obs/joint_states": [f"robot0_joint{i}" for i in range(1, 8)],
    "obs/gripper_states": [f"gripper0_finger_joint{i}" for i in range(1, 3)],
}


def messages(path):
    with open(path, "rb") as f:
        r = make_reader(f, decoder_factories=[DecoderFactory()])
        header = r.get_header()
        summary = r.get_summary()
        decoded = list(r.iter_decoded_messages())
        records = {m.name: dict(m.metadata) for m in r.iter_metadata()}
    return header, summary, decoded, records


def check_common(header, summary, decoded):
    assert header.profile == "ros2" and header.library.startswith("dmpel-data ")
    for ch in summary.channels.values():
        assert ch.message_encoding == "cdr", ch.topic
        assert summary.schemas[ch.schema_id].encoding == "ros2msg", ch.topic
    for schema, channel, message, msg in decoded:
        stamp = msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
        assert stamp == message.log_time == message.publish_time, channel.topic


def expected_schema(k):
    shape = k["shape"]
    if k["dtype"] == "uint8" and len(shape) == 3 and shape[2] == 3:
        return "sensor_msgs/msg/CompressedImage" if k.get("compressed") else "sensor_msgs/msg/Image"
    if k["dtype"] == "float64" and len(JOINTS.get(k["key"], [])) == (shape[0] if len(shape) == 1 else -1):
        return "sensor_msgs/msg/JointState"
    return f"dmpel_msgs/msg/{ARRAY[k['dtype']]}Array"


def test_prepared_file_channels_follow_the_format(converted):
    _, prepared = converted
    header, summary, decoded, records = messages(prepared)
    check_common(header, summary, decoded)
    keys = {k["topic"]: k for k in json.loads(records["dmpel.keys"]["json"])}
    episodes = json.loads(records["dmpel.episodes"]["json"])
    steps = sum(e["num_steps"] for e in episodes)
    topics = {ch.topic: ch for ch in summary.channels.values()}
    assert set(topics) == set(keys) | {"/episode"}
    assert summary.schemas[topics["/episode"].schema_id].name == "dmpel_msgs/msg/Episode"
    for topic, k in keys.items():
        ch = topics[topic]
        assert topic == "/" + re.sub(r"[^A-Za-z0-9_/]", "_", k["key"])
        assert summary.schemas[ch.schema_id].name == expected_schema(k), topic
        md = ch.metadata
        assert md["source_key"] == k["key"] and md["dtype"] == k["dtype"] and json.loads(md["shape"]) == k["shape"]
        if expected_schema(k).endswith("Image"):
            assert md["image_convention"] == records["dmpel"]["image_convention"]
    counts = {}
    for schema, channel, message, msg in decoded:
        counts[channel.topic] = counts.get(channel.topic, 0) + 1
        if channel.topic == "/episode":
            assert msg.header.frame_id == ""
            continue
        k = keys[channel.topic]
        if schema.name == "sensor_msgs/msg/Image":
            camera = k["key"].rsplit("/", 1)[-1].removesuffix("_rgb")
            assert msg.header.frame_id == camera, channel.topic
            h, w, _ = k["shape"]
            assert (msg.encoding, msg.height, msg.width, msg.step, len(msg.data)) == ("rgb8", h, w, 3 * w, h * w * 3)
        elif schema.name == "sensor_msgs/msg/JointState":
            assert msg.header.frame_id == ""
            assert list(msg.name) == JOINTS[k["key"]] and len(msg.position) == k["shape"][0]
            assert len(msg.velocity) == 0 and len(msg.effort) == 0
        else:
            assert msg.header.frame_id == "", channel.topic
            assert list(msg.shape) == k["shape"] and len(msg.data) == int(np.prod(k["shape"]))
    assert counts == {**{t: steps for t in keys}, "/episode": len(episodes)}


@pytest.mark.parametrize("dtype", ["f16", "f32"])
def test_cache_channels_follow_the_format(converted, clip_dir, tmp_path, dtype):  # noqa: F811
    _, prepared = converted
    d, *_ = clip_dir
    out = tmp_path / "cache"
    r = subprocess.run(
        [dmpel_data(), "cache-embeddings", prepared, "--weights", d, "--cache-dir", out, "--dtype", dtype, "--tap-block", "1"],
        capture_output=True, text=True, preexec_fn=lambda: os.umask(0o027),
    )
    assert r.returncode == 0, r.stderr
    path = out / prepared.name.replace(".mcap", ".clip.mcap")
    assert os.stat(path).st_mode & 0o7777 == 0o640
    header, summary, decoded, records = messages(path)
    check_common(header, summary, decoded)
    schema = "dmpel_msgs/msg/Float16Array" if dtype == "f16" else "dmpel_msgs/msg/Float32Array"
    cameras = ["agentview", "eye_in_hand"]
    want = {"/embed/instruction"} | {f"/{p}/obs/{c}_rgb" for p in ("embed", "tap") for c in cameras}
    topics = {ch.topic: ch for ch in summary.channels.values()}
    assert set(topics) == want
    for t, ch in topics.items():
        assert summary.schemas[ch.schema_id].name == schema, t
        assert ch.metadata["dtype"] == dtype and ch.metadata["embedding"]
        if t != "/embed/instruction":
            assert ch.metadata["source_topic"] == "/obs/" + t.rsplit("/", 1)[-1]
    seen = set()
    for s, channel, message, msg in decoded:
        camera = "" if channel.topic == "/embed/instruction" else channel.topic.rsplit("/", 1)[-1].removesuffix("_rgb")
        assert msg.header.frame_id == camera, f"{channel.topic}: frame_id {msg.header.frame_id!r}"
        assert len(msg.data) == int(np.prod(msg.shape))
        seen.add(channel.topic)
    assert seen == want
    assert records["dmpel"]["format"] == "dmpel.embeddings"


def test_replay_channel_follows_the_format(tmp_path):
    path = tmp_path / "tasks.replay.mcap"
    r = subprocess.run([example_binary(), str(path)], capture_output=True, text=True, preexec_fn=lambda: os.umask(0o027))
    assert r.returncode == 0, r.stderr
    assert os.stat(path).st_mode & 0o7777 == 0o640
    with open(path, "rb") as f:
        rd = make_reader(f, decoder_factories=[DecoderFactory()])
        assert rd.get_header().profile == "ros2"
        summary = rd.get_summary()
        assert [c.topic for c in summary.channels.values()] == ["/replay/sample"]
        (ch,) = summary.channels.values()
        assert ch.message_encoding == "cdr"
        assert summary.schemas[ch.schema_id].name == "dmpel_msgs/msg/CoefficientSample"
        assert summary.schemas[ch.schema_id].encoding == "ros2msg"
        n = 0
        for _, _, message, msg in rd.iter_decoded_messages():
            assert message.log_time == message.publish_time == message.sequence == n
            assert len(msg.experts) == len(msg.counts) == msg.groups
            assert len(msg.index) == len(msg.value_f16) == sum(msg.counts)
            n += 1
        meta = {m.name: dict(m.metadata) for m in rd.iter_metadata()}
    assert n > 0 and meta["dmpel"]["num_samples"] == str(n)
