"""`CentralEnv`: one centralised controller over a ParallelEnv as a `gymnasium.Env`.

- Action: ``Discrete(prod |A_k|)``, the joint action with robot 0 most significant (the ravel
  order of ``TabularModel.encode_actions``); only the agents alive in the env get their component.
- Observation: the agents' encoded observations concatenated in ``possible_agents`` order (zeros
  for an agent that is not alive), a float32 ``Box``.
- Reward: the common reward, taken from the first of ``possible_agents`` that got one this step.
- ``terminated`` / ``truncated``: the episode is over when the env has no agents left; it counts as
  truncated if any agent was truncated on that step and as terminated otherwise.
- ``info``: the first agent's info keys (e.g. ``"collision"``) plus ``"agent_infos"``, all of them.

The action space grows as the product of the agents' action counts.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces

from cql_agents.sb3.encoders import AgentCodec


def central_observation_space(codec: AgentCodec) -> spaces.Box:
    lows, highs = zip(*(codec.bounds(k) for k in range(codec.num_agents)), strict=True)
    low = np.minimum(np.concatenate(lows), 0.0).astype(np.float32)
    high = np.maximum(np.concatenate(highs), 0.0).astype(np.float32)
    return spaces.Box(low, high, dtype=np.float32)


def central_observation(codec: AgentCodec, observations: dict, live=None) -> np.ndarray:
    """The joint observation of the agents in `observations` (all of them if `live` is None)."""
    out = np.zeros(sum(codec.dims), dtype=np.float32)
    start = 0
    for k, agent in enumerate(codec.agents):
        d = codec.dims[k]
        if agent in observations and (live is None or agent in live):
            out[start : start + d] = codec.encode(k, observations[agent])
        start += d
    return out


def joint_to_actions(codec: AgentCodec, joint: int) -> list[int]:
    """Per-agent actions of a joint action index (robot 0 most significant)."""
    return [int(a) for a in np.unravel_index(int(joint), codec.action_counts)]


class CentralEnv(gymnasium.Env):
    """The joint-action `gymnasium.Env` of ``env_fn()`` (module docstring)."""

    def __init__(self, env_fn: Callable[[], Any], encoder: Any = None) -> None:
        self.par_env = env_fn()
        self.codec = AgentCodec(self.par_env, encoder)
        self.action_space = spaces.Discrete(int(np.prod(self.codec.action_counts)))
        self.observation_space = central_observation_space(self.codec)
        self.render_mode = getattr(self.par_env, "render_mode", None)
        self.metadata = {
            "render_modes": list(getattr(self.par_env, "metadata", {}).get("render_modes", [])),
            "render_fps": getattr(self.par_env, "metadata", {}).get("render_fps", 4),
        }

    def _info(self, infos: dict) -> dict:
        info: dict[str, Any] = {}
        for agent in self.codec.agents:
            if agent in infos:
                info.update(infos[agent])
                break
        info["agent_infos"] = infos
        return info

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        observations, infos = self.par_env.reset(seed=seed, options=options)
        return central_observation(self.codec, observations, self.par_env.agents), self._info(infos)

    def step(self, action):
        if not self.action_space.contains(action):
            raise ValueError(f"joint action {action!r} is outside {self.action_space}")
        if not self.par_env.agents:
            raise RuntimeError("step() after the episode ended; call reset() first")
        per_agent = joint_to_actions(self.codec, int(action))
        live = set(self.par_env.agents)
        actions = {a: per_agent[k] for k, a in enumerate(self.codec.agents) if a in live}
        observations, rewards, _terms, truncs, infos = self.par_env.step(actions)
        reward = 0.0
        for agent in self.codec.agents:
            if agent in rewards:
                reward = float(rewards[agent])
                break
        over = not self.par_env.agents
        truncated = over and any(bool(t) for t in truncs.values())
        terminated = over and not truncated
        obs = central_observation(self.codec, observations)
        return obs, reward, terminated, truncated, self._info(infos)

    def render(self):
        return self.par_env.render()

    def close(self) -> None:
        self.par_env.close()
