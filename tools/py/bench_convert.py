"""Convert throughput benchmark: dmpel-data vs. the Python reference vs. `zstd -3`.

Generates a file the size of a real LIBERO task (50 demos x ~120 steps, two 128x128
cameras), then converts it three ways in the same run and prints MB/s of input (MB =
1e6 bytes of HDF5 file) and the ratios the issue sets as targets:
dmpel-data >= 10x the Python reference, and >= 50% of zstd -3 on the same bytes.

    python tools/py/bench_convert.py [--demos 50] [--steps 120] [--keep DIR]
"""

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(Path(__file__).parent))

from libero_fixture import write_fixture  # noqa: E402


def timed(cmd, **kw):
    t = time.perf_counter()
    subprocess.run(cmd, check=True, **kw)
    return time.perf_counter() - t


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--demos", type=int, default=50)
    p.add_argument("--steps", type=int, default=120)
    p.add_argument("--image", type=int, default=128)
    p.add_argument("--repeat", type=int, default=2, help="runs of dmpel-data and zstd (best is kept)")
    p.add_argument("--keep", help="work in this folder and keep it")
    p.add_argument("--input", help="benchmark this LIBERO HDF5 file (e.g. one tools/dmpel-sim generated) instead")
    a = p.parse_args()
    binary = ROOT / "target" / "release" / "dmpel-data"
    if not binary.exists():
        sys.exit("error: target/release/dmpel-data is missing; hint: cargo build --release")
    work = Path(a.keep) if a.keep else Path(tempfile.mkdtemp(prefix="dmpel-bench-"))
    work.mkdir(parents=True, exist_ok=True)
    try:
        src = Path(a.input).resolve() if a.input else work / "bench_task_demo.hdf5"
        if not src.exists():
            t = time.perf_counter()
            write_fixture(src, demos=a.demos, steps=a.steps, image=a.image, seed=1, extra_key=False)
            print(f"generated {src.name} in {time.perf_counter() - t:.1f} s")
        size = src.stat().st_size
        mb = size / 1e6
        with open(src, "rb") as f:  # warm the page cache for every contender alike
            while f.read(1 << 24):
                pass
        what = src.name if a.input else f"{a.demos} demos x ~{a.steps} steps, two {a.image}x{a.image} cameras"
        print(f"input: {mb:.1f} MB, {what}, {os.cpu_count()} cores")

        def ours():
            out = work / "ours"
            shutil.rmtree(out, ignore_errors=True)
            return timed([str(binary), "convert", str(src), "-o", str(out)], stdout=subprocess.DEVNULL)

        t_ours = min(ours() for _ in range(a.repeat))
        out_size = (work / "ours" / (src.stem + ".mcap")).stat().st_size
        t_zstd = min(
            timed(["zstd", "-3", "-q", "-c", str(src)], stdout=subprocess.DEVNULL) for _ in range(a.repeat)
        )
        t_ref = timed([sys.executable, str(ROOT / "tools/py/reference_convert.py"), str(src), str(work / "ref.mcap")])
        ref_size = (work / "ref.mcap").stat().st_size
        rate = lambda t: mb / t  # noqa: E731
        print(f"{'dmpel-data convert':<28} {t_ours:8.2f} s {rate(t_ours):9.1f} MB/s  output {out_size / 1e6:8.1f} MB")
        print(f"{'python reference':<28} {t_ref:8.2f} s {rate(t_ref):9.1f} MB/s  output {ref_size / 1e6:8.1f} MB")
        print(f"{'zstd -3 (practical limit)':<28} {t_zstd:8.2f} s {rate(t_zstd):9.1f} MB/s")
        print(f"dmpel-data / python reference: {t_ref / t_ours:.1f}x   (target >= 10x)")
        print(f"dmpel-data / zstd -3:          {t_zstd / t_ours * 100:.0f}%   (target >= 50%)")
    finally:
        if not a.keep:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
