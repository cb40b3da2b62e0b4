"""Shared fixtures for the simulator tests (run with tools/.venv-sim/bin/python -m pytest tests/sim)."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
TOOL = ROOT / "tools" / "dmpel-sim"
sys.path.insert(0, str(ROOT / "tools" / "sim"))

SUITE = "libero_object"
TASK = 0
DEMOS = 2


def pytest_configure(config):
    config.addinivalue_line("filterwarnings", "ignore::DeprecationWarning")


def run_tool(*args, timeout=900):
    return subprocess.run(
        [str(TOOL), *map(str, args)], capture_output=True, text=True, timeout=timeout, cwd=str(ROOT)
    )


@pytest.fixture(scope="session")
def generated(tmp_path_factory):
    """One small generation run shared by the tests: (out_dir, hdf5 path, report)."""
    out = tmp_path_factory.mktemp("demos")
    r = run_tool("generate", "--suite", SUITE, "--tasks", TASK, "--demos", DEMOS, "-o", out, "--seed", 0)
    assert r.returncode == 0, r.stderr
    files = sorted(p for p in out.iterdir() if p.suffix == ".hdf5")
    assert len(files) == 1, files
    report = json.loads((out / f"{SUITE}_report.json").read_text())
    return out, files[0], report


@pytest.fixture(scope="session")
def task_info():
    from dmpel_sim import env as E

    return E.suite_tasks(SUITE)[TASK]
