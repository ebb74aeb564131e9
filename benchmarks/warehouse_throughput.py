"""ParallelEnv throughput of the warehouse with 2, 3, 4 robots next to the 2-robot 3x3 grid.

Run: ``python benchmarks/warehouse_throughput.py [--robots 2 3 4]``. Each world steps
`Config.steps` times per timed repeat under uniformly random actions drawn in advance (a list of
dicts of Python ints), resetting when ``env.agents`` is empty; the repeats of all worlds are
interleaved, so a slow spell of the shared machine costs every world alike, and every figure is the
median of `Config.repeats` repeats by the wall clock (by the process's CPU time beside it), with
its ratio to the grid's median of the same run (ratio: steps/s over the grid's). A world that cannot be built (the dense joint model
does not fit in memory, or a model-size budget refuses it) is skipped with the reason.

Target: 4 robots on the default warehouse >= 150,000 steps/s and >= 0.35x the grid.
"""

from __future__ import annotations

import argparse
import os
import random
import resource
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from topo_nav_env import grid_v0, warehouse_v0


@dataclass
class Config:
    steps: int = 100_000  # steps per timed repeat
    repeats: int = 7  # timed repeats; the median is reported
    seed: int = 0


@dataclass
class Entry:
    name: str
    run: Callable[[], None]
    build_seconds: float
    wall: list[float]
    cpu: list[float]


def draw_actions(agents: list[str], num_actions: int, count: int, seed: int) -> list[dict]:
    rng = random.Random(seed)
    return [{agent: rng.randrange(num_actions) for agent in agents} for _ in range(count)]


def step_loop(env, actions: list[dict]) -> Callable[[], None]:
    def run() -> None:
        for a in actions:
            env.step(a)
            if not env.agents:
                env.reset()

    return run


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # kB on Linux


def entry(name: str, make: Callable[[], Any], config: Config) -> Entry | None:
    """Build the world (timed), seed it and draw its actions; None, with a message, if it does not
    fit."""
    start = time.perf_counter()
    try:
        env = make()
    except (MemoryError, ValueError) as error:
        print(f"skipped {name}: {type(error).__name__}: {error}")
        return None
    build = time.perf_counter() - start
    env.reset(seed=config.seed)
    agents = list(env.possible_agents)
    actions = draw_actions(agents, int(env.action_space(agents[0]).n), config.steps, config.seed)
    print(f"built {name} in {build:.2f} s (peak RSS of the process so far {peak_rss_mb():,.0f} MB)")
    return Entry(name, step_loop(env, actions), build, [], [])


def measure(entries: list[Entry], config: Config) -> None:
    for item in entries:
        item.run()  # untimed warm-up: first visits of the step rows
    for _ in range(config.repeats):
        for item in entries:
            start, start_cpu = time.perf_counter(), time.process_time()
            item.run()
            item.wall.append(config.steps / (time.perf_counter() - start))
            item.cpu.append(config.steps / max(time.process_time() - start_cpu, 1e-9))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robots", type=int, nargs="+", default=[2, 3, 4])
    parser.add_argument("--steps", type=int, default=Config.steps)
    parser.add_argument("--repeats", type=int, default=Config.repeats)
    args = parser.parse_args()
    config = Config(steps=args.steps, repeats=args.repeats)

    makers: list[tuple[str, Callable[[], Any]]] = [
        ("grid 3x3, 2 robots", lambda: grid_v0.parallel_env(size=3))
    ]
    for n in args.robots:
        makers.append(
            (f"warehouse, {n} robots", lambda n=n: warehouse_v0.parallel_env(num_robots=n))
        )
    entries = [e for name, make in makers if (e := entry(name, make, config)) is not None]
    grid = entries[0]
    measure(entries, config)

    grid_wall, grid_cpu = statistics.median(grid.wall), statistics.median(grid.cpu)
    print(
        f"\nmedian of {config.repeats} repeats of {config.steps:,} steps (wall clock; by CPU time "
        f"beside it); load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores"
    )
    width = max(len(item.name) for item in entries)
    print(
        f"{'world':<{width}}  {'build':>8}  {'steps/s':>10}  {'by CPU':>10}  {'ratio':>6}  "
        f"{'by CPU':>6}  target"
    )
    for item in entries:
        wall, cpu = statistics.median(item.wall), statistics.median(item.cpu)
        target = ">= 150,000 /s and >= 0.35x" if item.name == "warehouse, 4 robots" else ""
        print(
            f"{item.name:<{width}}  {item.build_seconds:>7.2f}s  {wall:>10,.0f}  {cpu:>10,.0f}  "
            f"{wall / grid_wall:>5.2f}x  {cpu / grid_cpu:>5.2f}x  {target}"
        )


if __name__ == "__main__":
    main()
