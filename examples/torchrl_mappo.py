"""TorchRL MAPPO on the grid: `PettingZooWrapper`, one policy per robot, a centralised critic.

```bash
pip install "topo-nav[interop]"
python examples/torchrl_mappo.py                 # 2x2 grid, 12 iterations (~30 s of CPU)
python examples/torchrl_mappo.py --size 3 --iterations 100
```

The world goes into TorchRL through `torchrl.envs.libs.pettingzoo.PettingZooWrapper`, which
groups ``robot_0`` and ``robot_1`` into one ``"robot"`` group (tensors stacked on an agent
dimension). With ``obs_type="one_hot"`` each robot observes a float32 vector (both robots' cells
one-hot), which an MLP takes as it is; ``return_state=True`` adds the global state (the same
vector) under ``"state"``. The policy is a `MultiAgentMLP` with one network per robot (both
robots observe the same joint pose, so a shared network would give them the same action
distribution); the critic is one network that sees every robot's observation: MAPPO. Each
iteration collects ``--frames-per-batch`` steps with `env.rollout`, computes GAE advantages,
takes a few clipped PPO steps and prints the mean episode return of the batch (the team reward,
per robot). On the 2x2 grid it climbs to ~17 (of 20) within 12 iterations; on the 3x3 grid,
where random play rarely reaches the goals, PPO first learns to stop colliding (return 0) and
had not found the goals after 20 iterations here.
`main(argv)` returns each iteration's mean return; the tests call it with 2 iterations.
"""

from __future__ import annotations

import argparse
import sys

import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torch.distributions import Categorical
from torchrl.envs import RewardSum, TransformedEnv
from torchrl.envs.libs.pettingzoo import PettingZooWrapper
from torchrl.envs.utils import check_env_specs
from torchrl.modules import MultiAgentMLP, ProbabilisticActor
from torchrl.objectives import ClipPPOLoss, ValueEstimators

from topo_nav_env import grid_v0

GROUP = "robot"  # PettingZooWrapper groups robot_0, robot_1 by their name's prefix


def make_env(size: int, seed: int, max_cycles: int) -> TransformedEnv:
    world = grid_v0.parallel_env(size=size, max_cycles=max_cycles, obs_type="one_hot")
    env = PettingZooWrapper(world, return_state=True, seed=seed)
    # the per-robot return of each episode so far, under ("robot", "episode_reward"), zeroed at
    # each reset: the group has no reset key of its own, so the env's "_reset" drives it
    episode_return = RewardSum(
        in_keys=[(GROUP, "reward")], out_keys=[(GROUP, "episode_reward")], reset_keys=["_reset"]
    )
    return TransformedEnv(env, episode_return)


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", type=int, default=2, help="grid side")
    parser.add_argument("--iterations", type=int, default=12)
    parser.add_argument("--frames-per-batch", type=int, default=500)
    parser.add_argument("--max-cycles", type=int, default=50, help="steps before truncation")
    parser.add_argument("--seed", type=int, default=0)
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> list[float]:
    args = parse_args(argv)
    torch.manual_seed(args.seed)
    torch.set_num_threads(1)  # small networks: threads cost more than they bring
    env = make_env(args.size, args.seed, args.max_cycles)
    check_env_specs(env, seed=args.seed)

    n_agents = len(env.group_map[GROUP])
    obs_size = env.observation_spec[GROUP, "observation"].shape[-1]
    n_actions = env.full_action_spec[GROUP, "action"].space.n

    def mlp(outputs: int, centralised: bool) -> MultiAgentMLP:
        return MultiAgentMLP(
            n_agent_inputs=obs_size,
            n_agent_outputs=outputs,
            n_agents=n_agents,
            centralised=centralised,
            share_params=centralised,
            depth=2,
            num_cells=64,
            activation_class=nn.Tanh,
        )

    policy = ProbabilisticActor(
        TensorDictModule(
            mlp(n_actions, centralised=False),
            in_keys=[(GROUP, "observation")],
            out_keys=[(GROUP, "logits")],
        ),
        in_keys=[(GROUP, "logits")],
        out_keys=[(GROUP, "action")],
        distribution_class=Categorical,
        return_log_prob=True,
        log_prob_key=(GROUP, "log_prob"),
    )
    critic = TensorDictModule(
        mlp(1, centralised=True),
        in_keys=[(GROUP, "observation")],
        out_keys=[(GROUP, "state_value")],
    )
    loss = ClipPPOLoss(actor_network=policy, critic_network=critic, entropy_coeff=0.05)
    loss.set_keys(
        reward=(GROUP, "reward"),
        action=(GROUP, "action"),
        sample_log_prob=(GROUP, "log_prob"),
        value=(GROUP, "state_value"),
        done=(GROUP, "done"),
        terminated=(GROUP, "terminated"),
    )
    loss.make_value_estimator(ValueEstimators.GAE, gamma=0.99, lmbda=0.95)
    optimiser = torch.optim.Adam(loss.parameters(), lr=3e-4)

    returns = []
    for iteration in range(1, args.iterations + 1):
        with torch.no_grad():
            batch = env.rollout(args.frames_per_batch, policy, break_when_any_done=False)
            loss.value_estimator(batch, params=loss.critic_network_params)
        for _ in range(8):  # PPO epochs on the whole batch
            terms = loss(batch)
            total = terms["loss_objective"] + terms["loss_critic"] + terms["loss_entropy"]
            optimiser.zero_grad()
            total.backward()
            nn.utils.clip_grad_norm_(loss.parameters(), 1.0)
            optimiser.step()
        done = batch["next", GROUP, "done"]
        finished = batch["next", GROUP, "episode_reward"][done]
        mean_return = float(finished.mean()) if finished.numel() else float("nan")
        returns.append(mean_return)
        print(f"iteration {iteration}: mean episode return {mean_return:.2f}", flush=True)
    return returns


if __name__ == "__main__":
    main(sys.argv[1:])
