"""RLlib PPO (new API stack) on a topo_nav world, with shared or independent policies.

```bash
pip install "topo-nav[ray]"
python examples/rllib_ppo.py --policies shared --iterations 20
python examples/rllib_ppo.py --policies independent --size 3 --iterations 50
```

The world (`grid_v0`, two robots swapping sides of an n x n grid) goes into RLlib through
`ray.rllib.env.wrappers.pettingzoo_env.ParallelPettingZooEnv`, RLlib's wrapper for PettingZoo
`ParallelEnv`s. With ``--policies shared`` both robots map to one RLModule (parameter sharing);
with ``--policies independent`` each robot has its own (``robot_0`` -> ``robot_0``, ...). Each
iteration prints the mean team return of the episodes finished in it (the robots share one
reward, so the per-episode return RLlib reports sums both robots' rewards: twice the team
return).

RLlib quirks this example handles:

- **MultiDiscrete observations need a connector.** A topo_nav observation is
  ``MultiDiscrete([cells, cells])`` (both robots' cells); RLlib's default RLModule catalog builds
  no encoder for it ("No default encoder config for obs space"). The env-to-module connector
  ``FlattenObservations(multi_agent=True)`` turns each observation into a multi-one-hot float
  vector (``cells + cells`` wide) before it reaches the module, and the module is built for the
  flattened space. The same holds for Discrete observations.
- **The wrapper's ``render()`` is broken**: it calls ``par_env.render(self.render_mode)``, but a
  PettingZoo ``ParallelEnv.render`` takes no argument (TypeError). `TopoNavRLlibEnv` overrides it
  to call the world's own ``render()`` (set ``render_mode`` in ``env_config``).
- **The env runners build the env from a registered name**, in other processes: the env creator
  is registered with `ray.tune.registry.register_env` and imports `topo_nav_env` itself.
- **Two stacks.** The new API stack (RLModule, Learner, ConnectorV2, EnvRunner) is the default in
  Ray >= 2.40; ``api_stack(...)`` is set explicitly below so an older default cannot silently
  pick the old stack, whose ``model`` config and preprocessors differ.
- **One ``policy_mapping_fn`` signature**: ``(agent_id, episode, **kwargs)``; RLlib passes extra
  keyword arguments in some versions.

`main(argv)` returns the last iteration's result dict; the tests call it with
``--iterations 1``.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from typing import Any

ENV_NAME = "topo_nav_grid"
AGENTS = ("robot_0", "robot_1")


def _import_rllib():
    try:
        import ray  # noqa: F401
        from ray.rllib.env.wrappers.pettingzoo_env import ParallelPettingZooEnv
    except ImportError as error:
        raise ImportError('this example needs Ray: pip install "topo-nav[ray]"') from error
    return ParallelPettingZooEnv


def make_env(env_config: dict | None = None):
    """The RLlib env: a `grid_v0` world in `ParallelPettingZooEnv`, with a working ``render``."""
    from topo_nav_env import grid_v0

    ParallelPettingZooEnv = _import_rllib()

    class TopoNavRLlibEnv(ParallelPettingZooEnv):
        """`ParallelPettingZooEnv` whose ``render()`` works (RLlib's passes an argument)."""

        def render(self):
            return self.par_env.render()

    config = dict(env_config or {})
    world = grid_v0.parallel_env(
        size=int(config.get("size", 2)),
        max_cycles=int(config.get("max_cycles", 50)),
        render_mode=config.get("render_mode"),
    )
    return TopoNavRLlibEnv(world)


def shared_mapping(agent_id: str, episode: Any = None, **kwargs) -> str:
    """Every robot acts with the one shared module."""
    return "shared"


def independent_mapping(agent_id: str, episode: Any = None, **kwargs) -> str:
    """Each robot acts with its own module, named after it."""
    return agent_id


def build_config(args: argparse.Namespace):
    """The PPOConfig of one run (new API stack, one local env runner, one local learner)."""
    from ray.rllib.algorithms.ppo import PPOConfig
    from ray.rllib.connectors.env_to_module import FlattenObservations
    from ray.rllib.core.rl_module.default_model_config import DefaultModelConfig
    from ray.rllib.core.rl_module.multi_rl_module import MultiRLModuleSpec
    from ray.rllib.core.rl_module.rl_module import RLModuleSpec
    from ray.tune.registry import register_env

    register_env(ENV_NAME, make_env)
    if args.policies == "shared":
        modules, mapping = ("shared",), shared_mapping
    else:
        modules, mapping = AGENTS, independent_mapping
    return (
        PPOConfig()
        .api_stack(enable_rl_module_and_learner=True, enable_env_runner_and_connector_v2=True)
        .environment(ENV_NAME, env_config={"size": args.size, "max_cycles": args.max_cycles})
        .env_runners(
            num_env_runners=args.env_runners,
            num_envs_per_env_runner=1,
            # MultiDiscrete (and Discrete) observations -> multi-one-hot vectors, per agent.
            env_to_module_connector=lambda env, spaces=None, device=None: FlattenObservations(
                multi_agent=True
            ),
        )
        .multi_agent(policies=set(modules), policy_mapping_fn=mapping)
        .rl_module(
            rl_module_spec=MultiRLModuleSpec(rl_module_specs={m: RLModuleSpec() for m in modules}),
            model_config=DefaultModelConfig(fcnet_hiddens=[64, 64], vf_share_layers=True),
        )
        .training(
            train_batch_size_per_learner=args.batch_size,
            minibatch_size=min(128, args.batch_size),
            num_epochs=4,
            lr=3e-4,
            gamma=0.95,
        )
        .debugging(seed=args.seed)
    )


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policies", choices=("shared", "independent"), default="shared")
    parser.add_argument("--size", type=int, choices=(2, 3), default=2, help="grid side (2 or 3)")
    parser.add_argument("--max-cycles", type=int, default=50, help="steps before truncation")
    parser.add_argument("--iterations", type=int, default=20, help="PPO training iterations")
    parser.add_argument("--batch-size", type=int, default=1000, help="env steps per iteration")
    parser.add_argument("--env-runners", type=int, default=0, help="remote env runners")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--address", default=None, help="Ray cluster address (default $RAY_ADDRESS, else local)"
    )
    return parser.parse_args(argv)


def episode_return_mean(result: dict) -> float:
    """The mean episode return of one iteration's result (NaN if no episode finished)."""
    value = result.get("env_runners", {}).get("episode_return_mean", math.nan)
    return float(value)


def main(argv: list[str] | None = None) -> dict:
    args = parse_args(argv)
    _import_rllib()
    import ray

    started = not ray.is_initialized()
    if started:
        address = args.address or os.environ.get("RAY_ADDRESS") or None
        local = {} if address else {"num_cpus": max(2, args.env_runners + 1)}
        ray.init(
            address=address,
            include_dashboard=False,
            log_to_driver=False,
            ignore_reinit_error=True,
            **local,
        )
    algo = build_config(args).build_algo()
    result: dict = {}
    try:
        for iteration in range(1, args.iterations + 1):
            result = algo.train()
            episode_return = episode_return_mean(result)
            print(
                f"iteration {iteration}: episode_return_mean {episode_return:.2f} "
                f"(team return {episode_return / len(AGENTS):.2f})",
                flush=True,
            )
    finally:
        algo.stop()
        if started:
            ray.shutdown()
    return result


if __name__ == "__main__":
    main(sys.argv[1:])
