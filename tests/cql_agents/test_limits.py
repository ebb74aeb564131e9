"""Bounded tables: hashed state keys warn, stop at `max_states` and never grow in `predict`;
the tables' size is estimated up front and refused beyond `max_table_bytes`; a float
observation format of a topo_nav world is refused with what to do."""

from __future__ import annotations

import os
import time
import warnings

import numpy as np
import pytest
from drift import Drift, quiet

from cql_agents import ALGORITHMS, CQL, CentralQ, IndependentQ
from cql_agents.table_budget import default_table_budget
from topo_nav_env import grid_v0


@pytest.mark.parametrize("name", sorted(ALGORITHMS))
def test_keys_hashed_from_floats_warn_once(name):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        model = ALGORITHMS[name](Drift(), seed=0)
        model.learn(100)
    messages = [str(w.message) for w in caught if issubclass(w.category, UserWarning)]
    assert len(messages) == 1, messages
    assert "hashed from observations that are not integer-valued" in messages[0]
    assert "a: Box(-100.0, 100.0, (1,), float32)" in messages[0]
    assert "max_states=1000000" in messages[0]


def test_integer_observations_do_not_warn():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        CQL(grid_v0.parallel_env(size=2), seed=0).learn(100)


@pytest.mark.parametrize("state_key", ["observation", "joint_observation"])
def test_max_states_stops_the_table_with_a_clear_error(state_key):
    model = quiet(CQL, Drift(), seed=0, max_states=50, state_key=state_key)
    who = "a's observations" if state_key == "observation" else "the joint observations"
    with pytest.raises(ValueError, match=rf"the state keys of {who} reached max_states=50"):
        model.learn(1_000)
    assert all(len(learner.q) == 50 for learner in model.learners)
    assert model.hyperparameters["max_states"] == 50


@pytest.mark.parametrize("bad", [0, -1, 2.5, "10", True])
def test_max_states_must_be_a_positive_integer(bad):
    with pytest.raises(ValueError, match=r"max_states must be an integer >= 1"):
        CQL(grid_v0.parallel_env(size=2), max_states=bad)


@pytest.mark.parametrize("name", sorted(ALGORITHMS))
def test_predict_never_grows_a_table(name):
    """Unseen observations get a uniform allowed action (one draw of the predict stream); the
    tables and the key numbering stay as learning left them, seen observations as before."""
    model = quiet(ALGORITHMS[name], Drift(), seed=0).learn(200)
    rows = [len(learner.q) for learner in model.learners]
    numbering = model.adapter.key_tables()
    seen, _ = Drift().reset(seed=0)  # the first observation of every training episode
    before = [model.predict(seen) for _ in range(5)]
    rng = np.random.default_rng(1)
    actions = []
    for _ in range(600):
        value = rng.uniform(-90, 90, size=1).astype(np.float32)
        actions.append(model.predict({"a": value, "b": value})["a"])
    assert [len(learner.q) for learner in model.learners] == rows
    assert model.adapter.key_tables() == numbering
    counts = np.bincount(actions, minlength=3)
    assert counts.min() > 150, counts  # uniform over 3 actions: 200 each
    again = quiet(ALGORITHMS[name], Drift(), seed=0).learn(200)
    assert [again.predict(seen) for _ in range(5)] == before


def test_predict_with_state_never_grows_a_table():
    model = quiet(CentralQ, Drift(), seed=0, state_fn=lambda env: float(env.value[0])).learn(100)
    rows = len(model.learners[0].q)
    observations, _ = Drift().reset(seed=0)
    for value in np.linspace(500, 600, 20):
        model.predict(observations, state=float(value))
    assert len(model.learners[0].q) == rows


# ---------------------------------------------------------------------- table sizes
def test_a_huge_history_is_refused_at_construction_with_the_estimate():
    """--set m=1000000000 trained to the end and lost the run at save; now the estimate says
    so at once (2x2 grid: 16 states x (16 joint actions x 16 bytes + 8 + 8 m) in the robots'
    one table)."""
    start = time.perf_counter()
    with pytest.raises(ValueError) as caught:
        CQL(grid_v0.parallel_env(size=2), m=10**9, max_table_bytes=2**30)
    assert time.perf_counter() - start < 1
    message = str(caught.value)
    assert "the learners' tables would take 119.24 GiB" in message
    assert "16 states x 8,000,000,264 bytes for the robots' one table" in message
    assert "more than max_table_bytes=1,073,741,824 (1.00 GiB" in message
    assert "lower the history length m, buffer_size or max_states" in message


def test_the_default_budget_is_a_quarter_of_the_memory():
    memory = os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    assert default_table_budget() == memory // 4
    assert CQL(grid_v0.parallel_env(size=2)).max_table_bytes == memory // 4


def test_the_estimate_counts_full_replay_buffers():
    env = grid_v0.parallel_env(size=2)
    with pytest.raises(ValueError, match=r"replay buffers \(buffer_size=10,000,000\)"):
        IndependentQ(env, buffer_size=10**7, max_table_bytes=100 * 2**20)
    IndependentQ(env, replay=0, buffer_size=10**7, max_table_bytes=100 * 2**20)


def test_hashed_tables_are_held_to_the_budget_as_they_grow():
    budget = (16 * 9 + 8 + 8 * 12) * 30  # 30 states of the robots' one CQL table
    model = quiet(CQL, Drift(), seed=0, replay=0, max_table_bytes=budget)
    with pytest.raises(ValueError, match=r"would take .*31 states x 248 bytes for the robots' one"):
        model.learn(1_000)
    assert max(len(learner.q) for learner in model.learners) == 30


@pytest.mark.parametrize("bad", [0, -5, 1.5, "1GB"])
def test_max_table_bytes_must_be_a_positive_integer(bad):
    with pytest.raises(ValueError, match=r"max_table_bytes must be an integer >= 1"):
        CQL(grid_v0.parallel_env(size=2), max_table_bytes=bad)


# ---------------------------------------------------------------------- observation formats
@pytest.mark.parametrize("obs_type", ["one_hot", "coords"])
def test_a_float_observation_format_is_refused_naming_pose(obs_type):
    with pytest.raises(ValueError, match=rf"has obs_type='{obs_type}' .* obs_type='pose'"):
        CQL(Drift(obs_type=obs_type))
    quiet(CQL, Drift(obs_type="pose"))  # the default format: hashed like any float Box


@pytest.mark.parametrize("obs_type", ["one_hot", "coords"])
def test_topo_nav_worlds_in_a_float_format_are_refused(obs_type):
    try:
        env = grid_v0.parallel_env(size=2, obs_type=obs_type)
    except TypeError:
        pytest.skip("this version of the worlds has no obs_type option")
    with pytest.raises(ValueError, match=r"obs_type='pose'"):
        CQL(env)
