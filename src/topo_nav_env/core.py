"""`TeamNavEnv`: the one PettingZoo `ParallelEnv` every topo_nav world shares.

A world subclass implements one hook, `_build_world()`, returning a `World` (a map, one motion
model for the robots, start poses and goal nodes); the base validates it, builds (and caches) the
exact `TabularModel`, and steps from the model's tables. One uniform draw per step from
``np_random`` picks the joint outcome of the (state, joint action) row, the same rule the batch
stepper and the compiled learners use, so every stepper gives the same trajectory for one seed.

An env pickles without its model: the world (map, motion table, starts, goals), the arguments and
the simulation state, ``np_random`` included; the model comes back from the cache (or is rebuilt)
on unpickling, and the copy continues the same trajectory.
"""

from __future__ import annotations

import weakref
from bisect import bisect_right
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import gymnasium
import numpy as np
from gymnasium.utils import seeding
from pettingzoo import ParallelEnv

from topo_nav_env.maps import TopologicalMap
from topo_nav_env.model import (
    JointCounts,
    TabularModel,
    build_team_model,
    check_budget,
    check_budget_bytes,
    check_finite,
    check_gamma,
    joint_counts,
)
from topo_nav_env.motion import MotionModel
from topo_nav_env.render import ansi_frame, rgb_frame

OBS_TYPES = ("pose", "one_hot", "coords")
_INT_TYPES = frozenset(
    {int, np.int8, np.int16, np.int32, np.int64, np.uint8, np.uint16, np.uint32, np.uint64}
)
UNIFORM_BLOCK = 1024  # uniforms drawn from np_random per refill of the step buffer
# bytes per joint transition of the step tables built from a model (`_StepTables`), measured
STEP_TABLE_BYTES_PER_TRANSITION = 42
# identical worlds share one model while some env holds it; the most recent models stay alive
# after their envs are gone as long as together they take at most _RECENT_MODEL_BYTES
_MODEL_CACHE: weakref.WeakValueDictionary[tuple, TabularModel] = weakref.WeakValueDictionary()
_RECENT_MODELS: list[TabularModel] = []
_RECENT_MODEL_BYTES = 256 * 2**20


@dataclass(frozen=True, eq=False)
class World:
    """What a world module provides: the map, the robots' motion, starts and goals.

    `start_poses` are per-robot pose indices of `motion`; `goal_nodes` are map nodes. `key`
    identifies the world's construction arguments, so identical worlds share one exact model.
    """

    map: TopologicalMap
    motion: MotionModel
    start_poses: tuple[int, ...]
    goal_nodes: tuple[int, ...]
    key: tuple


def validate_world(world: World) -> None:
    """Raise ValueError naming the robot and cell when starts or goals make no valid game."""
    starts, goals, num = world.start_poses, world.goal_nodes, world.motion.num_poses
    if len(starts) != len(goals):
        raise ValueError(f"{len(starts)} starts for {len(goals)} goals: give one of each per robot")
    if len(starts) < 2:
        raise ValueError(f"a team needs at least 2 robots, got {len(starts)}")
    names = world.map.names
    start_nodes = []
    for robot, (pose, goal) in enumerate(zip(starts, goals, strict=True)):
        if not 0 <= pose < num:
            raise ValueError(f"start pose {pose} of robot_{robot} is outside 0..{num - 1}")
        if not 0 <= goal < world.map.num_nodes:
            raise ValueError(f"goal node {goal} of robot_{robot} is outside the map")
        node = int(world.motion.pose_node[pose])
        if world.map.distances_from(node)[goal] is None:
            raise ValueError(
                f"goal {names[goal]!r} of robot_{robot} is unreachable from its start "
                f"{names[node]!r}"
            )
        start_nodes.append(node)
    for robots, what in ((start_nodes, "start"), (list(goals), "goal")):
        for i, node in enumerate(robots):
            if node in robots[:i]:
                other = robots.index(node)
                raise ValueError(f"robot_{other} and robot_{i} share the {what} {names[node]!r}")
    if start_nodes == list(goals):
        raise ValueError("every robot starts at its goal: the episode would be over at reset")


def _cached_model(
    world: World,
    rewards: tuple[float, float],
    swap: bool,
    gamma: float,
    budget_bytes: int | None,
) -> TabularModel:
    key = (world.key, rewards, swap, gamma)
    model = _MODEL_CACHE.get(key)
    if model is None:
        motions = [world.motion] * len(world.start_poses)
        counts = joint_counts(motions)
        needed = counts.model_bytes(swap) + counts.num_transitions * STEP_TABLE_BYTES_PER_TRANSITION
        check_budget(needed, budget_bytes, counts.describe() + " with its step tables")
        model = build_team_model(
            motions,
            world.start_poses,
            world.goal_nodes,
            goal_reward=rewards[0],
            collision_reward=rewards[1],
            swap_collision=swap,
            gamma=gamma,
            budget_bytes=budget_bytes,
        )
        _MODEL_CACHE[key] = model
        _RECENT_MODELS.append(model)
        while sum(m.nbytes for m in _RECENT_MODELS) > _RECENT_MODEL_BYTES:
            _RECENT_MODELS.pop(0)
    return model


def _reward_codes(model: TabularModel) -> tuple[np.ndarray, list[float]]:
    """Each transition's (collision, goal) pair as a 2-bit code, and the reward of each code."""
    goal = model.terminal[model.next_states] & ~model.terminal[:, None, None]
    codes = model.next_collisions.astype(np.int64) | (goal.astype(np.int64) << 1)
    rewards = [0.0] * 4
    for code in range(4):
        seen = model.next_rewards[(codes == code) & (model.next_probs > 0)]
        if seen.size and not np.all(seen == seen[0]):
            raise ValueError("transition rewards must depend on the collision and goal flags only")
        if seen.size:
            rewards[code] = float(seen[0])
    return codes, rewards


def pose_coordinates(world_map: TopologicalMap, motion: MotionModel) -> np.ndarray:
    """Per pose ``(row, column, heading)`` in [0, 1], float32, shape (num_poses, 3).

    On a map with grid cells: row / (rows - 1) and column / (columns - 1) of the grid (0 on a
    single row or column); on a graph map: node / (num_nodes - 1) and 0. Heading: heading / 4
    (N 0, E 0.25, S 0.5, W 0.75) for oriented motion, else 0.
    """
    nodes = motion.pose_node
    if world_map.cells is not None and world_map.shape is not None:
        cells = np.asarray(world_map.cells, dtype=np.float64)[nodes]
        extent = np.maximum(np.asarray(world_map.shape, dtype=np.float64) - 1, 1)
        place = cells / extent
    else:
        place = np.zeros((len(nodes), 2))
        place[:, 0] = nodes / max(world_map.num_nodes - 1, 1)
    per_node = motion.poses_per_node
    heading = (np.arange(motion.num_poses) % per_node) / (4 if per_node == 4 else per_node)
    return np.column_stack([place, heading]).astype(np.float32)


class _Observer:
    """What every robot observes of the joint pose, by ``obs_type`` (see `TeamNavEnv`)."""

    def __init__(self, obs_type: str, world: World, num_robots: int) -> None:
        counts = np.full(num_robots, world.motion.num_poses, dtype=np.int64)
        self.obs_type = obs_type
        self.space: gymnasium.spaces.MultiDiscrete | gymnasium.spaces.Box
        if obs_type == "pose":
            self.space = gymnasium.spaces.MultiDiscrete(counts)
            self.state_space = gymnasium.spaces.Box(
                0, counts - 1, shape=(num_robots,), dtype=np.int64
            )
            return
        if obs_type == "one_hot":
            self.offsets = np.concatenate([[0], np.cumsum(counts)[:-1]])
            size = int(counts.sum())
        else:
            self.coords = pose_coordinates(world.map, world.motion)
            size = 3 * num_robots
        self.space = gymnasium.spaces.Box(0.0, 1.0, shape=(size,), dtype=np.float32)
        self.state_space = self.space

    def of_poses(self, poses: np.ndarray) -> np.ndarray:
        """The observation of per-robot `poses` (read-only; "pose" returns `poses` itself)."""
        if self.obs_type == "pose":
            return poses
        if self.obs_type == "one_hot":
            obs = np.zeros(self.space.shape, dtype=np.float32)
            obs[self.offsets + poses] = 1.0
        else:
            obs = self.coords[poses].ravel()
        obs.flags.writeable = False
        return obs


class _StepTables:
    """What `TeamNavEnv.step` reads, built once per model and shared by its environments.

    Row ``key = state * num_joint_actions + joint_action`` becomes, on first visit, one flat tuple:
    the k cumulative probabilities of its outcomes of positive probability, then k outcome tuples
    ``(next_state, reward, collision, terminated, observation)``. Dropping probability-0 outcomes
    (zero-width intervals of [0, 1), in their original order) keeps ``o = #{cdf <= u}`` picking
    the same outcome for every ``u`` as the padded rows the batch stepper uses. Equal floats and
    equal outcomes are one shared object each, so the rows stay small and cache-friendly.
    """

    def __init__(self, model: TabularModel, observer: _Observer) -> None:
        reward_codes, self.code_rewards = _reward_codes(model)
        num_outcomes = model.num_outcomes
        probs = model.next_probs.reshape(-1, num_outcomes)
        order = np.argsort(probs <= 0, axis=1, kind="stable")  # positive outcomes first
        self.cdf = np.take_along_axis(model.next_cdf.reshape(-1, num_outcomes), order, axis=1)
        codes = (model.next_states * 4 + reward_codes).reshape(-1, num_outcomes)
        self.codes = np.take_along_axis(codes, order, axis=1)
        self.widths = (probs > 0).sum(axis=1).tolist()
        self.rows: list[tuple | None] = [None] * len(self.widths)
        self.terminal = model.terminal.tolist()
        poses = np.asarray(model.decode(np.arange(model.num_states)), dtype=np.int64)
        poses.flags.writeable = False
        self.poses = poses
        self.observer = observer
        self.obs: list[np.ndarray | None] = [None] * model.num_states
        self._floats: dict[float, float] = {}
        self._outcomes: dict[int, tuple] = {}

    def observation(self, state: int) -> np.ndarray:
        obs = self.obs[state]
        if obs is None:
            obs = self.obs[state] = self.observer.of_poses(self.poses[state])
        return obs

    def outcome(self, code: int) -> tuple:
        out = self._outcomes.get(code)
        if out is None:
            state = code >> 2
            reward, collision = self.code_rewards[code & 3], code & 1 == 1
            out = (state, reward, collision, self.terminal[state], self.observation(state))
            self._outcomes[code] = out
        return out

    def row(self, key: int) -> tuple:
        width = self.widths[key]
        cdf = self.cdf[key, :width].tolist()
        cdf[-1] = 1.0
        floats = self._floats
        row = tuple(
            [floats.setdefault(x, x) for x in cdf]
            + [self.outcome(code) for code in self.codes[key, :width].tolist()]
        )
        self.rows[key] = row
        return row


_STEP_TABLES: weakref.WeakKeyDictionary[TabularModel, dict[str, _StepTables]] = (
    weakref.WeakKeyDictionary()
)


def _step_tables(model: TabularModel, observer: _Observer) -> _StepTables:
    """The step tables of `model` observed as ``observer.obs_type``, shared by its envs."""
    per_type = _STEP_TABLES.setdefault(model, {})
    tables = per_type.get(observer.obs_type)
    if tables is None:
        tables = per_type[observer.obs_type] = _StepTables(model, observer)
    return tables


def check_positive_int(name: str, value: Any) -> int:
    """`value` as an int when it is an integer >= 1, else a ValueError naming `name`."""
    if type(value) not in _INT_TYPES or value < 1:
        raise ValueError(f"{name} must be a positive integer, got {value!r}")
    return int(value)


class TeamNavEnv(ParallelEnv):
    """N robots on a topological map, common reward, full observability of the joint pose.

    Subclasses implement `_build_world`. Keyword arguments common to every world:

    - ``max_cycles`` (200): steps before truncation;
    - ``goal_reward`` (20) on the step every robot reaches its goal (all terminate);
    - ``collision_reward`` (-10) on a step two robots end on one node (the episode goes on);
    - ``swap_collision`` (False): also count two robots crossing one edge in opposite directions;
    - ``gamma`` (0.95): the model's discount (for planning and learners);
    - ``render_mode``: None, "human" (prints text), "ansi" or "rgb_array";
    - ``obs_type`` ("pose"): what each robot observes, and `state()` returns, of the joint pose:
      "pose" the per-robot pose indices (``MultiDiscrete``, int64), "one_hot" the concatenation
      of each robot's one-hot pose (float32 ``Box(0, 1)``, as long as the pose counts' sum),
      "coords" each robot's normalised (row, column, heading) (float32 ``Box(0, 1)``, 3 values a
      robot whatever the map's size; see `pose_coordinates`);
    - ``model_budget_bytes`` (None: half the available memory): the most memory the exact model
      may take; a larger one raises `topo_nav_env.model.ModelTooLargeError` with its estimate
      (`joint_counts()` gives the sizes without building it).

    The rewards must be finite and gamma in (0, 1]: anything else is a ValueError naming it.
    """

    metadata: dict[str, Any] = {
        "name": "topo_nav_base",
        "render_modes": ["human", "ansi", "rgb_array"],
        "render_fps": 4,
        "is_parallelizable": True,
    }

    def __init__(
        self,
        *,
        max_cycles: int = 200,
        goal_reward: float = 20.0,
        collision_reward: float = -10.0,
        swap_collision: bool = False,
        gamma: float = 0.95,
        render_mode: str | None = None,
        obs_type: str = "pose",
        model_budget_bytes: int | None = None,
    ) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode must be one of {self.metadata['render_modes']} or None, "
                f"got {render_mode!r}"
            )
        if not isinstance(swap_collision, bool | np.bool_):
            raise ValueError(f"swap_collision must be True or False, got {swap_collision!r}")
        if obs_type not in OBS_TYPES:
            raise ValueError(f"obs_type must be one of {OBS_TYPES}, got {obs_type!r}")
        self.max_cycles = check_positive_int("max_cycles", max_cycles)
        self._rewards = (
            check_finite("goal_reward", goal_reward),
            check_finite("collision_reward", collision_reward),
        )
        self._swap, self._gamma = bool(swap_collision), check_gamma(gamma)
        if model_budget_bytes is not None:
            check_budget_bytes(model_budget_bytes)
        self.model_budget_bytes = model_budget_bytes
        self.render_mode = render_mode
        self.obs_type = obs_type
        self.world = self._build_world()
        validate_world(self.world)

        n = len(self.world.start_poses)
        self.possible_agents = [f"robot_{k}" for k in range(n)]
        self.agents: list[str] = []
        self._observer = _Observer(obs_type, self.world, n)
        self._observation_space = self._observer.space
        self.state_space = self._observer.state_space
        self._action_space: gymnasium.spaces.Discrete[np.int64] = gymnasium.spaces.Discrete(
            self.world.motion.num_actions
        )
        num_actions = int(self._action_space.n)
        self._action_tables = [
            (agent, {a: a * num_actions ** (n - 1 - k) for a in range(num_actions)})
            for k, agent in enumerate(self.possible_agents)
        ]
        self._num_joint_actions = num_actions**n
        self._attach_tables()
        self.np_random, self._np_random_seed = seeding.np_random(None)
        self._uniforms: list[float] = []
        self._next_uniform = 0
        self._state = self.model.start_state
        self._cycles = 0
        self.last_collision = False

    _REBUILT = ("model", "_tables", "_rows", "_terminal")  # what pickling leaves out

    def _attach_tables(self) -> None:
        """The exact model and its step tables: from the cache, else built."""
        self.model = _cached_model(
            self.world, self._rewards, self._swap, self._gamma, self.model_budget_bytes
        )
        tables = _step_tables(self.model, self._observer)
        self._tables = tables
        self._rows, self._terminal = tables.rows, tables.terminal

    def __getstate__(self) -> dict[str, Any]:
        return {k: v for k, v in self.__dict__.items() if k not in self._REBUILT}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._attach_tables()

    def _build_world(self) -> World:
        """The hook each world implements: its map, motion, starts and goals."""
        raise NotImplementedError

    def joint_counts(self) -> JointCounts:
        """The joint game's sizes (states, joint actions, outcomes, estimated model memory)."""
        return joint_counts([self.world.motion] * len(self.world.start_poses))

    # ------------------------------------------------------------------ spaces
    def observation_space(
        self, agent: str
    ) -> gymnasium.spaces.MultiDiscrete | gymnasium.spaces.Box:
        self._check_agent(agent)
        return self._observation_space

    def action_space(self, agent: str) -> gymnasium.spaces.Discrete:
        self._check_agent(agent)
        return self._action_space

    def _check_agent(self, agent: str) -> None:
        if agent not in self.possible_agents:
            raise ValueError(f"unknown agent {agent!r}; agents are {self.possible_agents}")

    # ------------------------------------------------------------------ dynamics
    def _uniform(self) -> float:
        i = self._next_uniform
        if i == len(self._uniforms):
            self._uniforms = self.np_random.random(UNIFORM_BLOCK).tolist()
            i = 0
        self._next_uniform = i + 1
        return self._uniforms[i]

    def _observation(self, state: int) -> np.ndarray:
        return self._tables.observation(state)

    def reset(
        self, seed: int | None = None, options: dict | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, dict]]:
        if seed is not None:
            self.np_random, self._np_random_seed = seeding.np_random(seed)
            self._uniforms, self._next_uniform = [], 0
        self._uniform()  # the draw of the start state, the only one of the worlds' start law
        state = self.model.start_state
        if options and "state" in options:
            state = self._state_option(options["state"])
        self._state, self._cycles = state, 0
        self.last_collision = False
        self.agents = self.possible_agents[:]
        obs = self._observation(state)
        return dict.fromkeys(self.agents, obs), {
            agent: {"collision": False} for agent in self.agents
        }

    def _state_option(self, value) -> int:
        """``options["state"]``: a joint state index or a sequence of per-robot poses."""
        if isinstance(value, Sequence | np.ndarray) and not isinstance(value, str):
            state = int(self.model.encode(np.asarray(value)))
        elif type(value) in _INT_TYPES and 0 <= value < self.model.num_states:
            state = int(value)
        else:
            raise ValueError(f"options['state'] {value!r} is not a joint state or pose sequence")
        if self._terminal[state]:
            raise ValueError(f"options['state'] {value!r} is terminal")
        return state

    def _raise_for_actions(self, actions: Any) -> None:
        if not isinstance(actions, dict):
            raise TypeError(f"actions must be a dict agent -> action, got {type(actions).__name__}")
        for agent in actions:
            if agent not in self.possible_agents:
                raise ValueError(f"unknown agent {agent!r} in actions; agents: {self.agents}")
        for agent in self.agents:
            if agent not in actions:
                raise ValueError(f"no action for {agent}: every live agent must act")
            a = actions[agent]
            if type(a) not in _INT_TYPES:
                raise TypeError(f"action of {agent} must be an integer, got {a!r}")
            if 0 <= a < self._action_space.n:
                continue
            raise ValueError(f"action {a!r} of {agent} is outside Discrete({self._action_space.n})")
        raise AssertionError("unreachable")  # pragma: no cover

    def step(self, actions: dict[str, int]) -> tuple[dict, dict, dict, dict, dict]:
        agents = self.agents
        if not agents:
            raise ValueError("step() called after every agent is done; call reset() first")
        # validate and index the joint action in one pass (this is the hot path)
        key = self._state * self._num_joint_actions
        try:
            for agent, table in self._action_tables:
                a = actions[agent]
                key += table[a]
                if type(a) not in _INT_TYPES:
                    raise KeyError(agent)
        except (KeyError, TypeError):
            self._raise_for_actions(actions)
        if len(actions) != len(self._action_tables):
            self._raise_for_actions(actions)
        row = self._rows[key] or self._tables.row(key)
        i = self._next_uniform
        if i == len(self._uniforms):
            self._uniforms, i = self.np_random.random(UNIFORM_BLOCK).tolist(), 0
        self._next_uniform = i + 1
        width = len(row) >> 1
        state, reward, collision, terminated, obs = row[
            width + bisect_right(row, self._uniforms[i], 0, width)
        ]
        self._state = state
        self.last_collision = collision
        self._cycles += 1
        truncated = not terminated and self._cycles >= self.max_cycles
        result = (
            dict.fromkeys(agents, obs),
            dict.fromkeys(agents, reward),
            dict.fromkeys(agents, terminated),
            dict.fromkeys(agents, truncated),
            {agent: {"collision": collision} for agent in agents},
        )
        if terminated or truncated:
            self.agents = []
        if self.render_mode == "human":
            self.render()
        return result

    # ------------------------------------------------------------------ state and rendering
    def state(self) -> np.ndarray:
        return self._observation(self._state).copy()

    @property
    def joint_state(self) -> int:
        """The current joint state index in the model."""
        return self._state

    def observation_of(self, state: int) -> np.ndarray:
        """What every robot observes in joint state `state` (read-only)."""
        return self._observation(state)

    def get_sim_state(self) -> dict[str, Any]:
        """What the simulation carries from one step to the next, as plain values: ``uniforms``
        (drawn from ``np_random`` but unread, in order), ``state`` (joint index), ``cycles``,
        ``last_collision`` and ``agents``. `set_sim_state` restores it; ``np_random`` itself is
        the Generator the compiled learners (`cql_agents.fast`) draw from directly."""
        return {
            "uniforms": self._uniforms[self._next_uniform :],
            "state": int(self._state),
            "cycles": int(self._cycles),
            "last_collision": bool(self.last_collision),
            "agents": list(self.agents),
        }

    def set_sim_state(self, state: dict[str, Any]) -> None:
        """Continue from `state` (a `get_sim_state` value)."""
        joint = int(state["state"])
        if not 0 <= joint < self.model.num_states:
            raise ValueError(f"state {joint} is outside 0..{self.model.num_states - 1}")
        unknown = [a for a in state["agents"] if a not in self.possible_agents]
        if unknown:
            raise ValueError(f"unknown agents {unknown}; agents are {self.possible_agents}")
        self._uniforms, self._next_uniform = [float(u) for u in state["uniforms"]], 0
        self._state, self._cycles = joint, int(state["cycles"])
        self.last_collision = bool(state["last_collision"])
        self.agents = list(state["agents"])

    def _frame_args(self) -> tuple:
        poses = self.model.decode(self._state)
        motion = self.world.motion
        nodes = [int(motion.pose_node[p]) for p in poses]
        headings = [p % 4 for p in poses] if motion.poses_per_node == 4 else None
        return self.world.map, nodes, self.world.goal_nodes, headings

    def render(self) -> str | np.ndarray | None:
        if self.render_mode is None:
            gymnasium.logger.warn("render() called with no render_mode set at construction")
            return None
        if self.render_mode == "rgb_array":
            return rgb_frame(*self._frame_args())
        text = ansi_frame(*self._frame_args())
        if self.render_mode == "ansi":
            return text
        print(text)
        return None

    def close(self) -> None:
        pass
