"""`dmpel-data convert` and `cache-embeddings` sharded over Ray tasks, identical to a
local run.

    python pipelines/ray_job.py [--workers N] [--dmpel-data BIN] convert DEMOS/ LEROBOT_DS/ -o prepared/
    python pipelines/ray_job.py cache-embeddings prepared/ --weights clip/ --cache-dir caches/

Everything after the subcommand is the local command's arguments, unchanged. The job
asks the binary for its work (`--list`: one line per output: a LIBERO file, one task of
a LeRobot dataset, one prepared file), then runs one Ray task per output; each task runs
the same command with `--only INPUT [--task-index N]`, so the project's own Rust code
does all the work, with its atomic rename and up-to-date rules, on shared storage.

A task whose worker dies (or whose dmpel-data is killed by a signal) is run again, up to
`--retries` times, with a line on stderr; the killed run's temporary is swept by the
next. A bad input fails its own task with the binary's error; the job ends with the
local command's closing lines and exit code.

With RAY_ADDRESS set (as `ray job submit` sets it) or `--address`, it joins that
cluster; otherwise it starts a local one of `--workers` CPUs bound to 127.0.0.1 only.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from outcome import Shard, Summary  # noqa: E402

COMMANDS = ("convert", "cache-embeddings")


class ShardKilled(Exception):
    """dmpel-data ended by a signal: the file is tried again."""


def run_shard(argv: list[str], cwd: str) -> tuple[int, str, str]:
    """One shard on a worker: dmpel-data in the job's folder (where the node has it:
    relative paths are the driver's), killed with the worker."""
    import ctypes
    import signal

    prctl = ctypes.CDLL(None, use_errno=True).prctl
    parent = os.getpid()

    def die_with_parent() -> None:
        prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
        if os.getppid() != parent:  # the worker died before prctl
            os._exit(137)

    r = subprocess.run(argv, cwd=cwd if os.path.isdir(cwd) else None, capture_output=True, text=True,
                       preexec_fn=die_with_parent)
    if r.returncode < 0:
        raise ShardKilled(f"dmpel-data killed by signal {-r.returncode}")
    return r.returncode, r.stdout, r.stderr


def list_work(binary: str, command: str, args: list[str]) -> list[dict]:
    """The binary's own list of outputs; a bad argument ends the job as it ends locally."""
    r = subprocess.run([binary, command, *args, "--list"], capture_output=True, text=True)
    if r.returncode != 0:
        sys.stderr.write(r.stderr)
        sys.exit(r.returncode)
    return [json.loads(line) for line in r.stdout.splitlines()]


def shard_argv(binary: str, command: str, args: list[str], item: dict) -> list[str]:
    argv = [binary, command, *args, "--only", item["input"]]
    if item.get("task_index") is not None:
        argv += ["--task-index", str(item["task_index"])]
    return argv


def start_ray(address: str | None, workers: int):
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    address = address or os.environ.get("RAY_ADDRESS")
    if address is None:
        # A local cluster: every Ray server on the loopback address only (Ray otherwise
        # binds all interfaces and takes the machine's outward IP as the node's).
        os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"
    import ray

    if address is None:
        ray.init(
            num_cpus=workers,
            include_dashboard=False,
            _node_ip_address="127.0.0.1",
            object_store_memory=128 << 20,  # results are a few lines each
            log_to_driver=False,
            logging_level="warning",
        )
    else:
        ray.init(address=address, log_to_driver=False, logging_level="warning")
    return ray


def run_all(ray, binary: str, command: str, args: list[str], work: list[dict], retries: int, results) -> Summary:
    """Every output as one Ray task, each finished file's lines printed as it finishes."""
    task = ray.remote(num_cpus=1, max_retries=0)(run_shard)
    cwd = os.getcwd()
    summary = Summary(command, total=sum("output" in w for w in work))
    pending = {}
    for w in work:
        pending[task.remote(shard_argv(binary, command, args, w), cwd)] = (w, 0)
    while pending:
        done, _ = ray.wait(list(pending), num_returns=1)
        w, tries = pending.pop(done[0])
        what = w.get("what", w["input"])
        try:
            code, out, err = ray.get(done[0])
        except (ray.exceptions.RayError, ShardKilled) as e:
            cause = getattr(e, "cause", None) or e
            reason = (str(cause).strip() or type(cause).__name__).splitlines()[0]
            if isinstance(e, ray.exceptions.RayTaskError) and not isinstance(cause, ShardKilled):
                print(f"error: {what}: {reason}", file=sys.stderr, flush=True)  # the task's own bug
                summary.lost.append(what)
            elif tries < retries:
                print(f"retrying {what}: {reason}", file=sys.stderr, flush=True)
                pending[task.remote(shard_argv(binary, command, args, w), cwd)] = (w, tries + 1)
            else:
                print(f"error: {what}: worker lost {tries + 1} times: {reason}", file=sys.stderr, flush=True)
                summary.lost.append(what)
            continue
        s = Shard(what, code, out, err)
        summary.add(s)
        for line in s.progress_lines():
            print(line, file=results, flush=True)
        for line in s.error_lines():
            print(line, file=sys.stderr, flush=True)
    return summary


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dmpel-data", default=os.environ.get("DMPEL_DATA") or shutil.which("dmpel-data"),
                    help="the binary, at the same path on every node [default: $DMPEL_DATA, else on PATH]")
    ap.add_argument("--address", help="a running Ray cluster [default: $RAY_ADDRESS, else a local one]")
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1, help="CPUs of the local cluster")
    ap.add_argument("--retries", type=int, default=3, help="tries again of a file whose worker died")
    ap.add_argument("command", choices=COMMANDS)
    ap.add_argument("args", nargs=argparse.REMAINDER, help="the dmpel-data command's own arguments")
    a = ap.parse_args()
    if not a.dmpel_data:
        ap.error("dmpel-data not found; hint: pass --dmpel-data BIN or set DMPEL_DATA")
    binary = str(Path(a.dmpel_data).resolve())
    work = list_work(binary, a.command, a.args)
    # Results on stdout, diagnostics on stderr: Ray prints its own (a worker lost, say)
    # to sys.stdout, so that points at stderr from here on.
    results, sys.stdout = sys.stdout, sys.stderr
    ray = start_ray(a.address, a.workers)
    started = time.monotonic()
    summary = run_all(ray, binary, a.command, a.args, work, a.retries, results)
    order = [w.get("what", w["input"]) for w in work]
    out, err = summary.closing_lines(time.monotonic() - started, order)
    for line in out:
        print(line, file=results)
    for line in err:
        print(line, file=sys.stderr)
    ray.shutdown()
    return summary.exit_code()


if __name__ == "__main__":
    sys.exit(main())
