"""Greedy evaluations of one run: the periodic ones while it trains and the final one.

Every ``eval_interval`` steps the greedy (`predict`) policy plays ``eval_episodes`` episodes on
a fresh copy of the world (episode ``i`` seeded ``EVAL_SEED + i``); the first step at which
`Evaluation.coordinated(V*)` holds (success >= 99%, discounted return >= 98% of V*) is the run's
steps to coordination. The final evaluation plays ``final_episodes`` episodes (``FINAL_SEED +
i``). Their time is counted apart from the training time. Runs on the compiled backend are
evaluated compiled too (`cql_agents.fast.evaluate_compiled`, seconds for thousands of episodes):
their episodes start from one seeded reset and continue the streams (``reseed=False`` in
`cql_agents.metrics.evaluate`), and their reference planners play episodes drawn the same way.

The planners of `registry.reference_policies` are evaluated on the same episodes as the
learner: under sensor noise (the belief worlds, where no policy reaches V*) Q*-MLS and QMDP; on a
world whose exact model is over its budget the prioritised planner (beyond 4 robots the only
reference: factored V* is out of reach too). Every evaluation row then carries
``eval_reference_ratio`` (return / the first reference's); the steps to the reference are those
of the first evaluation whose return is >= `REFERENCE_SHARE` of the first reference's.
"""

from __future__ import annotations

import functools
import math
import time
from dataclasses import asdict
from typing import Any

from cql_agents.metrics import Evaluation, evaluate
from topo_nav import registry
from topo_nav.spec import RunSettings

EVAL_SEED, FINAL_SEED = 10_000, 20_000
REFERENCE_SHARE = 0.95  # of the first reference's return (Q*-MLS: the belief worlds' target)


def compiled(settings: RunSettings) -> bool:
    """Whether the run's evaluations are compiled (runs on the compiled backend)."""
    return settings["backend"] == "numba"


@functools.lru_cache(maxsize=16)
def _planner_results(
    env: str, env_options: tuple, robots: int | None, episodes: int, seed: int, reseed: bool
) -> dict:
    """The reference planners' evaluations of world `env` with `robots` robots (cached: every
    run of a sweep evaluates on the same episodes)."""
    world = registry.make_env_fn(env, dict(env_options), robots=robots)()
    return {
        name: asdict(evaluate(policy, world, episodes=episodes, seed=seed, reseed=reseed))
        for name, policy in registry.reference_policies(world).items()
    }


def reference_results(
    env: str, env_options: dict, robots: int | None, settings: RunSettings
) -> dict[str, dict]:
    """``{"eval": ..., "final": ...}``: the reference planners' evaluations on the periodic and
    on the final evaluation's episodes (each ``{}`` on a world without reference planners)."""
    frozen, reseed = tuple(sorted(env_options.items())), not compiled(settings)
    periodic, final = settings["eval_episodes"], settings["final_episodes"]
    return {
        "eval": _planner_results(env, frozen, robots, periodic, EVAL_SEED, reseed),
        "final": _planner_results(env, frozen, robots, final, FINAL_SEED, reseed),
    }


def evaluate_as_run(
    policy: Any, env: Any, episodes: int, seed: int, settings: RunSettings
) -> Evaluation:
    """`episodes` greedy episodes of `policy` on `env` as the run of `settings` evaluates them:
    compiled (`evaluate_compiled`, its episodes continuing one stream) for a compiled tabular
    run, else `cql_agents.metrics.evaluate` (episode i reseeded with seed + i)."""
    if not compiled(settings):
        return evaluate(policy, env, episodes=episodes, seed=seed)
    from cql_agents.fast import evaluate_compiled  # the [fast] extra: numba

    out = evaluate_compiled(policy, env, episodes, seed)
    return Evaluation.of_episodes(
        out["discounted_return"], out["success"], out["collisions"] > 0, out["length"]
    )


class Evaluator:
    """The greedy evaluations of one run on `env`, against V* and the reference planners.

    `periodic` records one evaluation row per step evaluated (`rows`) and the first steps that
    were coordinated (`steps_to_coordination`) and at the reference (`steps_to_reference`);
    `final` runs the final evaluation; `time` adds up the seconds they took.
    """

    def __init__(
        self, env: Any, v_star: float | None, settings: RunSettings, references: dict[str, dict]
    ) -> None:
        self.env, self.v_star, self.settings = env, v_star, settings
        self._references = references
        self.reference = {  # the first reference planner's return (see `reference_policies`)
            key: next(iter(results.values()))["mean_discounted_return"] if results else None
            for key, results in references.items()
        }
        self.rows: dict[int, dict] = {}
        self.steps_to_coordination: int | None = None
        self.steps_to_reference: int | None = None
        self.time = 0.0

    @property
    def references(self) -> dict[str, dict] | None:
        """The planners' evaluations, None on a world without reference planners."""
        return self._references if self.reference["final"] else None

    def row(self, evaluation: Evaluation) -> dict:
        """The ``eval_*`` columns of a metrics row (ratios to the periodic references)."""
        value = evaluation.mean_discounted_return
        reference = self.reference["eval"]
        return {
            "eval_success_rate": evaluation.success_rate,
            "eval_collision_rate": evaluation.collision_rate,
            "eval_discounted_return": value,
            "eval_return_ratio": value / self.v_star if self.v_star else math.nan,
            "eval_return_se": evaluation.return_standard_error,
            "eval_reference_ratio": value / reference if reference else math.nan,
        }

    def periodic(self, step: int, policy: Any) -> None:
        """Evaluate `policy` at `step` on the periodic episodes and record its row."""
        tick = time.perf_counter()
        result = evaluate_as_run(
            policy, self.env, self.settings["eval_episodes"], EVAL_SEED, self.settings
        )
        self.time += time.perf_counter() - tick
        self.rows[step] = row = self.row(result)
        if self.steps_to_coordination is None and result.coordinated(self.v_star):
            self.steps_to_coordination = step
        if self.steps_to_reference is None and row["eval_reference_ratio"] >= REFERENCE_SHARE:
            self.steps_to_reference = step

    def final(self, policy: Any) -> Evaluation:
        """Evaluate `policy` on the final evaluation's episodes."""
        tick = time.perf_counter()
        result = evaluate_as_run(
            policy, self.env, self.settings["final_episodes"], FINAL_SEED, self.settings
        )
        self.time += time.perf_counter() - tick
        return result

    def final_dict(self, final: Evaluation) -> dict:
        """`final` as the summary's ``final_evaluation``: its fields and the two ratios."""
        value = final.mean_discounted_return
        reference = self.reference["final"]
        return asdict(final) | {
            "return_ratio": value / self.v_star if self.v_star else None,
            "reference_ratio": value / reference if reference else None,
        }
