"""LeRobot convert benchmark: frames/s decoded and written by `dmpel-data convert`,
next to `ffmpeg -f null` decoding the same video files in the same run (the practical
limit: decoding alone, nothing converted or written).

Generates a LeRobot v3.0 dataset shaped like the LIBERO exports on the hub (two
256x256 cameras in AV1, 10 fps), unless --input names one, then times:
- dmpel-data convert (parquet + every camera frame decoded to rgb8, encoded as
  sensor_msgs/Image, zstd-compressed, written), best of --repeat runs;
- ffmpeg -i FILE -f null - over every mp4 of the dataset, one after the other;
- the same with -pix_fmt rgb24 (decoding plus the conversion to rgb8 we also do).

    python tools/py/bench_lerobot.py [--episodes 20] [--steps 100] [--codec av1] [--keep DIR]
"""

import argparse
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(Path(__file__).parent))

from lerobot_fixture import write_fixture  # noqa: E402


def cpu():
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def timed(cmd, **kw):
    """Wall seconds of a command; its CPU seconds (user + system) are added to CPU[0]."""
    t, c = time.perf_counter(), cpu()
    subprocess.run(cmd, check=True, **kw)
    CPU[0] += cpu() - c
    return time.perf_counter() - t


CPU = [0.0]


def frames_in(ds):
    import json

    info = json.loads((ds / "meta" / "info.json").read_text())
    cams = [k for k, f in info["features"].items() if f["dtype"] == "video"]
    return info["total_frames"] * len(cams), len(cams)


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--steps", type=int, default=100)
    p.add_argument("--size", type=int, default=256)
    p.add_argument("--codec", default="av1", choices=["av1", "h264", "hevc"])
    p.add_argument("--repeat", type=int, default=2)
    p.add_argument("--keep", help="work in this folder and keep it")
    p.add_argument("--input", help="benchmark this LeRobot dataset folder instead")
    p.add_argument("--binary", default=os.environ.get("DMPEL_DATA", str(ROOT / "target" / "release" / "dmpel-data")))
    p.add_argument("--preset", default="libero", help="mapping preset passed to convert ('' for none)")
    p.add_argument("--compression", default="zstd", choices=["zstd", "lz4", "none"], help="passed to convert")
    a = p.parse_args()
    binary = Path(a.binary)
    if not binary.exists():
        sys.exit(f"error: {binary} is missing; hint: cargo build --release")
    work = Path(a.keep) if a.keep else Path(tempfile.mkdtemp(prefix="dmpel-bench-lerobot-"))
    work.mkdir(parents=True, exist_ok=True)
    try:
        ds = Path(a.input).resolve() if a.input else work / "dataset"
        if not (ds / "meta" / "info.json").exists():
            t = time.perf_counter()
            write_fixture(ds, "v3.0", a.codec, a.episodes, a.steps, a.size, 10, per_file=max(1, a.episodes // 2))
            print(f"generated {ds.name} in {time.perf_counter() - t:.1f} s")
        videos = sorted(ds.glob("videos/**/*.mp4"))
        for v in videos + sorted(ds.glob("data/**/*.parquet")):  # warm the page cache alike
            v.read_bytes()
        frames, cams = frames_in(ds)
        mb = sum(v.stat().st_size for v in videos) / 1e6
        print(f"input: {frames} frames ({cams} cameras), {len(videos)} mp4 files, {mb:.1f} MB of video, {os.cpu_count()} cores")

        def ours():
            out = work / "ours"
            shutil.rmtree(out, ignore_errors=True)
            cmd = [str(binary), "convert", str(ds), "-o", str(out), "--compression", a.compression]
            cmd += ["--preset", a.preset] if a.preset else []
            return timed(cmd, stdout=subprocess.DEVNULL)

        def best(f):
            """Best wall time of --repeat runs, and the mean CPU seconds of one."""
            CPU[0] = 0.0
            t = min(f() for _ in range(a.repeat))
            return t, CPU[0] / a.repeat

        t_ours, c_ours = best(ours)
        out_mb = sum(f.stat().st_size for f in (work / "ours").glob("*.mcap")) / 1e6

        def ffmpeg(extra):
            t = 0.0
            for v in videos:
                t += timed(["ffmpeg", "-hide_banner", "-loglevel", "error", "-i", str(v), *extra, "-f", "null", "-"])
            return t

        t_null, c_null = best(lambda: ffmpeg([]))
        t_rgb, c_rgb = best(lambda: ffmpeg(["-pix_fmt", "rgb24"]))
        fps = lambda t: frames / t  # noqa: E731
        name = f"dmpel-data convert ({a.compression})"
        print(f"{'':<34} {'wall':>8}   {'frames/s':>9}   {'CPU s':>6}")
        print(f"{name:<34} {t_ours:8.2f} s {fps(t_ours):9.0f}   {c_ours:6.2f}   output {out_mb:.1f} MB")
        print(f"{'ffmpeg -f null (decode only)':<34} {t_null:8.2f} s {fps(t_null):9.0f}   {c_null:6.2f}")
        print(f"{'ffmpeg -pix_fmt rgb24 -f null':<34} {t_rgb:8.2f} s {fps(t_rgb):9.0f}   {c_rgb:6.2f}")
        print(f"dmpel-data / ffmpeg decode only: {t_null / t_ours * 100:.0f}% of its frames/s")
        print(f"dmpel-data / ffmpeg to rgb24:    {t_rgb / t_ours * 100:.0f}% of its frames/s")
    finally:
        if not a.keep:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
