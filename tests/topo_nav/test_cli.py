"""The `topo-nav` command line on tiny budgets: every command, resume, worker-independence, errors."""

from __future__ import annotations

import csv
import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from topo_nav.cli import main
from topo_nav.run_files import TIME_COLUMNS
from topo_nav.summary import TIME_FIELDS

TINY = ["--eval-episodes", "5", "--final-episodes", "10"]
REQUIRED_COLUMNS = {
    "step",
    "cumulative_reward",
    "episode_return",
    "coordination_probability",
    "optimal_action_rate",
    "collisions",
    "wall_time",
}


def run(capsys, *argv) -> tuple[int, str, str]:
    code = main([str(a) for a in argv])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("train") / "run"
    code = main(
        ["train", "--env", "grid-2x2", "--algo", "cql", "--steps", "2000", "--seed", "0",
         "--out", str(out), "--no-progress", *TINY]
    )  # fmt: skip
    assert code == 0
    return out


def _script() -> str:
    found = Path(sys.executable).with_name("topo-nav")
    return str(found) if found.exists() else (shutil.which("topo-nav") or "topo-nav")


def test_envs_console_script():
    result = subprocess.run([_script(), "envs"], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    for name in ("grid-2x2", "grid-3x3", "maze", "maze-belief", "warehouse", "topo"):
        assert name in result.stdout
    assert "29,584" in result.stdout and "81" in result.stdout


def test_envs_in_process(capsys):
    code, out, _ = run(capsys, "envs")
    assert code == 0
    line = next(row for row in out.splitlines() if row.startswith("grid-2x2"))
    assert line.split()[1:4] == ["2", "16", "16"]


def test_train_writes_files_and_columns(trained, capsys):
    assert {p.name for p in trained.iterdir()} >= {"metrics.csv", "summary.json", "model.npz"}
    with open(trained / "metrics.csv") as handle:
        rows = list(csv.DictReader(handle))
    assert set(rows[0]) >= REQUIRED_COLUMNS
    assert int(rows[-1]["step"]) == 2000 and len(rows) == 100
    summary = json.loads((trained / "summary.json").read_text())
    for key in ("hyperparameters", "versions", "final_evaluation", "steps_to_coordination",
                "wall_time", "steps_per_second", "optimal_value"):  # fmt: skip
        assert key in summary
    assert summary["hyperparameters"]["k"] == 3 and summary["versions"]["numpy"]
    assert summary["final_evaluation"]["episodes"] == 10


def test_train_set_hyperparameter_and_topo_maps(tmp_path, capsys):
    ascii_map = tmp_path / "corridor.txt"
    ascii_map.write_text("#####\n#A.b#\n#B.a#\n#####\n")
    code, out, err = run(
        capsys, "train", "--env", "topo", "--map", ascii_map, "--steps", "500", "--out",
        tmp_path / "a", "--set", "omega=0.7", "--no-progress", *TINY,
    )  # fmt: skip
    assert code == 0, err
    assert json.loads((tmp_path / "a/summary.json").read_text())["hyperparameters"]["omega"] == 0.7
    graph = tmp_path / "ring.json"
    ring = {str(k): [str((k + 1) % 6)] for k in range(6)}
    graph.write_text(json.dumps({"adjacency": ring, "starts": ["0", "3"], "goals": ["3", "0"]}))
    code, out, err = run(
        capsys, "train", "--env", "topo", "--map", graph, "--algo", "independent-q", "--steps",
        "500", "--out", tmp_path / "g", "--no-progress", *TINY,
    )  # fmt: skip
    assert code == 0, err
    assert "independent-q on topo" in out


def test_train_with_a_preset_and_an_override(tmp_path, capsys):
    code, out, err = run(
        capsys, "train", "--env", "grid-2x2", "--steps", "500", "--out", tmp_path / "p",
        "--preset", "steady-grids", "--set", "omega=0.7", "--no-progress", *TINY,
    )  # fmt: skip
    assert code == 0, err
    saved = json.loads((tmp_path / "p/summary.json").read_text())["hyperparameters"]
    assert saved["omega"] == 0.7 and saved["q_init"] == 20.0 and saved["replay"] == 0
    code, out, err = run(capsys, "train", "--preset", "nope", "--out", tmp_path / "x")
    assert code != 0 and "invalid choice: 'nope'" in err


def test_eval(trained, capsys):
    code, out, err = run(capsys, "eval", trained, "--episodes", "5")
    assert code == 0, err
    assert "5 episodes: success" in out and "V*" in out


def test_render_ansi_and_png(trained, tmp_path, capsys):
    code, out, _ = run(capsys, "render", "--env", "grid-2x2")
    assert code == 0 and out.startswith("step 0\n") and "Q*-optimal" in out
    png = tmp_path / "strip.png"
    code, out, err = run(capsys, "render", "--run", trained, "--png", png)
    assert code == 0, err
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    gif = tmp_path / "maze.gif"
    code, _, err = run(capsys, "render", "--env", "maze", "--gif", gif, "--max-steps", "5")
    assert code == 0, err
    assert gif.read_bytes()[:3] == b"GIF"


def _results(out: Path) -> dict:
    """Every run's metrics and summary, without the time columns and fields."""
    found = {}
    for run_dir in sorted(p for p in out.iterdir() if p.is_dir()):
        with open(run_dir / "metrics.csv") as handle:
            rows = [
                {k: v for k, v in r.items() if k not in TIME_COLUMNS}
                for r in csv.DictReader(handle)
            ]
        summary = json.loads((run_dir / "summary.json").read_text())
        summary = {k: v for k, v in summary.items() if k not in TIME_FIELDS}
        found[run_dir.name] = (rows, summary)
    return found


BENCH = ["bench", "compare", "--seeds", "2", "--steps", "1000", "--env", "grid-2x2",
         "--algo", "cql,independent-q", *TINY]  # fmt: skip


def test_bench_compare_resume_and_worker_independence(tmp_path, capsys):
    one, two = tmp_path / "one", tmp_path / "two"
    code, out, err = run(capsys, *BENCH, "--out", one, "--workers", "1")
    assert code == 0, err
    assert "| cql | 1,000 | 2 |" in out and "| independent-q |" in out
    assert (one / "compare.md").exists() and (one / "curves_grid-2x2.png").exists()
    runs = sorted(p for p in one.iterdir() if p.is_dir())
    assert len(runs) == 4
    stamps = {p.name: (p / "summary.json").stat().st_mtime_ns for p in runs}

    code, out, err = run(capsys, *BENCH, "--out", one, "--workers", "2", "--no-plot")
    assert code == 0, err
    assert err.count("finished earlier, skipped") == 4
    assert stamps == {p.name: (p / "summary.json").stat().st_mtime_ns for p in runs}

    code, _, err = run(capsys, *BENCH, "--out", two, "--workers", "2", "--no-plot")
    assert code == 0, err
    assert _results(one) == _results(two)


def test_plot_bench_and_train_dirs(trained, tmp_path, capsys):
    out = tmp_path / "bench"
    code, _, err = run(
        capsys, "bench", "paper", "--seeds", "2", "--steps", "600", "--env", "grid-2x2",
        "--out", out, "--workers", "1", "--no-plot", *TINY,
    )  # fmt: skip
    assert code == 0, err
    assert not list(out.glob("*.png"))
    code, stdout, err = run(capsys, "plot", out, "--to", tmp_path / "figs", "--prefix", "paper_")
    assert code == 0, err
    assert (tmp_path / "figs" / "paper_curves_grid-2x2.png").stat().st_size > 1000
    code, stdout, err = run(capsys, "plot", trained)
    assert code == 0, err
    assert (trained / "curves.png").exists()


@pytest.mark.parametrize(
    "argv",
    [
        ["--bogus"],
        ["train"],
        ["train", "--env", "nowhere"],
        ["train", "--env", "grid-2x2", "--algo", "sarsa"],
        ["train", "--env", "grid-2x2", "--steps", "-5"],
        ["train", "--env", "grid-2x2", "--set", "novalue"],
        ["train", "--env", "grid-2x2", "--steps", "10", "--set", "bogus=1", "--out", "{tmp}/b"],
        ["train", "--env", "grid-2x2", "--steps", "10", "--out", "{tmp}/file/run"],
        ["train", "--env", "topo", "--steps", "10", "--out", "{tmp}/t"],
        ["train", "--env", "topo", "--map", "{tmp}/missing.txt", "--steps", "10"],
        ["bench", "compare", "--algo", "nope", "--out", "{tmp}/c"],
        ["bench", "paper", "--env", "maze", "--out", "{tmp}/c"],
        ["bench", "compare", "--steps", "10", "--out", "{tmp}/file/c"],
        ["eval", "{tmp}/missing"],
        ["render"],
        ["plot", "{tmp}/missing"],
        ["plot", "{tmp}"],
    ],
)
def test_errors_are_one_line(argv, tmp_path, capsys):
    (tmp_path / "file").write_text("not a directory")
    code, _, err = run(capsys, *[a.replace("{tmp}", str(tmp_path)) for a in argv])
    assert code != 0
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("topo-nav"), err


@pytest.mark.parametrize(
    ("env", "setting", "message"),
    [
        ("grid-2x2", "max_cycles=2.7", "env option max_cycles must be an integer >= 1, got 2.7"),
        ("grid-2x2", "max_cycles=abc", "env option max_cycles must be an integer >= 1, got 'abc'"),
        ("grid-2x2", "sensor_noise=5", "env grid-2x2 takes no option sensor_noise"),
        ("maze-belief", "sensor_noise=abc", "env option sensor_noise must be a number, got 'abc'"),
    ],
)
def test_env_options_are_checked_before_training(env, setting, message, tmp_path, capsys):
    code, _, err = run(
        capsys, "train", "--env", env, "--steps", "10", "--set", setting, "--out", tmp_path / "r"
    )
    assert code == 1 and message in err and len(err.splitlines()) == 1, err
    assert not (tmp_path / "r").exists()


def test_an_unexpected_error_is_one_line_and_debug_shows_it(monkeypatch, capsys):
    from topo_nav import cli

    def broken(args):  # a bug standing in for any unforeseen exception
        raise RuntimeError("a bug\nover two lines")

    monkeypatch.setitem(cli.COMMANDS, "envs", broken)
    code, _, err = run(capsys, "envs")
    assert code == 1 and "Traceback" not in err
    assert (
        err
        == "topo-nav: unexpected error: RuntimeError: a bug over two lines (run topo-nav --debug ... for the traceback)\n"
    )
    with pytest.raises(RuntimeError, match="a bug"):
        main(["--debug", "envs"])


def test_errors_without_traceback_via_subprocess(tmp_path):
    result = subprocess.run(
        [_script(), "train", "--env", "grid-2x2", "--out", str(tmp_path / "f" / "x"), "--steps",
         "0"], capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert result.returncode == 2
    assert "Traceback" not in result.stderr and len(result.stderr.strip().splitlines()) == 1


def test_run_spec_ids_and_settings():
    from topo_nav.spec import RunSpec, run_settings

    a = RunSpec("grid-3x3", "cql", 1, 5000, {"omega": 0.7, "eval_interval": 500})
    b = RunSpec("grid-3x3", "cql", 1, 5000, (("eval_interval", 500), ("omega", 0.7)))
    assert a == b and a.run_id == b.run_id and a.run_id.startswith("grid-3x3_cql_s1_n5000_")
    assert RunSpec("grid-3x3", "cql", 1, 5000).run_id == "grid-3x3_cql_s1_n5000"
    assert RunSpec.from_dict(a.to_dict()) == a
    settings = run_settings(a)
    assert settings["eval_interval"] == 500 and 500 % settings["log_interval"] == 0
    with pytest.raises(ValueError, match="multiple of log_interval"):
        RunSpec("grid-3x3", "cql", 1, 5000, {"eval_interval": 500, "log_interval": 300})
    with pytest.raises(ValueError, match="unknown algo"):
        RunSpec("grid-3x3", "sarsa", 1, 5000)


def test_ray_backend_dispatch(tmp_path, monkeypatch):
    from topo_nav import sweep
    from topo_nav.spec import RunSpec

    calls = []

    def run(pending, out_dir, run_fn, on_done, workers=None, address=None):
        calls.append((len(pending), address))
        for spec in pending:
            on_done(run_fn(spec, out_dir))
        return []

    monkeypatch.setattr(sweep.ray, "run", run)
    specs = [
        RunSpec("grid-2x2", "cql", s, 200, {"eval_episodes": 2, "final_episodes": 2})
        for s in (0, 1)
    ]
    summaries = sweep.execute(specs, tmp_path, backend="ray", address="auto")
    assert calls == [(2, "auto")] and [s.run_id for s in summaries] == [s.run_id for s in specs]
    sweep.execute(specs, tmp_path, backend="ray")  # all finished: nothing dispatched
    assert len(calls) == 1
    with pytest.raises(ValueError, match=r"unknown local backend options \['address'\]"):
        sweep.execute(specs, tmp_path, address="auto")
    with pytest.raises(ValueError, match="lists a run twice"):
        sweep.execute(specs + specs[:1], tmp_path, backend="ray")


def test_train_sb3_is_evaluated_periodically(tmp_path, capsys):
    pytest.importorskip("stable_baselines3")
    out = tmp_path / "ppo"
    code, _, err = run(
        capsys, "train", "--env", "grid-2x2", "--algo", "ppo-central", "--steps", "1000",
        "--eval-interval", "250", "--out", out, "--no-progress", *TINY,
    )  # fmt: skip
    assert code == 0, err
    with open(out / "metrics.csv") as handle:
        rows = list(csv.DictReader(handle))
    assert [int(r["step"]) for r in rows] == [250, 500, 750, 1000]
    assert all(r["eval_success_rate"] != "" for r in rows)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["coordination_checked"] == "periodic"
    assert summary["family"] == "sb3"


def test_a_world_past_its_model_budget_reports_the_planner_next_to_the_learner(tmp_path, capsys):
    from topo_nav import registry
    from topo_nav.results import compare_table, group_runs
    from topo_nav_env.planners import PrioritizedPlanner

    big = registry.make_env_fn("warehouse", robots=4)()
    assert list(registry.reference_policies(big)) == ["planner"]
    assert isinstance(registry.reference_policies(big)["planner"], PrioritizedPlanner)
    assert registry.reference_policies(registry.make_env_fn("grid-2x2")()) == {}
    out = tmp_path / "runs" / "r"
    code, printed, _ = run(
        capsys, "train", "--env", "grid-2x2", "--steps", "2000", "--set", "model_budget_bytes=1000",
        "--out", out, "--no-progress", *TINY,
    )  # fmt: skip
    assert code == 0
    assert "reference prioritised planner (same episodes): success 100.0%" in printed
    summary = json.loads((out / "summary.json").read_text())
    assert summary["references"]["final"]["planner"]["episodes"] == 10
    assert summary["final_evaluation"]["reference_ratio"] is not None
    with (out / "metrics.csv").open() as f:
        rows = [row for row in csv.DictReader(f) if row["eval_success_rate"] not in ("", "nan")]
    assert rows and all(row["eval_reference_ratio"] not in ("", "nan") for row in rows)
    (table,) = [compare_table(groups) for groups in group_runs(tmp_path / "runs").values()]
    assert "| prioritised planner (reference) | - | - | - | 100.0% | 0.0% |" in table
    assert "final return / prioritised planner (mean)" in table
