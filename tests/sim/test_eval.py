"""Closed-loop evaluation harness (`tools/dmpel-sim eval`, dmpel_sim/evaluate.py).

The harness is tested with in-process Python policies: the scripted expert must
succeed and a zero policy must fail, which a broken harness (wrong init state,
no success check, actions not applied) would not reproduce.  The Rust policy
module is tested when it is installed and a checkpoint is at hand.
"""

import json
import os

import numpy as np
import pytest

from conftest import run_tool


def _one_error_line(r, needle):
    """One `error:` line naming `needle`, only error/hint (and a stale-module warning) lines, no traceback."""
    assert r.returncode != 0
    lines = [ln for ln in r.stderr.splitlines() if ln.strip() and not ln.startswith("warning: the installed policy")]
    errors = [ln for ln in lines if ln.startswith("error:")]
    assert len(errors) == 1, r.stderr
    assert needle in errors[0], errors[0]
    assert "Traceback" not in r.stderr
    assert all(ln.startswith(("error:", "hint:")) for ln in lines), r.stderr

SUITE = "libero_object"
TASK = 0
INSTRUCTION = "pick the alphabet soup and place it in the basket"


class ZeroPolicy:
    """Harness policy that never moves: the task must not be solved."""

    cameras = False

    def begin(self, env, task, instruction, slot):
        pass

    def act(self, obs):
        return np.zeros(7)

    def coefficients(self):
        return None


RECORDED = []


class RecordingRuntime:
    """A dmpel_py.Policy look-alike: records what the harness passes, returns a no-op."""

    def __init__(self):
        self.resets = []
        self.calls = []
        RECORDED.append(self)

    def reset(self, instruction, slot):
        self.resets.append((instruction, slot))

    def act(self, agentview, eye_in_hand, joint, gripper):
        self.calls.append((agentview.copy(), eye_in_hand.copy(), joint.copy(), gripper.copy()))
        return np.array([0, 0, 0, 0, 0, 0, -1.0], dtype=np.float32)

    def last_coefficients(self):
        return np.arange(6, dtype=np.float32) * len(self.calls)


def _factory(name, **kwargs):
    return {"kind": "factory", "target": f"test_eval:{name}", "kwargs": kwargs}


@pytest.fixture(scope="module")
def expert_cli(tmp_path_factory):
    """The expert as a policy through the CLI, 2 spawned workers, 2 report episodes."""
    out = tmp_path_factory.mktemp("eval") / "expert.json"
    r = run_tool("eval", "--policy-factory", "dmpel_sim.evaluate:ExpertPolicy", "--suite", SUITE, "--tasks", TASK,
                 "--split", "report", "--episodes", 2, "--workers", 2, "--out", out)
    assert r.returncode == 0, r.stderr
    return json.loads(out.read_text()), out


def test_expert_succeeds_through_cli(expert_cli):
    rep, out = expert_cli
    assert not os.path.exists(str(out) + ".tmp")
    assert rep["format"] == "dmpel.eval"
    assert (rep["suite"], rep["split"], rep["episodes_per_task"], rep["max_steps"]) == (SUITE, "report", 2, 280)
    (task,) = rep["tasks"]
    assert (task["task_id"], task["slot"], task["instruction"]) == (TASK, 0, INSTRUCTION)
    assert [e["init_state"] for e in task["episodes"]] == [25, 26]
    # the expert solves libero_object from its fixed states (README: 400/400)
    assert task["success_rate"] == 1.0
    assert all(0 < e["steps"] < 280 for e in task["episodes"])
    assert "coefficients" not in rep  # no router, nothing asked


def test_same_result_with_one_worker(expert_cli, tmp_path):
    from dmpel_sim.evaluate import evaluate

    rep = evaluate(SUITE, [TASK], "report", 2, {"kind": "factory", "target": "dmpel_sim.evaluate:ExpertPolicy"},
                   "expert", str(tmp_path / "e.json"), workers=1)
    assert rep["tasks"][0]["episodes"] == expert_cli[0]["tasks"][0]["episodes"]


def test_zero_policy_fails(tmp_path):
    from dmpel_sim.evaluate import evaluate

    rep = evaluate(SUITE, [TASK], "selection", 2, _factory("ZeroPolicy"), "zero", str(tmp_path / "z.json"),
                   workers=1, max_steps=25)
    (task,) = rep["tasks"]
    assert task["success_rate"] == 0.0
    assert [(e["init_state"], e["success"], e["steps"]) for e in task["episodes"]] == [(0, False, 25), (1, False, 25)]
    assert json.loads((tmp_path / "z.json").read_text()) == rep


def test_runtime_inputs_video_and_coefficients(tmp_path):
    """What a dmpel_py.Policy receives: the demos' instruction, the slot, 128x128 RGB images, joint/gripper."""
    from dmpel_sim.evaluate import evaluate

    RECORDED.clear()
    steps = 3
    rep = evaluate(SUITE, [TASK], "report", 1, _factory("RecordingRuntime"), "rec", str(tmp_path / "r.json"),
                   slots=[4], workers=1, max_steps=steps, video_dir=str(tmp_path / "video"), record_coefficients=True)
    (p,) = RECORDED
    assert p.resets == [(INSTRUCTION, 4)]
    assert len(p.calls) == steps
    for agent, eye, joint, grip in p.calls:
        assert agent.shape == eye.shape == (128, 128, 3) and agent.dtype == eye.dtype == np.uint8
        assert agent.std() > 5 and eye.std() > 5 and not np.array_equal(agent, eye)
        assert joint.shape == (7,) and joint.dtype == np.float32
        assert grip.shape == (2,) and grip.dtype == np.float32
    # OpenGL convention, as the demos store it: the table (bottom of the scene) is in the first rows
    assert not np.array_equal(p.calls[0][0], p.calls[0][0][::-1])
    assert rep["coefficients"] == {"task_id": TASK, "init_state": 25,
                                   "steps": [[float(k * i) for i in range(6)] for k in range(1, steps + 1)]}
    video = rep["tasks"][0]["video"]
    assert os.path.exists(video)
    if video.endswith(".mp4"):
        import cv2

        cap = cv2.VideoCapture(video)
        n = 0
        while cap.read()[0]:
            n += 1
        assert n == steps + 1
    else:
        assert len(os.listdir(video)) == steps + 1


def test_png_writer(tmp_path):
    import zlib

    from dmpel_sim.evaluate import _png_bytes

    img = np.random.default_rng(0).integers(0, 256, (5, 7, 3), dtype=np.uint8)
    data = _png_bytes(img)
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    idat = data.index(b"IDAT")
    n = int.from_bytes(data[idat - 4:idat], "big")
    raw = zlib.decompress(data[idat + 4:idat + 4 + n])
    rows = np.frombuffer(raw, dtype=np.uint8).reshape(5, 1 + 7 * 3)
    assert (rows[:, 0] == 0).all()
    assert np.array_equal(rows[:, 1:].reshape(5, 7, 3), img)


@pytest.mark.parametrize(
    "args, needle",
    [
        (["--suite", "libero_nope"], "libero_nope"),
        (["--split", "test"], "test"),
        (["--tasks", "12"], "12"),
        (["--episodes", "26"], "26"),
        (["--slots", "0,1"], "--slots"),
        (["--policy", "/nonexistent/ckpt"], "/nonexistent/ckpt"),
        (["--policy", "EMPTY"], "policy.json"),
    ],
)
def test_eval_errors(tmp_path, args, needle):
    opts = {"--suite": SUITE, "--tasks": "0", "--split": "report", "--episodes": "1",
            "--policy-factory": "dmpel_sim.evaluate:ExpertPolicy"}
    it = iter(args)
    for k in it:
        v = next(it)
        if k == "--policy":
            opts.pop("--policy-factory")
            v = str(tmp_path) if v == "EMPTY" else v
        opts[k] = v
    out = tmp_path / "out.json"
    flat = [x for kv in opts.items() for x in kv]
    r = run_tool("eval", *flat, "--out", out, "--workers", 1)
    _one_error_line(r, needle)
    assert not out.exists() and not os.path.exists(str(out) + ".tmp")
