"""# Belief-state wrapper: noisy joint-position sensing with an exact Bayes filter

The paper's third experiment (section 5, Fig. 7): the robots are unsure of their joint position
because of sensor noise; they keep a belief over joint states and act on the most likely one.

```python
from topo_nav_env import maze_v0
from topo_nav_env.wrappers import BeliefStateWrapper

env = BeliefStateWrapper(maze_v0.parallel_env(), sensor_noise=0.1, output="mls")
obs, infos = env.reset(seed=0)      # obs: the most likely joint pose, in the base env's format
```

## Sensor model
At reset and after every step each robot's position reading is its true node with probability
``1 - sensor_noise``, else a node drawn uniformly from the true node's free neighbours
(`TopologicalMap.neighbours`; the true node itself if it has none). The heading (maze) is read
exactly, so a reading is a pose index ``node * poses_per_node + heading`` of the robot's motion
model. Robots' readings are independent. The joint reading is common to all robots (the paper's
setting) and is given as per-robot pose indices in ``infos[agent]["sensor"]``; the true joint pose
(per-robot pose indices) is in ``infos[agent]["true_state"]``, for evaluation only. ``state()``
passes through to the base env and is the true global state too.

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

Two exact representations:

- **Factored** (default for the built-in worlds): one belief per robot over its poses, predicted
  with its own motion matrix for its own action and corrected by its own likelihood; the joint
  belief is their outer product. This is exact because the robots move independently (collisions
  change the reward, never the motion) and read independently, so P and O are Kronecker products
  on non-terminal states and the belief stays a product as long as the termination conditioning
  removes nothing. A robot's posterior lives on the poses its last reading allows (at most
  ``degree + 1``), so a step is one small precomputed block per robot, ``O(r1 | q) P(q | p, a)``
  from the poses of the previous reading to those of the new one: cost O(N · degree²) per step,
  independent of the number of joint states (see `_RobotTables`).
- **Joint** (sparse): the belief as (joint states, probabilities) on its support, predicted from
  ``model.next_states`` / ``model.next_probs``. Used from the start when the model has
  ``motions is None``, when its dynamics do not factor (a custom env coupling the robots: checked
  once per model against the per-robot motions on every non-terminal row), when its initial
  distribution is not a product, or with ``factored=False``. A factored belief also switches to it
  for the rest of the episode when the termination conditioning removes probability (the readings
  put the whole team at its goals but the episode goes on) or at the final step; this happens
  only near the goals.

Every sum has a fixed order: products added left to right (`np.add.accumulate`, sequential by
definition, where a matrix product or ``sum`` would leave the order to BLAS or to numpy's pairwise
summation), repeated joint states merged in input order (`_merge`), totals added in index order.
So the compiled learners (`cql_agents.fast`, ``backend="numba"``) run this sensor and filter
bit for bit: `filter_tables` gives them the constant tables, `get_sim_state`/`set_sim_state`
hand the sensor's stream and the belief over and back.

A reading with zero likelihood under the belief (a mis-specified ``filter_noise``) never yields
NaN: the wrapper warns once per instance and restarts the belief from the reading alone (uniform
prior, ``b ∝ O(z | s)`` with the termination conditioning; uniform over the states consistent with
the termination flag if even that is empty).

## Observations
- ``output="mls"``: each agent's observation is the most likely joint pose (ties: lowest joint
  index), in the base env's format and space (the decoded per-robot poses).
- ``output="belief"``: the full joint belief, a read-only float64 vector in
  ``Box(0, 1, (num_states,))`` (29,584 entries for the maze), one fresh array per step shared by
  the agents.

``wrapper.belief`` (a copy of the full joint vector) and ``wrapper.most_likely_state`` (joint
index) are always available after a reset.
"""

from __future__ import annotations

import numbers
import warnings
import weakref
from typing import Any

import gymnasium
import numpy as np
from pettingzoo import ParallelEnv
from pettingzoo.utils import BaseParallelWrapper

_SENSOR_STREAM = 0x5E
_UNIFORM_BLOCK = 1024
_OUTPUTS = ("mls", "belief")
_FACTORABLE: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
_TABLES: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _check_noise(name: str, value: Any) -> float:
    if (
        not isinstance(value, numbers.Real)
        or isinstance(value, bool)
        or not 0.0 <= float(value) < 1.0
    ):
        raise ValueError(f"{name} must be a probability in [0, 1), got {value!r}")
    return float(value)


def _sensor_seed(seed: int | None) -> np.random.Generator:
    if seed is None:
        return np.random.default_rng()
    return np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=(_SENSOR_STREAM,)))


def _likelihood(world_map, motion, noise: float) -> np.ndarray:
    """``O[q, r]``: probability of reading pose ``r`` when the robot is at pose ``q``."""
    ppn = motion.poses_per_node
    num = motion.num_poses
    out = np.zeros((num, num))
    for q in range(num):
        node = int(motion.pose_node[q])
        near = world_map.neighbours(node)
        if noise == 0.0 or not near:
            out[q, q] = 1.0
            continue
        out[q, q] = 1.0 - noise
        heading = q - node * ppn
        for m in near:
            out[q, m * ppn + heading] += noise / len(near)
    return out


def _neighbour_readings(world_map, motion) -> list[list[int]]:
    ppn = motion.poses_per_node
    rows = []
    for q in range(motion.num_poses):
        node = int(motion.pose_node[q])
        rows.append([m * ppn + q - node * ppn for m in world_map.neighbours(node)])
    return rows


def _factorable(model) -> bool:
    """True when the model's non-terminal rows are the Kronecker product of its `motions` and its
    initial distribution is a product (checked once per model, with random test vectors)."""
    cached = _FACTORABLE.get(model)
    if cached is not None:
        return cached
    ok = model.motions is not None and len(model.motions) == model.num_robots
    if ok:
        ok = all(
            m.num_poses == p and m.num_actions == a
            for m, p, a in zip(model.motions, model.pose_counts, model.action_counts, strict=True)
        )
    if ok:
        live = ~np.asarray(model.terminal, dtype=bool)
        rng = np.random.default_rng(0)
        matrices = [m.matrix() for m in model.motions]  # (p, a, p')
        n = model.num_robots
        order = [2 * k for k in range(n)] + [2 * k + 1 for k in range(n)]
        for _ in range(2):
            v = rng.random(model.num_states)
            sparse = (model.next_probs * v[model.next_states]).sum(axis=-1)
            x = v.reshape(model.pose_counts)
            for mat in matrices:  # contract robot k's next pose; (s_k, a_k) go last
                x = np.tensordot(x, mat, axes=([0], [2]))
            factored = x.transpose(order).reshape(sparse.shape)
            if not np.allclose(sparse[live], factored[live], rtol=1e-9, atol=1e-12):
                ok = False
                break
    if ok:
        ok = _product_factors(model.initial, model.pose_counts) is not None
    _FACTORABLE[model] = ok
    return ok


def _product_factors(joint: np.ndarray, counts: tuple[int, ...]) -> list[np.ndarray] | None:
    """Per-robot marginals of `joint` if it is their outer product, else None."""
    tensor = np.asarray(joint, dtype=float).reshape(counts)
    n = len(counts)
    marginals = [tensor.sum(axis=tuple(j for j in range(n) if j != k)) for k in range(n)]
    product = marginals[0]
    for m in marginals[1:]:
        product = np.multiply.outer(product, m)
    if not np.allclose(product, tensor, rtol=0, atol=1e-12):
        return None
    return marginals


def _row_sums(values: np.ndarray) -> list[float]:
    """Each row's total, added left to right (`np.add.accumulate` is sequential by definition,
    `sum` is pairwise): the compiled backend repeats the same additions."""
    return np.add.accumulate(values, axis=1)[:, -1].tolist()


def _merge(states: np.ndarray, weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The distinct `states` ascending, each with the sum of its `weights` added in input order
    (what ``np.unique`` + ``np.bincount`` compute, with the order of the additions fixed: a
    stable sort keeps each state's weights in input order, and `np.add.accumulate` along the
    rows of a zero-padded table adds them left to right; the padding adds +0.0)."""
    if states.size < 2:
        return states, weights
    order = np.argsort(states, kind="stable")
    states, weights = states[order], weights[order]
    first = np.empty(states.size, dtype=bool)
    first[0] = True
    np.not_equal(states[1:], states[:-1], out=first[1:])
    if first.all():
        return states, weights
    starts = np.flatnonzero(first)
    group = np.cumsum(first) - 1
    column = np.arange(states.size) - starts[group]
    table = np.zeros((starts.size, int(column.max()) + 1))
    table[group, column] = weights
    return states[starts], np.add.accumulate(table, axis=1)[:, -1]


class _RobotTables:
    """One robot's precomputed prediction x correction blocks for the factored filter.

    A reading ``r`` allows the poses ``allowed[r]`` (ascending; those with ``O(r | q) > 0``, at most
    ``depth`` of them), so a robot's posterior always lives on the allowed poses of its last
    reading, as a vector of ``depth`` values (zero padded). For action ``a``, previous reading
    ``r0`` and new reading ``r1``, ``blocks[index[a][r0][r1]]`` is the (depth + 1, depth) matrix
    ``O(r1 | q) P(q | p, a)`` from ``allowed[r0]`` to ``allowed[r1]``, plus a last row of column
    sums, so one product gives the unnormalised posterior and its total. A reading missing from
    ``index[a][r0]`` has zero likelihood. ``like[r]`` is ``O(r | q)`` on ``allowed[r]`` (padded).
    """

    def __init__(self, world_map, motion, noise: float) -> None:
        lik = _likelihood(world_map, motion, noise)
        num = motion.num_poses
        allowed = [np.flatnonzero(lik[:, r]) for r in range(num)]
        self.depth = D = max(len(a) for a in allowed)
        self.lik, self.allowed = lik, allowed
        self.allowed_list = [a.tolist() for a in allowed]
        self.like = np.zeros((num, D))
        for r, a in enumerate(allowed):
            self.like[r, : len(a)] = lik[a, r]
        padded = np.zeros((num, D), dtype=np.intp)
        valid = np.zeros((num, D), dtype=bool)
        for r, a in enumerate(allowed):
            padded[r, : len(a)] = a
            valid[r, : len(a)] = True
        possible = (lik > 0).astype(float)  # [q, r]: r can be read at q
        matrix = motion.matrix()  # (p, a, p')
        blocks: list[np.ndarray] = []
        self.index: list[list[dict[int, int]]] = []
        total = 0
        for action in range(motion.num_actions):
            move = matrix[:, action, :]
            # (r0, r1) pairs with a nonzero block: r1 readable at a pose reachable from allowed[r0]
            reach = (possible.T @ (move > 0)) > 0  # [r0, q]
            r0s, r1s = np.nonzero(reach.astype(float) @ possible > 0)
            before, after = padded[r0s], padded[r1s]  # (pairs, D)
            step = self.like[r1s][:, :, None] * move[before[:, None, :], after[:, :, None]]
            step *= valid[r0s][:, None, :]
            block = np.zeros((len(r0s), D + 1, D))
            block[:, :D] = step
            block[:, D] = step.sum(axis=1)
            blocks.append(block)
            per_action: list[dict[int, int]] = [{} for _ in range(num)]
            for row, (r0, r1) in enumerate(zip(r0s.tolist(), r1s.tolist(), strict=True)):
                per_action[r0][r1] = total + row
            total += len(r0s)
            self.index.append(per_action)
        self.blocks = np.concatenate(blocks)


def _robot_tables(world_map, motion, noise: float) -> _RobotTables:
    per_motion = _TABLES.setdefault(motion, {})
    key = (noise, world_map.key())
    tables = per_motion.get(key)
    if tables is None:
        tables = per_motion[key] = _RobotTables(world_map, motion, noise)
    return tables


class BeliefStateWrapper(BaseParallelWrapper):
    """Noisy joint-position sensing and an exact Bayes filter over joint states (module docstring).

    Args:
        env: a `TeamNavEnv` (any world) or a wrapper of one, as a ParallelEnv.
        sensor_noise: probability in [0, 1) that a robot's position reading is a neighbour node.
        output: "mls" (observations are the most likely joint pose, in the base format) or
            "belief" (observations are the joint belief vector).
        seed: seed of the sensor's random stream until ``reset(seed=...)`` re-seeds it.
        filter_noise: the noise the filter assumes (default: ``sensor_noise``).
        factored: True forces the per-robot filter (ValueError if the model does not factor),
            False the sparse joint filter, None (default) picks the factored one when exact.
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
    ) -> None:
        self.sensor_noise = _check_noise("sensor_noise", sensor_noise)
        self.filter_noise = (
            self.sensor_noise
            if filter_noise is None
            else _check_noise("filter_noise", filter_noise)
        )
        if not isinstance(output, str) or output not in _OUTPUTS:
            raise ValueError(f"output must be one of {_OUTPUTS}, got {output!r}")
        if factored not in (None, True, False):
            raise ValueError(f"factored must be True, False or None (auto), got {factored!r}")
        if seed is not None and (
            not isinstance(seed, numbers.Integral) or isinstance(seed, bool) or seed < 0
        ):
            raise ValueError(f"seed must be None or a non-negative integer, got {seed!r}")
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
        model, world = base.model, base.world
        lacking = [
            a
            for a in ("next_states", "next_probs", "pose_counts", "initial", "terminal")
            if not hasattr(model, a)
        ] + [f"world.{a}" for a in ("map", "motion") if not hasattr(world, a)]
        if lacking:
            raise TypeError(f"the env's exact model is incomplete: missing {', '.join(lacking)}")

        self.output = output
        self.metadata = env.metadata
        self.possible_agents = list(env.possible_agents)
        self._base = base
        self._model = model
        n = model.num_robots
        counts = tuple(int(c) for c in model.pose_counts)
        sense = tuple(model.motions) if model.motions is not None else (world.motion,) * n
        if len(sense) != n or any(m.num_poses != c for m, c in zip(sense, counts, strict=True)):
            raise TypeError(
                "the env's world.motion does not match the model's pose counts: the sensor "
                "needs a motion model per robot with the model's poses"
            )
        self._n, self._counts = n, counts
        self._num_states = int(np.prod(counts))
        self._strides = [int(np.prod(counts[k + 1 :])) for k in range(n)]
        action_counts = tuple(int(a) for a in model.action_counts)
        self._action_strides = [int(np.prod(action_counts[k + 1 :])) for k in range(n)]

        self._lik = [_likelihood(world.map, m, self.filter_noise) for m in sense]
        self._noise_readings = [_neighbour_readings(world.map, m) for m in sense]
        self._terminal = np.asarray(model.terminal, dtype=bool)

        can_factor = factored is not False and _factorable(model)
        if factored is True and not can_factor:
            raise ValueError(
                "factored=True, but the env's model does not factor into per-robot motions "
                "(motions is None, coupled dynamics or a non-product initial distribution)"
            )
        self.factored = can_factor if factored is None else bool(factored)
        self._depth = 1
        if self.factored:
            self._setup_factored(world.map, sense)

        if output == "belief":
            self._belief_space = gymnasium.spaces.Box(
                0.0, 1.0, shape=(self._num_states,), dtype=np.float64
            )
        self._obs_cache: dict[int, np.ndarray] = {}
        self._poses_cache: dict[int, tuple[int, ...]] = {}
        self._rng = _sensor_seed(seed)
        self._uniforms: list[float] = []
        self._next_uniform = 0
        self._warned = False
        self._joint: tuple[np.ndarray, np.ndarray] | None = None
        self._readings: tuple[int, ...] = ()
        self._vals, self._sums = np.zeros((self._n, self._depth)), [1.0] * self._n
        self._mls = -1

    # ------------------------------------------------------------------ spaces
    @property
    def agents(self) -> list[str]:
        return self.env.agents

    def observation_space(self, agent: str) -> gymnasium.spaces.Space:
        space = self.env.observation_space(agent)
        return self._belief_space if self.output == "belief" else space

    # ------------------------------------------------------------------ sensing
    def _decode(self, state: int) -> tuple[int, ...]:
        poses = self._poses_cache.get(state)
        if poses is None:
            decoded, rest = [], state
            for stride in self._strides:
                pose, rest = divmod(rest, stride)
                decoded.append(pose)
            poses = self._poses_cache[state] = tuple(decoded)
        return poses

    def _sense(self, poses: tuple[int, ...]) -> tuple[int, ...]:
        noise = self.sensor_noise
        if noise == 0.0:
            return poses
        out = []
        uniforms, i = self._uniforms, self._next_uniform
        for near, pose in zip(self._noise_readings, poses, strict=True):
            if i == len(uniforms):
                uniforms = self._uniforms = self._rng.random(_UNIFORM_BLOCK).tolist()
                i = 0
            u = uniforms[i]
            i += 1
            if u < noise:
                others = near[pose]
                if others:
                    pose = others[min(int(u / noise * len(others)), len(others) - 1)]
            out.append(pose)
        self._next_uniform = i
        return tuple(out)

    # ------------------------------------------------------------------ API
    def reset(
        self, seed: int | None = None, options: dict | None = None
    ) -> tuple[dict[str, Any], dict[str, dict]]:
        obs, infos = self.env.reset(seed=seed, options=options)
        if seed is not None:
            self._rng = _sensor_seed(seed)
            self._uniforms, self._next_uniform = [], 0
        state = self._base.joint_state
        truth = self._decode(state)
        reading = self._sense(truth)
        chosen = options is not None and "state" in options
        if self.factored:
            self._joint = None
            priors = []
            for k in range(self._n):
                if chosen:
                    prior = np.zeros(self._counts[k])
                    prior[truth[k]] = 1.0
                else:
                    prior = self._marginals[k]
                priors.append(prior)
            self._factored_reset(priors, reading)
        else:
            if chosen:
                src, prior = np.array([state]), np.ones(1)
            else:
                src = np.flatnonzero(self._model.initial)
                prior = np.asarray(self._model.initial, dtype=float)[src]
            self._joint_correct(src, prior, reading, None)
        return self._outputs(obs, infos, reading, truth)

    def step(self, actions: dict) -> tuple[dict, dict, dict, dict, dict]:
        obs, rewards, terminations, truncations, infos = self.env.step(actions)
        truth = self._decode(self._base.joint_state)
        reading = self._sense(truth)
        terminated = bool(next(iter(terminations.values()), False))
        if self._joint is None and self.factored:
            self._factored_step(actions, reading, terminated)
        else:
            joint_action = 0
            for agent, stride in zip(self.possible_agents, self._action_strides, strict=True):
                joint_action += int(actions[agent]) * stride
            self._joint_step(joint_action, reading, terminated)
        obs, infos = self._outputs(obs, infos, reading, truth)
        return obs, rewards, terminations, truncations, infos

    def _outputs(self, obs: dict, infos: dict, reading, truth) -> tuple[dict, dict]:
        if self.output == "mls":
            value = self._obs_cache.get(self._mls)
            if value is None:
                value = np.asarray(self._decode(self._mls), dtype=np.int64)
                value.flags.writeable = False
                self._obs_cache[self._mls] = value
        else:
            value = self._dense_belief()
            value.flags.writeable = False
        for info in infos.values():
            info["sensor"] = reading
            info["true_state"] = truth
        return dict.fromkeys(obs, value), infos

    # ------------------------------------------------------------------ belief access
    @property
    def belief(self) -> np.ndarray:
        """A copy of the full joint belief vector (model index order)."""
        if self._mls < 0:
            raise RuntimeError("no belief yet: call reset() first")
        return self._dense_belief()

    @property
    def most_likely_state(self) -> int:
        """Joint index of the most likely state (ties: the lowest index)."""
        if self._mls < 0:
            raise RuntimeError("no belief yet: call reset() first")
        return self._mls

    def state(self) -> np.ndarray:
        """The most likely joint pose: what the robots know of the state (learners key on it;
        the true pose stays in ``infos[agent]["true_state"]``, for evaluation only)."""
        return np.asarray(self._decode(self.most_likely_state), dtype=np.int64)

    # ------------------------------------------------------------------ simulation state
    @property
    def sensor_rng(self) -> np.random.Generator:
        """The sensor's own Generator (read in blocks of 1024 uniforms, see the module docs)."""
        return self._rng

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
        if self._mls < 0:
            raise RuntimeError("no belief yet: call reset() first")
        joint = self._joint
        factored = joint is None
        return {
            "bit_generator": self._rng.bit_generator.state,
            "uniforms": self._uniforms[self._next_uniform :],
            "readings": tuple(self._readings),
            "vals": np.array(self._vals, dtype=float) if factored else None,
            "sums": list(self._sums) if factored else None,
            "joint": None if joint is None else (joint[0].copy(), joint[1].copy()),
            "mls": int(self._mls),
            "warned": bool(self._warned),
        }

    def set_sim_state(self, state: dict[str, Any]) -> None:
        """Continue from `state` (a `get_sim_state` value; the base env keeps its own state)."""
        readings = tuple(int(r) for r in state["readings"])
        if len(readings) != self._n:
            raise ValueError(f"readings {readings} must hold one pose per robot ({self._n})")
        if state["joint"] is None:
            if not self.factored:
                raise ValueError("this wrapper's filter is joint (factored=False): give 'joint'")
            vals = np.array(state["vals"], dtype=float)
            if vals.shape != (self._n, self._depth):
                raise ValueError(f"vals has shape {vals.shape}, expected {(self._n, self._depth)}")
            self._vals, self._sums = vals, [float(x) for x in state["sums"]]
            self._joint = None
        else:
            states, probs = state["joint"]
            self._joint = (np.array(states, dtype=np.intp), np.array(probs, dtype=float))
        self._rng.bit_generator.state = state["bit_generator"]
        self._uniforms, self._next_uniform = [float(u) for u in state["uniforms"]], 0
        self._readings = readings
        self._mls = int(state["mls"])
        self._warned = bool(state["warned"])

    def filter_tables(self) -> dict[str, Any]:
        """The sensor's and the filter's constant tables as flat arrays (built once), for a
        compiled copy of `step`/`reset` (`cql_agents.fast`); robot ``k``'s rows padded to the
        largest robot:

        - ``blocks``, and ``block_ptr``/``block_reading``/``block_row``/``block_base`` (the
          factored filter's `_RobotTables` index as CSR: robot k, action a, previous reading r0
          give entries ``block_ptr[i] .. block_ptr[i + 1] - 1`` for
          ``i = block_base[k] + a * pose_counts[k] + r0``, new readings ascending, and their
          block rows); stubs when the filter is joint;
        - ``allowed[k, r, :allowed_count[k, r]]`` the poses a reading allows (ascending) and
          ``likelihood[k, r, i]`` = ``O(r | allowed[k, r, i])``; ``near_terminal[k, r]``;
          ``marginals[k]`` the factored prior;
        - ``neighbours[k, q, :neighbour_count[k, q]]`` the readings noise picks from at pose q;
        - ``terminal``, ``initial_states``/``initial_probs`` (the joint filter's prior), the pose
          and action strides and counts, and the scalars ``depth``, ``factored``,
          ``sensor_noise``, ``uniform_block``.
        """
        cached = getattr(self, "_filter_tables", None)
        if cached is not None:
            return cached
        n, counts = self._n, self._counts
        width = max(counts)
        allowed = [[np.flatnonzero(lik[:, r]) for r in range(lik.shape[1])] for lik in self._lik]
        depth = self._depth if self.factored else max(len(a) for per in allowed for a in per)
        out: dict[str, Any] = {
            "allowed": np.zeros((n, width, depth), dtype=np.int64),
            "allowed_count": np.zeros((n, width), dtype=np.int64),
            "likelihood": np.zeros((n, width, depth)),
            "near_terminal": np.zeros((n, width), dtype=np.uint8),
            "marginals": np.zeros((n, width)),
        }
        for k, (lik, per) in enumerate(zip(self._lik, allowed, strict=True)):
            for r, a in enumerate(per):
                out["allowed"][k, r, : len(a)] = a
                out["allowed_count"][k, r] = len(a)
                out["likelihood"][k, r, : len(a)] = lik[a, r]
        degree = max(1, max(len(x) for per in self._noise_readings for x in per))
        out["neighbours"] = np.zeros((n, width, degree), dtype=np.int64)
        out["neighbour_count"] = np.zeros((n, width), dtype=np.int64)
        for k, readings_at in enumerate(self._noise_readings):
            for q, near in enumerate(readings_at):
                out["neighbours"][k, q, : len(near)] = near
                out["neighbour_count"][k, q] = len(near)
        starts, rows, readings, base = [0], [], [], []
        if self.factored:
            for k, index in enumerate(self._index):
                base.append(len(starts) - 1)
                out["near_terminal"][k, : counts[k]] = self._near_terminal[k]
                out["marginals"][k, : counts[k]] = self._marginals[k]
                for per_action in index:
                    for entries in per_action:
                        for r1 in sorted(entries):
                            readings.append(r1)
                            rows.append(entries[r1])
                        starts.append(len(rows))
            blocks = self._blocks
        else:
            base = [0] * n
            blocks = np.zeros((1, depth + 1, depth))
        out["blocks"] = np.ascontiguousarray(blocks, dtype=np.float64)
        out["block_ptr"] = np.array(starts, dtype=np.int64)
        out["block_reading"] = np.array(readings or [0], dtype=np.int64)
        out["block_row"] = np.array(rows or [0], dtype=np.int64)
        out["block_base"] = np.array(base, dtype=np.int64)
        out["terminal"] = self._terminal.astype(np.uint8)
        initial = np.asarray(self._model.initial, dtype=float)
        out["initial_states"] = np.flatnonzero(initial).astype(np.int64)
        out["initial_probs"] = initial[out["initial_states"]]
        out["pose_strides"] = np.array(self._strides, dtype=np.int64)
        out["pose_counts"] = np.array(counts, dtype=np.int64)
        out["action_strides"] = np.array(self._action_strides, dtype=np.int64)
        out["action_counts"] = np.array(self._model.action_counts, dtype=np.int64)
        out.update(
            depth=depth,
            factored=self.factored,
            sensor_noise=self.sensor_noise,
            uniform_block=_UNIFORM_BLOCK,
        )
        for value in out.values():
            if isinstance(value, np.ndarray):
                value.flags.writeable = False
        self._filter_tables = out
        return out

    def outputs(self, infos: dict[str, dict]) -> tuple[dict[str, Any], dict[str, dict]]:
        """The observations and infos of the current belief, as `reset`/`step` return them:
        `infos` are the base env's infos of that call (updated in place with ``"sensor"`` and
        ``"true_state"``), one observation per agent of `infos`."""
        if self._mls < 0:
            raise RuntimeError("no belief yet: call reset() first")
        truth = self._decode(self._base.joint_state)
        return self._outputs(infos, infos, self._readings, truth)

    def _dense_belief(self) -> np.ndarray:
        out = np.zeros(self._num_states)
        states, probs = self._joint if self._joint is not None else self._factored_joint()
        out[states] = probs
        return out

    def _factored_joint(self) -> tuple[np.ndarray, np.ndarray]:
        """The factored belief's support as sorted joint indices and their probabilities (each
        a product of the robots' normalised values, multiplied in robot order)."""
        factors = []
        for k, (table, r) in enumerate(zip(self._robots, self._readings, strict=True)):
            poses = table.allowed[r]
            factors.append((poses, self._vals[k, : len(poses)] / self._sums[k]))
        states, probs = factors[0]
        for k, (poses, v) in enumerate(factors[1:], start=1):
            states = (states[:, None] * self._counts[k] + poses[None, :]).ravel()
            probs = (probs[:, None] * v[None, :]).ravel()
        return states, probs

    # ------------------------------------------------------------------ factored filter
    def _setup_factored(self, world_map, sense) -> None:
        robots = [_robot_tables(world_map, m, self.filter_noise) for m in sense]
        depth = max(t.depth for t in robots)
        if len({id(t) for t in robots}) == 1:
            blocks, offsets = robots[0].blocks, [0] * self._n
        else:  # different motions: pad every robot's blocks to one depth and stack them
            padded, offsets, total = [], [], 0
            for t in robots:
                b = np.zeros((len(t.blocks), depth + 1, depth))
                b[:, : t.depth, : t.depth] = t.blocks[:, : t.depth]
                b[:, depth, : t.depth] = t.blocks[:, t.depth]
                padded.append(b)
                offsets.append(total)
                total += len(t.blocks)
            blocks = np.concatenate(padded)
        self._robots, self._blocks, self._depth = robots, blocks, depth
        self._allowed_lists = [t.allowed_list for t in robots]
        self._index = [
            t.index
            if off == 0
            else [[{r: i + off for r, i in d.items()} for d in per] for per in t.index]
            for t, off in zip(robots, offsets, strict=True)
        ]
        terminal_poses = np.stack(
            np.unravel_index(np.flatnonzero(self._terminal), self._counts), axis=-1
        ).reshape(-1, self._n)
        self._near_terminal = []
        for k, t in enumerate(robots):
            mine = np.zeros(self._counts[k], dtype=bool)
            mine[terminal_poses[:, k]] = True
            self._near_terminal.append([bool(mine[a].any()) for a in t.allowed])
        marginals = _product_factors(self._model.initial, self._counts)
        if marginals is None:  # unreachable: `_factorable` checked that the prior is a product
            raise ValueError("the env's initial distribution is not a product of per-robot ones")
        self._marginals = marginals

    def _restart_vals(self, reading) -> tuple[np.ndarray, list[float]]:
        vals = np.zeros((self._n, self._depth))
        for k, (t, r) in enumerate(zip(self._robots, reading, strict=True)):
            vals[k, : t.depth] = t.like[r]
        return vals, _row_sums(vals)

    def _factored_reset(self, priors, reading) -> None:
        vals = np.zeros((self._n, self._depth))
        for k, (t, r) in enumerate(zip(self._robots, reading, strict=True)):
            allowed = t.allowed[r]
            vals[k, : len(allowed)] = t.lik[allowed, r] * priors[k][allowed]
        sums = _row_sums(vals)
        if 0.0 in sums:
            self._warn_zero(reading)
            vals, sums = self._restart_vals(reading)
        self._finish_factored(vals, sums, reading, None)

    def _factored_step(self, actions: dict, reading, terminated: bool) -> None:
        """Predict + correct every robot's belief with its own block (see `_RobotTables`).

        ``post[k, i] = sum_j block_k[i, j] * vals[k, j]``, the products added in the order
        ``j = 0, 1, ...`` (`np.add.accumulate` is a sequential sum by definition; a matrix product
        would leave the order to BLAS), so that the compiled backend can repeat it bit for bit.
        The values are kept unnormalised (``self._sums`` is each robot's total) and rescaled only
        when a total falls below 1e-30; outputs divide by it."""
        rows = []
        for index, agent, r0, r1 in zip(
            self._index, self.possible_agents, self._readings, reading, strict=True
        ):
            row = index[actions[agent]][r0].get(r1)
            if row is None:
                break
            rows.append(row)
        else:
            products = self._blocks.take(rows, axis=0) * self._vals[:, None, :]  # (N, D + 1, D)
            post = np.add.accumulate(products, axis=2)[:, :, -1]  # (N, D + 1)
            depth = self._depth
            sums = post[:, depth].tolist()
            if 0.0 not in sums:
                if min(sums) < 1e-30:
                    post = post / post[:, depth:]
                    sums = [1.0] * self._n
                self._finish_factored(post[:, :depth], sums, reading, terminated)
                return
        self._warn_zero(reading)
        vals, sums = self._restart_vals(reading)
        self._finish_factored(vals, sums, reading, terminated)

    def _finish_factored(self, vals, sums, reading, terminated: bool | None) -> None:
        """Store the posterior (``vals``: (N, depth), unnormalised, totals ``sums``), apply the
        termination conditioning and update the most likely state."""
        self._vals, self._sums, self._readings = vals, sums, reading
        if terminated is not None:
            check = terminated
            if not check:  # could the whole team be at its goals? (a cheap per-reading test)
                for near, r in zip(self._near_terminal, reading, strict=True):
                    if not near[r]:
                        break
                else:
                    check = True
            if check:
                states, probs = self._factored_joint()
                if terminated or probs[self._terminal[states]].any():
                    # the termination conditioning breaks the product form: go joint
                    self._set_joint(states, probs, reading, terminated)
                    return
        mls = 0
        for allowed, r, best, stride in zip(
            self._allowed_lists, reading, vals.argmax(axis=1).tolist(), self._strides, strict=True
        ):
            mls += allowed[r][best] * stride
        self._mls = mls

    # ------------------------------------------------------------------ joint filter
    def _joint_likelihood(self, states: np.ndarray, reading) -> np.ndarray:
        poses = np.unravel_index(states, self._counts)
        lik = self._lik[0][poses[0], reading[0]]
        for k in range(1, self._n):
            lik = lik * self._lik[k][poses[k], reading[k]]
        return lik

    def _joint_step(self, joint_action: int, reading, terminated: bool) -> None:
        if self._joint is None:
            raise RuntimeError("no joint belief yet: call reset() first")
        src, probs = self._joint
        succ = self._model.next_states[src, joint_action].ravel()
        w = (self._model.next_probs[src, joint_action] * probs[:, None]).ravel()
        self._joint_correct(succ, w, reading, terminated)

    def _joint_correct(self, states, w, reading, terminated: bool | None) -> None:
        keep = w > 0
        if terminated is not None:
            keep &= self._terminal[states] == terminated
        states, w = states[keep], w[keep]
        w = w * self._joint_likelihood(states, reading)
        if w.size == 0 or not w.any():
            self._warn_zero(reading)
            states, w = self._restart(reading, terminated)
        self._set_joint(states, w, reading, None)

    def _set_joint(self, states, w, reading, terminated: bool | None) -> None:
        """The joint belief from weights `w` of `states` (in any order, repeats allowed): keep the
        states agreeing with the termination flag (when given), add up repeated states
        (`_merge`), drop zeros and normalise by the sequential total."""
        if terminated is not None:
            keep = self._terminal[states] == terminated
            states, w = states[keep], w[keep]
            if not w.any():
                self._warn_zero(reading)
                states, w = self._restart(reading, terminated)
        states, w = _merge(states, w)
        keep = w > 0
        states, w = states[keep], w[keep]
        w = w / np.add.accumulate(w)[-1]
        self._joint = (states, w)
        self._readings = reading
        self._mls = int(states[int(np.argmax(w))])

    def _restart(self, reading, terminated: bool | None) -> tuple[np.ndarray, np.ndarray]:
        """The belief from the reading alone: uniform prior times the likelihood, conditioned on
        the termination flag; uniform over the flag's states if that is empty."""
        states = np.zeros(1, dtype=np.intp)
        for k, r in enumerate(reading):
            allowed = np.flatnonzero(self._lik[k][:, r])
            states = (states[:, None] * self._counts[k] + allowed[None, :]).ravel()
        if terminated is not None:
            states = states[self._terminal[states] == terminated]
        if states.size:
            return states, self._joint_likelihood(states, reading)
        states = np.flatnonzero(self._terminal == bool(terminated))
        return states, np.ones(states.size)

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
