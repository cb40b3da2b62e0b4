"""Content beyond LIBERO's layout (datasets/FORMAT.md, "What is kept, and what is
refused"): a robomimic-style file written with h5py (root `mask` filter keys as h5py's
fixed-length `S` strings, groups and attributes added inside demos, string and scalar
datasets, an extra per-step key like the simulator's object poses) converts, validates,
is listed by inspect, and exports back with every object, type, shape, value and
attribute equal to the source."""

import json

import h5py
import numpy as np
from conftest import run
from libero_fixture import write_fixture


def robomimic_style(path, demos=3, steps=12):
    write_fixture(path, demos=demos, steps=steps, image=8, seed=5)
    rng = np.random.default_rng(9)
    with h5py.File(path, "r+") as f:
        names = sorted(f["data"].keys(), key=lambda n: int(n.split("_")[1]))
        # robomimic's filter keys: arrays of demo names, fixed-length strings
        f["mask/train"] = np.array(names[:-1], dtype="S")
        f["mask/valid"] = np.array(names[-1:], dtype="S")
        f["mask"].attrs["made_by"] = "split_train_val"
        f["mask"].attrs["keys"] = np.array([b"train", b"valid"])  # fixed-string array attribute
        f["mask/train"].attrs["ratio"] = 0.9
        f["version"] = np.bytes_(b"0.3")  # fixed-length scalar
        f["notes"] = np.array(["é first", "second"], dtype=h5py.string_dtype())  # vlen utf-8 array
        f["data/split_info"] = np.arange(6, dtype=np.int16).reshape(2, 3)  # a dataset of `data`, not a demo
        f.attrs["robomimic_version"] = "0.3.0"
        for name in names:
            g = f["data"][name]
            n = len(g["actions"])
            ann = g.create_group("annotations")
            ann.attrs["annotator"] = "fixture"
            ann.attrs["labels"] = ["reach", "grasp", "place"]  # vlen utf-8 array attribute
            phase = ann.create_dataset("phase", data=rng.integers(0, 3, size=n, dtype=np.int64))
            phase.attrs["units"] = "index into labels"
            ann.create_dataset("nested/contact", data=rng.integers(0, 2, size=(n, 2), dtype=np.uint8))
            ann.create_dataset("summary", data=np.array([f"{name} ok", "x"], dtype=h5py.string_dtype()))
            ann.create_dataset("score", data=np.float32(0.5))  # scalar: not per-step
            g.create_group("empty")
            g["obs"].attrs["frame"] = "world"
            g["obs"].create_dataset("object_poses", data=rng.normal(size=(n, 5)))
            g["actions"].attrs["space"] = np.array([-1.0, 1.0])


def tree(path):
    """Every object: path -> (kind, type description, shape, value, {attr: (type, value)})."""

    def typ(dt, obj_id=None):
        s = h5py.check_string_dtype(dt)
        if s is None:
            return str(dt)
        out = f"str:{s.encoding}:{s.length}"
        if obj_id is not None and s.length is not None:
            t = obj_id.get_type()
            out += f":pad{t.get_strpad()}:cset{t.get_cset()}"
        return out

    def val(v):
        a = np.asarray(v)
        return repr(a.tolist()) if a.dtype == object or isinstance(v, str) else a.tobytes()

    def attrs(obj):
        out = {}
        for k in obj.attrs:
            a = obj.attrs.get_id(k)
            v = obj.attrs[k]
            out[k] = (typ(a.dtype, a), np.shape(v), val(v))
        return out

    out = {"/": ("group", None, None, None, attrs(f := h5py.File(path, "r")))}

    def visit(name, obj):
        if isinstance(obj, h5py.Group):
            out[name] = ("group", None, None, None, attrs(obj))
        else:
            raw = obj[()]
            if h5py.check_string_dtype(obj.dtype) and h5py.check_string_dtype(obj.dtype).length is None:
                value = repr(np.asarray(obj.asstr()[()]).tolist())
            else:
                value = np.asarray(raw).tobytes()
            out[name] = ("dataset", typ(obj.dtype, obj.id), obj.shape, value, attrs(obj))

    f.visititems(visit)
    f.close()
    return out


def test_robomimic_style_file_is_kept_and_exported_exactly(tmp_path):
    src = tmp_path / "stack_the_blocks_demo.hdf5"
    robomimic_style(src)
    out = tmp_path / "prepared"
    run("convert", src, "-o", out)
    prepared = out / "stack_the_blocks_demo.mcap"
    run("validate", prepared)

    info = json.loads(run("inspect", "--json", prepared).stdout)[0]
    kept = {k["path"]: k for k in info["kept_beyond_libero"]}
    assert kept["mask/train"]["kept_as"] == "dataset in hdf5.extra"
    assert kept["mask/train"]["attributes"] == ["ratio"]
    assert kept["mask"]["kept_as"] == "group in hdf5.extra"
    assert kept["data/demo_*/annotations/phase"] == {
        "path": "data/demo_*/annotations/phase",
        "kept_as": "channel /annotations/phase",
        "attributes": ["units"],
    }
    assert kept["data/demo_*/annotations/nested/contact"]["kept_as"] == "channel /annotations/nested/contact"
    assert kept["data/demo_*/obs/object_poses"]["kept_as"] == "channel /obs/object_poses"
    assert kept["data/demo_*/obs/object_ids"]["kept_as"] == "channel /obs/object_ids"
    assert kept["data/demo_*/annotations/summary"]["kept_as"] == "dataset in hdf5.extra"
    assert kept["data/split_info"]["kept_as"] == "dataset in hdf5.extra"
    assert "obs/joint_states" not in json.dumps(info["kept_beyond_libero"])
    text = run("inspect", prepared).stdout
    assert "kept beyond LIBERO" in text and "mask/valid" in text

    run("export", prepared, "-o", tmp_path / "back")
    back = tmp_path / "back" / src.name
    want, got = tree(src), tree(back)
    assert sorted(got) == sorted(want)
    for k in want:
        assert got[k] == want[k], k
    # the filter keys, as robomimic reads them
    with h5py.File(back, "r") as f:
        assert [x.decode() for x in f["mask/train"][()]] == ["demo_0", "demo_1"]
        assert f["mask/valid"].dtype == np.dtype("S6")


def test_what_cannot_be_stored_is_refused_naming_the_key(tmp_path):
    src = tmp_path / "bad_demo.hdf5"
    write_fixture(src, demos=2, steps=6, image=8)
    with h5py.File(src, "r+") as f:
        f["mask/odd"] = np.zeros(2, dtype=[("a", "i4"), ("b", "f8")])  # compound
    out = tmp_path / "prepared"
    r = run("convert", src, "-o", out, check=False)
    assert r.returncode == 1, r.stderr
    assert "mask/odd" in r.stderr and "compound" in r.stderr and str(src) in r.stderr
    assert not out.exists() or list(out.iterdir()) == []
