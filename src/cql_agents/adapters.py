"""Any PettingZoo environment as the learners see it: state keys, joint actions, action masks.

`EnvAdapter` turns an env into integers:

- **joint actions**: the agents' Discrete actions raveled with the first agent most significant
  (an agent that has left contributes 0);
- **state keys**: ``state_fn(env)`` when given; else ``env.state()`` when the env implements it;
  else the tuple of every agent's observation. Discrete, MultiDiscrete and small integer Box values
  are encoded densely (so a topo_nav env's key *is* its model's joint-state index); anything else
  is hashed into a table that grows as states are seen;
- **masks**: ``obs["action_mask"]`` or ``info["action_mask"]`` when present.

An env that exposes an exact tabular model (``env.model`` and ``env.joint_state``, as the topo_nav
worlds do) is keyed by its model index directly, which is what `env.state()` encodes to anyway.
AEC envs go through `pettingzoo.utils.aec_to_parallel` when their metadata says they are
parallelizable.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import gymnasium
import numpy as np
from pettingzoo import AECEnv, ParallelEnv
from pettingzoo.utils import BaseParallelWrapper
from pettingzoo.utils.conversions import aec_to_parallel, aec_to_parallel_wrapper

MAX_DENSE_STATES = 10_000_000


def as_parallel(env: Any) -> ParallelEnv:
    """`env` itself if parallel; an AEC env converted when it is parallelizable."""
    if isinstance(env, ParallelEnv):
        return env
    if isinstance(env, AECEnv):
        if not env.metadata.get("is_parallelizable", False):
            raise ValueError(
                f"{env} is an AEC env whose metadata does not set is_parallelizable=True: its "
                "agents may not be steppable together, so it cannot be converted to a ParallelEnv"
            )
        return aec_to_parallel(env)
    raise TypeError(f"expected a PettingZoo ParallelEnv or AECEnv, got {type(env).__name__}")


def _integer_values(space: gymnasium.Space) -> tuple[np.ndarray, np.ndarray] | None:
    """(low, size) per component of an integer-valued space, or None."""
    if isinstance(space, gymnasium.spaces.Dict) and "observation" in space.spaces:
        return _integer_values(space["observation"])
    if isinstance(space, gymnasium.spaces.Discrete):
        return np.array([space.start]), np.array([space.n])
    if isinstance(space, gymnasium.spaces.MultiDiscrete):
        return np.ravel(space.start), np.ravel(space.nvec)
    if (
        isinstance(space, gymnasium.spaces.Box)
        and np.issubdtype(space.dtype, np.integer)
        and space.is_bounded()
    ):
        low = np.ravel(space.low).astype(np.int64)
        return low, np.ravel(space.high).astype(np.int64) - low + 1
    return None


class _DenseKey:
    """Integer-valued observations raveled into 0..size-1 (first component most significant)."""

    def __init__(self, low: np.ndarray, sizes: np.ndarray) -> None:
        self.low = [int(x) for x in low]
        self.sizes = [int(x) for x in sizes]
        strides = np.cumprod([1] + self.sizes[::-1])[-2::-1]
        self.strides = [int(x) for x in strides]
        self.size = int(np.prod(self.sizes, dtype=object))

    def __call__(self, values) -> int:
        flat = np.ravel(values).tolist()
        if len(flat) != len(self.sizes):
            raise ValueError(f"expected {len(self.sizes)} state components, got {len(flat)}")
        key = 0
        for x, low, size, stride in zip(flat, self.low, self.sizes, self.strides, strict=True):
            if not low <= x < low + size or x != int(x):
                raise ValueError(f"state component {x!r} is outside {low}..{low + size - 1}")
            key += (int(x) - low) * stride
        return key


class _HashedKey:
    """Any hashable image of the observations, numbered in order of first sight."""

    size = None

    def __init__(self) -> None:
        self.index: dict = {}

    def __call__(self, values) -> int:
        key = _hashable(values)
        found = self.index.get(key)
        if found is None:
            found = self.index[key] = len(self.index)
        return found


def _hashable(value) -> Any:
    if isinstance(value, np.ndarray):
        return (value.dtype.str, value.shape, value.tobytes())
    if isinstance(value, dict):
        return tuple((k, _hashable(v)) for k, v in sorted(value.items()))
    if isinstance(value, list | tuple):
        return tuple(_hashable(v) for v in value)
    return value


def _encode(key) -> Any:
    """A `_hashable` value as JSON: tuples and bytes tagged, numpy scalars as Python ones."""
    if isinstance(key, tuple):
        return {"t": [_encode(v) for v in key]}
    if isinstance(key, bytes):
        return {"b": key.hex()}
    if isinstance(key, np.generic):
        return key.item()
    if key is None or isinstance(key, bool | int | float | str):
        return key
    raise TypeError(f"cannot save a state key part of type {type(key).__name__}")


def _decode(value) -> Any:
    if isinstance(value, dict):
        if "t" in value:
            return tuple(_decode(v) for v in value["t"])
        return bytes.fromhex(value["b"])
    return value


def _observation_part(obs):
    return obs["observation"] if isinstance(obs, dict) and "observation" in obs else obs


class EnvAdapter:
    """The integer view of a PettingZoo env that the tabular learners need."""

    def __init__(self, env: Any, state_fn: Callable[[ParallelEnv], Any] | None = None) -> None:
        self.env = as_parallel(env)
        self.agents: list[str] = list(self.env.possible_agents)
        counts = []
        for agent in self.agents:
            space = self.env.action_space(agent)
            if not isinstance(space, gymnasium.spaces.Discrete):
                raise TypeError(f"action space of {agent} must be Discrete, got {space}")
            counts.append(int(space.n))
        self.action_counts = tuple(counts)
        self.action_starts = tuple(int(self.env.action_space(a).start) for a in self.agents)
        self.strides = tuple(int(x) for x in np.cumprod((1,) + self.action_counts[::-1])[-2::-1])
        self.num_joint_actions = int(np.prod(self.action_counts))
        self.state_fn = state_fn
        self.model = getattr(self.env, "model", None)
        # only the raw env: a wrapper (e.g. the belief wrapper) changes what the robots observe
        self._model_keyed = (
            state_fn is None
            and self.model is not None
            and self.env is self.env.unwrapped
            and hasattr(self.env, "joint_state")
        )
        self.keyed_by = "state_fn" if state_fn else self._choose_key_source()
        self._key = self._make_key()
        self._absent: _HashedKey | None = None  # states with agents gone (dense keys only)

    # ------------------------------------------------------------------ state keys
    def _implements_state(self) -> bool:
        """Whether some layer of the env defines `state()` (pass-through wrappers do not count)."""
        env = self.env
        while isinstance(env, BaseParallelWrapper) and type(env).state is BaseParallelWrapper.state:
            env = env.env
        # an AEC env seen through `aec_to_parallel` unwraps to the AEC env, whose base `state`
        # raises NotImplementedError just like ParallelEnv's
        if isinstance(env, aec_to_parallel_wrapper):
            env = env.aec_env.unwrapped
        return type(env).state is not ParallelEnv.state and type(env).state is not AECEnv.state

    def _choose_key_source(self) -> str:
        if self._model_keyed:
            return "model"
        return "state" if self._implements_state() else "observations"

    def _make_key(self):
        if self.keyed_by == "model":
            return _DenseKey(np.zeros(self.model.num_robots), np.array(self.model.pose_counts))
        if self.keyed_by == "state":
            space = getattr(self.env, "state_space", None)
            dense = _integer_values(space) if space is not None else None
        elif self.keyed_by == "observations":
            parts = [_integer_values(self.env.observation_space(a)) for a in self.agents]
            dense = None
            if all(p is not None for p in parts):
                dense = (
                    np.concatenate([p[0] for p in parts]),
                    np.concatenate([p[1] for p in parts]),
                )
        else:
            dense = None
        if dense is not None and np.prod(dense[1].astype(float)) <= MAX_DENSE_STATES:
            return _DenseKey(*dense)
        return _HashedKey()

    @property
    def num_states(self) -> int | None:
        """Number of state keys when they are dense, None when they grow as seen."""
        return self._key.size

    def state_key(self, observations: dict | None = None) -> int:
        """The key of the env's current state (or of `observations`, when keyed by them)."""
        if self._model_keyed:
            return self.env.joint_state
        if self.keyed_by == "state_fn":
            return self._key(self.state_fn(self.env))
        if self.keyed_by == "state":
            return self._key(self.env.state())
        return self.key_of_observations(observations)

    def key_of_observations(self, observations: dict) -> int:
        """State key from observations alone (for `predict`)."""
        if self.keyed_by == "model":
            agent = next(iter(observations))
            return self._key(_observation_part(observations[agent]))
        if self.keyed_by != "observations":
            return self.state_key()
        if len(observations) < len(self.agents):
            return self._key_with_absent_agents(observations)
        values = [_observation_part(observations[a]) for a in self.agents]
        if isinstance(self._key, _DenseKey):
            return self._key(np.concatenate([np.ravel(v) for v in values]))
        return self._key(values)

    def _key_with_absent_agents(self, observations: dict) -> int:
        """Agents that left early have no observation: such states are numbered apart.

        A dense key cannot say "absent", so these states are hashed (None for an absent agent)
        and numbered after the dense range; with hashed keys None simply stands in for the
        absent agent's observation.
        """
        if not observations:
            raise ValueError("observations are empty: the state key needs some agent's")
        values = [
            _observation_part(observations[a]) if a in observations else None for a in self.agents
        ]
        if not isinstance(self._key, _DenseKey):
            return self._key(values)
        if self._absent is None:
            self._absent = _HashedKey()
        return self._key.size + self._absent(values)

    # ------------------------------------------------------------------ actions and masks
    def joint_index(self, actions: dict) -> int:
        joint = 0
        for agent, start, stride in zip(self.agents, self.action_starts, self.strides, strict=True):
            if agent in actions:
                joint += (int(actions[agent]) - start) * stride
        return joint

    def own_actions(self, joint: int) -> tuple[int, ...]:
        return tuple(
            (joint // stride) % n
            for stride, n in zip(self.strides, self.action_counts, strict=True)
        )

    @staticmethod
    def mask(agent: str, observations: dict, infos: dict | None) -> np.ndarray | None:
        obs = observations.get(agent)
        if isinstance(obs, dict) and "action_mask" in obs:
            return np.asarray(obs["action_mask"], dtype=bool)
        info = (infos or {}).get(agent) or {}
        if "action_mask" in info:
            return np.asarray(info["action_mask"], dtype=bool)
        return None

    def key_tables(self) -> dict:
        """The numbering of hashed state keys (JSON-ready), so a saved model keeps it."""
        out = {}
        for name, table in (("hashed", self._key), ("absent", self._absent)):
            if isinstance(table, _HashedKey) and table.index:
                out[name] = [_encode(key) for key in table.index]  # in index order
        return out

    def load_key_tables(self, tables: dict) -> None:
        for name, keys in tables.items():
            table = _HashedKey()
            table.index = {_decode(key): i for i, key in enumerate(keys)}
            if name == "hashed" and isinstance(self._key, _HashedKey):
                self._key = table
            elif name == "absent":
                self._absent = table

    def signature(self) -> dict:
        """What a saved model must match: agents and spaces."""
        return {
            "agents": self.agents,
            "action_counts": list(self.action_counts),
            "observation_spaces": [repr(self.env.observation_space(a)) for a in self.agents],
            "keyed_by": self.keyed_by,
            "num_states": self.num_states,
        }
