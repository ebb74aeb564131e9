"""The Ray backend of the sweeps and the RLlib example (the ``[ray]`` extra).

Skipped as a whole, with the reason, only when Ray is not installed. One local Ray session (2
CPUs) serves the module; the sweeps use the real `run_one` with tiny budgets.
"""

from __future__ import annotations

import csv
import importlib.util
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ray = pytest.importorskip(
    "ray",
    reason='Ray is not installed; pip install "topo-nav[ray]" to test the Ray backend and RLlib',
)

from topo_nav.run_files import TIME_COLUMNS  # noqa: E402
from topo_nav.runs import is_finished  # noqa: E402
from topo_nav.spec import RunSpec  # noqa: E402
from topo_nav.summary import TIME_FIELDS  # noqa: E402
from topo_nav.sweep import SweepError, execute  # noqa: E402
from topo_nav.sweep.ray import INSTALL_HINT  # noqa: E402

# RLlib re-registers its gymnasium env id on every build
pytestmark = pytest.mark.filterwarnings("ignore:.*Overriding environment:UserWarning")

# Ray workers cannot import this test module (pytest puts tests/ on the driver's sys.path only),
# so the run functions defined here travel by value.
ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])

ROOT = Path(__file__).resolve().parents[2]
TINY = {"eval_episodes": 5, "final_episodes": 10}


def tiny_sweep() -> list[RunSpec]:
    return [
        RunSpec("grid-2x2", algo, seed, 2_000, TINY)
        for algo in ("cql", "independent-q")
        for seed in (0, 1)
    ]


@pytest.fixture(scope="module", autouse=True)
def ray_session():
    """One local Ray for the module: the Ray backend reuses a session it did not start."""
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, ignore_reinit_error=True)
    yield
    ray.shutdown()


def _without_time(summary: dict) -> dict:
    return {k: v for k, v in summary.items() if k not in TIME_FIELDS}


def _drop_time(value):
    """`value` without the keys that measure time, at any depth."""
    if isinstance(value, dict):
        return {k: _drop_time(v) for k, v in value.items() if k not in TIME_FIELDS + TIME_COLUMNS}
    if isinstance(value, list):
        return [_drop_time(v) for v in value]
    return value


def _metrics_without_time(path: Path) -> list[dict]:
    with open(path, newline="") as handle:
        return [
            {k: v for k, v in row.items() if k not in TIME_COLUMNS}
            for row in csv.DictReader(handle)
        ]


def _layout(out: Path) -> dict[str, list[str]]:
    """The run directories' files, and the other entries of `out` (the sweep's lock file)."""
    return {
        d.name: sorted(f.name for f in d.iterdir()) if d.is_dir() else []
        for d in sorted(out.iterdir())
    }


# ---------------------------------------------------------------- the Ray backend
def test_ray_backend_matches_local(tmp_path):
    specs = tiny_sweep()
    local = execute(specs, tmp_path / "local", backend="local", workers=1)
    on_ray = execute(specs, tmp_path / "ray", backend="ray")
    assert [s.run_id for s in on_ray] == [spec.run_id for spec in specs]
    # the same layout: one directory per run, the same files, nothing of Tune's
    assert _layout(tmp_path / "ray") == _layout(tmp_path / "local")
    assert sorted(_layout(tmp_path / "ray")) == sorted([".sweep.lock"] + [s.run_id for s in specs])
    for spec, a, b in zip(specs, local, on_ray, strict=True):
        assert json.loads(json.dumps(_without_time(a.to_dict()))) == _without_time(b.to_dict())
        dirs = [tmp_path / side / spec.run_id for side in ("local", "ray")]
        summaries = [json.loads((d / "summary.json").read_text()) for d in dirs]
        assert _without_time(summaries[0]) == _without_time(summaries[1])
        rows = [_metrics_without_time(d / "metrics.csv") for d in dirs]
        assert rows[0] == rows[1] and len(rows[0]) > 1
        models = [np.load(d / "model.npz") for d in dirs]
        assert sorted(models[0].files) == sorted(models[1].files)
        for name in models[0].files:
            a, b = models[0][name], models[1][name]
            if a.dtype.kind == "U":  # the JSON metadata (with the training log's timings)
                assert _drop_time(json.loads(a.item())) == _drop_time(json.loads(b.item())), name
            else:
                assert np.array_equal(a, b, equal_nan=True), name
    # time columns are there (and measured), just not compared
    assert all(s.wall_time > 0 for s in on_ray)


def test_resume_across_backends(tmp_path):
    specs = tiny_sweep()
    out = tmp_path / "sweep"
    execute(specs[:2], out, backend="local", workers=1)
    before = {s.run_id: (out / s.run_id / "summary.json").stat().st_mtime_ns for s in specs[:2]}
    summaries = execute(specs, out, backend="ray")  # runs only the two missing
    assert all(is_finished(spec, out) for spec in specs)
    assert [s.run_id for s in summaries] == [spec.run_id for spec in specs]
    for run_id, mtime in before.items():
        assert (out / run_id / "summary.json").stat().st_mtime_ns == mtime
    after = {s.run_id: (out / s.run_id / "summary.json").stat().st_mtime_ns for s in specs}
    execute(specs, out, backend="local", workers=1)  # and back: nothing left to run
    execute(specs, out, backend="ray")
    assert after == {s.run_id: (out / s.run_id / "summary.json").stat().st_mtime_ns for s in specs}


def _refuse(spec, out_dir):
    raise AssertionError(f"{spec.run_id} is finished and must not run again")


def test_ray_skips_finished_runs(tmp_path):
    specs = tiny_sweep()[:2]
    execute(specs, tmp_path, backend="local", workers=1)
    summaries = execute(specs, tmp_path, backend="ray", run_fn=_refuse)
    assert [s.run_id for s in summaries] == [spec.run_id for spec in specs]


def _fail_on_seed_1(spec, out_dir):
    if spec.seed == 1:
        raise ValueError("seed 1 is cursed")
    from topo_nav.runs import run_one

    return run_one(spec, out_dir)


def test_a_failed_run_names_itself_and_the_others_finish(tmp_path):
    specs = tiny_sweep()[:2]  # seeds 0 and 1
    with pytest.raises(
        SweepError, match=r"1 of 2 runs failed on Ray; first grid-2x2_cql_s1.*cursed"
    ):
        execute(specs, tmp_path, backend="ray", run_fn=_fail_on_seed_1)
    assert is_finished(specs[0], tmp_path) and not is_finished(specs[1], tmp_path)


def test_core_never_imports_ray_and_the_hint_names_the_extra(tmp_path):
    code = (
        "import sys\n"
        "import topo_nav_env, cql_agents, topo_nav.sweep, topo_nav.cli\n"
        "import topo_nav.sweep.ray, topo_nav.sweep.local\n"
        "assert not [m for m in sys.modules if m == 'ray' or m.startswith('ray.')], 'ray imported'\n"
        "sys.modules['ray'] = None  # as if Ray were not installed\n"
        "from topo_nav.spec import RunSpec\n"
        "from topo_nav.sweep import execute\n"
        "try:\n"
        "    execute([RunSpec('grid-2x2', 'cql', 0, 10)], sys.argv[1], backend='ray')\n"
        "except ImportError as error:\n"
        "    print(error)\n"
    )
    done = subprocess.run(
        [sys.executable, "-c", code, str(tmp_path)], capture_output=True, text=True, check=True
    )
    assert INSTALL_HINT in done.stdout
    assert 'pip install "topo-nav[ray]"' in done.stdout


# ---------------------------------------------------------------- the RLlib example
def _example():
    spec = importlib.util.spec_from_file_location("rllib_ppo", ROOT / "examples" / "rllib_ppo.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize(
    ("policies", "modules"), [("shared", {"shared"}), ("independent", {"robot_0", "robot_1"})]
)
def test_rllib_example_trains_one_iteration(policies, modules, capsys):
    example = _example()
    result = example.main(["--policies", policies, "--iterations", "1", "--batch-size", "200"])
    printed = capsys.readouterr().out
    assert "iteration 1: episode_return_mean" in printed
    assert math.isfinite(example.episode_return_mean(result))
    assert result["env_runners"]["num_env_steps_sampled"] >= 200
    assert modules <= set(result["learners"])  # one learner entry per RLModule


def test_rllib_env_wrapper_renders_and_flattens():
    example = _example()
    env = example.make_env({"size": 2, "render_mode": "ansi"})
    obs, _ = env.reset(seed=0)
    assert set(obs) == {"robot_0", "robot_1"}
    assert isinstance(env.render(), str)  # RLlib's own render() raises TypeError here
    from ray.rllib.connectors.env_to_module import FlattenObservations

    space = env.observation_space["robot_0"]
    flat = FlattenObservations(env.observation_space, env.action_space, multi_agent=True)
    assert flat.observation_space["robot_0"].shape == (int(space.nvec.sum()),)
