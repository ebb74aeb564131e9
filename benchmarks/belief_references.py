"""Reference policies on the maze under sensor noise: Q*-MLS and QMDP against V*(start).

Usage::

    python benchmarks/belief_references.py [--noise 0.1] [--episodes 1000] [--seed 0]
                                           [--se-fraction 0.01 --max-episodes 20000]

Both planners act on the `BeliefStateWrapper`'s belief with the true Q* of the maze
(`topo_nav_env.planners`) and are evaluated by Monte Carlo on the same episodes (episode i
seeded ``seed + i``: common random numbers), at ``--noise`` and at noise 0, where the MLS is the
true state and both must equal V* up to Monte-Carlo error. Printed per row: mean discounted
return ± its standard error, its distance to V* in SEs, success and collision rates, mean
length, episodes and wall time; then the paired QMDP - Q*-MLS difference, and the maintainer's
reference figures (noise 0.1, 1,000 episodes) next to ours. With ``--se-fraction`` every
evaluation runs until its SE is at most that fraction of V* (``--episodes`` is then the minimum,
``--max-episodes`` the cap).
"""

from __future__ import annotations

import argparse
import math
import time

from topo_nav_env import maze_v0, solve
from topo_nav_env.planners import QMDP, QStarMLS, evaluate_monte_carlo, paired_difference
from topo_nav_env.wrappers import BeliefStateWrapper

# measured by a maintainer: noise 0.1, the maze, 1,000 episodes (mean, SE)
REFERENCE = {"V*": 5.72, "Q*-MLS": (5.15, 0.07), "QMDP": (5.55, 0.10)}
PLANNERS = {"Q*-MLS": QStarMLS, "QMDP": QMDP}

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("--noise", type=float, default=0.1, help="sensor noise of the main rows")
parser.add_argument("--episodes", type=int, default=1000)
parser.add_argument("--seed", type=int, default=0, help="episode i is seeded seed + i")
parser.add_argument("--se-fraction", type=float, default=None, help="target SE as a share of V*")
parser.add_argument("--max-episodes", type=int, default=20_000, help="cap with --se-fraction")
args = parser.parse_args()

# ---- V* of the maze from the exact model
begin = start = time.perf_counter()
model = maze_v0.parallel_env().unwrapped.model
q_star = solve.optimal_q(model)
v_star = float(q_star[model.start_state].max())
target_se = None if args.se_fraction is None else args.se_fraction * v_star
print(f"maze: {model.num_states} joint states, gamma {model.gamma}")
print(f"V*(start) = {v_star:.4f}   (model + value iteration {time.perf_counter() - start:.2f} s)")
if target_se is not None:
    print(f"target SE = {args.se_fraction:g} V* = {target_se:.4f}, cap {args.max_episodes}")
print()

# ---- each planner on the same episodes, at --noise and without noise
header = (
    f"{'noise':>5}  {'policy':<7} {'mean ± SE':>16} {'(mean-V*)/SE':>12} {'success':>8} "
    f"{'collide':>8} {'length':>7} {'episodes':>8} {'wall s':>7}"
)
print(header)
print("-" * len(header))
results = {}
for noise in dict.fromkeys([args.noise, 0.0]):
    env = BeliefStateWrapper(maze_v0.parallel_env(), sensor_noise=noise, output="mls")
    for name, planner in PLANNERS.items():
        start = time.perf_counter()
        result = evaluate_monte_carlo(
            env,
            planner(env, q=q_star),
            args.episodes,
            args.seed,
            target_se=target_se,
            max_episodes=max(args.max_episodes, args.episodes),
        )
        wall = time.perf_counter() - start
        results[noise, name] = result
        mean, se = result.mean_return, result.standard_error
        print(
            f"{noise:>5g}  {name:<7} {mean:>8.3f} ± {se:<5.3f} {(mean - v_star) / se:>12.2f} "
            f"{result.success_rate:>8.1%} {result.collision_rate:>8.1%} "
            f"{result.mean_length:>7.1f} {result.episodes:>8} {wall:>7.1f}"
        )
print()

# ---- paired differences (meaningful when both ran the same episodes)
for noise in dict.fromkeys([args.noise, 0.0]):
    qmdp, mls = results[noise, "QMDP"], results[noise, "Q*-MLS"]
    if qmdp.episodes == mls.episodes:
        gain, gain_se = paired_difference(qmdp, mls)
        combined = math.hypot(qmdp.standard_error, mls.standard_error)
        print(
            f"noise {noise:g}: QMDP - Q*-MLS = {gain:.3f} ± {gain_se:.3f} paired "
            f"(± {combined:.3f} if the episodes were independent)"
        )
print()

# ---- the maintainer's figures next to ours
if args.noise == 0.1:
    print(f"reference (noise 0.1, 1,000 episodes): V* {REFERENCE['V*']:.2f}, ours {v_star:.2f}")
    for name in PLANNERS:
        ref_mean, ref_se = REFERENCE[name]
        ours = results[0.1, name]
        z = (ours.mean_return - ref_mean) / math.hypot(ours.standard_error, ref_se)
        print(
            f"  {name:<7} reference {ref_mean:.2f} ± {ref_se:.2f}, ours "
            f"{ours.mean_return:.2f} ± {ours.standard_error:.2f} (difference {z:+.1f} combined SE)"
        )
print(f"total wall time {time.perf_counter() - begin:.1f} s")
