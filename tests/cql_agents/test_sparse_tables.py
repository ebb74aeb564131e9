"""Sparse tables: rows for the visited states only, numbered as first seen."""

import numpy as np
import pytest

from cql_agents import CQL, IndependentQ
from topo_nav_env import grid_v0, warehouse_v0


@pytest.mark.parametrize("algo", [CQL, IndependentQ])
def test_sparse_tables_learn_what_dense_tables_learn(algo):
    dense = algo(grid_v0.parallel_env(), seed=3, tables="dense").learn(3_000)
    sparse = algo(grid_v0.parallel_env(), seed=3, tables="sparse").learn(3_000)
    assert dense.hyperparameters["tables"] == "dense"
    assert sparse.hyperparameters["tables"] == "sparse" and sparse.adapter.sparse
    clock = ("wall_time", "steps_per_second")
    rows = [
        [{k: v for k, v in row.items() if k not in clock} for row in model.logger.records]
        for model in (dense, sparse)
    ]
    assert rows[0] == rows[1]  # the optimal-action rate included: ground truth still there
    env = grid_v0.parallel_env()
    obs, _ = env.reset(seed=0)
    for _ in range(20):  # the same greedy actions, on another env instance
        actions = dense.predict(obs)
        assert sparse.predict(obs) == actions
        obs, *_ = env.step(actions)
        if not env.agents:
            obs, _ = env.reset()
    visited = len(sparse.learners[0].q)
    assert 0 < visited <= 81 and len(dense.learners[0].q) == 81


def test_auto_tables_go_sparse_when_dense_ones_would_not_fit(tmp_path):
    env = warehouse_v0.parallel_env(num_robots=4)  # 2,085,136 joint poses x 256 joint actions
    model = CQL(env, seed=0, max_table_bytes=2**30)
    assert model.hyperparameters["tables"] == "sparse"
    model.learn(300)
    assert 0 < len(model.learners[0].q) <= 301  # one row per state seen
    model.save(tmp_path / "m.npz")
    again = CQL.load(tmp_path / "m.npz", warehouse_v0.parallel_env(num_robots=4))
    assert again.hyperparameters["tables"] == "sparse"
    obs, _ = env.reset(seed=1)
    assert again.predict(obs) == model.predict(obs)
    for mine, theirs in zip(again.learners, model.learners, strict=True):
        for name, table in mine.tables().items():
            assert np.array_equal(table, theirs.tables()[name]), name


def test_dense_tables_that_do_not_fit_are_refused_with_the_estimate():
    env = warehouse_v0.parallel_env(num_robots=4)
    with pytest.raises(ValueError, match="tables would take"):
        CQL(env, seed=0, tables="dense", max_table_bytes=2**30)


def test_the_numba_backend_refuses_sparse_tables_under_the_belief_wrapper():
    """Sparse tables run compiled on the bare worlds (tests/cql_agents/test_fast_sparse.py),
    not keyed by the belief wrapper's most likely state."""
    pytest.importorskip("numba")
    from topo_nav_env.wrappers import BeliefStateWrapper

    env = BeliefStateWrapper(grid_v0.parallel_env(), sensor_noise=0.1, output="mls")
    team = CQL(env, seed=0, tables="sparse", backend="numba")
    with pytest.raises(ValueError, match="this one has sparse tables"):
        team.learn(10)


def test_bad_tables_value():
    with pytest.raises(ValueError, match="tables must be one of"):
        CQL(grid_v0.parallel_env(), tables="compact")
