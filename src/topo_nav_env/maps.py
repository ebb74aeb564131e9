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

A map may come from an untrusted file, so the builders check `MapLimits` (bytes of the text,
nodes, line length, moves) as they read, before anything grows beyond them: a map over a cap is
a ValueError naming the cap, found in time and memory proportional to the input. Pass a
``MapLimits(...)`` of your own (``limits=``; `topo_nav_env.topo_v0`'s ``map_limits``) for a
bigger map; a world's env costs about 5 KB a node with four moves, more with more.
"""

from __future__ import annotations

import io
import string
from collections import deque
from collections.abc import Hashable, Iterable, Mapping
from dataclasses import dataclass, field, fields
from typing import Any

from topo_nav_env.checks import check_int

COMPASS = ("N", "S", "E", "W")
_COMPASS_STEP = {"N": (-1, 0), "S": (1, 0), "E": (0, 1), "W": (0, -1)}
_START_LETTERS = string.ascii_uppercase
_GOAL_LETTERS = string.ascii_lowercase


@dataclass(frozen=True)
class MapLimits:
    """The caps the map builders check (each a positive int; a ValueError naming the one a map
    exceeds).

    Attributes:
        max_bytes: characters of an ASCII map's text (bytes of a map file, `topo_nav.registry`).
        max_nodes: nodes (free cells of an ASCII map, names of a graph).
        max_line_length: characters of one line of an ASCII map.
        max_moves: nodes x (the largest degree + 1) of a graph: the rows of its graph motion
            (a move to each neighbour and stay, for every node), what its env's size grows with.
    """

    max_bytes: int = 16 * 2**20
    max_nodes: int = 100_000
    max_line_length: int = 10_000
    max_moves: int = 500_000

    def __post_init__(self) -> None:
        for f in fields(self):
            object.__setattr__(
                self, f.name, check_int(f"MapLimits.{f.name}", getattr(self, f.name))
            )

    def exceeded(self, name: str, what: str) -> ValueError:
        """The error of a map that has `what` (e.g. ``"2,000 nodes"``), over cap `name`."""
        return ValueError(
            f"the map has {what}, over its cap {name}={getattr(self, name):,} "
            "(topo_nav_env.maps.MapLimits)"
        )


DEFAULT_LIMITS = MapLimits()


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
    def grid(
        cls, rows: int, cols: int | None = None, limits: MapLimits = DEFAULT_LIMITS
    ) -> TopologicalMap:
        """A full ``rows x cols`` grid (square when `cols` is omitted), of at most
        ``limits.max_nodes`` nodes."""
        cols = rows if cols is None else cols
        rows, cols = check_int("grid rows", rows), check_int("grid cols", cols)
        if rows * cols > limits.max_nodes:
            raise limits.exceeded("max_nodes", f"{rows * cols:,} nodes")
        text = "\n".join("." * cols for _ in range(rows))
        return cls.from_ascii(text, MapLimits(len(text), rows * cols, cols, limits.max_moves))

    @classmethod
    def from_ascii(cls, text: str, limits: MapLimits = DEFAULT_LIMITS) -> TopologicalMap:
        """Parse a map: ``#`` wall, ``.`` free, ``A``/``a`` start/goal of robot 0, and so on.

        Line by line, in memory proportional to the text and the nodes: a text over
        ``limits.max_bytes`` characters, a line over ``limits.max_line_length`` or more than
        ``limits.max_nodes`` free cells is a ValueError naming the cap, raised as soon as seen.
        Blank lines around the map are layout; a blank line inside it is a row of walls; short
        lines end in walls.
        """
        if len(text) > limits.max_bytes:
            raise limits.exceeded("max_bytes", f"{len(text):,} characters")
        cells: list[tuple[int, int]] = []
        starts: dict[int, int] = {}
        goals: dict[int, int] = {}
        top = bottom = -1  # the first and last line that is not blank
        width = 0
        for r, line in enumerate(io.StringIO(text, newline=None)):
            line = line.rstrip()
            if len(line) > limits.max_line_length:
                raise limits.exceeded(
                    "max_line_length", f"{len(line):,} characters on line {r + 1}"
                )
            if not line:
                continue
            top = r if top < 0 else top
            bottom, width = r, max(width, len(line))
            for c, char in enumerate(line):
                if char in "# ":
                    continue
                if len(cells) == limits.max_nodes:
                    raise limits.exceeded("max_nodes", f"more than {limits.max_nodes:,} free cells")
                node = len(cells)
                cells.append((r - top, c))
                if char == ".":
                    continue
                if char in _START_LETTERS:
                    marks, robot = starts, _START_LETTERS.index(char)
                elif char in _GOAL_LETTERS:
                    marks, robot = goals, _GOAL_LETTERS.index(char)
                else:
                    raise ValueError(
                        f"unknown map character {char!r} at row {r - top}, column {c} "
                        "(use '#' wall, '.' free, A-Z start, a-z goal)"
                    )
                if robot in marks:
                    raise ValueError(
                        f"letter {char!r} appears twice (again at row {r - top}, col {c})"
                    )
                marks[robot] = node
        if top < 0:
            raise ValueError("the ASCII map is empty")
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
            shape=(bottom - top + 1, width),
            starts=starts,
            goals=goals,
        )

    @classmethod
    def from_adjacency(
        cls, adjacency: Mapping[Hashable, Iterable[Hashable]], limits: MapLimits = DEFAULT_LIMITS
    ) -> TopologicalMap:
        """A graph map from ``{node: neighbours}``; edges are made undirected. More than
        ``limits.max_nodes`` nodes or ``limits.max_moves`` moves (nodes x (largest degree + 1))
        is a ValueError naming the cap, raised as soon as the adjacency shows it."""
        if len(adjacency) > limits.max_nodes:
            raise limits.exceeded("max_nodes", f"{len(adjacency):,} nodes")
        neighbours: dict[Hashable, set[Hashable]] = {}
        degree = 0
        for node, near in adjacency.items():
            if isinstance(near, str | bytes) or not isinstance(near, Iterable):
                raise ValueError(
                    f"the neighbours of node {node!r} must be a list of node names, got {near!r}"
                    + (" (a string is not split into names)" if isinstance(near, str) else "")
                )
            neighbours.setdefault(node, set())
            for other in near:
                _check_name(other, node)
                if other == node:
                    continue
                neighbours[node].add(other)
                neighbours.setdefault(other, set()).add(node)
                degree = max(degree, len(neighbours[node]), len(neighbours[other]))
                if len(neighbours) * (degree + 1) > limits.max_moves:
                    moves = f"{len(neighbours):,} nodes of up to {degree:,} neighbours (or more)"
                    raise limits.exceeded("max_moves", moves)
            if len(neighbours) > limits.max_nodes:
                raise limits.exceeded("max_nodes", f"more than {limits.max_nodes:,} nodes")
        names = _sorted_names(neighbours)
        index = {name: i for i, name in enumerate(names)}
        edges: tuple[Mapping[Hashable, int], ...] = tuple(
            {k: index[other] for k, other in enumerate(_sorted_names(neighbours[name]))}
            for name in names
        )
        return cls(edges=edges, names=tuple(names))

    @classmethod
    def from_networkx(cls, graph, limits: MapLimits = DEFAULT_LIMITS) -> TopologicalMap:
        """A graph map from a networkx graph (directed graphs are made undirected), within
        `limits` as `from_adjacency`."""
        if len(graph) > limits.max_nodes:
            raise limits.exceeded("max_nodes", f"{len(graph):,} nodes")
        adjacency = {node: list(graph.neighbors(node)) for node in graph.nodes}
        return cls.from_adjacency(adjacency, limits)


def _check_name(value: Any, node: Hashable) -> None:
    """A ValueError naming `node` unless its neighbour `value` can name a node (hashable)."""
    try:
        hash(value)
    except TypeError:
        raise ValueError(
            f"node {node!r:.40} lists {value!r:.40} as a neighbour, which is not a node name"
        ) from None


def _sorted_names(names: Iterable[Hashable]) -> list[Hashable]:
    # Any: node names need not be comparable with each other; sorted() finds out (TypeError)
    items: list[Any] = list(names)
    try:
        return sorted(items)
    except TypeError:
        return sorted(items, key=repr)
