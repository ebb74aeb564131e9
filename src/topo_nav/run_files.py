"""The files of a run directory, ``<out_dir>/<run_id>/``, written atomically and read back.

- ``metrics.csv``: one row per logging interval (`METRIC_COLUMNS`); rows at which the greedy
  policy was evaluated also carry the ``eval_*`` columns (``nan`` elsewhere);
- ``summary.json``: a `RunSummary`, written last, so a run is finished exactly when its summary
  exists and was written for its spec (`topo_nav.runs.is_finished`);
- the saved model (``model.npz`` for the tabular learners, ``model.zip`` for SB3).

Each file is written to a temporary name and renamed into place: a reader never sees half of one.
"""

from __future__ import annotations

import csv
import json
import math
import os
from collections.abc import Callable
from pathlib import Path

from cql_agents.metrics import write_csv
from topo_nav.spec import RunSpec
from topo_nav.summary import RunSummary

SUMMARY, METRICS = "summary.json", "metrics.csv"
METRIC_COLUMNS = (
    "step",
    "cumulative_reward",
    "episode_return",
    "coordination_probability",
    "optimal_action_rate",
    "collisions",
    "wall_time",
    "episodes",
    "steps_per_second",
    "eval_success_rate",
    "eval_collision_rate",
    "eval_discounted_return",
    "eval_return_ratio",
    "eval_return_se",
    "eval_reference_ratio",
)
TIME_COLUMNS = ("wall_time", "steps_per_second")


def run_dir_of(spec: RunSpec, out_dir: str | Path) -> Path:
    return Path(out_dir) / spec.run_id


def check_writable(out_dir: Path) -> None:
    """Create `out_dir` and check a file can be written there (an OSError naming it if not)."""
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        probe = out_dir / ".write-test"
        probe.write_text("")
        probe.unlink()
    except OSError as error:
        raise OSError(f"cannot write to {out_dir}: {error.strerror or error}") from None


def prepare_run_dir(run_dir: Path) -> None:
    """Create `run_dir`; a summary left there is removed (unfinished until the new one)."""
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / SUMMARY).unlink(missing_ok=True)


def _write_atomic(path: Path, write: Callable[[Path], object]) -> None:
    tmp = path.with_name(path.name + ".tmp")
    write(tmp)
    os.replace(tmp, path)


def write_metrics(path: Path, rows: list[dict]) -> None:
    _write_atomic(path, lambda tmp: write_csv(tmp, rows, METRIC_COLUMNS, missing=math.nan))


def read_metrics(path: Path) -> list[dict]:
    """Rows of a ``metrics.csv`` as floats (``nan`` for empty or missing values)."""
    with open(path, newline="") as handle:
        rows = []
        for row in csv.DictReader(handle):
            rows.append({k: float(v) if v not in ("", None) else math.nan for k, v in row.items()})
    return rows


def write_summary(run_dir: Path, summary: RunSummary) -> None:
    _write_atomic(run_dir / SUMMARY, lambda tmp: tmp.write_text(summary.to_json()))


def read_summary(run_dir: str | Path) -> RunSummary | None:
    """The summary in `run_dir`, or None when there is none or it cannot be read as one."""
    try:
        return RunSummary.from_dict(json.loads((Path(run_dir) / SUMMARY).read_text()))
    except (OSError, ValueError, KeyError, TypeError):  # ValueError: bad JSON or spec
        return None
