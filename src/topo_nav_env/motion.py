"""Per-robot motion models: where one robot's action takes it, with which probability.

A `MotionModel` is a table over the robot's poses and actions: ``next_pose[p, a, o]`` with
probability ``prob[p, a, o]`` for the outcomes ``o`` (padded with probability-0 self-loops so every
row has the same width). Three families, with the paper's numbers as defaults:

- `compass`: actions N, S, E, W (0-3). The robot moves to the neighbour in that direction with
  probability ``success_prob`` (0.9), else stays; a move into a wall or off the map stays w.p. 1.
- `oriented` (the maze): pose = (cell, heading) with index ``node * 4 + heading`` and headings
  N=0, E=1, S=2, W=3; actions turn_left, turn_right, forward (0-2). A turn succeeds w.p.
  ``turn_prob`` (0.9), leaves the heading unchanged w.p. ``turn_stay_prob`` (0.05) and turns 180
  degrees w.p. ``turn_back_prob`` (0.05); forward is a compass move along the heading.
- `graph`: action k goes to the node's k-th neighbour w.p. ``success_prob`` (else stays) and the last
  action stays; on a node with fewer than k+1 neighbours action k stays w.p. 1 (like a wall).
"""

from __future__ import annotations

import numbers
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from topo_nav_env.maps import COMPASS, TopologicalMap

HEADINGS = ("N", "E", "S", "W")


@dataclass(frozen=True, eq=False)
class MotionModel:
    """One robot's stochastic motion: a table of (next pose, probability) per (pose, action)."""

    kind: str
    next_pose: np.ndarray  # (num_poses, num_actions, num_outcomes) int64
    prob: np.ndarray  # same shape, float64, rows sum to 1
    pose_node: np.ndarray  # (num_poses,) node of each pose
    action_names: tuple[str, ...]
    poses_per_node: int = 1

    def __post_init__(self) -> None:
        shape = self.next_pose.shape
        if self.next_pose.ndim != 3 or self.prob.shape != shape:
            raise ValueError(
                f"next_pose {shape} and prob {self.prob.shape} must share one 3-D shape "
                "(poses, actions, outcomes)"
            )
        if not np.issubdtype(self.next_pose.dtype, np.integer):
            raise ValueError(f"next_pose must hold integer poses, got {self.next_pose.dtype}")
        if self.pose_node.shape != shape[:1] or len(self.action_names) != shape[1]:
            raise ValueError(
                f"{shape[0]} poses and {shape[1]} actions need as many pose_node entries and "
                f"action_names, got {self.pose_node.shape[0]} and {len(self.action_names)}"
            )
        sums = self.prob.sum(axis=-1)
        for bad, what in (
            ((self.next_pose < 0) | (self.next_pose >= shape[0]), "a next pose outside the poses"),
            (~(np.isfinite(self.prob) & (self.prob >= 0)), "a negative or non-finite probability"),
            (
                ~np.isclose(sums, 1.0, rtol=0, atol=1e-9)[..., None],
                "probabilities not summing to 1",
            ),
        ):
            if bad.any():
                pose, action = (int(i) for i in np.argwhere(bad)[0][:2])
                raise ValueError(
                    f"{self.kind} motion: pose {pose}, action {self.action_names[action]!r} has "
                    f"{what} (probabilities {self.prob[pose, action].tolist()})"
                )

    @property
    def num_poses(self) -> int:
        return self.next_pose.shape[0]

    @property
    def num_actions(self) -> int:
        return self.next_pose.shape[1]

    def matrix(self) -> np.ndarray:
        """Dense transition tensor ``T[p, a, p']`` (rows sum to 1)."""
        out = np.zeros((self.num_poses, self.num_actions, self.num_poses))
        p, a = np.indices(self.next_pose.shape[:2])
        for o in range(self.next_pose.shape[2]):
            np.add.at(out, (p, a, self.next_pose[..., o]), self.prob[..., o])
        return out

    def poses_of_node(self, node: int) -> range:
        return range(node * self.poses_per_node, (node + 1) * self.poses_per_node)


def _check_probability(name: str, value: float) -> float:
    if (
        not isinstance(value, numbers.Real)
        or isinstance(value, bool | np.bool_)
        or not 0 <= value <= 1
    ):
        raise ValueError(f"{name} must be a probability in [0, 1], got {value!r}")
    return float(value)


def _require_compass_labels(world: TopologicalMap, kind: str) -> None:
    for node, out in enumerate(world.edges):
        bad = set(out) - set(COMPASS)
        if bad:
            raise ValueError(
                f"{kind} motion needs compass-labelled edges (N, S, E, W); node "
                f"{world.names[node]!r} has labels {sorted(map(str, bad))}: use motion='graph'"
            )


def _table(rows: list[list[list[tuple[int, float]]]]) -> tuple[np.ndarray, np.ndarray]:
    """Pack ``rows[pose][action] = [(next_pose, prob), ...]`` into padded arrays."""
    width = max(len(outcomes) for per_pose in rows for outcomes in per_pose)
    num_poses, num_actions = len(rows), len(rows[0])
    next_pose = np.repeat(np.arange(num_poses), num_actions * width).reshape(
        num_poses, num_actions, width
    )
    prob = np.zeros((num_poses, num_actions, width))
    for p, per_pose in enumerate(rows):
        for a, outcomes in enumerate(per_pose):
            for o, (target, probability) in enumerate(outcomes):
                next_pose[p, a, o] = target
                prob[p, a, o] = probability
    return next_pose, prob


def _move(target: int | None, here: int, success_prob: float) -> list[tuple[int, float]]:
    if target is None or target == here:
        return [(here, 1.0)]
    return [(target, success_prob), (here, 1.0 - success_prob)]


def compass(world: TopologicalMap, success_prob: float = 0.9) -> MotionModel:
    """N, S, E, W moves that succeed w.p. `success_prob` and otherwise stay."""
    success_prob = _check_probability("success_prob", success_prob)
    _require_compass_labels(world, "compass")
    rows = [
        [_move(world.edges[node].get(label), node, success_prob) for label in COMPASS]
        for node in range(world.num_nodes)
    ]
    next_pose, prob = _table(rows)
    return MotionModel("compass", next_pose, prob, np.arange(world.num_nodes), COMPASS)


def oriented(
    world: TopologicalMap,
    turn_prob: float = 0.9,
    turn_stay_prob: float = 0.05,
    turn_back_prob: float = 0.05,
    forward_prob: float = 0.9,
) -> MotionModel:
    """turn_left, turn_right, forward over (cell, heading) poses; see the module docstring."""
    turn_prob = _check_probability("turn_prob", turn_prob)
    turn_stay_prob = _check_probability("turn_stay_prob", turn_stay_prob)
    turn_back_prob = _check_probability("turn_back_prob", turn_back_prob)
    forward_prob = _check_probability("forward_prob", forward_prob)
    total = turn_prob + turn_stay_prob + turn_back_prob
    if abs(total - 1.0) > 1e-9:
        raise ValueError(f"turn_prob + turn_stay_prob + turn_back_prob must be 1, got {total!r}")
    _require_compass_labels(world, "oriented")
    rows = []
    for node in range(world.num_nodes):
        for h, heading in enumerate(HEADINGS):
            pose = node * 4 + h

            def turn(delta: int, node: int = node, h: int = h, pose: int = pose):
                return [
                    (node * 4 + (h + delta) % 4, turn_prob),
                    (pose, turn_stay_prob),
                    (node * 4 + (h + 2) % 4, turn_back_prob),
                ]

            ahead = world.edges[node].get(heading)
            forward = _move(None if ahead is None else ahead * 4 + h, pose, forward_prob)
            rows.append([turn(-1), turn(+1), forward])
    next_pose, prob = _table(rows)
    pose_node = np.repeat(np.arange(world.num_nodes), 4)
    return MotionModel(
        "oriented", next_pose, prob, pose_node, ("turn_left", "turn_right", "forward"), 4
    )


def graph(world: TopologicalMap, success_prob: float = 0.9) -> MotionModel:
    """Action k: go to the k-th neighbour w.p. `success_prob`; the last action stays."""
    success_prob = _check_probability("success_prob", success_prob)
    neighbours = [world.neighbours(node) for node in range(world.num_nodes)]
    degree = max(len(near) for near in neighbours)
    rows = [
        [_move(near[k] if k < len(near) else None, node, success_prob) for k in range(degree)]
        + [[(node, 1.0)]]
        for node, near in enumerate(neighbours)
    ]
    next_pose, prob = _table(rows)
    names = tuple(f"to_neighbour_{k}" for k in range(degree)) + ("stay",)
    return MotionModel("graph", next_pose, prob, np.arange(world.num_nodes), names)


MOTIONS: dict[str, Callable[..., MotionModel]] = {
    "compass": compass,
    "oriented": oriented,
    "graph": graph,
}
