"""# Topological map

N robots on any topological map: an ASCII grid map, an adjacency dict, a networkx graph or a
`TopologicalMap`. With no map, a ring of eight places (like the paper's Fig. 1) where every robot
must go to the opposite place: all can go clockwise or all anticlockwise, and a team that mixes the
two meets head-on.

```
  0 - 1 - 2            num_robots = 2 (default): robot_0 0 -> 4, robot_1 4 -> 0
  |       |            num_robots = 3: 0 -> 4, 2 -> 6, 5 -> 1
  7       3            num_robots = 4: 0 -> 4, 2 -> 6, 4 -> 0, 6 -> 2
  |       |
  6 - 5 - 4            robot_k starts at 8k // N and goes 4 places on (`ring_routes`)
```

| | |
|---|---|
| Import | `from topo_nav_env import topo_v0` / `pettingzoo.make("parallel", "topo_nav/topo-v0")` |
| Agents | `robot_0` ... `robot_{N-1}`, one per start |
| Actions | graph motion: `Discrete(max_degree + 1)`, "go to my k-th neighbour" then "stay"; compass motion (ASCII maps): N, S, E, W; oriented: turn_left, turn_right, forward |
| Observations | `MultiDiscrete([poses] * N)`: every robot's pose |
| Joint states / actions | poses^N / actions^N; the ring: 64 / 9 (N = 2), 512 / 27 (N = 3), 4,096 / 81 (N = 4) |

## Arguments
- `world_map`: the map (default: the ring above). Graph nodes are ordered by name; grid nodes in
  row-major order of the free cells.
- `starts`, `goals`: one node name per robot (`(row, col)` on ASCII maps). For an ASCII map with
  letters (A/a for robot 0, B/b for robot 1, ...) they may be omitted.
- `num_robots`: on the ring, 2 (default) to 4 robots in the layout above (at most one robot in
  two places, so the team can move round); with a map or starts of one's own, a check that they
  define that many robots.
- `map_limits`: the caps a map given as text, adjacency or graph is built within
  (`topo_nav_env.maps.MapLimits`: 16 MiB of text, 100,000 nodes, lines of 10,000 characters,
  500,000 graph moves, nodes x (largest degree + 1)); a map over one is a ValueError naming it.
- `motion`: "graph", "compass" or "oriented" (default: compass for ASCII maps, graph otherwise);
  `success_prob` (0.9) for graph and compass moves; `start_headings` for oriented motion.
- obs_type: 'pose' (default), 'one_hot' or 'coords', see TeamNavEnv.
- the common arguments of `topo_nav_env.core.TeamNavEnv` (`max_cycles`, rewards, `render_mode`, ...).
"""

from __future__ import annotations

from collections.abc import Hashable, Mapping, Sequence

from pettingzoo.utils.conversions import parallel_to_aec

from topo_nav_env.checks import check_int
from topo_nav_env.core import TeamNavEnv, World
from topo_nav_env.maps import DEFAULT_LIMITS, MapLimits, TopologicalMap
from topo_nav_env.maze_v0 import lettered_goals, start_poses
from topo_nav_env.motion import MOTIONS

MAX_ROBOTS = 64  # the largest team tested (worlds step from the per-robot tables: O(N) a step)
RING = {k: [(k + 1) % 8] for k in range(8)}
RING_MAX_ROBOTS = 4


def check_num_robots(value, limit: int = MAX_ROBOTS, why: str = "") -> int:
    """`value` as an int from 2 to `limit` (`why`: the world's reason) and to `MAX_ROBOTS`, else a
    ValueError naming num_robots and the bound."""
    count = check_int("num_robots", value)
    most, why = (limit, why) if limit < MAX_ROBOTS else (MAX_ROBOTS, "the largest team supported")
    if not 2 <= count <= most:
        raise ValueError(f"num_robots must be between 2 and {most} ({why}), got {value!r}")
    return count


def ring_routes(num_robots: int = 2) -> tuple[tuple[int, ...], tuple[int, ...]]:
    """Starts and goals on the ring: robot_k from place ``8k // N`` to the place opposite."""
    count = check_num_robots(num_robots, RING_MAX_ROBOTS, "one robot in two places of the ring")
    starts = tuple(8 * k // count for k in range(count))
    return starts, tuple((s + 4) % 8 for s in starts)


def as_map(world_map, limits: MapLimits = DEFAULT_LIMITS) -> TopologicalMap:
    """A `TopologicalMap` from ASCII text, an adjacency mapping or a networkx graph, built within
    `limits` (`topo_nav_env.maps.MapLimits`)."""
    if isinstance(world_map, TopologicalMap):
        return world_map
    if isinstance(world_map, str):
        return TopologicalMap.from_ascii(world_map, limits)
    if isinstance(world_map, Mapping):
        return TopologicalMap.from_adjacency(world_map, limits)
    if hasattr(world_map, "neighbors") and hasattr(world_map, "nodes"):
        return TopologicalMap.from_networkx(world_map, limits)
    raise TypeError(
        "world_map must be ASCII text, an adjacency dict, a networkx graph or a TopologicalMap, "
        f"got {type(world_map).__name__}"
    )


class raw_env(TeamNavEnv):
    metadata = {**TeamNavEnv.metadata, "name": "topo_v0"}

    def __init__(
        self,
        world_map: str | Mapping | TopologicalMap | None = None,
        starts: Sequence[Hashable] | None = None,
        goals: Sequence[Hashable] | None = None,
        motion: str | None = None,
        success_prob: float = 0.9,
        start_headings: Sequence[str] | None = None,
        num_robots: int | None = None,
        map_limits: MapLimits = DEFAULT_LIMITS,
        **kwargs,
    ) -> None:
        if world_map is None:
            world_map = RING
            ring_starts, ring_goals = ring_routes(2 if num_robots is None else num_robots)
            starts = ring_starts if starts is None else starts
            goals = ring_goals if goals is None else goals
        if num_robots is not None:
            num_robots = check_num_robots(num_robots)
        self.expected_robots = num_robots
        self.topology = as_map(world_map, map_limits)
        if motion is None:
            motion = "graph" if self.topology.cells is None else "compass"
        if motion not in MOTIONS:
            raise ValueError(f"motion must be one of {sorted(MOTIONS)}, got {motion!r}")
        self.motion_kind = motion
        self.success_prob = success_prob
        self.starts, self.goals, self.start_headings = starts, goals, start_headings
        super().__init__(**kwargs)

    def _build_world(self) -> World:
        topology, starts, given_goals = self.topology, self.starts, self.goals
        if (starts is None) != (given_goals is None):
            raise ValueError("give both starts and goals, or neither (to use the map's letters)")
        if starts is None or given_goals is None:  # (both, after the check above)
            goals = lettered_goals(topology)
            start_nodes = tuple(topology.starts[r] for r in range(len(goals)))
        else:
            start_nodes = tuple(topology.resolve(s) for s in starts)
            goals = tuple(topology.resolve(g) for g in given_goals)
        if self.expected_robots not in (None, len(start_nodes)):
            raise ValueError(
                f"num_robots={self.expected_robots} but the map and starts define "
                f"{len(start_nodes)} robots"
            )
        if self.motion_kind == "oriented":
            headings = self.start_headings or ("N",) * len(start_nodes)
            motion = MOTIONS["oriented"](topology)
            lettered = TopologicalMap(
                topology.edges,
                topology.names,
                topology.cells,
                topology.shape,
                dict(enumerate(start_nodes)),
                dict(enumerate(goals)),
            )
            poses = start_poses(lettered, headings)
        else:
            motion = MOTIONS[self.motion_kind](topology, self.success_prob)
            poses = start_nodes
        key = ("topo", topology.key(), self.motion_kind, self.success_prob, poses, goals)
        return World(topology, motion, poses, goals, key)


def parallel_env(**kwargs) -> raw_env:
    return raw_env(**kwargs)


def env(**kwargs):
    return parallel_to_aec(raw_env(**kwargs))
