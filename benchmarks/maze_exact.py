"""Steps to a near-optimal policy on the maze, measured exactly (numba backend), over seeds.

    python benchmarks/maze_exact.py [--algos cql,central-q] [--seeds 20] [--budget 1e7]
        [--chunk 2.5e5] [--jobs 2] [--set q_init=12 ...]

Each seed learns in chunks. After each chunk the `predict` policy is screened with 20 Monte-Carlo
episodes (skipped while fewer than half reach the goal without collision, far from the criterion)
and otherwise tabulated on the states it reaches from the start (`solve.tabulate_policy`) and
evaluated *exactly* (`solve.evaluate_policy`, `solve.success_probability`). The run stops at the
first chunk where V^pi(start) >= 0.98 V*(start). Monte-Carlo evaluation alone is too noisy for a
2% criterion here (one episode's return ranges from -10 to 20).

Only the value criterion is used on the maze: the Q*-optimal policy itself reaches the goal
without collision with probability 0.906 (printed below), so the grids' "success >= 99%" is out of
reach for a near-optimal policy there. The success probability of each policy is printed.

Targets: CQL within 1.5x the steps CentralQ needs (its median here) and within 5*10^6,
in >= 95% of 20 seeds, with the library's default hyperparameters; `--set` overrides single
ones (e.g. `--set replay=0 --set tie_break=uniform` for the paper's online learning and
uniform tie-breaking).
"""

from __future__ import annotations

import argparse
import statistics
import time
from concurrent.futures import ProcessPoolExecutor

import numpy as np

from cql_agents import ALGORITHMS, evaluate
from topo_nav.cli import parse_assignment
from topo_nav_env import maze_v0, solve

TARGET_STEPS, TARGET_RATIO, REQUIRED_FRACTION = 5_000_000, 1.5, 0.95


def exact_evaluation(team, model, agents, poses: np.ndarray) -> tuple[float, float]:
    """(V^pi(start), success probability) of the team's `predict` policy (`poses`: every joint
    state's decoded poses)."""

    def choose(s: int) -> int:
        actions = team.predict({agent: poses[s] for agent in agents})
        return int(model.encode_actions(np.array([actions[a] for a in agents])))

    policy, states = solve.tabulate_policy(model, choose)
    start = model.start_state
    value = solve.evaluate_policy(model, policy, states=states)[start]
    success = solve.success_probability(model, policy, horizon=200, states=states)[start]
    return float(value), float(success)


def steps_to_near_optimal(job: tuple) -> dict:
    """One seed: the first step count with V^pi >= 0.98 V* (or None), and how it got there."""
    name, seed, settings, budget, chunk = job
    env = maze_v0.parallel_env()
    model = env.unwrapped.model
    v_star = solve.optimal_q(model)[model.start_state].max()
    screen_env = maze_v0.parallel_env()
    poses = model.decode(np.arange(model.num_states))
    team = ALGORITHMS[name](env, seed=seed, backend="numba", **settings)
    start = time.perf_counter()
    result = {"algo": name, "seed": seed, "reached": None, "ratio": float("nan"), "success": None}
    while team.num_timesteps < budget:
        team.learn(chunk, log_interval=chunk)
        if evaluate(team, screen_env, episodes=20).success_rate < 0.5:
            continue
        value, success = exact_evaluation(team, model, env.possible_agents, poses)
        result.update(ratio=value / v_star, success=success)
        if value >= 0.98 * v_star:
            result["reached"] = team.num_timesteps
            break
    result["steps"], result["seconds"] = team.num_timesteps, time.perf_counter() - start
    return result


def summary(name: str, steps: list[int | None], reference: float | None) -> str:
    done = sorted(s for s in steps if s is not None)
    if len(done) < len(steps):
        median, worst = "-", f"never ({len(steps) - len(done)} seeds)"
    else:
        median, worst = f"{statistics.median(done):,.0f}", f"{max(done):,.0f}"
    line = f"  {name:<16} median {median:>12}  worst {worst:>18}  reached {len(done)}/{len(steps)}"
    within = sum(s is not None and s <= TARGET_STEPS for s in steps) / len(steps)
    line += f"  within 5e6 {within:.0%}"
    if reference is not None:
        bound = TARGET_RATIO * reference
        share = sum(s is not None and s <= bound for s in steps) / len(steps)
        line += f"  within 1.5x central-q median ({bound:,.0f}) {share:.0%}"
    return line


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--algos", default="cql,central-q")
    parser.add_argument("--seeds", type=int, default=20)
    parser.add_argument("--budget", type=float, default=1e7)
    parser.add_argument("--chunk", type=float, default=2.5e5)
    parser.add_argument("--jobs", type=int, default=1, help="worker processes")
    parser.add_argument("--set", action="append", default=[], type=parse_assignment)
    args = parser.parse_args()

    model = maze_v0.parallel_env().unwrapped.model
    optimal = solve.greedy_policy(solve.optimal_q(model))
    success = solve.success_probability(model, optimal, horizon=200)[model.start_state]
    print(f"V*(start) = {solve.optimal_q(model)[model.start_state].max():.4f}; the Q*-optimal")
    print(f"policy reaches the goal without collision with probability {success:.3f}\n")

    jobs, settings = [], {}
    for name in args.algos.split(","):
        settings[name] = dict(args.set)
        jobs += [(name, s, settings[name], args.budget, int(args.chunk)) for s in range(args.seeds)]
    results: dict[str, list[int | None]] = {name: [] for name in settings}
    with ProcessPoolExecutor(args.jobs) as pool:
        for r in pool.map(steps_to_near_optimal, jobs):
            results[r["algo"]].append(r["reached"])
            success = "-" if r["success"] is None else f"{r['success']:.3f}"
            print(
                f"{r['algo']:<12} seed {r['seed']:>2}: V^pi/V* {r['ratio']:.3f}, success {success}"
                f" at {r['steps']:,} steps ({'reached' if r['reached'] else 'not reached'};"
                f" {r['seconds']:.0f} s)",
                flush=True,
            )
    central = results.get("central-q")
    reference = None
    if central and all(s is not None for s in central):
        reference = statistics.median(central)
    print(f"\nsteps to V^pi >= 0.98 V* (budget {args.budget:,.0f}, chunks {args.chunk:,.0f}):")
    for name, steps in results.items():
        print(f"  settings {settings[name]}")
        print(summary(name, steps, reference if name != "central-q" else None))


if __name__ == "__main__":
    main()
