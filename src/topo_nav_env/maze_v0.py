"""# Maze

The paper's small maze world (Fig. 6) with robot orientation: 43 free cells, two robots, each pose
a (cell, heading) pair, so (43 * 4)^2 = 29,584 joint states and 3 x 3 = 9 joint actions.

```
###############
#b...#...#...a#      A, B: starts of robot_0 (facing E) and robot_1 (facing W)
#....#.#.#....#      a, b: their goals
#.............#
#A...##.##...B#
###############
```

The robots start in opposite rooms and must swap rooms through the single-width corridor of row 3.
They can pass only if one of them gives way, into the niche below the corridor or round the loop
above it; who gives way is a convention the team must agree on without communicating.

| | |
|---|---|
| Import | `from topo_nav_env import maze_v0` / `pettingzoo.make("parallel", "topo_nav/maze-v0")` |
| Agents | `robot_0`, `robot_1` |
| Actions | `Discrete(3)`: turn_left, turn_right, forward |
| Observations | `MultiDiscrete([172, 172])`: pose index `cell * 4 + heading` (N=0, E=1, S=2, W=3) |

## Dynamics
A turn succeeds w.p. `turn_prob` (0.9), leaves the heading unchanged w.p. `turn_stay_prob` (0.05),
turns 180 degrees w.p. `turn_back_prob` (0.05); forward moves one cell along the heading w.p.
`forward_prob` (0.9), else stays; forward into a wall stays w.p. 1.

## Rewards
As in `grid_v0`: +20 when both robots are at their goal cells (any heading; terminates), -10 on a
step they share a cell, 0 otherwise; truncation after `max_cycles` (200).

## Arguments
- `layout` (the map above), `start_headings` ("E", "W"), the four probabilities;
- obs_type: 'pose' (default), 'one_hot' or 'coords', see TeamNavEnv;
- the common arguments of `topo_nav_env.core.TeamNavEnv`.
"""

from __future__ import annotations

from collections.abc import Sequence

from pettingzoo.utils.conversions import parallel_to_aec

from topo_nav_env.core import TeamNavEnv, World
from topo_nav_env.maps import TopologicalMap
from topo_nav_env.motion import HEADINGS, oriented

LAYOUT = """
###############
#b...#...#...a#
#....#.#.#....#
#.............#
#A...##.##...B#
###############
"""


def start_poses(world: TopologicalMap, headings: Sequence[str]) -> tuple[int, ...]:
    """Oriented start poses of the map's lettered starts with the given headings."""
    if len(headings) != len(world.starts):
        raise ValueError(f"{len(headings)} start_headings for {len(world.starts)} robots")
    poses = []
    for robot, heading in enumerate(headings):
        if heading not in HEADINGS:
            raise ValueError(f"start heading {heading!r} of robot_{robot} is not one of {HEADINGS}")
        poses.append(world.starts[robot] * 4 + HEADINGS.index(heading))
    return tuple(poses)


def lettered_goals(world: TopologicalMap) -> tuple[int, ...]:
    """Goal nodes of a map whose robots are marked by letters, in robot order."""
    robots = sorted(world.starts)
    if robots != list(range(len(robots))) or sorted(world.goals) != robots:
        raise ValueError(
            "the map must mark a start (A, B, ...) and a goal (a, b, ...) for robots 0..N-1 "
            f"with no gaps; found starts for {robots} and goals for {sorted(world.goals)}"
        )
    return tuple(world.goals[r] for r in robots)


class raw_env(TeamNavEnv):
    metadata = {**TeamNavEnv.metadata, "name": "maze_v0"}

    def __init__(
        self,
        layout: str = LAYOUT,
        start_headings: Sequence[str] = ("E", "W"),
        turn_prob: float = 0.9,
        turn_stay_prob: float = 0.05,
        turn_back_prob: float = 0.05,
        forward_prob: float = 0.9,
        **kwargs,
    ) -> None:
        self.layout = layout
        self.start_headings = tuple(start_headings)
        self.probabilities = (turn_prob, turn_stay_prob, turn_back_prob, forward_prob)
        super().__init__(**kwargs)

    def _build_world(self) -> World:
        world = TopologicalMap.from_ascii(self.layout)
        goals = lettered_goals(world)
        motion = oriented(world, *self.probabilities)
        starts = start_poses(world, self.start_headings)
        key = ("maze", world.key(), self.start_headings, self.probabilities)
        return World(world, motion, starts, goals, key)


def parallel_env(**kwargs) -> raw_env:
    return raw_env(**kwargs)


def env(**kwargs):
    return parallel_to_aec(raw_env(**kwargs))
