"""The compiled backend on sparse tables (``tables="sparse"``: rows for the visited states only,
numbered as first seen) and the tables it keeps between calls (``team.compiled``): the same
results as the Python loop, draw for draw, through growth, chunks, evaluation, save and load."""

from __future__ import annotations

import gc
import json
import weakref

import numpy as np
import pytest

pytest.importorskip("numba")

from equality import assert_same  # noqa: E402
from test_fast import TIMING, snapshot  # noqa: E402

from cql_agents import ALGORITHMS, CQL, CentralQ, IndependentQ, JointActionQ  # noqa: E402
from cql_agents.fast import evaluate_compiled  # noqa: E402
from cql_agents.metrics import evaluate  # noqa: E402
from topo_nav_env import grid_v0, warehouse_v0  # noqa: E402


def warehouse():
    return warehouse_v0.parallel_env(num_robots=2)


def untimed(meta: np.ndarray) -> dict:
    out = json.loads(str(meta))
    out["logger"] = [{k: v for k, v in r.items() if k not in TIMING} for r in out["logger"]]
    return out


def keyed(team) -> dict:
    """A snapshot with the state numbering of the sparse tables."""
    return {**snapshot(team), "keys": team.adapter.key_tables()}


@pytest.mark.parametrize("name", list(ALGORITHMS))
def test_sparse_tables_identical_to_python(name):
    cls = ALGORITHMS[name]
    python = cls(warehouse(), seed=11, tables="sparse").learn(20_000, log_interval=1_000)
    numba = cls(warehouse(), seed=11, tables="sparse", backend="numba")
    numba.learn(20_000, log_interval=1_000)
    assert numba.compiled is not None  # the tables stayed the kernel's
    rows = numba.compiled.rows  # numbered in the kernel: the state keys take them on conversion
    assert numba.adapter.key_tables() == {}
    assert 100 < rows < warehouse().joint_counts().num_states  # visited states only
    assert_same(keyed(python), keyed(numba))
    assert numba.compiled is None  # reading the learners loaded the tables into Python


@pytest.mark.parametrize("cls", [CQL, CentralQ, IndependentQ])
def test_chunks_with_compiled_evaluation_between(cls):
    """Learning in chunks with compiled evaluations between (the run loop of `topo-nav`) keeps
    the tables in the kernel's arrays, and gives what the Python loop and `evaluate` give."""
    python = cls(warehouse(), seed=2, tables="sparse")
    numba = cls(warehouse(), seed=2, tables="sparse", backend="numba")
    for chunk in range(3):
        python.learn(7_000, log_interval=1_000)
        numba.learn(7_000, log_interval=1_000)
        assert numba.compiled is not None
        expected = evaluate(python, warehouse(), episodes=20, seed=chunk, reseed=False)
        got = evaluate_compiled(numba, warehouse(), 20, seed=chunk)
        assert numba.compiled is not None  # evaluation read the kernel's arrays
        assert expected.success_rate == got["success"].mean()
        assert expected.mean_discounted_return == pytest.approx(
            got["discounted_return"].mean(), abs=1e-12
        )
    assert_same(keyed(python), keyed(numba))


def test_unseen_states_in_compiled_evaluation_act_uniformly():
    """`predict` on a state the sparse tables do not hold draws a uniform action (one draw of
    the predict stream), compiled as in Python; evaluation numbers no state."""
    python = CQL(warehouse(), seed=5, tables="sparse").learn(300, log_interval=100)
    numba = CQL(warehouse(), seed=5, tables="sparse", backend="numba").learn(300, log_interval=100)
    held = numba.compiled.rows
    expected = evaluate(python, warehouse(), episodes=10, seed=0, reseed=False)
    got = evaluate_compiled(numba, warehouse(), 10, seed=0)
    assert expected.mean_length == got["length"].mean()
    assert expected.mean_discounted_return == pytest.approx(
        got["discounted_return"].mean(), abs=1e-12
    )
    assert numba.compiled.rows == held
    assert_same(
        [s.get_state() for s in python.predict_streams],
        [s.get_state() for s in numba.predict_streams],
    )


def test_save_from_the_kernels_tables_loads_on_either_backend(tmp_path):
    """`save` writes the kept arrays without loading them into Python; the file is the Python
    run's, and learning goes on identically from it on both backends."""
    python = JointActionQ(warehouse(), seed=3, tables="sparse").learn(8_000, log_interval=1_000)
    numba = JointActionQ(warehouse(), seed=3, tables="sparse", backend="numba")
    numba.learn(8_000, log_interval=1_000)
    python.save(tmp_path / "python.npz")
    numba.save(tmp_path / "numba.npz")
    assert numba.compiled is not None
    with np.load(tmp_path / "python.npz") as a, np.load(tmp_path / "numba.npz") as b:
        # both backends write the robots' one table once (robot0/...), with the flag
        assert sorted(b.files) == sorted(a.files)
        assert not any(n.startswith("robot1/") for n in a.files)
        for name in b.files:
            if name == "meta":  # equal but for the log's timing columns
                assert untimed(a[name])["shared_tables"] is True
                assert_same(untimed(a[name]), untimed(b[name]))
            else:
                assert_same(a[name].tolist(), b[name].tolist())
    on_python = JointActionQ.load(tmp_path / "numba.npz", warehouse())
    on_numba = JointActionQ.load(tmp_path / "python.npz", warehouse(), backend="numba")
    on_python.learn(4_000, log_interval=1_000)
    on_numba.learn(4_000, log_interval=1_000)
    assert_same(keyed(on_python), keyed(on_numba))


def test_max_states_stops_compiled_learning_as_python():
    python = IndependentQ(warehouse(), seed=0, tables="sparse", max_states=40)
    numba = IndependentQ(warehouse(), seed=0, tables="sparse", max_states=40, backend="numba")
    with pytest.raises(ValueError, match="reached max_states=40") as expected:
        python.learn(5_000)
    with pytest.raises(ValueError, match="reached max_states=40") as got:
        numba.learn(5_000)
    assert str(got.value) == str(expected.value)


def test_table_budget_stops_growth():
    """Growing sparse tables stay within max_table_bytes: the error gives the estimate."""
    options = {"tables": "sparse", "buffer_size": 1_000, "max_table_bytes": 200_000}
    with pytest.warns(UserWarning, match="holds 652 states of the 1,444"):  # said up front
        team = CQL(warehouse(), seed=0, backend="numba", **options)
    with pytest.raises(ValueError, match=r"tables would take .* max_table_bytes=200,000"):
        team.learn(50_000)
    # the kernel's records: one table shared by both robots, 256 bytes a state:
    # (200,000 - 33,000 bytes of its replay buffer) / 256 = 652 states at most
    assert 400 < team.compiled.rows <= 652


def test_three_robots_sparse_identical_to_python():
    """A world of 3 robots (729 joint states x 64 joint actions) on sparse tables."""

    def make():
        return grid_v0.parallel_env(size=3, num_robots=3)

    python = CQL(make(), seed=4, tables="sparse").learn(10_000, log_interval=1_000)
    numba = CQL(make(), seed=4, tables="sparse", backend="numba").learn(10_000, log_interval=1_000)
    assert_same(keyed(python), keyed(numba))


@pytest.mark.parametrize("cls, shared", [(CQL, True), (JointActionQ, True), (IndependentQ, False)])
def test_joint_action_learners_keep_one_table_in_the_kernel(cls, shared):
    """CQL's and JointActionQ's robots update one joint-action row identically, so the kernel
    keeps it once (a quarter of the memory with 4 robots); Python keeps a copy per robot and
    gets the same tables back. IndependentQ's rows are each robot's own actions."""
    python = cls(warehouse(), seed=8, tables="sparse").learn(6_000, log_interval=1_000)
    numba = cls(warehouse(), seed=8, tables="sparse", backend="numba").learn(
        6_000, log_interval=1_000
    )
    arrays = numba.compiled.arrays
    assert (arrays.distinct == 1) is shared
    assert (arrays.q.strides[1] == 0) is shared
    assert_same(keyed(python), keyed(numba))


def test_tables_that_differ_between_robots_are_kept_apart():
    """Tables loaded with a difference between the robots (a user's edit, or learned from rewards
    that differ) are not shared: every robot keeps its own row, as in Python."""

    def make(backend):
        team = CQL(warehouse(), seed=1, tables="dense", backend=backend)
        tables = team.learners[1].tables()
        tables["q"][3, 5] = 1.0
        team.learners[1].load_tables(tables)
        return team

    python, numba = make("python"), make("numba")
    python.learn(5_000, log_interval=1_000)
    numba.learn(5_000, log_interval=1_000)
    assert numba.compiled.arrays.distinct == 2
    assert_same(snapshot(python), snapshot(numba))


def test_a_shared_tables_flag_that_does_not_fit_is_refused(tmp_path):
    """A crafted flag (on IndependentQ's own-action tables, or beside other robots' arrays) is
    an error naming it, never a silent choice of tables."""

    def flagged(team, name):
        team.save(tmp_path / "saved.npz")
        with np.load(tmp_path / "saved.npz") as data:
            files = {key: data[key] for key in data.files}
        meta = json.loads(str(files["meta"]))
        files["meta"] = np.array(json.dumps({**meta, "shared_tables": True}))
        np.savez(tmp_path / name, **files)
        return tmp_path / name

    path = flagged(IndependentQ(warehouse(), seed=3, tables="sparse").learn(2_000), "iq.npz")
    with pytest.raises(ValueError, match="shared_tables flag is set, but these learners"):
        IndependentQ.load(path, warehouse())
    apart = CQL(warehouse(), seed=3, tables="sparse")
    apart._own_tables()  # (each robot's tables saved: as after a transition that differs)
    path = flagged(apart.learn(2_000), "cql.npz")
    with pytest.raises(ValueError, match="holds other robots' tables"):
        CQL.load(path, warehouse())


def test_loading_for_the_compiled_backend_keeps_the_file_in_the_kernels_arrays(tmp_path):
    """``load(..., backend="numba")`` puts the file's tables straight into the kernel's arrays
    (a 4-robot table would not fit as Python lists); learning and evaluation go on from them
    exactly as from the Python-loaded model."""
    CQL(warehouse(), seed=6, tables="sparse").learn(6_000, log_interval=1_000).save(
        tmp_path / "m.npz"
    )
    on_numba = CQL.load(tmp_path / "m.npz", warehouse(), backend="numba")
    assert on_numba.compiled is not None
    assert on_numba._learners[0].q == []  # noqa: SLF001  (nothing converted to Python lists)
    on_python = CQL.load(tmp_path / "m.npz", warehouse())
    got = evaluate_compiled(on_numba, warehouse(), 10, seed=1)
    expected = evaluate(on_python, warehouse(), episodes=10, seed=1, reseed=False)
    assert expected.mean_discounted_return == pytest.approx(
        got["discounted_return"].mean(), abs=1e-12
    )
    on_numba.learn(3_000, log_interval=1_000)
    on_python.learn(3_000, log_interval=1_000)
    assert_same(keyed(on_python), keyed(on_numba))


def test_a_dropped_team_frees_its_kernel_tables_at_once():
    # with 4 robots they are gigabytes: a sweep worker's next run must not wait for a full
    # garbage collection to get them back
    team = CQL(warehouse(), seed=0, backend="numba", tables="sparse").learn(2_000)
    kept = weakref.ref(team.compiled)
    gc.disable()
    try:
        del team
        assert kept() is None
    finally:
        gc.enable()
