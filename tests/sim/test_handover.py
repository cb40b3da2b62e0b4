"""Handover demos (`generate --policy`): the policy drives, the expert takes over, and only
the expert's part is recorded; `--base` puts the base file's demos first."""

import json

import h5py
import numpy as np
import pytest

from conftest import DEMOS, SUITE, TASK, run_tool


class Drift:
    """A harness policy that only moves the hand sideways and up, gripper open: it never
    touches an object, so its end state is the fresh placement with the hand moved."""

    cameras = False

    def begin(self, env, task, instruction, slot):
        self.slot = slot

    def act(self, obs):
        return np.array([0.0, 0.4, 0.4, 0.0, 0.0, 0.0, -1.0])

    def coefficients(self):
        return None


def _generate(out, policy_target, steps, base=None, demos=1, max_attempts=None):
    from dmpel_sim.generate import generate
    from dmpel_sim.handover import HandoverRange

    return generate(SUITE, str(TASK), demos, str(out), seed=0, workers=1, max_attempts=max_attempts,
                    policy={"kind": "factory", "target": policy_target, "kwargs": {}},
                    handover=HandoverRange(steps, steps), base=None if base is None else str(base))


def test_the_demo_starts_where_the_policy_left_and_follows_the_base_demos(generated, tmp_path):
    base_dir, base_path, _ = generated
    out = tmp_path / "aggregated"
    report = _generate(out, "test_handover:Drift", 15, base=base_dir)
    (entry,) = report["tasks"]
    assert entry["base_demos"] == DEMOS and entry["demos_written"] == 1
    assert entry["handover_stops"] == {"steps": 1, "lifted": 0, "solved": 0}
    assert entry["handover_steps"] == [{"step": 15, "stop": "steps"}]
    with h5py.File(out / base_path.name, "r") as f, h5py.File(base_path, "r") as b:
        data = f["data"]
        assert data.attrs["num_demos"] == DEMOS + 1
        assert sorted(data.keys()) == sorted(f"demo_{i}" for i in range(DEMOS + 1))
        for i in range(DEMOS):  # the base demos first, as they were
            np.testing.assert_array_equal(data[f"demo_{i}/actions"][()], b[f"data/demo_{i}/actions"][()])
            np.testing.assert_array_equal(data[f"demo_{i}/obs/agentview_rgb"][()],
                                          b[f"data/demo_{i}/obs/agentview_rgb"][()])
        assert data.attrs["total"] == sum(data[f"demo_{i}/actions"].shape[0] for i in range(DEMOS + 1))
        env_args = json.loads(data.attrs["env_args"])
        assert env_args["handover"]["steps"] == "15-15" and env_args["handover"]["slot"] == 0
        assert env_args["base"]["demos"] == DEMOS
        new = data[f"demo_{DEMOS}"]
        # seed 0, attempt 0: the same fresh placement as the base's demo_0, which the
        # expert started from after settling; the policy moved the hand 15 steps up and
        # sideways and touched nothing, and the recorded demo starts there
        start = b["data/demo_0/obs/ee_pos"][0]
        moved = new["obs/ee_pos"][0] - start
        assert moved[1] > 0.03 and moved[2] > 0.03, moved
        np.testing.assert_allclose(new["obs/object_poses"][0], b["data/demo_0/obs/object_poses"][0], atol=2e-3)
        # the expert's actions from there: it comes back down towards the object, gripper open
        acts = new["actions"][()]
        assert acts[1:10, 2].mean() < 0 and np.all(acts[:10, -1] < 0)
    with h5py.File(base_path, "r") as b:  # the base file is only read
        assert b["data"].attrs["num_demos"] == DEMOS


def test_an_attempt_the_policy_lifts_first_writes_nothing(tmp_path):
    """The expert as the policy, handing over after 300 steps: it lifts the object long
    before, so the attempt ends there and no demo is written (the open-handed expert would
    drop it); the report counts it."""
    from dmpel_sim.errors import SimError

    out = tmp_path / "lifted"
    with pytest.raises(SimError, match="fewer than 1 demos"):
        _generate(out, "dmpel_sim.evaluate:ExpertPolicy", 300, max_attempts=1)
    report = json.loads((out / f"{SUITE}_report.json").read_text())
    (entry,) = report["tasks"]
    assert entry["demos_written"] == 0 and entry["attempts"] == 1
    assert entry["handover_stops"] == {"steps": 0, "lifted": 1, "solved": 0}


def test_handover_refusals(generated, tmp_path):
    base_dir, _, _ = generated
    r = run_tool("generate", "--suite", SUITE, "--tasks", TASK, "--demos", 1, "-o", base_dir,
                 "--base", base_dir, "--policy", base_dir)
    assert r.returncode != 0
    assert "policy checkpoint" in r.stderr, r.stderr  # the folder holds demos, not a checkpoint
    r = run_tool("generate", "--suite", SUITE, "--tasks", TASK, "--demos", 1, "-o", tmp_path / "x",
                 "--slots", 0)
    assert r.returncode != 0 and "--slots and --action" in r.stderr, r.stderr
    r = run_tool("generate", "--suite", SUITE, "--tasks", TASK, "--demos", 1, "-o", base_dir, "--base", base_dir)
    assert r.returncode != 0 and "is the output folder" in r.stderr, r.stderr
    r = run_tool("generate", "--suite", SUITE, "--tasks", TASK, "--demos", 1, "-o", tmp_path / "y",
                 "--base", tmp_path / "empty-nonexistent")
    assert r.returncode != 0 and "no such folder" in r.stderr, r.stderr
    assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists()


def test_handover_range_parsing():
    from dmpel_sim.errors import SimError
    from dmpel_sim.handover import HandoverRange

    h = HandoverRange.parse("10-70")
    assert (h.lo, h.hi) == (10, 70) and str(h) == "10-70"
    assert {h.draw(s) for s in range(200)} <= set(range(10, 71))
    assert h.draw(5) == h.draw(5)
    assert (HandoverRange.parse("12").lo, HandoverRange.parse("12").hi) == (12, 12)
    for bad in ("a-b", "70-10", "-5"):
        with pytest.raises(SimError, match="--handover"):
            HandoverRange.parse(bad)


def test_take_over_enters_the_phase_the_expert_shows_there(task_info):
    """A fresh expert taking over mid-descent descends (as the running expert does there),
    and one taking over at the start approaches: labels agree with the plain demos'."""
    from dmpel_sim import env as E
    from dmpel_sim.expert import PickPlaceExpert
    from dmpel_sim.rollout import sample_fresh_state

    env, _, _ = E.make_env(task_info, cameras=False)
    text = open(task_info.bddl_path, encoding="utf-8").read()
    try:
        E.set_sim_state(env, sample_fresh_state(env, 1234))
        running = PickPlaceExpert(env, text)
        for _ in range(10):
            env.step(running.act())  # settle
        fresh = PickPlaceExpert(env, text)
        fresh.take_over()
        assert fresh.phase == "approach"
        for _ in range(200):
            env.step(running.act())
            if running.phase == "descend" and running.phase_t >= 3:
                break
        assert running.phase == "descend"
        fresh = PickPlaceExpert(env, text)
        fresh.take_over()
        assert fresh.phase == "descend"
        np.testing.assert_allclose(fresh.grasp_xy, running.grasp_xy, atol=0.01)
        a_fresh, a_running = fresh.act(), running.act()
        assert a_fresh[2] < 0 and a_running[2] < 0 and a_fresh[-1] < 0
    finally:
        env.close()
