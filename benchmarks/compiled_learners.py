"""Compiled learners (`backend="numba"`) next to the Python loop on the maze: steps/s and compile time.

For each algorithm: learning steps per second of ``learn`` with each backend, measured in the same
run (median of `--repeats` calls continuing one model; the Python backend on fewer steps), by wall
clock and by process CPU time (robust to a busy machine: the kernel is single-threaded), and the
compile time of the kernel measured in fresh processes: first call with an empty numba cache
(compiling) and with the cache filled (loading), and the fixed cost of one `learn` call (the
learners' Python tables converted to arrays and back). Targets: >= 1,000,000 steps/s and
>= 50x the Python backend.

    python benchmarks/compiled_learners.py
    python benchmarks/compiled_learners.py --algorithms CQL --numba-steps 5000000 --repeats 5
    python benchmarks/compiled_learners.py --set replay=0   # online updates only

With the default ``replay=4`` every env step makes 5 updates per robot, 4 of them on random-looking
states whose records are not in cache, so steps/s drop several-fold against ``replay=0``.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time

from cql_agents import CQL, CentralQ, IndependentQ
from cql_agents.metrics import optimal_action_mask
from topo_nav.cli import parse_assignment
from topo_nav_env import maze_v0

ALGORITHMS = {"CQL": CQL, "IndependentQ": IndependentQ, "CentralQ": CentralQ}

_COMPILE_PROBE = """
import json, time
from cql_agents import {name} as cls
from cql_agents.metrics import optimal_action_mask
from topo_nav_env import maze_v0
team = cls(maze_v0.parallel_env(), seed=0, backend="numba")
team.training.optimal = optimal_action_mask(team.env.model)  # not part of the compile time
times = []
for _ in range(2):  # the first call compiles (or loads) the kernel, the second does not
    start = time.perf_counter()
    team.learn(1)
    times.append(time.perf_counter() - start)
print(json.dumps(times[0] - times[1]))
"""


def compile_seconds(name: str, cache_dir: str) -> float:
    """Extra seconds of the first `learn(1)` in a fresh process using the numba `cache_dir`."""
    env = {**os.environ, "NUMBA_CACHE_DIR": cache_dir}
    code = _COMPILE_PROBE.format(name=name)
    out = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def rates(team, steps: int, repeats: int) -> tuple[float, float]:
    """Median steps/s of `repeats` calls ``learn(steps)``: (wall clock, process CPU time)."""
    wall, cpu = [], []
    for _ in range(repeats):
        w, c = time.perf_counter(), time.process_time()
        team.learn(steps)
        wall.append(steps / (time.perf_counter() - w))
        cpu.append(steps / (time.process_time() - c))
    return statistics.median(wall), statistics.median(cpu)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--algorithms", nargs="+", default=list(ALGORITHMS))
    parser.add_argument("--numba-steps", type=int, default=3_000_000)
    parser.add_argument("--python-steps", type=int, default=30_000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--skip-compile", action="store_true", help="no fresh-process probes")
    parser.add_argument("--json", help="also write the rows to this file")
    parser.add_argument("--set", action="append", default=[], type=parse_assignment)
    args = parser.parse_args()
    settings = dict(args.set)

    env = maze_v0.parallel_env()
    optimal = optimal_action_mask(env.model)
    rows = []
    for name in args.algorithms:
        cls = ALGORITHMS[name]
        row = {"algorithm": name}
        if not args.skip_compile:
            with tempfile.TemporaryDirectory() as cache:
                row["compile_s"] = compile_seconds(name, cache)
                row["cached_load_s"] = compile_seconds(name, cache)
        teams = {}
        for backend in ("python", "numba"):
            team = cls(maze_v0.parallel_env(), seed=0, backend=backend, **settings)
            team.training.optimal = optimal  # value iteration once, outside the timings
            team.learn(1_000)  # warm-up (and, for numba, the kernel load)
            teams[backend] = team
        row["python_wall"], row["python_cpu"] = rates(
            teams["python"], args.python_steps, args.repeats
        )
        row["numba_wall"], row["numba_cpu"] = rates(teams["numba"], args.numba_steps, args.repeats)
        start = time.perf_counter()
        teams["numba"].learn(1)  # the fixed cost of a call: tables to arrays and back
        row["call_overhead_s"] = time.perf_counter() - start
        row["speedup_wall"] = row["numba_wall"] / row["python_wall"]
        row["speedup_cpu"] = row["numba_cpu"] / row["python_cpu"]
        rows.append(row)
        print(json.dumps(row), file=sys.stderr, flush=True)

    print(
        f"maze, {args.numba_steps:,} numba / {args.python_steps:,} python steps per call, "
        f"median of {args.repeats}, settings {settings or 'defaults'}\n"
    )
    print(
        "| algorithm | numba steps/s (wall / cpu) | python steps/s (wall / cpu) "
        "| speed-up (wall / cpu) | compile s (fresh / cached) | per-call overhead s |"
    )
    print("|---|---|---|---|---|---|")
    for r in rows:
        compile_cell = (
            f"{r['compile_s']:.1f} / {r['cached_load_s']:.2f}" if "compile_s" in r else "-"
        )
        print(
            f"| {r['algorithm']} | {r['numba_wall']:,.0f} / {r['numba_cpu']:,.0f} "
            f"| {r['python_wall']:,.0f} / {r['python_cpu']:,.0f} "
            f"| {r['speedup_wall']:.0f}x / {r['speedup_cpu']:.0f}x | {compile_cell} "
            f"| {r['call_overhead_s']:.2f} |"
        )
    if args.json:
        with open(args.json, "w") as handle:
            json.dump(rows, handle, indent=1)


if __name__ == "__main__":
    main()
