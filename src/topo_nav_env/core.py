"""`TeamNavEnv`: the one PettingZoo `ParallelEnv` every topo_nav world shares.

A world subclass implements one hook, `_build_world()`, returning a `World` (a map, one motion
model for the robots, start poses and goal nodes); the base validates it and steps from the
per-robot motion table: each robot's outcome from its own row, then collisions, goals and the
reward from the joint pose, so a step costs O(N) and the env holds O(N * poses) numbers. The
exact joint `TabularModel` (``env.model``, for planners, learners and the batch stepper) is built
on first read, within ``model_budget_bytes``, and shared by the envs of one world.

One uniform draw ``u`` per step from ``np_random`` picks the joint outcome by the rule of the
model's steppers (the batch stepper, the compiled learners): the first outcome whose cumulative
probability exceeds ``u``, over the joint row's outcomes in product order (robot 0's outcome
most significant) with probability-0 outcomes dropped. From the per-robot rows it is found
hierarchically: robot 0's outcome from ``u``, then ``u`` rescaled within that outcome's interval
for robot 1, and so on. Rounding can make the two disagree only where ``u`` lies within
`TeamDynamics.margin` (1e-10 for the built-in motions) of the chosen interval's ends; there the
joint row, computed with the model's own arithmetic (`TeamDynamics.joint_outcomes`), decides. So
every stepper gives the same trajectory for one seed. Joint rows of more than
`JOINT_ROW_OUTCOMES` outcomes (over 16 robots of two outcomes each) are never enumerated: there
the margin is 0 and the hierarchical pick alone decides (so do the compiled learners, which read
the margin). A draw holds 53 bits, which a big team's pick can use up; so where moreover the
joint states exceed int64 (no model or compiled learner exists: fleets), a robot whose pick has
narrowed the draw's interval below `FRESH_BELOW` goes on with the next draw (the robots move
independently: the law is the same), and such a step reads more than one draw. Games of at most
`MEMO_ROWS` joint rows keep each joint row, once computed, as a flat tuple (the same rule;
faster for two robots).

The joint state index (``joint_state``, ``get_sim_state()["state"]``) ravels the poses with
robot 0 most significant, as the model does; it is a Python int, which for many robots on big
maps exceeds int64 (the compiled learners need fewer than 2**31 joint states anyway).

An env pickles without its model: the world (map, motion table, starts, goals), the arguments and
the simulation state, ``np_random`` included; the copy continues the same trajectory.
"""

from __future__ import annotations

import numbers
import weakref
from bisect import bisect_left, bisect_right
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property
from itertools import accumulate, combinations
from operator import eq
from typing import Any

import gymnasium
import numpy as np
from gymnasium.utils import seeding
from pettingzoo import ParallelEnv

from topo_nav_env.checks import check_int
from topo_nav_env.maps import TopologicalMap
from topo_nav_env.model import (
    CDF_SNAP,
    JointCounts,
    ModelTooLargeError,
    TabularModel,
    build_team_model,
    check_budget,
    check_budget_bytes,
    check_gamma,
    encode_index,
    joint_counts,
)
from topo_nav_env.motion import MotionModel
from topo_nav_env.render import ansi_frame, rgb_frame
from topo_nav_env.rules import TeamRules

OBS_TYPES = ("pose", "one_hot", "coords")
_INT_TYPES = frozenset(
    {int, np.int8, np.int16, np.int32, np.int64, np.uint8, np.uint16, np.uint32, np.uint64}
)
UNIFORM_BLOCK = 1024  # uniforms drawn from np_random per refill of the step buffer
MEMO_ROWS = 1 << 20  # joint (state, joint action) rows up to which whole joint rows are kept
JOINT_ROW_OUTCOMES = 1 << 16  # joint row width up to which the joint row settles rounding
FRESH_BELOW = 2.0**-26  # fleets: a robot's pick takes a fresh draw below this resolution
INT64_MAX = 2**63 - 1  # (joint states beyond it: no exact model, no compiled learner)
PAIR_CHECK_ROBOTS = 8  # teams up to which the swap check tries every pair (faster for few)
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
    world: World, rules: TeamRules, gamma: float, budget_bytes: int | None
) -> TabularModel:
    key = (world.key, rules, gamma)
    model = _MODEL_CACHE.get(key)
    if model is None:
        motions = [world.motion] * len(world.start_poses)
        counts = joint_counts(motions)
        check_budget(
            counts.model_bytes(rules.swap_collision),
            budget_bytes,
            counts.describe(),
            " (stepping the env does not need it: it is built when env.model is read)",
        )
        model = build_team_model(
            motions,
            world.start_poses,
            world.goal_nodes,
            goal_reward=rules.goal_reward,
            collision_reward=rules.collision_reward,
            swap_collision=rules.swap_collision,
            step_reward=rules.step_reward,
            gamma=gamma,
            budget_bytes=budget_bytes,
        )
        _MODEL_CACHE[key] = model
        _RECENT_MODELS.append(model)
        while sum(m.nbytes for m in _RECENT_MODELS) > _RECENT_MODEL_BYTES:
            _RECENT_MODELS.pop(0)
    return model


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

    def of_poses(self, poses: Sequence[int]) -> np.ndarray:
        """The observation of per-robot `poses`, a new read-only array."""
        if self.obs_type == "pose":
            obs = np.array(poses, dtype=np.int64)
        elif self.obs_type == "one_hot":
            obs = np.zeros(self.space.shape, dtype=np.float32)
            obs[self.offsets + poses] = 1.0
        else:
            obs = self.coords[list(poses)].ravel()
        obs.setflags(write=False)  # (cheaper than obs.flags.writeable = False)
        return obs


class TeamDynamics:
    """How the robots of one world move, collide, score and observe: what `TeamNavEnv.step`
    reads, built once per (world, rules, obs_type) and shared by its envs. Steppers that repeat
    `step` without the joint model (the compiled learners) read it too: ``positive`` (per pose
    and action, the probabilities and next poses of the outcomes of positive probability, in the
    motion table's order), ``robot_rows``, ``pose_node``, ``strides``, ``pose_counts``,
    ``goals``, ``rules`` (`TeamRules`), ``start_state`` and ``margin``; read-only.

    ``robot_rows[pose][action]`` (a dict per pose: the lookup validates the action) is the
    robots' row: the cumulative probabilities of its outcomes of positive probability (the last
    exactly 1) and per outcome ``(next pose, its node, low, width)``, the outcome's interval
    ``[low, low + width)`` of [0, 1); the last outcome is repeated once so that a rescaled draw
    rounded up to 1 still finds one (the margin check then hands the step to the joint row).
    With ``memo`` (games of at most `MEMO_ROWS` joint rows), row ``state * num_joint_actions +
    joint_action`` becomes, on first visit, one flat tuple: the cumulative probabilities of its
    outcomes, then per outcome ``(next_state, reward, collision, terminated, observation)``;
    equal floats and equal outcomes are one shared object each.
    """

    def __init__(self, world: World, rules: TeamRules, observer: _Observer) -> None:
        n, motion = len(world.start_poses), world.motion
        self.num_poses, self.num_actions = motion.num_poses, motion.num_actions
        self.pose_counts = (motion.num_poses,) * n
        self.strides = [motion.num_poses ** (n - 1 - k) for k in range(n)]
        self.num_states = motion.num_poses**n
        self.num_joint_actions = motion.num_actions**n
        self.pose_node: list[int] = motion.pose_node.tolist()
        # per pose and action: the probabilities and next poses of the outcomes of positive
        # probability, in the table's order
        self.positive = [
            [
                ([p for p in probs if p > 0], [t for t, p in zip(nxt, probs, strict=True) if p > 0])
                for probs, nxt in zip(pose_probs, pose_next, strict=True)
            ]
            for pose_probs, pose_next in zip(
                motion.prob.tolist(), motion.next_pose.tolist(), strict=True
            )
        ]
        self.goals = list(world.goal_nodes)
        self.start_state = encode_index(world.start_poses, self.pose_counts)
        self.rules = rules
        self.swap = rules.swap_collision
        # few robots: the swap check tries every pair; more: one pass over the robots
        self.pairs = list(combinations(range(n), 2)) if n <= PAIR_CHECK_ROBOTS else None
        self.code_rewards = list(rules.code_rewards)
        self.observer = observer
        # where rounding may separate the hierarchical pick from the joint row's: the robots'
        # rows sum to 1 only within their error, and the joint running sum rounds per addition;
        # rows wider than JOINT_ROW_OUTCOMES are never enumerated (margin 0: the pick decides)
        row_error = float(np.abs(motion.prob.sum(axis=-1) - 1.0).max())
        joint_width = motion.next_pose.shape[2] ** n
        self.margin = (
            1e-10 + 2 * n * row_error + 4 * joint_width * float(np.finfo(float).eps)
            if joint_width <= JOINT_ROW_OUTCOMES
            else 0.0
        )
        # where no joint row and no other stepper exists, a pick that has spent the bits of its
        # draw goes on with the next one (robots move independently: the law is the same)
        self.fresh_below = FRESH_BELOW if self.margin == 0 and self.num_states > INT64_MAX else 0.0
        small = self.num_states * self.num_joint_actions <= MEMO_ROWS
        self.memo: list[tuple | None] | None = (
            [None] * (self.num_states * self.num_joint_actions) if small else None
        )
        self._observations: list[np.ndarray | None] | None = (
            [None] * self.num_states if small else None
        )
        self._floats: dict[float, float] = {}
        self._outcomes: dict[int, tuple] = {}  # by 2 * next state + collision

    @cached_property
    def _shares(self) -> list[list[list[tuple[list[float], list[int]]]]]:
        """Per robot, pose and action: ``positive`` with each next pose's share of the joint
        state index (the factors of `joint_outcomes`)."""
        return [
            [[(probs, [t * stride for t in nxt]) for probs, nxt in rows] for rows in self.positive]
            for stride in self.strides
        ]

    @cached_property
    def robot_rows(self) -> list[dict[int, tuple[tuple[float, ...], tuple]]]:
        rows = []
        for per_action in self.positive:
            row = {}
            for action, (probs, targets) in enumerate(per_action):
                cdf = list(accumulate(probs))
                cdf[-1] = 1.0
                lows = [0.0, *cdf[:-1]]
                outcomes = [
                    (t, self.pose_node[t], low, high - low)
                    for t, low, high in zip(targets, lows, cdf, strict=True)
                ]
                row[action] = (tuple(cdf), tuple(outcomes + outcomes[-1:]))
            rows.append(row)
        return rows

    def encode(self, poses: Sequence[int]) -> int:
        """The joint state of per-robot `poses` (not checked: see `encode_index`)."""
        state, size = 0, self.num_poses
        for pose in poses:
            state = state * size + pose
        return state

    def decode(self, state: int) -> list[int]:
        """Per-robot poses of joint state `state` (not checked: see `decode_index`)."""
        poses = []
        for _ in self.pose_counts:
            state, pose = divmod(state, self.num_poses)
            poses.append(pose)
        return poses[::-1]

    def observation(self, state: int) -> np.ndarray:
        """The observation of joint state `state` (kept per state with ``memo``)."""
        cache = self._observations
        if cache is None:
            return self.observer.of_poses(self.decode(state))
        obs = cache[state]
        if obs is None:
            obs = cache[state] = self.observer.of_poses(self.decode(state))
        return obs

    def collided(self, here: Sequence[int], nodes: Sequence[int]) -> bool:
        """Whether robots moving from the nodes `here` to `nodes` collide: two end on one node
        or, with ``swap``, two trade nodes along one edge (each ends where the other started,
        neither stayed)."""
        if len(set(nodes)) < len(nodes):
            return True
        if not self.swap:
            return False
        if self.pairs is not None:  # (a plain loop, the rarest test first)
            for i, j in self.pairs:
                start = here[i]
                if start == nodes[j] and start != nodes[i] and here[j] == nodes[i]:
                    return True
            return False
        # the ends are distinct, so the robot ending on robot i's start (if any) is unique: it
        # started on i's end when it is i (i stayed) or when the two traded nodes
        started = dict(zip(nodes, here, strict=True))
        return sum(map(eq, map(started.get, here), nodes)) > sum(map(eq, here, nodes))

    def nodes_of(self, state: int) -> list[int]:
        return [self.pose_node[p] for p in self.decode(state)]

    def is_terminal(self, state: int) -> bool:
        return self.nodes_of(state) == self.goals

    def terminal_outcome(self, state: int) -> tuple:
        """A terminal state is absorbing: it stays, reward 0, no collision, terminated."""
        return (state, 0.0, False, True, self.observation(state))

    def outcome(
        self, here: list[int], state: int | None, poses: list[int], nodes: list[int]
    ) -> tuple:
        """``(next_state, reward, collision, terminated, observation)`` of the robots moving from
        the nodes `here` to joint state `state` (None: left to `encode`): `poses` at `nodes`."""
        collision = self.collided(here, nodes)
        goal = nodes == self.goals
        reward = self.code_rewards[collision + 2 * goal]
        if self._observations is None:
            obs = self.observer.of_poses(poses)
        else:  # (memo rows: their states are given)
            obs = self.observation(self.encode(poses) if state is None else state)
        return (state, reward, collision, goal, obs)

    def joint_outcomes(
        self, poses: Sequence[int], actions: Sequence[int]
    ) -> tuple[list[float], list[int]]:
        """The joint row of (`poses`, `actions`) computed as `build_team_model` and `next_cdf`
        compute every row, to the same floats: probabilities multiplied robot by robot (robot 0
        first, outcomes in product order), summed in that order, sums >= `CDF_SNAP` set to 1
        (outcomes of probability 0 add nothing and are left out). Returns the cumulative
        probabilities (the last exactly 1) and the next joint states."""
        robots = zip(poses, actions, self._shares, strict=True)
        pose, action, shares = next(robots)
        probs, states = shares[pose][action]  # robot 0's (1.0 * p is p)
        for pose, action, shares in robots:
            row_probs, row_states = shares[pose][action]
            probs = [p * q for p in probs for q in row_probs]
            states = [s + t for s in states for t in row_states]
        if 0.0 in probs:  # a product underflowed: drop it like any outcome of probability 0
            states = [s for s, p in zip(states, probs, strict=True) if p > 0]
            probs = [p for p in probs if p > 0]
        cdf = list(accumulate(probs))  # the running sum, addition by addition
        snapped = bisect_left(cdf, CDF_SNAP)
        if snapped < len(cdf) - 1:
            cdf[snapped:] = [1.0] * (len(cdf) - snapped)
        cdf[-1] = 1.0
        return cdf, states

    def exact_poses(self, poses: Sequence[int], actions: Sequence[int], u: float) -> list[int]:
        """The next poses the joint row picks for the draw `u`."""
        cdf, states = self.joint_outcomes(poses, actions)
        return self.decode(states[bisect_right(cdf, u)])

    def memo_row(self, key: int) -> tuple:
        """Joint row `key` as a flat tuple (see the class docstring), kept in ``memo``."""
        assert self.memo is not None  # memo rows exist for small games only
        state, joint_action = divmod(key, self.num_joint_actions)
        poses = self.decode(state)
        here = [self.pose_node[p] for p in poses]
        if here == self.goals:
            row: tuple = (1.0, self.terminal_outcome(state))
        else:
            actions = []
            for _ in poses:
                joint_action, action = divmod(joint_action, self.num_actions)
                actions.append(action)
            cdf, states = self.joint_outcomes(poses, actions[::-1])
            # an outcome is its next state and, with swap collisions, whether they collided
            if self.swap:
                keys = [2 * s + self.collided(here, self.nodes_of(s)) for s in states]
            else:
                keys = [2 * s for s in states]
            outcomes = list(map(self._outcomes.get, keys))
            while None in outcomes:  # outcomes first met: made once, shared by every row
                i = outcomes.index(None)
                target = self.decode(states[i])
                nodes = [self.pose_node[p] for p in target]
                out = self.outcome(here, states[i], target, nodes)
                outcomes[i] = self._outcomes[keys[i]] = out
            floats = self._floats.setdefault
            row = (*map(floats, cdf, cdf), *outcomes)
        self.memo[key] = row
        return row


_DYNAMICS: weakref.WeakValueDictionary[tuple, TeamDynamics] = weakref.WeakValueDictionary()


class TeamNavEnv(ParallelEnv):
    """N robots on a topological map, common reward, full observability of the joint pose.

    Subclasses implement `_build_world`. Keyword arguments common to every world:

    - ``max_cycles`` (200): steps before truncation;
    - ``goal_reward`` (20) on the step every robot reaches its goal (all terminate);
    - ``collision_reward`` (-10) on a step two robots end on one node (the episode goes on);
    - ``swap_collision`` (False): also count two robots crossing one edge in opposite directions;
    - ``step_reward`` (0) added on every step (a negative one is a cost of time);
    - ``gamma`` (0.95): the model's discount (for planning and learners);
    - ``render_mode``: None, "human" (prints text), "ansi" or "rgb_array";
    - ``obs_type`` ("pose"): what each robot observes, and `state()` returns, of the joint pose:
      "pose" the per-robot pose indices (``MultiDiscrete``, int64), "one_hot" the concatenation
      of each robot's one-hot pose (float32 ``Box(0, 1)``, as long as the pose counts' sum),
      "coords" each robot's normalised (row, column, heading) (float32 ``Box(0, 1)``, 3 values a
      robot whatever the map's size; see `pose_coordinates`);
    - ``model_budget_bytes`` (None: half the available memory): the most memory the exact model
      may take when ``env.model`` is first read; a larger one raises
      `topo_nav_env.model.ModelTooLargeError` with its estimate (`joint_counts()` gives the
      sizes without building it). Stepping never needs the model.

    The rewards must be finite and gamma in (0, 1]: anything else is a ValueError naming it.
    Together they are the world's reward rule, ``env.rules`` (`topo_nav_env.rules.TeamRules`,
    what every stepper reads); a world with another rule of that form overrides `_team_rules`.
    """

    _index: int | None  # the joint state (`_state`), None until read after a per-robot step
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
        step_reward: float = 0.0,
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
        if obs_type not in OBS_TYPES:
            raise ValueError(f"obs_type must be one of {OBS_TYPES}, got {obs_type!r}")
        self.max_cycles = check_int("max_cycles", max_cycles)
        self.gamma = check_gamma(gamma)
        if model_budget_bytes is not None:
            check_budget_bytes(model_budget_bytes)
        self.model_budget_bytes = model_budget_bytes
        self.render_mode = render_mode
        self.obs_type = obs_type
        self.world = self._build_world()
        validate_world(self.world)
        self.rules = self._team_rules(
            goal_reward=goal_reward,
            collision_reward=collision_reward,
            swap_collision=swap_collision,
            step_reward=step_reward,
        )
        if not isinstance(self.rules, TeamRules):
            raise TypeError(f"_team_rules must return a TeamRules, got {type(self.rules).__name__}")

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
        # per agent: action -> its share of the joint action index (the memo stepper's key; the
        # dict lookup validates the action in the hot path)
        self._action_tables = [
            (agent, {a: a * num_actions ** (n - 1 - k) for a in range(num_actions)})
            for k, agent in enumerate(self.possible_agents)
        ]
        self._num_joint_actions = num_actions**n
        self._attach_dynamics()
        self.np_random, self._np_random_seed = seeding.np_random(None)
        self._uniforms: list[float] = []
        self._next_uniform = 0
        self._set_state(self._dynamics.start_state)
        self._cycles = 0
        self._reset_called = False
        self.last_collision = False

    _REBUILT = ("model", "_dynamics", "_memo", "_robot_rows")  # what pickling leaves out

    def _attach_dynamics(self) -> None:
        """The stepping tables of this world: shared with its other envs, else built."""
        key = (self.world.key, self.rules, self.obs_type)
        dynamics = _DYNAMICS.get(key)
        if dynamics is None:
            dynamics = _DYNAMICS[key] = TeamDynamics(self.world, self.rules, self._observer)
        self._dynamics = dynamics
        self._memo = dynamics.memo
        self._robot_rows = dynamics.robot_rows if dynamics.memo is None else None

    @cached_property
    def model(self) -> TabularModel:
        """The exact joint model, built on first read within ``model_budget_bytes`` (else
        `topo_nav_env.model.ModelTooLargeError`) and shared with identical worlds' envs."""
        return _cached_model(self.world, self.rules, self.gamma, self.model_budget_bytes)

    def model_within_budget(self) -> TabularModel | None:
        """`model` when it fits ``model_budget_bytes``, else None: for callers (learners'
        metrics, planners) whose use of the exact model is optional on big worlds."""
        try:
            return self.model
        except ModelTooLargeError:
            return None

    @property
    def dynamics(self) -> TeamDynamics:
        """What `step` reads (the robots' motion rows, goals, rewards, the margin; shared by
        this world's envs, read-only): for steppers that repeat `step` without the model."""
        return self._dynamics

    def __getstate__(self) -> dict[str, Any]:
        return {k: v for k, v in self.__dict__.items() if k not in self._REBUILT}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._attach_dynamics()

    def _build_world(self) -> World:
        """The hook each world implements: its map, motion, starts and goals."""
        raise NotImplementedError

    def _team_rules(
        self,
        *,
        goal_reward: float,
        collision_reward: float,
        swap_collision: bool,
        step_reward: float,
    ) -> TeamRules:
        """The world's reward rule from the reward arguments; a world with its own rule overrides
        this hook (called once, after `_build_world`)."""
        return TeamRules(goal_reward, collision_reward, swap_collision, step_reward)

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

    @property
    def _state(self) -> int:
        """The joint state index; after a per-robot step, encoded from the poses when read (the
        hot path reads and writes ``_index``, None until then, directly)."""
        state = self._index
        if state is None:
            state = self._index = self._dynamics.encode(self._poses)
        return state

    @_state.setter
    def _state(self, state: int) -> None:
        self._index = state

    def _set_state(self, state: int) -> None:
        """Put the robots in joint state `state` (the factored stepper also keeps its poses)."""
        self._state = state
        if self._memo is None:
            self._poses = self._dynamics.decode(state)
            self._nodes = [self._dynamics.pose_node[p] for p in self._poses]

    def reset(
        self, seed: int | None = None, options: dict | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, dict]]:
        if seed is not None:
            self.np_random, self._np_random_seed = seeding.np_random(seed)
            self._uniforms, self._next_uniform = [], 0
        self._uniform()  # the draw of the start state, the only one of the worlds' start law
        state = self._dynamics.start_state
        if options and "state" in options:
            state = self._state_option(options["state"])
        self._set_state(state)
        self._cycles = 0
        self.last_collision = False
        self._reset_called = True
        self.agents = self.possible_agents[:]
        obs = self._dynamics.observation(state)
        return dict.fromkeys(self.agents, obs), {
            agent: {"collision": False} for agent in self.agents
        }

    def _state_option(self, value) -> int:
        """``options["state"]``: a joint state index or a sequence of per-robot poses."""
        num_states = self._dynamics.num_states
        if isinstance(value, Sequence | np.ndarray) and not isinstance(value, str):
            state = encode_index(np.asarray(value), self._dynamics.pose_counts)
            if not isinstance(state, int):
                raise ValueError(
                    f"options['state'] {value!r} is not a joint state or pose sequence"
                )
        elif type(value) in _INT_TYPES and 0 <= value < num_states:
            state = int(value)
        else:
            raise ValueError(f"options['state'] {value!r} is not a joint state or pose sequence")
        if self._dynamics.is_terminal(state):
            raise ValueError(f"options['state'] {value!r} is terminal")
        return state

    def _checked_actions(self, actions: Any) -> dict[str, int]:
        """`actions` as Python ints once the checks the hot path leaves out pass (any value
        ``action_space.contains`` takes: numpy integers of every width, 0-d integer arrays; bools
        are refused), else the error naming the agent or value."""
        if not isinstance(actions, dict):
            raise TypeError(f"actions must be a dict agent -> action, got {type(actions).__name__}")
        for agent in actions:
            if agent not in self.possible_agents:
                raise ValueError(f"unknown agent {agent!r} in actions; agents: {self.agents}")
        checked = {}
        for agent in self.agents:
            if agent not in actions:
                raise ValueError(f"no action for {agent}: every live agent must act")
            a = actions[agent]
            integer = isinstance(a, numbers.Integral) or (
                isinstance(a, np.ndarray) and a.shape == () and np.issubdtype(a.dtype, np.integer)
            )
            if not integer or isinstance(a, bool | np.bool_):
                raise TypeError(f"action of {agent} must be an integer, got {a!r}")
            if not self._action_space.contains(a):
                raise ValueError(
                    f"action {a!r} of {agent} is outside Discrete({self._action_space.n})"
                )
            checked[agent] = int(a)
        return checked

    def step(self, actions: dict[str, int]) -> tuple[dict, dict, dict, dict, dict]:
        agents = self.agents
        if not agents:
            if not self._reset_called:
                raise ValueError("step() called before reset(): call reset() first")
            raise ValueError("step() called after every agent is done; call reset() first")
        # validate the actions and draw the outcome in one pass (this is the hot path)
        i = self._next_uniform
        if i == len(self._uniforms):  # (a refused step leaves the same next draw)
            self._uniforms, i = self.np_random.random(UNIFORM_BLOCK).tolist(), 0
            self._next_uniform = 0
        memo = self._memo
        if memo is not None:  # small games: the joint row, kept once computed
            key = self._index * self._num_joint_actions  # (an int: memo steps keep it)
            try:
                for agent, table in self._action_tables:
                    a = actions[agent]
                    key += table[a]
                    if type(a) not in _INT_TYPES:
                        raise KeyError(agent)
            except (KeyError, TypeError):
                return self.step(self._checked_actions(actions))
            if len(actions) != len(self._action_tables):
                return self.step(self._checked_actions(actions))
            row = memo[key] or self._dynamics.memo_row(key)
            width = len(row) >> 1
            state, reward, collision, terminated, obs = row[
                width + bisect_right(row, self._uniforms[i], 0, width)
            ]
        else:  # each robot's outcome from its own row (see the module docstring)
            rows, dynamics = self._robot_rows, self._dynamics
            assert rows is not None  # the factored stepper's tables
            uniforms, fresh_below = self._uniforms, dynamics.fresh_below
            u = v = uniforms[i]
            scale, poses, nodes, j = 1.0, [], [], i
            try:
                for agent, pose in zip(self.possible_agents, self._poses, strict=True):
                    a = actions[agent]
                    cdf, outcomes = rows[pose][a]
                    if type(a) not in _INT_TYPES:
                        raise KeyError(agent)
                    target, node, low, width = outcomes[bisect_right(cdf, v)]
                    v = (v - low) / width
                    scale *= width
                    poses.append(target)
                    nodes.append(node)
                    if scale < fresh_below:  # (fleets only, see `TeamDynamics.fresh_below`)
                        j += 1
                        if j == len(uniforms):  # (extended: a refused step reads them again)
                            uniforms.extend(self.np_random.random(UNIFORM_BLOCK).tolist())
                        v, scale = uniforms[j], 1.0
            except (KeyError, TypeError):
                return self.step(self._checked_actions(actions))
            if len(actions) != len(poses):
                return self.step(self._checked_actions(actions))
            i = j  # the last draw read
            here, margin = self._nodes, dynamics.margin
            if here == dynamics.goals:  # terminal: only set_sim_state leaves agents there
                outcome = dynamics.terminal_outcome(self._state)
            else:
                if scale * (v if v < 0.5 else 1.0 - v) < margin or u >= 1.0 - margin:
                    acts = [int(actions[agent]) for agent in self.possible_agents]
                    poses = dynamics.exact_poses(self._poses, acts, u)
                    nodes = [dynamics.pose_node[p] for p in poses]
                self._poses, self._nodes = poses, nodes
                outcome = dynamics.outcome(here, None, poses, nodes)  # (its state encoded if read)
            state, reward, collision, terminated, obs = outcome
        self._next_uniform = i + 1
        self._index = state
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
        return self._dynamics.observation(self._state).copy()

    @property
    def joint_state(self) -> int:
        """The current joint state index (of the model's states: poses raveled with robot 0
        most significant); a Python int, which for many robots may exceed int64."""
        return self._state

    def observation_of(self, state: int) -> np.ndarray:
        """What every robot observes in joint state `state` (read-only)."""
        return self._dynamics.observation(state)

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
        """Continue from `state` (a `get_sim_state` value), checked before anything changes: a
        value `get_sim_state` could not have given is a ValueError naming the field (uniforms
        floats in [0, 1), at most a block; state an integer joint index; cycles an integer in
        0..max_cycles; last_collision a bool; agents none or every agent, once each)."""
        uniforms, joint, cycles, collision, agents = self._checked_sim_state(state)
        self._uniforms, self._next_uniform = uniforms, 0
        self._set_state(joint)
        self._cycles = cycles
        self.last_collision = collision
        self.agents = agents
        self._reset_called = True

    def _checked_sim_state(self, state: Any) -> tuple[list[float], int, int, bool, list[str]]:
        """The fields of a `set_sim_state` value as plain values, or the ValueError."""
        if not isinstance(state, dict):
            raise ValueError(f"a sim state is a dict, got {type(state).__name__}")
        missing = [
            k for k in ("uniforms", "state", "cycles", "last_collision", "agents") if k not in state
        ]
        if missing:
            raise ValueError(f"the sim state lacks {missing}")
        uniforms = state["uniforms"]
        # (a fleet's step may extend the buffer by a block before it has read the last draw)
        if not isinstance(uniforms, list | tuple) or len(uniforms) > 2 * UNIFORM_BLOCK:
            raise ValueError(f"uniforms must be a list of at most {2 * UNIFORM_BLOCK} draws")
        for u in uniforms:
            if not isinstance(u, float) or not 0.0 <= u < 1.0:  # (NaN fails the range too)
                raise ValueError(f"uniforms hold {u!r}, not a float in [0, 1)")
        joint = self._checked_index("state", state["state"], self._dynamics.num_states - 1)
        cycles = self._checked_index("cycles", state["cycles"], self.max_cycles)
        collision = state["last_collision"]
        if not isinstance(collision, bool | np.bool_):
            raise ValueError(f"last_collision must be a bool, got {collision!r}")
        agents = state["agents"]
        if not isinstance(agents, list | tuple) or any(not isinstance(a, str) for a in agents):
            raise ValueError(f"agents must be a list of agent names, got {agents!r:.80}")
        unknown = [a for a in agents if a not in self.possible_agents]
        if unknown:
            raise ValueError(f"unknown agents {unknown}; agents are {self.possible_agents}")
        if len(set(agents)) != len(agents):
            raise ValueError(f"agents {list(agents)} name an agent twice")
        if agents and len(agents) != len(self.possible_agents):
            raise ValueError(
                f"agents must be none or all of {self.possible_agents} (the team's episode ends "
                f"for all at once), got {list(agents)}"
            )
        return [float(u) for u in uniforms], joint, cycles, bool(collision), list(agents)

    @staticmethod
    def _checked_index(name: str, value: Any, high: int) -> int:
        """`value` as an int when it is an integer (not a bool, float or string) in 0..`high`,
        else a ValueError naming `name`."""
        if type(value) not in _INT_TYPES or not 0 <= value <= high:
            raise ValueError(f"{name} must be an integer in 0..{high}, got {value!r}")
        return int(value)

    def _frame_args(self) -> tuple:
        poses = self._dynamics.decode(self._state)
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
