"""The dmpel policy runtime (Rust) for Python: one `Policy` per checkpoint folder.

    p = dmpel_py.Policy("runs/x/dmpel/task-01", t_syn=1, top_k=None, action="mode", seed=0)
    p.reset(instruction, slot)            # at the start of every episode
    a = p.act(agentview, eye_in_hand, joint, gripper)   # (7,) float32

Images are H x W x 3 uint8 arrays exactly as LIBERO's env returns
obs["agentview_image"] and obs["robot0_eye_in_hand_image"] (the orientation
the demos store); joint = obs["robot0_joint_pos"] (7 values), gripper =
obs["robot0_gripper_qpos"] (2 values).  Errors of the runtime arrive as
RuntimeError with the Rust message; bad argument shapes as ValueError.

action says how the 7-d action is read from the policy's Gaussian mixture:
  "mode"          the mean of the likeliest mode (the paper's inference; default)
  "sample"        a mode drawn by the mixture weights (seeded by `seed`, one stream
                  per Policy across its episodes), its mean: the release's sampling
  "gripper-sign"  the gripper at exactly -1/+1 by the sign holding most of the
                  mixture's probability mass, the arm from the mode contributing most
                  of that sign's mass
"""

import numpy as np

from . import _native

__all__ = ["Policy", "ACTIONS"]

ACTIONS = ("mode", "sample", "gripper-sign")


def _image(x, name):
    a = np.asarray(x)
    if a.dtype != np.uint8:
        raise ValueError(f"{name} must be a uint8 array (got {a.dtype})")
    if a.ndim != 3 or a.shape[2] != 3:
        raise ValueError(f"{name} must have shape (H, W, 3) (got {a.shape})")
    return np.ascontiguousarray(a)


def _vector(x, n, name):
    v = np.asarray(x, dtype=np.float32).reshape(-1)
    if v.size != n:
        raise ValueError(f"{name} must have {n} values (got {v.size})")
    return v


class Policy:
    """A loaded checkpoint (policy.safetensors + policy.json) with its episode state."""

    def __init__(self, checkpoint_dir, t_syn=1, top_k=None, action="mode", seed=0):
        if action not in ACTIONS:
            raise ValueError(f"action must be one of {ACTIONS} (got {action!r})")
        self._p = _native.Policy(
            str(checkpoint_dir), int(t_syn), None if top_k is None else int(top_k), str(action), int(seed)
        )

    @property
    def action(self):
        """How actions are read from the mixture: "mode", "sample" or "gripper-sign"."""
        return self._p.action

    def reset(self, instruction, slot):
        """Start an episode: the task instruction (the text the demos recorded) and the lifelong slot."""
        self._p.reset(str(instruction), int(slot))

    def act(self, agentview, eye_in_hand, joint, gripper):
        """One control step; returns the 7-d action as float32."""
        a = _image(agentview, "agentview")
        e = _image(eye_in_hand, "eye_in_hand")
        if a.shape != e.shape:
            raise ValueError(f"agentview {a.shape} and eye_in_hand {e.shape} differ in shape")
        j = _vector(joint, 7, "joint")
        g = _vector(gripper, 2, "gripper")
        out = self._p.act(a.tobytes(), e.tobytes(), a.shape[0], a.shape[1], j.tolist(), g.tolist())
        return np.asarray(out, dtype=np.float32)

    def last_coefficients(self):
        """Router coefficients of the last step, flattened (M, D) row-major; None without a router."""
        c = self._p.last_coefficients()
        return None if c is None else np.asarray(c, dtype=np.float32)

    def last_router_input(self):
        """The standardised router input of the last step (training's router input; computed for every policy); None before an episode's first act()."""
        r = self._p.last_router_input()
        return None if r is None else np.asarray(r, dtype=np.float32)

    @property
    def submodules(self):
        return list(self._p.submodules)

    def __repr__(self):
        return repr(self._p)
