"""`RunSummary` reads and writes ``summary.json`` key for key; the run directory's other files."""

from __future__ import annotations

import csv
import json
import math

import pytest

from topo_nav.run_files import METRIC_COLUMNS, read_summary, write_metrics
from topo_nav.runs import is_finished, train_run
from topo_nav.spec import RunSpec
from topo_nav.summary import RunSummary

KEYS = [
    "run_id", "spec", "env", "robots", "algo", "seed", "steps", "family", "hyperparameters", "settings",
    "map_sha256",
    "versions", "machine", "optimal_value", "final_evaluation", "coordinated",
    "steps_to_coordination", "coordination_checked", "references", "steps_to_reference", "model",
    "files",
    "train_time", "eval_time", "wall_time", "steps_per_second", "finished_at",
]  # fmt: skip
SPEC = RunSpec("grid-2x2", "cql", 3, 300, {"eval_episodes": 2, "final_episodes": 3})


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("runs") / SPEC.run_id
    train_run(SPEC, run_dir)
    return run_dir


def test_the_file_round_trips_exactly(run_dir):
    text = (run_dir / "summary.json").read_text()
    summary = RunSummary.from_dict(json.loads(text))
    assert list(json.loads(text)) == KEYS
    assert summary.to_json() == text
    assert (summary.run_id, summary.env, summary.algo, summary.seed, summary.steps) == (
        SPEC.run_id, "grid-2x2", "cql", 3, 300,
    )  # fmt: skip
    assert summary.spec == SPEC and read_summary(run_dir) == summary
    with pytest.raises(AttributeError):
        summary.model = "other.npz"  # frozen


def test_runs_written_before_the_reference_planners_still_load(run_dir):
    data = json.loads((run_dir / "summary.json").read_text())
    for key in ("references", "steps_to_reference"):
        del data[key]
    summary = RunSummary.from_dict(data)
    assert summary.references is None and summary.steps_to_reference is None
    del data["model"]
    with pytest.raises(KeyError, match="model"):
        RunSummary.from_dict(data)


def test_unreadable_or_foreign_summaries_are_not_finished(run_dir, tmp_path):
    out = run_dir.parent
    assert is_finished(SPEC, out)
    assert not is_finished(RunSpec("grid-2x2", "cql", 3, 300), out)  # another spec's id
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "summary.json").write_text("{not json")
    assert read_summary(broken) is None
    (broken / "summary.json").write_text(json.dumps({"spec": {"env": "nowhere"}}))
    assert read_summary(broken) is None


def test_metrics_rows_fill_missing_columns_with_nan(tmp_path):
    path = tmp_path / "metrics.csv"
    write_metrics(path, [{"step": 1, "wall_time": 0.5, "not_a_column": 7}])
    with open(path, newline="") as handle:
        rows = list(csv.reader(handle))
    assert rows[0] == list(METRIC_COLUMNS)
    assert rows[1][:2] == ["1", "nan"] and math.isnan(float(rows[1][-1]))
    assert not list(tmp_path.glob("*.tmp"))
