"""Bounded resources: the exact model's size is known before it is built and capped by a budget;
cached models do not outlive their envs beyond a small recent set."""

from __future__ import annotations

import gc
import time
import tracemalloc
import weakref

import pytest

from topo_nav_env import core, grid_v0, maze_v0, topo_v0, warehouse_v0
from topo_nav_env.factored import (
    FactoredGame,
    factored_bytes,
    factored_value_iteration,
    optimal_values,
)
from topo_nav_env.maps import TopologicalMap
from topo_nav_env.model import (
    ModelTooLargeError,
    available_memory,
    build_team_model,
    count_text,
    joint_counts,
)
from topo_nav_env.motion import compass, graph

GIB = 2**30
RING = {k: [(k + 1) % 8] for k in range(8)}


def open_grid(size: int, robots: int) -> str:
    """An open size x size ASCII map with `robots` robots starting along the bottom row and their
    goals along the top row (reversed)."""
    rows = [["."] * size for _ in range(size)]
    for k in range(robots):
        rows[size - 1][k] = chr(ord("A") + k)
        rows[0][size - 1 - k] = chr(ord("a") + k)
    return "\n".join("".join(row) for row in rows)


STAR = {"hub": [f"leaf{k:03d}" for k in range(100)]}
# the cases: each passed 8 GB in under 40 s before the check
TOO_LARGE = {
    "5-robots-ring": lambda **kw: topo_v0.parallel_env(
        world_map=RING, starts=[0, 2, 4, 6, 1], goals=[4, 6, 0, 2, 5], **kw
    ),
    "4-robots-5x5": lambda **kw: topo_v0.parallel_env(world_map=open_grid(5, 4), **kw),
    "2-robots-40x40": lambda **kw: topo_v0.parallel_env(world_map=open_grid(40, 2), **kw),
    "2-robots-star-101": lambda **kw: topo_v0.parallel_env(
        world_map=STAR, starts=["leaf000", "leaf001"], goals=["leaf001", "leaf000"], **kw
    ),
    "64-robots-warehouse": lambda **kw: warehouse_v0.parallel_env(num_robots=64, aisles=32, **kw),
}


@pytest.mark.parametrize(
    "make",
    [
        lambda: grid_v0.parallel_env(size=3),
        lambda: maze_v0.parallel_env(),
        lambda: topo_v0.parallel_env(world_map="A..\n.#.\n.Bc\nC.b\n#a#"),
        lambda: topo_v0.parallel_env(
            world_map={"hub": [f"leaf{k:03d}" for k in range(20)]},
            starts=["hub", "leaf000"],
            goals=["leaf000", "hub"],
        ),
    ],
    ids=["grid", "maze", "topo-3-robots", "star"],
)
def test_joint_counts_match_the_built_model(make):
    env = make()
    counts = env.unwrapped.joint_counts()
    model = env.unwrapped.model
    assert counts.pose_counts == model.pose_counts
    assert counts.action_counts == model.action_counts
    assert (counts.num_states, counts.num_joint_actions, counts.num_outcomes) == (
        model.num_states,
        model.num_joint_actions,
        model.num_outcomes,
    )
    assert counts.num_transitions == model.next_states.size


@pytest.mark.parametrize("swap", [False, True])
def test_model_bytes_estimates_the_peak_of_a_build(swap):
    # a 3-robot 3x4 grid: 1,728 joint states x 64 joint actions x 8 outcomes
    motions = [compass(TopologicalMap.grid(3, 4))] * 3
    estimate = joint_counts(motions).model_bytes(swap)
    tracemalloc.start()
    try:
        model = build_team_model(motions, (8, 9, 10), (3, 2, 1), swap_collision=swap)
        assert model.next_cdf.size and model.rewards.size  # what stepping and planning read
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak <= estimate <= 1.25 * peak, (peak, estimate)


@pytest.mark.parametrize("case", list(TOO_LARGE))
def test_too_large_models_are_refused_before_any_allocation(case):
    start = time.perf_counter()
    tracemalloc.start()
    try:
        with pytest.raises(ModelTooLargeError) as info:
            _ = TOO_LARGE[case](model_budget_bytes=2 * GIB).unwrapped.model
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert time.perf_counter() - start < 5
    assert peak < 50 * 2**20
    message = str(info.value)
    assert "joint states" in message and "2.0 GiB (model_budget_bytes)" in message
    assert "fewer robots or a smaller map" in message


def test_the_default_budget_is_a_fraction_of_the_available_memory():
    # 4 robots on a 40x40 grid need some 10^17 bytes: beyond any machine's default budget
    with pytest.raises(
        ModelTooLargeError, match=r"over its budget of .* \(50% of the .* available\)"
    ):
        _ = topo_v0.parallel_env(world_map=open_grid(40, 4)).unwrapped.model
    assert available_memory() > 0


def test_a_budget_just_above_the_estimate_builds_and_just_below_refuses(monkeypatch):
    monkeypatch.setattr(core, "_MODEL_CACHE", weakref.WeakValueDictionary())  # nothing cached
    monkeypatch.setattr(core, "_RECENT_MODELS", [])
    needed = grid_v0.parallel_env(size=3).unwrapped.joint_counts().model_bytes()
    env = grid_v0.parallel_env(size=3, model_budget_bytes=needed - 1)
    env.reset(seed=0)
    env.step({"robot_0": 0, "robot_1": 1})  # stepping needs no model
    with pytest.raises(ModelTooLargeError, match="stepping the env does not need it"):
        _ = env.unwrapped.model
    assert grid_v0.parallel_env(size=3, model_budget_bytes=needed).unwrapped.model.num_states == 81


@pytest.mark.parametrize("bad", [0, -1, 1.5, 2.0**40, True, "1"])
def test_bad_model_budget(bad):
    with pytest.raises(ValueError, match=f"model_budget_bytes must be a positive integer.*{bad!r}"):
        grid_v0.parallel_env(model_budget_bytes=bad)


def test_build_team_model_takes_a_budget_too():
    motions = [graph(TopologicalMap.from_adjacency(RING))] * 5
    with pytest.raises(ModelTooLargeError, match=r"5 robots \(32,768 joint states"):
        build_team_model(motions, [0, 2, 4, 6, 1], [4, 6, 0, 2, 5], budget_bytes=GIB)


def test_a_fleets_sizes_are_exact_and_both_exact_planners_refuse_it_with_the_estimate():
    env = warehouse_v0.parallel_env(num_robots=64, aisles=32).unwrapped
    counts = env.joint_counts()
    assert env.world.map.num_nodes == 318
    assert (counts.num_states, counts.num_joint_actions, counts.num_outcomes) == (
        318**64,
        4**64,
        2**64,
    )
    rows = 318**64 * 4**64
    needed = counts.model_bytes(swap_collision=True)
    assert needed == rows * 2**64 * (42 + 2 * 64) + rows * 8  # a Python int: no overflow
    describe = r"64 robots \(1\.4e160 joint states x 3\.4e38 joint actions x 1\.8e19 outcomes\)"
    with pytest.raises(ModelTooLargeError, match=f"{describe} needs about 1\\.5e220 bytes"):
        _ = env.model
    assert count_text(needed) == "1.5e220" and env.model_within_budget() is None
    estimate = count_text(factored_bytes(FactoredGame.of(env)))
    for solve in (factored_value_iteration, optimal_values):
        with pytest.raises(ModelTooLargeError) as info:
            solve(env)
        assert "64 robots (1.4e160 joint states x 3.4e38 joint actions) solved by factored" in (
            str(info.value)
        )
        assert f"needs about {estimate} bytes, over its budget" in str(info.value)


def test_counts_read_exactly_up_to_a_quadrillion_then_in_powers_of_ten():
    assert count_text(999_999_999_999_999) == "999,999,999,999,999"
    assert count_text(10**15) == "1.0e15" and count_text(318**64) == "1.4e160"


# --------------------------------------------------------------------------- the model cache
def test_identical_worlds_share_one_model():
    a, b = maze_v0.parallel_env(), maze_v0.parallel_env()
    assert a.unwrapped.model is b.unwrapped.model
    assert grid_v0.parallel_env(size=3, gamma=0.9).unwrapped.model is not (
        grid_v0.parallel_env(size=3).unwrapped.model
    )


def test_models_die_with_their_envs_beyond_the_recent_bytes(monkeypatch):
    monkeypatch.setattr(core, "_RECENT_MODELS", [])
    monkeypatch.setattr(core, "_RECENT_MODEL_BYTES", 0)
    env = grid_v0.parallel_env(size=4)
    ref = weakref.ref(env.unwrapped.model)
    del env
    gc.collect()
    assert ref() is None


def test_the_recent_models_are_kept_within_their_byte_cap(monkeypatch):
    size_3 = grid_v0.parallel_env(size=3).unwrapped.model.nbytes
    monkeypatch.setattr(core, "_RECENT_MODELS", [])
    monkeypatch.setattr(core, "_RECENT_MODEL_BYTES", size_3)
    first = weakref.ref(grid_v0.parallel_env(size=3, gamma=0.8).unwrapped.model)
    gc.collect()
    assert first() is not None  # kept: within the cap once its env is gone
    second = weakref.ref(grid_v0.parallel_env(size=3, gamma=0.7).unwrapped.model)
    gc.collect()
    assert first() is None and second() is not None
