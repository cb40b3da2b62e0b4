"""`bench-render`: what a simulator step costs without cameras, with LIBERO's meshes and
with simplified ones (one or several face budgets), and how far the simplified renders
are from the original ones, all measured in one process on the same states.

For each task: the scripted expert solves fixed initial state 0 without cameras (its
actions and states are recorded); every variant's env is built from the same seed
(physics is then bit-identical, which is checked); then, in interleaved rounds,
  * physics: env.step with cameras off, replaying the actions;
  * step with cameras: env.step with both 128x128 cameras on, replaying the actions;
  * render only: both cameras at each recorded state;
and per variant the mean absolute pixel difference (0-255) of both cameras against the
original renders of the same states.
"""

import statistics
import sys
import time

import numpy as np

from . import env as E
from .errors import SimError
from .render_meshes import DEFAULT_MAX_FACES, DEFAULT_MIN_KEEP, RenderMeshes, Store


def _build(task, kind, budget):
    np.random.seed(0)
    store = Store(*budget) if kind is RenderMeshes.SIMPLIFIED else None
    env, _, _ = E.make_env(task, cameras=True, render_meshes=kind, mesh_store=store)
    E.reset_env(env)
    return env


def drawn_faces(env):
    """Faces of the meshes the cameras draw (geom groups 0-2, alpha > 0)."""
    import mujoco

    m = env.sim.model._model
    n = 0
    for g in range(m.ngeom):
        if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH and m.geom_group[g] <= 2 and m.geom_rgba[g][3] > 0:
            n += int(m.mesh_facenum[m.geom_dataid[g]])
    return n


def _expert_run(env, task):
    from .rollout import run_expert

    text = open(task.bddl_path, "r", encoding="utf-8").read()
    init = E.fixed_init_states(task)[0]
    np.random.seed(1)
    E.reset_env(env)
    res = run_expert(env, text, init, record=True)
    return init, res


def _replay(env, init, actions, cameras):
    from .evaluate import NOOP
    from .expert import SETTLE_STEPS

    np.random.seed(1)
    E.reset_env(env)
    E.set_cameras(env, False)
    E.set_sim_state(env, init)
    for _ in range(SETTLE_STEPS):
        env.step(NOOP)
    E.set_cameras(env, cameras)
    t0 = time.perf_counter()
    for a in actions:
        env.step(a)
    dt = (time.perf_counter() - t0) / max(1, len(actions))
    final = env.sim.get_state().flatten().copy()
    E.set_cameras(env, False)
    return dt, final


def _render(env, states):
    E.set_cameras(env, True)
    imgs, ts = [], []
    for s in states:
        E.set_sim_state(env, s)
        t0 = time.perf_counter()
        env._update_observables(force=True)
        obs = env._get_observations()
        ts.append(time.perf_counter() - t0)
        imgs.append(np.stack([obs["agentview_image"], obs["robot0_eye_in_hand_image"]]))
    E.set_cameras(env, False)
    return float(np.median(ts)), np.stack(imgs)


def bench_task(task, budgets, steps, rounds):
    variants = [("original", RenderMeshes.ORIGINAL, None)] + [
        (f"simplified {b[0]}/{b[1]:g}", RenderMeshes.SIMPLIFIED, b) for b in budgets
    ]
    envs = {name: _build(task, kind, b) for name, kind, b in variants}
    init, res = _expert_run(envs["original"], task)
    actions = res["actions"][:steps]
    states = res["states"][: len(actions)]
    rows = {name: {"physics": [], "step": [], "render": []} for name, _, _ in variants}
    finals, images = {}, {}
    for r in range(rounds):
        for name, _, _ in variants:
            env = envs[name]
            dt, final = _replay(env, init, actions, cameras=False)
            rows[name]["physics"].append(dt)
            finals.setdefault(name, final)
            dt, _ = _replay(env, init, actions, cameras=True)
            rows[name]["step"].append(dt)
            med, imgs = _render(env, states)
            rows[name]["render"].append(med)
            images.setdefault(name, imgs)
    ref = images["original"].astype(np.float64)
    out = []
    for name, kind, b in variants:
        same = bool(np.array_equal(finals[name], finals["original"]))
        diff = np.abs(images[name].astype(np.float64) - ref).mean(axis=(0, 2, 3, 4))  # per camera
        out.append({
            "variant": name,
            "max_faces": b[0] if b else None,
            "min_keep": b[1] if b else None,
            "faces_drawn": drawn_faces(envs[name]),
            "physics_ms": 1000 * statistics.median(rows[name]["physics"]),
            "step_ms": 1000 * statistics.median(rows[name]["step"]),
            "render_ms": 1000 * statistics.median(rows[name]["render"]),
            "pixel_diff_agentview": float(diff[0]),
            "pixel_diff_eye_in_hand": float(diff[1]),
            "physics_identical": same,
        })
    for env in envs.values():
        E.close_env(env)
    base = out[0]["step_ms"]
    for row in out:
        row["step_ratio"] = base / row["step_ms"]
    return {"suite": task.suite, "task": task.index, "name": task.name, "steps": len(actions),
            "rounds": rounds, "rows": out}, images


def format_rows(rep):
    lines = [f"{rep['suite']}[{rep['task']}] {rep['name']}: {rep['steps']} steps x {rep['rounds']} rounds"]
    lines.append(f"{'variant':>22} {'faces':>8} {'physics':>8} {'step+cams':>9} {'render':>7} {'ratio':>6} "
                 f"{'px agent':>8} {'px eye':>7}  physics identical")
    for r in rep["rows"]:
        lines.append(f"{r['variant']:>22} {r['faces_drawn']:8d} {r['physics_ms']:8.1f} {r['step_ms']:9.1f} "
                     f"{r['render_ms']:7.1f} {r['step_ratio']:6.2f} {r['pixel_diff_agentview']:8.2f} "
                     f"{r['pixel_diff_eye_in_hand']:7.2f}  {r['physics_identical']}")
    return "\n".join(lines)


def side_by_side(images, names, path):
    """agentview and eye-in-hand of one state, one column per variant, upright (PNG)."""
    import cv2

    k = images[names[0]].shape[0] // 2
    cols = [np.concatenate([images[n][k, 0][::-1], images[n][k, 1][::-1]], axis=0) for n in names]
    grid = np.concatenate(cols, axis=1)
    grid = cv2.resize(grid, (grid.shape[1] * 2, grid.shape[0] * 2), interpolation=cv2.INTER_NEAREST)
    if not cv2.imwrite(str(path), grid[:, :, ::-1]):
        raise SimError(f"could not write {path}")


def bench_render(specs, budgets=((DEFAULT_MAX_FACES, DEFAULT_MIN_KEEP),), steps=60, rounds=3, out=None,
                 image=None):
    """budgets: (max_faces, min_keep) pairs."""
    import os

    os.environ.setdefault("LP_NUM_THREADS", "1")
    reports = []
    for suite, spec in specs:
        for task in E.resolve_tasks(suite, spec):
            rep, images = bench_task(task, list(budgets), steps, rounds)
            print(format_rows(rep), flush=True)
            reports.append(rep)
            if image and len(reports) == 1:
                names = ["original"] + [f"simplified {b[0]}/{b[1]:g}" for b in budgets]
                side_by_side(images, names, image)
    if out:
        from .hdf5io import write_json_atomic

        write_json_atomic(out, {"format": "dmpel.bench_render", "tasks": reports})
    bad = [r for rep in reports for r in rep["rows"] if not r["physics_identical"]]
    if bad:
        print("error: physics differs from the original model for " + ", ".join(r["variant"] for r in bad),
              file=sys.stderr)
        return 1
    return 0

