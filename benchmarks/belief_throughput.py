"""Throughput of `BeliefStateWrapper` on the maze, next to the unwrapped maze step, and of the
compiled learners (``backend="numba"``) with and without it.

Usage::

    python benchmarks/belief_throughput.py [--steps 20000] [--repeats 7] [--noise 0.1]
    python benchmarks/belief_throughput.py --compiled-steps 1000000 --algorithm CQL
    python benchmarks/belief_throughput.py --skip-wrapper      # the compiled comparison only

Wrapper: random joint actions are drawn in advance as dicts of Python ints; each repeat steps
every configuration through the same actions (resetting when an episode ends), the
configurations interleaved so background load hits them alike. Printed: the median steps/s over
the repeats by wall clock (what the targets refer to) and by process CPU time (insensitive to
other processes on the machine), with the load average, and the targets.

Compiled: ``learn(--compiled-steps)`` of the algorithm (library defaults) on the bare maze and on
the belief-wrapped maze, one model each continuing across the repeats, the two interleaved;
env steps/s (per-call overhead included) as medians, and the ratio belief / bare (target: the
whole belief loop, sensing and the exact filter included, at >= 0.35x the bare loop).
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import numpy as np

from topo_nav_env import maze_v0
from topo_nav_env.wrappers import BeliefStateWrapper

TARGETS = {"wrapped mls": 50_000, "wrapped belief": 10_000}
COMPILED_RATIO = 0.35  # belief-wrapped compiled loop / bare compiled loop, env steps/s


def run_once(env, actions) -> tuple[float, float]:
    """(wall seconds, CPU seconds) for stepping through `actions`."""
    wall, cpu = time.perf_counter(), time.process_time()
    for act in actions:
        if not env.agents:
            env.reset()
        env.step(act)
    return time.perf_counter() - wall, time.process_time() - cpu


def wrapper_throughput(args) -> None:
    rng = np.random.default_rng(0)
    draws = rng.integers(0, 3, size=(args.steps, 2)).tolist()
    actions = [{"robot_0": a, "robot_1": b} for a, b in draws]
    envs = {
        "unwrapped": maze_v0.parallel_env(),
        "wrapped mls": BeliefStateWrapper(maze_v0.parallel_env(), args.noise, "mls", seed=0),
        "wrapped belief": BeliefStateWrapper(maze_v0.parallel_env(), args.noise, "belief", seed=0),
    }
    for env in envs.values():
        env.reset(seed=0)
        run_once(env, actions[:2000])  # warm-up: caches, lazily built rows
    walls: dict[str, list[float]] = {name: [] for name in envs}
    cpus: dict[str, list[float]] = {name: [] for name in envs}
    for _ in range(args.repeats):
        for name, env in envs.items():
            wall, cpu = run_once(env, actions)
            walls[name].append(args.steps / wall)
            cpus[name].append(args.steps / cpu)

    print(
        f"maze, sensor_noise={args.noise}, {args.steps} steps x {args.repeats} repeats, "
        f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores"
    )
    print(f"{'configuration':<16}{'wall steps/s':>14}{'CPU steps/s':>14}{'target':>10}  result")
    for name in envs:
        wall, cpu = statistics.median(walls[name]), statistics.median(cpus[name])
        target = TARGETS.get(name)
        verdict = "" if target is None else ("PASS" if wall >= target else "below (wall)")
        shown = "-" if target is None else f"{target:,}"
        print(f"{name:<16}{wall:>14,.0f}{cpu:>14,.0f}{shown:>10}  {verdict}")


def compiled_throughput(args) -> None:
    import cql_agents
    from cql_agents.metrics import optimal_action_mask

    cls = getattr(cql_agents, args.algorithm)
    optimal = optimal_action_mask(maze_v0.parallel_env().model)
    teams = {
        "bare": cls(maze_v0.parallel_env(), seed=0, backend="numba"),
        "belief": cls(
            BeliefStateWrapper(maze_v0.parallel_env(), args.noise, "mls"), seed=0, backend="numba"
        ),
    }
    for team in teams.values():
        team.training.optimal = optimal  # value iteration once, outside the timings
        team.learn(1_000)  # warm-up: the kernel compiled or loaded from numba's cache
    walls: dict[str, list[float]] = {name: [] for name in teams}
    cpus: dict[str, list[float]] = {name: [] for name in teams}
    steps = args.compiled_steps
    for _ in range(args.repeats):
        for name, team in teams.items():
            wall, cpu = time.perf_counter(), time.process_time()
            team.learn(steps)
            walls[name].append(steps / (time.perf_counter() - wall))
            cpus[name].append(steps / (time.process_time() - cpu))
    print(
        f"\ncompiled {args.algorithm} (library defaults), maze, sensor_noise={args.noise}, "
        f"learn({steps:,}) x {args.repeats} repeats, load average {os.getloadavg()[0]:.2f}"
    )
    print(f"{'configuration':<16}{'wall steps/s':>14}{'CPU steps/s':>14}")
    medians = {}
    for name in teams:
        wall, cpu = statistics.median(walls[name]), statistics.median(cpus[name])
        medians[name] = (wall, cpu)
        print(f"{name:<16}{wall:>14,.0f}{cpu:>14,.0f}")
    ratio_wall = medians["belief"][0] / medians["bare"][0]
    ratio_cpu = medians["belief"][1] / medians["bare"][1]
    verdict = "PASS" if ratio_wall >= COMPILED_RATIO else "below (wall)"
    print(
        f"{'belief / bare':<16}{ratio_wall:>14.2f}{ratio_cpu:>14.2f}  target >= "
        f"{COMPILED_RATIO}  {verdict}"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=20_000)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--noise", type=float, default=0.1)
    parser.add_argument("--compiled-steps", type=int, default=1_000_000)
    parser.add_argument("--algorithm", default="CQL", help="a cql_agents class name")
    parser.add_argument("--skip-wrapper", action="store_true")
    parser.add_argument("--skip-compiled", action="store_true")
    args = parser.parse_args()
    if args.repeats < 5:
        parser.error("use at least 5 repeats")
    if not args.skip_wrapper:
        wrapper_throughput(args)
    if not args.skip_compiled:
        compiled_throughput(args)


if __name__ == "__main__":
    main()
