import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "tools" / "py"))


def dmpel_data():
    """The dmpel-data binary under test: $DMPEL_DATA, else the newest cargo build."""
    if os.environ.get("DMPEL_DATA"):
        return os.environ["DMPEL_DATA"]
    builds = [ROOT / "target" / p / "dmpel-data" for p in ("release", "debug")]
    builds = [b for b in builds if b.exists()]
    if not builds:
        pytest.fail("dmpel-data is not built; hint: run `cargo build` first (tools/test does)")
    return str(max(builds, key=lambda b: b.stat().st_mtime))


def run(*args, check=True):
    r = subprocess.run([dmpel_data(), *map(str, args)], capture_output=True, text=True)
    if check and r.returncode != 0:
        raise AssertionError(f"dmpel-data {' '.join(map(str, args))} exited {r.returncode}:\n{r.stderr}")
    return r


@pytest.fixture(scope="session")
def converted(tmp_path_factory):
    """A LIBERO-layout file written with h5py, and its conversion."""
    from libero_fixture import write_fixture

    d = tmp_path_factory.mktemp("interop")
    src = d / "put_the_cream_cheese_in_the_bowl_demo.hdf5"
    write_fixture(src, demos=3, steps=12, image=16, seed=3)
    out = d / "prepared"
    run("convert", src, "-o", out, "--chunk-size", "16K")
    return src, out / "put_the_cream_cheese_in_the_bowl_demo.mcap"
