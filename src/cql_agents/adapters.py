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
  ``"observation"``: a robot's numbering depends on its own observations only), up to
  ``max_states`` keys per table (`DEFAULT_MAX_STATES`; reaching it is an error). Keys hashed
  from spaces that are not integer-valued (a float Box: continuous observations make about one
  new key per step) get a warning when the adapter is made; a topo_nav world made with a float
  ``obs_type`` is refused (the tabular learners need ``obs_type="pose"``). With
  ``"joint_observation"``, when every agent has the same observation space, observations that
  all agents share (the topo_nav worlds and the belief wrapper give every robot the joint pose)
  are keyed as one of them, other combinations are numbered after that range;
- **masks**: ``obs["action_mask"]`` or ``info["action_mask"]`` when present.

`keys(observations, insert=False)` looks keys up without numbering new ones (`predict`): an
observation never seen gets `UNSEEN`.

`predict(observations)` keys on exactly the observations it is given, never on the env's current
state. On a bare topo_nav world (the env itself, not a wrapper) every robot observes the joint
pose, so all three choices give the model's joint-state index; the learn loop then reads it as
``env.joint_state`` (``keyed_by == "model"``, the fast path the compiled backend also uses). A
wrapper (e.g. the belief wrapper) changes what the robots observe, so it never gets that path.
AEC envs go through `pettingzoo.utils.aec_to_parallel` when their metadata says they are
parallelizable; any other object with the ParallelEnv interface (`PARALLEL_API`) is used as it
is, subclass of `ParallelEnv` or not (POGEMA's envs, for one).
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from typing import Any

import gymnasium
import numpy as np
from pettingzoo import AECEnv, ParallelEnv
from pettingzoo.utils import BaseParallelWrapper
from pettingzoo.utils.conversions import aec_to_parallel, aec_to_parallel_wrapper

from topo_nav_env.checks import check_int

MAX_DENSE_STATES = 10_000_000
DEFAULT_MAX_STATES = 1_000_000  # hashed state keys a table may number (`max_states`)
UNSEEN = -1  # the key of an observation never seen (lookups without numbering: `predict`)
ABSENT = object()  # marks an agent without an observation
# what the learners use of a ParallelEnv: an attribute, then methods
PARALLEL_API = ("possible_agents", "reset", "step", "observation_space", "action_space")


def exact_model(base: Any) -> Any:
    """The exact model of a topo_nav world (``model_within_budget()``; `model` for worlds that
    predate it), None for other envs and for worlds whose model is over its budget."""
    if not hasattr(base, "joint_state"):
        return None
    within = getattr(base, "model_within_budget", None)
    return within() if within is not None else getattr(base, "model", None)


def as_parallel(env: Any) -> Any:
    """`env` itself if parallel (a `ParallelEnv`, or any object with its interface: the
    attributes of `PARALLEL_API`, methods callable); an AEC env converted when it is
    parallelizable."""
    if isinstance(env, ParallelEnv):
        return env
    if isinstance(env, AECEnv):
        if not env.metadata.get("is_parallelizable", False):
            raise ValueError(
                f"{env} is an AEC env whose metadata does not set is_parallelizable=True: its "
                "agents may not be steppable together, so it cannot be converted to a ParallelEnv"
            )
        return aec_to_parallel(env)
    missing = [name for name in PARALLEL_API if not hasattr(env, name)]
    missing += [f"{name}()" for name in PARALLEL_API[1:] if not callable(getattr(env, name, len))]
    if missing:
        raise TypeError(
            f"expected a PettingZoo ParallelEnv or AECEnv (or an object with the ParallelEnv "
            f"interface: {', '.join(PARALLEL_API)}), got {type(env).__name__}, which lacks "
            f"{', '.join(missing)}"
        )
    return env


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
    """Integer-valued observations raveled into 0..size-1 (first component most significant);
    `find` is the same function (every key of the range is known)."""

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

    find = __call__


class _HashedKey:
    """Any hashable image of the observations, numbered in order of first sight, at most
    `limit` of them (`label` names the values in the error); `find` numbers none (`UNSEEN`)."""

    size = None

    ADVICE = (
        "every distinct value is a new state (continuous observations make about one per "
        "step); discretise the observations or raise max_states"
    )

    def __init__(self, limit: int, label: str, advice: str = ADVICE) -> None:
        self.index: dict = {}
        self.limit, self.label, self.advice = limit, label, advice

    def __call__(self, values) -> int:
        key = _hashable(values)
        found = self.index.get(key)
        if found is None:
            found = len(self.index)
            if found >= self.limit:
                raise self.full_error()
            self.index[key] = found
        return found

    def full_error(self) -> ValueError:
        return ValueError(
            f"the state keys of {self.label} reached max_states={self.limit}: {self.advice}"
        )

    def find(self, values) -> int:
        return self.index.get(_hashable(values), UNSEEN)

    def load(self, keys: Any, name: str) -> None:
        """The numbering saved by `EnvAdapter.key_tables` (table `name`), checked."""
        if not isinstance(keys, list):
            raise ValueError(f"the state-key table {name!r} is not a list")
        if len(keys) > self.limit:
            raise ValueError(
                f"the state-key table {name!r} holds {len(keys)} keys, more than "
                f"max_states={self.limit}"
            )
        index = {_decode(key): i for i, key in enumerate(keys)}
        if len(index) != len(keys):
            raise ValueError(f"the state-key table {name!r} numbers some key twice")
        self.index = index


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
    """The `_hashable` value `_encode` made of it; ValueError for anything `_encode` cannot
    make (so a loaded table holds only hashable keys)."""
    if isinstance(value, dict) and len(value) == 1:
        if isinstance(value.get("t"), list):
            return tuple(_decode(v) for v in value["t"])
        if isinstance(value.get("b"), str):
            return bytes.fromhex(value["b"])
    if value is None or isinstance(value, bool | int | float | str):
        return value
    raise ValueError(f"a saved state key holds {type(value).__name__} {value!r:.60}")


def _observation_part(obs):
    return obs["observation"] if isinstance(obs, dict) and "observation" in obs else obs


STATE_KEYS = ("observation", "joint_observation", "state")


class _SharedKey:
    """All agents' observations as one key: the dense key of one of them when every agent
    observes the same value, numbered after that range otherwise (None for an absent agent)."""

    def __init__(self, single: _DenseKey, limit: int) -> None:
        self.single = single
        self.size = None
        self.others = _HashedKey(limit, "the joint observations")

    def _shared(self, values: list) -> bool:
        first = values[0]
        if first is not None and all(v is first for v in values):
            return True
        return first is not None and all(v is not None and np.array_equal(v, first) for v in values)

    def __call__(self, values: list) -> int:
        if self._shared(values):
            return self.single(values[0])
        return self.single.size + self.others(values)

    def find(self, values: list) -> int:
        if self._shared(values):
            return self.single(values[0])
        found = self.others.find(values)
        return UNSEEN if found == UNSEEN else self.single.size + found


class EnvAdapter:
    """The integer view of a PettingZoo env that the tabular learners need.

    Args:
        env: a ParallelEnv (or an object with its interface), or an AEC env whose metadata says
            it is parallelizable.
        state_key: "observation", "joint_observation" or "state" (module docstring).
        state_fn: ``state_fn(env) -> value`` replaces the state key.
        max_states: the most keys each hashed table numbers (module docstring); None:
            `DEFAULT_MAX_STATES`, or for sparse tables keyed by a world's joint pose the world's
            joint states.
    """

    def __init__(
        self,
        env: Any,
        state_fn: Callable[[Any], Any] | None = None,
        state_key: str = "observation",
        max_states: int | None = None,
    ) -> None:
        if state_key not in STATE_KEYS:
            raise ValueError(f"state_key must be one of {STATE_KEYS}, got {state_key!r}")
        # None: DEFAULT_MAX_STATES, or every joint state of sparse tables keyed by a world's
        # joint pose (a finite set, see `sparse_keys`)
        self._max_states_given = max_states is not None
        self.max_states = check_int(
            "max_states", DEFAULT_MAX_STATES if max_states is None else max_states, 1
        )
        self.env = as_parallel(env)
        self.agents: list[str] = list(self.env.possible_agents)
        if not self.agents:
            raise ValueError(f"{type(self.env).__name__} has no possible_agents")
        counts = []
        self._action_spaces: dict[str, gymnasium.spaces.Discrete] = {}
        for agent in self.agents:
            space = self.env.action_space(agent)
            if not isinstance(space, gymnasium.spaces.Discrete):
                raise TypeError(f"action space of {agent} must be Discrete, got {space}")
            self._action_spaces[agent] = space
            observed = self.env.observation_space(agent)
            if not isinstance(observed, gymnasium.spaces.Space):
                raise TypeError(
                    f"observation_space({agent!r}) must return a gymnasium Space, got {observed!r}"
                )
            counts.append(int(space.n))
        self.action_counts = tuple(counts)
        self.action_starts = tuple(int(self.env.action_space(a).start) for a in self.agents)
        self._action_ranges = {
            agent: range(start, start + n)
            for agent, start, n in zip(self.agents, self.action_starts, counts, strict=True)
        }
        self.strides = tuple(int(x) for x in np.cumprod((1,) + self.action_counts[::-1])[-2::-1])
        self.num_joint_actions = int(np.prod(self.action_counts))
        self.state_fn = state_fn
        self.state_key_source = "state_fn" if state_fn is not None else state_key
        # the innermost env (an env with the ParallelEnv interface need not have `unwrapped`)
        self.base = base = getattr(self.env, "unwrapped", self.env)
        # the exact model of the world underneath (wrapped or not): ground truth for metrics,
        # None when the world has none or it is over its memory budget (the world steps without)
        self.model = exact_model(base)
        # the joint game's sizes, known without the model (which may be over its budget)
        self.counts = base.joint_counts() if hasattr(base, "joint_counts") else self.model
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
        self.sparse = False  # `sparse_keys`: dense key ranges numbered as seen instead
        self._pose_key: _DenseKey | None = None  # `pose_key`, made on first use
        self._check_integer_observations()

    # ------------------------------------------------------------------ state keys
    def sparse_keys(self) -> None:
        """Number every state key in order of first sight (``tables="sparse"``): the learners'
        tables then hold the visited states only, however large the observation space."""
        if self.keyed_by == "observation":
            labels = [f"{agent}'s observations" for agent in self.agents]
        elif self.keyed_by == "model":
            assert self.counts is not None  # keyed by the joint pose of a topo_nav world
            labels = [f"the world's joint states (it has {self.counts.num_states:,})"]
            if not self._max_states_given:
                self.max_states = self.counts.num_states
        else:
            labels = ["the joint observations" if self.keyed_by != "state" else "env.state()"]
        advice = (
            "raise max_states (the visited states' tables grow with it)"
            if self.keyed_by == "model"
            else _HashedKey.ADVICE
        )
        self._keys = [
            key if isinstance(key, _HashedKey) else _HashedKey(self.max_states, label, advice)
            for key, label in zip(self._keys, labels, strict=True)
        ]
        self.sparse = True

    def states_full_error(self) -> ValueError:
        """The error of a state key numbered past ``max_states`` (sparse tables)."""
        key = self._keys[0]
        assert isinstance(key, _HashedKey)  # (sparse tables)
        return key.full_error()

    def pose_key(self, observations: dict) -> int:
        """The joint-pose index the compiled tables are keyed by (`key_is_joint_pose`, or sparse
        tables keyed by the world's joint pose), from the first agent's observation: every
        robot observes the same joint pose there."""
        assert self.counts is not None  # (a topo_nav world: the compiled backend checked)
        if self._pose_key is None:
            self._pose_key = _DenseKey(np.zeros(self.counts.num_robots), self.counts.pose_counts)
        for agent in self.agents:
            if agent in observations:
                return self._pose_key(_observation_part(observations[agent]))
        raise ValueError("observations are empty: the state key needs some agent's")

    def sparse_joint_states(self) -> np.ndarray:
        """The joint state of each row of sparse tables keyed by the world's joint pose
        (``keyed_by="model"``, `sparse_keys`), in row order: the compiled backend's numbering."""
        key = self._keys[0]
        if self.keyed_by != "model" or not isinstance(key, _HashedKey):
            raise ValueError("sparse_joint_states needs sparse tables keyed by the joint pose")
        if not key.index:
            return np.zeros(0, dtype=np.int64)
        poses = np.array(
            [
                np.frombuffer(raw, dtype=np.dtype(kind)).reshape(shape)
                for kind, shape, raw in key.index
            ]
        )
        return self._joint_states(poses)

    def _joint_states(self, poses: np.ndarray) -> np.ndarray:
        assert self.counts is not None  # keyed by the joint pose of a topo_nav world
        sizes = [int(c) for c in self.counts.pose_counts]
        strides = np.cumprod([1] + sizes[::-1])[-2::-1].astype(np.int64)
        return poses.astype(np.int64).reshape(len(poses), -1) @ strides

    def number_joint_states(self, states: np.ndarray) -> None:
        """Number joint states `states[n:]` (n: the states numbered so far) after the others,
        as their observations would be: the rows the compiled backend added to sparse tables."""
        key = self._keys[0]
        if self.keyed_by != "model" or not isinstance(key, _HashedKey):
            raise ValueError("number_joint_states needs sparse tables keyed by the joint pose")
        observe = self.base.observation_of
        for state in np.asarray(states[len(key.index) :]).tolist():
            key(observe(state))

    def _check_integer_observations(self) -> None:
        """Warn when keys are hashed from spaces that are not integer-valued (continuous
        observations: the tables grow by about a row a step, up to `max_states`); refuse a
        topo_nav world whose ``obs_type`` is a float format."""
        if self.keyed_by in ("model", "state_fn"):
            return
        if self.keyed_by == "state":
            spaces = {"env.state()": getattr(self.env, "state_space", None)}
        else:
            spaces = {agent: self.env.observation_space(agent) for agent in self.agents}
        loose = [
            f"{name}: {space}"
            for name, space in spaces.items()
            if space is not None and _integer_values(space) is None
        ]
        if not loose:
            return
        obs_type = getattr(self.base, "obs_type", "pose")
        if obs_type != "pose":
            raise ValueError(
                f"this {type(self.base).__name__} has obs_type={obs_type!r} (float observations "
                "for neural networks); the tabular learners key their tables on integer poses: "
                "make the world with obs_type='pose' (the default)"
            )
        warnings.warn(
            f"the state keys are hashed from observations that are not integer-valued "
            f"({'; '.join(loose)}): every distinct value becomes a new state (continuous "
            f"observations make about one per step), up to max_states={self.max_states} per "
            "table; discretise the observations for tabular learning",
            UserWarning,
            stacklevel=4,
        )

    def _bare_world(self) -> bool:
        counts = self.counts
        if counts is None or self.env is not self.base or not hasattr(self.base, "joint_state"):
            return False
        for a in self.agents:
            values = _integer_values(self.env.observation_space(a))
            if values is None or not np.array_equal(values[1], counts.pose_counts):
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
        state = getattr(type(env), "state", None)
        return callable(state) and state is not ParallelEnv.state and state is not AECEnv.state

    def _dense(self, space) -> _DenseKey | None:
        dense = _integer_values(space) if space is not None else None
        if dense is not None and np.prod(dense[1].astype(float)) <= MAX_DENSE_STATES:
            return _DenseKey(*dense)
        return None

    def _hashed(self, label: str) -> _HashedKey:
        return _HashedKey(self.max_states, label)

    def _make_keys(self) -> list:
        """One key function per agent ("observation") or one for the team (the others)."""
        if self.keyed_by == "model":
            counts = self.counts
            assert counts is not None  # keyed_by "model" means a topo_nav world (`_bare_world`)
            return [_DenseKey(np.zeros(counts.num_robots), np.array(counts.pose_counts))]
        if self.keyed_by == "state_fn":
            return [self._hashed("the state_fn values")]
        if self.keyed_by == "state":
            dense = self._dense(getattr(self.env, "state_space", None))
            return [dense or self._hashed("env.state()")]
        spaces = [self.env.observation_space(a) for a in self.agents]
        if self.keyed_by == "observation":
            shared: dict[str, _DenseKey | None] = {}  # equal spaces share one (stateless) key
            keys = []
            for agent, space in zip(self.agents, spaces, strict=True):
                if repr(space) not in shared:
                    shared[repr(space)] = self._dense(space)
                keys.append(shared[repr(space)] or self._hashed(f"{agent}'s observations"))
            return keys
        if all(repr(space) == repr(spaces[0]) for space in spaces):
            single = self._dense(spaces[0])
            if single is not None:
                return [_SharedKey(single, self.max_states)]
        parts = [p for p in map(_integer_values, spaces) if p is not None]
        if len(parts) == len(spaces):
            low = np.concatenate([p[0] for p in parts])
            sizes = np.concatenate([p[1] for p in parts])
            if np.prod(sizes.astype(float)) <= MAX_DENSE_STATES:
                return [_DenseKey(low, sizes)]
        return [self._hashed("the joint observations")]

    @property
    def per_agent(self) -> bool:
        """Whether every agent has a key of its own (``state_key="observation"``)."""
        return self.keyed_by == "observation"

    @property
    def key_is_joint_pose(self) -> bool:
        """Whether every learner's key is the exact model's index of the joint pose its robot
        observes (bare topo_nav worlds, and wrappers whose agents observe a joint pose)."""
        if self.counts is None or self.keyed_by not in (
            "model",
            "observation",
            "joint_observation",
        ):
            return False
        counts = [int(c) for c in self.counts.pose_counts]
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

    def keys(self, observations: dict, insert: bool = True) -> list[int | None]:
        """Each agent's state key (None for an agent without an observation), from the
        observations alone ("state" and `state_fn` keys read the adapter's env instead).
        Without `insert`, hashed values never seen are not numbered: their key is `UNSEEN`."""
        if self.keyed_by == "observation":
            out: list[int | None] = []
            last_obs = last_fn = last = None
            for agent, fn in zip(self.agents, self._keys, strict=True):
                obs = observations.get(agent, ABSENT)
                if obs is ABSENT:
                    out.append(None)
                    continue
                obs = _observation_part(obs)
                if obs is not last_obs or fn is not last_fn:  # agents often share one array
                    last_obs, last_fn = obs, fn
                    last = fn(obs) if insert else fn.find(obs)
                out.append(last)
            return out
        return [self.team_key(observations, insert=insert)] * len(self.agents)

    def team_key(
        self, observations: dict | None = None, state: Any = None, insert: bool = True
    ) -> int:
        """The one key of the team's modes: from `observations` ("model", "joint_observation"),
        from `state` when given, else from the adapter's env ("state", `state_fn`); `insert` as
        in `keys`."""
        key = self._keys[0]
        number = key if insert else key.find
        if state is not None:
            return number(state)
        if self.keyed_by == "state_fn":
            assert self.state_fn is not None  # keyed_by is "state_fn" only when one is given
            return number(self.state_fn(self.env))
        if self.keyed_by == "state":
            return number(self.env.state())
        if self.keyed_by == "observation":
            raise ValueError("state_key='observation' keys every agent on its own: use keys()")
        if observations is None:
            raise ValueError(f"a state key of {self.keyed_by!r} needs the observations")
        if self.keyed_by == "model":
            for agent in self.agents:
                if agent in observations:
                    return number(_observation_part(observations[agent]))
            raise ValueError("observations are empty: the state key needs some agent's")
        if len(observations) < len(self.agents) and not isinstance(key, _SharedKey):
            return self._key_with_absent_agents(observations, insert)
        values: list[Any] = [  # None for an absent agent
            _observation_part(observations[a]) if a in observations else None for a in self.agents
        ]
        if isinstance(key, _DenseKey):
            return key(np.concatenate([np.ravel(v) for v in values]))
        return number(values)

    def model_state(self) -> int:
        """The joint-state index of the world underneath (ground truth for metrics only)."""
        return self.base.joint_state

    def known_keys(self, learner: int = 0) -> int:
        """How many state keys learner `learner`'s tables may hold now: the dense range and
        the keys numbered so far."""
        key = self._keys[learner if self.per_agent else 0]
        if isinstance(key, _HashedKey):
            return len(key.index)
        if isinstance(key, _SharedKey):
            return key.single.size + len(key.others.index)
        return key.size + (len(self._absent.index) if self._absent is not None else 0)

    def _key_with_absent_agents(self, observations: dict, insert: bool) -> int:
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
            return key(values) if insert else key.find(values)
        if not insert:
            found = UNSEEN if self._absent is None else self._absent.find(values)
            return UNSEEN if found == UNSEEN else key.size + found
        if self._absent is None:
            self._absent = self._hashed("the joint observations with agents absent")
        return key.size + self._absent(values)

    # ------------------------------------------------------------------ actions and masks
    def check_actions(self, actions: dict) -> None:
        """ValueError naming the agent unless every action of `actions` (a user's: `observe`)
        is one its agent's action space contains (``Discrete.contains``: an int, a numpy integer
        or a 0-d integer array in range, of a dtype the space's holds), a bool excepted."""
        for agent, action in actions.items():
            space = self._action_spaces.get(agent)
            if space is None:
                raise ValueError(f"unknown agent {agent!r} in actions; agents are {self.agents}")
            allowed = self._action_ranges[agent]
            if type(action) is int and action in allowed:
                continue  # what `act` and `predict` give: as `contains` says, without its cost
            try:
                inside = bool(space.contains(action))
            except (OverflowError, TypeError, ValueError):  # an int beyond the space's dtype
                inside = False
            if not inside or isinstance(action, bool):
                raise ValueError(
                    f"action {action!r} of {agent} is not in its action space {space}: expected "
                    f"an integer in {allowed.start}..{allowed.stop - 1} (an int, a numpy integer "
                    f"or a 0-d integer array of a dtype that casts to {space.dtype}; not a bool)"
                )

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

    def load_key_tables(self, tables: Any) -> None:
        """The numbering `key_tables` saved; ValueError when it does not fit this env's keys
        (a table name, a key that `key_tables` cannot have written, a key numbered twice, more
        than `max_states` keys)."""
        if not isinstance(tables, dict):
            raise ValueError("the saved state-key tables are not a JSON object")
        dense_joint = self.keyed_by == "joint_observation" and isinstance(self._keys[0], _DenseKey)
        if "absent" in tables and dense_joint:
            self._absent = self._hashed("the joint observations with agents absent")
        known = self._hashed_tables()
        for name, keys in tables.items():
            if name not in known:
                raise ValueError(f"the saved state-key table {name!r} does not fit this env's keys")
            known[name].load(keys, name)

    def signature(self) -> dict:
        """What a saved model must match: agents, spaces and the state keys."""
        return {
            "agents": self.agents,
            "action_counts": list(self.action_counts),
            "observation_spaces": [repr(self.env.observation_space(a)) for a in self.agents],
            "keyed_by": self.keyed_by,
            "num_states": [self.num_states(k) for k in range(len(self._keys))],
        }
