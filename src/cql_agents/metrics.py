"""Training metrics and evaluation.

Logged every `log_interval` steps of `learn` (one plain dict per row, see `Logger`):

| column | meaning |
|---|---|
| `step` | env steps so far |
| `episodes` | episodes finished so far |
| `episode_return` | mean undiscounted team return (the first agent's) of the episodes finished in the interval |
| `episode_return/<agent>` | the same for each agent (one column per possible agent: they differ when the rewards are not shared) |
| `cumulative_reward` | sum of the team reward (first agent's reward) over all steps |
| `collisions` | steps in the interval whose info reported ``"collision": True`` |
| `coordination_probability` | fraction of the interval's decisions (all robots) not taken by exploration: for CQL, the share played by BAP (the paper's curve) |
| `optimal_action_rate` | fraction of the interval's steps whose joint action is in ``argmax_a Q*(s, a)`` at the world's true state; NaN when unavailable (see below) |
| `wall_time`, `steps_per_second` | time since `learn` started, and throughput over the interval |

The ground truth of `optimal_action_rate` is decided by the team's ``optimal_metric``
(`TabularTeam.optimal_mask`), once, at the first `learn`:

| ``optimal_metric`` | dense model within ``model_budget_bytes`` | over it, factored estimate within it | neither |
|---|---|---|---|
| None (default) | the dense model's Q* | NaN, a `UserWarning` once per team | the same |
| True | the dense model's Q* | factored value iteration's Q* (`topo_nav_env.factored`) | `ModelTooLargeError` at `learn`, with both figures |
| False | NaN (no value iteration) | NaN | NaN |

Envs that are not topo_nav worlds and have no exact model log NaN (no warning); True refuses them.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

COLUMNS = (
    "step",
    "episodes",
    "episode_return",
    "cumulative_reward",
    "collisions",
    "coordination_probability",
    "optimal_action_rate",
    "wall_time",
    "steps_per_second",
)


def agent_return_column(agent: str) -> str:
    """The column of `agent`'s mean episode return."""
    return f"episode_return/{agent}"


class Logger:
    """Rows of metrics; `to_csv` writes them (`COLUMNS`, then the per-agent return columns)."""

    def __init__(self) -> None:
        self.records: list[dict] = []

    def record(self, row: dict) -> None:
        self.records.append(row)

    def to_csv(self, path: str | Path) -> None:
        extra = {key: None for row in self.records for key in row if key not in COLUMNS}
        write_csv(path, self.records, COLUMNS + tuple(extra))


def write_csv(
    path: str | Path, rows: Iterable[dict], columns: Sequence[str] = COLUMNS, missing: Any = ""
) -> None:
    """`rows` as CSV under a header of `columns`: other keys are left out, absent ones written
    as `missing`."""
    with open(path, "w", newline="") as handle:
        writer = csv.DictWriter(
            handle, fieldnames=list(columns), restval=missing, extrasaction="ignore"
        )
        writer.writeheader()
        writer.writerows(rows)


@dataclass
class IntervalStats:
    """Counters of one logging interval. `agent_returns`: each agent's sum of the episodes'
    returns, None while every agent's equals `returns_sum` (shared rewards)."""

    steps: int = 0
    decisions: int = 0
    coordinated: int = 0
    optimal: int = 0
    collisions: int = 0
    returns_sum: float = 0.0
    episodes: int = 0
    agent_returns: dict[str, float] | None = None

    def row(self, optimal_known: bool, agents: Sequence[str] = ()) -> dict:
        """The interval's columns, with an `episode_return/<agent>` column for each of `agents`."""
        nan = math.nan
        sums = self.agent_returns or dict.fromkeys(agents, self.returns_sum)
        return {
            "episode_return": self.returns_sum / self.episodes if self.episodes else nan,
            **{
                agent_return_column(agent): sums[agent] / self.episodes if self.episodes else nan
                for agent in agents
            },
            "collisions": self.collisions,
            "coordination_probability": self.coordinated / self.decisions
            if self.decisions
            else nan,
            "optimal_action_rate": self.optimal / self.steps
            if optimal_known and self.steps
            else nan,
        }


def optimal_action_mask(model, tol: float = 1e-6, states=None) -> np.ndarray:
    """``mask[s, a]``: joint action a is optimal in state s under Q* (value iteration).

    `model` is a `TabularModel`, or a topo_nav env: then Q* comes from factored value iteration
    (`topo_nav_env.factored`, for worlds whose dense model is over its budget). With `states`,
    the rows of those states only (all states of 4 robots on the warehouse: 533 MB of bools).
    """
    from topo_nav_env.model import TabularModel
    from topo_nav_env.solve import optimal_q

    if isinstance(model, TabularModel):
        q = optimal_q(model) if states is None else optimal_q(model)[np.asarray(states)]
        return q >= q.max(axis=1, keepdims=True) - tol
    from topo_nav_env.factored import factored_optimal_mask, optimal_values

    return factored_optimal_mask(model, optimal_values(model), states, tol)


@dataclass(frozen=True)
class Evaluation:
    """Outcome of greedy evaluation episodes."""

    episodes: int
    success_rate: float  # reached the joint goal with no collision on the way
    collision_rate: float  # episodes with at least one collision
    mean_discounted_return: float
    mean_length: float
    return_standard_error: float = math.nan  # sample std of the returns (ddof=1) / sqrt(n)

    @classmethod
    def of_episodes(cls, returns, successes, collided, lengths) -> Evaluation:
        """The summary of per-episode discounted returns, success and collision flags, lengths."""
        episodes = len(returns)
        return cls(
            episodes,
            float(np.mean(successes)),
            float(np.mean(collided)),
            float(np.mean(returns)),
            float(np.mean(lengths)),
            float(np.std(returns, ddof=1) / math.sqrt(episodes)) if episodes > 1 else math.nan,
        )

    def coordinated(self, optimal_value: float | None, success: float = 0.99, ratio: float = 0.98):
        """The benchmark criterion: success >= 99% and return >= 98% of V*(start)."""
        ok = self.success_rate >= success
        if optimal_value is not None:
            ok = ok and self.mean_discounted_return >= ratio * optimal_value
        return ok


def evaluate(
    policy,
    env,
    episodes: int = 200,
    seed: int = 0,
    gamma: float | None = None,
    reseed: bool = True,
) -> Evaluation:
    """Run `episodes` episodes of ``policy.predict`` on the ParallelEnv `env`.

    Episode ``i`` starts with ``env.reset(seed=seed + i)`` (`reseed`), so policies evaluated
    with the same `seed` face the same starts and random streams (common random numbers: under
    the belief wrapper the sensor's draws too), and their returns can be compared episode by
    episode. With ``reseed=False`` the first episode starts with ``env.reset(seed=seed)`` and the
    others continue the streams (``env.reset()``), as `cql_agents.fast.evaluate_compiled` does."""
    if gamma is None:
        gamma = float(getattr(getattr(env, "unwrapped", env), "gamma", 0.95))
    returns, lengths, successes, collided = [], [], [], []
    for episode in range(episodes):
        if reseed or episode == 0:
            observations, infos = env.reset(seed=seed + episode)
        else:
            observations, infos = env.reset()
        total, discount, steps, hit, reached = 0.0, 1.0, 0, False, False
        while env.agents:
            actions = policy.predict(observations)
            observations, rewards, terminations, _, infos = env.step(actions)
            total += discount * next(iter(rewards.values()))
            discount *= gamma
            steps += 1
            hit = hit or any(info.get("collision", False) for info in infos.values())
            reached = reached or all(terminations.values())
        successes.append(reached and not hit)
        collided.append(hit)
        returns.append(total)
        lengths.append(steps)
    return Evaluation.of_episodes(returns, successes, collided, lengths)
