"""Observation encoders: each agent's raw observation to a flat float32 vector.

The default encoder per space: ``MultiDiscrete`` → concatenated one-hot (one block per component),
``Discrete`` → one-hot, ``Box`` → flattened float32; any other space is a `TypeError` naming the
agent and space. A user encoder replaces the default for every agent (or per agent with a dict
``agent -> encoder``) and is either an object with an ``observation_space`` (a 1-D ``Box``) and
``__call__(obs)``, or a pair ``(fn, dim)`` of a callable and its output length.

`AgentCodec` holds what both SB3 adapters and `SB3Policy.predict` share: the agents, their
encoders and raw spaces, their ``Discrete`` action counts, and observation validation.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
from gymnasium import spaces


class OneHotEncoder:
    """``Discrete`` / ``MultiDiscrete`` → concatenated one-hot, float32."""

    def __init__(self, space: spaces.Discrete | spaces.MultiDiscrete) -> None:
        if isinstance(space, spaces.Discrete):
            nvec, start = np.array([space.n]), np.array([space.start])
        else:
            nvec, start = space.nvec.reshape(-1), np.asarray(space.start).reshape(-1)
        nvec = nvec.astype(np.int64)
        self._offsets = np.concatenate(([0], np.cumsum(nvec)[:-1])) - start.astype(np.int64)
        dim = int(nvec.sum())
        self.observation_space = spaces.Box(0.0, 1.0, shape=(dim,), dtype=np.float32)

    def __call__(self, obs: Any) -> np.ndarray:
        out = np.zeros(self.observation_space.shape, dtype=np.float32)
        out[self._offsets + np.asarray(obs, dtype=np.int64).reshape(-1)] = 1.0
        return out


class FlattenBoxEncoder:
    """``Box`` → flattened float32 with the same bounds."""

    def __init__(self, space: spaces.Box) -> None:
        low = np.asarray(space.low, dtype=np.float32).reshape(-1)
        high = np.asarray(space.high, dtype=np.float32).reshape(-1)
        self.observation_space = spaces.Box(low, high, dtype=np.float32)

    def __call__(self, obs: Any) -> np.ndarray:
        return np.asarray(obs, dtype=np.float32).reshape(-1)


class FunctionEncoder:
    """A user callable with a declared output length (unbounded ``Box``)."""

    def __init__(self, fn: Callable[[Any], Any], dim: int) -> None:
        if not callable(fn):
            raise TypeError(f"encoder function {fn!r} is not callable")
        if isinstance(dim, bool) or not isinstance(dim, int | np.integer) or dim < 1:
            raise ValueError(f"encoder output dim must be a positive integer, got {dim!r}")
        self.fn = fn
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(int(dim),), dtype=np.float32)

    def __call__(self, obs: Any) -> np.ndarray:
        return np.asarray(self.fn(obs), dtype=np.float32)


def default_encoder(agent: str, space: spaces.Space):
    """The default encoder of `agent`'s observation `space` (TypeError for unsupported spaces)."""
    if isinstance(space, spaces.Discrete | spaces.MultiDiscrete):
        return OneHotEncoder(space)
    if isinstance(space, spaces.Box):
        return FlattenBoxEncoder(space)
    raise TypeError(
        f"observation space of {agent} is {space}: the default encoder supports Discrete, "
        "MultiDiscrete and Box; pass encoder=... for other spaces"
    )


def _resolve(agent: str, encoder: Any):
    if isinstance(encoder, tuple) and len(encoder) == 2 and callable(encoder[0]):
        return FunctionEncoder(*encoder)
    space = getattr(encoder, "observation_space", None)
    if space is not None and callable(encoder):
        if not (isinstance(space, spaces.Box) and len(space.shape) == 1):
            raise TypeError(
                f"encoder of {agent} has observation_space {space}; it must be a 1-D Box"
            )
        return encoder
    raise TypeError(
        f"encoder for {agent} must be an object with observation_space and __call__, or a pair "
        f"(fn, dim); got {encoder!r}"
    )


class AgentCodec:
    """Agents, encoders, raw spaces and action counts of one ParallelEnv (see module docstring)."""

    def __init__(self, env, encoder: Any = None) -> None:
        self.agents: list[str] = list(env.possible_agents)
        if not self.agents:
            raise ValueError("the environment has no possible_agents")
        self.index = {agent: k for k, agent in enumerate(self.agents)}
        self.raw_spaces = {agent: env.observation_space(agent) for agent in self.agents}
        self.action_counts: list[int] = []
        for agent in self.agents:
            space = env.action_space(agent)
            if not isinstance(space, spaces.Discrete):
                raise TypeError(
                    f"action space of {agent} is {space}: the SB3 adapters need Discrete actions"
                )
            if space.start != 0:
                raise TypeError(f"action space of {agent} is {space}: Discrete must start at 0")
            self.action_counts.append(int(space.n))
        self.custom_encoder = encoder is not None
        self.encoders = []
        for agent in self.agents:
            if encoder is None:
                enc = default_encoder(agent, self.raw_spaces[agent])
            elif isinstance(encoder, Mapping):
                if agent not in encoder:
                    raise ValueError(f"encoder dict has no entry for {agent}")
                enc = _resolve(agent, encoder[agent])
            else:
                enc = _resolve(agent, encoder)
            self.encoders.append(enc)
        self.dims = [int(enc.observation_space.shape[0]) for enc in self.encoders]

    @property
    def num_agents(self) -> int:
        return len(self.agents)

    def encode(self, k: int, obs: Any) -> np.ndarray:
        out = self.encoders[k](obs)
        if out.shape != (self.dims[k],):
            raise ValueError(
                f"encoder of {self.agents[k]} returned shape {out.shape}, expected ({self.dims[k]},)"
            )
        return out

    def bounds(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        space = self.encoders[k].observation_space
        return np.asarray(space.low, np.float32), np.asarray(space.high, np.float32)

    def check(self, agent: Any, obs: Any) -> int:
        """The agent's index after validating `agent` and `obs` (ValueError otherwise)."""
        k = self.index.get(agent) if isinstance(agent, str) else None
        if k is None:
            raise ValueError(f"unknown agent {agent!r}; agents are {self.agents}")
        space = self.raw_spaces[agent]
        value = obs
        if isinstance(space, spaces.MultiDiscrete | spaces.Box) and not isinstance(obs, np.ndarray):
            try:
                value = np.asarray(obs)
            except (TypeError, ValueError) as err:  # pragma: no cover - ragged input
                raise ValueError(f"observation {obs!r} of {agent} is outside {space}") from err
        ok = space.contains(value)
        if ok and isinstance(space, spaces.MultiDiscrete | spaces.Discrete):
            ok = np.issubdtype(np.asarray(value).dtype, np.integer)
        if not ok:
            raise ValueError(f"observation {obs!r} of {agent} is outside {space}")
        return k
