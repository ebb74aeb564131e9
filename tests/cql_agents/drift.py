"""`Drift`: an env with continuous observations, for the tests of hashed state keys."""

from __future__ import annotations

import warnings

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv


class Drift(ParallelEnv):
    """Two agents observing a float that drifts at random: almost every step a new value (the
    continuous observations that made one table row per step)."""

    metadata = {"name": "drift_v0"}

    def __init__(self, obs_type=None):
        self.possible_agents = ["a", "b"]
        self.agents: list[str] = []
        self.rng = np.random.default_rng(0)
        if obs_type is not None:
            self.obs_type = obs_type  # as a topo_nav world made with a float format says

    def observation_space(self, agent):
        return spaces.Box(-100.0, 100.0, shape=(1,), dtype=np.float32)

    def action_space(self, agent):
        return spaces.Discrete(3)

    def _obs(self):
        return dict.fromkeys(self.agents, self.value.copy())

    def reset(self, seed=None, options=None):
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        self.agents, self.t = self.possible_agents[:], 0
        self.value = np.zeros(1, dtype=np.float32)
        return self._obs(), {a: {} for a in self.agents}

    def step(self, actions):
        self.t += 1
        self.value = (self.value + self.rng.normal(size=1)).astype(np.float32)
        reward = float(actions["a"] == actions["b"])
        done = self.t >= 20
        result = (
            self._obs(),
            dict.fromkeys(self.agents, reward),
            dict.fromkeys(self.agents, False),
            dict.fromkeys(self.agents, done),
            {a: {} for a in self.agents},
        )
        if done:
            self.agents = []
        return result


def quiet(make, *args, **kwargs):
    """``make(*args, **kwargs)`` without the warning of keys hashed from floats."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", "the state keys are hashed")
        return make(*args, **kwargs)
