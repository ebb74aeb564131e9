"""Exact planning through the per-robot motion tables (`topo_nav_env.factored`): the same V*,
Q rows, optimal actions and policy values as the dense model, and V* where the dense model is
over its budget (4 robots on the warehouse)."""

from __future__ import annotations

import importlib.util
import logging

import numpy as np
import pytest

from cql_agents.metrics import optimal_action_mask
from topo_nav import registry
from topo_nav_env import factored, grid_v0, solve, topo_v0, warehouse_v0
from topo_nav_env.factored import (
    FactoredGame,
    factored_bytes,
    factored_evaluate_policy,
    factored_optimal_mask,
    factored_q_rows,
    factored_value_iteration,
)
from topo_nav_env.model import ModelTooLargeError, build_team_model

TOPO_MAP = "A..\n.#.\n.Bc\nC.b\n#a#"
WORLDS = {
    "grid3": lambda **kw: grid_v0.parallel_env(size=3, **kw),
    "grid3-swap": lambda **kw: grid_v0.parallel_env(size=3, swap_collision=True, **kw),
    "grid3-swap-step-cost": lambda **kw: grid_v0.parallel_env(
        size=3, swap_collision=True, step_reward=-1.0, **kw
    ),
    "grid3-3-robots": lambda **kw: grid_v0.parallel_env(size=3, num_robots=3, **kw),
    "warehouse-2": lambda **kw: warehouse_v0.parallel_env(num_robots=2, **kw),
    "warehouse-2-no-swap": lambda **kw: warehouse_v0.parallel_env(
        num_robots=2, swap_collision=False, **kw
    ),
    "warehouse-3": lambda **kw: warehouse_v0.parallel_env(num_robots=3, **kw),
    "topo-3-robots": lambda **kw: topo_v0.parallel_env(world_map=TOPO_MAP, **kw),
    "topo-3-robots-swap": lambda **kw: topo_v0.parallel_env(
        world_map=TOPO_MAP, swap_collision=True, **kw
    ),
    "oriented-swap": lambda **kw: topo_v0.parallel_env(
        world_map="A.b\n...\nB.a",
        motion="oriented",
        start_headings=("E", "W"),
        swap_collision=True,
        **kw,
    ),  # fmt: skip
}
HAS_NUMBA = importlib.util.find_spec("numba") is not None
BACKENDS = [
    "numpy",
    pytest.param("numba", marks=pytest.mark.skipif(not HAS_NUMBA, reason="no numba")),
]


@pytest.fixture(scope="module", params=list(WORLDS))
def solved(request):
    env = WORLDS[request.param]()
    model = env.unwrapped.model
    return env, model, solve.value_iteration(model)


@pytest.mark.parametrize("backend", BACKENDS)
def test_value_iteration_matches_the_dense_model(solved, backend):
    env, model, q = solved
    values = factored_value_iteration(env, backend=backend)
    assert values.shape == (model.num_states,)
    np.testing.assert_allclose(values, q.max(axis=1), rtol=0, atol=1e-8)
    assert (values[model.terminal] == 0).all()


@pytest.mark.skipif(not HAS_NUMBA, reason="no numba")
def test_the_backends_give_the_same_floats(solved):
    env, _, q = solved
    np.testing.assert_array_equal(
        factored_value_iteration(env, backend="numba"),
        factored_value_iteration(env, backend="numpy"),
    )
    values = q.max(axis=1)
    np.testing.assert_array_equal(
        factored_optimal_mask(env, values, backend="numba"),
        factored_optimal_mask(env, values, backend="numpy"),
    )


def test_q_rows_and_optimal_actions_match_the_dense_model(solved):
    env, model, q = solved
    values = q.max(axis=1)
    states = np.random.default_rng(0).choice(model.num_states, size=50, replace=False)
    states = np.append(states, np.flatnonzero(model.terminal)[:1])  # a terminal row: all 0
    np.testing.assert_allclose(factored_q_rows(env, values, states), q[states], rtol=0, atol=1e-8)
    dense_mask = optimal_action_mask(model)
    np.testing.assert_array_equal(factored_optimal_mask(env, values), dense_mask)
    np.testing.assert_array_equal(factored_optimal_mask(env, values, states), dense_mask[states])


def test_policy_values_match_the_dense_model(solved):
    env, model, q = solved
    greedy = solve.greedy_policy(q)
    arbitrary = np.random.default_rng(1).integers(0, model.num_joint_actions, model.num_states)
    for policy in (greedy, arbitrary):
        np.testing.assert_allclose(
            factored_evaluate_policy(env, policy),
            solve.evaluate_policy(model, policy),
            rtol=0,
            atol=1e-8,
        )
    table, states = solve.tabulate_policy(model, lambda s: int(greedy[s]))
    on_states = factored_evaluate_policy(env, table, states=states)
    np.testing.assert_allclose(
        on_states, solve.evaluate_policy(model, table, states=states), rtol=0, atol=1e-8
    )
    assert np.isnan(np.delete(on_states, states)).all()


def test_bad_input_is_refused_with_its_name():
    env = grid_v0.parallel_env(size=2)
    num_states = FactoredGame.of(env).num_states
    with pytest.raises(TypeError, match="integer joint actions"):
        factored_evaluate_policy(env, np.zeros(num_states))
    with pytest.raises(ValueError, match="joint action 16 of state 3 is outside 0..15"):
        factored_evaluate_policy(env, np.where(np.arange(num_states) == 3, 16, 0))
    with pytest.raises(ValueError, match=r"policy must have shape \(16,\)"):
        factored_evaluate_policy(env, np.zeros(5, dtype=int))
    with pytest.raises(ValueError, match="state 3 leaves it"):
        factored_evaluate_policy(env, np.zeros(num_states, dtype=int), states=np.array([3]))
    with pytest.raises(ValueError, match="state 16 is outside the joint states 0..15"):
        factored_q_rows(env, np.zeros(num_states), np.array([0, 16]))
    with pytest.raises(ValueError, match=r"values must have shape \(16,\)"):
        factored_optimal_mask(env, np.zeros(3))
    with pytest.raises(ValueError, match="backend must be one of"):
        factored_value_iteration(env, backend="cuda")
    with pytest.raises(TypeError, match="expected a topo_nav world"):
        factored_value_iteration(object())


def test_the_solver_refuses_to_start_over_its_budget():
    env = warehouse_v0.parallel_env(num_robots=4)
    needed = factored_bytes(FactoredGame.of(env))
    with pytest.raises(ModelTooLargeError, match="solved by factored value iteration"):
        factored_value_iteration(env, budget_bytes=needed - 1)


def test_v_star_over_the_dense_budget_comes_from_the_factored_solver(caplog):
    # distinct rewards: a world whose dense model no env holds (a held one would be served);
    # the reference model is built outside the envs' cache
    make = lambda **kw: grid_v0.parallel_env(size=3, num_robots=3, goal_reward=15.0, **kw)  # noqa: E731
    world = make().world
    reference = build_team_model(
        [world.motion] * 3, world.start_poses, world.goal_nodes, goal_reward=15.0
    )
    dense = solve.value_iteration(reference)
    budget = factored_bytes(FactoredGame.of(make()))
    assert budget < make().joint_counts().model_bytes()
    env = make(model_budget_bytes=budget)
    start = FactoredGame.of(env).start_state
    assert registry.optimal_value(env) == pytest.approx(dense[start].max(), abs=1e-8)
    assert "model" not in vars(env.unwrapped)  # the dense model was refused, not built
    mask = optimal_action_mask(env, states=np.array([start]))
    np.testing.assert_array_equal(mask[0], optimal_action_mask(reference)[start])
    with caplog.at_level(logging.WARNING, logger="topo_nav.registry"):
        tiny = grid_v0.parallel_env(size=3, num_robots=3, goal_reward=16.0, model_budget_bytes=1000)
        assert registry.optimal_value(tiny) is None
    assert "V* is unavailable: the exact model of 3 robots" in caplog.text
    assert "solved by factored value iteration needs about" in caplog.text


def test_four_robots_on_a_warehouse_beyond_the_dense_budget():
    """4 robots on a 2-aisle warehouse: the dense model (~18 GiB) is refused, factored value
    iteration solves the game in seconds (the default 4-aisle one, 2,085,136 states: ~2
    minutes and 1.5 GB with numba, `benchmarks/factored_ground_truth.py`)."""
    env = warehouse_v0.parallel_env(num_robots=4, aisles=2)
    assert env.unwrapped.model_within_budget() is None
    game = FactoredGame.of(env)
    values = factored.optimal_values(env)
    assert registry.optimal_value(env) == values[game.start_state]
    # V* satisfies the Bellman equation on states of every kind (an independent enumeration)
    rng = np.random.default_rng(0)
    states = np.concatenate([[game.start_state], rng.choice(game.num_states, 200, replace=False)])
    q = factored_q_rows(env, values, states)
    np.testing.assert_allclose(q.max(axis=1), values[states], rtol=0, atol=1e-8)
    assert 0 < values[game.start_state] < 20
