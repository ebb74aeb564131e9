"""# Grid

Two robots on an n x n grid must swap sides (the paper's Figs. 2-3): robot_0 starts bottom-left
with its goal top-right, robot_1 starts bottom-right with its goal top-left.

| | |
|---|---|
| Import | `from topo_nav_env import grid_v0` / `pettingzoo.make("parallel", "topo_nav/grid-v0")` |
| Agents | `robot_0`, `robot_1` |
| Actions | `Discrete(4)`: N, S, E, W |
| Observations | `MultiDiscrete([n*n, n*n])`: both robots' cells (row-major, top row first) |
| Joint states / actions | 16 / 16 for n = 2, 81 / 16 for n = 3 |

## Dynamics
A move succeeds with probability `success_prob` (0.9) and otherwise leaves the robot where it is;
a move off the grid stays with probability 1.

## Rewards
Common to both robots: +20 on the step on which both are at their goals (the episode terminates),
-10 on every step on which they share a cell (it goes on), 0 otherwise. Truncation after
`max_cycles` (200) steps.

## Arguments
`size` (3), `success_prob` (0.9), and the common `max_cycles`, `goal_reward`, `collision_reward`,
`swap_collision`, `gamma`, `render_mode` of `topo_nav_env.core.TeamNavEnv`.
"""

from __future__ import annotations

from pettingzoo.utils.conversions import parallel_to_aec

from topo_nav_env.core import TeamNavEnv, World, check_positive_int
from topo_nav_env.maps import TopologicalMap
from topo_nav_env.motion import compass


class raw_env(TeamNavEnv):
    metadata = {**TeamNavEnv.metadata, "name": "grid_v0"}

    def __init__(self, size: int = 3, success_prob: float = 0.9, **kwargs) -> None:
        self.size = check_positive_int("size", size)
        if self.size < 2:
            raise ValueError(
                f"size must be at least 2 (the robots need distinct corners), got {size}"
            )
        self.success_prob = success_prob
        super().__init__(**kwargs)

    def _build_world(self) -> World:
        n = self.size
        grid = TopologicalMap.grid(n)
        corners = {"bottom_left": (n - 1, 0), "bottom_right": (n - 1, n - 1)}
        starts = (grid.resolve(corners["bottom_left"]), grid.resolve(corners["bottom_right"]))
        goals = (grid.resolve((0, n - 1)), grid.resolve((0, 0)))
        return World(
            grid, compass(grid, self.success_prob), starts, goals, ("grid", n, self.success_prob)
        )


def parallel_env(**kwargs) -> raw_env:
    return raw_env(**kwargs)


def env(**kwargs):
    return parallel_to_aec(raw_env(**kwargs))
