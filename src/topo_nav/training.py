"""The two trainers of a run, one per algorithm family, both returning a `Training`.

- `train_tabular`: the learners of `cql_agents` (`registry.tabular_class`), learning in chunks of
  ``eval_interval`` steps with a greedy evaluation after each full chunk; one metrics row per
  ``log_interval`` from the learner's logger.
- `train_sb3`: the Stable-Baselines3 baselines (`registry.train_sb3`), evaluated every
  ``eval_interval`` steps through a training callback; one metrics row per evaluation (SB3 logs
  none of the learners' columns).

Both evaluate through the run's `Evaluator` (whose time is not training time) and save the model
into the run directory before returning (`run_files.atomic_write`: a temporary file renamed into
place).
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from topo_nav import registry
from topo_nav.evaluation import Evaluator
from topo_nav.run_files import atomic_write
from topo_nav.spec import RunSettings, RunSpec


@dataclass(frozen=True)
class Training:
    """What a trainer hands back.

    Attributes:
        policy: the trained model (``predict``), saved as ``model_file`` in the run directory.
        model_file: the saved model's file name.
        hyperparameters: the algorithm's hyperparameters, defaults filled in.
        rows: the metrics rows (``step``, ``wall_time`` in training seconds, and the learner's
            columns), without throughput or evaluation columns.
        train_time: seconds of training, evaluations excluded.
        final_in_last_row: the last metrics row shows the final evaluation (SB3, whose rows are
            its evaluation points).
    """

    policy: Any
    model_file: str
    hyperparameters: dict
    rows: list[dict]
    train_time: float
    final_in_last_row: bool = False


Trainer = Callable[..., Training]


def train_tabular(
    spec: RunSpec,
    env_fn: Callable[[], Any],
    evaluator: Evaluator,
    run_dir: Path,
    *,
    settings: RunSettings,
    hyper: dict,
    progress_bar: bool = False,
) -> Training:
    """Train tabular learner ``spec.algo``; `progress_bar` prints a progress line on stderr."""
    cls = registry.tabular_class(spec.algo)
    try:
        model = cls(env_fn(), seed=spec.seed, backend=settings["backend"], **hyper)
    except TypeError as error:
        raise ValueError(f"bad hyperparameter for {spec.algo}: {error}") from None
    # learning in chunks of eval_interval gives the same tables and rows as one `learn` call
    # (the learners resume their env and streams), on either backend
    rows, train_time, done = [], 0.0, 0
    progress = _Progress(spec.steps) if progress_bar else None
    while done < spec.steps:
        chunk = min(settings["eval_interval"], spec.steps - done)
        first = len(model.logger.records)
        tick = time.perf_counter()
        model.learn(chunk, log_interval=settings["log_interval"])
        elapsed = time.perf_counter() - tick
        for record in model.logger.records[first:]:
            rows.append({**record, "wall_time": train_time + record["wall_time"]})
        train_time += elapsed
        done += chunk
        if chunk == settings["eval_interval"]:
            evaluator.periodic(done, model)
        if progress:
            progress.update(done, train_time, evaluator.rows.get(done))
    if progress:
        progress.close()
    atomic_write(run_dir / "model.npz", model.save)
    return Training(model, "model.npz", dict(model.hyperparameters), rows, train_time)


def train_sb3(
    spec: RunSpec,
    env_fn: Callable[[], Any],
    evaluator: Evaluator,
    run_dir: Path,
    *,
    settings: RunSettings,
    hyper: dict,
    progress_bar: bool = False,
) -> Training:
    """Train SB3 baseline ``spec.algo``; `progress_bar` prints a progress line on stderr at
    every evaluation (SB3's own callbacks are not involved)."""
    rows: list[dict] = []
    start = time.perf_counter()
    progress = _Progress(spec.steps) if progress_bar else None

    def evaluate_at(step: int, policy: Any) -> None:
        train_time = time.perf_counter() - start - evaluator.time
        rows.append({"step": step, "wall_time": train_time})
        evaluator.periodic(step, policy)
        if progress:
            progress.update(step, train_time, evaluator.rows.get(step))

    model = registry.train_sb3(
        spec.algo,
        env_fn,
        spec.steps,
        spec.seed,
        hyper,
        every=settings["eval_interval"],
        on_every=evaluate_at,
    )
    train_time = time.perf_counter() - start - evaluator.time
    if progress:
        progress.close()
    if not rows or rows[-1]["step"] != spec.steps:
        rows.append({"step": spec.steps, "wall_time": train_time})
    atomic_write(run_dir / "model.zip", model.save)
    hyperparameters = registry.sb3_hyperparameters(spec.algo, hyper)
    return Training(model, "model.zip", hyperparameters, rows, train_time, final_in_last_row=True)


TRAINERS: dict[str, Trainer] = {"tabular": train_tabular, "sb3": train_sb3}


class _Progress:
    """One line on stderr, updated after every chunk of training."""

    def __init__(self, total: int) -> None:
        self.total = total

    def update(self, step: int, train_time: float, evaluation: dict | None) -> None:
        rate = step / max(train_time, 1e-9)
        text = f"\r{step:,}/{self.total:,} steps  {rate:,.0f} steps/s"
        if evaluation:
            text += f"  greedy success {evaluation['eval_success_rate']:.0%}"
        print(text + "   ", end="", file=sys.stderr, flush=True)

    def close(self) -> None:
        print(file=sys.stderr)
