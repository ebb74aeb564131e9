"""The exact team Markov game: joint transition, reward and termination arrays.

`TabularModel` holds a finite team game as padded sparse arrays, one row per (joint state, joint
action) and ``O`` outcome columns:

- ``next_states[s, a, o]`` successor index, ``next_probs[s, a, o]`` its probability (rows sum to 1;
  padding has probability 0), ``next_cdf`` their running sum (last column exactly 1), used to sample
  an outcome from one uniform draw ``u`` as ``o = #{cdf <= u}`` (the same rule in every stepper);
- ``next_rewards[s, a, o]`` and ``next_collisions[s, a, o]`` for that transition, ``rewards[s, a]``
  the expected reward;
- ``terminal[s]`` (absorbing, reward 0), ``initial[s]`` the start distribution, ``gamma``.

Joint state index is the ravel of per-robot pose indices with robot 0 most significant; joint
actions likewise. `build_team_model` makes the game from per-robot `MotionModel`s through their
Kronecker structure (robots move independently; only the reward couples them) and keeps the
factors, so `expected_next` contracts one robot at a time instead of touching every joint outcome.

The arrays grow as the product of the robots' pose, action and outcome counts, so the build checks
its size first: `joint_counts` gives the counts and the estimated memory without building anything,
and `build_team_model` raises `ModelTooLargeError` when the estimate exceeds its budget (by default
`DEFAULT_BUDGET_FRACTION` of the memory available, `available_memory`).
"""

from __future__ import annotations

import math
import numbers
import os
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property
from itertools import combinations

import numpy as np

from topo_nav_env.checks import check_real
from topo_nav_env.motion import MotionModel

DEFAULT_BUDGET_FRACTION = 0.5  # of `available_memory()`: the default budget of one model build
# bytes per joint transition (state, joint action, outcome) at the peak of a build and of the first
# reads of `next_cdf` and `rewards`, measured: next_states, next_probs, next_rewards, next_cdf (8
# each), next_collisions (1), the 8-byte product summed into `rewards` and a 1-byte mask
MODEL_BYTES_PER_TRANSITION = 42
# and per (state, joint action) row: the expected rewards
MODEL_BYTES_PER_ROW = 8


class ModelTooLargeError(MemoryError):
    """The exact joint model would need more memory than its budget allows."""


def check_gamma(value) -> float:
    """`value` as a float when it is a discount in (0, 1], else a ValueError."""
    gamma = check_real("gamma", value)
    if not 0 < gamma <= 1:
        raise ValueError(f"gamma must be in (0, 1], got {value!r}")
    return gamma


def available_memory() -> int:
    """Bytes this process may still allocate: MemAvailable of /proc/meminfo, capped by the
    cgroup's memory.max (less its memory.current) where one is set; os.sysconf elsewhere."""
    try:
        with open("/proc/meminfo") as meminfo:
            fields = dict(line.split(":", 1) for line in meminfo)
        free = int(fields["MemAvailable"].split()[0]) * 1024
    except (OSError, KeyError, ValueError):
        free = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    try:
        with (
            open("/sys/fs/cgroup/memory.max") as limit,
            open("/sys/fs/cgroup/memory.current") as used,
        ):
            cap = limit.read().strip()
            if cap != "max":
                free = min(free, int(cap) - int(used.read()))
    except (OSError, ValueError):
        pass
    return max(free, 0)


def count_text(count: int) -> str:
    """`count` with thousands separators, or as ``1.4e160`` (truncated) from 10^15 on: exact for
    Python ints of any size, where a float would overflow."""
    if count < 10**15:
        return f"{count:,}"
    digits = str(count)
    return f"{digits[0]}.{digits[1]}e{len(digits) - 1}"


def _gib(size: int) -> str:
    if size >= 2**60:  # (past an exbibyte GiB figures only get long)
        return f"{count_text(size)} bytes"
    return f"{size / 2**30:,.1f} GiB" if size >= 2**27 else f"{size / 2**20:,.1f} MiB"


class _JointSizes:
    """The sizes of a joint game from its robots' pose and action counts (Python ints: they may
    exceed int64)."""

    pose_counts: tuple[int, ...]
    action_counts: tuple[int, ...]

    @property
    def num_robots(self) -> int:
        return len(self.pose_counts)

    @property
    def num_states(self) -> int:
        return math.prod(self.pose_counts)

    @property
    def num_joint_actions(self) -> int:
        return math.prod(self.action_counts)


@dataclass(frozen=True)
class JointCounts(_JointSizes):
    """Sizes of the joint game of some robots' motions, known without building it (Python ints:
    they may exceed int64)."""

    pose_counts: tuple[int, ...]
    action_counts: tuple[int, ...]
    outcome_counts: tuple[int, ...]  # the padded outcome width of each robot's motion table

    @property
    def num_outcomes(self) -> int:
        """Outcome columns of a joint row (the product of the robots' widths)."""
        return math.prod(self.outcome_counts)

    @property
    def num_transitions(self) -> int:
        """Entries of each padded joint array: states x joint actions x outcomes."""
        return self.num_states * self.num_joint_actions * self.num_outcomes

    def model_bytes(self, swap_collision: bool = False) -> int:
        """Estimated peak memory of `build_team_model` and of its `next_cdf` and `rewards`.

        `swap_collision` adds a temporary of the robots' nodes per transition (2 bytes a robot,
        maps up to 65,536 nodes)."""
        per_transition = MODEL_BYTES_PER_TRANSITION
        if swap_collision:
            per_transition += self.num_robots * 2
        rows = self.num_states * self.num_joint_actions
        return self.num_transitions * per_transition + rows * MODEL_BYTES_PER_ROW

    def describe(self) -> str:
        return (
            f"{self.num_robots} robots ({count_text(self.num_states)} joint states x "
            f"{count_text(self.num_joint_actions)} joint actions x "
            f"{count_text(self.num_outcomes)} outcomes)"
        )


def joint_counts(motions: Sequence[MotionModel]) -> JointCounts:
    """The joint game's sizes for robots moving by `motions` (nothing is built)."""
    return JointCounts(
        pose_counts=tuple(m.num_poses for m in motions),
        action_counts=tuple(m.num_actions for m in motions),
        outcome_counts=tuple(m.next_pose.shape[2] for m in motions),
    )


def check_budget(needed: int, budget_bytes: int | None, what: str, advice: str = "") -> None:
    """Raise `ModelTooLargeError` when `needed` bytes exceed `budget_bytes` (None: the default
    fraction of the available memory); the message gives both figures, `what` is being built,
    and `advice`."""
    if budget_bytes is None:
        free = available_memory()
        budget = int(free * DEFAULT_BUDGET_FRACTION)
        source = f"{DEFAULT_BUDGET_FRACTION:.0%} of the {_gib(free)} available"
    else:
        budget, source = check_budget_bytes(budget_bytes), "model_budget_bytes"
    if needed > budget:
        raise ModelTooLargeError(
            f"the exact model of {what} needs about {_gib(needed)}, over its budget of "
            f"{_gib(budget)} ({source}): use fewer robots or a smaller map{advice}, or raise "
            "model_budget_bytes if the memory is there"
        )


def check_budget_bytes(value) -> int:
    """`value` as an int when it is a positive integer, else a ValueError naming
    model_budget_bytes."""
    if not isinstance(value, numbers.Integral) or isinstance(value, bool | np.bool_) or value < 1:
        raise ValueError(
            f"model_budget_bytes must be a positive integer (bytes) or None, got {value!r}"
        )
    return int(value)


@dataclass(frozen=True, eq=False)
class TabularModel(_JointSizes):
    """A finite team Markov game in padded sparse form (see the module docstring)."""

    pose_counts: tuple[int, ...]
    action_counts: tuple[int, ...]
    next_states: np.ndarray
    next_probs: np.ndarray
    next_rewards: np.ndarray
    next_collisions: np.ndarray
    terminal: np.ndarray
    initial: np.ndarray
    gamma: float = 0.95
    motions: tuple[MotionModel, ...] | None = None
    goal_nodes: tuple[int, ...] | None = None

    def __post_init__(self) -> None:
        if not 0 < self.gamma <= 1:
            raise ValueError(f"gamma must be in (0, 1], got {self.gamma!r}")
        expected = (self.num_states, self.num_joint_actions)
        if self.next_states.shape[:2] != expected:
            raise ValueError(f"next_states has shape {self.next_states.shape}, expected {expected}")
        sums = self.next_probs.sum(axis=-1)
        if not np.allclose(sums, 1.0, atol=1e-9):
            s, a = np.argwhere(~np.isclose(sums, 1.0, atol=1e-9))[0]
            raise ValueError(f"transition row (state {s}, joint action {a}) sums to {sums[s, a]}")

    # ------------------------------------------------------------------ sizes and indexing
    @property
    def num_outcomes(self) -> int:
        return self.next_states.shape[2]

    @property
    def nbytes(self) -> int:
        """Memory of the arrays (the cached derived ones included once computed)."""
        arrays = [self.next_states, self.next_probs, self.next_rewards, self.next_collisions]
        arrays += [self.terminal, self.initial]
        arrays += [self.__dict__[k] for k in ("rewards", "next_cdf") if k in self.__dict__]
        return sum(a.nbytes for a in arrays)

    def encode(self, poses) -> int | np.ndarray:
        """Joint state index of per-robot poses (last axis = robots)."""
        return encode_index(poses, self.pose_counts, "pose")

    def decode(self, index) -> tuple[int, ...] | np.ndarray:
        """Per-robot poses of a joint state index (an array of indices gives rows of poses)."""
        return decode_index(index, self.pose_counts, "joint state")

    def encode_actions(self, actions) -> int | np.ndarray:
        """Joint action index of per-robot actions (last axis = robots)."""
        return encode_index(actions, self.action_counts, "action")

    def decode_actions(self, index) -> tuple[int, ...] | np.ndarray:
        """Per-robot actions of a joint action index."""
        return decode_index(index, self.action_counts, "joint action")

    # ------------------------------------------------------------------ derived arrays
    @cached_property
    def rewards(self) -> np.ndarray:
        """Expected reward ``R(s, a)``."""
        return (self.next_probs * self.next_rewards).sum(axis=-1)

    @cached_property
    def next_cdf(self) -> np.ndarray:
        return snapped_cdf(self.next_probs)

    @cached_property
    def start_state(self) -> int:
        """The most likely initial state (the only one for the built-in worlds)."""
        return int(np.argmax(self.initial))

    def expected_next(self, values: np.ndarray) -> np.ndarray:
        """``E[values(s') | s, a]`` for every (s, a), shape (num_states, num_joint_actions)."""
        values = np.asarray(values, dtype=float)
        if self.motions is None:
            return (self.next_probs * values[self.next_states]).sum(axis=-1)
        out = np.einsum(*self._einsum_operands(values), optimize=self._einsum_path)
        out = out.reshape(self.num_states, self.num_joint_actions)
        out[self.terminal] = values[self.terminal, None]
        return out

    def _einsum_operands(self, values: np.ndarray) -> list:
        n = self.num_robots
        letters = "abcdefghijklmnopqrstuvwxyz"
        if 3 * n > len(letters):
            raise ValueError(f"factored expectation supports at most 8 robots, got {n}")
        pose, act, nxt = letters[:n], letters[n : 2 * n], letters[2 * n : 3 * n]
        operands: list = []
        for k, matrix in enumerate(self._factor_matrices):
            operands += [matrix, [letters.index(c) for c in (pose[k], act[k], nxt[k])]]
        operands += [values.reshape(self.pose_counts), [letters.index(c) for c in nxt]]
        operands.append([letters.index(c) for c in pose + act])
        return operands

    @cached_property
    def _factor_matrices(self) -> list[np.ndarray]:
        assert self.motions is not None  # read by the factored `expected_next` only
        return [m.matrix() for m in self.motions]

    @cached_property
    def _einsum_path(self):
        dummy = np.zeros(self.num_states)
        return np.einsum_path(*self._einsum_operands(dummy), optimize="greedy")[0]


def encode_index(values, counts: Sequence[int], what: str = "pose"):
    """The index of per-robot `values` (last axis = robots, robot 0 most significant) among
    ``prod(counts)``; one row of values gives a Python int (exact beyond int64)."""
    arr = np.asarray(values)
    if arr.shape[-1:] != (len(counts),):
        raise ValueError(f"expected one {what} per robot ({len(counts)}), got shape {arr.shape}")
    if not np.issubdtype(arr.dtype, np.integer):
        raise TypeError(f"{what} indices must be integers, got {values!r}")
    bad = (arr < 0) | (arr >= np.asarray(counts))
    if bad.any():
        robot = int(np.argwhere(bad)[0][-1])
        raise ValueError(
            f"{what} {arr[..., robot].ravel()[0]} of robot {robot} is outside 0..{counts[robot] - 1}"
        )
    if arr.ndim == 1:
        index = 0
        for value, count in zip(arr.tolist(), counts, strict=True):
            index = index * count + value
        return index
    return np.ravel_multi_index(tuple(np.moveaxis(arr, -1, 0)), tuple(counts))


def decode_index(index, counts: Sequence[int], what: str = "joint state"):
    """Per-robot values of an index among ``prod(counts)`` (`encode_index` inverted): a tuple of
    ints for one index (a Python int of any size), rows of values for an array of indices."""
    total = math.prod(counts)
    arr = np.asarray(index)
    integral = isinstance(index, numbers.Integral) and not isinstance(index, bool | np.bool_)
    if not integral and not np.issubdtype(arr.dtype, np.integer):
        raise TypeError(f"{what} index must be an integer, got {index!r}")
    if integral or arr.ndim == 0:  # one index: Python ints, exact beyond int64
        if not 0 <= index < total:
            raise ValueError(f"{what} index {index!r} is outside 0..{total - 1}")
        rest, values = int(index), []
        for count in reversed(counts):
            rest, value = divmod(rest, count)
            values.append(value)
        return tuple(reversed(values))
    if ((arr < 0) | (arr >= total)).any():
        raise ValueError(f"{what} index {index!r} is outside 0..{total - 1}")
    return np.stack(np.unravel_index(arr, tuple(counts)), axis=-1)


CDF_SNAP = 1.0 - 1e-12  # running sums from here up are exactly 1 in `next_cdf`


def snapped_cdf(probs: np.ndarray) -> np.ndarray:
    """Running sums of `probs` along the last axis, those >= `CDF_SNAP` set to exactly 1."""
    cdf = np.cumsum(probs, axis=-1)
    cdf[cdf >= CDF_SNAP] = 1.0
    return cdf


def build_team_model(
    motions: Sequence[MotionModel],
    start_poses: Sequence[int],
    goal_nodes: Sequence[int],
    goal_reward: float = 20.0,
    collision_reward: float = -10.0,
    swap_collision: bool = False,
    gamma: float = 0.95,
    budget_bytes: int | None = None,
    step_reward: float = 0.0,
) -> TabularModel:
    """The team game of robots moving independently by their `motions`.

    Reward on a transition: `goal_reward` when every robot ends at its goal node (the state is
    terminal), plus `collision_reward` when two robots end on one node or, with `swap_collision`,
    cross along one edge in opposite directions, plus `step_reward` (the rule of
    `topo_nav_env.rules.TeamRules`, added in that order). Raises `ModelTooLargeError` before
    allocating anything when ``joint_counts(motions).model_bytes(swap_collision)`` exceeds
    `budget_bytes` (None: `DEFAULT_BUDGET_FRACTION` of `available_memory()`).
    """
    motions = tuple(motions)
    if len(motions) < 2:
        raise ValueError(f"a team game needs at least 2 robots, got {len(motions)}")
    if not len(start_poses) == len(goal_nodes) == len(motions):
        raise ValueError(
            f"{len(motions)} robots need one start pose and one goal node each, "
            f"got {len(start_poses)} start poses and {len(goal_nodes)} goal nodes"
        )
    goal_reward = check_real("goal_reward", goal_reward)
    collision_reward = check_real("collision_reward", collision_reward)
    step_reward = check_real("step_reward", step_reward)
    gamma = check_gamma(gamma)
    counts = joint_counts(motions)
    check_budget(counts.model_bytes(swap_collision), budget_bytes, counts.describe())
    pose_counts = tuple(m.num_poses for m in motions)
    action_counts = tuple(m.num_actions for m in motions)
    next_states = np.zeros((1, 1, 1), dtype=np.int64)
    next_probs = np.ones((1, 1, 1))
    for m in motions:
        next_states = (
            next_states[:, None, :, None, :, None] * m.num_poses
            + m.next_pose[None, :, None, :, None, :]
        )
        next_probs = next_probs[:, None, :, None, :, None] * m.prob[None, :, None, :, None, :]
        shape = tuple(next_states.shape[2 * i] * next_states.shape[2 * i + 1] for i in range(3))
        next_states, next_probs = next_states.reshape(shape), next_probs.reshape(shape)

    num_states = next_states.shape[0]
    poses = np.stack(np.unravel_index(np.arange(num_states), pose_counts), axis=-1)
    num_nodes = max(int(m.pose_node.max()) for m in motions) + 1
    nodes = np.stack([m.pose_node[poses[:, k]] for k, m in enumerate(motions)], axis=-1)
    nodes = nodes.astype(np.min_scalar_type(num_nodes))  # small: swap gathers it per transition
    at_goal = (nodes == np.asarray(goal_nodes)).all(axis=1)
    shared = np.zeros(num_states, dtype=bool)
    for i, j in combinations(range(len(motions)), 2):
        shared |= nodes[:, i] == nodes[:, j]

    collisions = shared[next_states]
    if swap_collision:
        here, there = nodes[:, None, None, :], nodes[next_states]
        for i, j in combinations(range(len(motions)), 2):
            collisions |= (
                (here[..., i] == there[..., j])
                & (here[..., j] == there[..., i])
                & (here[..., i] != there[..., i])
            )
    rewards = np.where(at_goal[next_states], goal_reward, 0.0)
    rewards += np.where(collisions, collision_reward, 0.0)
    if step_reward:
        rewards += step_reward

    # terminal states are absorbing with reward 0
    next_states[at_goal] = np.flatnonzero(at_goal)[:, None, None]
    next_probs[at_goal] = 0.0
    next_probs[at_goal, :, 0] = 1.0
    rewards[at_goal] = 0.0
    collisions[at_goal] = False

    initial = np.zeros(num_states)
    initial[np.ravel_multi_index(tuple(start_poses), pose_counts)] = 1.0
    return TabularModel(
        pose_counts=pose_counts,
        action_counts=action_counts,
        next_states=next_states,
        next_probs=next_probs,
        next_rewards=rewards,
        next_collisions=collisions,
        terminal=at_goal,
        initial=initial,
        gamma=gamma,
        motions=motions,
        goal_nodes=tuple(int(g) for g in goal_nodes),
    )
