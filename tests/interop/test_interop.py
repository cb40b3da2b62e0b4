"""Our MCAP files read by independent readers (rosbags, mcap + mcap-ros2-support):
every value must equal the source read with h5py. Plus the h5py-side round trip."""

import json
import subprocess
import sys

import h5py
import numpy as np
import pytest
from conftest import run
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rosbags.highlevel import AnyReader


def source_arrays(src):
    """{demo name: {key: array}} in demo order, and the demo attributes."""
    out, attrs = {}, {}
    with h5py.File(src, "r") as f:
        names = sorted(f["data"].keys(), key=lambda n: int(n.split("_")[1]))
        for name in names:
            g = f["data"][name]
            arrays = {}
            g.visititems(lambda k, v: arrays.__setitem__(k, v[()]) if isinstance(v, h5py.Dataset) else None)
            out[name] = arrays
            attrs[name] = {k: g.attrs[k] for k in g.attrs}
    return out, attrs


def step_value(kind, msg, get):
    """A decoded message's step as a numpy array (get: attribute access per library)."""
    if kind == "sensor_msgs/msg/Image":
        assert get(msg, "encoding") == "rgb8"
        h, w = get(msg, "height"), get(msg, "width")
        return np.frombuffer(bytes(get(msg, "data")), dtype=np.uint8).reshape(h, w, 3)
    if kind == "sensor_msgs/msg/JointState":
        return np.asarray(get(msg, "position"), dtype=np.float64)
    data = get(msg, "data")
    if isinstance(data, (bytes, bytearray)):  # mcap-ros2-support decodes uint8[] as bytes
        return np.frombuffer(bytes(data), dtype=np.uint8)
    return np.asarray(data)


def check_all_values(src, stream, kinds, get, typed_arrays):
    """stream: (topic, log_time, msg) in log-time order; typed_arrays: the reader returns
    numpy arrays of the schema's element type (rosbags), not Python lists."""
    demos, attrs = source_arrays(src)
    names = list(demos)
    episodes, steps = [], {}
    for topic, t, msg in stream:
        if topic == "/episode":
            episodes.append((t, get(msg, "name"), get(msg, "num_steps"), json.loads(get(msg, "attributes"))))
            continue
        ep = len(episodes) - 1
        assert ep >= 0, f"{topic} message before the first episode marker"
        steps.setdefault((ep, topic), []).append(step_value(kinds[topic], msg, get))
    assert [e[1] for e in episodes] == names
    checked = 0
    for ep, name in enumerate(names):
        assert episodes[ep][2] == len(demos[name]["actions"])
        ep_attrs = episodes[ep][3]
        assert ep_attrs["num_samples"]["value"] == attrs[name]["num_samples"]
        assert ep_attrs["model_file"]["value"] == attrs[name]["model_file"]
        assert np.array_equal(np.array(ep_attrs["init_state"]["value"]), attrs[name]["init_state"])
        for key, want in demos[name].items():
            got = np.stack(steps[(ep, "/" + key)])
            want = want.reshape(got.shape) if want.ndim == 1 else want
            assert got.shape == want.shape, key
            assert np.array_equal(got.astype(want.dtype), want), f"{name}/{key} differs"
            if typed_arrays and kinds["/" + key].startswith("dmpel_msgs"):
                assert got.dtype == want.dtype, f"{name}/{key}: {got.dtype} != {want.dtype}"
            checked += 1
    assert checked == len(names) * 13


def test_rosbags_reads_every_value(converted):
    src, mcap_path = converted
    with AnyReader([mcap_path]) as r:
        kinds = {c.topic: c.msgtype for c in r.connections}
        stream = [(c.topic, t, r.deserialize(raw, c.msgtype)) for c, t, raw in r.messages()]
    check_all_values(src, stream, kinds, getattr, typed_arrays=True)


def test_mcap_ros2_reads_every_value(converted):
    src, mcap_path = converted
    with open(mcap_path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        assert reader.get_header().profile == "ros2"
        stream, kinds = [], {}
        for schema, channel, message, decoded in reader.iter_decoded_messages(log_time_order=True):
            assert schema.encoding == "ros2msg" and channel.message_encoding == "cdr"
            kinds[channel.topic] = schema.name
            stream.append((channel.topic, message.log_time, decoded))
    check_all_values(src, stream, kinds, getattr, typed_arrays=False)


def test_summary_indexes_and_metadata(converted):
    src, mcap_path = converted
    with open(mcap_path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary.statistics.message_count > 0
        assert summary.chunk_indexes and all(c.compression == "zstd" for c in summary.chunk_indexes)
        assert all(c.message_index_offsets for c in summary.chunk_indexes)
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    info = meta["dmpel"]
    assert info["source_file"] == src.name and info["control_rate_hz"] == "20"
    assert info["language_instruction"].startswith("put the cream cheese in the bowl")
    with h5py.File(src, "r") as f:
        for k, v in f["data"].attrs.items():
            typed = json.loads(meta["hdf5.data_attrs"][k])
            assert typed["value"] == (v.item() if hasattr(v, "item") else v), k


def test_export_reproduces_every_array_and_attribute(converted, tmp_path):
    src, mcap_path = converted
    run("export", mcap_path, "-o", tmp_path)
    back = tmp_path / src.name

    def tree(path):
        items = {}
        with h5py.File(path, "r") as f:
            def visit(name, obj):
                for k, v in obj.attrs.items():
                    items[f"{name}@{k}"] = (obj.attrs.get_id(k).dtype, v)
                if isinstance(obj, h5py.Dataset):
                    items[name] = (obj.dtype, obj[()])
            visit("/", f)
            f.visititems(visit)
        return items

    a, b = tree(src), tree(back)
    assert sorted(a) == sorted(b)
    for k, (dt, v) in a.items():
        assert b[k][0] == dt, f"{k}: dtype {b[k][0]} != {dt}"
        assert np.array_equal(np.asarray(b[k][1]), np.asarray(v)), f"{k} differs"


def test_non_utf8_attribute_is_refused(tmp_path):
    from libero_fixture import write_fixture

    src = tmp_path / "bad_demo.hdf5"
    write_fixture(src, demos=1, steps=10, image=8)
    with h5py.File(src, "a") as f:
        del f["data"].attrs["env_name"]
        f["data"].attrs.create("env_name", b"caf\xe9", dtype=h5py.string_dtype("utf-8"))
    out = tmp_path / "out"
    r = run("convert", src, "-o", out, check=False)
    assert r.returncode == 1
    assert f"{src}: data@env_name: string is not valid UTF-8" in r.stderr
    assert not out.exists() or not any(out.iterdir())


def test_python_reference_converter_output_opens_in_rosbags(converted, tmp_path):
    """The benchmark's reference must write a file the same readers accept."""
    src, _ = converted
    out = tmp_path / "ref.mcap"
    subprocess.run([sys.executable, str(__import__("conftest").ROOT / "tools/py/reference_convert.py"), str(src), str(out)], check=True)
    with AnyReader([out]) as r:
        n = sum(1 for _ in r.messages())
    demos, _ = source_arrays(src)
    assert n == sum(len(d["actions"]) for d in demos.values()) * 13 + len(demos)
