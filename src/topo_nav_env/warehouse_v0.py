"""# Warehouse

Two to 64 robots in a shelf-and-aisle warehouse. Single-width aisles run east-west between the
shelf rows; a cross aisle two cells wide runs north-south through the middle of them. The west end
of every aisle is a pick station, the east end a storage bay. Robots work in pairs, one pair per
aisle: one robot takes goods from its pick station to the storage bay of its aisle while the other
brings goods from that bay to the pick station. The two meet head-on in the aisle, where there is
no room to pass: one of them must give way into the cross aisle, and every pair must agree on who
does without communicating, while the other pairs use the same cross aisle.

```
##########
#0......1#    aisle 0   robot_0: pick station (1, 1) -> storage bay (1, 8)
####..####              robot_1: storage bay (1, 8) -> pick station (1, 1)
#2......3#    aisle 1   robot_2, robot_3 likewise in row 3
####..####
#4......5#    aisle 2   robot_4, robot_5 in row 5
####..####
#6......7#    aisle 3   robot_6, robot_7 in row 7
##########
```

The digits are the start cells (for N robots, robots 0..N-1 take part; the default map is the
same for every N up to 8). With an odd N the last robot has no partner, so the last three form a
chain instead: robot_{N-2} carries on to the pick station of the next aisle, where robot_{N-1}
starts, and robot_{N-1} goes to that aisle's storage bay. For N = 3: robot_0 (1, 1) -> (1, 8),
robot_1 (1, 8) -> (3, 1), robot_2 (3, 1) -> (3, 8); robot_1 meets robot_0 head-on in aisle 0 and
robot_2 in aisle 1. `routes(num_robots, aisles)` gives the starts and goals, `layout(aisles)` the
map text.

Fleets take more aisles, at most two robots an aisle: ``parallel_env(num_robots=N,
aisles=N // 2)`` (``(N + 1) // 2`` for an odd N) for up to 64 robots, each pair in its own aisle
as above (robot_2k and robot_2k+1 in row 2k + 1) and all sharing the one cross aisle. With 32
robots on 16 aisles: 158 cells, 158^32 joint states (a Python int, beyond int64: see
`topo_nav_env.core`); the env steps from the per-robot motion rows, at a cost that grows as N.

| | |
|---|---|
| Import | `from topo_nav_env import warehouse_v0` / `pettingzoo.make("parallel", "topo_nav/warehouse-v0")` |
| Agents | `robot_0` ... `robot_{N-1}`, N = `num_robots` (2 to 64, at most two per aisle; default 2) |
| Actions | `Discrete(4)`: N, S, E, W |
| Observations | `MultiDiscrete([cells] * N)`, 38 cells on the default map: every robot's cell (row-major order of the free cells, top row first) |
| Joint states / actions | cells^N / 4^N; on the default map 1,444 / 16 for N = 2, 54,872 / 64 for N = 3, 2,085,136 / 256 for N = 4 |

## Dynamics
As in `grid_v0`: a move succeeds with probability `success_prob` (0.9) and otherwise leaves the
robot where it is; a move into a shelf or wall stays with probability 1.

## Rewards
Common to all robots: +20 on the step on which every robot is at its goal (the episode
terminates), -10 on every step on which two robots end on one cell or trade cells (it goes on),
0 otherwise. Counting the trade (`swap_collision`, off in the other worlds) is on by default here:
two robots in a single-width aisle must not pass through each other. Truncation after `max_cycles`
(200) steps.

## Arguments
- `num_robots` (2): 2 to 64, at most two per aisle (``aisles >= ceil(num_robots / 2)``);
- `aisles` (4, at least 2) and `aisle_length` (3: cells of each aisle on either side of the cross
  aisle) shape the map: `aisles * (2 * aisle_length + 2) + 2 * (aisles - 1)` free cells;
- `success_prob` (0.9);
- obs_type: 'pose' (default), 'one_hot' or 'coords', see TeamNavEnv;
- `swap_collision` (True, see Rewards) and the common `max_cycles`, `goal_reward`,
  `collision_reward`, `step_reward`, `gamma`, `render_mode` of `topo_nav_env.core.TeamNavEnv`
  (the rule: `topo_nav_env.rules`).
"""

from __future__ import annotations

from pettingzoo.utils.conversions import parallel_to_aec

from topo_nav_env.checks import check_int
from topo_nav_env.core import TeamNavEnv, World
from topo_nav_env.maps import TopologicalMap
from topo_nav_env.motion import compass
from topo_nav_env.topo_v0 import check_num_robots

Cell = tuple[int, int]


def _checked_shape(aisles: int, aisle_length: int) -> tuple[int, int]:
    aisles = check_int("aisles", aisles)
    if aisles < 2:
        raise ValueError(
            "aisles must be at least 2 (robots pass each other in the cross aisle between two "
            f"aisles), got {aisles}"
        )
    return aisles, check_int("aisle_length", aisle_length)


def layout(aisles: int = 4, aisle_length: int = 3) -> str:
    """The ASCII map: `aisles` aisle rows, shelf rows between them, the cross aisle in the middle."""
    aisles, aisle_length = _checked_shape(aisles, aisle_length)
    aisle = "#" + "." * (2 * aisle_length + 2) + "#"
    shelf = "#" * (aisle_length + 1) + ".." + "#" * (aisle_length + 1)
    rows = [aisle if row % 2 == 0 else shelf for row in range(2 * aisles - 1)]
    return "\n".join(["#" * len(aisle), *rows, "#" * len(aisle)])


def routes(
    num_robots: int = 2, aisles: int = 4, aisle_length: int = 3
) -> tuple[tuple[Cell, ...], tuple[Cell, ...]]:
    """The default start and goal cells ``(row, col)`` of each robot (see the module docstring)."""
    aisles, aisle_length = _checked_shape(aisles, aisle_length)
    why = f"two per aisle of {aisles} aisles: give aisles >= ceil(num_robots / 2)"
    num_robots = check_num_robots(num_robots, 2 * aisles, why)

    def station(aisle: int) -> Cell:
        return (2 * aisle + 1, 1)

    def bay(aisle: int) -> Cell:
        return (2 * aisle + 1, 2 * aisle_length + 2)

    starts: list[Cell] = []
    goals: list[Cell] = []
    for aisle in range(num_robots // 2):
        starts += [station(aisle), bay(aisle)]
        goals += [bay(aisle), station(aisle)]
    if num_robots % 2:
        nxt = num_robots // 2
        goals[-1] = station(nxt)
        starts.append(station(nxt))
        goals.append(bay(nxt))
    return tuple(starts), tuple(goals)


class raw_env(TeamNavEnv):
    metadata = {**TeamNavEnv.metadata, "name": "warehouse_v0"}

    def __init__(
        self,
        num_robots: int = 2,
        aisles: int = 4,
        aisle_length: int = 3,
        success_prob: float = 0.9,
        swap_collision: bool = True,
        **kwargs,
    ) -> None:
        self.start_cells, self.goal_cells = routes(num_robots, aisles, aisle_length)
        self.aisles, self.aisle_length = _checked_shape(aisles, aisle_length)
        self.success_prob = success_prob
        super().__init__(swap_collision=swap_collision, **kwargs)

    def _build_world(self) -> World:
        warehouse = TopologicalMap.from_ascii(layout(self.aisles, self.aisle_length))
        starts = tuple(warehouse.resolve(cell) for cell in self.start_cells)
        goals = tuple(warehouse.resolve(cell) for cell in self.goal_cells)
        key = ("warehouse", self.aisles, self.aisle_length, self.success_prob, len(starts))
        return World(warehouse, compass(warehouse, self.success_prob), starts, goals, key)


def parallel_env(**kwargs) -> raw_env:
    return raw_env(**kwargs)


def env(**kwargs):
    return parallel_to_aec(raw_env(**kwargs))
