"""The files of a run directory, ``<out_dir>/<run_id>/``: written atomically, locked, verified.

- ``metrics.csv``: one row per logging interval (`METRIC_COLUMNS`); rows at which the greedy
  policy was evaluated also carry the ``eval_*`` columns (``nan`` elsewhere);
- the saved model (``model.npz`` for the tabular learners, ``model.zip`` for SB3);
- ``summary.json``: a `RunSummary`, written last, with the size and sha256 of the other two
  (`file_record`); `topo_nav.runs.check_finished` says when a run is finished.

`atomic_write` writes every file to a unique temporary name in its directory, fsyncs it and
renames it into place: a reader sees the old file or the new one, never half of one. `locked`
holds an exclusive ``fcntl.flock`` on a lock file (one per run directory, ``LOCK``; one per sweep
output directory): a second writer gets an `InUseError` at once rather than writing over the
first. The kernel drops the lock when its process dies, so a killed run leaves none behind.

Every file here is opened through `topo_nav.safe_files`: no symbolic links, regular files only,
reads bounded by a cap; a run directory that is a symbolic link is refused, naming it.
"""

from __future__ import annotations

import csv
import fcntl
import io
import json
import math
import os
import secrets
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

from cql_agents.metrics import write_csv
from topo_nav.safe_files import (
    MAX_METRICS_BYTES,
    MAX_SUMMARY_BYTES,
    UnsafeFileError,
    check_real_dir,
    open_lock,
    opened,
    read_bounded,
    sha256_of,
)
from topo_nav.spec import RunSpec
from topo_nav.summary import RunSummary

SUMMARY, METRICS, LOCK = "summary.json", "metrics.csv", ".lock"
TMP_SUFFIX = ".tmp"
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


class RunFileError(ValueError):
    """A file of a run directory is missing, unreadable or not what its summary records."""


class InUseError(OSError):
    """A run or output directory is locked by another process."""


def run_dir_of(spec: RunSpec, out_dir: str | Path) -> Path:
    return Path(out_dir) / spec.run_id


def check_writable(out_dir: Path) -> None:
    """Create `out_dir` and check a file can be written there (an OSError naming it if not)."""
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        _reserve(out_dir / ".write-test").unlink()
    except OSError as error:
        raise OSError(f"cannot write to {out_dir}: {error.strerror or error}") from None


@contextmanager
def locked(path: Path, what: str) -> Iterator[None]:
    """Hold an exclusive lock on the file `path` (created) while the block runs.

    Raises `InUseError` naming `what`, the lock file and the holder's pid when another open
    file holds it (another process, or this one through another ``locked``); a lock file that
    is a link, not a regular file or hard-linked elsewhere is an `UnsafeFileError`
    (`topo_nav.safe_files.open_lock`): only the lock file itself is ever written.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    with open_lock(path) as handle:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = handle.read(64).decode(errors="replace").strip() or "?"
            raise InUseError(
                f"{what} is in use by another topo-nav process (pid {holder}, lock file {path}): "
                "wait for it to finish or choose another directory"
            ) from None
        handle.truncate(0)
        handle.write(f"{os.getpid()}\n".encode())
        handle.flush()
        yield  # closing the file releases the lock


def check_run_dir(run_dir: Path) -> None:
    """A `RunFileError` naming `run_dir` when it is a symbolic link."""
    try:
        check_real_dir(run_dir, "run directory")
    except UnsafeFileError as error:
        raise RunFileError(str(error)) from None


def prepare_run_dir(run_dir: Path) -> None:
    """Empty `run_dir` of a previous summary and of temporary files left by a killed writer
    (the caller holds the run's lock)."""
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / SUMMARY).unlink(missing_ok=True)
    for leftover in run_dir.glob(f".*{TMP_SUFFIX}"):
        leftover.unlink(missing_ok=True)


def _reserve(path: Path) -> Path:
    """A new empty file beside `path` with a name no other writer uses."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}{TMP_SUFFIX}")
    tmp.open("xb").close()
    return tmp


def _fsync(path: Path, flags: int = os.O_RDONLY) -> None:
    fd = os.open(path, flags)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def atomic_write(path: str | Path, write: Callable[[Path], object]) -> Path:
    """Write `path` by calling ``write(tmp)`` on a unique temporary file in its directory, then
    fsync it and rename it over `path` (the temporary file is removed if `write` fails)."""
    path = Path(path)
    try:
        tmp = _reserve(path)
    except OSError as error:
        raise OSError(f"cannot write {path}: {error.strerror or error}") from None
    try:
        write(tmp)
        _fsync(tmp)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    _fsync(path.parent, os.O_RDONLY | os.O_DIRECTORY)  # the rename itself
    return path


def inside(run_dir: Path, name: str) -> Path:
    """``run_dir / name`` resolved (symlinks followed); a `RunFileError` unless it stays inside
    `run_dir`."""
    root = run_dir.resolve()
    path = (run_dir / name).resolve()
    if path == root or not path.is_relative_to(root):
        raise RunFileError(f"{run_dir / SUMMARY} names a file outside the run directory: {name!r}")
    return path


def file_record(path: Path) -> dict[str, int | str]:
    """``{"size": bytes, "sha256": hex digest}`` of a regular file (not a link)."""
    with opened(path) as handle:
        return {"size": os.fstat(handle.fileno()).st_size, "sha256": sha256_of(handle)}


def verify_files(run_dir: Path, files: dict[str, dict], required: tuple[str, ...] = ()) -> None:
    """Check that every file of `files` (`file_record` by name) is inside `run_dir` and has the
    recorded size and sha256, and that `required` are among them; a `RunFileError` names the
    first that is not. Each is opened as `topo_nav.safe_files.opened` opens files (a link or a
    file that is not regular is refused), its size checked before it is hashed."""
    for name in required:
        if name not in files:
            raise RunFileError(f"{run_dir / SUMMARY} records no size and hash of {name}")
    for name, recorded in files.items():
        inside(run_dir, name)
        path = run_dir / name
        expected = recorded.get("size") if isinstance(recorded, dict) else None
        with _run_file(path), opened(path) as handle:
            size = os.fstat(handle.fileno()).st_size
            if size != expected:
                raise RunFileError(f"{path} has {size:,} bytes, {SUMMARY} records {expected}")
            if sha256_of(handle) != recorded.get("sha256"):
                raise RunFileError(f"{path} differs from what {SUMMARY} records (sha256)")


@contextmanager
def _run_file(path: Path) -> Iterator[None]:
    """Errors of reading the run file `path` in the block as `RunFileError`s naming it."""
    try:
        yield
    except FileNotFoundError:
        raise RunFileError(f"{path} is missing") from None
    except UnsafeFileError as error:
        raise RunFileError(str(error)) from None
    except (OSError, UnicodeDecodeError) as error:
        raise RunFileError(f"cannot read {path}: {error}") from None


def _read_text(path: Path, cap: int, cap_name: str) -> str:
    """The UTF-8 text of the run file `path`, at most `cap` bytes; a `RunFileError` else."""
    with _run_file(path):
        return read_bounded(path, cap, cap_name).decode()


def write_metrics(path: Path, rows: list[dict]) -> None:
    atomic_write(path, lambda tmp: write_csv(tmp, rows, METRIC_COLUMNS, missing=math.nan))


def read_metrics(path: Path) -> list[dict]:
    """Rows of a ``metrics.csv`` (at most `MAX_METRICS_BYTES`) as floats (``nan`` for empty or
    missing values); a `RunFileError` naming the file and line for anything else."""
    text = _read_text(path, MAX_METRICS_BYTES, "MAX_METRICS_BYTES, the cap of a metrics file")
    try:
        with io.StringIO(text, newline="") as handle:
            reader = csv.DictReader(handle)
            if "step" not in (reader.fieldnames or ()):
                raise RunFileError(f"{path} has no step column: not a metrics file")
            rows = []
            for line, row in enumerate(reader, start=2):
                rows.append({k: _number(v, path, line) for k, v in row.items()})
    except csv.Error as error:
        raise RunFileError(f"cannot read {path}: {error}") from None
    return rows


def _number(text: str | None, path: Path, line: int) -> float:
    if text in ("", None):
        return math.nan
    try:
        return float(text)
    except (TypeError, ValueError):  # TypeError: extra fields DictReader gathers in a list
        raise RunFileError(f"{path}, line {line}: {text!r:.40} is not a number") from None


def write_summary(run_dir: Path, summary: RunSummary) -> None:
    atomic_write(run_dir / SUMMARY, lambda tmp: tmp.write_text(summary.to_json()))


def load_summary(run_dir: str | Path) -> RunSummary:
    """The summary in `run_dir` (at most `MAX_SUMMARY_BYTES`); a `RunFileError` naming the
    file and what is wrong with it, or the run directory when it is a symbolic link."""
    check_run_dir(Path(run_dir))
    path = Path(run_dir) / SUMMARY
    text = _read_text(path, MAX_SUMMARY_BYTES, "MAX_SUMMARY_BYTES, the cap of a run summary")
    try:
        data = json.loads(text)
    except (ValueError, RecursionError) as error:  # ValueError: JSONDecodeError
        raise RunFileError(f"{path} is not valid JSON: {error}") from None
    try:
        return RunSummary.from_dict(data)
    except KeyError as error:
        raise RunFileError(f"{path} is not a run summary: no key {error}") from None
    except (ValueError, TypeError) as error:
        raise RunFileError(f"{path} is not a run summary: {error}") from None


def read_run(run_dir: str | Path) -> RunSummary:
    """The summary in `run_dir` once the files it records are checked (`verify_files`; runs
    written before the records are read as they are); a `RunFileError` names a bad file."""
    summary = load_summary(run_dir)
    if summary.files is not None:
        verify_files(Path(run_dir), summary.files)
    return summary


def read_summary(run_dir: str | Path) -> RunSummary | None:
    """The summary in `run_dir`, or None when there is none or it cannot be read as one."""
    try:
        return load_summary(run_dir)
    except RunFileError:
        return None
