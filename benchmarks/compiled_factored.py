"""The compiled learners stepping a world from its robots' motion rows (`kernel.Env.factored`) next
to the same world stepped from the dense model, and the maze's dense path against a reference
checkout of the code (before a change): kernel steps/s and compile time, measured in one run.

- warehouse_v0 with 3 robots (54,872 joint states x 64 joint actions: past `MEMO_ROWS`, so the
  kernel steps it from the motion rows) against the same world from its dense model (built,
  ~0.7 GB; the dense reference forced by raising `cql_agents.fast.state.MEMO_ROWS` in this
  process), the two interleaved in one process, median of `--repeats` calls;
- the maze (dense either way) with the code under test and with `--reference-src` (a ``src``
  directory, e.g. ``git archive <commit> src | tar -x -C /tmp/ref``), one process per run,
  interleaved, median of the runs' medians; compile time of the first ``learn(1)`` in a fresh
  process with an empty numba cache, for each.

    python benchmarks/compiled_factored.py --reference-src /tmp/ref/src

Steps/s are process CPU time (the kernel is single-threaded; robust to a busy machine).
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
from pathlib import Path

ALGORITHMS = ("CQL", "IndependentQ")
HERE = Path(__file__).resolve().parent.parent / "src"


def child_env(src: Path, cache: str) -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(src), "NUMBA_CACHE_DIR": cache}


def compile_seconds(name: str, src: Path) -> float:
    """Extra seconds of the first compiled `learn(1)` in a process with an empty numba cache."""
    probe = (
        "import json, time\n"
        f"from cql_agents import {name} as cls\n"
        "from cql_agents.metrics import optimal_action_mask\n"
        "from topo_nav_env import maze_v0\n"
        "optimal = optimal_action_mask(maze_v0.parallel_env().model)\n"
        "times = []\n"
        "for _ in range(2):\n"
        "    team = cls(maze_v0.parallel_env(), seed=0, backend='numba')\n"
        "    team.training.optimal = optimal\n"
        "    start = time.perf_counter()\n"
        "    team.learn(1)\n"
        "    times.append(time.perf_counter() - start)\n"
        "print(json.dumps(times[0] - times[1]))\n"
    )
    with tempfile.TemporaryDirectory() as cache:
        return run_json(probe, src, cache)


def cpu_rate(team, steps: int, repeats: int) -> list[float]:
    """Steps per CPU second of `repeats` calls ``learn(steps)`` continuing one team."""
    rates = []
    for _ in range(repeats):
        start = time.process_time()
        team.learn(steps)
        rates.append(steps / (time.process_time() - start))
    return rates


def maze_rates(steps: int, repeats: int) -> dict[str, float]:
    """(child process) median CPU steps/s on the maze per algorithm."""
    import cql_agents
    from cql_agents.metrics import optimal_action_mask
    from topo_nav_env import maze_v0

    optimal = optimal_action_mask(maze_v0.parallel_env().model)
    out = {}
    for name in ALGORITHMS:
        team = getattr(cql_agents, name)(maze_v0.parallel_env(), seed=0, backend="numba")
        team.training.optimal = optimal
        team.learn(1_000)  # loads the kernel
        out[name] = statistics.median(cpu_rate(team, steps, repeats))
    return out


def warehouse_rates(steps: int, repeats: int) -> dict[str, dict[str, float]]:
    """(child process) median CPU steps/s on warehouse_v0 with 3 robots, factored and dense."""
    import cql_agents
    from cql_agents.fast import state
    from cql_agents.metrics import optimal_action_mask
    from topo_nav_env import warehouse_v0

    def make():
        return warehouse_v0.parallel_env(num_robots=3)

    optimal = optimal_action_mask(make().model)
    memo_rows = state.MEMO_ROWS
    out: dict[str, dict[str, float]] = {}
    for name in ALGORITHMS:
        cls = getattr(cql_agents, name)
        teams = {mode: cls(make(), seed=0, backend="numba") for mode in ("factored", "dense")}
        rates: dict[str, list[float]] = {mode: [] for mode in teams}
        for _ in range(repeats):  # interleaved
            for mode, team in teams.items():
                state.MEMO_ROWS = memo_rows if mode == "factored" else 2**62
                team.training.optimal = optimal
                if team.num_timesteps == 0:
                    team.learn(1_000)
                rates[mode] += cpu_rate(team, steps, 1)
        state.MEMO_ROWS = memo_rows
        out[name] = {mode: statistics.median(r) for mode, r in rates.items()}
    return out


def run_child(src: Path, kind: str, steps: int, repeats: int, cache: str) -> dict:
    code = (
        "import json, sys\n"
        f"sys.path.insert(0, {str(Path(__file__).parent)!r})\n"
        "import compiled_factored as b\n"
        f"print(json.dumps(b.{kind}_rates({steps}, {repeats})))\n"
    )
    return run_json(code, src, cache)


def run_json(code: str, src: Path, cache: str):
    """What the Python `code` prints last, as JSON, run on `src` with numba's cache in `cache`."""
    out = subprocess.run(
        [sys.executable, "-c", code],
        env=child_env(src, cache),
        capture_output=True,
        text=True,
        check=True,
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--reference-src", type=Path, help="src directory of the reference code")
    parser.add_argument("--steps", type=int, default=2_000_000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--runs", type=int, default=3, help="interleaved maze processes each")
    parser.add_argument("--skip-compile", action="store_true")
    args = parser.parse_args()
    versions = {"this": HERE}
    if args.reference_src is not None:
        versions["reference"] = args.reference_src.resolve()
    caches = {version: tempfile.mkdtemp(prefix=f"numba-{version}-") for version in versions}

    compile_s: dict[str, dict[str, float]] = {}
    if not args.skip_compile:
        for version, src in versions.items():
            compile_s[version] = {name: compile_seconds(name, src) for name in ALGORITHMS}
            print(version, "compile s", compile_s[version], file=sys.stderr, flush=True)
    warehouse = run_child(HERE, "warehouse", args.steps, args.repeats, caches["this"])
    print("warehouse", warehouse, file=sys.stderr, flush=True)
    maze: dict[str, list[dict[str, float]]] = {version: [] for version in versions}
    for _ in range(args.runs):
        for version, src in versions.items():
            maze[version].append(run_child(src, "maze", args.steps, args.repeats, caches[version]))
            print(version, "maze", maze[version][-1], file=sys.stderr, flush=True)

    print(f"\nkernel CPU steps/s, {args.steps:,} steps per call, median of {args.repeats}\n")
    print("| algorithm | warehouse 3 robots factored | same world dense | ratio |")
    print("|---|---|---|---|")
    for name in ALGORITHMS:
        f, d = warehouse[name]["factored"], warehouse[name]["dense"]
        print(f"| {name} | {f:,.0f} | {d:,.0f} | {f / d:.2f}x |")
    print(f"\nmaze (dense), median of {args.runs} interleaved processes\n")
    print("| algorithm | " + " | ".join(versions) + " | ratio | compile s " + " / ".join(versions))
    print("|---|" + "---|" * len(versions) + "---|---|")
    for name in ALGORITHMS:
        medians = [statistics.median(run[name] for run in maze[v]) for v in versions]
        ratio = medians[0] / medians[-1]
        compiled = " / ".join(f"{compile_s[v][name]:.1f}" for v in compile_s) or "-"
        cells = " | ".join(f"{m:,.0f}" for m in medians)
        print(f"| {name} | {cells} | {ratio:.3f}x | {compiled} |")


if __name__ == "__main__":
    main()
