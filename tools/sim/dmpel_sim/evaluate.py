"""Closed-loop evaluation of a policy on LIBERO's fixed initial states (`tools/dmpel-sim eval`).

The contract is in pipelines/RUNS.md ("Evaluation contract").  LIBERO's 50
fixed initial states of a task are split: `selection` = states 0..24,
`report` = states 25..49; episode i of a split uses its i-th state.  An
episode loads the state, runs 10 no-op settle steps (not counted; the demos
start after the same settling, see README "Settle steps are not recorded"),
then steps the policy until the task's success predicate holds or the step
limit is reached.

Episodes are spread over spawned worker processes.  Each worker builds one
env per task (reused across that task's episodes) and creates the policy once
(`make_policy(spec)`).  Every episode starts from mj_resetData plus the fixed
state, so results do not depend on the number of workers.

A policy, as the harness sees it, is an object with
  cameras: bool                      does it read camera images?
  begin(env, task, instruction, slot) start an episode
  act(obs) -> 7 floats               one control step from robosuite's obs dict
  coefficients() -> None | 1-d array router coefficients of the last step
`RuntimePolicy` adapts the Rust runtime (`dmpel_py.Policy`) or anything with
its interface (`reset(instruction, slot)`, `act(agentview, eye_in_hand, joint,
gripper)`, `last_coefficients()`).
"""

import importlib
import json
import multiprocessing as mp
import os
import sys
import time
import zlib
from concurrent.futures import ProcessPoolExecutor

import numpy as np

from . import env as E
from .errors import SimError
from .expert import SETTLE_STEPS
from .outcome import FAILURES, Outcome
from .render_meshes import RenderMeshes, render_record

STEP_LIMITS = {
    "libero_object": 280,
    "libero_spatial": 220,
    "libero_goal": 300,
    "libero_10": 520,
    "libero_90": 400,
}
SPLITS = {"selection": 0, "report": 25}
# per episode in the report; those after `steps` come from outcome.py (`failure` on failed ones)
EPISODE_FIELDS = ("init_state", "success", "steps", "lift_m", "end_lift_m", "to_target_m", "closes",
                  "first_close_step", "first_close_offset_m", "failure")
SPLIT_SIZE = 25
NOOP = np.array([0, 0, 0, 0, 0, 0, -1.0])
VIDEO_FPS = 20  # the control frequency


# ----------------------------------------------------------------- policies


class RuntimePolicy:
    """Feeds robosuite observations to a `dmpel_py.Policy`-like object.

    Images are passed as robosuite returns them (H x W x 3 uint8, OpenGL
    convention, as the demos store them); joint = robot0_joint_pos (7),
    gripper = robot0_gripper_qpos (2), both float32."""

    cameras = True

    def __init__(self, policy):
        self.policy = policy

    def begin(self, env, task, instruction, slot):
        self.policy.reset(instruction, int(slot))

    def act(self, obs):
        return self.policy.act(
            np.ascontiguousarray(obs["agentview_image"], dtype=np.uint8),
            np.ascontiguousarray(obs["robot0_eye_in_hand_image"], dtype=np.uint8),
            np.asarray(obs["robot0_joint_pos"], dtype=np.float32),
            np.asarray(obs["robot0_gripper_qpos"], dtype=np.float32),
        )

    def coefficients(self):
        return self.policy.last_coefficients()


class ExpertPolicy:
    """The scripted expert (privileged state) as a policy: a reference for the
    harness itself.  `cameras` only decides whether images are rendered."""

    def __init__(self, cameras=False):
        self.cameras = bool(cameras)
        self.expert = None

    def begin(self, env, task, instruction, slot):
        from .expert import PickPlaceExpert

        with open(task.bddl_path, "r", encoding="utf-8") as fh:
            self.expert = PickPlaceExpert(env, fh.read(), rng=np.random.default_rng(0))
        # the harness has already settled the scene: plan at the first step
        self.expert.phase_t = SETTLE_STEPS - 1

    def act(self, obs):
        if self.expert.done:
            return NOOP.copy()
        return self.expert.act()

    def coefficients(self):
        return None


def _checkpoint_files(path):
    """The files PolicyRuntime::load reads: a lifelong checkpoint (policy.json +
    policy.safetensors) or a pretrained one (config.json)."""
    if not os.path.isdir(path):
        raise SimError(f"policy checkpoint '{path}' is not a directory",
                       hint="pass a checkpoint folder (task-KK/ or final/) holding policy.safetensors and policy.json")
    if not any(os.path.isfile(os.path.join(path, n)) for n in ("policy.json", "config.json")):
        raise SimError(f"policy checkpoint '{path}' has neither policy.json (lifelong) nor config.json (pretrained)",
                       hint="a checkpoint folder (task-KK/ or final/) holds policy.safetensors and policy.json")


def make_policy(spec):
    """Build the harness policy described by `spec` (a JSON-able dict).

    {"kind": "checkpoint", "path": DIR, "t_syn": 1, "top_k": None, "action": None}: the
    Rust runtime through the `dmpel_py` extension module; `action` (mode | sample |
    gripper-sign, default the module's: mode) says how an action is read from the
    mixture, `action_seed` seeds "sample".
    {"kind": "factory", "target": "module:callable", "kwargs": {...}}: an
    in-process Python policy (tests, references); the callable returns a
    harness policy or a `dmpel_py.Policy`-like object."""
    kind = spec.get("kind")
    if kind == "checkpoint":
        _checkpoint_files(spec["path"])
        try:
            import dmpel_py
        except ImportError as exc:
            raise SimError(f"cannot import the policy module dmpel_py: {exc}",
                           hint="run `tools/dmpel-sim setup` to build and install it")
        try:
            p = dmpel_py.Policy(spec["path"], t_syn=int(spec.get("t_syn", 1)), top_k=spec.get("top_k"),
                                **({"action": spec["action"], "seed": int(spec.get("action_seed", 0))}
                                   if spec.get("action") else {}))
        except Exception as exc:  # the Rust error message, as a Python exception
            raise SimError(f"cannot load policy '{spec['path']}': {exc}")
        return RuntimePolicy(p)
    if kind == "factory":
        target = spec.get("target", "")
        mod, _, name = target.partition(":")
        if not mod or not name:
            raise SimError(f"bad policy factory '{target}'", hint="use MODULE:CALLABLE, e.g. dmpel_sim.evaluate:ExpertPolicy")
        try:
            obj = getattr(importlib.import_module(mod), name)
        except (ImportError, AttributeError) as exc:
            raise SimError(f"cannot import policy factory '{target}': {exc}")
        p = obj(**spec.get("kwargs", {}))
        return p if hasattr(p, "begin") else RuntimePolicy(p)
    raise SimError(f"unknown policy kind '{kind}'")


# ----------------------------------------------------------------- workers

_POLICIES = {}
_TASK_DATA = {}


def _worker_init(threads):
    # workers share the cores: one llvmpipe thread each, and the Rust runtime
    # (candle, rayon) gets its share of the cores
    os.environ.setdefault("LP_NUM_THREADS", "1")
    os.environ.setdefault("RAYON_NUM_THREADS", str(threads))
    E._libero()


def _policy(spec):
    key = json.dumps(spec, sort_keys=True)
    if key not in _POLICIES:
        _POLICIES.clear()
        _POLICIES[key] = make_policy(spec)
    return _POLICIES[key]


def _task_data(task):
    """(instruction, fixed init states) of a task, cached per worker.

    The instruction is problem_info's `language_instruction`, the text the
    demos record in data@problem_info (generate.py writes E.problem_info)."""
    key = (task.suite, task.index)
    if key not in _TASK_DATA:
        _TASK_DATA.clear()
        _TASK_DATA[key] = (E.problem_info(task)["language_instruction"], E.fixed_init_states(task))
    return _TASK_DATA[key]


def _action(a, step):
    a = np.asarray(a, dtype=np.float64).reshape(-1)
    if a.shape != (7,):
        raise SimError(f"the policy returned an action of {a.size} values at step {step} (expected 7)")
    if not np.all(np.isfinite(a)):
        raise SimError(f"the policy returned a non-finite action at step {step}: {a.tolist()}")
    return a


def run_episode(job):
    """One episode. job = dict(suite, task, init_state, slot, max_steps, seed, policy, video, record)."""
    from .generate import _task_env
    from .rollout import episode_seed

    env, task, bddl_text = _task_env(job["suite"], job["task"], job.get("render_meshes", "simplified"))
    policy = _policy(job["policy"])
    instruction, states = _task_data(task)
    want_images = bool(policy.cameras or job["video"])
    t0 = time.time()

    np.random.seed(episode_seed(job["seed"], job["suite"], job["task"], job["init_state"]))
    E.set_cameras(env, False)
    E.reset_env(env)
    obs = E.set_sim_state(env, states[job["init_state"]])
    for k in range(SETTLE_STEPS):
        obs, _, _, _ = env.step(NOOP)
    obs = E.observe(env, want_images)  # render only the observation the policy starts from

    outcome = Outcome.of(env, bddl_text)
    where = f"{job['suite']}[{job['task']}] init state {job['init_state']}"
    try:
        policy.begin(env, task, instruction, job["slot"])
    except SimError:
        raise
    except Exception as exc:
        raise SimError(f"the policy failed to start an episode ({where}): {exc}")
    frames = [obs["agentview_image"].copy()] if job["video"] else None
    coeffs = [] if job["record"] else None
    success = False
    steps = 0
    for t in range(job["max_steps"]):
        try:
            a = policy.act(obs)
            c = policy.coefficients() if coeffs is not None else None
        except SimError:
            raise
        except Exception as exc:
            raise SimError(f"the policy failed at step {t} ({where}): {exc}")
        a = _action(a, t)
        if coeffs is not None:
            if c is not None:
                coeffs.append([float(x) for x in np.asarray(c, dtype=np.float64).reshape(-1)])
        obs, _, _, _ = E.step_observed(env, a, want_images)  # this state's frames, as the demos'
        if outcome is not None:
            outcome.step(a)
        steps = t + 1
        if frames is not None:
            frames.append(obs["agentview_image"].copy())
        if env._check_success():
            success = True
            break
    E.set_cameras(env, False)
    out = {"task": job["task"], "init_state": job["init_state"], "success": bool(success), "steps": steps,
           "seconds": time.time() - t0, "instruction": instruction, "name": task.name,
           **(outcome.record(success) if outcome is not None else {})}
    if job["video"]:
        out["video"] = write_video(job["video"], frames)
    if coeffs is not None:
        out["coefficients"] = coeffs
    return out


class _Pool:
    """Runs episodes inline (workers=1) or in a spawn pool; results in job order."""

    def __init__(self, workers):
        self.workers = max(1, int(workers))
        self.pool = None
        if self.workers > 1:
            threads = max(1, (os.cpu_count() or 1) // self.workers)
            self.pool = ProcessPoolExecutor(max_workers=self.workers, mp_context=mp.get_context("spawn"),
                                            initializer=_worker_init, initargs=(threads,))

    def map(self, jobs):
        if self.pool is None:
            return [run_episode(j) for j in jobs]
        from concurrent.futures.process import BrokenProcessPool

        futures = [self.pool.submit(run_episode, j) for j in jobs]
        try:
            return [f.result() for f in futures]
        except BrokenProcessPool:
            raise SimError("an evaluation worker process died (crash or out of memory)",
                           hint="rerun with --workers 1 to see the failure in this process")
        finally:
            for f in futures:
                f.cancel()

    def close(self):
        if self.pool is not None:
            self.pool.shutdown(wait=True, cancel_futures=True)


# ----------------------------------------------------------------- video


def _png_bytes(img):
    """A minimal RGB PNG (8-bit, no filter) with zlib from the standard library."""
    h, w, _ = img.shape
    raw = b"".join(b"\x00" + img[y].tobytes() for y in range(h))

    def chunk(tag, data):
        return len(data).to_bytes(4, "big") + tag + data + zlib.crc32(tag + data).to_bytes(4, "big")

    ihdr = w.to_bytes(4, "big") + h.to_bytes(4, "big") + bytes([8, 2, 0, 0, 0])
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(raw, 6)) + chunk(b"IEND", b"")


def write_video(base, frames):
    """Agentview frames (OpenGL convention) upright as BASE.mp4 (OpenCV from the
    venv) or, without OpenCV, as PNG frames in the folder BASE/.  Written under
    a temporary name and renamed; returns the path."""
    frames = [np.ascontiguousarray(f[::-1]) for f in frames]  # flip to the usual image orientation
    try:
        import cv2
    except ImportError:
        cv2 = None
    if cv2 is not None:
        path = base + ".mp4"
        tmp = base + ".partial.mp4"
        h, w, _ = frames[0].shape
        vw = cv2.VideoWriter(tmp, cv2.VideoWriter_fourcc(*"mp4v"), VIDEO_FPS, (w, h))
        if vw.isOpened():
            for f in frames:
                vw.write(f[:, :, ::-1])  # OpenCV wants BGR
            vw.release()
            os.replace(tmp, path)
            return path
        if os.path.exists(tmp):
            os.remove(tmp)
    tmpdir = base + ".partial"
    os.makedirs(tmpdir, exist_ok=True)
    for i, f in enumerate(frames):
        with open(os.path.join(tmpdir, f"{i:04d}.png"), "wb") as fh:
            fh.write(_png_bytes(f))
    if os.path.isdir(base):
        import shutil

        shutil.rmtree(base)
    os.replace(tmpdir, base)
    return base


# ----------------------------------------------------------------- driver


def _log(msg):
    print(msg, file=sys.stderr, flush=True)


def parse_id_list(spec, what):
    """'0,1,5' or '0-3' -> list of ints, order kept (slots may repeat)."""
    out = []
    for part in str(spec).split(","):
        part = part.strip()
        try:
            if "-" in part:
                a, b = part.split("-", 1)
                lo, hi = int(a), int(b)
                if lo > hi or lo < 0:
                    raise ValueError
                out.extend(range(lo, hi + 1))
            else:
                v = int(part)
                if v < 0:
                    raise ValueError
                out.append(v)
        except ValueError:
            raise SimError(f"bad {what} '{spec}'", hint="use a list of non-negative integers like 0,1,2 or a range like 0-9")
    return out


def evaluate(suite, task_ids, split, episodes, policy_spec, policy_label, out, slots=None, workers=2,
             max_steps=None, seed=0, video_dir=None, record_coefficients=False,
             render_meshes=RenderMeshes.SIMPLIFIED):
    """Run the evaluation and write the `dmpel.eval` JSON to `out` (atomically); returns the report."""
    E.check_suite(suite)
    if split not in SPLITS:
        raise SimError(f"unknown split '{split}'", hint="use selection (init states 0-24) or report (25-49)")
    if not 1 <= episodes <= SPLIT_SIZE:
        raise SimError(f"--episodes must be between 1 and {SPLIT_SIZE} (got {episodes})",
                       hint=f"each split holds {SPLIT_SIZE} of LIBERO's 50 fixed initial states")
    if workers < 1:
        raise SimError(f"--workers must be at least 1 (got {workers})")
    if max_steps is not None and max_steps < 1:
        raise SimError(f"--max-steps must be at least 1 (got {max_steps})")
    all_tasks = E.suite_tasks(suite)
    if not task_ids:
        raise SimError("--tasks is empty")
    for t in task_ids:
        if t >= len(all_tasks):
            raise SimError(f"unknown task {t} in suite '{suite}' (it has tasks 0-{len(all_tasks) - 1})")
    if len(set(task_ids)) != len(task_ids):
        raise SimError(f"--tasks lists a task twice: {task_ids}")
    if slots is None:
        slots = list(range(len(task_ids)))
    if len(slots) != len(task_ids):
        raise SimError(f"--slots has {len(slots)} entries but --tasks has {len(task_ids)}",
                       hint="give one slot per task, in the order of --tasks")
    limit = max_steps if max_steps is not None else STEP_LIMITS[suite]
    first = SPLITS[split]
    out_dir = os.path.dirname(os.path.abspath(out))
    if not os.path.isdir(out_dir):
        raise SimError(f"the folder of --out '{out}' does not exist")
    if video_dir:
        os.makedirs(video_dir, exist_ok=True)

    # Build the policy here once: a bad checkpoint fails before any worker starts.
    # With one worker it is reused in-process.
    _POLICIES.clear()
    _POLICIES[json.dumps(policy_spec, sort_keys=True)] = make_policy(policy_spec)

    jobs = []
    for k, (tid, slot) in enumerate(zip(task_ids, slots)):
        for i in range(episodes):
            video = None
            if video_dir and i == 0:
                video = os.path.join(video_dir, f"{suite}-task{tid:02d}-init{first + i:02d}")
            jobs.append({"suite": suite, "task": tid, "init_state": first + i, "slot": slot, "max_steps": limit,
                         "seed": seed, "policy": policy_spec, "video": video, "render_meshes": str(render_meshes),
                         "record": bool(record_coefficients and k == 0 and i == 0)})
    if workers > 1:
        _POLICIES.clear()  # the workers load their own
    t0 = time.time()
    pool = _Pool(workers)
    try:
        results = pool.map(jobs)
    finally:
        pool.close()
    wall = time.time() - t0

    report = {"format": "dmpel.eval", "policy": policy_label, "suite": suite, "split": split,
              "episodes_per_task": episodes, "max_steps": limit, "seed": seed, "workers": pool.workers,
              "wall_s": round(wall, 2), **render_record(render_meshes), "tasks": []}
    for tid, slot in zip(task_ids, slots):
        rs = [r for r in results if r["task"] == tid]
        succ = [r["success"] for r in rs]
        entry = {"task_id": tid, "slot": slot, "name": rs[0]["name"], "instruction": rs[0]["instruction"],
                 "success_rate": float(np.mean(succ)),
                 "episodes": [{k: r[k] for k in EPISODE_FIELDS if k in r} for r in rs]}
        if video_dir:
            entry["video"] = rs[0].get("video")
        report["tasks"].append(entry)
        failures = [r.get("failure") for r in rs if not r["success"]]
        why = ", ".join(f"{failures.count(c)} {c}" for c in FAILURES if c in failures)
        _log(f"{suite}[{tid}] slot {slot} {rs[0]['name']}: {sum(succ)}/{len(succ)} "
             f"({100.0 * np.mean(succ):.0f}%), mean {np.mean([r['steps'] for r in rs]):.0f} steps"
             + (f"; failed: {why}" if why else ""))
    if record_coefficients:
        r0 = results[0]
        if r0.get("coefficients"):
            report["coefficients"] = {"task_id": r0["task"], "init_state": r0["init_state"],
                                      "steps": r0["coefficients"]}
        else:
            _log("note: the policy has no router coefficients; the report has no `coefficients` field")
    n = len(results)
    _log(f"{suite} {split}: {sum(r['success'] for r in results)}/{n} episodes in {wall:.1f} s "
         f"({wall / max(1, n):.1f} s/episode, {pool.workers} worker(s))")
    tmp = out + ".tmp"
    with open(tmp, "w", encoding="utf-8") as fh:
        json.dump(report, fh, indent=2)
        fh.write("\n")
    os.replace(tmp, out)
    return report
