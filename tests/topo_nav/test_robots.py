"""Team sizes in the application: ``--robots N``, the warehouse world, runs with different teams
as different runs, `topo-nav envs` from the cheap counts, a model over its budget as one line."""

from __future__ import annotations

import json
import logging

import pytest

from topo_nav import registry
from topo_nav.cli import main
from topo_nav.experiments import specs_for
from topo_nav.runs import is_finished, load_run, run_one
from topo_nav.spec import RunSpec
from topo_nav_env.model import ModelTooLargeError

TINY = {"eval_episodes": 2, "final_episodes": 2}
TINY_ARGS = ["--eval-episodes", "2", "--final-episodes", "2"]


def run(capsys, *argv) -> tuple[int, str, str]:
    code = main([str(a) for a in argv])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def _row(out: str, name: str) -> str:
    return next(line for line in out.splitlines() if line.split()[:1] == [name])


# ---------------------------------------------------------------------- the run spec
def test_the_team_is_part_of_the_run_id_and_the_default_keeps_it():
    default = RunSpec("warehouse", "cql", 0, 100)
    assert default.robots == 2 and default.run_id == "warehouse_cql_s0_n100"
    assert RunSpec("warehouse", "cql", 0, 100, robots=2) == default
    four = RunSpec("warehouse", "cql", 0, 100, robots=4)
    assert four.run_id == "warehouse-4robots_cql_s0_n100" and four != default
    assert RunSpec.from_dict(four.to_dict()) == four
    # a spec written before teams could grow has no "robots": the default team
    old = {k: v for k, v in default.to_dict().items() if k != "robots"}
    assert RunSpec.from_dict(old) == default
    # on topo the map decides: no robots given is the map's team, an explicit one a checked one
    topo = RunSpec("topo", "cql", 0, 100, {"map": "m.txt"})
    assert topo.robots is None and topo.world == "topo"
    assert RunSpec("topo", "cql", 0, 100, {"map": "m.txt"}, robots=3).world == "topo-3robots"


@pytest.mark.parametrize(
    ("env", "robots", "message"),
    [
        ("maze", 3, "env maze has a team of 2 robots, not 3"),
        ("maze-belief", 4, "env maze-belief has a team of 2 robots, not 4"),
        ("grid-2x2", 3, "env grid-2x2 has a team of 2 robots, not 3"),
        ("grid-3x3", 4, "env grid-3x3 cannot take 4 robots: num_robots must be between 2 and 3"),
        ("warehouse", 9, "env warehouse cannot take 9 robots: num_robots must be between 2 and 8"),
        ("warehouse", 1, "env warehouse cannot take 1 robots: num_robots must be between 2 and 8"),
        ("warehouse", True, "robots must be an integer, got True"),
        ("warehouse", 2.0, "robots must be an integer, got 2.0"),
    ],
)
def test_a_team_a_world_cannot_take_is_refused_naming_it(env, robots, message):
    with pytest.raises(ValueError, match=message):
        RunSpec(env, "cql", 0, 100, robots=robots)


def test_bench_specs_run_each_team_and_warehouse_only_on_request():
    specs = specs_for("compare", seeds=1, env="grid-3x3", algos=["cql"], robots=[2, 3])
    assert [s.run_id for s in specs] == [
        "grid-3x3_cql_s0_n100000",
        "grid-3x3-3robots_cql_s0_n100000",
    ]
    assert "warehouse" not in {s.env for s in specs_for("compare", seeds=1, algos=["cql"])}
    (spec,) = specs_for("compare", seeds=1, env="warehouse", algos=["cql"], robots=[4])
    assert (spec.env, spec.robots, spec.steps) == ("warehouse", 4, 300_000)
    with pytest.raises(ValueError, match="env grid-2x2 has a team of 2 robots, not 3"):
        specs_for("paper", seeds=1, robots=[3])


# ---------------------------------------------------------------------- runs
def test_runs_with_different_teams_are_different_runs_and_old_summaries_still_resume(tmp_path):
    two = RunSpec("grid-3x3", "cql", 0, 300, TINY)
    three = RunSpec("grid-3x3", "cql", 0, 300, TINY, robots=3)
    for spec in (two, three):
        run_one(spec, tmp_path)
    summary = json.loads((tmp_path / three.run_id / "summary.json").read_text())
    assert summary["robots"] == 3 and summary["spec"]["robots"] == 3
    _, policy, env_fn = load_run(tmp_path / three.run_id)
    assert len(env_fn().possible_agents) == 3
    assert len(policy.predict(env_fn().reset(seed=0)[0])) == 3
    # a summary written before teams could grow (no "robots" anywhere) is still finished
    path = tmp_path / two.run_id / "summary.json"
    old = json.loads(path.read_text())
    del old["robots"], old["spec"]["robots"]
    path.write_text(json.dumps(old, indent=2))
    assert is_finished(two, tmp_path) and is_finished(three, tmp_path)
    assert not is_finished(RunSpec("grid-3x3", "cql", 1, 300, TINY, robots=3), tmp_path)


def test_train_eval_and_render_with_robots(tmp_path, capsys):
    out = tmp_path / "g3"
    code, stdout, err = run(
        capsys, "train", "--env", "grid-3x3", "--robots", "3", "--steps", "300", "--out", out,
        "--no-progress", *TINY_ARGS,
    )  # fmt: skip
    assert code == 0, err
    assert stdout.startswith("cql on grid-3x3-3robots, seed 0: 300 steps")
    run_id = json.loads((out / "summary.json").read_text())["run_id"]
    assert run_id.startswith("grid-3x3-3robots_cql_s0_n300_")  # and the options' hash
    code, stdout, err = run(capsys, "eval", out, "--episodes", "3", "--robots", "3")
    assert code == 0, err
    assert stdout.startswith("cql on grid-3x3-3robots, seed 0, 300 steps")
    code, _, err = run(capsys, "eval", out, "--robots", "2")
    assert code == 1 and err == "topo-nav: error: --robots 2 differs from the run's 3 robots\n"
    code, stdout, err = run(capsys, "render", "--run", out, "--max-steps", "2")
    assert code == 0, err
    assert "grid-3x3-3robots, cql (seed 0)" in stdout
    code, stdout, err = run(capsys, "render", "--env", "grid-3x3", "--robots", "3")
    assert code == 0, err
    frame = stdout.split("step 1\n")[0]
    assert all(digit in frame for digit in "012")  # three robots drawn
    assert "grid-3x3-3robots, the Q*-optimal policy" in stdout
    code, _, err = run(capsys, "render", "--env", "maze", "--robots", "3")
    assert code == 1 and "env maze has a team of 2 robots, not 3" in err


def test_bench_with_several_teams_tables_each(tmp_path, capsys):
    out = tmp_path / "teams"
    code, stdout, err = run(
        capsys, "bench", "compare", "--env", "grid-3x3", "--robots", "2,3", "--algo", "cql",
        "--seeds", "1", "--steps", "300", "--out", out, "--workers", "1", "--no-plot", *TINY_ARGS,
    )  # fmt: skip
    assert code == 0, err
    assert stdout.index("## grid-3x3\n") < stdout.index("## grid-3x3-3robots\n")
    names = sorted(p.name.rsplit("_", 1)[0] for p in out.iterdir() if p.is_dir())
    assert names == ["grid-3x3-3robots_cql_s0_n300", "grid-3x3_cql_s0_n300"]
    code, stdout, err = run(
        capsys, "bench", "compare", "--env", "warehouse", "--algo", "cql", "--seeds", "1",
        "--steps", "200", "--out", tmp_path / "w", "--workers", "1", "--no-plot", *TINY_ARGS,
    )  # fmt: skip
    assert code == 0, err
    assert "## warehouse\n" in stdout and "| cql | 200 | 1 |" in stdout


# ---------------------------------------------------------------------- envs
def test_envs_lists_the_warehouse_and_the_topo_map_team(tmp_path, capsys):
    code, out, err = run(capsys, "envs")
    assert code == 0, err
    assert out.splitlines()[0].split() == [
        "env", "robots", "joint", "states", "joint", "actions", "model", "memory", "description",
    ]  # fmt: skip
    assert _row(out, "warehouse").split()[1:4] == ["2", "1,444", "16"]
    assert _row(out, "topo").split()[1:5] == ["-"] * 4
    three = tmp_path / "three.txt"
    three.write_text("#####\n#ABC#\n#...#\n#cba#\n#####\n")
    code, out, err = run(capsys, "envs", "--map", three)
    assert code == 0, err
    assert _row(out, "topo").split()[1:4] == ["3", "729", "64"]


def test_joint_counts_come_without_the_exact_model():
    counts, memory = registry.joint_counts("grid-3x3", robots=3)
    assert (counts.num_robots, counts.num_states, counts.num_joint_actions) == (3, 729, 64)
    assert memory == counts.model_bytes()  # no swap collisions on the grid
    warehouse, swapped = registry.joint_counts("warehouse", robots=4)
    assert swapped == warehouse.model_bytes(swap_collision=True) > warehouse.model_bytes()


def test_envs_prints_counts_of_a_world_whose_model_is_over_budget(capsys):
    code, out, err = run(capsys, "envs", "--robots", "4")
    assert code == 0, err
    cells = _row(out, "warehouse").split()
    assert cells[1:4] == ["4", "2,085,136", "256"] and cells[5:7] == ["GiB", "*"]
    assert out.splitlines()[-1].startswith("* over the default budget of an exact model")
    assert "env maze has a team of 2 robots, not 4" in _row(out, "maze")
    assert "env grid-3x3 cannot take 4 robots" in _row(out, "grid-3x3")


# ---------------------------------------------------------------------- a model over budget
def test_a_model_over_its_budget_is_one_line_with_the_estimate_and_advice(capsys):
    # the Q*-optimal policy needs the exact model of 2,085,136 states x 256 joint actions
    code, out, err = run(capsys, "render", "--env", "warehouse", "--robots", "4")
    assert code == 1 and out == ""
    assert "Traceback" not in err and len(err.splitlines()) == 1
    assert err.startswith("topo-nav: error: the exact model of 4 robots (2,085,136 joint states")
    for advice in ("GiB, over its budget", "use fewer robots", "--set model_budget_bytes=BYTES"):
        assert advice in err


def test_the_model_budget_is_an_env_option(tmp_path, capsys):
    code, _, err = run(
        capsys, "train", "--env", "grid-2x2", "--steps", "10", "--set", "model_budget_bytes=0",
        "--out", tmp_path / "r",
    )  # fmt: skip
    assert code == 1 and "model_budget_bytes must be a positive integer" in err
    env = registry.make_env_fn("grid-2x2", {"model_budget_bytes": 10**9})()
    assert env.unwrapped.joint_counts().num_states == 16


class _OverBudget:
    """A world whose exact model, asked for, is over its budget (as a lazily built model is once
    the worlds step without it; today's worlds refuse to be built at all)."""

    @property
    def unwrapped(self):
        return self

    @property
    def model(self):
        raise ModelTooLargeError("the exact model of 4 robots needs about 735.8 GiB")


def test_v_star_of_a_model_over_its_budget_is_unavailable_with_a_warning(caplog):
    with caplog.at_level(logging.WARNING, logger="topo_nav.registry"):
        assert registry.optimal_value(_OverBudget()) is None
    assert "V* is unavailable: the exact model of 4 robots needs about 735.8 GiB" in caplog.text
