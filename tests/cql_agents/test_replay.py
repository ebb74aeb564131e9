"""Experience replay (`cql_agents.replay`): the ring, the fixed replay order, what a replayed
update does, and that it keeps the robots' tables equal and survives save/load."""

from __future__ import annotations

import json

import numpy as np
import pytest

from cql_agents import CQL, CentralQ, IndependentQ
from cql_agents.learners import IndependentQLearner
from cql_agents.replay import ReplayBuffer
from cql_agents.schedules import PowerDecay, StepSize
from topo_nav_env import grid_v0
from topo_nav_env.solve import optimal_q


def test_ring_keeps_the_last_transitions_in_arrival_slots():
    buffer = ReplayBuffer(3)
    for t in range(5):
        buffer.add(t, t % 2, float(t), t + 1, t == 4)
    # transitions 3 and 4 overwrote slots 0 and 1
    assert buffer.s == [3, 4, 2] and buffer.s2 == [4, 5, 3]
    assert buffer.reward == [3.0, 4.0, 2.0] and buffer.terminated == [False, True, False]
    assert buffer.added == 5


def test_slots_are_the_weyl_sequence_and_spread_evenly():
    buffer = ReplayBuffer(1000)
    for t in range(1000):
        buffer.add(t, 0, 0.0, t, False)
    slots = buffer.slots(3000) + buffer.slots(1)
    expected = [(((d * 2654435769) % 2**32) * 1000) >> 32 for d in range(3001)]
    assert slots == expected and buffer.draws == 3001
    # a golden-ratio sequence leaves no slot unread and reads none much more than the mean (3)
    counts = np.bincount(slots[:3000], minlength=1000)
    assert counts.min() >= 1 and counts.max() <= 6


def _learner(replay: int, buffer_size: int = 10) -> IndependentQLearner:
    return IndependentQLearner(
        0,
        (1,),
        3,
        np.random.default_rng(0),
        0.5,
        0.0,
        StepSize(constant=0.5),
        PowerDecay(1.0, 10.0, 1.0, "explore"),
        PowerDecay(5.0, 10.0, 0.5, "temperature"),
        replay=replay,
        buffer_size=buffer_size,
    )


def test_replay_propagates_a_reward_without_revisiting():
    """Chain 0 -> 1 -> goal, one action, gamma 0.5, alpha 0.5. Online, state 0 learns of the
    goal only when visited again; with replay it learns at once."""
    online, replayed = _learner(0), _learner(16)
    for ql in (online, replayed):
        ql.observe(0, 0, 0.0, 1, False)
        ql.observe(1, 0, 1.0, 2, True)
    assert online.q[0][0] == 0.0 and online.q[1][0] == 0.5
    # 16 replays of the two transitions: Q(1) -> 1 and Q(0) -> gamma * Q(1), counts unchanged
    assert replayed.q[1][0] > 0.99 and replayed.q[0][0] > 0.45
    assert replayed.n_sa == online.n_sa and replayed.n_s == online.n_s


def test_replay_zero_is_online_q_learning_without_a_buffer():
    a = CQL(grid_v0.parallel_env(size=2), seed=4, replay=0).learn(3_000)
    b = CQL(grid_v0.parallel_env(size=2), seed=4, replay=0, buffer_size=7).learn(3_000)
    for x, y in zip(a.learners, b.learners, strict=True):
        assert x.q == y.q and x.buffer is None and y.buffer is None
        assert not any(name.startswith("replay_") for name in x.tables())
    assert CQL(grid_v0.parallel_env(size=2)).learners[0].replay == 4  # the default replays


@pytest.mark.parametrize("cls", [CQL, IndependentQ])
def test_robots_replay_the_same_transitions(cls):
    """Each robot keeps its own buffer (CQL's robots, whose one table gets every robot's
    update, one for all); with the same data they replay the same slots, so joint tables (CQL)
    stay equal, and so do the counters and rings of every learner."""
    team = cls(grid_v0.parallel_env(size=3), seed=2, replay=3, buffer_size=500)
    if cls is CQL:
        team._own_tables()  # (each robot's tables its own, as after a transition that differs)
    team.learn(5_000)
    first, second = (learner.tables() for learner in team.learners)
    assert team.learners[0].buffer is not team.learners[1].buffer
    names = ("q", "n_sa", "n_s", "replay_s", "replay_joint", "replay_counters")
    for name in names if cls is CQL else names[2:]:
        np.testing.assert_array_equal(first[name], second[name], err_msg=name)
    assert first["replay_counters"].tolist() == [5_000, 15_000]


def test_save_load_keeps_the_ring_and_its_order(tmp_path):
    make = lambda: grid_v0.parallel_env(size=2)  # noqa: E731
    saved = CentralQ(make(), seed=5, replay=2, buffer_size=300).learn(2_500)
    saved.save(tmp_path / "m.npz")
    loads = [CentralQ.load(tmp_path / "m.npz", env=make()) for _ in range(2)]
    for name, table in saved.learners[0].buffer.tables().items():
        np.testing.assert_array_equal(loads[0].learners[0].buffer.tables()[name], table, name)
    a, b = (team.learn(1_500).learners[0] for team in loads)
    assert a.q == b.q and a.buffer.s == b.buffer.s and a.buffer.draws == 4_000 * 2


def test_load_refuses_a_buffer_larger_than_buffer_size(tmp_path):
    team = CentralQ(grid_v0.parallel_env(size=2), seed=0, replay=1, buffer_size=50).learn(200)
    team.save(tmp_path / "m.npz")
    with pytest.raises(
        ValueError, match=r"robot0/replay_s has shape \(50,\), expected \(0\.\.20\)"
    ):
        CentralQ.load(tmp_path / "m.npz", env=grid_v0.parallel_env(size=2), buffer_size=20)


def test_replay_brings_q_closer_to_q_star_for_the_same_steps():
    """Grid 3x3, 5 seeds, 3,000 steps each: replay=4 leaves a smaller mean |Q - Q*| on the
    visited pairs than online learning on every seed (the same env steps, 5x the updates)."""
    env = grid_v0.parallel_env(size=3)
    q_star = optimal_q(env.unwrapped.model)
    for seed in range(5):
        errors = []
        for replay in (0, 4):
            team = CentralQ(grid_v0.parallel_env(size=3), seed=seed, replay=replay).learn(3_000)
            q, n = np.asarray(team.learners[0].q), np.asarray(team.learners[0].n_sa)
            errors.append(np.abs(q - q_star)[n > 0].mean())
        assert errors[1] < errors[0], (seed, errors)


def test_files_saved_before_replay_load_with_their_behaviour(tmp_path):
    """A file without the `replay`, `buffer_size` and `tie_break` entries (saved before they
    existed) loads as online learning with uniform ties, as it was made."""
    old = CQL(grid_v0.parallel_env(size=2), seed=1, replay=0, tie_break="uniform").learn(2_000)
    old.save(tmp_path / "new.npz")
    with np.load(tmp_path / "new.npz") as data:
        arrays = {name: data[name] for name in data.files}
    meta = json.loads(str(arrays["meta"]))
    for name in ("replay", "buffer_size", "tie_break"):
        del meta["hyperparameters"][name]
    arrays["meta"] = np.array(json.dumps(meta))
    np.savez_compressed(tmp_path / "old.npz", **arrays)
    loaded = CQL.load(tmp_path / "old.npz", env=grid_v0.parallel_env(size=2))
    assert loaded.hyperparameters["replay"] == 0 and loaded.learners[0].buffer is None
    assert loaded.learners[0].tie_break == "uniform"
    assert loaded.learners[0].q == old.learners[0].q
