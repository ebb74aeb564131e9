"""One training run: train a `RunSpec` into its directory, check it is finished, load it back.

`train_run` holds the run directory's lock while it trains with the trainer of the algorithm's
family (`topo_nav.training`), evaluates the greedy policy periodically and at the end
(`topo_nav.evaluation`), and writes ``metrics.csv``, the model and, last, ``summary.json`` with
the size and sha256 of the other two (`topo_nav.run_files`); it returns the `RunSummary`.
`run_one` does the same into ``<out_dir>/<run_id>/``, the unit of a sweep.

A run is finished (`check_finished`) when its summary was written for the same spec, by the same
topo-nav version with the same run settings, every file it records has the recorded size and
sha256, and the map file it was trained on (option ``map``) still has the recorded sha256.
`load_run` loads a finished run's policy; an SB3 model only with ``trust_pickle=True``.
"""

from __future__ import annotations

import importlib.util
import logging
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
    LOCK,
    METRICS,
    SUMMARY,
    RunFileError,
    check_run_dir,
    file_record,
    inside,
    load_summary,
    locked,
    prepare_run_dir,
    run_dir_of,
    verify_files,
    write_metrics,
    write_summary,
)
from topo_nav.spec import RunSpec, run_settings
from topo_nav.summary import RunSummary
from topo_nav.training import TRAINERS

log = logging.getLogger(__name__)


class UntrustedModelError(ValueError):
    """Loading the model would unpickle it, and the caller did not pass ``trust_pickle=True``."""


def package_version() -> str | None:
    """The installed topo-nav version (None when it is not installed)."""
    try:
        return metadata.version("topo-nav")
    except metadata.PackageNotFoundError:
        return None


def train_run(spec: RunSpec, run_dir: str | Path, progress_bar: bool = False) -> RunSummary:
    """Train `spec` and write its files into `run_dir` (created; a `RunFileError` when it is a
    symbolic link); returns the summary."""
    run_dir = Path(run_dir)
    check_run_dir(run_dir)
    with locked(run_dir / LOCK, f"run directory {run_dir}"):
        return _train_locked(spec, run_dir, progress_bar)


def _train_locked(spec: RunSpec, run_dir: Path, progress_bar: bool) -> RunSummary:
    env_options, _, hyper = registry.split_options(spec.options_dict)
    settings = run_settings(spec)
    family = registry.algo_entry(spec.algo).family
    map_sha256 = registry.map_sha256(env_options["map"]) if "map" in env_options else None
    env_fn = registry.make_env_fn(spec.env, env_options, robots=spec.robots)
    eval_env = env_fn()
    v_star = registry.optimal_value(eval_env)
    prepare_run_dir(run_dir)
    references = reference_results(spec.env, env_options, spec.robots, settings)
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
        map_sha256=map_sha256,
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
        files={name: file_record(run_dir / name) for name in (training.model_file, METRICS)},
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


def check_map(spec: RunSpec, summary: RunSummary) -> None:
    """A ValueError when the run was trained on a map file (option ``map``) whose bytes have
    changed since; runs written before the hash was recorded are only warned about."""
    path = spec.options_dict.get("map")
    if path is None:
        return
    if summary.map_sha256 is None:
        log.warning(
            "%s records no hash of its map %s: cannot check it is unchanged", spec.run_id, path
        )
        return
    now = registry.map_sha256(str(path))
    if now != summary.map_sha256:
        raise ValueError(
            f"map file {path} changed since run {spec.run_id} was trained on it (sha256 "
            f"{summary.map_sha256[:12]}... then, {now[:12]}... now): restore that map or train again"
        )


def check_finished(spec: RunSpec, run_dir: Path) -> RunSummary:
    """The summary of `run_dir` when it holds a finished run of `spec`: written for `spec` by
    this topo-nav version with the same settings, its files as recorded, its map unchanged.
    Otherwise a ValueError (a `RunFileError` for the run's files) saying why not."""
    summary = load_summary(run_dir)
    where = run_dir / SUMMARY
    if summary.spec != spec:
        raise RunFileError(f"{where} was written for another spec, {summary.spec.to_dict()}")
    version = summary.versions.get("topo-nav")
    if version != package_version():
        raise RunFileError(
            f"{where} was written by topo-nav {version}, this is {package_version()}"
        )
    if summary.settings != run_settings(spec):
        raise RunFileError(f"{where} was written with other run settings, {summary.settings}")
    if summary.files is None:
        raise RunFileError(f"{where} records no sizes and hashes of the run's files")
    verify_files(run_dir, summary.files, required=(summary.model, METRICS))
    check_map(spec, summary)
    return summary


def finished_summary(spec: RunSpec, out_dir: str | Path) -> RunSummary | None:
    """The summary in ``out_dir/<run_id>/`` when it holds a finished run of `spec`
    (`check_finished`), else None; a summary found there but not accepted is logged (a warning
    saying why) and the run counts as unfinished."""
    run_dir = run_dir_of(spec, out_dir)
    if not (run_dir / SUMMARY).exists():
        return None
    try:
        return check_finished(spec, run_dir)
    except ValueError as error:
        log.warning("%s; it will run again", error)
        return None


def is_finished(spec: RunSpec, out_dir: str | Path) -> bool:
    """True when ``out_dir/<run_id>/`` holds a finished run of `spec` (`check_finished`)."""
    return finished_summary(spec, out_dir) is not None


def load_run(
    run_dir: str | Path, *, trust_pickle: bool = False, **env_kwargs
) -> tuple[RunSummary, Any, Callable[[], Any]]:
    """(summary, policy, env_fn) of a finished run directory; env_kwargs go to the world.

    The loader is the one of the spec's algorithm. A tabular model is read without pickle; an
    SB3 model (``model.zip``) is unpickled by SB3, which runs any code the file holds, so it is
    loaded only with ``trust_pickle=True`` (an `UntrustedModelError` otherwise). The model must
    lie inside `run_dir` (symlinks followed), and the files' sizes and sha256, when recorded (all
    but runs written before), must match.
    """
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise ValueError(f"no run directory {run_dir}")
    summary = load_summary(run_dir)
    if summary.files is not None:
        verify_files(run_dir, summary.files, required=(summary.model,))
    spec = summary.spec
    family = registry.algo_entry(spec.algo).family
    if summary.family != family:
        raise RunFileError(
            f"{run_dir / SUMMARY} gives family {summary.family!r}, but {spec.algo} is {family!r}"
        )
    path = inside(run_dir, summary.model)
    if not path.is_file():
        raise RunFileError(f"{run_dir} has no saved model {summary.model}")
    if family == "sb3" and not trust_pickle:
        raise UntrustedModelError(
            f"{path} is a Stable-Baselines3 model, and loading it unpickles it (cloudpickle), "
            "which runs any code the file holds: load it only from a run you trust, with "
            "--trust-pickle (trust_pickle=True in the API)"
        )
    check_map(spec, summary)
    env_options, _, _ = registry.split_options(spec.options_dict)
    env_fn = registry.make_env_fn(spec.env, env_options, robots=spec.robots, **env_kwargs)
    if family == "tabular":
        # on the backend it was trained on: a compiled run's tables stay the kernel's arrays
        backend = summary.settings.get("backend", "python")
        if backend == "numba" and importlib.util.find_spec("numba") is None:
            backend = "python"
        policy = registry.tabular_class(spec.algo).load(path, env_fn(), backend=backend)
    else:
        policy = registry.load_sb3(path, env_fn)
    return summary, policy, env_fn
