"""Demonstration generation and expert evaluation, in parallel worker processes.

Attempts are numbered 0, 1, 2, ... per task; attempt k always uses the same
seed (derived from --seed, suite, task and k) and results are consumed in
attempt order, so the output does not depend on the number of workers.
"""

import multiprocessing as mp
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor

import numpy as np

from . import env as E
from .errors import SimError
from .handover import HandoverStop
from .render_meshes import RenderMeshes, render_record

_CACHE = {}


def _worker_init(threads=1):
    # one worker per core: keep llvmpipe from oversubscribing the cores; a policy
    # (handover demos) runs its Rust runtime on the worker's share
    os.environ.setdefault("LP_NUM_THREADS", "1")
    os.environ.setdefault("RAYON_NUM_THREADS", str(threads))
    E._libero()


def _task_env(suite, index, render_meshes="simplified"):
    key = (suite, index, str(render_meshes))
    if key not in _CACHE:
        for old in list(_CACHE.values()):
            E.close_env(old[0])
        _CACHE.clear()
        task = E.suite_tasks(suite)[index]
        env, kwargs, info = E.make_env(task, cameras=True, render_meshes=RenderMeshes(str(render_meshes)))
        E.set_cameras(env, False)
        with open(task.bddl_path, "r", encoding="utf-8") as fh:
            text = fh.read()
        _CACHE[key] = (env, task, text)
    return _CACHE[key]


def run_job(job):
    """One attempt. job = dict(suite, task, attempt, seed, mode, render)."""
    from . import rollout as R

    env, task, text = _task_env(job["suite"], job["task"], job.get("render_meshes", "simplified"))
    t0 = time.time()
    handover = None
    if job["mode"] == "fixed":
        init = E.fixed_init_states(task)[job["attempt"]]
        E.reset_env(env)
    else:
        ep_seed = R.episode_seed(job["seed"], job["suite"], job["task"], job["attempt"])
        init = R.sample_fresh_state(env, ep_seed)
        if job.get("policy") is not None:
            from .evaluate import _policy
            from .handover import HandoverRange, drive_policy

            want = HandoverRange(*job["handover"]).draw(ep_seed)
            stop, taken = drive_policy(env, task, text, init, want, _policy(job["policy"]), job["slot"])
            handover = {"drawn": want, "step": taken, "stop": stop.value}
            if stop != HandoverStop.STEPS:  # lifted or solved: nothing the open-handed expert should show
                return {"success": False, "attempt": job["attempt"], "handover": handover, "recorded": 0,
                        "solve_s": time.time() - t0}
            init = None  # the expert takes over where the policy stopped
    res = R.run_expert(env, text, init, record=job["render"], seed=job["attempt"],
                       action_noise=job.get("action_noise", 0.0), tail_steps=job.get("tail_steps", 0))
    if handover is not None:
        res["handover"] = handover
    res["solve_s"] = time.time() - t0
    if job["render"] and res["success"]:
        t1 = time.time()
        res["obs"] = R.render_states(env, res["states"])
        res["render_s"] = time.time() - t1
    res["attempt"] = job["attempt"]
    return res


class Runner:
    """Runs jobs inline (workers=1) or in a spawn pool, yielding results in order."""

    def __init__(self, workers):
        self.workers = max(1, int(workers))
        self.pool = None
        if self.workers > 1:
            self.pool = ProcessPoolExecutor(
                max_workers=self.workers, mp_context=mp.get_context("spawn"), initializer=_worker_init,
                initargs=(max(1, (os.cpu_count() or 1) // self.workers),)
            )

    def ordered(self, jobs, want=None):
        """Yield results of `jobs` (an iterator) in order.

        `want()` (optional) says how many more results the consumer may still
        need; no more than that many jobs are kept in flight, so an early stop
        wastes little work.  Results never depend on the number of workers.
        """
        if self.pool is None:
            for j in jobs:
                yield run_job(j)
            return
        pending = []
        it = iter(jobs)
        exhausted = False
        try:
            while True:
                limit = self.workers if want is None else max(1, min(self.workers, want()))
                while not exhausted and len(pending) < limit:
                    j = next(it, None)
                    if j is None:
                        exhausted = True
                        break
                    pending.append(self.pool.submit(run_job, j))
                if not pending:
                    return
                yield pending.pop(0).result()
        finally:
            for f in pending:
                f.cancel()

    def close(self):
        if self.pool is not None:
            self.pool.shutdown(wait=True, cancel_futures=True)


def _log(msg):
    print(msg, file=sys.stderr, flush=True)


def check_supported(tasks, spec=None):
    """Tasks the expert handles.  With --tasks all, others are skipped (and
    named on stderr); an explicitly requested unsupported task is an error."""
    from .bddl import expert_support, read_bddl

    bad = []
    for t in tasks:
        ok, why = expert_support(read_bddl(t.bddl_path))
        if not ok:
            bad.append((t, why))
    if bad and spec in (None, "all"):
        _log(f"skipping {len(bad)} task(s) the expert does not handle: " + ",".join(str(t.index) for t, _ in bad))
        keep = [t for t in tasks if t not in [b[0] for b in bad]]
        if not keep:
            raise SimError("no task of this suite is supported by the expert")
        return keep
    if bad:
        t, why = bad[0]
        raise SimError(
            f"task {t.index} of {t.suite} ({t.name}) is not supported by the expert: {why}",
            hint="list the tasks the expert supports with `tools/dmpel-sim list --suite " + t.suite + "`",
        )
    return tasks


def bddl_rel_name(task):
    """The bddl path relative to site-packages, as in LIBERO's repository layout."""
    p = os.path.abspath(task.bddl_path)
    marker = os.sep + "libero" + os.sep + "libero" + os.sep
    i = p.rfind(marker)
    return p[i + 1 :] if i >= 0 else p


def generate(suite, task_spec, demos, out_dir, seed=0, workers=2, max_attempts=None, compression=None,
             render_meshes=RenderMeshes.SIMPLIFIED, action_noise=0.0, tail_steps=0, policy=None, handover=None,
             slots=None, base=None):
    """Write `demos` new demos per task to `out_dir`.

    With `policy` (a harness policy spec, see evaluate.make_policy) every demo is a
    handover demo (handover.py): the policy acts for a number of steps drawn from
    `handover` (a HandoverRange), then the expert finishes; `slots` maps a task index to
    the policy's lifelong slot (default: the task's position in the task list). With
    `base` (a folder of demo files) each task's file starts with the base file's demos,
    copied as they are, then the new ones: one aggregated dataset per task, as DAgger
    trains on."""
    from .hdf5io import DemoWriter, write_json_atomic

    if demos < 1:
        raise SimError(f"--demos must be at least 1 (got {demos})")
    if not 0.0 <= action_noise <= 1.0:
        raise SimError(f"--action-noise must be in [0, 1] (got {action_noise})")
    if tail_steps < 0:
        raise SimError(f"--tail-steps must be at least 0 (got {tail_steps})")
    tasks = E.resolve_tasks(suite, task_spec)
    tasks = check_supported(tasks, task_spec)
    if (policy is None) != (handover is None):
        raise SimError("a policy and a handover range go together (--policy with --handover)")
    if slots is not None and len(slots) != len(tasks):
        raise SimError(f"--slots names {len(slots)} slot(s) for {len(tasks)} task(s)")
    base_files = {}
    if base is not None:
        for task in tasks:
            bp = os.path.join(base, task.demo_file_name)
            if not os.path.isfile(bp):
                raise SimError(f"{bp}: no demo file for task {task.index} of {suite} in --base {base}")
            if os.path.abspath(bp) == os.path.abspath(os.path.join(out_dir, task.demo_file_name)):
                raise SimError(f"--base {base} is the output folder: the base demos would be overwritten",
                               hint="write the aggregated files to another folder")
            base_files[task.index] = bp
    os.makedirs(out_dir, exist_ok=True)
    runner = Runner(workers)
    report = {"suite": suite, "seed": seed, "demos_per_task": demos, "workers": runner.workers,
              **render_record(render_meshes), "action_noise": action_noise, "tail_steps": tail_steps, "tasks": []}
    if policy is not None:
        report["handover"] = {"policy": policy.get("path", policy.get("target")), "steps": str(handover)}
    if base is not None:
        report["base"] = os.path.abspath(base)
    ok_all = True
    t_all = time.time()
    try:
        for pos, task in enumerate(tasks):
            limit = max_attempts or ((4 if policy is not None else 2) * demos + 10)
            text = open(task.bddl_path, "r", encoding="utf-8").read()
            info = E.problem_info(task)
            kwargs = E.env_kwargs_for(task, cameras=True)
            kwargs["bddl_file_name"] = bddl_rel_name(task)
            path = os.path.join(out_dir, task.demo_file_name)
            import libero.libero.envs as _envs  # noqa: F401  (TASK_MAPPING registered)
            from libero.libero.envs import TASK_MAPPING

            env_name = TASK_MAPPING[info["problem_name"]].__name__
            extra = dict(render_record(render_meshes))
            extra["action_noise"] = action_noise
            extra["tail_steps"] = tail_steps
            extra["object_poses"] = {"layout": "per object: position xyz (world), quaternion wxyz",
                                     "objects": _object_names(suite, task.index, render_meshes)}
            slot = pos if slots is None else slots[pos]
            if policy is not None:
                extra["handover"] = {"policy": report["handover"]["policy"], "slot": slot, "steps": str(handover)}
            writer = DemoWriter(path, env_name, info, bddl_rel_name(task), text, kwargs, compression=compression,
                                extra_env_args=extra)
            n_base = 0
            fixed = E.fixed_init_states(task)
            t0 = time.time()
            n_ok = n_try = 0
            steps = []
            stops = {s.value: 0 for s in HandoverStop}
            handed = []
            aborted = None
            try:
                if task.index in base_files:
                    n_base = writer.copy_demos(base_files[task.index], text)
                    extra["base"] = {"file": os.path.abspath(base_files[task.index]), "demos": n_base}
                    writer.set_env_args(extra)
                jobs = (
                    {"suite": suite, "task": task.index, "attempt": a, "seed": seed, "mode": "fresh", "render": True,
                     "render_meshes": str(render_meshes), "action_noise": action_noise,
                     "tail_steps": tail_steps, "policy": policy, "slot": slot,
                     "handover": None if handover is None else (handover.lo, handover.hi)}
                    for a in range(limit)
                )
                gen = runner.ordered(jobs, want=lambda: demos - n_ok)
                for res in gen:
                    n_try += 1
                    if "handover" in res:
                        stops[res["handover"]["stop"]] += 1
                    if res["success"]:
                        if "handover" in res:
                            handed.append({"step": res["handover"]["step"], "stop": res["handover"]["stop"]})
                        s0 = res["states"][0]
                        assert np.min(np.abs(fixed - s0).max(axis=1)) > 1e-6, "fresh state equals a fixed one"
                        writer.add(res["states"], res["actions"], res["obs"], res["model_xml"])
                        n_ok += 1
                        steps.append(res["recorded"])
                        el = time.time() - t0
                        _log(
                            f"  {task.suite}[{task.index}] demo {n_ok}/{demos} (attempt {res['attempt']}, "
                            f"{res['recorded']} steps) {60.0 * n_ok / el:.1f} demos/min"
                        )
                    if n_ok >= demos:
                        break
                    # attempts the policy ended itself (lifted or solved) had no expert part
                    ended = stops[HandoverStop.LIFTED.value] + stops[HandoverStop.SOLVED.value]
                    if n_try - ended >= 10 and n_ok == 0:
                        aborted = "no success in the first 10 attempts"
                        break
                gen.close()
                writer.close()
            except BaseException:
                writer.abort()
                raise
            el = time.time() - t0
            entry = {
                "task_index": task.index,
                "task_name": task.name,
                "language": task.language,
                "file": os.path.basename(path),
                "demos_requested": demos,
                "demos_written": n_ok,
                **({"base_demos": n_base} if task.index in base_files else {}),
                "attempts": n_try,
                "success_rate": n_ok / max(1, n_try),
                "mean_steps": float(np.mean(steps)) if steps else None,
                "seconds": round(el, 1),
                "demos_per_min": round(60.0 * n_ok / el, 2) if el > 0 else None,
            }
            if policy is not None:
                # attempts by how the policy's part ended; each demo written: its handover step and why
                entry["handover_stops"] = stops
                entry["handover_steps"] = handed
            if aborted:
                entry["aborted"] = aborted
            if n_ok < demos:
                ok_all = False
            report["tasks"].append(entry)
            _log(
                f"{task.suite}[{task.index}] {task.name}: {n_ok}/{demos} demos from {n_try} attempts "
                f"({100.0 * n_ok / max(1, n_try):.0f}% success), {el:.0f} s, {entry['demos_per_min']} demos/min"
            )
    finally:
        runner.close()
    el = time.time() - t_all
    total = sum(t["demos_written"] for t in report["tasks"])
    report["seconds"] = round(el, 1)
    report["demos_per_min"] = round(60.0 * total / el, 2) if el > 0 else None
    write_json_atomic(os.path.join(out_dir, f"{suite}_report.json"), report)
    _log(f"wrote {total} demos in {el:.0f} s ({report['demos_per_min']} demos/min) to {out_dir}")
    if not ok_all:
        short = [t for t in report["tasks"] if t["demos_written"] < demos]
        raise SimError(
            f"{len(short)} task(s) got fewer than {demos} demos (first: task {short[0]['task_index']}, "
            f"{short[0]['demos_written']} demos)",
            hint="see the report; raise --max-attempts or drop the task",
        )
    return report


def _object_names(suite, index, render_meshes):
    from .rollout import object_bodies

    env, _, _ = _task_env(suite, index, render_meshes)
    return object_bodies(env)[0]


def expert_eval(suite, task_spec, episodes=50, workers=2, out=None, render_meshes=RenderMeshes.SIMPLIFIED):
    from .hdf5io import write_json_atomic

    if not 1 <= episodes <= 50:
        raise SimError(f"--episodes must be between 1 and 50 (got {episodes})")
    tasks = E.resolve_tasks(suite, task_spec)
    tasks = check_supported(tasks, task_spec)
    runner = Runner(workers)
    report = {"suite": suite, "episodes_per_task": episodes, "init_states": "libero fixed",
              **render_record(render_meshes), "tasks": []}
    t_all = time.time()
    try:
        for task in tasks:
            t0 = time.time()
            jobs = (
                {"suite": suite, "task": task.index, "attempt": a, "seed": 0, "mode": "fixed", "render": False,
                 "render_meshes": str(render_meshes)}
                for a in range(episodes)
            )
            results = list(runner.ordered(jobs))
            succ = [r["success"] for r in results]
            entry = {
                "task_index": task.index,
                "task_name": task.name,
                "episodes": len(succ),
                "successes": int(sum(succ)),
                "success_rate": float(np.mean(succ)),
                "failed_init_states": [r["attempt"] for r in results if not r["success"]],
                "mean_steps_success": float(np.mean([r["steps"] for r in results if r["success"]])) if any(succ) else None,
                "seconds": round(time.time() - t0, 1),
            }
            report["tasks"].append(entry)
            _log(
                f"{suite}[{task.index}] {task.name}: {entry['successes']}/{entry['episodes']} "
                f"({100 * entry['success_rate']:.0f}%)"
            )
    finally:
        runner.close()
    n = sum(t["episodes"] for t in report["tasks"])
    k = sum(t["successes"] for t in report["tasks"])
    report["episodes"] = n
    report["successes"] = k
    report["success_rate"] = k / max(1, n)
    report["seconds"] = round(time.time() - t_all, 1)
    _log(f"{suite}: {k}/{n} ({100.0 * k / max(1, n):.1f}%) in {report['seconds']:.0f} s")
    if out:
        write_json_atomic(out, report)
    return report
