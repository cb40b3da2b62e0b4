"""LIBERO demonstration files, laid out as LIBERO's scripts/create_dataset.py writes them."""

import json
import os

import numpy as np

from .errors import SimError

OBS_KEYS = (
    "agentview_rgb",
    "eye_in_hand_rgb",
    "gripper_states",
    "joint_states",
    "ee_states",
    "ee_pos",
    "ee_ori",
)
DATA_ATTRS = (
    "env_name",
    "problem_info",
    "macros_image_convention",
    "bddl_file_name",
    "bddl_file_content",
    "env_args",
    "num_demos",
    "total",
)
DEMO_KEYS = ("actions", "states", "robot_states", "rewards", "dones")
DEMO_ATTRS = ("num_samples", "model_file", "init_state")


class DemoWriter:
    """Writes `<dir>/<task>_demo.hdf5` atomically (temp name, then rename)."""

    def __init__(self, path, env_name, problem_info, bddl_file_name, bddl_text, env_kwargs, compression=None,
                 extra_env_args=None):
        import h5py
        import robosuite.macros as macros

        self.path = str(path)
        self.tmp = self.path + ".partial"
        if os.path.exists(self.tmp):
            os.remove(self.tmp)
        self.f = h5py.File(self.tmp, "w")
        self.grp = self.f.create_group("data")
        g = self.grp
        g.attrs["env_name"] = env_name
        g.attrs["problem_info"] = json.dumps(problem_info)
        g.attrs["macros_image_convention"] = macros.IMAGE_CONVENTION
        g.attrs["bddl_file_name"] = bddl_file_name
        g.attrs["bddl_file_content"] = bddl_text
        env_args = {
            "type": 1,
            "env_name": env_name,
            "problem_name": problem_info["problem_name"],
            "bddl_file": bddl_file_name,
            "env_kwargs": env_kwargs,
        }
        # ours, beside LIBERO's keys (never inside env_kwargs, which LIBERO passes to
        # the env constructor): render_meshes, render_mesh_settings, object_poses
        env_args.update(extra_env_args or {})
        g.attrs["env_args"] = json.dumps(env_args)
        self.n = 0
        self.total = 0
        self.compression = compression

    def _ds(self, grp, name, data):
        kw = {}
        if self.compression and np.asarray(data).ndim >= 1 and np.asarray(data).size > 1024:
            kw = {"compression": "gzip", "compression_opts": self.compression}
        grp.create_dataset(name, data=data, **kw)

    def add(self, states, actions, obs, model_xml):
        n = len(actions)
        assert len(states) == n and all(len(obs[k]) == n for k in OBS_KEYS)
        ep = self.grp.create_group(f"demo_{self.n}")
        og = ep.create_group("obs")
        for k in ("gripper_states", "joint_states", "ee_states", "ee_pos", "ee_ori", "agentview_rgb", "eye_in_hand_rgb"):
            self._ds(og, k, obs[k])
        if obs.get("object_poses") is not None and np.asarray(obs["object_poses"]).size:
            self._ds(og, "object_poses", np.asarray(obs["object_poses"], dtype=np.float64))
        dones = np.zeros(n, dtype=np.uint8)
        dones[-1] = 1
        rewards = np.zeros(n, dtype=np.uint8)
        rewards[-1] = 1
        self._ds(ep, "actions", np.asarray(actions, dtype=np.float64))
        self._ds(ep, "states", np.asarray(states, dtype=np.float64))
        self._ds(ep, "robot_states", np.asarray(obs["robot_states"], dtype=np.float64))
        self._ds(ep, "rewards", rewards)
        self._ds(ep, "dones", dones)
        ep.attrs["num_samples"] = n
        ep.attrs["model_file"] = model_xml
        ep.attrs["init_state"] = np.asarray(states[0], dtype=np.float64)
        self.n += 1
        self.total += n

    def set_env_args(self, extra_env_args):
        """Update our keys of data@env_args (beside LIBERO's)."""
        env_args = json.loads(self.grp.attrs["env_args"])
        env_args.update(extra_env_args)
        self.grp.attrs["env_args"] = json.dumps(env_args)

    def copy_demos(self, path, bddl_text):
        """Append every demo of the LIBERO demo file `path` (demo_0, demo_1, ... in index
        order, every dataset and attribute as it is); its task must be this file's (the
        same BDDL text). Returns how many were copied. `path` is only read."""
        import h5py

        with h5py.File(path, "r") as src:
            if "data" not in src:
                raise SimError(f"{path}: no 'data' group (not a LIBERO demo file)")
            data = src["data"]
            theirs = data.attrs.get("bddl_file_content")
            if isinstance(theirs, bytes):
                theirs = theirs.decode("utf-8")
            if theirs != bddl_text:
                raise SimError(f"{path}: data@bddl_file_content is another task's than the demos generated here")
            names = [k for k in data.keys() if k.startswith("demo_") and k[5:].isdigit()]
            names.sort(key=lambda k: int(k[5:]))
            for k in names:
                if "actions" not in data[k]:
                    raise SimError(f"{path}: data/{k} has no 'actions'")
                self.f.copy(data[k], self.grp, name=f"demo_{self.n}")
                self.n += 1
                self.total += int(data[k]["actions"].shape[0])
        return len(names)

    def close(self):
        """Finish and move into place."""
        self.grp.attrs["num_demos"] = self.n
        self.grp.attrs["total"] = self.total
        self.f.close()
        os.replace(self.tmp, self.path)

    def abort(self):
        try:
            self.f.close()
        finally:
            if os.path.exists(self.tmp):
                os.remove(self.tmp)


def write_json_atomic(path, obj):
    tmp = str(path) + ".partial"
    with open(tmp, "w", encoding="utf-8") as fh:
        json.dump(obj, fh, indent=2, sort_keys=False)
        fh.write("\n")
    os.replace(tmp, path)
