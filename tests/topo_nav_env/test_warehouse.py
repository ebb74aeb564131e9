"""The warehouse world: PettingZoo conformance, the map, the head-on meeting, determinism, errors."""

from __future__ import annotations

import functools
import re
import types

import numpy as np
import pettingzoo
import pytest
from pettingzoo.test import api_test, max_cycles_test, parallel_api_test, render_test, state_test

import topo_nav_env
from topo_nav_env import warehouse_v0
from topo_nav_env.maps import TopologicalMap

# 3 robots on the default map build a 2 GB dense joint model today; a two-aisle warehouse
# (14 cells, 2,744 joint states) exercises the same code with 3 robots
WORLDS = {
    "2-robots": {},
    "3-robots": {"num_robots": 3, "aisles": 2, "aisle_length": 2},
}
# fleets: a pair per aisle, joint states far beyond int64, stepped from the per-robot rows
FLEETS = {f"{n}-robots": {"num_robots": n, "aisles": n // 2} for n in (16, 32, 64)}

pytestmark = [
    pytest.mark.filterwarnings("ignore:Observation space for each agent probably:UserWarning"),
    pytest.mark.filterwarnings("ignore:.*numpy array is all zeros:UserWarning"),
]


def kinds(kwargs: dict) -> types.SimpleNamespace:
    """A stand-in module whose `env` and `parallel_env` build the world with `kwargs`."""
    return types.SimpleNamespace(
        env=functools.partial(warehouse_v0.env, **kwargs),
        parallel_env=functools.partial(warehouse_v0.parallel_env, **kwargs),
    )


# --------------------------------------------------------------------------- pettingzoo.test
@pytest.mark.parametrize("kwargs", WORLDS.values(), ids=WORLDS.keys())
def test_pettingzoo_api_tests(kwargs):
    module = kinds(kwargs)
    parallel_api_test(module.parallel_env(), num_cycles=300)
    api_test(module.env(), num_cycles=300)
    max_cycles_test(module)
    state_test(module.env(), module.parallel_env())


@pytest.mark.parametrize("kwargs", FLEETS.values(), ids=FLEETS.keys())
def test_fleets_pass_the_parallel_api_test(kwargs):
    env = warehouse_v0.parallel_env(**kwargs)
    parallel_api_test(env, num_cycles=100)
    n = kwargs["num_robots"]
    assert env.observation_space("robot_0").nvec.tolist() == [env.world.map.num_nodes] * n
    assert "model" not in vars(env)


def test_render(capsys):
    render_test(warehouse_v0.env)
    assert capsys.readouterr().out


@pytest.mark.skipif(
    not hasattr(pettingzoo, "make"), reason="pettingzoo.make needs PettingZoo >= 1.27"
)
def test_registered_with_pettingzoo():
    assert topo_nav_env.WORLDS["warehouse-v0"] is warehouse_v0
    par = pettingzoo.make("parallel", "topo_nav/warehouse-v0", **WORLDS["3-robots"])
    assert par.metadata["name"] == "warehouse_v0"
    obs, _ = par.reset(seed=0)
    assert set(obs) == {"robot_0", "robot_1", "robot_2"}
    aec = pettingzoo.make("aec", "topo_nav/warehouse-v0")
    aec.reset(seed=0)
    assert aec.agent_selection == "robot_0"


# --------------------------------------------------------------------------- the map
def test_docstring_picture_is_the_default_map():
    picture = re.search(r"```\n(.*?)```", warehouse_v0.__doc__, re.S)
    assert picture is not None
    rows = [line.split()[0] for line in picture.group(1).splitlines()]
    starts = {
        int(char): (r, c)
        for r, row in enumerate(rows)
        for c, char in enumerate(row)
        if char.isdigit()
    }
    assert "\n".join(re.sub(r"\d", ".", row) for row in rows) == warehouse_v0.layout()
    assert tuple(starts[k] for k in range(8)) == warehouse_v0.routes(8)[0]


def test_fleet_routes_extend_the_default_ones():
    # more aisles below the default four: the first eight robots keep their routes and every
    # further pair takes the next aisle, robot_2k at its pick station and robot_2k+1 at its bay
    starts, goals = warehouse_v0.routes(64, aisles=32)
    assert (starts[:8], goals[:8]) == warehouse_v0.routes(8)
    for n in range(2, 9):
        assert warehouse_v0.routes(n, aisles=n // 2 + 4) == warehouse_v0.routes(n)
    for k in range(32):
        station, bay = (2 * k + 1, 1), (2 * k + 1, 8)
        assert starts[2 * k : 2 * k + 2] == (station, bay)
        assert goals[2 * k : 2 * k + 2] == (bay, station)
    assert warehouse_v0.layout(32).splitlines()[:8] == warehouse_v0.layout().splitlines()[:8]
    assert TopologicalMap.from_ascii(warehouse_v0.layout(32)).num_nodes == 32 * 8 + 2 * 31


def test_shelves_single_width_aisles_and_a_two_wide_cross_aisle():
    env = warehouse_v0.parallel_env()
    world = env.unwrapped.world.map
    assert world.num_nodes == 38 == 4 * (2 * 3 + 2) + 2 * (4 - 1)
    assert env.observation_space("robot_0").nvec.tolist() == [38, 38]
    free = set(world.cells)
    aisle_rows, cross_cols = (1, 3, 5, 7), (4, 5)
    for r, c in free:
        if r not in aisle_rows:  # between two shelves: only the cross aisle
            assert c in cross_cols
        elif c not in cross_cols:  # in an aisle beside the shelves: single width
            assert (r - 1, c) not in free and (r + 1, c) not in free
    assert {r for r, _ in free} == set(range(1, 8))
    assert all((r, c) in free for r in range(1, 8) for c in cross_cols)


def test_the_pair_in_an_aisle_meets_head_on_unless_one_gives_way():
    N, S, E, W = range(4)
    env = warehouse_v0.parallel_env(success_prob=1.0)
    assert env.unwrapped.model.num_states == 38**2
    # both go straight: they trade cells (1, 4) and (1, 5) on the 4th step, a collision
    env.reset(seed=0)
    collisions = [
        env.step({"robot_0": E, "robot_1": W})[4]["robot_0"]["collision"] for _ in range(7)
    ]
    assert collisions == [False, False, False, True, False, False, False]
    # robot_1 steps into the cross aisle, waits against a shelf while robot_0 passes, goes on
    plan = [W, W, W, S, E, N, W, W, W, W]
    env.reset(seed=0)
    rewards = []
    for step, action in enumerate(plan):
        _, reward, terms, _, infos = env.step({"robot_0": E, "robot_1": action})
        assert not infos["robot_0"]["collision"], step
        rewards.append(reward["robot_0"])
    assert rewards == [0.0] * 9 + [20.0]
    assert terms == {"robot_0": True, "robot_1": True} and env.agents == []


def test_swap_collision_can_be_turned_off():
    env = warehouse_v0.parallel_env(success_prob=1.0, swap_collision=False)
    env.reset(seed=0)
    infos = [env.step({"robot_0": 2, "robot_1": 3})[4] for _ in range(7)]
    assert not any(info["robot_0"]["collision"] for info in infos)


# --------------------------------------------------------------------------- determinism
def episodes(env, seed: int, count: int) -> list:
    """`count` whole episodes after ``reset(seed)`` under seeded random actions: every step's
    observations, rewards, terminations and truncations."""
    rng = np.random.default_rng(seed)
    out = []
    for episode in range(count):
        obs, _ = env.reset(seed=seed) if episode == 0 else env.reset()
        out.append(tuple(obs["robot_0"]))
        while env.agents:
            actions = {agent: int(rng.integers(4)) for agent in env.agents}
            obs, rewards, terms, truncs, _ = env.step(actions)
            out.append((tuple(obs["robot_0"]), rewards, terms, truncs))
    return out


@pytest.mark.parametrize("kwargs", [*WORLDS.values(), *FLEETS.values()], ids=[*WORLDS, *FLEETS])
def test_seeded_full_episodes_are_reproducible(kwargs):
    first = warehouse_v0.parallel_env(max_cycles=60, **kwargs)
    second = warehouse_v0.parallel_env(max_cycles=60, **kwargs)
    runs = [episodes(first, seed, 3) for seed in range(4)]
    assert runs == [episodes(second, seed, 3) for seed in range(4)]
    assert episodes(first, 2, 3) == runs[2]  # re-seeding replays
    assert len({repr(run) for run in runs}) == len(runs)  # seeds change the dynamics
    assert sum(len(run) for run in runs) > 4 * 3 * 20  # whole episodes, not a few steps


# --------------------------------------------------------------------------- errors
@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"num_robots": 1}, "num_robots must be between 2 and 8 .*got 1"),
        ({"num_robots": 9}, "num_robots must be between 2 and 8 .*got 9"),
        (
            {"num_robots": 16},
            r"between 2 and 8 \(two per aisle of 4 aisles: give aisles >= ceil\(num_robots / 2",
        ),
        ({"num_robots": 33, "aisles": 16}, r"between 2 and 32 \(two per aisle of 16 aisles"),
        ({"num_robots": 65, "aisles": 40}, r"between 2 and 64 \(the largest team .*got 65"),
        ({"num_robots": 5, "aisles": 2}, r"num_robots must be between 2 and 4 \(two per aisle"),
        ({"num_robots": 2.0}, "num_robots must be an integer >= 1, got 2.0"),
        ({"num_robots": "4"}, "num_robots must be an integer >= 1, got '4'"),
        ({"aisles": 1}, "aisles must be at least 2 .*got 1"),
        ({"aisles": 0}, "aisles must be an integer >= 1, got 0"),
        ({"aisle_length": 0}, "aisle_length must be an integer >= 1, got 0"),
        ({"success_prob": 1.5}, r"success_prob must be a probability in \[0, 1\], got 1.5"),
    ],
)
def test_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        warehouse_v0.parallel_env(**kwargs)
