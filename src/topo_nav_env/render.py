"""Frames of a team on a map: ANSI text and RGB arrays (numpy only).

Text: ``#`` wall, ``.`` free, a robot is its digit (robots 10-35 the letters ``A``-``Z``, later
ones ``@``), ``*`` marks robots sharing a node, and the goal of robot k is the letter ``a + k``
(``+`` from robot 26 on) while no robot stands on it: one character a cell, whatever the team.
Headings, when robots have them, follow on a legend line. Graph maps without grid cells list their nodes one per line; their RGB
frame places nodes on a circle.
"""

from __future__ import annotations

import string
from collections.abc import Sequence

import numpy as np

from topo_nav_env.maps import TopologicalMap
from topo_nav_env.motion import HEADINGS

CELL = 16
_PALETTE = np.array(
    [[220, 50, 47], [38, 139, 210], [133, 153, 0], [211, 54, 130], [181, 137, 0], [42, 161, 152]],
    dtype=np.uint8,
)
_WALL, _FREE = np.uint8(40), np.uint8(235)
ROBOT_MARKS = string.digits + string.ascii_uppercase
GOAL_MARKS = string.ascii_lowercase


def _mark(marks: str, k: int, beyond: str) -> str:
    return marks[k] if k < len(marks) else beyond


def _colour(robot: int) -> np.ndarray:
    return _PALETTE[robot % len(_PALETTE)]


def ansi_frame(
    world: TopologicalMap,
    nodes: Sequence[int],
    goals: Sequence[int],
    headings: Sequence[int] | None = None,
) -> str:
    """The map as text with robots at `nodes` (one per robot) and their `goals`."""
    marks: dict[int, str] = {}
    for robot, goal in enumerate(goals):
        marks[goal] = _mark(GOAL_MARKS, robot, "+")
    occupants: dict[int, list[int]] = {}
    for robot, node in enumerate(nodes):
        occupants.setdefault(node, []).append(robot)
    for node, robots in occupants.items():
        marks[node] = _mark(ROBOT_MARKS, robots[0], "@") if len(robots) == 1 else "*"

    if world.cells is None:
        lines = [
            f"{world.names[node]!s:>8} {marks.get(node, '.')}" for node in range(world.num_nodes)
        ]
    else:
        assert world.shape is not None  # grid maps carry their shape with their cells
        rows, cols = world.shape
        grid = [["#"] * cols for _ in range(rows)]
        for node, (r, c) in enumerate(world.cells):
            grid[r][c] = marks.get(node, ".")
        lines = ["".join(row) for row in grid]
    if headings is not None:
        lines.append("  ".join(f"{k}:{HEADINGS[h]}" for k, h in enumerate(headings)))
    return "\n".join(lines) + "\n"


def _node_boxes(world: TopologicalMap) -> tuple[np.ndarray, tuple[int, int]]:
    """Top-left pixel of each node's box and the image size."""
    if world.cells is not None:
        assert world.shape is not None  # grid maps carry their shape with their cells
        return np.asarray(world.cells) * CELL, (world.shape[0] * CELL, world.shape[1] * CELL)
    n = world.num_nodes
    radius = max(2.0 * CELL, n * CELL / np.pi)
    angle = 2 * np.pi * np.arange(n) / n
    centre = radius + CELL
    rc = np.stack([centre - radius * np.cos(angle), centre + radius * np.sin(angle)], axis=1)
    size = int(2 * centre + CELL)
    return rc.astype(int), (size, size)


def rgb_frame(
    world: TopologicalMap,
    nodes: Sequence[int],
    goals: Sequence[int],
    headings: Sequence[int] | None = None,
) -> np.ndarray:
    """An (H, W, 3) uint8 image: free cells light, goals tinted, robots as coloured squares."""
    boxes, (height, width) = _node_boxes(world)
    image = np.full((height, width, 3), _WALL if world.cells is not None else _FREE, np.uint8)
    if world.cells is None:
        for node in range(world.num_nodes):
            for other in world.neighbours(node):
                a, b = boxes[node] + CELL // 2, boxes[other] + CELL // 2
                t = np.linspace(0, 1, 2 * CELL * world.num_nodes)[:, None]
                r, c = np.round(a + t * (b - a)).astype(int).T
                image[r, c] = 150
    for r, c in boxes:
        image[r + 1 : r + CELL - 1, c + 1 : c + CELL - 1] = _FREE
    for robot, goal in enumerate(goals):
        r, c = boxes[goal]
        image[r + 1 : r + CELL - 1, c + 1 : c + CELL - 1] = 255 - (255 - _colour(robot)) // 3
    for robot, node in enumerate(nodes):
        r, c = boxes[node]
        inset = 3 + 2 * robot
        if inset >= CELL // 2:
            inset = 3
        image[r + inset : r + CELL - inset, c + inset : c + CELL - inset] = _colour(robot)
        if headings is not None:
            dr, dc = ((-1, 0), (0, 1), (1, 0), (0, -1))[headings[robot]]
            mid = CELL // 2
            for k in range(2, mid):
                image[r + mid + dr * k, c + mid + dc * k] = 0
    return image
