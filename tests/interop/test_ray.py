"""pipelines/ray_job.py on a local Ray cluster bound to 127.0.0.1 (2 CPUs, no dashboard,
no usage stats), against the local `dmpel-data` on the same inputs: a LIBERO-layout
folder (one file undecodable) and a LeRobot v3.0 dataset (two tasks) converted, then
cached with small CLIP-shaped weights.

Every output file is compared byte for byte. During the conversion one worker is killed
while its dmpel-data writes (caught with its temporary open, stopped, then its Ray
worker SIGKILLed): the file must be tried again, and no partial output left. While that
run is up, every socket of the cluster's processes (and the job's) must be on the
loopback address, listening or connected.
"""

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import ROOT, dmpel_data
from test_embed import clip_dir  # noqa: F401  (the tiny CLIP weights, a fixture)

JOB = ROOT / "pipelines" / "ray_job.py"


@pytest.fixture(scope="module")
def cluster():
    """A Ray head on 127.0.0.1 only, started in this process; the job joins it."""
    env = {"RAY_USAGE_STATS_ENABLED": "0", "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0"}
    saved = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    import ray

    ray.init(num_cpus=2, include_dashboard=False, _node_ip_address="127.0.0.1", object_store_memory=128 << 20, log_to_driver=False)
    address = ray.get_runtime_context().gcs_address
    assert address.startswith("127.0.0.1:"), address
    yield address
    ray.shutdown()
    for k, v in saved.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v


# ---------------------------------------------------------------- processes and sockets


def children_map():
    kids = {}
    for p in Path("/proc").iterdir():
        if p.name.isdigit():
            try:
                ppid = int((p / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            kids.setdefault(ppid, []).append(int(p.name))
    return kids


def descendants(pid):
    kids, out, todo = children_map(), [], [pid]
    while todo:
        p = todo.pop()
        out.append(p)
        todo.extend(kids.get(p, []))
    return out


def socket_inodes(pids):
    inodes = {}
    for pid in pids:
        try:
            for fd in Path(f"/proc/{pid}/fd").iterdir():
                m = re.fullmatch(r"socket:\[(\d+)\]", os.readlink(fd))
                if m:
                    inodes[m.group(1)] = pid
        except OSError:
            continue  # exited meanwhile
    return inodes


def address(hexaddr):
    """/proc/net address → (ip text, port)."""
    ip, port = hexaddr.split(":")
    raw = bytes.fromhex(ip)
    if len(raw) == 4:
        return ".".join(str(b) for b in raw[::-1]), int(port, 16)
    words = b"".join(raw[i : i + 4][::-1] for i in range(0, 16, 4))
    return words.hex(), int(port, 16)


def is_loopback(ip):
    return ip.startswith("127.") or ip == "0" * 31 + "1" or (ip.startswith("0" * 20 + "ffff") and ip[24:26] == "7f")


def foreign_sockets(pids):
    """Sockets of `pids` bound to, listening on, or connected to a non-loopback address."""
    inodes, bad = socket_inodes(pids), []
    for table in ("tcp", "tcp6", "udp", "udp6"):
        for line in Path(f"/proc/net/{table}").read_text().splitlines()[1:]:
            f = line.split()
            if f[9] not in inodes:
                continue
            (lip, lport), (rip, _) = address(f[1]), address(f[2])
            listening = f[3] == "0A" or (table.startswith("udp") and set(rip) == {"0"})
            if not is_loopback(lip) or (not listening and not is_loopback(rip)):
                bad.append(f"{table} pid {inodes[f[9]]} {lip}:{lport} -> {rip} (state {f[3]})")
    return bad


def writer_of(tmp):
    """The dmpel-data with `tmp` open, if any."""
    for p in Path("/proc").iterdir():
        try:
            if p.name.isdigit() and (p / "comm").read_text().strip() == "dmpel-data":
                if any(os.readlink(fd) == str(tmp) for fd in (p / "fd").iterdir()):
                    return int(p.name)
        except OSError:
            continue
    return None


def catch_and_kill_a_writer(out_dir, job, cluster_pids):
    """Waits for a dmpel-data writing a temporary in `out_dir`, stops it, checks the
    sockets, SIGKILLs its Ray worker; returns (input it converted, its temporary)."""
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and job.poll() is None:
        for tmp in out_dir.glob(".dmpel-convert-*.mcap.tmp") if out_dir.exists() else []:
            try:
                if tmp.stat().st_size == 0:
                    continue
            except FileNotFoundError:
                continue
            pid = writer_of(tmp.resolve())
            if pid is None:
                continue
            os.kill(pid, signal.SIGSTOP)
            argv = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
            worker = int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[1])
            assert Path(f"/proc/{worker}/comm").read_text().startswith("ray::"), "dmpel-data runs in a Ray worker"
            assert tmp.exists(), "stopped mid-file"
            bad = foreign_sockets(set(cluster_pids()) | set(descendants(job.pid)))
            assert not bad, "sockets off the loopback address:\n" + "\n".join(bad)
            os.kill(worker, signal.SIGKILL)
            for _ in range(200):  # dmpel-data dies with its worker (PR_SET_PDEATHSIG)
                try:
                    state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
                except FileNotFoundError:
                    break
                if state in ("Z", "X"):
                    break
                time.sleep(0.05)
            else:
                pytest.fail(f"dmpel-data {pid} outlived its killed worker {worker}")
            return argv[argv.index(b"--only") + 1].decode(), tmp
        time.sleep(0.005)
    pytest.fail("no dmpel-data caught writing; hint: the kill target converts too fast")


# ---------------------------------------------------------------- comparisons


def local(cwd, *args):
    return subprocess.run([dmpel_data(), *map(str, args)], cwd=cwd, capture_output=True, text=True)


def job_cmd(*args):
    return [sys.executable, str(JOB), "--dmpel-data", dmpel_data(), *map(str, args)]


def job_env(address):
    return dict(os.environ, RAY_ADDRESS=address)


def progress(stdout, out_dir):
    """Per-file lines with the rate dropped and the output folder named OUT, sorted;
    the total with its seconds dropped."""
    files, total = [], []
    for line in stdout.splitlines():
        line = line.replace(f" {out_dir}/", " OUT/")
        if line.startswith(("wrote ", "up to date ")):
            files.append(re.sub(r", [0-9.]+ [a-zA-Z/]+\)$", ")", line))
        elif line.startswith(("converted ", "cached ")):
            total.append(re.sub(r" in [0-9.]+ s$", "", line))
    return sorted(files), total


def errors(stderr):
    return [l for l in stderr.splitlines() if l.startswith(("error: ", "skipped "))]


def same_files(a, b):
    names = sorted(p.name for p in a.iterdir())
    assert names == sorted(p.name for p in b.iterdir()), "same files, no temporaries left"
    assert not [n for n in names if n.startswith(".")], names
    for n in names:
        assert (a / n).read_bytes() == (b / n).read_bytes(), f"{n}: bytes differ"
    return names


def total_mib(lines):
    m = re.match(r"converted (\d+) of (\d+) files, ([0-9.]+) MiB", lines[0])
    return m.group(1, 2), float(m.group(3))


def test_ray_job_equals_the_local_run(tmp_path, clip_dir, cluster):  # noqa: F811
    from lerobot_fixture import write_fixture as write_lerobot
    from libero_fixture import write_fixture as write_libero

    import ray

    head = os.getpid()
    cluster_pids = lambda: [p for p in descendants(head) if p != head]
    demos = tmp_path / "demos"
    demos.mkdir()
    # the kill target: big enough that its writing is caught (debug build)
    write_libero(demos / "big_demo.hdf5", demos=10, steps=80, image=128, seed=1)
    write_libero(demos / "a_demo.hdf5", demos=2, steps=10, image=16, seed=2)
    write_libero(demos / "b_demo.hdf5", demos=3, steps=8, image=16, seed=3)
    (demos / "bad_demo.hdf5").write_bytes(b"not an hdf5 file")
    write_lerobot(tmp_path / "lerobot", version="v3.0", codec="av1", episodes=3, steps=8, size=64, per_file=2)
    args = ["demos", "lerobot", "--chunk-size", "64K"]

    want = local(tmp_path, "convert", *args, "-o", "local")
    assert want.returncode == 3, want.stderr
    job = subprocess.Popen(job_cmd("convert", *args, "-o", "ray"), cwd=tmp_path, env=job_env(cluster),
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    killed, tmp = catch_and_kill_a_writer(tmp_path / "ray", job, cluster_pids)
    out, err = job.communicate(timeout=120)
    assert job.returncode == 3, err
    assert [l for l in err.splitlines() if l.startswith(f"retrying {killed}")], err  # LIBERO file or LeRobot task
    assert not tmp.exists(), "the killed run's temporary is swept"
    names = same_files(tmp_path / "local", tmp_path / "ray")
    assert len(names) == 5, names  # 3 LIBERO files, 2 LeRobot tasks
    # the bad file: the same one-line error, the same closing lines
    assert errors(err) == errors(want.stderr), err
    assert errors(err)[0].startswith("error: demos/bad_demo.hdf5: "), err
    assert errors(err)[-1] == "skipped 1 bad file(s): demos/bad_demo.hdf5", err
    files, total = progress(out, "ray")
    want_files, want_total = progress(want.stdout, "local")
    assert files == want_files and len(files) == 5, out
    (counts, mib), (want_counts, want_mib) = total_mib(total), total_mib(want_total)
    assert counts == want_counts == ("5", "6"), out
    assert abs(mib - want_mib) <= 0.05 * len(files), (out, want.stdout)  # summed from rounded lines

    # nothing converted: exit 1 with the local run's lines
    want = local(tmp_path, "convert", "demos/bad_demo.hdf5", "-o", "local_bad")
    r = subprocess.run(job_cmd("convert", "demos/bad_demo.hdf5", "-o", "ray_bad"), cwd=tmp_path, env=job_env(cluster),
                       capture_output=True, text=True, timeout=120)
    assert want.returncode == r.returncode == 1, (want.stderr, r.stderr)
    assert errors(r.stderr) == errors(want.stderr) and errors(r.stderr)[-1] == "error: no file converted", r.stderr
    assert r.stdout == "" and list((tmp_path / "ray_bad").iterdir()) == [], "no output, no temporary"

    # caching the prepared files: the same bytes; a rerun finds every cache up to date
    # (the small ones: the big file's 1,600 frames take a minute in a debug build)
    prepared = sorted(f"local/{n}" for n in names if n != "big_demo.mcap")
    cache_args = [*prepared, "--weights", clip_dir[0], "--image-size", "224", "--dtype", "f32"]
    want = local(tmp_path, "cache-embeddings", *cache_args, "--cache-dir", "caches_local")
    assert want.returncode == 0, want.stderr
    for rerun in (False, True):
        r = subprocess.run(job_cmd("cache-embeddings", *cache_args, "--cache-dir", "caches_ray"), cwd=tmp_path,
                           env=job_env(cluster), capture_output=True, text=True, timeout=120)
        assert r.returncode == 0, r.stderr
        assert errors(r.stderr) == [], r.stderr
        files, total = progress(r.stdout, "caches_ray")
        if rerun:
            assert all(f.startswith("up to date OUT/") for f in files) and len(files) == 4, r.stdout
            assert total == ["cached 4 of 4 files, 0 frames"], r.stdout
        else:
            assert (files, total) == progress(want.stdout, "caches_local"), r.stdout
        assert len(same_files(tmp_path / "caches_local", tmp_path / "caches_ray")) == 4
    assert ray.is_initialized()
