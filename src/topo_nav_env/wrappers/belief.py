"""# Belief-state wrapper: noisy joint-position sensing with an exact Bayes filter

The paper's third experiment (section 5, Fig. 7): the robots are unsure of their joint position
because of sensor noise; they keep a belief over joint states and act on the most likely one.

```python
import numpy as np
from topo_nav_env import maze_v0
from topo_nav_env.wrappers import BeliefStateWrapper

env = BeliefStateWrapper(maze_v0.parallel_env(), sensor_noise=0.1, output="mls")
obs, infos = env.reset(seed=0)      # obs: the most likely joint pose, in the base env's format

# for neural-network learners: float32 observations and state
env = BeliefStateWrapper(maze_v0.parallel_env(obs_type="one_hot"), 0.1, output="mls")
env = BeliefStateWrapper(maze_v0.parallel_env(), 0.1, output="belief", belief_dtype=np.float32)
```

## Sensor model
At reset and after every step each robot's position reading is its true node with probability
``1 - sensor_noise``, else a node drawn uniformly from the true node's free neighbours
(`TopologicalMap.neighbours`; the true node itself if it has none). The heading (maze) is read
exactly, so a reading is a pose index ``node * poses_per_node + heading`` of the robot's motion
model. Robots' readings are independent. The joint reading is common to all robots (the paper's
setting) and is given as per-robot pose indices in ``infos[agent]["sensor"]``; the true joint pose
(per-robot pose indices) is in ``infos[agent]["true_state"]``, for evaluation only.

Sampling: one uniform ``u`` per robot and reading from the wrapper's own generator (drawn in
blocks, ``rng.random(1024)``, like the base env's): ``u < noise`` picks neighbour number
``floor(u / noise * degree)``, else the true node (no draw at all without noise). The generator is
``np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(0x5E,)))``: seeded from the
constructor's ``seed``, and re-seeded from ``reset(seed=...)``. It is a stream separate from the base
env's ``np_random``, so sensing never changes the base env's trajectories: with
``sensor_noise=0`` the wrapped env returns exactly the base env's observations, rewards and flags
for the same seed and actions.

## The filter
The belief is over joint states in the model's index order (robot 0 most significant):

    b'(s') ∝ O(z | s') · [s' ∈ T if terminated else s' ∉ T] · Σ_s P(s' | s, a) b(s)

starting from the model's initial distribution (a point mass at ``options["state"]`` when the
caller picks the start) updated by the first reading. ``O(z | s') = Π_k O_k(z_k | s'_k)`` is the
sensor model with noise ``filter_noise`` (default: ``sensor_noise``; set it differently to study a
mis-specified filter). The bracket conditions on the termination flag every agent observes (``T``
the model's terminal states): while the episode runs, the true state is not terminal. This makes the
belief the exact posterior given everything the agents see, and it never depends on what the game
does inside its absorbing terminal states.

Two exact representations, the two filters of `wrappers.filters` behind one interface
(`BeliefFilter`; the sensor model is `wrappers.sensor`):

- **Factored** (`FactoredFilter`, default for the built-in worlds): one belief per robot over its poses, predicted
  with its own motion matrix for its own action and corrected by its own likelihood; the joint
  belief is their outer product. This is exact because the robots move independently (collisions
  change the reward, never the motion) and read independently, so P and O are Kronecker products
  on non-terminal states and the belief stays a product as long as the termination conditioning
  removes nothing. A robot's posterior lives on the poses its last reading allows (at most
  ``degree + 1``), so a step is one small precomputed block per robot, ``O(r1 | q) P(q | p, a)``
  from the poses of the previous reading to those of the new one: cost O(N · degree²) per step,
  independent of the number of joint states.
- **Joint** (`JointFilter`, sparse): the belief as (joint states, probabilities) on its support, predicted from
  ``model.next_states`` / ``model.next_probs``. Used from the start when the model has
  ``motions is None``, when its dynamics do not factor (a custom env coupling the robots: checked
  once per model against the per-robot motions on every non-terminal row), when its initial
  distribution is not a product, or with ``factored=False``. A factored belief also switches to it
  for the rest of the episode when the termination conditioning removes probability (the readings
  put the whole team at its goals but the episode goes on) or at the final step; this happens
  only near the goals. The switch is one replacement: the factored filter's `step` hands the
  belief to the joint filter and returns it, and ``wrapper.belief_filter`` is that filter until
  the next reset.

Every sum has a fixed order: products added left to right (`np.add.accumulate`, sequential by
definition, where a matrix product or ``sum`` would leave the order to BLAS or to numpy's pairwise
summation), repeated joint states merged in input order, totals added in index order.
So the compiled learners (`cql_agents.fast`, ``backend="numba"``) run this sensor and filter
bit for bit: they pack the constant tables from `sensor`, `joint_filter` and `factored_filter`
(`cql_agents.fast.belief_tables`), and `get_sim_state`/`set_sim_state`
hand the sensor's stream and the belief over and back.

A reading with zero likelihood under the belief (a mis-specified ``filter_noise``) never yields
NaN: the wrapper warns once per instance and restarts the belief from the reading alone (uniform
prior, ``b ∝ O(z | s)`` with the termination conditioning; uniform over the states consistent with
the termination flag if even that is empty).

## Observations and state
The wrapper follows the base env's ``obs_type`` (`TeamNavEnv`; ``wrapper.obs_type``):

- ``output="mls"``: each agent's observation is the most likely joint state (ties: lowest joint
  index) encoded as the base env encodes a joint state, in the base env's observation space, one
  read-only array shared by the agents: for ``obs_type="pose"`` the per-robot pose indices
  (int64, ``MultiDiscrete``), for ``"one_hot"`` and ``"coords"`` the base env's float32 vector
  (``Box(0, 1)``, ``env.unwrapped.observation_of(wrapper.most_likely_state)``).
- ``output="belief"``: the full joint belief whatever the ``obs_type``, a read-only vector in
  ``Box(0, 1, (num_states,), belief_dtype)`` (29,584 entries for the maze), one fresh array per
  step shared by the agents; float64 by default, ``belief_dtype=np.float32`` for neural-network
  learners (each probability rounded to float32, so the sum is 1 to float32 precision; the filter
  itself and ``wrapper.belief`` stay float64). ``belief_dtype`` is refused with ``"mls"``.

These are the only outputs. ``state()`` is the most likely joint state in the base env's format
(a new array in the base env's `state_space`, which is ``wrapper.state_space``) with either
output: what the robots know, never the true state.

Infos: the base env's, plus ``"sensor"`` and ``"true_state"`` (above), at reset and at every step
alike, so reset and step infos carry the same keys whenever the base env's do. Both are tuples of
per-robot pose indices with every ``obs_type`` (``observation_of(model.encode(poses))`` gives
them in the float formats).

## Pickling
A pickled wrapper holds the wrapped env (itself pickled without its model), the constructor's
arguments and the sensor's and the filter's state (`get_sim_state`), not the model nor the filter
tables: they are rebuilt on unpickling, and the copy continues the same trajectory, in this
process or another (SB3's ``SubprocVecEnv``, RLlib's env runners). Unpickling runs whatever code
the pickle names: unpickle envs only from a source you trust (your own processes' pickles).

``wrapper.belief`` (a copy of the full joint vector) and ``wrapper.most_likely_state`` (joint
index) are always available after a reset.
"""

from __future__ import annotations

import numbers
import warnings
from typing import Any

import gymnasium
import numpy as np
from numpy.typing import DTypeLike
from pettingzoo import ParallelEnv
from pettingzoo.utils import BaseParallelWrapper

from topo_nav_env.wrappers.filters import (
    BeliefFilter,
    FactoredFilter,
    JointFilter,
    factorable,
)
from topo_nav_env.wrappers.sensor import Sensor, check_noise, likelihood, neighbour_readings

_OUTPUTS = ("mls", "belief")
_BELIEF_DTYPES = (np.dtype(np.float64), np.dtype(np.float32))


class BeliefStateWrapper(BaseParallelWrapper):
    """Noisy joint-position sensing and an exact Bayes filter over joint states (module docstring).

    Args:
        env: a `TeamNavEnv` (any world) or a wrapper of one, as a ParallelEnv.
        sensor_noise: probability in [0, 1) that a robot's position reading is a neighbour node.
        output: "mls" (observations are the most likely joint state, in the base env's
            ``obs_type`` format and space) or "belief" (observations are the joint belief vector).
        seed: seed of the sensor's random stream until ``reset(seed=...)`` re-seeds it.
        filter_noise: the noise the filter assumes (default: ``sensor_noise``).
        factored: True forces the per-robot filter (ValueError if the model does not factor),
            False the sparse joint filter, None (default) picks the factored one when exact.
        belief_dtype: float64 (default) or float32, the dtype of the ``"belief"`` output and its
            space (``output="belief"`` only; `belief` stays float64).
    """

    def __init__(
        self,
        env: ParallelEnv,
        sensor_noise: float = 0.1,
        output: str = "mls",
        seed: int | None = None,
        *,
        filter_noise: float | None = None,
        factored: bool | None = None,
        belief_dtype: DTypeLike = np.float64,
    ) -> None:
        self.sensor_noise = check_noise("sensor_noise", sensor_noise)
        self.filter_noise = (
            self.sensor_noise if filter_noise is None else check_noise("filter_noise", filter_noise)
        )
        if not isinstance(output, str) or output not in _OUTPUTS:
            raise ValueError(f"output must be one of {_OUTPUTS}, got {output!r}")
        if factored not in (None, True, False):
            raise ValueError(f"factored must be True, False or None (auto), got {factored!r}")
        if seed is not None and (
            not isinstance(seed, numbers.Integral) or isinstance(seed, bool) or seed < 0
        ):
            raise ValueError(f"seed must be None or a non-negative integer, got {seed!r}")
        self.belief_dtype = _check_belief_dtype(belief_dtype, output)
        if not isinstance(env, ParallelEnv):
            raise TypeError(
                f"env must be a PettingZoo ParallelEnv (a TeamNavEnv), got {type(env).__name__}"
            )
        super().__init__(env)
        base = env.unwrapped
        missing = [a for a in ("model", "world", "joint_state") if not hasattr(base, a)]
        if missing:
            raise TypeError(
                f"BeliefStateWrapper needs an env with an exact model (a TeamNavEnv): "
                f"{type(base).__name__} has no {', '.join(missing)}"
            )
        obs_type = getattr(base, "obs_type", "pose")
        if obs_type != "pose" and not hasattr(base, "observation_of"):
            raise TypeError(
                f"obs_type={obs_type!r} needs the env's observation_of(joint_state) to encode "
                f"the most likely state: {type(base).__name__} has none"
            )
        model, world = base.model, base.world
        lacking = [
            a
            for a in ("next_states", "next_probs", "pose_counts", "initial", "terminal")
            if not hasattr(model, a)
        ] + [f"world.{a}" for a in ("map", "motion") if not hasattr(world, a)]
        if lacking:
            raise TypeError(f"the env's exact model is incomplete: missing {', '.join(lacking)}")

        self.output = output
        self.obs_type = obs_type
        self.metadata = env.metadata
        self.possible_agents = list(env.possible_agents)
        self._base = base
        n = model.num_robots
        counts = tuple(int(c) for c in model.pose_counts)
        sense = tuple(model.motions) if model.motions is not None else (world.motion,) * n
        if len(sense) != n or any(m.num_poses != c for m, c in zip(sense, counts, strict=True)):
            raise TypeError(
                "the env's world.motion does not match the model's pose counts: the sensor "
                "needs a motion model per robot with the model's poses"
            )
        self._strides = [int(np.prod(counts[k + 1 :])) for k in range(n)]
        self._sensor = Sensor(
            self.sensor_noise, [neighbour_readings(world.map, m) for m in sense], seed
        )

        can_factor = factored is not False and factorable(model)
        if factored is True and not can_factor:
            raise ValueError(
                "factored=True, but the env's model does not factor into per-robot motions "
                "(motions is None, coupled dynamics or a non-product initial distribution)"
            )
        self.factored = can_factor if factored is None else bool(factored)
        likelihoods = [likelihood(world.map, m, self.filter_noise) for m in sense]
        self._joint = JointFilter(model, self._warn_zero, likelihoods)
        self._factored = (
            FactoredFilter(model, self._warn_zero, world.map, sense, self.filter_noise, self._joint)
            if self.factored
            else None
        )
        self._filter: BeliefFilter = self._factored or self._joint

        if output == "belief":
            self._belief_space = gymnasium.spaces.Box(
                0.0, 1.0, shape=(self._joint.num_states,), dtype=self.belief_dtype.type
            )
        self._obs_cache: dict[int, np.ndarray] = {}
        self._poses_cache: dict[int, tuple[int, ...]] = {}
        self._warned = False

    # ------------------------------------------------------------------ pickling
    def __getstate__(self) -> dict[str, Any]:
        """The wrapped env (light itself), the constructor's arguments and the sensor's and the
        filter's state: no model, no filter tables (rebuilt on unpickling)."""
        return {
            "env": self.env,
            "args": {
                "sensor_noise": self.sensor_noise,
                "output": self.output,
                "filter_noise": self.filter_noise,
                "factored": self.factored,
                "belief_dtype": self.belief_dtype,
            },
            "sensor": (self._sensor.rng.bit_generator.state, self._sensor.unread),
            "filter": self._filter.get_state() if self._filter.most_likely >= 0 else None,
            "warned": self._warned,
        }

    def __setstate__(self, state: dict[str, Any]) -> None:
        BeliefStateWrapper.__init__(self, state["env"], **state["args"])
        if state["filter"] is not None:
            self._restore_filter(state["filter"])
        self._sensor.restore(*state["sensor"])
        self._warned = bool(state["warned"])

    # ------------------------------------------------------------------ spaces
    @property
    def agents(self) -> list[str]:
        return self.env.agents

    def observation_space(self, agent: str) -> gymnasium.spaces.Space:
        space = self._base.observation_space(agent)
        return self._belief_space if self.output == "belief" else space

    @property
    def state_space(self) -> gymnasium.spaces.Space:
        """The base env's `state_space`: `state` is the most likely state in its format."""
        return self._base.state_space

    # ------------------------------------------------------------------ API
    def reset(
        self, seed: int | None = None, options: dict | None = None
    ) -> tuple[dict[str, Any], dict[str, dict]]:
        obs, infos = self.env.reset(seed=seed, options=options)
        if seed is not None:
            self._sensor.reseed(seed)
        state = self._base.joint_state
        truth = self._decode(state)
        reading = self._sensor.read(truth)
        start = state if options is not None and "state" in options else None
        self._filter = self._factored or self._joint
        self._filter.reset(reading, start)
        return self._outputs(obs, infos, reading, truth)

    def step(self, actions: dict) -> tuple[dict, dict, dict, dict, dict]:
        obs, rewards, terminations, truncations, infos = self.env.step(actions)
        truth = self._decode(self._base.joint_state)
        reading = self._sensor.read(truth)
        terminated = bool(next(iter(terminations.values()), False))
        robot_actions = [actions[agent] for agent in self.possible_agents]
        self._filter = self._filter.step(robot_actions, reading, terminated)
        obs, infos = self._outputs(obs, infos, reading, truth)
        return obs, rewards, terminations, truncations, infos

    def outputs(self, infos: dict[str, dict]) -> tuple[dict[str, Any], dict[str, dict]]:
        """The observations and infos of the current belief, as `reset`/`step` return them:
        `infos` are the base env's infos of that call (updated in place with ``"sensor"`` and
        ``"true_state"``), one observation per agent of `infos`."""
        if self._filter.most_likely < 0:
            raise RuntimeError("no belief yet: call reset() first")
        truth = self._decode(self._base.joint_state)
        return self._outputs(infos, infos, self._filter.reading, truth)

    def _outputs(self, obs: dict, infos: dict, reading, truth) -> tuple[dict, dict]:
        if self.output == "mls":
            value = self._observation_of(self._filter.most_likely)
        else:
            value = self._filter.belief(self.belief_dtype)
            value.flags.writeable = False
        for info in infos.values():
            info["sensor"] = reading
            info["true_state"] = truth
        return dict.fromkeys(obs, value), infos

    def _observation_of(self, state: int) -> np.ndarray:
        """Joint state `state` in the base env's observation format (read-only)."""
        if self.obs_type != "pose":
            return self._base.observation_of(state)
        value = self._obs_cache.get(state)
        if value is None:
            value = np.asarray(self._decode(state), dtype=np.int64)
            value.flags.writeable = False
            self._obs_cache[state] = value
        return value

    def _decode(self, state: int) -> tuple[int, ...]:
        poses = self._poses_cache.get(state)
        if poses is None:
            decoded, rest = [], state
            for stride in self._strides:
                pose, rest = divmod(rest, stride)
                decoded.append(pose)
            poses = self._poses_cache[state] = tuple(decoded)
        return poses

    def _warn_zero(self, reading) -> None:
        if not self._warned:
            self._warned = True
            warnings.warn(
                f"sensor reading {reading} has zero likelihood under the belief (filter_noise="
                f"{self.filter_noise} may be mis-specified); restarting the belief from the "
                "reading alone (warned once per wrapper)",
                RuntimeWarning,
                stacklevel=4,
            )

    # ------------------------------------------------------------------ belief access
    @property
    def belief_filter(self) -> BeliefFilter:
        """The filter holding the belief: the `FactoredFilter` (when ``factored``) from each
        reset until the termination conditioning hands over to the `JointFilter`."""
        return self._filter

    @property
    def belief(self) -> np.ndarray:
        """A copy of the full joint belief vector (model index order, float64)."""
        if self._filter.most_likely < 0:
            raise RuntimeError("no belief yet: call reset() first")
        return self._filter.belief()

    @property
    def most_likely_state(self) -> int:
        """Joint index of the most likely state (ties: the lowest index)."""
        if self._filter.most_likely < 0:
            raise RuntimeError("no belief yet: call reset() first")
        return self._filter.most_likely

    def state(self) -> np.ndarray:
        """The most likely joint state in the base env's format (`state_space`), a new array:
        what the robots know of the state (learners key on it; the true pose stays in
        ``infos[agent]["true_state"]``, for evaluation only)."""
        return self._observation_of(self.most_likely_state).copy()

    # ------------------------------------------------------------------ simulation state
    @property
    def sensor(self) -> Sensor:
        """The sensor (`topo_nav_env.wrappers.sensor.Sensor`)."""
        return self._sensor

    @property
    def joint_filter(self) -> JointFilter:
        """The exact joint Bayes filter (the only one when the model is not `factorable`)."""
        return self._joint

    @property
    def factored_filter(self) -> FactoredFilter | None:
        """The factored filter, when the model is `factorable` (it hands over to the joint one
        when the product form breaks)."""
        return self._factored

    @property
    def sensor_rng(self) -> np.random.Generator:
        """The sensor's own Generator (read in blocks of 1024 uniforms, see the module docs)."""
        return self._sensor.rng

    def get_sim_state(self) -> dict[str, Any]:
        """What sensing and filtering carry from one step to the next, as plain values.

        ``bit_generator`` (the sensor Generator's state), ``uniforms`` (its drawn but unread
        uniforms, in order), ``readings`` (the last joint reading, per-robot poses), ``vals`` and
        ``sums`` (the factored belief: (N, depth) unnormalised values on each robot's allowed
        poses of its reading and their totals; None while the belief is joint), ``joint``
        (``(states, probs)``, the joint belief's support ascending; None while factored), ``mls``
        and ``warned``. `set_sim_state` restores it: the compiled learners
        (`cql_agents.fast`) run the same sensor and filter outside Python and hand the wrapper
        back exactly where they stopped. Arrays are copies."""
        if self._filter.most_likely < 0:
            raise RuntimeError("no belief yet: call reset() first")
        return {
            "bit_generator": self._sensor.rng.bit_generator.state,
            "uniforms": self._sensor.unread,
            **self._filter.get_state(),
            "warned": bool(self._warned),
        }

    def set_sim_state(self, state: dict[str, Any]) -> None:
        """Continue from `state` (a `get_sim_state` value; the base env keeps its own state)."""
        self._restore_filter(state)
        self._sensor.restore(state["bit_generator"], state["uniforms"])
        self._warned = bool(state["warned"])

    def _restore_filter(self, state: dict[str, Any]) -> None:
        """Hold the belief of `state` (a `BeliefFilter.get_state` value) in the filter of its kind."""
        readings = tuple(int(r) for r in state["readings"])
        if len(readings) != len(self._strides):
            raise ValueError(
                f"readings {readings} must hold one pose per robot ({len(self._strides)})"
            )
        if state["joint"] is not None:
            target: BeliefFilter = self._joint
        elif self._factored is None:
            raise ValueError("this wrapper's filter is joint (factored=False): give 'joint'")
        else:
            target = self._factored
        target.set_state(state)
        self._filter = target


def _check_belief_dtype(value: Any, output: str) -> np.dtype:
    try:  # np.dtype(None) is float64: None is refused like any other non-dtype
        dtype = np.dtype(value) if value is not None else None
    except TypeError:
        dtype = None
    if dtype is None or dtype not in _BELIEF_DTYPES:
        raise ValueError(f"belief_dtype must be float64 or float32, got {value!r}")
    if dtype != np.float64 and output != "belief":
        raise ValueError(f"belief_dtype={value!r} needs output='belief', got output={output!r}")
    return dtype
