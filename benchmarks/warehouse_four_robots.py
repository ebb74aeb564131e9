"""CQL with 4 robots on warehouse_v0: success, throughput and memory against their targets.

    python benchmarks/warehouse_four_robots.py [--seeds 10] [--steps 20000000] [--workers 2]

Each seed runs in a process of its own, so that its peak memory (``ru_maxrss``) is its own: CQL
with the default hyperparameters on the compiled backend (``backend="numba"``; the 4-robot tables
do not fit dense, ``tables="auto"`` makes them sparse) learns ``--steps`` steps in chunks of
``--eval-every``; after each chunk a compiled evaluation of ``--episodes`` greedy episodes runs on
another instance of the world. Per seed it prints the first evaluation step with success >= 95%,
the final success, the kernel's steps/s (median over the chunks, learning only), the peak
memory and the states the tables hold; then the targets: success >= 95% within the budget in >= 90%
of the seeds, >= 300,000 steps/s, <= 4 GB. The reference measured in the same run is CQL's kernel
steps/s on the 2-robot warehouse (dense tables and the dense model's stepper). The machine is
shared: the medians are what to quote.
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from cql_agents import CQL
from cql_agents.fast import evaluate_compiled
from topo_nav_env import warehouse_v0

TARGET_SUCCESS, TARGET_SEEDS, TARGET_RATE, TARGET_BYTES = 0.95, 0.9, 300_000, 4 * 10**9


def train_seed(seed: int, robots: int, steps: int, eval_every: int, episodes: int) -> dict:
    """One seed's run (in its own process): the evaluation curve, rates and peak memory."""
    # (optimal_metric=False: its own compiled evaluations measure success, not the training metric)
    team = CQL(
        warehouse_v0.parallel_env(num_robots=robots),
        seed=seed,
        backend="numba",
        optimal_metric=False,
    )
    eval_env = warehouse_v0.parallel_env(num_robots=robots)
    curve, rates, first = [], [], None
    while team.num_timesteps < steps:
        start = time.perf_counter()
        team.learn(min(eval_every, steps - team.num_timesteps), log_interval=eval_every)
        rates.append(eval_every / (time.perf_counter() - start))
        result = evaluate_compiled(team, eval_env, episodes, seed=10_000 + len(curve))
        success = float(result["success"].mean())
        curve.append((team.num_timesteps, success, float(result["discounted_return"].mean())))
        if first is None and success >= TARGET_SUCCESS:
            first = team.num_timesteps
    return {
        "seed": seed,
        "first_success_step": first,
        "final_success": curve[-1][1],
        "curve": curve,
        "steps_per_second": statistics.median(rates[1:] or rates),  # the first compiles
        "peak_bytes": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024,
        "states": team.compiled.rows if team.compiled is not None else None,
        "tables": team.config.tables,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--steps", type=int, default=20_000_000)
    parser.add_argument("--eval-every", type=int, default=1_000_000)
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--robots", type=int, default=4)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", type=Path, default=Path("runs/warehouse-four-robots.json"))
    args = parser.parse_args()

    # the reference, in the same run: CQL's kernel on the 2-robot warehouse (dense)
    reference = train_seed(0, 2, 3_000_000, 1_000_000, 20)["steps_per_second"]
    with ProcessPoolExecutor(args.workers) as pool:
        runs = list(
            pool.map(
                train_seed,
                range(args.seeds),
                [args.robots] * args.seeds,
                [args.steps] * args.seeds,
                [args.eval_every] * args.seeds,
                [args.episodes] * args.seeds,
            )
        )
    print(f"CQL, {args.robots} robots on warehouse_v0, {args.steps:,} steps, compiled backend")
    print("seed  first step success>=95%  final success  steps/s     peak GB  states")
    for run in runs:
        first = f"{run['first_success_step']:,}" if run["first_success_step"] else "never"
        print(
            f"{run['seed']:>4}  {first:>23}  {run['final_success']:>13.2f}  "
            f"{run['steps_per_second']:>10,.0f}  {run['peak_bytes'] / 1e9:>7.2f}  {run['states']:,}"
        )
    reached = sum(run["first_success_step"] is not None for run in runs)
    rate = statistics.median(run["steps_per_second"] for run in runs)
    peak = max(run["peak_bytes"] for run in runs)
    print(
        f"\nsuccess >= 95% within the budget: {reached}/{len(runs)} seeds (target >= "
        f"{TARGET_SEEDS:.0%})\nkernel steps/s, median: {rate:,.0f} (target >= {TARGET_RATE:,}); "
        f"reference, 2 robots in the same run: {reference:,.0f} ({rate / reference:.2f}x)\n"
        f"peak memory, largest seed: {peak / 1e9:.2f} GB (target <= {TARGET_BYTES / 1e9:.0f} GB)"
    )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"args": vars(args) | {"out": str(args.out)}, "runs": runs}))


if __name__ == "__main__":
    main()
