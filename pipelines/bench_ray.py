"""Throughput of the sharded convert (pipelines/ray_job.py) with 1 and 2 local workers,
in one run, on the same generated LIBERO-layout files.

    tools/.venv-test/bin/python pipelines/bench_ray.py --dmpel-data target/release/dmpel-data

Each run starts its own local Ray cluster (127.0.0.1 only) of N CPUs and converts into a
fresh folder; the rate is the job's own total (input MiB over the seconds from the first
task handed out to the last file done), so Ray's start is left out, and shown apart.
"""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tools" / "py"))


def convert(binary: str, workers: int, work: Path) -> tuple[float, float, float]:
    """(MiB, seconds of the job's own total, wall seconds with Ray's start)."""
    out = work / f"out{workers}"
    t = time.monotonic()
    r = subprocess.run(
        [sys.executable, str(ROOT / "pipelines" / "ray_job.py"), "--dmpel-data", binary, "--workers", str(workers),
         "convert", str(work / "demos"), "-o", str(out)],
        capture_output=True, text=True,
    )
    wall = time.monotonic() - t
    if r.returncode != 0:
        sys.exit(f"error: the job with {workers} worker(s) exited {r.returncode}:\n{r.stderr}")
    m = re.search(r"^converted (\d+) of \1 files, ([0-9.]+) MiB in ([0-9.]+) s$", r.stdout, re.M)
    if not m:
        sys.exit(f"error: no total line in the job's output:\n{r.stdout}")
    return float(m.group(2)), float(m.group(3)), wall


def convert_locally(binary: str, work: Path) -> tuple[float, float]:
    """(MiB, seconds) of the plain local command on the same files, for reference."""
    r = subprocess.run([binary, "convert", str(work / "demos"), "-o", str(work / "local")], capture_output=True, text=True)
    m = re.search(r"^converted (\d+) of \1 files, ([0-9.]+) MiB in ([0-9.]+) s$", r.stdout, re.M)
    if r.returncode != 0 or not m:
        sys.exit(f"error: dmpel-data convert exited {r.returncode}:\n{r.stderr}")
    return float(m.group(2)), float(m.group(3))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dmpel-data", required=True)
    ap.add_argument("--files", type=int, default=16)
    ap.add_argument("--demos", type=int, default=6)
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--image", type=int, default=128)
    a = ap.parse_args()
    from libero_fixture import write_fixture

    binary = str(Path(a.dmpel_data).resolve())
    with tempfile.TemporaryDirectory() as d:
        work = Path(d)
        (work / "demos").mkdir()
        for i in range(a.files):
            write_fixture(work / "demos" / f"task{i}_demo.hdf5", demos=a.demos, steps=a.steps, image=a.image, seed=i)
        rates = {}
        for workers in (1, 2):
            mib, secs, wall = convert(binary, workers, work)
            rates[workers] = mib / secs
            print(f"{workers} worker(s): {a.files} files, {mib:.1f} MiB in {secs:.1f} s = {rates[workers]:.1f} MiB/s "
                  f"({wall:.1f} s wall with Ray's start)")
        print(f"ratio 2/1: {rates[2] / rates[1]:.2f}")
        mib, secs = convert_locally(binary, work)
        print(f"local dmpel-data convert (one process, every core): {mib:.1f} MiB in {secs:.1f} s = {mib / secs:.1f} MiB/s")


if __name__ == "__main__":
    main()
