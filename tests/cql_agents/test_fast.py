"""The compiled backend (`backend="numba"`): exact equivalence with the Python loop, mixing the
backends, save/load across them, and its errors (missing extra, env without an exact model)."""

from __future__ import annotations

import importlib
import sys

import numpy as np
import pytest

pytest.importorskip("numba")

from equality import assert_same  # noqa: E402

from cql_agents import ALGORITHMS, CQL, CentralQ, IndependentQ  # noqa: E402
from topo_nav_env import grid_v0, maze_v0  # noqa: E402

WORLDS = {
    "grid2": lambda: grid_v0.parallel_env(size=2),
    "grid3": lambda: grid_v0.parallel_env(size=3),
    "maze": maze_v0.parallel_env,
}
STEPS = {"grid2": 30_000, "grid3": 30_000, "maze": 20_000}
TIMING = ("wall_time", "steps_per_second")


def snapshot(team) -> dict:
    """Everything learning leaves behind, but the timing columns of the log."""
    env = team.env
    return {
        "tables": [learner.tables() for learner in team.learners],
        "streams": [learner.stream.get_state() for learner in team.learners],
        "explored": [learner.explored for learner in team.learners],
        "env": (
            env.np_random.bit_generator.state,
            env._uniforms[env._next_uniform :],
            env.joint_state,
            env._cycles,
            env.agents,
            env.last_collision,
        ),
        "observations": {a: o.tolist() for a, o in team.training.observations.items()},
        "infos": team.training.infos,
        "rows": [{k: v for k, v in r.items() if k not in TIMING} for r in team.logger.records],
        "counters": (
            team.num_timesteps,
            team.training.episodes,
            team.training.cumulative,
            team.training.episode_return,
        ),
    }


@pytest.mark.parametrize("world", list(WORLDS))
@pytest.mark.parametrize("name", list(ALGORITHMS))
def test_identical_to_python(world, name):
    cls, steps = ALGORITHMS[name], STEPS[world]
    python = cls(WORLDS[world](), seed=7).learn(steps, log_interval=500)
    numba = cls(WORLDS[world](), seed=7, backend="numba").learn(steps, log_interval=500)
    assert len(python.logger.records) == steps // 500
    assert_same(snapshot(python), snapshot(numba))


@pytest.mark.parametrize("cls", [CQL, CentralQ, IndependentQ])
def test_mixed_backends_and_callback(cls):
    """python 10k then numba 10k == numba 10k then python 10k == python 20k == numba 20k."""
    make = WORLDS["grid3"]
    reference = cls(make(), seed=3).learn(20_000, log_interval=500)
    mixed = cls(make(), seed=3).learn(10_000, log_interval=500)
    mixed.backend = "numba"
    mixed.learn(10_000, log_interval=500)
    back = cls(make(), seed=3, backend="numba").learn(10_000, log_interval=500)
    back.backend = "python"
    back.learn(10_000, log_interval=500)
    rows = []
    compiled = cls(make(), seed=3, backend="numba")
    compiled.learn(20_000, callback=rows.append, log_interval=500)
    for other in (mixed, back, compiled):
        assert_same(snapshot(reference), snapshot(other))
    assert [r["step"] for r in rows] == list(range(500, 20_001, 500))
    # a call ending mid-interval drops that interval's counters in both backends
    split = cls(make(), seed=3).learn(6_999, log_interval=700).learn(13_001, log_interval=700)
    uneven = cls(make(), seed=3, backend="numba")
    uneven.learn(6_999, callback=lambda row: None, log_interval=700)
    uneven.learn(13_001, log_interval=700)
    assert_same(snapshot(split), snapshot(uneven))


def test_callback_stops_at_the_same_step():
    stop = lambda row: row["step"] < 3_000  # noqa: E731
    python = CQL(WORLDS["grid3"](), seed=1).learn(10_000, callback=stop, log_interval=500)
    numba = CQL(WORLDS["grid3"](), seed=1, backend="numba")
    numba.learn(10_000, callback=stop, log_interval=500)
    assert numba.num_timesteps == 3_000
    assert_same(snapshot(python), snapshot(numba))


def test_global_epsilon_scope_and_constant_alpha():
    kwargs = {"seed": 5, "epsilon_scope": "global", "alpha": 0.2, "k": 2, "m": 12}
    python = CQL(WORLDS["grid2"](), **kwargs).learn(20_000)
    numba = CQL(WORLDS["grid2"](), backend="numba", **kwargs).learn(20_000)
    assert_same(snapshot(python), snapshot(numba))


def test_save_load_across_backends(tmp_path):
    make = WORLDS["grid3"]
    reference = CQL(make(), seed=2).learn(8_000).learn(8_000)
    numba = CQL(make(), seed=2, backend="numba").learn(8_000)
    numba.save(tmp_path / "numba.npz")
    loaded = CQL.load(tmp_path / "numba.npz", make(), backend="python")
    python = CQL(make(), seed=2).learn(8_000)
    python.save(tmp_path / "python.npz")
    loaded_numba = CQL.load(tmp_path / "python.npz", make(), backend="numba")
    for model in (loaded, loaded_numba):
        assert model.num_timesteps == 8_000
        assert_same([lr.tables() for lr in model.learners], [lr.tables() for lr in numba.learners])
    env = make()
    obs, _ = env.reset(seed=0)
    for _ in range(10):  # same predict streams, same tables: same actions
        action = loaded.predict(obs)
        assert action == loaded_numba.predict(obs)
        obs, *_ = env.step(action)
        if not env.agents:
            obs, _ = env.reset()
    # a loaded model resumes with a fresh env episode (as load documents): both backends agree
    loaded.learn(8_000)
    loaded_numba.learn(8_000)
    assert_same(
        [lr.tables() for lr in loaded.learners], [lr.tables() for lr in loaded_numba.learners]
    )
    assert reference.num_timesteps == loaded.num_timesteps


def test_predict_after_compiled_learning():
    model = CQL(WORLDS["grid2"](), seed=0, backend="numba").learn(30_000)
    python = CQL(WORLDS["grid2"](), seed=0).learn(30_000)
    env = WORLDS["grid2"]()
    obs, _ = env.reset(seed=4)
    for _ in range(20):
        action = model.predict(obs)
        assert action == python.predict(obs)
        obs, _, term, trunc, _ = env.step(action)
        if any(term.values()) or any(trunc.values()):
            obs, _ = env.reset()


def test_missing_extra_says_how_to_install(monkeypatch):
    for name in [m for m in sys.modules if m.startswith("cql_agents.fast")]:
        monkeypatch.delitem(sys.modules, name)
    monkeypatch.setitem(sys.modules, "numba", None)
    with pytest.raises(ImportError, match=r'pip install "topo-nav\[fast\]"'):
        CQL(WORLDS["grid2"](), seed=0, backend="numba")
    with pytest.raises(ImportError, match=r"topo-nav\[fast\]"):
        importlib.import_module("cql_agents.fast")


def test_env_without_exact_model_is_refused():
    from pettingzoo.test import parallel_api_test  # noqa: F401  (pettingzoo is a dependency)

    class NoModel(grid_v0.raw_env):
        """A world that hides its model: keyed by observations only."""

        def __getattribute__(self, name):
            if name == "joint_state":
                raise AttributeError(name)
            return super().__getattribute__(name)

    model = CQL(NoModel(size=2), seed=0, backend="numba")
    with pytest.raises(
        ValueError, match=r"topo_nav world \(env.joint_counts\(\) and env.joint_state"
    ):
        model.learn(10)
    with pytest.raises(ValueError, match="state_fn"):
        CQL(WORLDS["grid2"](), seed=0, backend="numba", state_fn=lambda env: 0).learn(10)


def test_wrapped_world_is_refused():
    """A wrapper may change observations or randomness: only the belief wrapper is simulated
    (tests/test_fast_belief.py)."""
    from pettingzoo.utils import BaseParallelWrapper

    model = CQL(BaseParallelWrapper(WORLDS["grid2"]()), seed=0, backend="numba")
    with pytest.raises(ValueError, match="topo_nav world.*wraps or replaces a TeamNavEnv"):
        model.learn(10)


def test_callback_sees_the_current_tables():
    """A callback that predicts or saves mid-training sees the tables learned so far."""

    def tables_at_each_row(backend):
        model = CQL(grid_v0.parallel_env(size=2), seed=3, backend=backend)
        seen = []
        model.learn(
            3000,
            log_interval=500,
            callback=lambda row: seen.append(np.asarray(model.learners[0].q).copy()),
        )
        return seen

    python, compiled = tables_at_each_row("python"), tables_at_each_row("numba")
    assert len(python) == len(compiled) == 6
    for a, b in zip(python, compiled, strict=True):
        np.testing.assert_array_equal(a, b)
    assert not np.array_equal(python[0], python[-1])


@pytest.mark.parametrize("cls", [CQL, IndependentQ])
def test_counts_near_int32_and_beyond_the_schedule_tables(cls):
    """Counts that a call could push past int32 switch the kernel to int64 (and every schedule
    then takes the ``pow`` path): still the Python results; ordinary counts are int32."""
    from cql_agents.fast import arrays as kernel
    from cql_agents.fast.state import CompiledTables

    def make(backend):
        team = cls(WORLDS["grid2"](), seed=4, backend=backend)
        for learner in team.learners:
            tables = learner.tables()
            tables["n_sa"] = tables["n_sa"] + (2**31 - 3_000)
            tables["n_s"] = tables["n_s"] + (2**31 - 3_000) * tables["n_sa"].shape[1]
            learner.load_tables(tables)
        return team

    algo = kernel.CQL if cls is CQL else kernel.INDEPENDENT_Q
    assert (
        CompiledTables.packed(cls(WORLDS["grid2"](), seed=4), algo, 10_000).arrays.n_s.dtype
        == np.int32
    )
    assert CompiledTables.packed(make("python"), algo, 10_000).arrays.n_s.dtype == np.int64
    python = make("python").learn(10_000, log_interval=500)
    numba = make("numba").learn(10_000, log_interval=500)
    assert max(python.learners[0].n_s) > 2**31
    assert_same(snapshot(python), snapshot(numba))


def test_env_tables_pick_the_outcome_bisect_right_picks():
    """The head record and the full row together find `TeamNavEnv.step`'s outcome."""
    from bisect import bisect_right

    from cql_agents.fast.state import env_tables

    model = WORLDS["maze"]().model
    head, outcomes, rewards, _ = env_tables(model)
    probs = model.next_probs.reshape(len(head[0]), -1)
    rng = np.random.default_rng(0)
    for key in rng.integers(len(head[0]), size=300):
        kept = np.flatnonzero(probs[key] > 0)
        cdf = model.next_cdf.reshape(probs.shape)[key, kept].tolist()
        cdf[-1] = 1.0
        for u in [*rng.random(5), cdf[0], np.nextafter(cdf[0], 0)]:
            want = kept[min(bisect_right(cdf, u), len(kept) - 1)]
            o = 0 if u < head[0][key] else 1 + int(np.argmax(outcomes[0][key, 1:] > u))
            record = tuple(x[key, o] for x in outcomes)
            assert record == tuple(x[key] for x in head) or o > 0
            flat = model.next_states.reshape(probs.shape)
            assert record[1] == flat[key, want]
            assert rewards[record[2]] == model.next_rewards.reshape(probs.shape)[key, want]


REPLAY_CASES = [
    (CQL, {"replay": 3, "buffer_size": 700}),
    (IndependentQ, {"replay": 3, "buffer_size": 700}),
    (CQL, {"replay": 0}),
    (CQL, {"tie_break": "uniform"}),
]


@pytest.mark.parametrize(("cls", "settings"), REPLAY_CASES, ids=lambda x: str(x))
def test_replay_and_tie_break_identical_to_python(cls, settings):
    """The ring wraps (700 slots, 6,000 steps) inside a call and across two calls."""
    teams = []
    for backend in ("python", "numba"):
        team = cls(WORLDS["maze"](), seed=3, backend=backend, **settings)
        teams.append(team.learn(4_000, log_interval=500).learn(2_000, log_interval=500))
    assert_same(snapshot(teams[0]), snapshot(teams[1]))
