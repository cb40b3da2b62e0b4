"""A small generation run: LIBERO's exact file layout, replay, determinism, conversion."""

import json
import shutil
import subprocess

import h5py
import numpy as np
import pytest

from conftest import DEMOS, ROOT, SUITE

DATA_ATTRS = {
    "env_name", "problem_info", "macros_image_convention", "bddl_file_name",
    "bddl_file_content", "env_args", "num_demos", "total",
}
DEMO_KEYS = {"actions", "states", "robot_states", "rewards", "dones", "obs"}
OBS_KEYS = {
    "agentview_rgb", "eye_in_hand_rgb", "gripper_states", "joint_states",
    "ee_states", "ee_pos", "ee_ori",
    "object_poses",  # ours: the objects' poses (LIBERO's layout plus this one key)
}


def test_file_name_and_report(generated, task_info):
    out, path, report = generated
    assert path.name == f"{task_info.name}_demo.hdf5"
    assert not list(out.glob("*.partial"))
    (entry,) = report["tasks"]
    assert entry["task_index"] == task_info.index
    assert entry["demos_written"] == DEMOS
    assert 0 < entry["success_rate"] <= 1
    assert report["demos_per_min"] > 0


def test_layout(generated, task_info):
    _, path, _ = generated
    with h5py.File(path, "r") as f:
        assert set(f.keys()) == {"data"}
        data = f["data"]
        assert set(data.attrs.keys()) == DATA_ATTRS
        assert sorted(data.keys()) == [f"demo_{i}" for i in range(DEMOS)]
        assert data.attrs["num_demos"] == DEMOS
        assert data.attrs["macros_image_convention"] == "opengl"
        info = json.loads(data.attrs["problem_info"])
        from dmpel_sim.bddl import read_bddl

        assert info["language_instruction"].lower() == read_bddl(task_info.bddl_path).language.lower()
        assert set(info) == {"problem_name", "domain_name", "language_instruction"}
        env_args = json.loads(data.attrs["env_args"])
        assert env_args["type"] == 1
        assert env_args["env_name"] == data.attrs["env_name"]
        assert env_args["problem_name"] == info["problem_name"]
        assert env_args["bddl_file"] == data.attrs["bddl_file_name"]
        assert env_args["render_meshes"] == "simplified"
        assert env_args["render_mesh_settings"]["max_faces"] > 0
        objects = env_args["object_poses"]["objects"]
        assert "alphabet_soup_1" in objects and "basket_1" in objects
        kw = env_args["env_kwargs"]
        assert "render_meshes" not in kw  # env_kwargs stays what LIBERO passes to the env
        assert kw["camera_names"] == ["robot0_eye_in_hand", "agentview"]
        assert kw["camera_heights"] == kw["camera_widths"] == 128
        assert kw["control_freq"] == 20
        assert kw["controller_configs"]["type"] == "OSC_POSE"
        assert data.attrs["bddl_file_name"].endswith(f"libero_object/{task_info.name}.bddl")
        with open(task_info.bddl_path, encoding="utf-8") as fh:
            assert data.attrs["bddl_file_content"] == fh.read()
        total = 0
        for i in range(DEMOS):
            d = data[f"demo_{i}"]
            assert set(d.keys()) == DEMO_KEYS
            assert set(d["obs"].keys()) == OBS_KEYS
            assert set(d.attrs.keys()) == {"num_samples", "model_file", "init_state"}
            T = int(d.attrs["num_samples"])
            total += T
            assert 20 < T < 400
            expect = {
                "actions": ((T, 7), np.float64),
                "robot_states": ((T, 9), np.float64),
                "rewards": ((T,), np.uint8),
                "dones": ((T,), np.uint8),
                "obs/agentview_rgb": ((T, 128, 128, 3), np.uint8),
                "obs/eye_in_hand_rgb": ((T, 128, 128, 3), np.uint8),
                "obs/gripper_states": ((T, 2), np.float64),
                "obs/joint_states": ((T, 7), np.float64),
                "obs/ee_states": ((T, 6), np.float64),
                "obs/ee_pos": ((T, 3), np.float64),
                "obs/ee_ori": ((T, 3), np.float64),
                "obs/object_poses": ((T, 7 * len(objects)), np.float64),
            }
            for key, (shape, dtype) in expect.items():
                assert d[key].shape == shape, key
                assert d[key].dtype == dtype, key
            states = d["states"][()]
            assert states.ndim == 2 and states.shape[0] == T and states.dtype == np.float64
            for key in ("rewards", "dones"):
                v = d[key][()]
                assert v[-1] == 1 and v[:-1].sum() == 0
            a = d["actions"][()]
            assert np.all(np.abs(a) <= 1.0 + 1e-9)
            obs = {k: d["obs"][k][()] for k in OBS_KEYS}
            np.testing.assert_allclose(obs["ee_states"], np.hstack([obs["ee_pos"], obs["ee_ori"]]))
            rs = d["robot_states"][()]
            np.testing.assert_allclose(rs[:, :2], obs["gripper_states"])
            np.testing.assert_allclose(rs[:, 2:5], obs["ee_pos"])
            np.testing.assert_allclose(np.linalg.norm(rs[:, 5:9], axis=1), 1.0, atol=1e-6)
            np.testing.assert_array_equal(d.attrs["init_state"], states[0])
            poses = obs["object_poses"].reshape(T, len(objects), 7)
            np.testing.assert_allclose(np.linalg.norm(poses[:, :, 3:], axis=2), 1.0, atol=1e-6)
            soup = poses[:, objects.index("alphabet_soup_1"), :3]
            assert np.ptp(soup[:, 2]) > 0.05  # the target object is lifted
            assert np.ptp(poses[:, objects.index("basket_1"), :3], axis=0).max() < 0.05  # the basket stays
            assert d.attrs["model_file"].lstrip().startswith("<mujoco")
            for cam in ("agentview_rgb", "eye_in_hand_rgb"):
                img = obs[cam]
                assert img.std() > 5  # not blank
                assert np.abs(np.diff(img.astype(np.int16), axis=0)).mean() > 0.1  # frames change
        assert data.attrs["total"] == total


def test_fresh_initial_states(generated, task_info):
    """Demos start from fresh placements, never from LIBERO's 50 fixed states."""
    from dmpel_sim import env as E

    _, path, _ = generated
    fixed = E.fixed_init_states(task_info)
    with h5py.File(path, "r") as f:
        inits = [f[f"data/demo_{i}"].attrs["init_state"] for i in range(DEMOS)]
    for s in inits:
        assert s.shape == fixed.shape[1:]
        assert np.min(np.abs(fixed - s).max(axis=1)) > 1e-3
    assert np.abs(inits[0] - inits[1]).max() > 1e-3


def test_replay_succeeds(generated, task_info):
    """Each demo's actions, replayed from its recorded initial state, succeed again."""
    from dmpel_sim import env as E
    from dmpel_sim.rollout import replay_actions

    _, path, _ = generated
    env, _, _ = E.make_env(task_info, cameras=False)
    try:
        with h5py.File(path, "r") as f:
            for i in range(DEMOS):
                d = f[f"data/demo_{i}"]
                E.reset_env(env)
                assert replay_actions(env, d.attrs["init_state"], d["actions"][()]), f"demo_{i}"
    finally:
        env.close()


def test_seeded_and_deterministic(task_info):
    """Same seed -> same fresh placement -> same expert actions."""
    from dmpel_sim import env as E
    from dmpel_sim.rollout import run_expert, sample_fresh_state

    env, _, _ = E.make_env(task_info, cameras=False)
    text = open(task_info.bddl_path, encoding="utf-8").read()
    try:
        s1 = sample_fresh_state(env, 1234)
        r1 = run_expert(env, text, s1, max_steps=60)
        s3 = sample_fresh_state(env, 99)
        run_expert(env, text, s3, max_steps=40)  # another episode in between
        s2 = sample_fresh_state(env, 1234)
        r2 = run_expert(env, text, s2, max_steps=60)
    finally:
        env.close()
    np.testing.assert_array_equal(s1, s2)
    np.testing.assert_array_equal(r1["actions"], r2["actions"])
    assert np.abs(s1 - s3).max() > 1e-3


def test_action_noise_is_executed_recorded_and_seeded(task_info):
    """--action-noise: the recorded actions are the executed (noisy) ones, so replaying them
    from the recorded initial state succeeds again (as test_replay_succeeds checks for clean
    demos); position dimensions only; the same seed gives the same noise."""
    from dmpel_sim import env as E
    from dmpel_sim.rollout import replay_actions, run_expert, sample_fresh_state

    env, _, _ = E.make_env(task_info, cameras=False)
    text = open(task_info.bddl_path, encoding="utf-8").read()
    try:
        s = sample_fresh_state(env, 1234)
        clean = run_expert(env, text, s, max_steps=60)
        noisy = run_expert(env, text, s, action_noise=0.3, seed=5)
        again = run_expert(env, text, s, max_steps=60, action_noise=0.3, seed=5)
        assert noisy["success"], "the expert corrects the noise"
        E.reset_env(env)
        assert replay_actions(env, noisy["init_state"], noisy["actions"]), "the recorded noisy actions replay"
    finally:
        env.close()
    np.testing.assert_array_equal(noisy["actions"][: len(again["actions"])], again["actions"])
    n = min(len(clean["actions"]), len(noisy["actions"]))
    diff = noisy["actions"][:n] - clean["actions"][:n]
    assert np.abs(diff[:, :3]).max() > 0.05, "position dimensions carry noise"
    assert np.all(np.abs(noisy["actions"][:, :3]) <= 1.0)
    # at the first recorded step the states agree, so rotations and gripper are the expert's own
    np.testing.assert_array_equal(noisy["actions"][0, 3:], clean["actions"][0, 3:])


def test_tail_steps_record_the_open_gripper_after_success(task_info):
    """--tail-steps: the demo is the tailless one plus up to N more recorded steps (the same
    prefix), the tail's gripper commands are open, and the longer demo still replays to success."""
    from dmpel_sim import env as E
    from dmpel_sim.rollout import replay_actions, run_expert, sample_fresh_state

    env, _, _ = E.make_env(task_info, cameras=False)
    text = open(task_info.bddl_path, encoding="utf-8").read()
    try:
        s = sample_fresh_state(env, 1234)
        short = run_expert(env, text, s, action_noise=0.3, seed=5)
        long = run_expert(env, text, s, action_noise=0.3, seed=5, tail_steps=10)
        assert short["success"] and long["success"]
        E.reset_env(env)
        assert replay_actions(env, long["init_state"], long["actions"]), "the tailed demo replays to success"
    finally:
        env.close()
    n = len(short["actions"])
    assert n < len(long["actions"]) <= n + 10
    np.testing.assert_array_equal(long["actions"][:n], short["actions"])
    assert np.all(long["actions"][n:, -1] < 0), "the gripper stays open after the release"


def _dmpel_data():
    for p in (ROOT / "target" / "release" / "dmpel-data", ROOT / "target" / "debug" / "dmpel-data"):
        if p.is_file() and shutil.os.access(p, shutil.os.X_OK):
            return p
    return None


@pytest.mark.skipif(_dmpel_data() is None, reason="no target/{release,debug}/dmpel-data built")
def test_dmpel_data_converts(generated, tmp_path):
    _, path, _ = generated
    exe = _dmpel_data()
    r = subprocess.run([str(exe), "convert", str(path), "-o", str(tmp_path / "converted")],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
