"""Any PettingZoo environment as the learners see it: state keys, joint actions, action masks.

`EnvAdapter` turns an env into integers:

- **joint actions**: the agents' Discrete actions raveled with the first agent most significant
  (an agent that has left contributes 0);
- **state keys**: what each learner's tables are indexed by, chosen by ``state_key``:

  | ``state_key`` | a learner keys on | information |
  |---|---|---|
  | ``"observation"`` (default) | its own robot's observation | decentralised: what the robot sees |
  | ``"joint_observation"`` | every agent's observation | needs communication (CentralQ's default) |
  | ``"state"`` | ``env.state()`` | centralised, for comparison only; `predict` needs ``state=`` |

  ``state_fn(env)`` replaces all three with a custom value (centralised like ``"state"``).
  Discrete, MultiDiscrete and small integer Box values are encoded densely; anything else is
  hashed into a table that grows as values are seen (one table per learner with
  ``"observation"``: a robot's numbering depends on its own observations only). With
  ``"joint_observation"``, when every agent has the same observation space, observations that
  all agents share (the topo_nav worlds and the belief wrapper give every robot the joint pose)
  are keyed as one of them, other combinations are numbered after that range;
- **masks**: ``obs["action_mask"]`` or ``info["action_mask"]`` when present.

`predict(observations)` keys on exactly the observations it is given, never on the env's current
state. On a bare topo_nav world (the env itself, not a wrapper) every robot observes the joint
pose, so all three choices give the model's joint-state index; the learn loop then reads it as
``env.joint_state`` (``keyed_by == "model"``, the fast path the compiled backend also uses). A
wrapper (e.g. the belief wrapper) changes what the robots observe, so it never gets that path.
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
_ABSENT = object()  # marks an agent without an observation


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


STATE_KEYS = ("observation", "joint_observation", "state")


class _SharedKey:
    """All agents' observations as one key: the dense key of one of them when every agent
    observes the same value, numbered after that range otherwise (None for an absent agent)."""

    def __init__(self, single: _DenseKey) -> None:
        self.single = single
        self.size = None
        self.others = _HashedKey()

    def __call__(self, values: list) -> int:
        first = values[0]
        if first is not None and all(v is first for v in values):
            return self.single(first)
        if first is not None and all(v is not None and np.array_equal(v, first) for v in values):
            return self.single(first)
        return self.single.size + self.others(values)


class EnvAdapter:
    """The integer view of a PettingZoo env that the tabular learners need.

    Args:
        env: a ParallelEnv, or an AEC env whose metadata says it is parallelizable.
        state_key: "observation", "joint_observation" or "state" (module docstring).
        state_fn: ``state_fn(env) -> value`` replaces the state key.
    """

    def __init__(
        self,
        env: Any,
        state_fn: Callable[[ParallelEnv], Any] | None = None,
        state_key: str = "observation",
    ) -> None:
        if state_key not in STATE_KEYS:
            raise ValueError(f"state_key must be one of {STATE_KEYS}, got {state_key!r}")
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
        self.state_key_source = "state_fn" if state_fn is not None else state_key
        base = self.env.unwrapped
        # the exact model of the world underneath (wrapped or not): ground truth for metrics
        self.model = getattr(base, "model", None) if hasattr(base, "joint_state") else None
        if state_fn is None and state_key == "state" and not self._implements_state():
            raise ValueError(
                f"state_key='state' needs env.state(), which {type(base).__name__} does not "
                "implement; use state_key='observation'"
            )
        # a bare topo_nav world: every agent observes the joint pose, which is env.state() too
        self.keyed_by = (
            "model" if state_fn is None and self._bare_world() else self.state_key_source
        )
        self._keys = self._make_keys()
        self._absent: _HashedKey | None = None  # joint keys with agents gone (dense keys only)

    # ------------------------------------------------------------------ state keys
    def _bare_world(self) -> bool:
        model = self.model
        if model is None or self.env is not self.env.unwrapped:
            return False
        for a in self.agents:
            values = _integer_values(self.env.observation_space(a))
            if values is None or not np.array_equal(values[1], model.pose_counts):
                return False
        return True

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

    def _dense(self, space) -> _DenseKey | None:
        dense = _integer_values(space) if space is not None else None
        if dense is not None and np.prod(dense[1].astype(float)) <= MAX_DENSE_STATES:
            return _DenseKey(*dense)
        return None

    def _make_keys(self) -> list:
        """One key function per agent ("observation") or one for the team (the others)."""
        if self.keyed_by == "model":
            model = self.model
            assert model is not None  # keyed_by "model" means an exact model (`_bare_world`)
            return [_DenseKey(np.zeros(model.num_robots), np.array(model.pose_counts))]
        if self.keyed_by == "state_fn":
            return [_HashedKey()]
        if self.keyed_by == "state":
            return [self._dense(getattr(self.env, "state_space", None)) or _HashedKey()]
        spaces = [self.env.observation_space(a) for a in self.agents]
        if self.keyed_by == "observation":
            shared: dict[str, _DenseKey | None] = {}  # equal spaces share one (stateless) key
            keys = []
            for space in spaces:
                if repr(space) not in shared:
                    shared[repr(space)] = self._dense(space)
                keys.append(shared[repr(space)] or _HashedKey())
            return keys
        if all(repr(space) == repr(spaces[0]) for space in spaces):
            single = self._dense(spaces[0])
            if single is not None:
                return [_SharedKey(single)]
        parts = [p for p in map(_integer_values, spaces) if p is not None]
        if len(parts) == len(spaces):
            low = np.concatenate([p[0] for p in parts])
            sizes = np.concatenate([p[1] for p in parts])
            if np.prod(sizes.astype(float)) <= MAX_DENSE_STATES:
                return [_DenseKey(low, sizes)]
        return [_HashedKey()]

    @property
    def per_agent(self) -> bool:
        """Whether every agent has a key of its own (``state_key="observation"``)."""
        return self.keyed_by == "observation"

    @property
    def key_is_joint_pose(self) -> bool:
        """Whether every learner's key is the exact model's index of the joint pose its robot
        observes (bare topo_nav worlds, and wrappers whose agents observe a joint pose)."""
        if self.model is None or self.keyed_by not in ("model", "observation", "joint_observation"):
            return False
        counts = [int(c) for c in self.model.pose_counts]
        for key in self._keys:
            single = key.single if isinstance(key, _SharedKey) else key
            if not isinstance(single, _DenseKey) or single.sizes != counts or any(single.low):
                return False
        if self.keyed_by == "joint_observation":
            return isinstance(self._keys[0], _SharedKey)
        return True

    def num_states(self, agent: int = 0) -> int | None:
        """Number of state keys of `agent`'s learner when dense, None when they grow as seen."""
        key = self._keys[agent if self.per_agent else 0]
        return key.single.size if isinstance(key, _SharedKey) else key.size

    def keys(self, observations: dict) -> list[int | None]:
        """Each agent's state key (None for an agent without an observation), from the
        observations alone ("state" and `state_fn` keys read the adapter's env instead)."""
        if self.keyed_by == "observation":
            out: list[int | None] = []
            last_obs = last_fn = last = None
            for agent, fn in zip(self.agents, self._keys, strict=True):
                obs = observations.get(agent, _ABSENT)
                if obs is _ABSENT:
                    out.append(None)
                    continue
                obs = _observation_part(obs)
                if obs is not last_obs or fn is not last_fn:  # agents often share one array
                    last_obs, last_fn, last = obs, fn, fn(obs)
                out.append(last)
            return out
        return [self.team_key(observations)] * len(self.agents)

    def team_key(self, observations: dict | None = None, state: Any = None) -> int:
        """The one key of the team's modes: from `observations` ("model", "joint_observation"),
        from `state` when given, else from the adapter's env ("state", `state_fn`)."""
        key = self._keys[0]
        if state is not None:
            return key(state)
        if self.keyed_by == "state_fn":
            assert self.state_fn is not None  # keyed_by is "state_fn" only when one is given
            return key(self.state_fn(self.env))
        if self.keyed_by == "state":
            return key(self.env.state())
        if self.keyed_by == "observation":
            raise ValueError("state_key='observation' keys every agent on its own: use keys()")
        if observations is None:
            raise ValueError(f"a state key of {self.keyed_by!r} needs the observations")
        if self.keyed_by == "model":
            for agent in self.agents:
                if agent in observations:
                    return key(_observation_part(observations[agent]))
            raise ValueError("observations are empty: the state key needs some agent's")
        if len(observations) < len(self.agents) and not isinstance(key, _SharedKey):
            return self._key_with_absent_agents(observations)
        values: list[Any] = [  # None for an absent agent
            _observation_part(observations[a]) if a in observations else None for a in self.agents
        ]
        if isinstance(key, _DenseKey):
            return key(np.concatenate([np.ravel(v) for v in values]))
        return key(values)

    def model_state(self) -> int:
        """The joint-state index of the world underneath (ground truth for metrics only)."""
        return self.env.unwrapped.joint_state

    def _key_with_absent_agents(self, observations: dict) -> int:
        """Agents that left early have no observation: such joint keys are numbered apart.

        A dense key cannot say "absent", so these states are hashed (None for an absent agent)
        and numbered after the dense range; with hashed keys None simply stands in for the
        absent agent's observation.
        """
        if not observations:
            raise ValueError("observations are empty: the state key needs some agent's")
        values = [
            _observation_part(observations[a]) if a in observations else None for a in self.agents
        ]
        key = self._keys[0]
        if not isinstance(key, _DenseKey):
            return key(values)
        if self._absent is None:
            self._absent = _HashedKey()
        return key.size + self._absent(values)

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

    def _hashed_tables(self) -> dict[str, _HashedKey]:
        tables = {}
        for i, key in enumerate(self._keys):
            if isinstance(key, _HashedKey):
                tables[f"hashed{i}"] = key
            elif isinstance(key, _SharedKey):
                tables[f"shared{i}"] = key.others
        if self._absent is not None:
            tables["absent"] = self._absent
        return tables

    def key_tables(self) -> dict:
        """The numbering of hashed state keys (JSON-ready), so a saved model keeps it."""
        return {
            name: [_encode(key) for key in table.index]  # in index order
            for name, table in self._hashed_tables().items()
            if table.index
        }

    def load_key_tables(self, tables: dict) -> None:
        if "absent" in tables:
            self._absent = _HashedKey()
        known = self._hashed_tables()
        for name, keys in tables.items():
            if name not in known:
                raise ValueError(f"the saved state-key table {name!r} does not fit this env's keys")
            known[name].index = {_decode(key): i for i, key in enumerate(keys)}

    def signature(self) -> dict:
        """What a saved model must match: agents, spaces and the state keys."""
        return {
            "agents": self.agents,
            "action_counts": list(self.action_counts),
            "observation_spaces": [repr(self.env.observation_space(a)) for a in self.agents],
            "keyed_by": self.keyed_by,
            "num_states": [self.num_states(k) for k in range(len(self._keys))],
        }
