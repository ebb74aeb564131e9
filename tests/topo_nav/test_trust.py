"""A run folder is untrusted input: loading one never unpickles without ``trust_pickle``, and its
summary cannot point the loader at files outside the folder."""

from __future__ import annotations

import base64
import io
import json
import pickle
import shutil
import zipfile
from pathlib import Path

import numpy as np
import pytest

from topo_nav.cli import main
from topo_nav.run_files import RunFileError, file_record
from topo_nav.runs import UntrustedModelError, load_run, train_run
from topo_nav.spec import RunSpec

TINY = {"eval_episodes": 2, "final_episodes": 2}


class _WritesMarker:
    """Unpickling this runs code: it writes `marker`."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return exec, (f"with open({str(self.marker)!r}, 'w') as f: f.write('ran')",)


def _cli(capsys, *argv) -> tuple[int, str, str]:
    code = main([str(a) for a in argv])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def _record(run_dir: Path, name: str) -> None:
    """Make the summary's size and hash of `name` match the file (as an attacker would)."""
    path = run_dir / "summary.json"
    summary = json.loads(path.read_text())
    summary["files"][name] = file_record(run_dir / name)
    path.write_text(json.dumps(summary))


@pytest.fixture(scope="module")
def sb3_run(tmp_path_factory) -> Path:
    pytest.importorskip("stable_baselines3")
    run_dir = tmp_path_factory.mktemp("sb3") / "ppo"
    spec = RunSpec("grid-2x2", "ppo-central", 0, 256, {"n_steps": 64, "batch_size": 32, **TINY})
    train_run(spec, run_dir)
    return run_dir


@pytest.fixture(scope="module")
def tabular_run(tmp_path_factory) -> Path:
    run_dir = tmp_path_factory.mktemp("cql") / "cql"
    train_run(RunSpec("grid-2x2", "cql", 0, 300, TINY), run_dir)
    return run_dir


def _crafted_sb3(genuine: Path, to: Path, marker: Path) -> Path:
    """A copy of `genuine` whose model.zip runs code when SB3 loads it; its summary matches."""
    shutil.copytree(genuine, to)
    with zipfile.ZipFile(genuine / "model.zip") as outer:
        meta, inner_bytes = outer.read("meta.json"), outer.read("sb3_model.zip")
    inner_out = io.BytesIO()
    with (
        zipfile.ZipFile(io.BytesIO(inner_bytes)) as inner,
        zipfile.ZipFile(inner_out, "w") as rewritten,
    ):
        for name in inner.namelist():
            content = inner.read(name)
            if name == "data":
                data = json.loads(content)
                payload = pickle.dumps(_WritesMarker(marker))
                data["_last_obs"][":serialized:"] = base64.b64encode(payload).decode()
                content = json.dumps(data).encode()
            rewritten.writestr(name, content)
    with zipfile.ZipFile(to / "model.zip", "w") as outer:
        outer.writestr("meta.json", meta)
        outer.writestr("sb3_model.zip", inner_out.getvalue())
    _record(to, "model.zip")
    return to


def test_a_genuine_sb3_run_loads_only_with_trust_pickle(sb3_run, capsys):
    for argv in (
        ["eval", sb3_run, "--episodes", "2"],
        ["render", "--run", sb3_run, "--max-steps", "3"],
    ):
        code, out, err = _cli(capsys, *argv)
        assert code == 1 and out == ""
        assert "unpickles" in err and "--trust-pickle" in err and len(err.splitlines()) == 1
        code, out, err = _cli(capsys, *argv, "--trust-pickle")
        assert code == 0, err
    with pytest.raises(UntrustedModelError, match="trust_pickle=True"):
        load_run(sb3_run)
    summary, policy, env_fn = load_run(sb3_run, trust_pickle=True)
    env = env_fn()
    observations, _ = env.reset(seed=0)
    assert set(policy.predict(observations)) == set(env.agents)


def test_a_crafted_model_zip_is_refused_and_runs_nothing(sb3_run, tmp_path, capsys):
    marker = tmp_path / "marker"
    crafted = _crafted_sb3(sb3_run, tmp_path / "crafted", marker)
    for argv in (["eval", crafted], ["render", "--run", crafted]):
        code, _, err = _cli(capsys, *argv)
        assert code == 1 and "--trust-pickle" in err
    with pytest.raises(UntrustedModelError):
        load_run(crafted)
    assert not marker.exists()
    # the file is the attack it stands for: trusted, it loads and has run its code
    load_run(crafted, trust_pickle=True)
    assert marker.read_text() == "ran"


def test_a_tabular_model_holding_a_pickle_is_refused(tabular_run, tmp_path):
    marker = tmp_path / "marker"
    crafted = tmp_path / "crafted"
    shutil.copytree(tabular_run, crafted)
    payload = np.empty(1, dtype=object)
    payload[0] = _WritesMarker(marker)
    with np.load(tabular_run / "model.npz") as data:
        arrays = {name: data[name] for name in data.files}
    arrays["robot0/q"] = payload
    with open(crafted / "model.npz", "wb") as handle:
        np.savez(handle, **arrays)
    _record(crafted, "model.npz")
    with pytest.raises(ValueError, match="model"):
        load_run(crafted, trust_pickle=True)
    assert not marker.exists()


def test_the_summary_cannot_choose_the_loader(tabular_run, tmp_path, capsys):
    crafted = tmp_path / "crafted"
    shutil.copytree(tabular_run, crafted)
    summary = json.loads((crafted / "summary.json").read_text())
    summary["family"] = "sb3"
    (crafted / "summary.json").write_text(json.dumps(summary))
    with pytest.raises(RunFileError, match="family 'sb3', but cql is 'tabular'"):
        load_run(crafted, trust_pickle=True)


@pytest.mark.parametrize("escape", ["../outside.npz", "/abs/outside.npz", "symlink"])
def test_the_model_must_lie_inside_the_run_folder(escape, tabular_run, tmp_path, capsys):
    crafted = tmp_path / "runs" / "crafted"
    shutil.copytree(tabular_run, crafted)
    outside = tmp_path / "runs" / "outside.npz"
    shutil.copy(tabular_run / "model.npz", outside)  # a valid model, just not the run's
    summary = json.loads((crafted / "summary.json").read_text())
    if escape == "symlink":
        (crafted / "model.npz").unlink()
        (crafted / "model.npz").symlink_to(outside)
        name = "model.npz"
    else:
        name = str(outside) if escape.startswith("/") else escape
        summary["model"] = name
        summary["files"] = {
            name: file_record(outside),
            "metrics.csv": summary["files"]["metrics.csv"],
        }
    (crafted / "summary.json").write_text(json.dumps(summary))
    with pytest.raises(RunFileError, match="outside the run directory"):
        load_run(crafted)
    code, _, err = _cli(capsys, "eval", crafted)
    assert code == 1 and "outside the run directory" in err and len(err.splitlines()) == 1
