"""Topological maps: locations (nodes) joined by labelled directed edges.

A `TopologicalMap` is the first stage of the pipeline: it knows where a robot can be and where each
labelled move leads, nothing about probabilities or robots. Builders cover the usual sources:

- `TopologicalMap.grid(rows, cols)`: a full grid, edges labelled ``"N" "S" "E" "W"``;
- `TopologicalMap.from_ascii(text)`: ``#`` wall, ``.`` free; an upper-case letter marks a robot's
  start (``A`` robot 0, ``B`` robot 1, ...) and the lower-case letter its goal;
- `TopologicalMap.from_adjacency(adj)` and `TopologicalMap.from_networkx(graph)`: any graph; the
  edge to a node's k-th neighbour (in sorted order) is labelled ``k``.

Node index is the row-major order of the free cells, top (north) row first, for grid maps, and the
sorted order of the node names for graphs.
"""

from __future__ import annotations

import string
from collections import deque
from collections.abc import Hashable, Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

COMPASS = ("N", "S", "E", "W")
_COMPASS_STEP = {"N": (-1, 0), "S": (1, 0), "E": (0, 1), "W": (0, -1)}
_START_LETTERS = string.ascii_uppercase
_GOAL_LETTERS = string.ascii_lowercase


@dataclass(frozen=True)
class TopologicalMap:
    """Nodes and labelled directed edges, with optional grid geometry for rendering.

    Attributes:
        edges: ``edges[node]`` maps an edge label to the neighbour it leads to.
        names: a printable name per node (``(row, col)`` for grid maps).
        cells: ``(row, col)`` of each node on a grid map, else ``None``.
        shape: ``(rows, cols)`` of the grid, else ``None``.
        starts: robot index -> start node, from ASCII letters (may be empty).
        goals: robot index -> goal node, from ASCII letters (may be empty).
    """

    edges: tuple[Mapping[Hashable, int], ...]
    names: tuple[Hashable, ...]
    cells: tuple[tuple[int, int], ...] | None = None
    shape: tuple[int, int] | None = None
    starts: Mapping[int, int] = field(default_factory=dict)
    goals: Mapping[int, int] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not self.edges:
            raise ValueError("a topological map needs at least one node")
        if len(self.names) != len(self.edges):
            raise ValueError(f"{len(self.names)} names for {len(self.edges)} nodes")
        for node, out in enumerate(self.edges):
            for label, target in out.items():
                if not 0 <= target < len(self.edges):
                    raise ValueError(
                        f"edge {label!r} of node {self.names[node]!r} leads to unknown node {target}"
                    )

    @property
    def num_nodes(self) -> int:
        return len(self.edges)

    def key(self) -> tuple:
        """A hashable identity of the map (equal maps, equal keys)."""
        edges = tuple(tuple(sorted(out.items(), key=repr)) for out in self.edges)
        return (edges, self.names, self.cells, self.shape)

    def resolve(self, node) -> int:
        """The index of a node given by name (``(row, col)`` on grid maps)."""
        if isinstance(node, list):
            node = tuple(node)
        try:
            return self.names.index(node)
        except ValueError:
            where = "a wall or outside the map" if self.cells is not None else "not in the map"
            raise ValueError(f"node {node!r} is {where}") from None

    def neighbours(self, node: int) -> list[int]:
        """Distinct nodes reachable from `node` in one move, in label order."""
        return list(dict.fromkeys(t for t in self.edges[node].values() if t != node))

    def distances_from(self, node: int) -> list[int | None]:
        """Breadth-first move counts from `node` (``None`` where unreachable)."""
        dist: list[int | None] = [None] * self.num_nodes
        dist[node] = 0
        queue = deque([(node, 0)])  # (node, its distance)
        while queue:
            here, steps = queue.popleft()
            for there in self.edges[here].values():
                if dist[there] is None:
                    dist[there] = steps + 1
                    queue.append((there, steps + 1))
        return dist

    # ------------------------------------------------------------------ builders
    @classmethod
    def grid(cls, rows: int, cols: int | None = None) -> TopologicalMap:
        """A full ``rows x cols`` grid (square when `cols` is omitted)."""
        cols = rows if cols is None else cols
        for name, value in (("rows", rows), ("cols", cols)):
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"grid {name} must be a positive integer, got {value!r}")
        return cls.from_ascii("\n".join("." * cols for _ in range(rows)))

    @classmethod
    def from_ascii(cls, text: str) -> TopologicalMap:
        """Parse a map: ``#`` wall, ``.`` free, ``A``/``a`` start/goal of robot 0, and so on."""
        lines = [line.rstrip() for line in text.splitlines()]
        # blank lines around the map are layout; a blank line inside it is a row of walls
        while lines and not lines[0]:
            lines.pop(0)
        while lines and not lines[-1]:
            lines.pop()
        if not lines:
            raise ValueError("the ASCII map is empty")
        width = max(len(line) for line in lines)
        cells: list[tuple[int, int]] = []
        starts: dict[int, int] = {}
        goals: dict[int, int] = {}
        for r, line in enumerate(lines):
            for c, char in enumerate(line.ljust(width, "#")):
                if char in "# ":
                    continue
                node = len(cells)
                cells.append((r, c))
                if char == ".":
                    continue
                if char in _START_LETTERS:
                    marks, robot = starts, _START_LETTERS.index(char)
                elif char in _GOAL_LETTERS:
                    marks, robot = goals, _GOAL_LETTERS.index(char)
                else:
                    raise ValueError(
                        f"unknown map character {char!r} at row {r}, column {c} "
                        "(use '#' wall, '.' free, A-Z start, a-z goal)"
                    )
                if robot in marks:
                    raise ValueError(f"letter {char!r} appears twice (again at row {r}, col {c})")
                marks[robot] = node
        if not cells:
            raise ValueError("the ASCII map has no free cell")
        index = {cell: i for i, cell in enumerate(cells)}
        edges: list[Mapping[Hashable, int]] = []
        for r, c in cells:
            out: dict[Hashable, int] = {}
            for label in COMPASS:
                dr, dc = _COMPASS_STEP[label]
                target = index.get((r + dr, c + dc))
                if target is not None:
                    out[label] = target
            edges.append(out)
        return cls(
            edges=tuple(edges),
            names=tuple(cells),
            cells=tuple(cells),
            shape=(len(lines), width),
            starts=starts,
            goals=goals,
        )

    @classmethod
    def from_adjacency(cls, adjacency: Mapping[Hashable, Iterable[Hashable]]) -> TopologicalMap:
        """A graph map from ``{node: neighbours}``; edges are made undirected."""
        neighbours: dict[Hashable, set[Hashable]] = {}
        for node, near in adjacency.items():
            if isinstance(near, str | bytes) or not isinstance(near, Iterable):
                raise ValueError(
                    f"the neighbours of node {node!r} must be a list of node names, got {near!r}"
                    + (" (a string is not split into names)" if isinstance(near, str) else "")
                )
            neighbours.setdefault(node, set())
            for other in near:
                if other == node:
                    continue
                neighbours[node].add(other)
                neighbours.setdefault(other, set()).add(node)
        names = _sorted_names(neighbours)
        index = {name: i for i, name in enumerate(names)}
        edges: tuple[Mapping[Hashable, int], ...] = tuple(
            {k: index[other] for k, other in enumerate(_sorted_names(neighbours[name]))}
            for name in names
        )
        return cls(edges=edges, names=tuple(names))

    @classmethod
    def from_networkx(cls, graph) -> TopologicalMap:
        """A graph map from a networkx graph (directed graphs are made undirected)."""
        return cls.from_adjacency({node: list(graph.neighbors(node)) for node in graph.nodes})


def _sorted_names(names: Iterable[Hashable]) -> list[Hashable]:
    # Any: node names need not be comparable with each other; sorted() finds out (TypeError)
    items: list[Any] = list(names)
    try:
        return sorted(items)
    except TypeError:
        return sorted(items, key=repr)
