"""Reference policies, and their Monte-Carlo evaluation.

Where V* cannot be computed (teams past the factored solver's reach), `PrioritizedPlanner`
(`topo_nav_env.prioritized`: prioritised space-time A* on the map, replanned every step from
the joint pose) is the reference the learners are measured against; see
docs/planner_reference.md. The rest of this module is about sensor noise:

With ``BeliefStateWrapper(env, sensor_noise > 0)`` no policy that acts on what the robots sense
reaches V*, so learners on the wrapped env are compared with planners that use the *same
information* (the wrapper's belief) and the *true* Q* of the model:

```python
from topo_nav_env import maze_v0
from topo_nav_env.planners import QMDP, QStarMLS, evaluate_monte_carlo, paired_difference
from topo_nav_env.wrappers import BeliefStateWrapper

env = BeliefStateWrapper(maze_v0.parallel_env(), sensor_noise=0.1, output="mls")
mls = evaluate_monte_carlo(env, QStarMLS(env), episodes=1000, seed=0)
qmdp = evaluate_monte_carlo(env, QMDP(env), episodes=1000, seed=0)
gain, gain_se = paired_difference(qmdp, mls)   # same episodes: a paired comparison
```

## Planners
Both are bound to one `BeliefStateWrapper` and use ``Q* = solve.optimal_q(model)`` of its base
env's model (value iteration, computed once per model and cached weakly by `solve`), or a `q`
passed in. ``predict(observations)`` returns a dict agent -> action (Python ints) for the agents
in `observations`, like the learners' ``predict``.

- `QStarMLS`: ``arg max_a Q*(s_mls, a)`` at the most likely joint state (the paper's decision
  rule, with the true Q*). With ``output="mls"`` ``s_mls`` is read from the observation (the
  decoded most likely joint pose every robot sees), else from ``wrapper.most_likely_state``.
- `QMDP`: ``arg max_a sum_s b(s) Q*(s, a)`` (Littman, Cassandra & Kaelbling 1995), the belief
  ``b`` being the observation with ``output="belief"``, else ``wrapper.belief``; the sum runs
  over the belief's support only.

Ties go to the lowest joint index (``np.argmax``; values compared exactly, as in
`solve.greedy_policy`). A joint index decodes to per-robot actions with the first agent most
significant (``model.decode_actions``, mixed radix ``model.action_counts``). With
``sensor_noise=0`` the belief is a point mass on the true state, so both planners act exactly as
``solve.greedy_policy(Q*)`` on the true state.

## Evaluation and common random numbers
`evaluate_monte_carlo` runs episode ``i`` (0-based) after ``env.reset(seed=seed + i)``, as
`cql_agents.metrics.evaluate` does. Re-seeding every episode (rather than seeding once and
continuing the streams) keeps policies aligned after their episodes have had different
lengths, so two policies evaluated with the same env and `seed` share, episode by episode:

- the initial state (the base env draws it from its ``np_random``, re-seeded by the reset);
- on a `TeamNavEnv`, the uniform that draws the joint outcome of step ``t``: one uniform per step
  from ``np_random``, so step ``t`` of episode ``i`` uses the same uniform under every policy
  (the same outcome whenever the state and joint action agree, correlated outcomes otherwise);
- under a `BeliefStateWrapper` with noise > 0, the sensor's uniforms: one per robot per reading
  from the wrapper's own stream (re-seeded by the same reset), so whether robot ``k`` misreads at
  step ``t`` of episode ``i``, and which neighbour rank it reads, is the same under every policy.

This is what makes `paired_difference` (the mean and SE of the per-episode difference) much
tighter than the two SEs combined. Episodes of one evaluation are independent only as far as
the seeds ``seed, seed + 1, ...`` give independent streams; evaluations with overlapping seed
ranges share episodes (use disjoint ranges for independent estimates). The policy's own state,
if any, is not reset between episodes.

Per episode: the discounted team return ``sum_t gamma^t r_t`` (the first agent's reward; gamma
defaults to the world's, its model's), success (the episode terminated, i.e. the joint goal was reached, and
no step reported ``infos[agent]["collision"]``), collision (some step did) and length. The
standard error is the sample standard deviation (``ddof=1``) over ``sqrt(n)``. With
``target_se`` the evaluation runs at least `episodes` episodes, then one more at a time until
the SE is at most ``target_se`` or ``max_episodes`` episodes have run. The stopping rule looks
at the returns, so that mean is not exactly unbiased; the bias is negligible when the target
needs many episodes (hundreds or more), which a target of ~1% of V* does.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
from pettingzoo import ParallelEnv

from topo_nav_env.checks import check_int
from topo_nav_env.prioritized import PrioritizedPlanner
from topo_nav_env.solve import optimal_q
from topo_nav_env.wrappers.belief import BeliefStateWrapper

__all__ = [
    "QMDP",
    "MonteCarloEvaluation",
    "Policy",
    "PrioritizedPlanner",
    "QStarMLS",
    "evaluate_monte_carlo",
    "paired_difference",
    "standard_error",
]


class Policy(Protocol):
    """Anything with the learners' ``predict(observations) -> dict agent -> action``."""

    def predict(self, observations: dict[str, Any]) -> dict[str, int]: ...


# ---------------------------------------------------------------------- planners
class _BeliefPlanner:
    """Shared set-up: the wrapper, Q*, the joint-action decoding table."""

    def __init__(self, wrapper: BeliefStateWrapper, q: np.ndarray | None = None) -> None:
        if not isinstance(wrapper, BeliefStateWrapper):
            raise TypeError(f"wrapper must be a BeliefStateWrapper, got {type(wrapper).__name__}")
        model = wrapper.unwrapped.model
        shape = (model.num_states, model.num_joint_actions)
        if q is None:
            q = optimal_q(model)
        else:
            q = np.asarray(q, dtype=float)
            if q.shape != shape:
                raise ValueError(
                    f"q must have shape {shape} (states, joint actions), got {q.shape}"
                )
            if not np.isfinite(q).all():
                raise ValueError("q must be finite")
        self.wrapper = wrapper
        self.q = q
        self.model = model
        agents = list(wrapper.possible_agents)
        decoded = np.asarray(model.decode_actions(np.arange(model.num_joint_actions)))
        rows = decoded.reshape(model.num_joint_actions, len(agents)).tolist()
        self._joint_actions = [dict(zip(agents, row, strict=True)) for row in rows]
        self._strides = np.asarray(
            [int(np.prod(model.pose_counts[k + 1 :])) for k in range(len(agents))], dtype=np.int64
        )

    def joint_action(self, observations: dict[str, Any]) -> int:
        """The chosen joint action index (see the subclass)."""
        raise NotImplementedError

    def predict(self, observations: dict[str, Any]) -> dict[str, int]:
        """Each agent's action (Python ints), for the agents in `observations`."""
        if not isinstance(observations, dict) or not observations:
            raise ValueError("observations must be a non-empty dict agent -> observation")
        actions = self._joint_actions[self.joint_action(observations)]
        try:
            return {agent: actions[agent] for agent in observations}
        except KeyError as err:
            raise ValueError(
                f"unknown agent {err.args[0]!r}; agents are {list(self.wrapper.possible_agents)}"
            ) from None


class QStarMLS(_BeliefPlanner):
    """``arg max_a Q*(most likely joint state, a)``: the paper's rule with the true Q*.

    Args:
        wrapper: the `BeliefStateWrapper` whose episodes the planner acts in.
        q: Q* of ``wrapper.unwrapped.model`` (default: `solve.optimal_q`, cached per model).
    """

    def most_likely_state(self, observations: dict[str, Any]) -> int:
        """The most likely joint state: decoded from the observation with ``output="mls"`` and
        ``obs_type="pose"``, else the wrapper's."""
        if self.wrapper.output == "mls" and self.wrapper.obs_type == "pose":
            poses = np.asarray(next(iter(observations.values())), dtype=np.int64)
            return int(poses @ self._strides)
        return self.wrapper.most_likely_state

    def joint_action(self, observations: dict[str, Any]) -> int:
        return int(np.argmax(self.q[self.most_likely_state(observations)]))


class QMDP(_BeliefPlanner):
    """``arg max_a sum_s b(s) Q*(s, a)``: Q* averaged over the belief.

    Args:
        wrapper: the `BeliefStateWrapper` whose episodes the planner acts in.
        q: Q* of ``wrapper.unwrapped.model`` (default: `solve.optimal_q`, cached per model).
    """

    def action_values(self, observations: dict[str, Any]) -> np.ndarray:
        """``sum_s b(s) Q*(s, .)`` for the current belief, shape (num_joint_actions,)."""
        if self.wrapper.output == "belief":
            belief = np.asarray(next(iter(observations.values())), dtype=float)
        else:
            belief = self.wrapper.belief
        support = np.flatnonzero(belief > 0)  # much faster than flatnonzero(belief)
        return belief[support] @ self.q[support]

    def joint_action(self, observations: dict[str, Any]) -> int:
        return int(np.argmax(self.action_values(observations)))


# ---------------------------------------------------------------------- evaluation
@dataclass(frozen=True)
class MonteCarloEvaluation:
    """Monte-Carlo estimates over `episodes` episodes (episode ``i`` seeded ``seed + i``)."""

    episodes: int
    mean_return: float  # mean discounted team return
    standard_error: float  # sample std (ddof=1) / sqrt(episodes); NaN for one episode
    success_rate: float  # terminated (joint goal) with no collision during the episode
    collision_rate: float  # share of episodes with at least one collision
    mean_length: float  # mean steps per episode
    seed: int
    gamma: float
    returns: tuple[float, ...] = field(repr=False)  # per-episode discounted returns, in order


def standard_error(values: Any) -> float:
    """Sample standard deviation (``ddof=1``) over ``sqrt(n)``; NaN for fewer than 2 values."""
    values = np.asarray(values, dtype=float).ravel()
    if values.size < 2:
        return math.nan
    return float(np.std(values, ddof=1) / math.sqrt(values.size))


def paired_difference(a: MonteCarloEvaluation, b: MonteCarloEvaluation) -> tuple[float, float]:
    """Mean and standard error of the per-episode return difference ``a - b``.

    Both evaluations must cover the same episodes (same seed and count), so the difference is
    paired on common random numbers (module docstring)."""
    for name, value in (("a", a), ("b", b)):
        if not isinstance(value, MonteCarloEvaluation):
            raise TypeError(f"{name} must be a MonteCarloEvaluation, got {type(value).__name__}")
    if (a.seed, a.episodes) != (b.seed, b.episodes):
        raise ValueError(
            f"a and b must cover the same episodes: a has seed {a.seed}, {a.episodes} episodes; "
            f"b has seed {b.seed}, {b.episodes} episodes"
        )
    diff = np.subtract(a.returns, b.returns)
    return float(diff.mean()), standard_error(diff)


def _check_positive(name: str, value: Any, maximum: float = math.inf) -> float:
    if (
        not isinstance(value, numbers.Real)
        or isinstance(value, bool)
        or not 0.0 < float(value) <= maximum
    ):
        bound = "a positive finite number" if maximum == math.inf else f"in (0, {maximum}]"
        raise ValueError(f"{name} must be {bound}, got {value!r}")
    return float(value)


def _wraps(env: Any, inner: Any) -> bool:
    """Whether `inner` is `env` or one of the envs it wraps (through ``.env``)."""
    while env is not None:
        if env is inner:
            return True
        env = getattr(env, "env", None)
    return False


def evaluate_monte_carlo(
    env: ParallelEnv,
    policy: Policy,
    episodes: int,
    seed: int,
    gamma: float | None = None,
    *,
    target_se: float | None = None,
    max_episodes: int = 100_000,
) -> MonteCarloEvaluation:
    """Run episodes of ``policy.predict`` on the ParallelEnv `env` (module docstring).

    Args:
        env: the env the policy acts in (for the planners: the wrapper they are bound to).
        policy: anything with ``predict(observations) -> dict agent -> action``.
        episodes: number of episodes; with `target_se`, the minimum number.
        seed: episode ``i`` starts with ``env.reset(seed=seed + i)``.
        gamma: discount of the returns (default: ``env.unwrapped.gamma``, the model's).
        target_se: keep running, one episode at a time, until the SE is at most this (e.g.
            ``0.01 * V*``) or `max_episodes` have run.
        max_episodes: the cap with `target_se` (ignored without it).
    """
    if not isinstance(env, ParallelEnv):
        raise TypeError(f"env must be a PettingZoo ParallelEnv, got {type(env).__name__}")
    if not callable(getattr(policy, "predict", None)):
        raise TypeError(f"policy must have a predict(observations) method, got {policy!r}")
    bound = getattr(policy, "wrapper", None)
    if isinstance(bound, BeliefStateWrapper) and not _wraps(env, bound):
        raise ValueError("policy is bound to a BeliefStateWrapper that is not env or inside it")
    episodes = check_int("episodes", episodes, 1)
    seed = check_int("seed", seed, 0)
    if gamma is None:  # a world's own discount, its model's (read without building the model)
        gamma = getattr(env.unwrapped, "gamma", None)
        if gamma is None:
            raise ValueError("gamma is required: env has no discount to take it from")
    gamma = _check_positive("gamma", gamma, 1.0)
    if target_se is not None:
        target_se = _check_positive("target_se", target_se)
        max_episodes = check_int("max_episodes", max_episodes, episodes)

    returns: list[float] = []
    lengths: list[int] = []
    successes = collisions = 0
    mean = m2 = 0.0  # Welford's running moments, for the stopping rule
    while True:
        observations, _ = env.reset(seed=seed + len(returns))
        total, discount, steps, hit, reached = 0.0, 1.0, 0, False, False
        while env.agents:
            observations, rewards, terminations, _, infos = env.step(policy.predict(observations))
            total += discount * float(next(iter(rewards.values())))
            discount *= gamma
            steps += 1
            hit = hit or any(info.get("collision", False) for info in infos.values())
            reached = bool(terminations) and all(terminations.values())
        returns.append(total)
        lengths.append(steps)
        successes += reached and not hit
        collisions += hit
        n = len(returns)
        delta = total - mean
        mean += delta / n
        m2 += delta * (total - mean)
        if n < episodes:
            continue
        if target_se is None or n >= max_episodes:
            break
        if n >= 2 and math.sqrt(m2 / (n - 1) / n) <= target_se:
            break

    n = len(returns)
    return MonteCarloEvaluation(
        episodes=n,
        mean_return=float(np.mean(returns)),
        standard_error=standard_error(returns),
        success_rate=successes / n,
        collision_rate=collisions / n,
        mean_length=float(np.mean(lengths)),
        seed=seed,
        gamma=gamma,
        returns=tuple(returns),
    )
