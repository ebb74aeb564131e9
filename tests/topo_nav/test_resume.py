"""Resume trusts only runs that are verifiably finished: concurrent sweeps, damaged files, summaries
from other versions or settings, summaries that are not objects, changed map files."""

from __future__ import annotations

import csv
import json
import logging
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from topo_nav import registry
from topo_nav.cli import main
from topo_nav.experiments import specs_for
from topo_nav.run_files import LOCK, TIME_COLUMNS, InUseError, locked, run_dir_of
from topo_nav.runs import check_finished, finished_summary, load_run, train_run
from topo_nav.spec import RunSpec
from topo_nav.summary import TIME_FIELDS
from topo_nav.sweep import SWEEP_LOCK, execute

TINY = {"eval_episodes": 2, "final_episodes": 2}
TINY_ARGS = ["--eval-episodes", "2", "--final-episodes", "2"]
SPEC = RunSpec("grid-2x2", "cql", 0, 500, TINY)


def _cli(capsys, *argv) -> tuple[int, str, str]:
    code = main([str(a) for a in argv])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def _topo_nav(*argv, **kwargs) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "topo_nav", *map(str, argv)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)},
        **kwargs,
    )


def _without_times(run_dir: Path) -> tuple[list, dict]:
    with open(run_dir / "metrics.csv") as handle:
        rows = [
            {k: v for k, v in r.items() if k not in TIME_COLUMNS} for r in csv.DictReader(handle)
        ]
    summary = json.loads((run_dir / "summary.json").read_text())
    return rows, {k: v for k, v in summary.items() if k not in TIME_FIELDS}


# ---------------------------------------------------------------------- concurrent writers
def test_a_second_sweep_into_the_same_out_is_refused(tmp_path):
    out = tmp_path / "out"
    bench = ["bench", "compare", "--seeds", "2", "--steps", "80000", "--env", "grid-3x3",
             "--algo", "cql", "--workers", "1", "--no-plot", "--out", out, *TINY_ARGS]  # fmt: skip
    first = _topo_nav(*bench)
    deadline = time.monotonic() + 120
    while not (out / SWEEP_LOCK).exists() or not any(p.is_dir() for p in out.iterdir()):
        assert first.poll() is None and time.monotonic() < deadline, first.communicate()
        time.sleep(0.1)
    second = _topo_nav(*bench)
    _, err = second.communicate(timeout=120)
    assert first.poll() is None, "the first sweep ended before the second tried: make it longer"
    assert second.returncode == 1
    assert f"in use by another topo-nav process (pid {first.pid}" in err
    assert len(err.strip().splitlines()) == 1, err
    _, err = first.communicate(timeout=600)
    assert first.returncode == 0, err
    specs = specs_for("compare", seeds=2, steps=80000, env="grid-3x3", algos=["cql"], options=TINY)
    for spec in specs:
        run_dir = run_dir_of(spec, out)
        check_finished(spec, run_dir)
        registry.tabular_class("cql").load(
            run_dir / "model.npz", registry.make_env_fn("grid-3x3")()
        )
    third = _topo_nav(*bench)
    _, err = third.communicate(timeout=300)
    assert third.returncode == 0 and err.count("finished earlier, skipped") == 2, err


def test_a_run_directory_in_use_is_refused(tmp_path, capsys):
    run_dir = tmp_path / "run"
    with locked(run_dir / LOCK, "a run"):  # as another train or sweep holds it
        code, _, err = _cli(capsys, "train", "--env", "grid-2x2", "--steps", "200", "--out",
                            run_dir, "--no-progress", *TINY_ARGS)  # fmt: skip
        assert code == 1 and f"in use by another topo-nav process (pid {os.getpid()}" in err
        with pytest.raises(InUseError, match="run directory"):
            train_run(SPEC, run_dir)
    assert not (run_dir / "summary.json").exists()
    code, _, err = _cli(capsys, "train", "--env", "grid-2x2", "--steps", "200", "--out", run_dir,
                        "--no-progress", *TINY_ARGS)  # fmt: skip
    assert code == 0, err


def test_atomic_writes_leave_no_temporary_files(tmp_path):
    execute([SPEC], tmp_path, workers=1)
    run_dir = run_dir_of(SPEC, tmp_path)
    assert sorted(p.name for p in run_dir.iterdir()) == [
        ".lock", "metrics.csv", "model.npz", "summary.json",
    ]  # fmt: skip


# ---------------------------------------------------------------------- damaged or foreign runs
def _truncate(path: Path) -> None:
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


def _edit_summary(run_dir: Path, edit) -> None:
    path = run_dir / "summary.json"
    data = json.loads(path.read_text())
    edit(data)
    path.write_text(json.dumps(data))


def _flip_a_digit(path: Path) -> None:
    data = path.read_bytes()
    at = data.index(b"\n") + 1  # first data row, "step" column: same size, other content
    path.write_bytes(data[:at] + (b"9" if data[at : at + 1] != b"9" else b"8") + data[at + 1 :])


DAMAGES = {
    "model truncated": (lambda d: _truncate(d / "model.npz"), "model.npz has"),
    "model missing": (lambda d: (d / "model.npz").unlink(), "model.npz is missing"),
    "metrics truncated": (lambda d: _truncate(d / "metrics.csv"), "metrics.csv has"),
    "metrics missing": (lambda d: (d / "metrics.csv").unlink(), "metrics.csv is missing"),
    "metrics edited": (lambda d: _flip_a_digit(d / "metrics.csv"), "metrics.csv differs"),
    "other version": (
        lambda d: _edit_summary(d, lambda s: s["versions"].update({"topo-nav": "0.0.1"})),
        "written by topo-nav 0.0.1",
    ),
    "other settings": (
        lambda d: _edit_summary(d, lambda s: s["settings"].update({"log_interval": 1})),
        "other run settings",
    ),
    "other spec": (
        lambda d: _edit_summary(d, lambda s: s["spec"].update({"seed": 1})),
        "written for another spec",
    ),
    "no file records": (
        lambda d: _edit_summary(d, lambda s: s.pop("files")),
        "records no sizes and hashes",
    ),
}


@pytest.fixture(scope="module")
def finished(tmp_path_factory) -> tuple[Path, tuple]:
    out = tmp_path_factory.mktemp("finished")
    execute([SPEC], out, workers=1)
    return out, _without_times(run_dir_of(SPEC, out))


@pytest.mark.parametrize("damage", list(DAMAGES))
def test_a_damaged_or_foreign_run_runs_again(damage, finished, tmp_path, caplog, capsys):
    source, original = finished
    shutil.copytree(source, tmp_path, dirs_exist_ok=True)
    run_dir = run_dir_of(SPEC, tmp_path)
    apply, reason = DAMAGES[damage]
    apply(run_dir)
    if damage.startswith("model"):
        code, _, err = _cli(capsys, "eval", run_dir)
        assert code == 1 and reason in err and len(err.splitlines()) == 1, err
    with caplog.at_level(logging.WARNING, logger="topo_nav"):
        assert finished_summary(SPEC, tmp_path) is None
    assert reason in caplog.text and "it will run again" in caplog.text
    execute([SPEC], tmp_path, workers=1)
    check_finished(SPEC, run_dir)
    assert _without_times(run_dir) == original  # the same seed, the same run


@pytest.mark.parametrize(
    "text",
    ["[1, 2]", "null", "5", '"text"', "[" * 100_000 + "]" * 100_000, "{not json", "\xff\xfe"],
    ids=["array", "null", "number", "string", "deep", "bad json", "not utf-8"],
)
def test_a_summary_that_is_not_an_object(text, finished, tmp_path, capsys):
    source, original = finished
    shutil.copytree(source, tmp_path / "out")
    out = tmp_path / "out"
    other = RunSpec("grid-2x2", "cql", 1, 500, TINY)
    execute([other], out, workers=1)
    run_dir = run_dir_of(SPEC, out)
    summary = run_dir / "summary.json"
    summary.write_bytes(text.encode("latin-1"))
    code, _, err = _cli(capsys, "plot", out, "--to", tmp_path / "figs")
    assert code == 0, err
    assert f"{summary}" in err and "left out" in err and len(err.splitlines()) == 1
    assert (tmp_path / "figs" / "curves_grid-2x2.png").exists()
    code, _, err = _cli(capsys, "eval", run_dir)
    assert code == 1 and f"{summary}" in err and len(err.splitlines()) == 1, err
    bench = ["bench", "compare", "--seeds", "2", "--steps", "500", "--env", "grid-2x2",
             "--algo", "cql", "--workers", "1", "--no-plot", "--out", out, *TINY_ARGS]  # fmt: skip
    code, stdout, err = _cli(capsys, *bench)
    assert code == 0, err
    assert f"{summary}" in err and "it will run again" in err
    assert err.count("finished earlier, skipped") == 1 and "| cql | 500 | 2 |" in stdout
    assert _without_times(run_dir) == original


def test_a_summary_with_a_value_of_the_wrong_type(finished, tmp_path, capsys):
    shutil.copytree(finished[0], tmp_path, dirs_exist_ok=True)
    run_dir = run_dir_of(SPEC, tmp_path)
    _edit_summary(run_dir, lambda s: s.update({"final_evaluation": 5}))
    code, _, err = _cli(capsys, "eval", run_dir)
    assert code == 1 and "final_evaluation is a number" in err, err


# ---------------------------------------------------------------------- map files
def test_a_changed_map_file_is_refused_and_reruns(tmp_path, capsys, caplog):
    world = tmp_path / "corridor.txt"
    trained_on = "#####\n#A.b#\n#B.a#\n#####\n"
    world.write_text(trained_on)
    spec = RunSpec("topo", "cql", 0, 300, {"map": str(world), **TINY})
    execute([spec], tmp_path / "out", workers=1)
    run_dir = run_dir_of(spec, tmp_path / "out")
    code, out, err = _cli(capsys, "eval", run_dir, "--episodes", "2")
    assert code == 0, err
    world.write_text("#####\n#A.a#\n#B.b#\n#####\n")  # same size, goals swapped
    code, _, err = _cli(capsys, "eval", run_dir, "--episodes", "2")
    assert code == 1 and f"map file {world} changed since run" in err, err
    with pytest.raises(ValueError, match="restore that map or train again"):
        load_run(run_dir)
    with caplog.at_level(logging.WARNING, logger="topo_nav"):
        execute([spec], tmp_path / "out", workers=1)
    assert "changed since run" in caplog.text and "it will run again" in caplog.text
    load_run(run_dir)  # trained again on the map as it is now
    world.write_text(trained_on)
    with pytest.raises(ValueError, match="changed since run"):
        load_run(run_dir)
