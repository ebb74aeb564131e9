"""Stable-Baselines3 baselines on any PettingZoo ParallelEnv (the ``[sb3]`` extra).

>>> from cql_agents.sb3 import train_sb3
>>> policy = train_sb3(lambda: grid_v0.parallel_env(size=3), algo="PPO", mode="shared",
...                    total_timesteps=200_000, seed=0)                     # doctest: +SKIP
>>> actions = policy.predict(observations)  # dict agent -> int, as CQL.predict  # doctest: +SKIP

- ``mode="shared"``: independent learners sharing one network through `SharedVecEnv`, an SB3
  `VecEnv` with one slot per (env copy, agent) and the agent's one-hot id in its observation.
- ``mode="central"``: one controller over the joint action through `CentralEnv`, a
  `gymnasium.Env` with a ``Discrete(prod |A_k|)`` action, copies in SB3's `DummyVecEnv`.

Observations are one-hot encoded per pose by default (`encoders`); pass ``encoder=`` to replace it.
SuperSuit is deliberately not used (its SB3 path mis-seeds copies and hides truncation).
"""

from cql_agents.sb3.central import CentralEnv
from cql_agents.sb3.encoders import AgentCodec, default_encoder
from cql_agents.sb3.train import (
    ALGOS,
    DEFAULT_ALGO_KWARGS,
    DEFAULT_POLICY_KWARGS,
    SB3Policy,
    make_vec_env,
    train_sb3,
)
from cql_agents.sb3.vec_env import SharedVecEnv

__all__ = [
    "ALGOS",
    "DEFAULT_ALGO_KWARGS",
    "DEFAULT_POLICY_KWARGS",
    "AgentCodec",
    "CentralEnv",
    "SB3Policy",
    "SharedVecEnv",
    "default_encoder",
    "make_vec_env",
    "train_sb3",
]
