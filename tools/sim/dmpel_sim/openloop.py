"""Open-loop check of a policy checkpoint on recorded demonstrations (no simulator).

Each demo's recorded observations (both cameras, joint and gripper states) are fed to
the policy one step at a time, exactly as `eval` feeds the simulator's (the dmpel_py
module: frozen encoders on the raw frames, T-step context, router, likeliest GMM mode),
and its actions are compared with the demo's:

  mse[d]   mean squared error of action dimension d
  r2[d]    1 - mse[d] / var[d], var = the demos' own variance of that dimension
           (0: no better than always answering the demos' mean action)
  spread[d] std of the predicted actions over all steps / std of the demo actions
           (near 0: the policy answers the same action whatever it sees)
  gripper_sign  fraction of steps whose predicted gripper command has the demo's sign
           (LIBERO's gripper: -1 open, +1 close; the last action dimension)
  gripper_timing  where the wrong-sign steps are: within SWITCH_WINDOW steps of a demo
           switch (open→close or close→open: a grasp or release early or late) or
           elsewhere (a switch the demo does not make, e.g. an opening mid-carry), and
           per demo switch the lag of the policy's nearest switch in the same direction
           (steps, + late; None when it makes none within SWITCH_SEARCH steps)

A policy that reaches a low training NLL but has r2 ≈ 0 and spread ≈ 0 has learned an
action distribution that ignores its inputs; closed-loop success will be 0 then.
"""

import json
import os

import numpy as np

from .errors import SimError
from .render_meshes import RenderMeshes

CAMERAS = ("agentview_rgb", "eye_in_hand_rgb")
STATES = ("joint_states", "gripper_states")
DIMS = ("x", "y", "z", "roll", "pitch", "yaw", "gripper")
SWITCH_WINDOW = 5    # wrong-sign steps this close to a demo switch count as timing
SWITCH_SEARCH = 30   # how far a demo switch looks for the policy's matching switch


def _switches(sign):
    """(step, direction) of every sign change of one episode's gripper commands."""
    return [(t, int(sign[t])) for t in range(1, len(sign)) if sign[t] != sign[t - 1]]


def gripper_timing(pred, true, lengths):
    """The wrong-sign steps split into near a demo switch and elsewhere, and each demo
    switch's lag to the policy's nearest switch in the same direction."""
    near = elsewhere = 0
    lags = []
    at = 0
    for n in lengths:
        ps, ts = np.sign(pred[at:at + n]), np.sign(true[at:at + n])
        demo, policy = _switches(ts), _switches(ps)
        for t in np.nonzero(ps != ts)[0]:
            if any(abs(int(t) - s) < SWITCH_WINDOW for s, _ in demo):
                near += 1
            else:
                elsewhere += 1
        for s, d in demo:
            cands = [p - s for p, pd in policy if pd == d and abs(p - s) <= SWITCH_SEARCH]
            lags.append(min(cands, key=abs) if cands else None)
        at += n
    found = [lag for lag in lags if lag is not None]
    return {
        "window": SWITCH_WINDOW,
        "near_switch": near,
        "elsewhere": elsewhere,
        "demo_switches": len(lags),
        "lags": lags,
        "mean_lag": float(np.mean(found)) if found else None,
        "mean_abs_lag": float(np.mean(np.abs(found))) if found else None,
    }


def _demo_order(name):
    """demo_2 before demo_10; other names after, alphabetically."""
    tail = name.rsplit("_", 1)[-1]
    return (0, int(tail), "") if tail.isdigit() else (1, 0, name)


def _open_demos(path, episodes):
    """The open file, its instruction and the demos to replay, every needed key checked."""
    import h5py

    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise SimError(f"{path}: not an HDF5 file ({e})")
    try:
        if "data" not in f:
            raise SimError(f"{path}: no `data` group (not a LIBERO demo file)")
        data = f["data"]
        try:
            instruction = json.loads(data.attrs["problem_info"])["language_instruction"]
        except (KeyError, ValueError) as e:
            raise SimError(f"{path}: `data` attribute `problem_info` has no language_instruction ({e})")
        names = sorted(data.keys(), key=_demo_order)[:episodes]
        if not names:
            raise SimError(f"{path}: `data` holds no demo")
        for name in names:
            for key in ("actions",) + tuple(f"obs/{k}" for k in CAMERAS + STATES):
                if key not in data[name]:
                    raise SimError(f"{path}: `data/{name}/{key}` is missing")
    except BaseException:
        f.close()
        raise
    return f, instruction, names


def demo_render_meshes(data, path):
    """The render a demo file records (env_args' render_meshes); LIBERO's own files,
    which have no such key, were rendered with the original meshes."""
    try:
        env_args = json.loads(data.attrs["env_args"]) if "env_args" in data.attrs else {}
    except ValueError as e:
        raise SimError(f"{path}: `data` attribute `env_args` is not JSON ({e})")
    return RenderMeshes.parse(env_args.get("render_meshes", RenderMeshes.ORIGINAL.value))


def openloop(policy_dir, demo_file, episodes=None, slot=0, t_syn=1, top_k=None, render_meshes=None, action=None):
    """The open-loop report (a dict, format `dmpel.openloop`)."""
    import dmpel_py

    if not os.path.isdir(policy_dir):
        raise SimError(f"{policy_dir}: no such checkpoint folder")
    f, instruction, names = _open_demos(demo_file, episodes)
    with f:
        recorded = demo_render_meshes(f["data"], demo_file)
        if render_meshes is not None and recorded is not render_meshes:
            raise SimError(f"{demo_file}: `data` attribute `env_args` records render_meshes={recorded}, "
                           f"not {render_meshes}")
        try:
            policy = dmpel_py.Policy(policy_dir, t_syn, top_k, **({"action": action} if action else {}))
        except RuntimeError as e:
            raise SimError(f"{policy_dir}: {e}")
        pred, true, lengths = [], [], []
        for name in names:  # one demo's frames in memory at a time
            g = f["data"][name]
            obs = {k: g[f"obs/{k}"][:] for k in CAMERAS + STATES}
            a = g["actions"][:].astype(np.float32)
            policy.reset(instruction, int(slot))
            for t in range(len(a)):
                pred.append(policy.act(
                    np.ascontiguousarray(obs["agentview_rgb"][t], dtype=np.uint8),
                    np.ascontiguousarray(obs["eye_in_hand_rgb"][t], dtype=np.uint8),
                    np.asarray(obs["joint_states"][t], dtype=np.float32),
                    np.asarray(obs["gripper_states"][t], dtype=np.float32),
                ))
            true.append(a)
            lengths.append(len(a))
    pred = np.stack(pred).astype(np.float64)
    true = np.concatenate(true).astype(np.float64)
    if pred.shape != true.shape:
        raise SimError(f"{demo_file}: actions have {true.shape[1]} dimensions, the policy answers {pred.shape[1]}")
    mse = ((pred - true) ** 2).mean(axis=0)
    var = true.var(axis=0)
    tiny = 1e-12
    r2 = np.where(var > tiny, 1.0 - mse / np.maximum(var, tiny), 0.0)
    spread = np.where(var > tiny, pred.std(axis=0) / np.sqrt(np.maximum(var, tiny)), 0.0)
    dims = DIMS if true.shape[1] == len(DIMS) else tuple(str(i) for i in range(true.shape[1]))
    gripper_sign = float((np.sign(pred[:, -1]) == np.sign(true[:, -1])).mean())
    return {
        "format": "dmpel.openloop",
        "policy": policy_dir,
        "demos": demo_file,
        "instruction": instruction,
        "render_meshes": recorded.value,
        "action": action or "mode",
        "episodes": len(names),
        "steps": int(true.shape[0]),
        "dims": list(dims),
        "mse": mse.tolist(),
        "var": var.tolist(),
        "r2": r2.tolist(),
        "spread": spread.tolist(),
        "gripper_sign": gripper_sign,
        "gripper_timing": gripper_timing(pred[:, -1], true[:, -1], lengths),
    }


def format_table(rep):
    lines = [f"{rep['policy']} on {rep['episodes']} demos ({rep['steps']} steps) of {rep['demos']}",
             f"{'dim':>8} {'mse':>9} {'var':>9} {'r2':>7} {'spread':>7}"]
    for i, d in enumerate(rep["dims"]):
        lines.append(f"{d:>8} {rep['mse'][i]:9.4f} {rep['var'][i]:9.4f} {rep['r2'][i]:7.3f} {rep['spread'][i]:7.3f}")
    lines.append(f"gripper sign right on {100 * rep['gripper_sign']:.1f}% of steps")
    g = rep["gripper_timing"]
    lag = "none matched" if g["mean_lag"] is None else f"mean lag {g['mean_lag']:+.1f} steps (|lag| {g['mean_abs_lag']:.1f})"
    lines.append(f"wrong-sign steps: {g['near_switch']} within {g['window']} steps of a demo switch, "
                 f"{g['elsewhere']} elsewhere; {g['demo_switches']} demo switches, {lag}")
    return "\n".join(lines)
