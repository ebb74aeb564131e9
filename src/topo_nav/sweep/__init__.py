"""Many runs: `execute` runs a sweep's specs on a backend, skipping the runs already finished.

```python
from topo_nav.spec import RunSpec
from topo_nav.sweep import execute
summaries = execute([RunSpec("grid-3x3", "cql", seed, 100_000) for seed in range(10)], "runs/g3")
```

`execute(specs, out_dir)` returns one `RunSummary` per spec, in order. What every backend shares
is done here, once: the checks (backend, workers, no run listed twice, `out_dir` writable), the
lock of `out_dir` (``.sweep.lock``: a second sweep into it is refused with an `InUseError` naming
the first one's pid while the first runs), the finished runs (`topo_nav.runs.check_finished`:
summary, version, settings, file sizes and hashes, map) read back rather than recomputed, so an
interrupted sweep resumes where it stopped whichever backend wrote them (a run found but not
accepted is logged with the reason and runs again), and the report of failed runs (`SweepError`).
SIGTERM ends the sweep as ``SystemExit(143)`` (unless the caller installed its own handler), so
the backends stop their workers as they do on Ctrl-C. Every run is seeded by its spec alone, so
results do not depend on the backend or the worker count. The backends run the pending specs
only:

- ``"local"`` (`topo_nav.sweep.local`): a process pool of ``workers`` processes (default
  ``os.cpu_count()``, never more than the runs left); ``workers=1`` runs in this process; on any
  exception (Ctrl-C, SIGTERM) the workers are stopped, none outlives the sweep.
- ``"ray"`` (`topo_nav.sweep.ray`): Ray Tune, one CPU per run (``address=`` option; ``workers``
  sets the CPUs of a local Ray).

Each backend is a module with ``run(pending, out_dir, run_fn, on_done, workers, **options)``
that calls ``on_done(summary)`` per finished run and returns the failures as
``(run_id, reason, error)``; the other runs go on when one fails.
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path

from topo_nav.run_files import check_writable, locked
from topo_nav.runs import RunFn, finished_summary, run_one
from topo_nav.spec import RunSpec
from topo_nav.summary import RunSummary
from topo_nav.sweep import local, ray
from topo_nav_env.checks import check_int

BACKENDS = {"local": local, "ray": ray}
SWEEP_LOCK = ".sweep.lock"
BACKEND_OPTIONS = {"local": (), "ray": ("address",)}
Progress = Callable[[RunSummary, int, int, bool], None]  # (summary, done, total, skipped)


class SweepError(RuntimeError):
    """Some runs of a sweep failed (the others are written and will be skipped on resume)."""


def pending_runs(
    specs: Sequence[RunSpec], out_dir: Path
) -> tuple[dict[str, RunSummary], list[RunSpec]]:
    """(summaries of the finished runs by run id, the specs still to run), in spec order."""
    finished: dict[str, RunSummary] = {}
    pending: list[RunSpec] = []
    for spec in specs:
        summary = finished_summary(spec, out_dir)
        if summary is None:
            pending.append(spec)
        else:
            finished[spec.run_id] = summary
    return finished, pending


def execute(
    specs: Sequence[RunSpec],
    out_dir: str | Path,
    backend: str = "local",
    workers: int | None = None,
    progress: Progress | None = None,
    run_fn: RunFn = run_one,
    **backend_options,
) -> list[RunSummary]:
    """Run every spec not yet finished in `out_dir`; the summaries of all, in spec order.

    `run_fn` (``run_fn(spec, out_dir) -> RunSummary``, default `topo_nav.runs.run_one`) runs
    one spec; the backends pickle it by reference, so it must live in an importable module.
    """
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {tuple(BACKENDS)}, got {backend!r}")
    if workers is not None:
        workers = check_int("workers", workers)
    unknown = sorted(set(backend_options) - set(BACKEND_OPTIONS[backend]))
    if unknown:
        raise ValueError(f"unknown {backend} backend options {unknown}")
    specs = list(specs)
    ids = [spec.run_id for spec in specs]
    if len(set(ids)) != len(ids):
        raise ValueError("the sweep lists a run twice")
    out_dir = Path(out_dir)
    check_writable(out_dir)
    with locked(out_dir / SWEEP_LOCK, f"sweep output directory {out_dir}"), _sigterm_exits():
        return _execute(specs, out_dir, backend, workers, progress, run_fn, backend_options)


def _execute(
    specs: list[RunSpec],
    out_dir: Path,
    backend: str,
    workers: int | None,
    progress: Progress | None,
    run_fn: RunFn,
    backend_options: dict,
) -> list[RunSummary]:
    ids = [spec.run_id for spec in specs]
    finished, pending = pending_runs(specs, out_dir)
    results: dict[str, RunSummary] = {}
    for spec in specs:
        if spec.run_id in finished:
            results[spec.run_id] = finished[spec.run_id]
            if progress:
                progress(results[spec.run_id], len(results), len(specs), True)

    def on_done(summary: RunSummary) -> None:
        results[summary.run_id] = summary
        if progress:
            progress(summary, len(results), len(specs), False)

    if pending:
        module = BACKENDS[backend]
        failures = module.run(pending, out_dir, run_fn, on_done, workers, **backend_options)
        if failures:
            run_id, reason, error = failures[0]
            where = " on Ray" if backend == "ray" else ""
            raise SweepError(
                f"{len(failures)} of {len(pending)} runs failed{where}; first {run_id}: {reason}"
            ) from error
    missing = [i for i in ids if i not in results]
    if missing:
        raise SweepError(f"{len(missing)} runs returned no result, first {missing[0]}")
    return [results[i] for i in ids]


def _exit_on_signal(signum: int, frame: object) -> None:
    raise SystemExit(128 + signum)


@contextmanager
def _sigterm_exits() -> Iterator[None]:
    """SIGTERM raises ``SystemExit(143)`` in the main thread while the block runs, when the
    default action (an exit with no clean-up) is in place."""
    if (
        threading.current_thread() is not threading.main_thread()
        or signal.getsignal(signal.SIGTERM) is not signal.SIG_DFL
    ):
        yield
        return
    signal.signal(signal.SIGTERM, _exit_on_signal)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
