"""Run folders, ``--out`` and ``--map`` files from a careless or hostile source: links are not
followed, special files are not read, reads and maps are bounded (`topo_nav.safe_files`,
`topo_nav_env.maps.MapLimits`).

What could exhaust the machine or hang (``/dev/zero``, FIFOs, huge maps, deep JSON) runs in a
subprocess under a 1.5 GiB address-space limit and a timeout, so a regression fails the test.
"""

from __future__ import annotations

import json
import os
import resource
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from topo_nav.run_files import InUseError, RunFileError, load_summary, locked
from topo_nav.runs import finished_summary, train_run
from topo_nav.safe_files import MAX_SUMMARY_BYTES, UnsafeFileError, read_bounded
from topo_nav.spec import RunSpec
from topo_nav.sweep import SweepError, execute
from topo_nav_env.maps import DEFAULT_LIMITS

MEMORY_LIMIT = 1536 * 2**20
TIMEOUT = 60.0
TINY = {"eval_episodes": 2, "final_episodes": 2}
SPEC = RunSpec("grid-2x2", "cql", 0, 200, TINY)


def _confine() -> None:
    resource.setrlimit(resource.RLIMIT_AS, (MEMORY_LIMIT, MEMORY_LIMIT))


def confined(*argv: str | Path, timeout: float = TIMEOUT) -> subprocess.CompletedProcess:
    """`argv` run with at most `MEMORY_LIMIT` of address space; a timeout fails the test."""
    try:
        return subprocess.run(
            [str(a) for a in argv],
            capture_output=True,
            text=True,
            timeout=timeout,
            preexec_fn=_confine,
        )
    except subprocess.TimeoutExpired:
        pytest.fail(f"{argv} did not finish within {timeout} s (it hangs)")


def cli(*argv: str | Path) -> subprocess.CompletedProcess:
    """``topo-nav argv`` confined (`confined`)."""
    return confined(sys.executable, "-m", "topo_nav", *argv)


def one_error(run: subprocess.CompletedProcess, *fragments: str) -> None:
    """Check the CLI failed with one line, an expected error (not "unexpected") naming each of
    `fragments`, after nothing but warnings."""
    lines = run.stderr.strip().splitlines()
    assert run.returncode == 1, run.stderr
    assert lines and all(line.startswith("topo-nav: ") for line in lines), run.stderr
    assert lines[-1].startswith("topo-nav: error: "), run.stderr
    for fragment in fragments:
        assert fragment in lines[-1], lines[-1]


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> Path:
    run_dir = tmp_path_factory.mktemp("trained") / SPEC.run_id
    train_run(SPEC, run_dir)
    return run_dir


@pytest.fixture
def run_copy(trained, tmp_path) -> Path:
    """A copy of a finished run inside ``tmp_path/out`` (a sweep's output directory)."""
    run_dir = tmp_path / "out" / SPEC.run_id
    shutil.copytree(trained, run_dir)
    return run_dir


def _victim(tmp_path: Path) -> Path:
    victim = tmp_path / "victim.txt"
    victim.write_text("precious\n")
    return victim


# ---------------------------------------------------------------------- lock files
def test_a_lock_file_linked_to_another_file_is_refused_and_the_file_kept(tmp_path):
    victim = _victim(tmp_path)
    out = tmp_path / "out"
    out.mkdir()
    (out / ".lock").symlink_to(victim)
    run = cli("train", "--env", "grid-2x2", "--steps", "200", "--out", out, "--no-progress")
    one_error(run, f"{out / '.lock'} is a symbolic link")
    assert victim.read_text() == "precious\n"


def test_a_sweep_lock_linked_to_another_file_is_refused_and_the_file_kept(tmp_path):
    victim = _victim(tmp_path)
    out = tmp_path / "out"
    out.mkdir()
    (out / ".sweep.lock").symlink_to(victim)
    with pytest.raises(UnsafeFileError, match="sweep.lock is a symbolic link"):
        execute([SPEC], out)
    assert victim.read_text() == "precious\n" and not (out / SPEC.run_id).exists()


def test_a_lock_file_hard_linked_elsewhere_is_refused_and_the_file_kept(tmp_path):
    victim = _victim(tmp_path)
    os.link(victim, tmp_path / ".lock")
    with pytest.raises(UnsafeFileError, match="other hard links"), locked(tmp_path / ".lock", "x"):
        pass
    assert victim.read_text() == "precious\n"


def test_a_fifo_as_lock_file_is_refused_at_once(tmp_path):
    os.mkfifo(tmp_path / ".lock")
    script = "from pathlib import Path; from topo_nav.run_files import locked\n"
    script += f"with locked(Path({str(tmp_path / '.lock')!r}), 'x'): pass"
    run = confined(sys.executable, "-c", script)
    assert run.returncode == 1 and "is a FIFO, not a regular file" in run.stderr, run.stderr


def test_a_lock_file_of_its_own_still_locks_and_names_the_holder(tmp_path):
    lock = tmp_path / ".lock"
    with locked(lock, "run directory x"):
        assert lock.read_text() == f"{os.getpid()}\n"
        with pytest.raises(InUseError, match=f"pid {os.getpid()}"), locked(lock, "x"):
            pass
    with locked(lock, "run directory x"):  # released, and the old pid replaced
        assert lock.read_text() == f"{os.getpid()}\n"


# ---------------------------------------------------------------------- special files
def test_a_summary_linked_to_dev_zero_is_refused_without_reading_it(run_copy):
    (run_copy / "summary.json").unlink()
    (run_copy / "summary.json").symlink_to("/dev/zero")
    started = time.perf_counter()
    one_error(cli("eval", run_copy, "--episodes", "2"), "summary.json is a symbolic link")
    assert time.perf_counter() - started < TIMEOUT / 2


def test_a_fifo_as_summary_is_refused_without_hanging(run_copy):
    (run_copy / "summary.json").unlink()
    os.mkfifo(run_copy / "summary.json")
    one_error(cli("eval", run_copy, "--episodes", "2"), "summary.json is a FIFO")


def test_a_summary_over_the_cap_is_refused_reading_at_most_the_cap(run_copy):
    path = run_copy / "summary.json"
    with open(path, "r+b") as handle:  # a sparse file: st_size says 1 TiB
        handle.truncate(1 << 40)
    one_error(cli("eval", run_copy), f"more than {MAX_SUMMARY_BYTES:,} bytes (MAX_SUMMARY_BYTES")


def test_a_fifo_as_metrics_is_refused_by_plot_without_hanging(run_copy):
    (run_copy / "metrics.csv").unlink()
    os.mkfifo(run_copy / "metrics.csv")
    one_error(cli("plot", run_copy), "metrics.csv is a FIFO")


def test_resume_and_plot_refuse_a_summary_linked_to_dev_zero(run_copy):
    (run_copy / "summary.json").unlink()
    (run_copy / "summary.json").symlink_to("/dev/zero")
    out = run_copy.parent
    script = (
        "import sys; from topo_nav.runs import finished_summary; from topo_nav.spec import RunSpec\n"
        f"spec = RunSpec.from_dict({json.dumps(SPEC.to_dict())})\n"
        f"sys.exit(finished_summary(spec, {str(out)!r}) is not None)"
    )
    run = confined(sys.executable, "-c", script)
    assert run.returncode == 0 and "summary.json is a symbolic link" in run.stderr, run.stderr
    one_error(cli("plot", out), "holds no finished runs")


@pytest.mark.parametrize("target", ["/dev/zero", "fifo"])
def test_a_summary_naming_a_special_map_is_refused_without_reading_it(run_copy, target):
    if target == "fifo":
        target = str(run_copy.parent / "map.fifo")
        os.mkfifo(target)
    summary = json.loads((run_copy / "summary.json").read_text())
    summary["spec"]["options"]["map"] = target  # (grid-2x2 takes no map: eval fails before)
    summary["spec"]["env"] = summary["env"] = "topo"
    summary["map_sha256"] = "0" * 64
    (run_copy / "summary.json").write_text(json.dumps(summary))
    one_error(cli("eval", run_copy), f"cannot read map file: {target} is a")


def test_read_bounded_reads_at_most_the_cap_from_a_device():
    with pytest.raises(UnsafeFileError, match="/dev/zero is a character device"):
        read_bounded("/dev/zero", 10, "cap")


# ---------------------------------------------------------------------- symlinked run directories
def test_a_symlinked_run_directory_in_a_sweep_is_refused_and_its_target_untouched(tmp_path):
    target = tmp_path / "elsewhere"
    target.mkdir()
    (target / "summary.json").write_text("precious\n")
    out = tmp_path / "out"
    out.mkdir()
    (out / SPEC.run_id).symlink_to(target, target_is_directory=True)
    with pytest.raises(SweepError, match="run directory .* is a symbolic link"):
        execute([SPEC], out)
    assert sorted(p.name for p in target.iterdir()) == ["summary.json"]
    assert (target / "summary.json").read_text() == "precious\n"


def test_a_symlinked_finished_run_is_neither_resumed_nor_loaded(run_copy, tmp_path, caplog):
    link = tmp_path / "link"
    link.symlink_to(run_copy, target_is_directory=True)
    with pytest.raises(RunFileError, match=f"run directory {link} is a symbolic link"):
        load_summary(link)
    out = tmp_path / "out2"
    out.mkdir()
    (out / SPEC.run_id).symlink_to(run_copy, target_is_directory=True)
    assert finished_summary(SPEC, out) is None
    assert "is a symbolic link" in caplog.text
    one_error(cli("eval", link), "is a symbolic link")


# ---------------------------------------------------------------------- deep JSON
def _deep(depth: int) -> str:
    return "[" * depth + "]" * depth


DEEP = _deep(500)  # json.loads takes 500 arrays deep; recursing over them failed


@pytest.mark.parametrize("where", ["spec.options", "hyperparameters"])
def test_a_deeply_nested_summary_is_named_and_treated_as_unfinished(run_copy, where):
    summary = json.loads((run_copy / "summary.json").read_text())
    table = summary["spec"]["options"] if where == "spec.options" else summary["hyperparameters"]
    table["deep"] = "DEEP"
    text = json.dumps(summary).replace('"DEEP"', DEEP)
    (run_copy / "summary.json").write_text(text)
    one_error(cli("eval", run_copy), "summary.json is not a run summary", "nest over")
    script = (
        "import sys; from topo_nav.runs import finished_summary; from topo_nav.spec import RunSpec\n"
        f"spec = RunSpec.from_dict({json.dumps(SPEC.to_dict())})\n"
        f"sys.exit(finished_summary(spec, {str(run_copy.parent)!r}) is not None)"
    )
    run = confined(sys.executable, "-c", script)
    assert run.returncode == 0 and "nest over 32 levels deep; it will run again" in run.stderr


@pytest.mark.parametrize("depth", [500, 5000])  # 5000: beyond what json.loads can read
def test_a_deeply_nested_option_on_the_command_line_is_one_error_line(tmp_path, depth):
    argv = ("train", "--env", "grid-2x2", "--out", tmp_path / "x", "--set", f"x={_deep(depth)}")
    run = cli(*argv)
    lines = run.stderr.strip().splitlines()
    assert run.returncode in (1, 2) and len(lines) == 1, run.stderr
    assert "nest" in lines[0] and "unexpected" not in lines[0], lines[0]


@pytest.mark.parametrize("depth", [500, 100_000])  # 100,000: beyond what json.loads can read
def test_a_deeply_nested_json_map_is_one_error_line(tmp_path, depth):
    path = tmp_path / "deep.json"
    path.write_text('{"a": ' + _deep(depth) + ', "b": ["a"]}')
    one_error(cli("envs", "--map", path), str(path))


# ---------------------------------------------------------------------- huge maps
def _ascii_square(path: Path, side: int) -> Path:
    rows = ["." * side for _ in range(side)]
    rows[0] = "A" + rows[0][1:-1] + "B"
    rows[-1] = "b" + rows[-1][1:-1] + "a"
    path.write_text("\n".join(rows) + "\n")
    return path


def test_envs_refuses_a_million_cell_ascii_map_naming_the_cap(tmp_path):
    run = cli("envs", "--map", _ascii_square(tmp_path / "big.txt", 1000))
    one_error(run, "big.txt", "more than 100,000 free cells", "max_nodes=100,000")


def test_train_refuses_a_million_cell_ascii_map_naming_the_cap(tmp_path):
    path = _ascii_square(tmp_path / "big.txt", 1000)
    run = cli("train", "--env", "topo", "--map", path, "--out", tmp_path / "x", "--steps", "10")
    one_error(run, "max_nodes=100,000")
    assert not (tmp_path / "x" / "summary.json").exists()


@pytest.mark.parametrize("rows", [1, 1000])
def test_envs_refuses_a_line_of_five_million_characters(tmp_path, rows):
    path = tmp_path / "line.txt"
    path.write_text("A" + "." * (5 * 10**6 - 2) + "a\n" + ".B\n.b\n" * rows)
    one_error(
        cli("envs", "--map", path), "5,000,000 characters on line 1", "max_line_length=10,000"
    )


def test_envs_refuses_a_300k_node_json_map_naming_the_cap(tmp_path):
    path = tmp_path / "ring.json"
    path.write_text(json.dumps({str(i): [str((i + 1) % 300_000)] for i in range(300_000)}))
    assert path.stat().st_size > 6 * 10**6
    started = time.perf_counter()
    one_error(cli("envs", "--map", path), "300,000 nodes", "max_nodes=100,000")
    assert time.perf_counter() - started < TIMEOUT / 2


def test_envs_refuses_a_star_map_whose_moves_would_be_quadratic(tmp_path):
    path = tmp_path / "star.json"
    path.write_text(json.dumps({"hub": [str(i) for i in range(50_000)]}))
    one_error(cli("envs", "--map", path), "neighbours (or more)", "max_moves=500,000")


def test_envs_refuses_a_map_file_over_the_byte_cap_reading_at_most_the_cap(tmp_path):
    path = tmp_path / "sparse.txt"
    with open(path, "wb") as handle:
        handle.truncate(1 << 40)
    one_error(cli("envs", "--map", path), f"more than {DEFAULT_LIMITS.max_bytes:,} bytes")


@pytest.mark.parametrize("kind", ["device", "fifo", "link"])
def test_envs_refuses_a_special_map_file(tmp_path, kind):
    path = tmp_path / "map.txt"
    if kind == "device":
        path = Path("/dev/zero")
    elif kind == "fifo":
        os.mkfifo(path)
    else:
        path.symlink_to("/dev/zero")
    one_error(cli("envs", "--map", path), "cannot read map file")


def test_envs_still_lists_maps_under_the_caps(tmp_path):
    ring = {"adjacency": {str(i): [str((i + 1) % 2_000)] for i in range(2_000)}}
    (tmp_path / "ring.json").write_text(
        json.dumps({**ring, "starts": ["0", "9"], "goals": ["9", "0"]})
    )
    run = cli("envs", "--map", tmp_path / "ring.json")
    assert run.returncode == 0 and "4,000,000" in run.stdout, run.stderr  # 2,000 nodes, 2 robots
    run = cli("envs", "--map", _ascii_square(tmp_path / "grid.txt", 100))
    assert run.returncode == 0 and "100,000,000" in run.stdout, run.stderr  # 10,000 cells
