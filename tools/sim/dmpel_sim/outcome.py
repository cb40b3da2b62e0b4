"""How a closed-loop episode ended, from the simulator's privileged state.

`eval` records, per episode, how far the goal object rose above where it rested
after settling (`lift_m`), how far its centre ended from the target's in the
table plane (`to_target_m`), and a class for a failed episode:

  not-lifted   the object never rose LIFTED_M above its start: the grasp failed
               (or the arm never got there)
  dropped      it rose, and at the end it is back below LIFTED_M (fallen out of
               the gripper, or put down off the target)
  held         it rose and is still up at the end (held, never brought down into
               the target)

with `end_lift_m`, its height above the start at the end. From the policy's gripper
commands: `closes`, how many times it switched from open to close, and at the first
of them `first_close_step` and `first_close_offset_m`, the grip site's position minus
the object's centre (world x, y, z): a grasp that closed beside or above the object
shows there, one that never closed has `closes` 0.

The policy never sees any of this; it is for reading failures (tools/sim/README).
"""

import numpy as np

from .expert import NotSolvable, Scene, goal_of

LIFTED_M = 0.03   # a rise above this means the object left the table in the gripper
FAILURES = ("not-lifted", "dropped", "held")


class Outcome:
    """Follows the goal object of one episode; `step()` after every env step. Goals that
    are not one pick-and-place predicate (drawers, stoves) record nothing."""

    @staticmethod
    def of(env, bddl_text):
        try:
            return Outcome(env, bddl_text)
        except NotSolvable:
            return None

    def __init__(self, env, bddl_text):
        _, self.obj, self.target = goal_of(bddl_text)
        self.scene = Scene(env)
        self.z0 = float(self.scene.body_pos(self.obj)[2])
        self.lift = 0.0
        self.end_lift = 0.0
        self.t = 0
        self.closed = False  # the last gripper command (episodes start open)
        self.closes = 0
        self.first_close = None  # (step, offset)

    def step(self, action):
        """After the env stepped `action` (7 values; the last one the gripper, + closes)."""
        obj = self.scene.body_pos(self.obj)
        self.end_lift = float(obj[2]) - self.z0
        self.lift = max(self.lift, self.end_lift)
        closed = float(action[-1]) > 0
        if closed and not self.closed:
            self.closes += 1
            if self.first_close is None:
                grip, _ = self.scene.eef()
                self.first_close = (self.t, grip - obj)
        self.closed = closed
        self.t += 1

    def _target_xy(self):
        """The target body's position, or its region site's centre (In goals)."""
        if self.target in self.scene.owners:
            return self.scene.body_pos(self.target)[:2]
        try:
            return self.scene.site(self.target)[0][:2]
        except KeyError:
            return None

    def record(self, success):
        """The episode's outcome fields (JSON-ready)."""
        out = {"lift_m": round(self.lift, 4), "end_lift_m": round(self.end_lift, 4), "closes": self.closes}
        if self.first_close is not None:
            out["first_close_step"] = self.first_close[0]
            out["first_close_offset_m"] = [round(float(v), 4) for v in self.first_close[1]]
        target = self._target_xy()
        if target is not None:
            d = self.scene.body_pos(self.obj)[:2] - target
            out["to_target_m"] = round(float(np.linalg.norm(d)), 4)
        if not success:
            if self.lift < LIFTED_M:
                out["failure"] = "not-lifted"
            else:
                out["failure"] = "held" if self.end_lift >= LIFTED_M else "dropped"
        return out
