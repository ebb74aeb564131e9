"""After compiled learning the kernel's arrays stay the current tables: `predict`, `act`,
`observe`, `save`, evaluation and callbacks read and update them as they are, draw for draw as
the Python learners would, and learning in chunks grows them in place. Only reading
``team.learners`` converts them to Python lists, and only within ``max_table_bytes``."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("numba")

from equality import assert_same  # noqa: E402
from test_fast import snapshot  # noqa: E402

from cql_agents import CQL, CentralQ, DistributedQ, IndependentQ, JointActionQ  # noqa: E402
from cql_agents.fast.state import state_bytes  # noqa: E402
from cql_agents.metrics import evaluate  # noqa: E402
from topo_nav_env import grid_v0, warehouse_v0  # noqa: E402

LEARNERS = [CQL, JointActionQ, CentralQ, IndependentQ, DistributedQ]


def warehouse(num_robots: int = 2):
    return warehouse_v0.parallel_env(num_robots=num_robots)


def kept(team):
    """The kernel's arrays, asserting that nothing was converted into the Python learners."""
    assert team.compiled is not None
    return team.compiled


def user_loop(team, env, steps: int, seed: int) -> list[dict]:
    """A gym-style training loop on another instance of the world, then greedy actions."""
    played = []
    obs, _ = env.reset(seed=seed)
    for _ in range(steps):
        actions = team.act(obs)
        next_obs, rewards, terms, truncs, _ = env.step(actions)
        team.observe(obs, actions, rewards, next_obs, terms, truncs)
        played.append(actions)
        obs = next_obs
        if not env.agents:
            obs, _ = env.reset()
    for _ in range(50):
        played.append(team.predict(obs))
        played.append(team.predict(obs, deterministic=False))
    return played


@pytest.mark.parametrize("cls", LEARNERS)
@pytest.mark.parametrize("tables", ["dense", "sparse"])
def test_act_observe_predict_on_the_kernels_tables_equal_python(cls, tables):
    python = cls(warehouse(), seed=5, tables=tables).learn(6_000, log_interval=1_000)
    numba = cls(warehouse(), seed=5, tables=tables, backend="numba")
    numba.learn(6_000, log_interval=1_000)
    compiled = kept(numba)
    expected = user_loop(python, warehouse(), 1_500, seed=9)
    got = user_loop(numba, warehouse(), 1_500, seed=9)
    assert kept(numba) is compiled  # the same arrays, updated in place
    assert got == expected
    numba.learn(2_000, log_interval=1_000)  # and the kernel carries on from there
    python.learn(2_000, log_interval=1_000)
    assert_same(snapshot(python), snapshot(numba))


def test_callbacks_and_evaluation_read_the_kernels_tables():
    team = CQL(warehouse(), seed=1, backend="numba", tables="sparse")
    seen = []

    def callback(row):
        seen.append(team.predict(warehouse().reset(seed=0)[0]))
        assert team.compiled is not None

    team.learn(5_000, callback=callback, log_interval=1_000)
    assert len(seen) == 5
    evaluate(team, warehouse(), episodes=5, seed=0)
    assert team.compiled is not None
    assert team._learners[0].q == []  # noqa: SLF001  (no Python rows were ever made)


def test_chunked_learning_grows_the_tables_in_place():
    """Learning in chunks (the CLI's evaluation intervals) never copies the kernel's arrays."""
    team = CQL(warehouse(3), seed=0, backend="numba", tables="sparse", optimal_metric=False)
    team.learn(5_000)
    q = kept(team).arrays.q
    for _ in range(4):
        team.learn(5_000)
        assert np.shares_memory(kept(team).arrays.q, q)
    assert kept(team).rows > 1_000


def test_save_and_load_sparse_rows_as_joint_states(tmp_path):
    """Sparse rows are saved as their joint states (an int64 array, not hashed keys), and load
    into either backend with the same numbering."""
    numba = CQL(warehouse(), seed=3, backend="numba", tables="sparse").learn(4_000)
    python = CQL(warehouse(), seed=3, tables="sparse").learn(4_000)
    numba.save(tmp_path / "numba.npz")
    python.save(tmp_path / "python.npz")
    with np.load(tmp_path / "numba.npz") as file:
        states = file["joint_states"]
        assert states.dtype == np.int64 and len(states) == kept(numba).rows
        assert np.array_equal(states, np.load(tmp_path / "python.npz")["joint_states"])
    for backend in ("python", "numba"):
        loaded = CQL.load(tmp_path / "numba.npz", warehouse(), backend=backend)
        loaded.learn(2_000)
        python.learn(2_000) if backend == "python" else None
    reference = CQL.load(tmp_path / "python.npz", warehouse())
    again = CQL.load(tmp_path / "numba.npz", warehouse(), backend="numba")
    assert user_loop(reference, warehouse(), 300, 4) == user_loop(again, warehouse(), 300, 4)


def test_a_file_numbering_a_joint_state_twice_is_refused(tmp_path):
    CQL(warehouse(), seed=3, tables="sparse").learn(2_000).save(tmp_path / "m.npz")
    with np.load(tmp_path / "m.npz") as file:
        arrays = dict(file)
    arrays["joint_states"][1] = arrays["joint_states"][0]
    np.savez(tmp_path / "twice.npz", **arrays)
    with pytest.raises(ValueError, match="joint_states number some joint state twice"):
        CQL.load(tmp_path / "twice.npz", warehouse(), backend="numba")
    arrays["joint_states"][1] = warehouse().joint_counts().num_states
    np.savez(tmp_path / "outside.npz", **arrays)
    with pytest.raises(ValueError, match="joint_states"):
        CQL.load(tmp_path / "outside.npz", warehouse())


def test_reading_the_learners_converts_only_within_the_table_budget():
    team = CQL(warehouse(3), seed=0, backend="numba", tables="sparse", optimal_metric=False)
    team.learn(3_000)
    rows = kept(team).rows
    team.max_table_bytes = rows * 1_000  # the arrays' bytes, but not the Python lists'
    with pytest.raises(ValueError, match=f"these {rows:,} states would take about"):
        team.learners  # noqa: B018
    assert team.compiled is not None  # still the current tables
    team.predict(warehouse(3).reset(seed=0)[0])
    team.max_table_bytes = 1 << 34
    assert len(team.learners[0].q) == rows  # converted now
    assert team.compiled is None


@pytest.mark.parametrize("backend", ["python", "numba"])
def test_sparse_tables_say_when_made_how_many_states_fit(backend):
    """The cost of a visited state is known when the team is made: so is what the budget holds
    (both backends keep CQL's robots' rows once; the kernel's are records, Python's estimate
    is the arrays `save` writes)."""
    probe = CQL(warehouse(), seed=0, tables="sparse", replay=0, backend=backend)
    numba = backend == "numba"
    per_state = state_bytes(probe) if numba else probe.learners[0].state_bytes()
    message = rf"{per_state:,} bytes a visited state .* holds 9 states of the 1,444"
    with pytest.warns(UserWarning, match=message):
        CQL(warehouse(), seed=0, tables="sparse", replay=0, backend=backend,
            max_table_bytes=9 * per_state + 1)  # fmt: skip


def test_a_team_on_the_grid_predicts_from_the_kernel_after_learning():
    """Dense tables: `predict` plays from the kernel's rows (the joint state is the row)."""
    env = grid_v0.parallel_env(size=3)
    team = CQL(env, seed=0, backend="numba").learn(5_000)
    python = CQL(grid_v0.parallel_env(size=3), seed=0).learn(5_000)
    obs, _ = grid_v0.parallel_env(size=3).reset(seed=2)
    assert [team.predict(obs) for _ in range(20)] == [python.predict(obs) for _ in range(20)]
    kept(team)
