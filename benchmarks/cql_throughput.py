"""Throughput of the tabular learners' `learn` through the ParallelEnv (Python backend).

    python benchmarks/cql_throughput.py [--world grid-3x3] [--steps 20000] [--repeats 5]

For each algorithm: env steps per second of ``model.learn`` on the same env and loop, as the
median over `repeats` runs (each on a fresh model, after a 2,000-step warm-up so the tables and
histories are past their first fills). Reported: wall-clock steps/s (median and best of the
repeats: on a shared machine the best is the least disturbed run), process-CPU steps/s (less
sensitive to other load, but coarse on some virtualised hosts) and the median per-repeat ratio
of per-step time to IndependentQ. Targets: CQL >= 20,000 steps/s, and CQL's per-step time at most 2x that
of IndependentQ on the same loop.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

from cql_agents import ALGORITHMS
from topo_nav import registry

TARGET_RATE = 20_000
TARGET_RATIO = 2.0


def make_env(world: str):
    """A world by its CLI name (grid-2x2, grid-3x3, maze, ...)."""
    return registry.make_env_fn(world)()


def run_once(name: str, world: str, steps: int, seed: int, warmup: int = 2_000):
    """(wall, cpu) steps/s of one fresh model's `learn`, after a warm-up."""
    model = ALGORITHMS[name](make_env(world), seed=seed)
    model.learn(warmup, log_interval=warmup)
    w0, c0 = time.perf_counter(), time.process_time()
    model.learn(steps, log_interval=1_000)
    w1, c1 = time.perf_counter(), time.process_time()
    return steps / (w1 - w0), steps / max(c1 - c0, 1e-9)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--world", default="grid-3x3")
    parser.add_argument("--steps", type=int, default=20_000)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--algos", default=",".join(ALGORITHMS))
    args = parser.parse_args(argv)
    names = args.algos.split(",")
    if "independent-q" not in names:
        names.append("independent-q")
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"world {args.world}, {args.steps:,} steps x {args.repeats} repeats (median), "
          f"load average {load:.1f} on {os.cpu_count()} CPUs")  # fmt: skip
    # interleaved: every repeat runs every algorithm, so a burst of load hits them alike and
    # the per-repeat ratios to IndependentQ stay comparable
    runs: dict[str, list[tuple[float, float]]] = {name: [] for name in names}
    for seed in range(args.repeats):
        for name in names:
            runs[name].append(run_once(name, args.world, args.steps, seed))
    base = runs["independent-q"]

    def ratio(name: str, column: int) -> float:  # median over repeats of time(name) / time(IQ)
        pairs = zip(runs[name], base, strict=True)
        return statistics.median(b[column] / r[column] for r, b in pairs)

    print(
        f"{'algorithm':<16}{'wall median':>12}{'wall best':>11}{'cpu median':>12}"
        f"{'x IQ wall':>11}{'x IQ cpu':>10}"
    )
    for name, values in runs.items():
        wall = statistics.median(v[0] for v in values)
        best = max(v[0] for v in values)
        cpu = statistics.median(v[1] for v in values)
        print(
            f"{name:<16}{wall:>12,.0f}{best:>11,.0f}{cpu:>12,.0f}"
            f"{ratio(name, 0):>11.2f}{ratio(name, 1):>10.2f}"
        )
    if "cql" in runs:
        wall = statistics.median(v[0] for v in runs["cql"])
        best = max(v[0] for v in runs["cql"])
        print()
        print(
            f"CQL env steps/s: median {wall:,.0f}, best {best:,.0f} (wall clock)"
            f"   target >= {TARGET_RATE:,}"
        )
        print(
            f"CQL per-step time / IndependentQ: {ratio('cql', 0):.2f} wall, "
            f"{ratio('cql', 1):.2f} cpu   target <= {TARGET_RATIO}"
        )


if __name__ == "__main__":
    main()
