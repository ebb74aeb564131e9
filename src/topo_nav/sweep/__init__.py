"""Where a sweep's runs execute.

`execute(specs, out_dir)` returns one summary per spec, in order. Finished runs (a matching
``summary.json`` in ``out_dir/<run_id>/``) are read back, not recomputed, so an interrupted
sweep resumes where it stopped. Every run is seeded by its spec alone, so results do not depend
on the backend or the worker count.

- ``"local"``: a `concurrent.futures.ProcessPoolExecutor` of ``workers`` processes (default
  ``os.cpu_count()``, never more than the runs left); ``workers=1`` runs in this process.
- ``"ray"``: `topo_nav.sweep.ray.execute_ray` (a Ray cluster; ``address=`` option).
"""

from __future__ import annotations

import multiprocessing
import os
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

from topo_nav.run_files import read_summary, run_dir_of
from topo_nav.runs import is_finished, run_one
from topo_nav.spec import RunSpec

BACKENDS = ("local", "ray")
Progress = Callable[[dict, int, int, bool], None]  # (summary, done, total, skipped)


class SweepError(RuntimeError):
    """Some runs of a sweep failed (the others are written and will be skipped on resume)."""


def check_writable(out_dir: Path) -> None:
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        probe = out_dir / ".write-test"
        probe.write_text("")
        probe.unlink()
    except OSError as error:
        raise OSError(f"cannot write to {out_dir}: {error.strerror or error}") from None


def _run_in_worker(spec: RunSpec, out_dir: str) -> dict:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    return run_one(spec, out_dir)


def execute(
    specs: Sequence[RunSpec],
    out_dir: str | Path,
    backend: str = "local",
    workers: int | None = None,
    progress: Progress | None = None,
    **backend_options,
) -> list[dict]:
    """Run every spec not yet finished in `out_dir`; the summaries of all, in spec order."""
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if workers is not None and (
        isinstance(workers, bool) or not isinstance(workers, int) or workers < 1
    ):
        raise ValueError(f"workers must be a positive integer, got {workers!r}")
    specs = list(specs)
    ids = [spec.run_id for spec in specs]
    if len(set(ids)) != len(ids):
        raise ValueError("the sweep lists a run twice")
    out_dir = Path(out_dir)
    check_writable(out_dir)
    results: dict[str, dict] = {}
    todo: list[RunSpec] = []
    for spec in specs:
        if is_finished(spec, out_dir):
            results[spec.run_id] = read_summary(run_dir_of(spec, out_dir))
            if progress:
                progress(results[spec.run_id], len(results), len(specs), True)
        else:
            todo.append(spec)
    if todo and backend == "ray":
        from topo_nav.sweep.ray import execute_ray

        address = backend_options.pop("address", None)
        if backend_options:
            raise ValueError(f"unknown ray backend options {sorted(backend_options)}")
        extra = {"num_cpus": workers} if workers else {}
        for summary in execute_ray(todo, out_dir, run_fn=run_one, address=address, **extra):
            results[summary.run_id] = summary
            if progress:
                progress(summary, len(results), len(specs), False)
    elif todo:
        if backend_options:
            raise ValueError(f"unknown local backend options {sorted(backend_options)}")
        _execute_local(todo, out_dir, workers, results, len(specs), progress)
    missing = [i for i in ids if i not in results]
    if missing:
        raise SweepError(f"{len(missing)} runs returned no result, first {missing[0]}")
    return [results[i] for i in ids]


def _execute_local(
    todo: list[RunSpec],
    out_dir: Path,
    workers: int | None,
    results: dict[str, dict],
    total: int,
    progress: Progress | None,
) -> None:
    workers = min(workers or os.cpu_count() or 1, len(todo))
    failures: list[tuple[str, BaseException]] = []
    if workers == 1:
        for spec in todo:
            try:
                results[spec.run_id] = run_one(spec, out_dir)
            except (KeyboardInterrupt, SystemExit):
                raise
            except Exception as error:  # noqa: BLE001 - reported below, the sweep goes on
                failures.append((spec.run_id, error))
                continue
            if progress:
                progress(results[spec.run_id], len(results), total, False)
    else:
        context = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(max_workers=workers, mp_context=context) as pool:
            futures = {pool.submit(_run_in_worker, spec, str(out_dir)): spec for spec in todo}
            try:
                for future in as_completed(futures):
                    spec = futures[future]
                    try:
                        results[spec.run_id] = future.result()
                    except Exception as error:  # noqa: BLE001
                        failures.append((spec.run_id, error))
                        continue
                    if progress:
                        progress(results[spec.run_id], len(results), total, False)
            except KeyboardInterrupt:
                for future in futures:
                    future.cancel()
                raise
    if failures:
        run_id, error = failures[0]
        raise SweepError(
            f"{len(failures)} of {len(todo)} runs failed; first {run_id}: "
            f"{type(error).__name__}: {error}"
        )
