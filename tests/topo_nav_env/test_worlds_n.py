"""Worlds with N robots: the default starts and goals of grid, ring and warehouse force crossings,
the worlds run with 3 robots, `num_robots` errors name the parameter."""

from __future__ import annotations

from collections.abc import Iterator
from itertools import combinations, product

import pytest
from pettingzoo.test import api_test, parallel_api_test, state_test

from topo_nav_env import grid_v0, maze_v0, topo_v0, warehouse_v0
from topo_nav_env.maps import TopologicalMap

pytestmark = [
    pytest.mark.filterwarnings("ignore:Observation space for each agent probably:UserWarning"),
    pytest.mark.filterwarnings("ignore:.*numpy array is all zeros:UserWarning"),
]


def shortest_paths(world: TopologicalMap, start: int, goal: int) -> Iterator[tuple[int, ...]]:
    """Every shortest path from `start` to `goal`, as node sequences."""
    to_goal = world.distances_from(goal)  # the maps' moves are symmetric

    def extend(path: tuple[int, ...]) -> Iterator[tuple[int, ...]]:
        here = path[-1]
        if here == goal:
            yield path
            return
        for there in world.neighbours(here):
            if to_goal[there] == to_goal[here] - 1:
                yield from extend(path + (there,))

    yield from extend((start,))


def cells_paths(world: TopologicalMap, starts, goals) -> list[list[tuple[int, ...]]]:
    """Each robot's shortest paths between the cells `starts[k]` and `goals[k]`."""
    return [
        list(shortest_paths(world, world.resolve(s), world.resolve(g)))
        for s, g in zip(starts, goals, strict=True)
    ]


def head_on(paths_i: list[tuple[int, ...]], paths_j: list[tuple[int, ...]]) -> bool:
    """Whether two nodes lie on every shortest path of both robots, in opposite orders: whichever
    way each goes, the two must pass each other."""
    on_all_i = set.intersection(*(set(p) for p in paths_i))
    on_all_j = set.intersection(*(set(p) for p in paths_j))
    shared = sorted(on_all_i & on_all_j, key=paths_i[0].index)
    return any(paths_j[0].index(a) > paths_j[0].index(b) for a, b in combinations(shared, 2))


# --------------------------------------------------------------------------- grid
def test_grid_two_robots_are_the_papers_corners():
    assert grid_v0.routes(2, 3) == (((2, 0), (2, 2)), ((0, 2), (0, 0)))
    env = grid_v0.parallel_env(size=3)
    assert env.unwrapped.model.num_states == 81 and env.possible_agents == ["robot_0", "robot_1"]


@pytest.mark.parametrize("size", [3, 4, 5])
def test_grid_robots_fill_the_bottom_row_from_the_outside_and_every_pair_crosses(size):
    starts, goals = grid_v0.routes(size, size)
    assert sorted(starts) == [(size - 1, c) for c in range(size)]
    assert starts[:2] == ((size - 1, 0), (size - 1, size - 1))
    assert all(g == (0, size - 1 - c) for (_, c), g in zip(starts, goals, strict=True))
    paths = cells_paths(TopologicalMap.grid(size), starts, goals)
    for i, j in combinations(range(size), 2):  # every shortest path of i meets every one of j
        assert all(set(p) & set(q) for p, q in product(paths[i], paths[j])), (i, j)


def test_grid_with_three_robots_passes_the_api_tests():
    parallel_api_test(grid_v0.parallel_env(num_robots=3), num_cycles=200)
    api_test(grid_v0.env(num_robots=3), num_cycles=200)
    state_test(grid_v0.env(num_robots=3), grid_v0.parallel_env(num_robots=3))
    env = grid_v0.parallel_env(size=4, num_robots=3)
    obs, _ = env.reset(seed=0)
    assert env.possible_agents == ["robot_0", "robot_1", "robot_2"]
    assert env.observation_space("robot_2").nvec.tolist() == [16, 16, 16]
    assert env.unwrapped.model.num_states == 16**3
    grid = env.unwrapped.world.map
    assert tuple(obs["robot_2"]) == tuple(grid.resolve(cell) for cell in grid_v0.routes(3, 4)[0])


# --------------------------------------------------------------------------- ring
@pytest.mark.parametrize("num_robots", [2, 3, 4])
def test_ring_robots_go_to_the_opposite_place(num_robots):
    starts, goals = topo_v0.ring_routes(num_robots)
    assert starts == tuple(8 * k // num_robots for k in range(num_robots))
    assert goals == tuple((s + 4) % 8 for s in starts)
    assert min((b - a) % 8 for a, b in combinations(starts, 2)) >= 2  # a free place between


def test_ring_with_three_robots():
    env = topo_v0.parallel_env(num_robots=3)
    parallel_api_test(env, num_cycles=200)
    api_test(topo_v0.env(num_robots=3), num_cycles=200)
    obs, _ = env.reset(seed=0)
    assert tuple(obs["robot_0"]) == (0, 2, 5)
    assert env.unwrapped.world.goal_nodes == (4, 6, 1)
    assert topo_v0.parallel_env().unwrapped.world.start_poses == (0, 4)  # unchanged default


def test_topo_num_robots_checks_a_map_of_ones_own():
    env = topo_v0.parallel_env(world_map="A.b\n...\nB.a", num_robots=2)
    assert env.possible_agents == ["robot_0", "robot_1"]
    with pytest.raises(ValueError, match="num_robots=3 but the map and starts define 2 robots"):
        topo_v0.parallel_env(world_map="A.b\n...\nB.a", num_robots=3)
    with pytest.raises(ValueError, match="num_robots=3 but the map and starts define 2 robots"):
        topo_v0.parallel_env(num_robots=3, starts=[0, 4], goals=[4, 0])


# --------------------------------------------------------------------------- warehouse
@pytest.mark.parametrize(
    ("num_robots", "aisles"), [*((n, 4) for n in range(2, 9)), (9, 5), (16, 8), (33, 17), (64, 32)]
)
def test_warehouse_every_robot_must_pass_another_head_on_in_an_aisle(num_robots, aisles):
    starts, goals = warehouse_v0.routes(num_robots, aisles)
    world = TopologicalMap.from_ascii(warehouse_v0.layout(aisles))
    assert len(set(starts)) == len(set(goals)) == num_robots
    assert all(c in (1, 8) for _, c in starts + goals)  # pick stations and storage bays
    paths = cells_paths(world, starts, goals)
    partners = {
        (i, j) for i, j in combinations(range(num_robots), 2) if head_on(paths[i], paths[j])
    }
    assert {k for pair in partners for k in pair} == set(range(num_robots))
    pairs = {(2 * k, 2 * k + 1) for k in range(num_robots // 2)}
    if num_robots % 2:  # the last three form a chain through two aisles
        pairs.add((num_robots - 2, num_robots - 1))
    assert partners == pairs


# --------------------------------------------------------------------------- errors and docs
@pytest.mark.parametrize(
    ("make", "match"),
    [
        (
            lambda: grid_v0.parallel_env(num_robots=4),
            r"between 2 and 3 \(one per cell of the bottom row",
        ),
        (lambda: grid_v0.parallel_env(size=65, num_robots=65), "between 2 and 64 .*got 65"),
        (lambda: grid_v0.parallel_env(num_robots=1), "num_robots must be between 2 and 3 .*got 1"),
        (lambda: grid_v0.parallel_env(num_robots=None), "num_robots must be an integer >= 1"),
        (lambda: topo_v0.parallel_env(num_robots=5), r"between 2 and 4 \(one robot in two places"),
        (lambda: topo_v0.parallel_env(world_map="A.b\nB.a", num_robots=65), "between 2 and 64"),
        (lambda: warehouse_v0.parallel_env(num_robots=0), "num_robots must be an integer >= 1"),
    ],
)
def test_num_robots_errors_name_the_parameter(make, match):
    with pytest.raises(ValueError, match=match):
        make()


@pytest.mark.parametrize("module", [grid_v0, maze_v0, topo_v0, warehouse_v0])
def test_docstrings_document_agents_and_obs_type(module):
    doc = module.__doc__
    assert "| Agents |" in doc and "| Observations |" in doc
    arguments = doc[doc.index("## Arguments") :]
    assert "obs_type: 'pose' (default), 'one_hot' or 'coords', see TeamNavEnv" in arguments
