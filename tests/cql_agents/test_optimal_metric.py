"""`optimal_action_rate` beyond the dense model (``optimal_metric``, `TabularTeam.optimal_mask`):
with True the mask of factored value iteration gives the rate the dense model gives, on both
backends; the default leaves it unavailable over the budget (NaN, warned once), False always;
True over the budget of both is an error at `learn`; the option is checked, saved and loaded.

Each world has rewards of its own, so that no env of another test holds its dense model (an env
over its budget is served a model another env of its world built)."""

from __future__ import annotations

import importlib.util
import json
import math
import re
import warnings

import numpy as np
import pytest

from cql_agents import CQL, IndependentQ
from topo_nav_env import grid_v0
from topo_nav_env.core import MEMO_ROWS
from topo_nav_env.factored import FactoredGame, factored_bytes
from topo_nav_env.model import ModelTooLargeError

HAS_NUMBA = importlib.util.find_spec("numba") is not None
NEEDS_NUMBA = pytest.mark.skipif(not HAS_NUMBA, reason="no numba")


def small(**kwargs):
    """3 robots on the 3x3 grid: 729 states x 64 joint actions (Python's joint-row stepper)."""
    return grid_v0.parallel_env(size=3, num_robots=3, **kwargs)


def wide(**kwargs):
    """2 robots on a 17x17 grid: 83,521 states x 16 joint actions, past `MEMO_ROWS`, so the
    compiled kernel steps from the robots' motion rows; the smallest dense model there."""
    return grid_v0.parallel_env(size=17, **kwargs)


def factored_estimate(env) -> int:
    """What ``optimal_metric=True`` checks against ``model_budget_bytes``: factored value
    iteration and the mask's bools."""
    game = FactoredGame.of(env)
    return factored_bytes(game) + game.num_states * game.num_joint_actions


def rates(team) -> list[float]:
    return [row["optimal_action_rate"] for row in team.logger.records]


@pytest.mark.parametrize(
    ("backend", "make", "rewards"),
    [("python", small, 17.0), pytest.param("numba", wide, 18.0, marks=NEEDS_NUMBA)],
)
def test_the_factored_mask_logs_the_rate_of_the_dense_model(backend, make, rewards):
    budget = factored_estimate(make(goal_reward=rewards))  # just enough for the factored route
    assert budget < make(goal_reward=rewards).joint_counts().model_bytes()
    # first, before any env of this world holds its dense model
    over = CQL(
        make(goal_reward=rewards, model_budget_bytes=budget),
        seed=3,
        backend=backend,
        optimal_metric=True,
    )
    assert over.adapter.model is None
    over.learn(4_000, log_interval=500)
    signatures = None
    if backend == "numba":
        from cql_agents.fast import loop

        dynamics = over.env.unwrapped.dynamics  # the kernel steps from the robots' motion rows
        assert dynamics.num_states * dynamics.num_joint_actions > MEMO_ROWS
        signatures = len(loop.run.signatures)
    dense = CQL(make(goal_reward=rewards), seed=3, backend=backend)
    assert dense.adapter.model is not None
    dense.learn(4_000, log_interval=500)
    assert rates(over) == rates(dense)
    assert any(0 < rate < 1 for rate in rates(over))
    np.testing.assert_array_equal(over.training.optimal, dense.training.optimal)
    if signatures is not None:  # the factored mask is the kernel's argument type as it was
        assert len(loop.run.signatures) == signatures


@pytest.mark.parametrize(
    ("backend", "make"), [("python", small), pytest.param("numba", wide, marks=NEEDS_NUMBA)]
)
def test_by_default_the_rate_over_the_budget_is_nan_and_said_once(backend, make):
    team = IndependentQ(make(goal_reward=19.0, model_budget_bytes=1000), seed=0, backend=backend)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        team.learn(1_000, log_interval=250)
        team.learn(500, log_interval=250)
    messages = [str(w.message) for w in caught if issubclass(w.category, UserWarning)]
    assert len(messages) == 1, messages
    assert messages[0].startswith("optimal_action_rate is unavailable (NaN in the logged rows)")
    robots = len(team.adapter.agents)
    assert (
        f"optimal_metric=True computes the optimal actions instead ({robots} robots ("
        in (messages[0])
    )
    assert "solved by factored value iteration: about" in messages[0]
    assert len(rates(team)) == 6 and all(math.isnan(rate) for rate in rates(team))
    assert team.training.optimal is None


def test_false_leaves_the_rate_nan_within_the_budget_without_a_warning():
    team = CQL(small(goal_reward=21.0), seed=0, optimal_metric=False)
    assert team.adapter.model is not None
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        team.learn(1_000, log_interval=250)
    assert len(rates(team)) == 4 and all(math.isnan(rate) for rate in rates(team))
    assert team.training.optimal is None


def test_true_over_every_budget_is_refused_at_learn_with_the_estimate():
    env = small(goal_reward=22.0)
    needed = factored_estimate(env)
    team = CQL(small(goal_reward=22.0, model_budget_bytes=needed - 1), seed=0, optimal_metric=True)
    with pytest.raises(ModelTooLargeError) as error:
        team.learn(1_000)
    message = str(error.value)
    assert message.startswith("optimal_metric=True, but neither the dense model nor factored")
    assert "3 robots (729 joint states x 64 joint actions) solved by factored value" in message
    assert "over its budget of" in message and "(model_budget_bytes)" in message
    assert "pass optimal_metric=None" in message
    assert team.num_timesteps == 0 and team.training.optimal is None


@pytest.mark.parametrize("bad", ["yes", "true", 1, 0, 1.0, [True]])
def test_a_bad_optimal_metric_is_refused_with_its_name(bad):
    expected = re.escape(f"optimal_metric must be True, False or None, got {bad!r}")
    with pytest.raises(ValueError, match=expected):
        CQL(small(), optimal_metric=bad)


def test_a_numpy_bool_is_kept_as_a_python_bool():
    team = CQL(small(), optimal_metric=np.bool_(True))
    assert team.optimal_metric is True and json.dumps(team.hyperparameters)


@pytest.mark.parametrize("choice", [True, False, None])
def test_save_and_load_keep_the_option(tmp_path, choice):
    team = IndependentQ(small(goal_reward=23.0), seed=1, optimal_metric=choice).learn(300)
    team.save(tmp_path / "team.npz")
    loaded = IndependentQ.load(tmp_path / "team.npz", small(goal_reward=23.0))
    assert loaded.optimal_metric is choice
    assert loaded.hyperparameters == team.hyperparameters
    loaded.learn(300, log_interval=100)
    assert all(math.isnan(rate) for rate in rates(loaded)[-3:]) == (choice is False)
    overridden = IndependentQ.load(
        tmp_path / "team.npz", small(goal_reward=23.0), optimal_metric=False
    )
    assert overridden.optimal_metric is False


def test_files_saved_before_the_option_load_with_the_default(tmp_path):
    IndependentQ(small(), seed=1).learn(300).save(tmp_path / "new.npz")
    with np.load(tmp_path / "new.npz") as data:
        arrays = {name: data[name] for name in data.files}
    meta = json.loads(str(arrays["meta"]))
    del meta["hyperparameters"]["optimal_metric"]
    arrays["meta"] = np.array(json.dumps(meta))
    np.savez_compressed(tmp_path / "old.npz", **arrays)
    assert IndependentQ.load(tmp_path / "old.npz", small()).optimal_metric is None
