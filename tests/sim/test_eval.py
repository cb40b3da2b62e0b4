"""Closed-loop evaluation harness (`tools/dmpel-sim eval`, dmpel_sim/evaluate.py).

The harness is tested with in-process Python policies: the scripted expert must
succeed and a zero policy must fail, which a broken harness (wrong init state,
no success check, actions not applied) would not reproduce.  The Rust policy
module is tested when it is installed and a checkpoint is at hand.
"""

import json
import os
from pathlib import Path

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


class MovingRecorder:
    """Harness policy that moves the hand down and sideways and records, at every step,
    the observation it is given and the simulator state it acts in."""

    cameras = True

    def __init__(self):
        self.seen = []
        RECORDED.append(self)

    def begin(self, env, task, instruction, slot):
        self.env = env

    def act(self, obs):
        self.seen.append((obs["agentview_image"].copy(), obs["robot0_eye_in_hand_image"].copy(),
                          obs["robot0_joint_pos"].copy(), self.env.sim.get_state().flatten().copy()))
        return np.array([0.5, 0.3, -0.5, 0, 0, 0, -1.0])

    def coefficients(self):
        return None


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
    # the outcome: the object was lifted and ended in the basket; a success has no failure class
    assert all(e["lift_m"] > 0.03 and e["to_target_m"] < 0.1 and "failure" not in e for e in task["episodes"])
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
    # a policy that does not move never lifts the object
    assert all(e["failure"] == "not-lifted" and e["lift_m"] < 0.03 for e in task["episodes"])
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


def test_the_policy_sees_the_state_it_acts_in(tmp_path):
    """Every frame the harness passes is the render of the state the policy then acts in,
    as the demos are rendered (rollout.render_states), pixel for pixel, and the joints are
    that state's: robosuite's own step observation shows the previous step's frames."""
    from dmpel_sim.evaluate import evaluate
    from dmpel_sim.generate import _task_env
    from dmpel_sim.rollout import render_states

    RECORDED.clear()
    evaluate(SUITE, [TASK], "report", 1, _factory("MovingRecorder"), "rec", str(tmp_path / "m.json"),
             workers=1, max_steps=8)
    (p,) = RECORDED
    assert len(p.seen) == 8
    env, _, _ = _task_env(SUITE, TASK)
    demo = render_states(env, np.stack([s for *_, s in p.seen]))
    moved = 0
    for t, (agent, eye, joint, _) in enumerate(p.seen):
        np.testing.assert_array_equal(agent, demo["agentview_rgb"][t], err_msg=f"agentview, step {t}")
        np.testing.assert_array_equal(eye, demo["eye_in_hand_rgb"][t], err_msg=f"eye-in-hand, step {t}")
        np.testing.assert_allclose(joint, demo["joint_states"][t], atol=1e-9)
        if t:
            moved += not np.array_equal(demo["eye_in_hand_rgb"][t], demo["eye_in_hand_rgb"][t - 1])
    assert moved >= 6, "the hand moves, so consecutive frames differ (a one-step lag would show)"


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


# ----------------------------------------------------------------- the Rust policy (dmpel_py)


def _binary(name):
    from conftest import ROOT

    roots = [ROOT / "target"]
    if os.environ.get("CARGO_TARGET_DIR"):
        roots.insert(0, Path(os.environ["CARGO_TARGET_DIR"]))
    for root in roots:
        for p in (root / "release" / name, root / "debug" / name):
            if p.is_file() and os.access(p, os.X_OK):
                return p
    return None


def _have_module():
    try:
        import dmpel_py  # noqa: F401
    except ImportError:
        return False
    return True


@pytest.fixture(scope="module")
def tiny_checkpoint(generated, tmp_path_factory):
    """A pretrained checkpoint from the session's 2 generated demos: convert, then 1 epoch from scratch."""
    import subprocess

    out_dir, _, _ = generated
    work = tmp_path_factory.mktemp("ckpt")
    r = subprocess.run([str(_binary("dmpel-data")), "convert", str(out_dir), "-o", str(work / "prepared")],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    r = subprocess.run([str(_binary("dmpel-learn")), "pretrain", "--demos-report", str(out_dir / f"{SUITE}_report.json"),
                        "--prepared", str(work / "prepared"), "--epochs", "1", "--batch", "8", "-o", str(work / "ckpt")],
                       capture_output=True, text=True, timeout=1200)
    assert r.returncode == 0, r.stderr
    return work / "ckpt"


needs_runtime = pytest.mark.skipif(
    not _have_module() or _binary("dmpel-data") is None or _binary("dmpel-learn") is None,
    reason="needs the dmpel_py module (tools/dmpel-sim setup) and target/{release,debug}/dmpel-{data,learn}",
)


@needs_runtime
def test_policy_module(tiny_checkpoint):
    import dmpel_py

    p = dmpel_py.Policy(str(tiny_checkpoint))
    assert p.submodules == ["vision", "text", "state", "fusion", "temporal", "head"]
    with pytest.raises(RuntimeError, match="reset"):
        p.act(np.zeros((128, 128, 3), np.uint8), np.zeros((128, 128, 3), np.uint8), np.zeros(7), np.zeros(2))
    rng = np.random.default_rng(0)
    frames = [(rng.integers(0, 256, (128, 128, 3), dtype=np.uint8), rng.integers(0, 256, (128, 128, 3), dtype=np.uint8))
              for _ in range(3)]
    runs = []
    for _ in range(2):  # reset() starts the episode afresh: the same inputs give the same actions
        p.reset(INSTRUCTION, 0)
        runs.append([p.act(a, e, np.full(7, 0.1), np.full(2, 0.02)) for a, e in frames])
    for a in runs[0]:
        assert a.shape == (7,) and a.dtype == np.float32 and np.all(np.isfinite(a))
    assert all(np.array_equal(x, y) for x, y in zip(*runs))
    assert p.last_coefficients() is None  # a pretrained policy has no router
    r = p.last_router_input()  # computed for every policy: what a router would read
    assert r.ndim == 1 and r.dtype == np.float32 and np.all(np.isfinite(r))
    with pytest.raises(ValueError, match="uint8"):
        p.act(frames[0][0].astype(np.float32), frames[0][1], np.zeros(7), np.zeros(2))
    with pytest.raises(ValueError, match="joint"):
        p.act(frames[0][0], frames[0][1], np.zeros(6), np.zeros(2))
    with pytest.raises(RuntimeError, match="neither a lifelong checkpoint"):
        dmpel_py.Policy(str(tiny_checkpoint.parent))


@needs_runtime
def test_eval_with_checkpoint(tiny_checkpoint, tmp_path):
    out = tmp_path / "eval.json"
    r = run_tool("eval", "--policy", tiny_checkpoint, "--suite", SUITE, "--tasks", TASK, "--split", "selection",
                 "--episodes", 1, "--workers", 1, "--max-steps", 5, "--record-coefficients", "--out", out)
    assert r.returncode == 0, r.stderr
    rep = json.loads(out.read_text())
    assert rep["policy"] == str(tiny_checkpoint) and rep["max_steps"] == 5
    (task,) = rep["tasks"]
    assert task["instruction"] == INSTRUCTION
    # one epoch on two demos does not solve the task in 5 steps
    (ep,) = task["episodes"]
    assert {k: ep[k] for k in ("init_state", "success", "steps")} == {"init_state": 0, "success": False, "steps": 5}
    # how it ended: 5 steps do not lift the object
    assert ep["failure"] == "not-lifted" and ep["lift_m"] < 0.03 and ep["closes"] >= 0
    assert "coefficients" not in rep  # no router in a pretrained checkpoint


@needs_runtime
def test_lifelong_run_evaluates_through_the_harness(generated, tiny_checkpoint, tmp_path):
    """dmpel-learn lifelong (DMPEL, 1 epoch) with --sim tools/dmpel-sim: closed-loop selection and report
    evaluations run through this harness, and the router coefficients of a real checkpoint are recorded."""
    import subprocess

    from conftest import TOOL

    out_dir, _, _ = generated
    prepared = tiny_checkpoint.parent / "prepared"
    caches = tmp_path / "caches"
    r = subprocess.run([str(_binary("dmpel-data")), "cache-embeddings", "--weights", str(tiny_checkpoint), str(prepared),
                        "--cache-dir", str(caches)], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    run = tmp_path / "run"
    steps = 6
    r = subprocess.run([str(_binary("dmpel-learn")), "lifelong", "--demos-report", str(out_dir / f"{SUITE}_report.json"),
                        "--prepared", str(prepared), "--caches", str(caches), "--pretrained", str(tiny_checkpoint),
                        "--method", "dmpel", "--epochs", "1", "--batch", "8", "--selection", "closed-loop",
                        "--eval-every", "1", "--sim", str(TOOL), "--sim-workers", "1", "--selection-episodes", "1",
                        "--report-episodes", "1", "--max-steps", str(steps), "-o", str(run),
                        "--render-meshes", "original"],
                       capture_output=True, text=True, timeout=1200)
    assert r.returncode == 0, r.stderr
    # the demos record simplified meshes: evaluating on LIBERO's own is allowed, and warned about
    assert "warning: the demos were rendered with simplified meshes and the evaluation draws original" in r.stderr
    rep = json.loads((run / "task-00" / "eval-report.json").read_text())
    assert rep["render_meshes"] == "original" and rep["render_mesh_settings"] is None
    assert rep["split"] == "report" and rep["tasks"][0]["episodes"][0]["init_state"] == 25
    coeffs = rep["coefficients"]
    assert (coeffs["task_id"], coeffs["init_state"]) == (TASK, 25)
    assert len(coeffs["steps"]) == steps
    # one expert per sub-module after the first task: (M, D) = (6, 1)
    assert all(len(c) == 6 and all(np.isfinite(c)) for c in coeffs["steps"])
    results = json.loads((run / "results.json").read_text())
    assert results["selection"]["source"] == "closed-loop"


@needs_runtime
def test_openloop_against_the_module(generated, tiny_checkpoint, tmp_path):
    """`openloop` feeds a demo's recorded observations to the policy; its per-dimension MSE matches the
    actions dmpel_py gives for the same observations, and r2 / spread follow from them."""
    import h5py
    import dmpel_py

    _, demo_file, _ = generated
    out = tmp_path / "openloop.json"
    r = run_tool("openloop", "--policy", tiny_checkpoint, "--demos", demo_file, "--episodes", 1, "--out", out)
    assert r.returncode == 0, r.stderr
    assert "gripper" in r.stdout
    rep = json.loads(out.read_text())
    assert rep["format"] == "dmpel.openloop" and rep["episodes"] == 1 and rep["instruction"] == INSTRUCTION
    with h5py.File(demo_file, "r") as f:
        g = f["data/demo_0"]
        acts = g["actions"][:].astype(np.float32).astype(np.float64)  # the tool's precision
        obs = {k: g[f"obs/{k}"][:] for k in ("agentview_rgb", "eye_in_hand_rgb", "joint_states", "gripper_states")}
    p = dmpel_py.Policy(str(tiny_checkpoint))
    p.reset(INSTRUCTION, 0)
    pred = np.stack([p.act(obs["agentview_rgb"][t], obs["eye_in_hand_rgb"][t], obs["joint_states"][t].astype(np.float32),
                           obs["gripper_states"][t].astype(np.float32)) for t in range(len(acts))]).astype(np.float64)
    assert rep["steps"] == len(acts)
    np.testing.assert_allclose(rep["mse"], ((pred - acts) ** 2).mean(0), rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(rep["var"], acts.var(0), rtol=1e-9)
    for m, v, q, s, sd in zip(rep["mse"], rep["var"], rep["r2"], rep["spread"], pred.std(0)):
        if v > 1e-12:
            assert abs(q - (1 - m / v)) < 1e-9 and abs(s - sd / np.sqrt(v)) < 1e-9
    assert abs(rep["gripper_sign"] - (np.sign(pred[:, -1]) == np.sign(acts[:, -1])).mean()) < 1e-12
    g = rep["gripper_timing"]
    assert g["near_switch"] + g["elsewhere"] == int((np.sign(pred[:, -1]) != np.sign(acts[:, -1])).sum())


def test_gripper_timing_splits_the_wrong_sign_steps():
    """A grasp 2 steps late counts near the switch, an opening mid-carry elsewhere; each demo switch is
    matched to the policy's nearest switch in the same direction; a switch the policy never makes has no lag."""
    from dmpel_sim.openloop import gripper_timing

    true = np.array([-1.0] * 10 + [1.0] * 20 + [-1.0] * 5)
    pred = np.array([-1.0] * 12 + [1.0] * 8 + [-1.0] * 2 + [1.0] * 8 + [-1.0] * 5)
    flat = np.array([-1.0] * 8 + [1.0] * 4)  # a second demo: closes at 8, the policy never does
    g = gripper_timing(np.concatenate([pred, -np.ones(12)]), np.concatenate([true, flat]), [35, 12])
    assert (g["near_switch"], g["elsewhere"]) == (2 + 4, 2)
    assert g["demo_switches"] == 3 and g["lags"] == [2, 0, None]
    assert g["mean_lag"] == 1.0 and g["mean_abs_lag"] == 1.0


@needs_runtime
def test_openloop_errors(generated, tiny_checkpoint, tmp_path):
    import h5py
    import shutil

    _, demo_file, _ = generated
    broken = tmp_path / "broken.hdf5"
    shutil.copy(demo_file, broken)
    with h5py.File(broken, "a") as f:
        del f["data/demo_0/obs/joint_states"]
    out = tmp_path / "openloop.json"
    r = run_tool("openloop", "--policy", tiny_checkpoint, "--demos", broken, "--out", out)
    _one_error_line(r, "data/demo_0/obs/joint_states")
    assert str(broken) in r.stderr and not out.exists()
    r = run_tool("openloop", "--policy", tmp_path / "nope", "--demos", demo_file)
    _one_error_line(r, "nope")
