"""Tianshou 2.x: independent DQN learners on the AEC grid, one per robot.

```bash
pip install "topo-nav[interop]"
python examples/tianshou_dqn.py                 # 2x2 grid, 5 epochs (~30 s of CPU)
python examples/tianshou_dqn.py --size 3 --epochs 20
```

Tianshou plays PettingZoo's AEC API: `tianshou.env.PettingZooEnv` wraps ``grid_v0.env()`` (the
AEC form of the world; the robots act in turn and the joint step happens once both have acted),
and each transition carries the acting agent's id, so `MultiAgentOffPolicyAlgorithm` sends every
robot's transitions to its own DQN. With ``obs_type="one_hot"`` the observation is a float32
vector the Q-network takes as it is. The robots share one reward; the per-agent returns Tianshou
reports are reduced to robot_0's (`multi_agent_return_reduction`), which is the team return.
Each epoch prints the test return; on the 2x2 grid it reached 10 (of 20) by epoch 5 here.
`main(argv)` returns the training's `InfoStats`; the tests run it with one short epoch.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np
import torch
from tianshou.algorithm import DQN, MultiAgentOffPolicyAlgorithm
from tianshou.algorithm.modelfree.dqn import DiscreteQLearningPolicy
from tianshou.algorithm.optim import AdamOptimizerFactory
from tianshou.data import Collector, CollectStats, InfoStats, VectorReplayBuffer
from tianshou.env import DummyVectorEnv
from tianshou.env.pettingzoo_env import PettingZooEnv
from tianshou.trainer import OffPolicyTrainerParams
from tianshou.utils.net.common import Net

from topo_nav_env import grid_v0


def make_env(size: int, max_cycles: int) -> PettingZooEnv:
    return PettingZooEnv(grid_v0.env(size=size, max_cycles=max_cycles, obs_type="one_hot"))


def make_algorithm(env: PettingZooEnv, gamma: float) -> MultiAgentOffPolicyAlgorithm:
    """One DQN per robot, each with its own Q-network and optimiser."""
    learners = []
    for _ in env.agents:
        net = Net(
            state_shape=env.observation_space.shape,
            action_shape=int(env.action_space.n),
            hidden_sizes=[64, 64],
        )
        policy = DiscreteQLearningPolicy(
            model=net, action_space=env.action_space, eps_training=0.2, eps_inference=0.0
        )
        learners.append(
            DQN(
                policy=policy,
                optim=AdamOptimizerFactory(lr=1e-3),
                gamma=gamma,
                target_update_freq=100,
            )
        )
    return MultiAgentOffPolicyAlgorithm(algorithms=learners, env=env)


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", type=int, default=2, help="grid side")
    parser.add_argument("--epochs", type=int, default=5)
    parser.add_argument("--epoch-steps", type=int, default=1000, help="env steps per epoch")
    parser.add_argument("--max-cycles", type=int, default=50, help="steps before truncation")
    parser.add_argument("--envs", type=int, default=4, help="training envs (test envs too)")
    parser.add_argument("--seed", type=int, default=0)
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> InfoStats:
    args = parse_args(argv)
    np.random.seed(args.seed)  # noqa: NPY002  (Tianshou explores and samples with numpy's global)
    torch.manual_seed(args.seed)
    torch.set_num_threads(1)  # small networks: threads cost more than they bring

    def env_fn() -> PettingZooEnv:
        return make_env(args.size, args.max_cycles)

    train_envs = DummyVectorEnv([env_fn] * args.envs)
    test_envs = DummyVectorEnv([env_fn] * args.envs)
    train_envs.seed(args.seed)  # env i gets seed + i
    test_envs.seed(args.seed + args.envs)
    algorithm = make_algorithm(env_fn(), gamma=0.95)

    train_collector = Collector[CollectStats](
        algorithm,
        train_envs,
        VectorReplayBuffer(20_000, len(train_envs)),
        exploration_noise=True,
    )
    test_collector = Collector[CollectStats](algorithm, test_envs)
    train_collector.reset()
    train_collector.collect(n_step=500, random=True)  # warm-up transitions before learning
    result = algorithm.run_training(
        OffPolicyTrainerParams(
            training_collector=train_collector,
            test_collector=test_collector,
            max_epochs=args.epochs,
            epoch_num_steps=args.epoch_steps,
            collection_step_num_env_steps=2 * args.envs,
            test_step_num_episodes=args.envs,
            batch_size=64,
            update_step_num_gradient_steps_per_sample=0.25,
            multi_agent_return_reduction=lambda returns: returns[:, 0],
            test_in_training=False,
            show_progress=False,
        )
    )
    test_collector.reset()
    final = test_collector.collect(n_episode=args.envs)
    print(
        f"best test return {result.best_reward:.2f}; after training "
        f"{final.returns[:, 0].mean():.2f} over {final.n_collected_episodes} episodes",
        flush=True,
    )
    return result


if __name__ == "__main__":
    main(sys.argv[1:])
