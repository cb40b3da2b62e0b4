"""The benchmark's reference: a straightforward Python LIBERO HDF5 -> MCAP converter
(h5py + mcap-ros2-support's writer), writing the same topics and message types as
`dmpel-data convert` (ros2 profile, ros2msg schemas, CDR, zstd chunks).

It is what a researcher would write in an afternoon; `tools/bench-convert` measures
dmpel-data against it. It checks nothing and keeps only what the readers need.

    python tools/py/reference_convert.py IN.hdf5 OUT.mcap
"""

import json
import sys

import h5py
from mcap_ros2.writer import Writer

HEADER = """================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id
================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
"""
IMAGE = "std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\nuint8 is_bigendian\nuint32 step\nuint8[] data\n"
JOINTS = "std_msgs/Header header\nstring[] name\nfloat64[] position\nfloat64[] velocity\nfloat64[] effort\n"
EPISODE = "std_msgs/Header header\nuint32 index\nstring name\nuint32 num_steps\nstring attributes\n"
ARRAY = "std_msgs/Header header\nuint32[] shape\n{}[] data\n"
STEMS = {"uint8": "UInt8", "int8": "Int8", "uint16": "UInt16", "int16": "Int16", "uint32": "UInt32",
         "int32": "Int32", "uint64": "UInt64", "int64": "Int64", "float32": "Float32", "float64": "Float64"}
PERIOD_NS = 50_000_000  # 20 Hz


def stamp(t):
    return {"sec": t // 1_000_000_000, "nanosec": t % 1_000_000_000}


def convert(src, dst):
    with open(dst, "wb") as out, h5py.File(src, "r") as f:
        w = Writer(out, chunk_size=4 << 20)
        schemas = {}

        def schema(name, text):
            if name not in schemas:
                schemas[name] = w.register_msgdef(name, text + HEADER)
            return schemas[name]

        data = f["data"]
        w.add_metadata("hdf5.data_attrs", {k: json.dumps(str(v)) for k, v in data.attrs.items()})
        names = sorted(data.keys(), key=lambda n: int(n.split("_")[1]))
        t0 = 0
        for i, name in enumerate(names):
            demo = data[name]
            arrays = {}
            demo.visititems(lambda k, v: arrays.__setitem__(k, v[()]) if isinstance(v, h5py.Dataset) else None)
            n = len(arrays["actions"])
            attrs = {k: (v.tolist() if hasattr(v, "tolist") else v) for k, v in demo.attrs.items()}
            w.write_message("/episode", schema("dmpel_msgs/msg/Episode", EPISODE),
                            {"header": {"stamp": stamp(t0), "frame_id": ""}, "index": i, "name": name,
                             "num_steps": n, "attributes": json.dumps(attrs)}, log_time=t0, publish_time=t0)
            for key, a in sorted(arrays.items()):
                topic = "/" + key
                for s in range(n):
                    t = t0 + s * PERIOD_NS
                    header = {"stamp": stamp(t), "frame_id": ""}
                    row = a[s]
                    if a.dtype == "uint8" and a.ndim == 4 and a.shape[3] == 3:
                        msg = {"header": header, "height": a.shape[1], "width": a.shape[2], "encoding": "rgb8",
                               "is_bigendian": 0, "step": a.shape[2] * 3, "data": row.tobytes()}
                        sch = schema("sensor_msgs/msg/Image", IMAGE)
                    elif key in ("obs/joint_states", "obs/gripper_states") and a.dtype == "float64":
                        msg = {"header": header, "name": [], "position": row.tolist(), "velocity": [], "effort": []}
                        sch = schema("sensor_msgs/msg/JointState", JOINTS)
                    else:
                        dt = str(a.dtype)
                        msg = {"header": header, "shape": list(row.shape), "data": row.ravel().tolist()}
                        sch = schema(f"dmpel_msgs/msg/{STEMS[dt]}Array", ARRAY.format(dt))
                    w.write_message(topic, sch, msg, log_time=t, publish_time=t)
            t0 += n * PERIOD_NS + 1_000_000_000
        w.finish()


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit("usage: reference_convert.py IN.hdf5 OUT.mcap")
    convert(sys.argv[1], sys.argv[2])
