"""Per-robot learners: convergence to Q*, decentralisation, equal tables, update rules."""

from __future__ import annotations

import operator
import warnings
from collections import deque

import numpy as np
import pytest
from equality import assert_same

from cql_agents import CQL, CentralQ, DistributedQ, HystereticQ, IndependentQ, JointActionQ
from cql_agents.learners import (
    CoordinatedQLearner,
    DistributedQLearner,
    HystereticQLearner,
    IndependentQLearner,
)
from cql_agents.schedules import Epsilon, PowerDecay, StepSize
from cql_agents.streams import UniformStream
from topo_nav_env import grid_v0
from topo_nav_env.solve import value_iteration


def grid(size=2, **kwargs):
    return grid_v0.parallel_env(size=size, **kwargs)


def learner(cls, seed=0, counts=(2, 2), num_states=3, **kwargs):
    return cls(
        0,
        counts,
        num_states,
        np.random.default_rng(seed),
        0.9,
        0.0,
        StepSize(0.8),
        PowerDecay(1.0, 10.0, 1.0, "explore"),
        PowerDecay(5.0, 10.0, 0.5, "temperature"),
        **kwargs,
    )


# ---------------------------------------------------------------------- convergence
def _q_errors(model, q_star, optimal, min_visits):
    q = np.asarray(model.learners[0].q)
    n = np.asarray(model.learners[0].n_sa)
    chosen = optimal & (n >= min_visits)
    return np.abs(q - q_star)[chosen], chosen.sum()


def test_cql_q_tables_approach_q_star_on_a_stochastic_game():
    """Grid 2x2 with moves that fail w.p. 0.1: the learned Q on well-visited optimal pairs
    approaches Q* (value iteration on the exact model).

    Tolerance: the target ``r + gamma max Q(s')`` has standard deviation sigma <= 0.45 here, so
    the sampling error of a pair visited n >= 200 times with step 1/n^0.8 is about
    sigma * sqrt(alpha_n / 2) < 0.04; what remains is the upward bias of ``max`` over the next
    state's still-noisy estimates, which shrinks with visits. We allow 0.05 * max|Q*| = 1.0 on
    every such pair, require the median error to fall below 0.25, and require the errors to
    shrink between 2,000 and 20,000 steps.
    """
    env = grid(2, success_prob=0.9)
    q_star = value_iteration(env.model)
    optimal = q_star >= q_star.max(axis=1, keepdims=True) - 1e-6
    scale = np.abs(q_star).max()
    early_medians, late_medians = [], []
    for seed in range(3):
        model = CQL(env, seed=seed).learn(2_000)
        early, _ = _q_errors(model, q_star, optimal, 50)
        model.learn(18_000)
        late, count = _q_errors(model, q_star, optimal, 200)
        assert count >= 5, "the optimal path's pairs must be visited"
        assert late.max() < 0.05 * scale
        assert np.median(late) < 0.25
        early_medians.append(np.median(early))
        late_medians.append(np.median(late))
    assert np.mean(late_medians) < np.mean(early_medians)


def test_cql_predict_reaches_goal_without_collision_on_stochastic_game():
    env = grid(2, success_prob=0.9)
    model = CQL(env, seed=0).learn(20_000)
    for episode in range(20):
        observations, _ = env.reset(seed=1000 + episode)
        reached = False
        for _ in range(50):
            observations, _, terminations, _, infos = env.step(model.predict(observations))
            assert not any(info["collision"] for info in infos.values())
            if all(terminations.values()):
                reached = True
                break
        assert reached


# ---------------------------------------------------------------------- decentralisation
IMMUTABLE = (int, float, str, bool, type(None), tuple, frozenset, range)
FROZEN = (StepSize, PowerDecay, Epsilon)


def _mutable_parts(obj, seen=None):
    """Every mutable object reachable from a learner's attributes (id -> type name)."""
    seen = {} if seen is None else seen
    if isinstance(obj, IMMUTABLE + FROZEN + (operator.itemgetter,)) or id(obj) in seen:
        return seen
    seen[id(obj)] = type(obj).__name__
    if isinstance(obj, dict):
        children = list(obj.values())
    elif isinstance(obj, list | deque | set):
        children = list(obj)
    elif isinstance(obj, np.ndarray):
        children = []
    elif isinstance(obj, np.random.Generator):
        children = [obj.bit_generator]
    else:
        children = [getattr(obj, name) for name in getattr(obj, "__slots__", ())]
        children += list(getattr(obj, "__dict__", {}).values())
    for child in children:
        _mutable_parts(child, seen)
    return seen


# what CQL's and JointActionQ's robots keep as one while every robot's update is the same one
SHARED = ("q", "n_sa", "n_s", "buffer", "history", "_minimum")


@pytest.mark.parametrize("cls", [CQL, JointActionQ, IndependentQ, DistributedQ, HystereticQ])
def test_learners_share_no_mutable_object_but_a_joint_table(cls):
    model = cls(grid(2), seed=0).learn(3_000)
    first, second = model.learners
    assert model.shared_tables == (cls in (CQL, JointActionQ))
    if model.shared_tables:
        for name in SHARED:
            assert getattr(first, name, None) is getattr(second, name, None), name
        model._own_tables()  # (what a transition that differs between the robots does)
    # the attributes the brief names, explicitly, then everything reachable
    for name in ("q", "n_sa", "n_s", "stream", "own", "rest"):
        assert getattr(first, name) is not getattr(second, name), name
    assert first.stream.rng is not second.stream.rng
    assert first.stream.rng.bit_generator is not second.stream.rng.bit_generator
    assert first.q[0] is not second.q[0] and first.n_sa[0] is not second.n_sa[0]
    if cls is CQL:
        assert first.history is not second.history
        assert all(a is not b for a, b in zip(first.history, second.history, strict=True))
    parts = _mutable_parts(first)
    for reachable in (first.stream, first.stream.rng, first.stream.buffer, first.q, first.n_s):
        assert id(reachable) in parts  # the walk does reach the learner's state
    shared = set(parts) & set(_mutable_parts(second))
    assert not shared, [_mutable_parts(first)[i] for i in shared]
    # the frozen schedules may be shared: they hold numbers only and cannot change
    for schedule in ("step_size", "explore", "temperature"):
        value = getattr(first, schedule)
        assert isinstance(value, FROZEN)
        with pytest.raises(AttributeError):
            value.start = 0.0  # frozen dataclass (StepSize has no start: also AttributeError)


@pytest.mark.parametrize("cls", [CQL, JointActionQ])
def test_a_shared_table_learns_what_each_robots_own_would(cls):
    """One update of the robots' shared table is every robot's update; the first transition
    that differs between them (here: rewards) gives each its own copy, and learning goes on as
    if they had never shared."""
    shared, apart = cls(grid(3), seed=4), cls(grid(3), seed=4)
    apart._own_tables()
    for team in (shared, apart):
        env = grid(3)
        obs, _ = env.reset(seed=0)
        for step in range(3_000):
            actions = team.act(obs)
            next_obs, rewards, terms, truncs, _ = env.step(actions)
            if step >= 2_000:  # not a team game any more
                rewards = {a: r + i for i, (a, r) in enumerate(rewards.items())}
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", UserWarning)  # (the rewards differ)
                team.observe(obs, actions, rewards, next_obs, terms, truncs)
            obs = next_obs if env.agents else env.reset()[0]
    assert not shared.shared_tables
    for a, b in zip(shared.learners, apart.learners, strict=True):
        assert_same(a.tables(), b.tables())
    first, second = (learner.tables() for learner in shared.learners)
    assert not np.array_equal(first["q"], second["q"])


@pytest.mark.parametrize("cls", [CQL, JointActionQ])
def test_joint_tables_stay_equal_while_streams_differ(cls):
    model = cls(grid(3), seed=1).learn(10_000)
    first, second = (learner.tables() for learner in model.learners)
    assert first.keys() == second.keys()
    for name in first:
        np.testing.assert_array_equal(first[name], second[name], err_msg=name)
    a, b = (learner.stream for learner in model.learners)
    assert a.rng.bit_generator.state != b.rng.bit_generator.state
    assert [a() for _ in range(5)] != [b() for _ in range(5)]


def test_predict_streams_are_private_too():
    model = CQL(grid(2), seed=0)
    streams = model.predict_streams + [learner.stream for learner in model.learners]
    assert len({id(s) for s in streams}) == len({id(s.rng) for s in streams}) == 4


# ---------------------------------------------------------------------- update rules
def test_termination_does_not_bootstrap_and_truncation_does():
    for terminated, expected in ((True, 1.0), (False, 1.0 + 0.9 * 5.0)):
        ql = learner(IndependentQLearner)
        ql.q[1] = [5.0, 5.0]
        ql.observe(0, 0, 1.0, 1, terminated)  # first visit: alpha = 1
        assert ql.q[0][0] == expected


def test_step_size_is_one_over_n_to_the_omega():
    ql = learner(IndependentQLearner)
    targets = [1.0, 3.0, 2.0]
    value = 0.0
    for n, target in enumerate(targets, start=1):
        ql.observe(0, 1, target, 2, True)  # joint 1 = own action 0 for robot 0 of (2, 2)
        value += n**-0.8 * (target - value)
    assert ql.q[0][0] == pytest.approx(value) and ql.n_sa[0][0] == 3 and ql.n_s[0] == 3


def test_hysteretic_uses_beta_for_decreases():
    ql = learner(HystereticQLearner, beta=0.1)
    ql.q[0][0] = 10.0
    ql.n_sa[0][0] = 100  # step size 100^-0.8 for increases
    ql.observe(0, 0, 0.0, 2, True)
    assert ql.q[0][0] == pytest.approx(10.0 - 0.1 * 10.0)
    ql.observe(0, 0, 20.0, 2, True)
    assert ql.q[0][0] == pytest.approx(9.0 + 102**-0.8 * 11.0)


def test_distributed_q_never_decreases_and_keeps_its_policy():
    ql = learner(DistributedQLearner)
    ql.observe(0, 0, 5.0, 2, True)  # own action 0
    assert ql.q[0] == [5.0, 0.0] and ql.policy[0] == 0
    ql.observe(0, 0, -5.0, 2, True)
    assert ql.q[0] == [5.0, 0.0]
    ql.observe(0, 2, 5.0, 2, True)  # own action 1 ties: the policy stays
    assert ql.policy[0] == 0
    ql.observe(0, 2, 6.0, 2, True)
    assert ql.policy[0] == 1


def test_cql_history_holds_last_m_joint_actions_of_each_state():
    ql = learner(CoordinatedQLearner, k=2, m=8, epsilon=Epsilon())
    for t in range(12):
        ql.observe(t % 2, t % 4, 0.0, 2, False)
    assert list(ql.history[0]) == [0, 2, 0, 2, 0, 2]
    assert len(ql.history[1]) == 6 and ql.history[2] == deque([], maxlen=8)
    for _ in range(20):
        ql.observe(0, 3, 0.0, 2, False)
    assert list(ql.history[0]) == [3] * 8


def test_cql_acts_as_in_exploration_until_history_holds_k():
    ql = learner(CoordinatedQLearner, k=3, m=12, epsilon=Epsilon())
    ql.n_s[0] = 10**9  # exploration probability ~ 0: only the short history makes it explore
    ql.act(0)
    assert ql.explored
    for _ in range(3):
        ql.observe(0, 0, 1.0, 2, True)
    ql.n_s[0] = 10**9
    ql.act(0)
    assert not ql.explored


def test_global_epsilon_tracks_least_visited_pair():
    ql = learner(
        CoordinatedQLearner, counts=(2, 2), num_states=2, k=1, m=4, epsilon=Epsilon(scope="global")
    )
    for s in range(2):
        for a in range(4):
            assert ql._global_min == 0
            ql.observe(s, a, 0.0, 0, True)
    assert ql._global_min == 1 and ql._at_global_min == 8
    ql.ensure_states(3)  # a new state's pairs are unvisited
    assert ql._global_min == 0 and ql._at_global_min == 4


def test_central_q_acts_in_the_joint_space_and_coordinates():
    model = CentralQ(grid(2), seed=0).learn(10_000)
    assert len(model.learners) == 1 and model.learners[0].num_own == 16


def test_uniform_stream_state_round_trip():
    a = UniformStream(np.random.default_rng(7))
    for _ in range(300):
        a()
    b = UniformStream(np.random.default_rng(0))
    b.set_state(a.get_state())
    assert [a() for _ in range(600)] == [b() for _ in range(600)]
