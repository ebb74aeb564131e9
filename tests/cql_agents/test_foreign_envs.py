"""The learners on envs they were not made for: objects with the ParallelEnv interface that do
not subclass it (POGEMA's), games whose rewards are not shared (zero-sum rock-paper-scissors),
rewards that are not finite."""

from __future__ import annotations

import csv
import itertools
import math
import warnings

import numpy as np
import pytest
from gymnasium import spaces

from cql_agents import ALGORITHMS, CQL, DistributedQ, evaluate
from topo_nav_env import grid_v0

BEATS = {(0, 2), (1, 0), (2, 1)}  # rock > scissors, paper > rock, scissors > paper


class DuckRPS:
    """Repeated rock-paper-scissors with the ParallelEnv interface, not a subclass of it (as
    POGEMA's envs): the winner gets 1, the loser -1 (zero-sum), 5 rounds an episode. With
    `rewards` a function of the step, those are the rewards instead."""

    metadata = {"name": "duck_rps"}

    def __init__(self, rewards=None):
        self.possible_agents = ["p0", "p1"]
        self.agents: list[str] = []
        self.rewards = rewards

    def observation_space(self, agent):
        return spaces.Discrete(4)  # the other's last move, 3 at the start

    def action_space(self, agent):
        return spaces.Discrete(3)

    def reset(self, seed=None, options=None):
        self.agents, self.t = self.possible_agents[:], 0
        return dict.fromkeys(self.agents, 3), {a: {} for a in self.agents}

    def step(self, actions):
        self.t += 1
        a, b = actions["p0"], actions["p1"]
        win = (a, b) in BEATS
        lose = (b, a) in BEATS
        if self.rewards is None:
            rewards = {"p0": float(win) - float(lose), "p1": float(lose) - float(win)}
        else:
            rewards = self.rewards(self.t)
        done = self.t >= 5
        result = (
            {"p0": b, "p1": a},
            rewards,
            dict.fromkeys(self.agents, False),
            dict.fromkeys(self.agents, done),
            {agent: {} for agent in self.agents},
        )
        if done:
            self.agents = []
        return result


def learn_quietly(model, steps):
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", "the agents' rewards differ")
        return model.learn(steps, log_interval=100)


@pytest.mark.parametrize("name", sorted(ALGORITHMS))
def test_an_env_with_the_parallel_interface_is_accepted(name):
    model = learn_quietly(ALGORITHMS[name](DuckRPS(), seed=0), 500)
    observations, _ = DuckRPS().reset()
    actions = model.predict(observations)
    assert set(actions) == {"p0", "p1"} and all(0 <= a < 3 for a in actions.values())
    assert len(model.logger.records) == 5


def test_an_object_without_the_interface_is_refused_naming_what_lacks():
    class NoStep(DuckRPS):
        step = None

    with pytest.raises(TypeError, match=r"got NoStep, which lacks step\(\)"):
        CQL(NoStep())
    with pytest.raises(TypeError, match=r"got dict, which lacks possible_agents, reset"):
        CQL({"possible_agents": ["a"]})


def test_observation_spaces_must_be_gymnasium_spaces():
    class Strange(DuckRPS):
        def observation_space(self, agent):
            return 4

    with pytest.raises(TypeError, match=r"observation_space\('p0'\) must return a gymnasium"):
        CQL(Strange())


# ---------------------------------------------------------------------- rewards
def test_rewards_that_differ_warn_once_and_every_return_is_logged(tmp_path):
    model = CQL(DuckRPS(), seed=0)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        model.learn(1_000, log_interval=100)
        model.learn(500, log_interval=100)
    messages = [str(w.message) for w in caught if "rewards differ" in str(w.message)]
    assert len(messages) == 1, messages
    assert "CQL assumes a team game with one common reward" in messages[0]
    rows = model.logger.records
    assert len(rows) == 15
    for row in rows:  # zero-sum: the two returns cancel, and episode_return is p0's
        assert row["episode_return/p0"] == row["episode_return"]
        assert row["episode_return/p0"] + row["episode_return/p1"] == 0
    assert any(row["episode_return/p0"] != 0 for row in rows)
    model.logger.to_csv(tmp_path / "metrics.csv")
    with open(tmp_path / "metrics.csv") as handle:
        header = next(csv.reader(handle))
    assert header[:3] == ["step", "episodes", "episode_return"]
    assert header[-2:] == ["episode_return/p0", "episode_return/p1"]


def test_per_agent_returns_equal_the_team_return_when_rewards_are_shared():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        model = CQL(grid_v0.parallel_env(size=2), seed=0).learn(2_000, log_interval=500)
    for row in model.logger.records:
        for agent in ("robot_0", "robot_1"):
            value = row[f"episode_return/{agent}"]
            assert value == row["episode_return"] or math.isnan(value) == math.isnan(
                row["episode_return"]
            )


def test_returns_are_counted_per_agent_from_the_step_rewards_first_differ():
    """Shared rewards for 3 episodes, then p1 gets 1 more a step: the per-agent columns split
    exactly there (each agent's sum, not the team's plus a difference)."""

    steps = itertools.count(1)
    env = DuckRPS(lambda t: {"p0": 1.0, "p1": 1.0 + (next(steps) > 15)})
    model = learn_quietly(CQL(env, seed=0, replay=0), 100)
    (row,) = model.logger.records  # 20 episodes of 5 steps
    assert row["episode_return/p0"] == row["episode_return"] == 5.0
    assert row["episode_return/p1"] == (3 * 5 + 17 * 10) / 20


@pytest.mark.parametrize("name", sorted(ALGORITHMS))
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf, None])
def test_rewards_that_are_not_finite_numbers_are_refused(name, bad):
    """They crashed the learners with an IndexError (DistributedQ silently went NaN)."""
    env = DuckRPS(lambda t: {"p0": 0.0, "p1": bad if t == 3 else 0.0})
    model = ALGORITHMS[name](env, seed=0)
    with pytest.raises(ValueError, match=rf"the reward of p1 is {bad!r}: the learners need finite"):
        model.learn(100)
    for learner in model.learners:
        assert np.isfinite(learner.tables()["q"]).all()
    assert model.num_timesteps == 2


def test_observe_refuses_a_non_finite_reward_before_learning_from_it():
    model = DistributedQ(DuckRPS(), seed=0)
    observations, _ = DuckRPS().reset()
    actions = model.act(observations)
    with pytest.raises(ValueError, match=r"the reward of p0 is nan"):
        model.observe(observations, actions, {"p0": math.nan, "p1": 0.0}, observations, {}, {})
    assert model.learners[0].q == [[6.0] * 3] * 4


@pytest.mark.parametrize("backend", ["python", "numba"])
def test_a_world_with_infinite_rewards_is_refused_on_either_backend(backend):
    if backend == "numba":
        pytest.importorskip("numba")
    try:
        env = grid_v0.parallel_env(size=2, collision_reward=-math.inf)
    except ValueError:
        pytest.skip("the worlds refuse a non-finite collision_reward themselves")
    model = CQL(env, seed=0, backend=backend)
    with pytest.raises(ValueError, match=r"reward table holds non-finite values"):
        model.learn(5_000)
    assert np.isfinite(model.learners[0].tables()["q"]).all()


@pytest.mark.filterwarnings("ignore:The old environment creation API:DeprecationWarning")
def test_pettingzoo_rps():
    """PettingZoo's own zero-sum rock-paper-scissors (pettingzoo[classic] needs pygame)."""
    pytest.importorskip("pygame")
    from pettingzoo.classic import rps_v2

    model = CQL(rps_v2.parallel_env(max_cycles=10), seed=0)
    with pytest.warns(UserWarning, match=r"the agents' rewards differ \(player_0: -?1"):
        model.learn(2_000, log_interval=500)
    for row in model.logger.records:
        assert row["episode_return/player_0"] + row["episode_return/player_1"] == 0
    result = evaluate(model, rps_v2.parallel_env(max_cycles=10), episodes=5)
    assert result.episodes == 5
