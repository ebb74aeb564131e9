"""SuperSuit + Stable-Baselines3: one PPO policy shared by the robots, over vectorised copies.

```bash
pip install "topo-nav[interop]"
python examples/supersuit_sb3_ppo.py                    # 2x2 grid, 20,000 steps (~10 s of CPU)
python examples/supersuit_sb3_ppo.py --size 3 --timesteps 200000
```

`supersuit.pettingzoo_env_to_vec_env_v1` turns the ParallelEnv into a vector env with one slot per
robot, and `concat_vec_envs_v1` concatenates ``--copies`` of it (in this process with
``--cpus 0``, else in subprocesses) into one SB3 `VecEnv`: PPO then trains one policy on every
robot's transitions (parameter sharing). ``obs_type="coords"`` gives each robot a float32 vector
of every robot's normalised row, column and heading, which the MLP takes as it is, plus its own
index appended by `supersuit.agent_indicator_v0` so the shared policy can tell the robots apart
(they observe the same joint pose).

SuperSuit quirks this example works around (SuperSuit 3.11, SB3 2.x):

- **No ``seed``**: `PPO(..., seed=...)` and `VecEnv.seed` raise AttributeError
  (``ConcatVecEnv`` has no ``seed``); the copies are seeded through
  ``vec_env.venv.reset(seed=...)`` (copy i gets seed + i) and SB3's own generators with
  `set_random_seed`.
- **Truncation counts as termination**: SuperSuit's SB3 wrapper reports ``done`` without
  ``TimeLimit.truncated``, so PPO does not bootstrap at the ``max_cycles`` limit.
- `cql_agents.sb3` has an in-house SB3 `VecEnv` adapter without these quirks.

`main(argv)` returns the trained PPO model; the tests run it for a few hundred steps.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np
import supersuit as ss
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.utils import set_random_seed

from topo_nav_env import grid_v0


def make_world(size: int, max_cycles: int):
    """The grid, coordinates observed, each robot's index appended to its observation."""
    world = grid_v0.parallel_env(size=size, max_cycles=max_cycles, obs_type="coords")
    return ss.agent_indicator_v0(world)


def make_vec_env(world, copies: int, cpus: int, seed: int):
    """``copies`` of the ParallelEnv `world`, one SB3 VecEnv slot per robot per copy, seeded."""
    vec_env = ss.pettingzoo_env_to_vec_env_v1(world)
    vec_env = ss.concat_vec_envs_v1(vec_env, copies, num_cpus=cpus, base_class="stable_baselines3")
    vec_env.venv.reset(seed=seed)  # copy i: reset(seed=seed + i); VecEnv.seed raises here
    return vec_env


def team_return(model: PPO, size: int, max_cycles: int, seed: int) -> float:
    """The team return of one greedy episode of the trained policy on a fresh world."""
    world = make_world(size, max_cycles)
    observations, _ = world.reset(seed=seed)
    total = 0.0
    while world.agents:
        actions = {
            a: int(model.predict(observations[a], deterministic=True)[0]) for a in world.agents
        }
        observations, rewards, *_ = world.step(actions)
        total += float(next(iter(rewards.values())))
    return total


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", type=int, default=2, help="grid side")
    parser.add_argument("--timesteps", type=int, default=20_000, help="robot steps to train")
    parser.add_argument("--max-cycles", type=int, default=50, help="steps before truncation")
    parser.add_argument("--copies", type=int, default=4, help="concatenated copies of the world")
    parser.add_argument("--cpus", type=int, default=0, help="subprocesses (0: this process)")
    parser.add_argument("--seed", type=int, default=0)
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> PPO:
    args = parse_args(argv)
    torch.set_num_threads(1)  # small networks: threads cost more than they bring
    set_random_seed(args.seed)
    world = make_world(args.size, args.max_cycles)
    vec_env = make_vec_env(world, args.copies, args.cpus, args.seed)
    model = PPO("MlpPolicy", vec_env, n_steps=128, batch_size=256, gamma=0.95, verbose=0)
    model.learn(total_timesteps=args.timesteps)
    vec_env.close()
    returns = [team_return(model, args.size, args.max_cycles, args.seed + k) for k in range(5)]
    print(
        f"{model.num_timesteps} robot steps; greedy team return {np.mean(returns):.2f} "
        f"over {len(returns)} episodes",
        flush=True,
    )
    return model


if __name__ == "__main__":
    main(sys.argv[1:])
