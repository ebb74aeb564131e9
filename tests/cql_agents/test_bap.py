"""Biased adaptive play alone, with true payoffs, on team matrix games (no learning).

Each player holds its own copy of the history and its own `UniformStream`; the joint action
played is appended to every copy. BAP's theorem (Young 1993; Wang & Sandholm 2003) says play
is absorbed into one optimal joint action with probability 1 when m >= K(N+2).
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np
import pytest

from cql_agents.bap import best_response, biased_play, sample_without_replacement
from cql_agents.streams import UniformStream

# ---------------------------------------------------------------------- games (payoff[a_0, a_1, ...])
DIAGONAL_3x3 = np.array([[10, -10, -10], [-10, 10, -10], [-10, -10, 10]], float)
# Claus & Boutilier (1998): climbing game (one optimum, (0, 0)) and penalty game (k = -10)
CLIMBING = np.array([[11, -30, 0], [-30, 7, 6], [0, 0, 5]], float)
PENALTY = np.array([[10, 0, -10], [0, 2, 0], [-10, 0, 10]], float)
THREE_PLAYER = np.zeros((3, 3, 3))
for _a in range(3):
    THREE_PLAYER[_a, _a, _a] = 5.0
THREE_PLAYER[0, 1, 2] = 4.0  # a decoy near-optimum off the diagonal

GAMES = {
    "diagonal-3x3": DIAGONAL_3x3,
    "climbing": CLIMBING,
    "penalty": PENALTY,
    "three-player": THREE_PLAYER,
}


def player_views(shape: tuple[int, ...]):
    """(own, rest, stride) per player, as `TabularLearner` builds them (first player major)."""
    strides = [int(x) for x in np.cumprod((1,) + shape[::-1])[-2::-1]]
    views = []
    for k, n in enumerate(shape):
        own = [(a // strides[k]) % n for a in range(int(np.prod(shape)))]
        rest = [a - own[a] * strides[k] for a in range(len(own))]
        views.append((own, rest, strides[k]))
    return views


def play_bap(payoff: np.ndarray, seed: int, rounds: int, k: int = 3, epsilon: float = 0.0):
    """Repeated BAP by independent players; returns the joint actions played."""
    shape = payoff.shape
    n = len(shape)
    m = k * (n + 2)
    row = payoff.ravel().tolist()
    views = player_views(shape)
    seeds = np.random.SeedSequence(seed).spawn(n + 1)
    start = np.random.default_rng(seeds[0]).integers(len(row), size=m).tolist()  # arbitrary start
    histories = [deque(start, maxlen=m) for _ in range(n)]  # one private copy per player
    streams = [UniformStream(np.random.default_rng(s)) for s in seeds[1:]]
    played = []
    for _ in range(rounds):
        parts = [
            biased_play(
                row,
                epsilon,
                histories[i],
                k,
                *views[i][:2],
                views[i][2],
                range(shape[i]),
                streams[i],
            )
            for i in range(n)
        ]
        joint = int(np.ravel_multi_index(parts, shape))
        for history in histories:
            history.append(joint)
        played.append(joint)
    return played


# ---------------------------------------------------------------------- the pieces
def test_sample_without_replacement_distinct_and_uniform():
    stream = UniformStream(np.random.default_rng(0))
    trials, length, k = 6000, 6, 3
    counts = np.zeros(length)
    for _ in range(trials):
        sample = sample_without_replacement(length, k, stream)
        assert len(set(sample)) == k and all(0 <= p < length for p in sample)
        counts[sample] += 1
    # each position is in the sample with probability k/length; 5 binomial standard deviations
    p = k / length
    assert np.all(np.abs(counts - trials * p) < 5 * math.sqrt(trials * p * (1 - p)))


def test_sample_uses_exactly_k_draws():
    a, b = UniformStream(np.random.default_rng(1)), UniformStream(np.random.default_rng(1))
    sample_without_replacement(10, 4, a)
    for _ in range(4):
        b()
    assert a() == b()


def test_best_response_breaks_ties_uniformly():
    (own, rest, stride) = player_views((3, 3))[0]
    row = DIAGONAL_3x3.ravel().tolist()
    # the sample's others play 0, 1, 2 once each: every own action scores 1, a three-way tie
    sample = [0 * 3 + 0, 1 * 3 + 1, 2 * 3 + 2]
    stream = UniformStream(np.random.default_rng(2))
    trials = 3000
    picks = np.bincount(
        [best_response(row, 10.0, sample, rest, stride, range(3), stream) for _ in range(trials)],
        minlength=3,
    )
    sd = math.sqrt(trials * (1 / 3) * (2 / 3))
    assert np.all(np.abs(picks - trials / 3) < 5 * sd)
    # a unique maximiser takes no draw
    before = stream.rng.bit_generator.state, stream.position
    assert best_response(row, 10.0, [1, 1, 1], rest, stride, range(3), stream) == 1
    assert (stream.rng.bit_generator.state, stream.position) == before


def test_biased_rule_plays_most_recent_optimal_sample():
    # player 0; (0, 0) and (1, 0) both optimal: the others' part (player 1 plays 0) agrees
    payoff = np.array([[5, 0], [5, 0]], float)
    own, rest, stride = player_views((2, 2))[0]
    row = payoff.ravel().tolist()
    stream = UniformStream(np.random.default_rng(3))
    for history, expected in (([0, 2], 1), ([2, 0], 0)):  # joint 0 = (0, 0), joint 2 = (1, 0)
        assert biased_play(row, 0.0, history, 2, own, rest, stride, range(2), stream) == expected


def test_biased_rule_respects_allowed_actions():
    payoff = np.array([[5, 0], [5, 0]], float)
    own, rest, stride = player_views((2, 2))[0]
    stream = UniformStream(np.random.default_rng(4))
    # the most recent optimal sample says "play 1", but only action 0 is allowed
    for _ in range(50):
        assert (
            biased_play(payoff.ravel().tolist(), 0.0, [0, 2], 2, own, rest, stride, [0], stream)
            == 0
        )


def test_epsilon_widens_the_virtual_game():
    # (1, 1) pays 9.5 < 10: with epsilon = 1 it is in the virtual game, so a history of (1, 1)
    # is kept; with epsilon = 0 the virtual game pays only on (0, 0), every own action scores 0
    # against the sample, and the tie goes to the own part of (0, 0) ("value") or is broken at
    # random ("uniform").
    payoff = np.array([[10, 0], [0, 9.5]], float)
    own, rest, stride = player_views((2, 2))[0]
    row = payoff.ravel().tolist()
    history = [3, 3, 3]
    stream = UniformStream(np.random.default_rng(5))
    assert all(
        biased_play(row, 1.0, history, 3, own, rest, stride, range(2), stream) == 1
        for _ in range(50)
    )
    picks = {
        biased_play(row, 0.0, history, 3, own, rest, stride, range(2), stream, "value")
        for _ in range(50)
    }
    assert picks == {0}
    picks = {
        biased_play(row, 0.0, history, 3, own, rest, stride, range(2), stream, "uniform")
        for _ in range(50)
    }
    assert picks == {0, 1}


def test_best_response_breaks_ties_by_value_first():
    # others sampled at 2 only: own actions 0 and 1 both score 1 (threshold 4); own action 1
    # belongs to the row's best joint action (1, 0) = 9, so it wins without a draw
    (own, rest, stride) = player_views((3, 3))[0]
    row = [0, 0, 5, 9, 0, 5, 0, 0, 0]
    stream = UniformStream(np.random.default_rng(0))
    before = stream.rng.bit_generator.state, stream.position
    assert best_response(row, 4.0, [2, 2, 2], rest, stride, range(3), stream, own) == 1
    assert (stream.rng.bit_generator.state, stream.position) == before
    # uniformly (no `own`), both tied actions come up
    picks = {best_response(row, 4.0, [2, 2, 2], rest, stride, range(3), stream) for _ in range(40)}
    assert picks == {0, 1}


# ---------------------------------------------------------------------- coordination
SEEDS = range(100)
ROUNDS = 400


@pytest.mark.parametrize("name", list(GAMES))
def test_bap_coordinates_on_an_optimal_joint_action_and_stays(name):
    payoff = GAMES[name]
    optimal = set(np.flatnonzero(payoff.ravel() == payoff.max()).tolist())
    conventions = set()
    for seed in SEEDS:
        played = play_bap(payoff, seed, ROUNDS)
        last = played[-1]
        assert last in optimal, f"seed {seed} ended on joint action {last}"
        # absorbed: once the whole history is the convention, BAP repeats it forever
        m = 3 * (payoff.ndim + 2)
        first = next(i for i in range(len(played)) if played[i : i + m] == [last] * m)
        assert all(a == last for a in played[first:]), f"seed {seed} left its convention"
        assert first < ROUNDS - 2 * m
        conventions.add(last)
    if len(optimal) > 1:  # the convention is not fixed in advance: seeds find different optima
        assert len(conventions) > 1


def test_independent_argmax_miscoordinates_where_bap_does_not():
    """The contrast of the paper's Fig. 2: independent arg-max with random ties over the three
    optimal joint actions coordinates in only 1/3 of the plays; BAP's plays end coordinated."""
    row = DIAGONAL_3x3.ravel()
    best = np.flatnonzero(row == row.max())
    rng = np.random.default_rng(6)
    trials = 3000
    picks = [(best[rng.integers(3)] // 3, best[rng.integers(3)] % 3) for _ in range(trials)]
    hits = sum(row[a * 3 + b] == row.max() for a, b in picks)
    assert abs(hits / trials - 1 / 3) < 5 * math.sqrt((1 / 3) * (2 / 3) / trials)
    assert all(play_bap(DIAGONAL_3x3, seed, ROUNDS)[-1] in best for seed in range(20))


def test_predict_without_a_convention_plays_one_joint_action():
    """Seen on grid 2x2 (seed 3): the history's convention (joint action 2) has dropped out of
    the epsilon-optimal set after a Q update. Best responses to that stale sample gave robot 0
    its part of joint action 4 and robot 1 its part of joint action 1, together joint action 5,
    a wall bump that `predict` (whose history does not move) repeated until truncation. Without
    a convention in the sample, `predict` plays every robot's part of the row's best joint
    action: one joint action, with no communication, because the robots' rows are equal."""
    row = [16.98, 17.69, 17.67, 17.62, 17.70, 16.83, 16.84, 8.94, 17.32, 6.94, 6.89, 16.57,
           17.67, 16.84, 16.83, 7.86]  # fmt: skip
    history = [2] * 11 + [12]
    views = player_views((4, 4))
    stream = UniformStream(np.random.default_rng(0))

    def joint(respond: bool) -> int:
        parts = [
            biased_play(
                row, 0.02, history, 3, own, rest, stride, range(4), stream, "value", respond
            )
            for own, rest, stride in views
        ]
        return parts[0] * 4 + parts[1]

    assert joint(respond=False) == int(np.argmax(row)) == 4
    assert {joint(respond=True) for _ in range(20)} == {5}, "the learning rule best-responds"
