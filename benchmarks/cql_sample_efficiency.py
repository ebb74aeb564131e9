"""Steps to coordination per world and algorithm, default hyperparameters, over seeds.

    python benchmarks/cql_sample_efficiency.py [--world grid-2x2,grid-3x3] [--seeds 20]
        [--algos cql,independent-q,joint-action-q,central-q] [--budget 2] [--jobs 2]
        [--set q_init=10 --set omega=0.6]   # hyperparameters other than the defaults

Each seed learns in chunks (1,000 steps on grid 2x2, 2,500 on grid 3x3, 2% of the target
otherwise); after each chunk the `predict` policy is evaluated with
``evaluate(model, env, episodes=200)`` and the run stops at the first chunk where it is
*coordinated* (`Evaluation.coordinated`): success (joint goal, no collision) >= 99% and mean
discounted return >= 98% of V*(start) from value iteration on the exact model. A run that is not
coordinated within ``budget x target`` steps counts as not reached (shown as ">N").

Targets, in >= 95% of 20 seeds: grid 2x2 within 10^4 steps, grid 3x3 within 5*10^4.
"""

from __future__ import annotations

import argparse
import math
import statistics
import time
from concurrent.futures import ProcessPoolExecutor

from cql_agents import ALGORITHMS, evaluate
from topo_nav import registry
from topo_nav.cli import parse_assignment
from topo_nav_env.solve import value_iteration

TARGETS = {"grid-2x2": 10_000, "grid-3x3": 50_000, "maze": 5_000_000}
CHUNKS = {"grid-2x2": 1_000, "grid-3x3": 2_500}
REQUIRED_FRACTION = 0.95


def make_env(world: str):
    """A world by its CLI name (grid-2x2, grid-3x3, maze, ...)."""
    return registry.make_env_fn(world)()


def optimal_start_value(world: str) -> float:
    model = make_env(world).model
    return float(value_iteration(model).max(axis=1)[model.start_state])


def steps_to_coordination(job: tuple) -> tuple[int | None, float]:
    """(steps at the first coordinated evaluation or None, wall seconds) for one seed."""
    world, name, seed, chunk, budget, v_star, settings = job
    start = time.perf_counter()
    model = ALGORITHMS[name](make_env(world), seed=seed, **settings)
    eval_env = make_env(world)
    while model.num_timesteps < budget:
        model.learn(chunk, log_interval=chunk)
        if evaluate(model, eval_env, episodes=200).coordinated(v_star):
            return model.num_timesteps, time.perf_counter() - start
    return None, time.perf_counter() - start


def summarise(world: str, name: str, results: list[int | None], budget: int) -> str:
    target = TARGETS.get(world)
    values = [math.inf if r is None else r for r in results]
    median = statistics.median(values)
    worst = max(values)

    def show(x: float) -> str:
        return f">{budget:,}" if math.isinf(x) else f"{x:,.0f}"

    line = f"{world:<10}{name:<16}{len(results):>6}{show(median):>12}{show(worst):>12}"
    if target is not None:
        within = sum(v <= target for v in values) / len(values)
        verdict = "ok" if within >= REQUIRED_FRACTION else "MISSED"
        line += f"{target:>12,}{within:>10.0%}  {verdict}"
    return line


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--world",
        default="grid-2x2,grid-3x3",
        help="comma list of CLI world names: grid-2x2, grid-3x3, maze",
    )
    parser.add_argument("--seeds", type=int, default=20)
    parser.add_argument("--algos", default="cql", help=f"comma list of {sorted(ALGORITHMS)}")
    parser.add_argument(
        "--budget", type=float, default=2.0, help="stop a seed at budget x target steps"
    )
    parser.add_argument("--chunk", type=int, default=None, help="steps between evaluations")
    parser.add_argument("--jobs", type=int, default=1, help="worker processes")
    parser.add_argument("--verbose", action="store_true", help="print every seed")
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        type=parse_assignment,
        metavar="NAME=VALUE",
        help="a hyperparameter instead of its default (repeatable)",
    )
    args = parser.parse_args(argv)
    settings = dict(args.set)
    if settings:
        print(f"settings: {settings}")
    print(
        f"{'world':<10}{'algorithm':<16}{'seeds':>6}{'median':>12}{'worst':>12}"
        f"{'target':>12}{'within':>10}"
    )
    for world in args.world.split(","):
        target = TARGETS.get(world, 50_000)
        budget = int(args.budget * target)
        chunk = args.chunk or CHUNKS.get(world, max(1, target // 50))
        v_star = optimal_start_value(world)
        for name in args.algos.split(","):
            if name not in ALGORITHMS:
                raise SystemExit(f"unknown algorithm {name!r}; choose from {sorted(ALGORITHMS)}")
            jobs = [
                (world, name, seed, chunk, budget, v_star, settings) for seed in range(args.seeds)
            ]
            start = time.perf_counter()
            if args.jobs > 1:
                with ProcessPoolExecutor(args.jobs) as pool:
                    outcomes = list(pool.map(steps_to_coordination, jobs))
            else:
                outcomes = [steps_to_coordination(job) for job in jobs]
            results = [steps for steps, _ in outcomes]
            if args.verbose:
                print(f"  {world} {name} per seed: {results}")
            elapsed = time.perf_counter() - start
            print(summarise(world, name, results, budget) + f"   ({elapsed:.0f} s)", flush=True)


if __name__ == "__main__":
    main()
