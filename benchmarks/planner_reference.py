"""The prioritised planner as a reference: its success and return against V*, and its cost a step.

    python benchmarks/planner_reference.py [--episodes 1000] [--worlds grid-2x2,warehouse-4,...]

Per world: V*(start) measured in this run (`topo_nav.registry.optimal_value`: dense value
iteration where the exact model fits, factored value iteration up to 4 robots on the warehouse);
the planner's exact V^pi(start) and success probability within ``max_cycles`` steps, on the
joint states it reaches from the start (its Markov chain, built from the world's per-robot
motion rows, so no dense model is needed); and a Monte-Carlo evaluation of `episodes` episodes
(`evaluate_monte_carlo`, seeds 0, 1, ...): success, collisions, mean length, return ± SE, and the
planner's time a step (mean, median and 99th percentile of its `predict` calls). Past 4 robots there
is no V*: the planner's success and return are the reference there.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from topo_nav.registry import optimal_value
from topo_nav_env import grid_v0, maze_v0, warehouse_v0
from topo_nav_env.planners import PrioritizedPlanner, evaluate_monte_carlo

WORLDS = {
    "grid-2x2": lambda: grid_v0.parallel_env(size=2),
    "grid-3x3": lambda: grid_v0.parallel_env(size=3),
    "grid-3x3-3": lambda: grid_v0.parallel_env(size=3, num_robots=3),
    "maze": maze_v0.parallel_env,
    **{
        f"warehouse-{n}": (lambda n=n: warehouse_v0.parallel_env(num_robots=n)) for n in range(2, 9)
    },
    # the largest layout the worlds take today (8 robots at most): the 16-aisle warehouse
    "warehouse-8-aisles16": lambda: warehouse_v0.parallel_env(num_robots=8, aisles=16),
}
EXACT_UP_TO = 4  # robots: the chain of 5+ robots is left to Monte Carlo (there is no V* anyway)


class Timed:
    """A policy's `predict`, timed call by call."""

    def __init__(self, policy: PrioritizedPlanner) -> None:
        self.policy, self.seconds = policy, []

    def predict(self, observations):
        start = time.perf_counter()
        actions = self.policy.predict(observations)
        self.seconds.append(time.perf_counter() - start)
        return actions


def exact(env, planner: PrioritizedPlanner, max_states: int = 500_000) -> tuple[float, float, int]:
    """V^pi(start), the probability of reaching the goals with no collision within max_cycles,
    and the number of joint states the planner reaches from the start."""
    dynamics = env.unwrapped.dynamics
    index, states, rows = {dynamics.start_state: 0}, [dynamics.start_state], []
    for state in states:  # (grows as new states are met: a breadth-first walk)
        if len(states) > max_states:
            raise RuntimeError(f"the planner reaches more than {max_states:,} joint states")
        poses = dynamics.decode(state)
        row = []
        if not dynamics.is_terminal(state):
            here = [dynamics.pose_node[p] for p in poses]
            cdf, nexts = dynamics.joint_outcomes(poses, planner.joint_actions(poses))
            for prob, nxt in zip(np.diff([0.0, *cdf]), nexts, strict=True):
                target = dynamics.decode(nxt)
                nodes = [dynamics.pose_node[p] for p in target]
                _, reward, collision, _, _ = dynamics.outcome(here, nxt, target, nodes)
                row.append((prob, index.setdefault(nxt, len(states)), reward, collision))
                if len(index) > len(states):
                    states.append(nxt)
        rows.append(row)
    width = max(len(row) for row in rows)
    pad = [(0.0, 0, 0.0, True)] * width
    prob, nxt, reward, collision = (
        np.array([[o[k] for o in (row + pad)[:width]] for row in rows]) for k in range(4)
    )
    nxt = nxt.astype(np.int64)
    terminal = np.array([not row for row in rows])
    gamma, values = env.unwrapped.gamma, np.zeros(len(rows))
    for _ in range(10_000):
        new = (prob * (reward + gamma * values[nxt])).sum(axis=1)
        if np.abs(new - values).max() < 1e-10:
            break
        values = new
    safe, success = prob * (1 - collision), terminal.astype(float)
    for _ in range(env.unwrapped.max_cycles):
        success = np.where(terminal, 1.0, (safe * success[nxt]).sum(axis=1))
    return float(values[0]), float(success[0]), len(rows)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=1000)
    parser.add_argument("--worlds", default=",".join(WORLDS))
    args = parser.parse_args()
    print(
        "world                 N  V*(start)  exact V^pi  / V*    exact success  states   "
        "MC success  collisions  return ± SE       / V*    length  ms/step (mean, median, p99)"
    )
    for name in args.worlds.split(","):
        env = WORLDS[name]()
        robots = len(env.possible_agents)
        planner = PrioritizedPlanner(env)
        v_star = optimal_value(env) if robots <= EXACT_UP_TO else None
        value = success = reached = None
        if robots <= EXACT_UP_TO:
            value, success, reached = exact(env, planner)
        timed = Timed(planner)
        mc = evaluate_monte_carlo(env, timed, episodes=args.episodes, seed=0)
        ms = [1e3 * np.mean(timed.seconds), *(1e3 * np.percentile(timed.seconds, [50, 99]))]

        def cell(x, fmt: str, width: int) -> str:
            return (format(x, fmt) if x is not None else "-").rjust(width)

        print(
            f"{name:<21} {robots}  {cell(v_star, '.4f', 9)}  {cell(value, '.4f', 10)}  "
            f"{cell(value / v_star if value is not None and v_star else None, '.3f', 5)}  "
            f"{cell(success, '.4f', 13)}  {cell(reached, ',', 7)}   {mc.success_rate:10.1%}  "
            f"{mc.collision_rate:10.1%}  {mc.mean_return:7.3f} ± {mc.standard_error:.3f}  "
            f"{cell(mc.mean_return / v_star if v_star else None, '.3f', 5)}  "
            f"{mc.mean_length:6.1f}  {ms[0]:.2f}, {ms[1]:.2f}, {ms[2]:.2f}",
            flush=True,
        )


if __name__ == "__main__":
    main()
