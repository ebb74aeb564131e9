"""Biased adaptive play (Young 1993; Wang & Sandholm 2003) on an epsilon-optimal virtual game.

Pure functions of one robot's view: its Q row over joint actions, its history of joint actions
played in the state, and uniform draws from its own stream. Joint actions are integers; for robot
k, ``own[a]`` is its component of joint action ``a`` and ``rest[a]`` the joint action with that
component zeroed, so ``rest[a] + b * stride`` is "a with robot k playing b".
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence


def sample_without_replacement(length: int, k: int, uniform: Callable[[], float]) -> list[int]:
    """`k` distinct positions of ``range(length)`` by a partial Fisher-Yates shuffle."""
    positions = list(range(length))
    for i in range(k):
        j = i + int(uniform() * (length - i))
        positions[i], positions[j] = positions[j], positions[i]
    return positions[:k]


def best_response(
    row: Sequence[float],
    threshold: float,
    sample: Sequence[int],
    rest: Sequence[int],
    stride: int,
    allowed: Sequence[int],
    uniform: Callable[[], float],
    own: Sequence[int] | None = None,
) -> int:
    """Own action maximising the virtual payoff against the sample's other components.

    ``EP(b) = #{a in sample : row[rest[a] + b * stride] >= threshold}``. With `own` (each joint
    action's own component), ties go to the own actions of the best joint action in the row,
    ``max_a {row[a] : own[a] = b}``; the remaining ties are broken uniformly.
    """
    others = [rest[a] for a in sample]
    best: list[int] = []
    top = -1
    for b in allowed:
        offset = b * stride
        score = 0
        for r in others:
            if row[r + offset] >= threshold:
                score += 1
        if score > top:
            top, best = score, [b]
        elif score == top:
            best.append(b)
    if own is not None and len(best) > 1:
        values = [max(q for q, o in zip(row, own, strict=True) if o == b) for b in best]
        top_value = max(values)
        best = [b for b, v in zip(best, values, strict=True) if v == top_value]
    return best[0] if len(best) == 1 else best[int(uniform() * len(best))]


def biased_play(
    row: Sequence[float],
    epsilon: float,
    history: Sequence[int],
    k: int,
    own: Sequence[int],
    rest: Sequence[int],
    stride: int,
    allowed: Sequence[int],
    uniform: Callable[[], float],
    tie_break: str = "value",
    respond: bool = True,
) -> int:
    """One BAP decision of robot k in a state (see docs/algorithm.md, steps 1-5); the best
    response breaks ties by value first (`tie_break="value"`) or uniformly (`"uniform"`).

    With ``respond=False`` (`predict`: the history does not move) a sample with no
    epsilon-optimal joint action gets the robot's part of the row's best joint action
    (`greedy_joint`) instead of a best response to that stale sample. If no entry of the history
    is epsilon-optimal, every robot's sample has none, so all robots with equal tables take this
    branch and play parts of one joint action.

    """
    threshold = max(row) - epsilon
    positions = sample_without_replacement(len(history), k, uniform)
    sample = [history[p] for p in positions]
    # (ii) some sampled joint action is epsilon-optimal; take the most recent one
    recent, recent_position = -1, -1
    for p, a in zip(positions, sample, strict=True):
        if p > recent_position and row[a] >= threshold:
            recent, recent_position = a, p
    if recent >= 0:
        # (i) every sample agrees on the others' part b, and (b_k, b) is optimal for some b_k
        others = rest[sample[0]]
        for a in sample:
            if rest[a] != others:
                break
        else:
            if own[recent] in allowed:
                return own[recent]
    if recent < 0 and not respond:
        return greedy_joint(row, own, allowed)
    by_value = own if tie_break == "value" else None
    return best_response(row, threshold, sample, rest, stride, allowed, uniform, by_value)


def greedy_joint(row: Sequence[float], own: Sequence[int], allowed: Sequence[int]) -> int:
    """Own part of the row's best joint action among those whose own part is allowed (ties: the
    lowest joint index, so robots with equal rows pick parts of one joint action)."""
    best, top = -1, -math.inf
    for a, (q, b) in enumerate(zip(row, own, strict=True)):
        if q > top and b in allowed:
            best, top = a, q
    return own[best]
