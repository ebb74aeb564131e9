"""Steps to a near-optimal policy on the maze, measured exactly (numba backend).

    python benchmarks/maze_exact.py [--algos cql,central-q] [--seeds 5] [--budget 2e7] [--defaults]

Learns in chunks; after each chunk it tabulates the `predict` policy on every joint state and
evaluates it *exactly* on the model (`solve.evaluate_policy`), and stops at the first chunk where
V^pi(start) >= 0.98 V*(start). Monte-Carlo evaluation is too noisy for a 2% criterion here (one
episode's return ranges from -10 to 20). It also prints the Q*-optimal policy's own success rate:
on the maze the optimal policy accepts some collision risk, so "success >= 99%" is out of reach
for any policy there.

By default the runs use the maze settings `MAZE` (moderate optimism, slowly decaying exploration,
a tight epsilon); `--defaults` uses the library defaults instead.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from cql_agents import ALGORITHMS, evaluate
from topo_nav_env import maze_v0, solve

MAZE = {
    "q_init": 10.0,
    "omega": 0.51,
    "temperature_power": 0.0,
    "explore_power": 0.5,
    "explore_scale": 100.0,
}
MAZE_CQL = {**MAZE, "epsilon_c": 0.05}

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("--algos", default="cql,central-q")
parser.add_argument("--seeds", type=int, default=5)
parser.add_argument("--budget", type=float, default=2e7)
parser.add_argument("--chunk", type=float, default=1e6)
parser.add_argument("--defaults", action="store_true", help="library defaults, not MAZE")
args = parser.parse_args()

env = maze_v0.parallel_env()
model = env.unwrapped.model
q_star = solve.value_iteration(model)
v_star = q_star[model.start_state].max()
poses = model.decode(np.arange(model.num_states))


class Optimal:
    def predict(self, observations):
        s = model.encode(np.asarray(next(iter(observations.values()))))
        joint = model.decode_actions(int(q_star[s].argmax()))
        return dict(zip(env.possible_agents, joint, strict=True))


optimal = evaluate(Optimal(), maze_v0.parallel_env(), episodes=1000)
print(
    f"V*(start) = {v_star:.4f}; the Q*-optimal policy, 1000 episodes: success "
    f"{optimal.success_rate:.1%}, collisions {optimal.collision_rate:.1%}"
)


def policy_table(team) -> np.ndarray:
    """The joint action `predict` takes in every non-terminal joint state."""
    table = np.zeros(model.num_states, dtype=np.int64)
    for s in np.flatnonzero(~model.terminal):
        obs = poses[s]
        actions = team.predict({agent: obs for agent in env.possible_agents})
        table[s] = model.encode_actions(np.array([actions[a] for a in env.possible_agents]))
    return table


results: dict[str, list[int | None]] = {}
for name in args.algos.split(","):
    settings = {} if args.defaults else (MAZE_CQL if name == "cql" else MAZE)
    results[name] = []
    for seed in range(args.seeds):
        team = ALGORITHMS[name](maze_v0.parallel_env(), seed=seed, backend="numba", **settings)
        start, reached, ratio = time.perf_counter(), None, float("nan")
        while team.num_timesteps < args.budget:
            team.learn(int(args.chunk), log_interval=int(args.chunk))
            value = solve.evaluate_policy(model, policy_table(team))[model.start_state]
            ratio = value / v_star
            if ratio >= 0.98:
                reached = team.num_timesteps
                break
        results[name].append(reached)
        print(
            f"{name:<12} seed {seed}: V^pi/V* {ratio:.3f} at {team.num_timesteps:,} steps "
            f"({'reached' if reached else 'not reached'}; {time.perf_counter() - start:.0f} s)",
            flush=True,
        )

print(
    f"\nsteps to V^pi >= 0.98 V* (budget {args.budget:,.0f}), settings "
    f"{'defaults' if args.defaults else 'MAZE'}:"
)
for name, steps in results.items():
    done = [s for s in steps if s is not None]
    median = f"{statistics.median(done):,.0f}" if len(done) == len(steps) else "-"
    worst = f"{max(done):,.0f}" if len(done) == len(steps) else "never (some seeds)"
    print(f"  {name:<12} median {median:>12}  worst {worst:>12}  reached {len(done)}/{len(steps)}")
