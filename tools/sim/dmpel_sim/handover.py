"""Handover demos (`generate --policy`): the policy drives, then the expert takes over.

One round of DAgger-style data collection with a scripted expert. A policy trained on
the expert's demos drifts, in closed loop, into states those demos never visit (the
hand a few centimetres beside the object, the gripper closed on nothing). An attempt
here starts from a fresh placement like any demo, settles, and lets the policy act
for `h` steps, `h` drawn per attempt (seeded) from the handover range; then the
expert takes over from the state the policy left (`PickPlaceExpert.take_over`: it
plans from there and enters the phase its own demos show in that state, so a hand
low beside the object descends to it rather than going back up to hover) and
finishes the task. The demo recorded is the expert's part only: observations from the handover
state on, each with the expert's action, so every label is the expert's and the
first ones answer states the policy itself reached.

An attempt writes nothing when the policy lifts the goal object before its handover
step (the expert starts with an open gripper and would drop it: that label would
teach dropping) or finishes the task itself. Both are counted in the report.
"""

from enum import Enum

import numpy as np

from . import env as E
from .errors import SimError
from .expert import SETTLE_STEPS, Scene, goal_of
from .outcome import LIFTED_M

NOOP = np.array([0, 0, 0, 0, 0, 0, -1.0])


class HandoverStop(Enum):
    """How the policy's part of an attempt ended."""

    STEPS = "steps"    # its handover step came: the expert takes over
    LIFTED = "lifted"  # it lifted the goal object first: nothing is recorded
    SOLVED = "solved"  # it solved the task first: nothing is recorded


class HandoverRange:
    """`LO-HI` policy steps before the expert takes over (inclusive, LO >= 0)."""

    def __init__(self, lo, hi):
        if not 0 <= lo <= hi:
            raise SimError(f"--handover must be LO-HI with 0 <= LO <= HI (got {lo}-{hi})")
        self.lo, self.hi = int(lo), int(hi)

    @staticmethod
    def parse(text):
        lo, sep, hi = str(text).partition("-")
        try:
            return HandoverRange(int(lo), int(hi if sep else lo))
        except ValueError:
            raise SimError(f"--handover must be LO-HI policy steps, e.g. 10-70 (got '{text}')")

    def draw(self, ep_seed):
        rng = np.random.default_rng([ep_seed, 0x48414E44])
        return int(rng.integers(self.lo, self.hi + 1))

    def __str__(self):
        return f"{self.lo}-{self.hi}"


def drive_policy(env, task, bddl_text, init_state, steps, policy, slot):
    """Settle `init_state` (pre-settle, as a fresh placement) and step `policy` for up to
    `steps` control steps, cameras on. Leaves the env where the policy stopped and
    returns (HandoverStop, steps taken); LIFTED means the goal object rose LIFTED_M above
    its settled height."""
    from .evaluate import _action, _task_data

    instruction, _ = _task_data(task)  # cached per worker, as eval reads it
    E.set_cameras(env, False)
    E.reset_env(env)
    obs = E.set_sim_state(env, init_state)
    for k in range(SETTLE_STEPS):
        obs, _, _, _ = env.step(NOOP)
    obs = E.observe(env, bool(policy.cameras))
    _, obj, _ = goal_of(bddl_text)
    scene = Scene(env)
    z0 = float(scene.body_pos(obj)[2])
    policy.begin(env, task, instruction, slot)
    stop = HandoverStop.STEPS
    t = 0
    while t < steps:
        a = _action(policy.act(obs), t)
        obs, _, _, _ = E.step_observed(env, a, bool(policy.cameras))
        t += 1
        if env._check_success():
            stop = HandoverStop.SOLVED
            break
        if float(scene.body_pos(obj)[2]) - z0 > LIFTED_M:
            stop = HandoverStop.LIFTED
            break
    E.set_cameras(env, False)
    return stop, t
