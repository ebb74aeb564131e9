"""A real ``topo-nav bench`` on the process pool, stopped by a real SIGTERM or SIGINT: it exits
at once with 143 / 130 and leaves no process behind (workers, queued runs, the resource tracker)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs /proc")


def _stat(pid: int) -> tuple[int, str, int] | None:
    """(parent pid, state, start time) of a process from /proc, None when it is gone."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = text[text.rindex(")") + 2 :].split()  # after "pid (comm) "
    return int(fields[1]), fields[0], int(fields[19])


def _descendants(root: int) -> dict[int, int]:
    """{pid: start time} of every live process below `root`."""
    parents: dict[int, int] = {}
    starts: dict[int, int] = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit() and (stat := _stat(int(entry.name))) is not None:
            parents[int(entry.name)], starts[int(entry.name)] = stat[0], stat[2]
    found, frontier = {}, [root]
    while frontier:
        parent = frontier.pop()
        for pid, ppid in parents.items():
            if ppid == parent and pid not in found:
                found[pid] = starts[pid]
                frontier.append(pid)
    return found


def _alive(pid: int, start: int) -> bool:
    stat = _stat(pid)
    return stat is not None and stat[2] == start and stat[1] != "Z"


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return ""


@pytest.mark.parametrize(("signum", "status"), [(signal.SIGTERM, 143), (signal.SIGINT, 130)])
def test_a_signal_stops_the_sweep_and_its_workers(signum, status, tmp_path):
    out = tmp_path / "out"
    sweep = subprocess.Popen(
        [sys.executable, "-m", "topo_nav", "bench", "compare", "--seeds", "4", "--steps",
         "5000000", "--env", "grid-3x3", "--algo", "cql", "--workers", "2", "--no-plot",
         "--out", str(out)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        env={**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)},
    )  # fmt: skip
    deadline = time.monotonic() + 180
    while True:  # until both workers have started a run (each creates its run directory)
        assert sweep.poll() is None, sweep.communicate()
        assert time.monotonic() < deadline, "the workers did not start"
        workers = [p for p in _descendants(sweep.pid) if "multiprocessing.spawn" in _cmdline(p)]
        if len(workers) == 2 and out.is_dir() and sum(p.is_dir() for p in out.iterdir()) == 2:
            break
        time.sleep(0.2)
    children = _descendants(sweep.pid)
    sweep.send_signal(signum)
    _, err = sweep.communicate(timeout=60)
    assert sweep.returncode == status, err
    assert err.strip().splitlines()[-1] in ("topo-nav: terminated", "topo-nav: interrupted")
    deadline = time.monotonic() + 20
    while any(_alive(pid, start) for pid, start in children.items()):
        alive = [_cmdline(pid) for pid, start in children.items() if _alive(pid, start)]
        assert time.monotonic() < deadline, f"still running after the sweep ended: {alive}"
        time.sleep(0.2)
    assert not list(out.glob("*/summary.json"))  # the runs were stopped, none finished later
