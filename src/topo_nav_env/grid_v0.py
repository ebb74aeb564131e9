"""# Grid

Robots on an n x n grid start on the bottom row and must reach the mirrored cells of the top row,
so the order of the team along the row is reversed and every two robots' paths cross. With the
default two robots this is the paper's Figs. 2-3: robot_0 starts bottom-left with its goal
top-right, robot_1 starts bottom-right with its goal top-left.

```
bca      robot_0: (2, 0) -> a (0, 2)
...      robot_1: (2, 2) -> b (0, 0)
021      robot_2: (2, 1) -> c (0, 1)   (num_robots = 3; the default 2 leaves out robot_2)
```

Robots take the bottom row from the outside in: robot_{2j} starts in column j, robot_{2j+1} in
column n-1-j; the goal of a robot starting in column c is (0, n-1-c). `routes(num_robots, size)`
gives the cells.

| | |
|---|---|
| Import | `from topo_nav_env import grid_v0` / `pettingzoo.make("parallel", "topo_nav/grid-v0")` |
| Agents | `robot_0` ... `robot_{N-1}`, N = `num_robots` (default 2, at most n and 8) |
| Actions | `Discrete(4)`: N, S, E, W |
| Observations | `MultiDiscrete([n*n] * N)`: every robot's cell (row-major, top row first) |
| Joint states / actions | (n*n)^N / 4^N: 16 / 16 for n = 2 and 81 / 16 for n = 3 (N = 2); 729 / 64 for n = 3, N = 3 |

## Dynamics
A move succeeds with probability `success_prob` (0.9) and otherwise leaves the robot where it is;
a move off the grid stays with probability 1.

## Rewards
Common to all robots: +20 on the step on which every robot is at its goal (the episode
terminates), -10 on every step on which two robots share a cell (it goes on), 0 otherwise.
Truncation after `max_cycles` (200) steps.

## Arguments
- `size` (3), `success_prob` (0.9), `num_robots` (2: from 2 to the smaller of `size` and 8);
- obs_type: 'pose' (default), 'one_hot' or 'coords', see TeamNavEnv;
- the common `max_cycles`, `goal_reward`, `collision_reward`, `swap_collision`, `step_reward`,
  `gamma`, `render_mode` of `topo_nav_env.core.TeamNavEnv` (the rule: `topo_nav_env.rules`).
"""

from __future__ import annotations

from pettingzoo.utils.conversions import parallel_to_aec

from topo_nav_env.checks import check_int
from topo_nav_env.core import TeamNavEnv, World
from topo_nav_env.maps import TopologicalMap
from topo_nav_env.motion import compass
from topo_nav_env.topo_v0 import check_num_robots

Cell = tuple[int, int]


def _checked_size(size: int) -> int:
    n = check_int("size", size)
    if n < 2:
        raise ValueError(f"size must be at least 2 (the robots need distinct corners), got {size}")
    return n


def routes(num_robots: int = 2, size: int = 3) -> tuple[tuple[Cell, ...], tuple[Cell, ...]]:
    """The start and goal cells ``(row, col)`` of each robot (see the module docstring)."""
    n = _checked_size(size)
    count = check_num_robots(num_robots, n, f"one per cell of the bottom row of the {n}x{n} grid")
    columns = [k // 2 if k % 2 == 0 else n - 1 - k // 2 for k in range(count)]
    return tuple((n - 1, c) for c in columns), tuple((0, n - 1 - c) for c in columns)


class raw_env(TeamNavEnv):
    metadata = {**TeamNavEnv.metadata, "name": "grid_v0"}

    def __init__(
        self, size: int = 3, success_prob: float = 0.9, num_robots: int = 2, **kwargs
    ) -> None:
        self.start_cells, self.goal_cells = routes(num_robots, size)
        self.size = _checked_size(size)
        self.success_prob = success_prob
        super().__init__(**kwargs)

    def _build_world(self) -> World:
        n = self.size
        grid = TopologicalMap.grid(n)
        starts = tuple(grid.resolve(cell) for cell in self.start_cells)
        goals = tuple(grid.resolve(cell) for cell in self.goal_cells)
        key = ("grid", n, self.success_prob, len(starts))
        return World(grid, compass(grid, self.success_prob), starts, goals, key)


def parallel_env(**kwargs) -> raw_env:
    return raw_env(**kwargs)


def env(**kwargs):
    return parallel_to_aec(raw_env(**kwargs))
