"""One training run: train a `RunSpec` into its directory, check it is finished, load it back.

`train_run` trains with the trainer of the algorithm's family (`topo_nav.training`), evaluates
the greedy policy periodically and at the end (`topo_nav.evaluation`), and writes
``metrics.csv``, the model and, last, ``summary.json`` (`topo_nav.run_files`); it returns the
`RunSummary`. `run_one` does the same into ``<out_dir>/<run_id>/``, the unit of a sweep.
"""

from __future__ import annotations

import os
import platform
import time
from collections.abc import Callable
from importlib import metadata
from pathlib import Path
from typing import Any

from topo_nav import registry
from topo_nav.evaluation import Evaluator, reference_results
from topo_nav.run_files import (
    METRICS,
    SUMMARY,
    prepare_run_dir,
    read_summary,
    run_dir_of,
    write_metrics,
    write_summary,
)
from topo_nav.spec import RunSpec, run_settings
from topo_nav.summary import RunSummary
from topo_nav.training import TRAINERS


def train_run(spec: RunSpec, run_dir: str | Path, progress_bar: bool = False) -> RunSummary:
    """Train `spec` and write its files into `run_dir` (created); returns the summary."""
    run_dir = Path(run_dir)
    env_options, _, hyper = registry.split_options(spec.options_dict)
    settings = run_settings(spec)
    family = registry.algo_entry(spec.algo).family
    env_fn = registry.make_env_fn(spec.env, env_options)
    eval_env = env_fn()
    v_star = registry.optimal_value(eval_env)
    prepare_run_dir(run_dir)
    references = reference_results(spec.env, env_options, settings)
    evaluator = Evaluator(eval_env, v_star, settings, references)
    training = TRAINERS[family](
        spec,
        env_fn,
        evaluator,
        run_dir,
        settings=settings,
        hyper=hyper,
        progress_bar=progress_bar,
    )
    rows = _with_throughput_and_evaluations(training.rows, evaluator.rows)
    final = evaluator.final(training.policy)
    coordinated = bool(final.coordinated(v_star))
    steps_to_coordination = evaluator.steps_to_coordination
    if steps_to_coordination is None and coordinated:
        steps_to_coordination = spec.steps  # the final evaluation is the first to pass
    if training.final_in_last_row:
        rows[-1].update(evaluator.row(final))
    write_metrics(run_dir / METRICS, rows)
    summary = RunSummary(
        spec=spec,
        family=family,
        hyperparameters=training.hyperparameters,
        settings=settings,
        versions=_versions(family, settings["backend"]),
        machine=machine(),
        optimal_value=v_star,
        final_evaluation=evaluator.final_dict(final),
        coordinated=coordinated,
        steps_to_coordination=steps_to_coordination,
        coordination_checked="periodic",
        references=evaluator.references,
        steps_to_reference=evaluator.steps_to_reference,
        model=training.model_file,
        train_time=training.train_time,
        eval_time=evaluator.time,
        wall_time=training.train_time + evaluator.time,
        steps_per_second=spec.steps / max(training.train_time, 1e-9),
        finished_at=time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    )
    write_summary(run_dir, summary)
    return summary


def _with_throughput_and_evaluations(rows: list[dict], evaluations: dict[int, dict]) -> list:
    """`rows` with ``steps_per_second`` over each interval and the evaluation at their step."""
    previous = (0, 0.0)
    for row in rows:
        step = int(row["step"])
        row["steps_per_second"] = (step - previous[0]) / max(row["wall_time"] - previous[1], 1e-9)
        previous = (step, row["wall_time"])
        row.update(evaluations.get(step, {}))
    return rows


def _versions(family: str, backend: str) -> dict[str, str | None]:
    names = ["topo-nav", "numpy", "pettingzoo", "gymnasium"]
    if family == "sb3":
        names += ["stable-baselines3", "torch"]
    if backend == "numba":
        names.append("numba")
    versions: dict[str, str | None] = {"python": platform.python_version()}
    for name in names:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = None
    return versions


def machine() -> dict[str, Any]:
    return {
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
    }


def run_one(spec: RunSpec, out_dir: str | Path) -> RunSummary:
    """Train `spec` into ``out_dir/<run_id>/``; returns its summary."""
    return train_run(spec, run_dir_of(spec, out_dir))


RunFn = Callable[[RunSpec, Path], RunSummary]  # run_one and anything that stands in for it


def finished_summary(spec: RunSpec, out_dir: str | Path) -> RunSummary | None:
    """The summary in ``out_dir/<run_id>/`` when it was written for this spec, else None."""
    summary = read_summary(run_dir_of(spec, out_dir))
    return summary if summary is not None and summary.spec == spec else None


def is_finished(spec: RunSpec, out_dir: str | Path) -> bool:
    """True when ``out_dir/<run_id>/summary.json`` exists and was written for this spec."""
    return finished_summary(spec, out_dir) is not None


def load_run(run_dir: str | Path, **env_kwargs) -> tuple[RunSummary, Any, Callable[[], Any]]:
    """(summary, policy, env_fn) of a finished run directory; env_kwargs go to the world."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise ValueError(f"no run directory {run_dir}")
    summary = read_summary(run_dir)
    if summary is None:
        raise ValueError(f"{run_dir} holds no finished run (no readable {SUMMARY})")
    spec = summary.spec
    env_options, _, _ = registry.split_options(spec.options_dict)
    env_fn = registry.make_env_fn(spec.env, env_options, **env_kwargs)
    path = run_dir / summary.model
    if not path.exists():
        raise ValueError(f"{run_dir} has no saved model {summary.model}")
    if summary.family == "tabular":
        policy = registry.tabular_class(spec.algo).load(path, env_fn())
    else:
        policy = registry.load_sb3(path, env_fn)
    return summary, policy, env_fn
