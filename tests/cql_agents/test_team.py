"""The team front: coordination on the grids, mis-coordination of the baselines, save/load,
and the act/observe loop."""

from __future__ import annotations

import math

import gymnasium
import numpy as np
import pytest
from pettingzoo import ParallelEnv

from cql_agents import ALGORITHMS, CQL, CentralQ, IndependentQ, JointActionQ, evaluate
from topo_nav_env import grid_v0


def grid(size, **kwargs):
    return grid_v0.parallel_env(size=size, **kwargs)


class MatrixGame(ParallelEnv):
    """A repeated team matrix game: one state, every episode one step (then all terminate).

    Observations are ``Discrete(1)`` (the only state), so the learners key states by the
    observations: the "any PettingZoo env" path, not the topo_nav model path.
    """

    metadata = {"name": "matrix_game_v0", "is_parallelizable": True}

    def __init__(self, payoff):
        self.payoff = np.asarray(payoff, dtype=float)
        self.possible_agents = [f"player_{i}" for i in range(self.payoff.ndim)]
        self.agents: list[str] = []

    def observation_space(self, agent):
        return gymnasium.spaces.Discrete(1)

    def action_space(self, agent):
        return gymnasium.spaces.Discrete(self.payoff.shape[self.possible_agents.index(agent)])

    def reset(self, seed=None, options=None):
        self.agents = self.possible_agents[:]
        return dict.fromkeys(self.agents, 0), {a: {} for a in self.agents}

    def step(self, actions):
        reward = float(self.payoff[tuple(actions[a] for a in self.possible_agents)])
        agents, self.agents = self.agents, []
        return (
            dict.fromkeys(agents, 0),
            dict.fromkeys(agents, reward),
            dict.fromkeys(agents, True),
            dict.fromkeys(agents, False),
            {a: {} for a in agents},
        )

    def coordinated(self, actions) -> bool:
        return self.payoff[tuple(actions[a] for a in self.possible_agents)] == self.payoff.max()


DIAGONAL = [[10, -10, -10], [-10, 10, -10], [-10, -10, 10]]  # three optimal joint actions
PENALTY = [[10, 0, -10], [0, 2, 0], [-10, 0, 10]]  # Claus & Boutilier, k = -10
SEEDS = range(20)
# Claus & Boutilier's setting for the baselines' known failures: an optimistic start (above every
# payoff) and exploration that fades within ~100 rounds, online updates
CLASSIC = {
    "q_init": 20.0,
    "omega": 0.8,
    "explore_start": 1.0,
    "explore_scale": 10.0,
    "explore_power": 1.0,
    "temperature_power": 0.5,
    "replay": 0,
}


def first_predictions(cls, payoff, steps=1_000):
    """Per seed: did the first `predict` after learning (CLASSIC settings) play an optimal
    joint action?"""
    outcomes = []
    for seed in SEEDS:
        env = MatrixGame(payoff)
        model = cls(env, seed=seed, **CLASSIC).learn(steps)
        assert model.adapter.keyed_by in ("observation", "joint_observation")
        outcomes.append(env.coordinated(model.predict(dict.fromkeys(env.possible_agents, 0))))
    return outcomes


@pytest.mark.parametrize("payoff", [DIAGONAL, PENALTY], ids=["diagonal", "penalty"])
def test_cql_coordinates_on_every_seed(payoff):
    env = MatrixGame(payoff)
    for seed in SEEDS:
        model = CQL(env, seed=seed, **CLASSIC).learn(1_000)
        # predict applies BAP to the learned convention: every call coordinates
        for _ in range(20):
            assert env.coordinated(model.predict(dict.fromkeys(env.possible_agents, 0))), seed


@pytest.mark.parametrize("payoff", [DIAGONAL, PENALTY], ids=["diagonal", "penalty"])
def test_cql_coordinates_with_the_defaults(payoff):
    """The defaults explore for longer (p_explore(n) = 0.5 (1 + n/100)^-0.5, 0.05 per robot
    after 10^4 rounds), so a few history entries are exploratory and a K-sample can miss the
    convention. Measured: 99.5% (diagonal) and 99% (penalty) of 20 seeds x 20 predicts
    coordinate; require 97% (12 misses of 400, about 3.5 binomial sd above the 4 expected)."""
    env = MatrixGame(payoff)
    coordinated = 0
    for seed in SEEDS:
        model = CQL(env, seed=seed).learn(10_000)
        coordinated += sum(
            env.coordinated(model.predict(dict.fromkeys(env.possible_agents, 0))) for _ in range(20)
        )
    assert coordinated >= 0.97 * 400


def test_joint_action_q_miscoordinates_on_ties():
    """Its Q has three exactly tied optima; each robot breaks the tie on its own, so a predict
    coordinates with probability 1/3. Over 20 seeds the number of mis-coordinated first
    predictions is Binomial(20, 2/3): P(fewer than 5) < 3e-5."""
    outcomes = first_predictions(JointActionQ, DIAGONAL)
    assert sum(not ok for ok in outcomes) >= 5


def test_independent_q_miscoordinates_on_the_penalty_game():
    """Independent learners average over the partner's exploration and settle on the safe
    (1, 1) in many seeds (Claus & Boutilier 1998): at least a quarter of 20 seeds miss."""
    outcomes = first_predictions(IndependentQ, PENALTY)
    assert sum(not ok for ok in outcomes) >= 5


def test_central_q_coordinates_on_ties():
    assert all(first_predictions(CentralQ, DIAGONAL))


# ---------------------------------------------------------------------- the grids
@pytest.mark.parametrize(("size", "steps"), [(2, 10_000), (3, 50_000)])
def test_cql_reaches_goal_without_collisions_on_grids(size, steps):
    """Within the issue's budget the `predict` policy reaches the goal without collision in
    >= 99% of 200 episodes at some evaluation (every 10% of the budget)."""
    model = CQL(grid(size), seed=0)
    results = []
    while model.num_timesteps < steps:
        results.append(evaluate(model.learn(steps // 10), grid(size), episodes=200))
        if results[-1].success_rate >= 0.99 and results[-1].collision_rate <= 0.01:
            return
    pytest.fail(f"not coordinated within {steps} steps: {results}")


def test_logger_rows_and_optimal_action_rate():
    model = CQL(grid(2), seed=0).learn(10_000, log_interval=1_000)
    rows = model.logger.records
    assert [r["step"] for r in rows] == list(range(1_000, 10_001, 1_000))
    last = rows[-1]
    # p_explore(n) = 0.5 (1 + n/100)^-0.5: at the ~10^3 visits of the busiest states by now,
    # 0.15 per robot, so BAP takes over 0.8 of the decisions and the curve has risen
    assert 0 <= last["coordination_probability"] <= 1 and last["coordination_probability"] > 0.8
    assert rows[0]["coordination_probability"] < last["coordination_probability"]
    assert last["optimal_action_rate"] > 0.7
    assert rows[0]["optimal_action_rate"] < last["optimal_action_rate"]


def test_callback_can_stop_learning():
    model = CQL(grid(2), seed=0)
    model.learn(10_000, callback=lambda row: row["step"] < 3_000, log_interval=1_000)
    assert model.num_timesteps == 3_000


# ---------------------------------------------------------------------- save / load
def _predictions(model, env, episodes=5, seed=10):
    out = []
    for episode in range(episodes):
        observations, _ = env.reset(seed=seed + episode)
        while env.agents:
            actions = model.predict(observations)
            out.append(tuple(sorted(actions.items())))
            observations, *_ = env.step(actions)
    return out


def _tables(model):
    return [learner.tables() for learner in model.learners]


def _assert_same_tables(a, b):
    for ta, tb in zip(_tables(a), _tables(b), strict=True):
        assert ta.keys() == tb.keys()
        for name in ta:
            np.testing.assert_array_equal(ta[name], tb[name], err_msg=name)


@pytest.mark.parametrize("name", sorted(ALGORITHMS))
def test_save_load_round_trip(name, tmp_path):
    cls = ALGORITHMS[name]
    original = cls(grid(3), seed=3).learn(5_000)
    path = tmp_path / "model.npz"
    original.save(path)
    loaded = cls.load(path, env=grid(3))
    assert loaded.hyperparameters == original.hyperparameters
    assert loaded.num_timesteps == original.num_timesteps
    _assert_same_tables(original, loaded)
    assert _predictions(original, grid(3)) == _predictions(loaded, grid(3))
    # Continued learning: the env's random state and the episode in progress are not part of a
    # saved model, so a loaded model starts a new episode with its seeded env reset. The
    # original does the same when told to start a new episode; from there both runs are equal.
    original.training.needs_reset = True
    original.learn(3_000)
    loaded.learn(3_000)
    _assert_same_tables(original, loaded)
    strip = [
        {k: v for k, v in r.items() if k not in ("wall_time", "steps_per_second")}
        for r in original.logger.records
    ]
    assert strip == [{k: v for k, v in r.items() if k not in ("wall_time", "steps_per_second")}
                     for r in loaded.logger.records]  # fmt: skip


def test_two_loads_continue_identically(tmp_path):
    path = tmp_path / "cql.npz"
    CQL(grid(2), seed=0).learn(2_000).save(path)
    a, b = CQL.load(path, env=grid(2)), CQL.load(path, env=grid(2))
    a.learn(2_000)
    b.learn(2_000)
    _assert_same_tables(a, b)
    assert _predictions(a, grid(2)) == _predictions(b, grid(2))


def test_load_rejects_another_env(tmp_path):
    path = tmp_path / "cql.npz"
    CQL(grid(3), seed=0).learn(1_000).save(path)
    with pytest.raises(ValueError, match="saved for another env"):
        CQL.load(path, env=grid(2))
    with pytest.raises(ValueError, match="saved for another env"):
        CQL.load(path, env=MatrixGame(np.zeros((4, 4))))


def test_load_rejects_corrupt_files(tmp_path):
    garbage = tmp_path / "garbage.npz"
    garbage.write_bytes(b"not a model at all" * 10)
    with pytest.raises(ValueError, match="not a saved topo-nav model"):
        CQL.load(garbage, env=grid(2))
    path = tmp_path / "cql.npz"
    CQL(grid(2), seed=0).learn(1_000).save(path)
    truncated = tmp_path / "truncated.npz"
    truncated.write_bytes(path.read_bytes()[:200])
    with pytest.raises(ValueError, match="not a saved topo-nav model"):
        CQL.load(truncated, env=grid(2))
    empty = tmp_path / "empty.npz"
    np.savez(empty, other=np.zeros(3))
    with pytest.raises(ValueError, match="not a saved topo-nav model"):
        CQL.load(empty, env=grid(2))
    with pytest.raises(ValueError, match="not a saved topo-nav model"):
        CQL.load(tmp_path / "missing.npz", env=grid(2))


def test_load_rejects_another_algorithm(tmp_path):
    path = tmp_path / "iq.npz"
    IndependentQ(grid(2), seed=0).learn(1_000).save(path)
    with pytest.raises(ValueError, match="IndependentQ model, not a CQL"):
        CQL.load(path, env=grid(2))


# ---------------------------------------------------------------------- act / observe
def _custom_loop(model, env, steps, env_seed):
    observations, infos = env.reset(seed=env_seed)
    for _ in range(steps):
        actions = model.act(observations, infos)
        next_observations, rewards, terminations, truncations, infos = env.step(actions)
        model.observe(observations, actions, rewards, next_observations, terminations, truncations)
        observations = next_observations
        if not env.agents:
            observations, infos = env.reset()
    return model


@pytest.mark.parametrize("name", sorted(ALGORITHMS))
def test_act_observe_loop_equals_learn(name):
    """`learn` is this very loop, with the env seeded from the team's seed (``env_seed``, the
    first child of ``SeedSequence(seed)``). Given the same env seed, a user's loop reproduces
    `learn` bit for bit; it differs only in bookkeeping (`num_timesteps`, logger rows)."""
    cls = ALGORITHMS[name]
    learned = cls(grid(3), seed=5).learn(4_000)
    custom = cls(grid(3), seed=5)
    _custom_loop(custom, grid(3), 4_000, custom.env_seed)
    _assert_same_tables(learned, custom)
    assert custom.num_timesteps == 0 and not custom.logger.records
    other = _custom_loop(cls(grid(3), seed=5), grid(3), 4_000, custom.env_seed + 1)
    assert any(
        not np.array_equal(a["n_sa"], b["n_sa"])
        for a, b in zip(_tables(custom), _tables(other), strict=True)
    )


def test_observe_without_act_uses_the_observations():
    model = CQL(MatrixGame(DIAGONAL), seed=0)
    obs = dict.fromkeys(model.adapter.agents, 0)
    rewards = dict.fromkeys(model.adapter.agents, 10.0)
    done = dict.fromkeys(model.adapter.agents, True)
    actions = {"player_0": 1, "player_1": 1}
    model.observe(obs, actions, rewards, obs, done, dict.fromkeys(done, False))
    for learner in model.learners:
        assert learner.q[0][4] == 10.0 and list(learner.history[0]) == [4]


def test_binomial_bound_used_above():
    """The tolerance of `test_joint_action_q_miscoordinates_on_ties`, computed."""
    tail = sum(math.comb(20, j) * (2 / 3) ** j * (1 / 3) ** (20 - j) for j in range(5))
    assert tail < 3e-5
